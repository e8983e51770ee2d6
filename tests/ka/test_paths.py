"""Path geometry: where a stroke is broken into squeeze cycles, and the path's corner speeds."""

from __future__ import annotations

import numpy as np
import pytest

from ka.paths import PathSpeedCap, arc_length_mm, choose_break_mm, dedupe_vertices, sampled_acceleration_mm_s2


def test_break_goes_to_the_sharpest_corner_in_reach():
    # An L: 50 mm along x, a 90° corner, then 50 mm along y; a cycle that reaches 70 mm breaks at the corner.
    xy = np.array([[0.0, 0.0], [20.0, 0.0], [50.0, 0.0], [50.0, 50.0]])
    s_v = np.array([0.0, 20.0, 50.0, 100.0])
    assert choose_break_mm(xy, s_v, 0.0, 70.0) == pytest.approx(50.0)
    # Without a corner (straight), it balances: 100 mm in two cycles of 50 mm.
    line = np.array([[0.0, 0.0], [100.0, 0.0]])
    assert choose_break_mm(line, np.array([0.0, 100.0]), 0.0, 70.0) == pytest.approx(50.0)


def test_break_avoids_the_change_of_curvature():
    # A straight 60 mm, then an arc of radius 20 mm: curvature jumps at s = 60. The break in
    # [~45, 90] must not be within 2 mm of that jump (smooth parts either side are fine).
    arc = np.linspace(0, np.pi, 200)
    xy = np.concatenate(
        [
            np.stack([np.linspace(0, 60, 61), np.zeros(61)], -1),
            np.stack([60 + 20 * np.sin(arc[1:]), 20 - 20 * np.cos(arc[1:])], -1),
        ]
    )
    s_v = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    cut = choose_break_mm(xy, s_v, 0.0, 90.0)
    assert 45.0 <= cut <= 90.0 and abs(cut - 60.0) > 2.0


def test_dedupe_and_arc_length():
    xy = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 10.0]])
    kept = dedupe_vertices(xy)
    np.testing.assert_array_equal(kept, xy[[0, 1, 3]])
    np.testing.assert_allclose(arc_length_mm(kept), [0.0, 5.0, 11.0])


def test_corner_cap_keeps_the_turn_within_the_limit():
    # A 90° corner at s = 50 mm: at the vertex the direction turns within one sample,
    # 2·v·sin(45°)/dt <= a, so v <= a·dt / √2; far from it the cap is above v_max (inf).
    xy = np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]])
    accel, dt, v_max = 2000.0, 0.01, 250.0
    cap = PathSpeedCap.of_path(xy, accel, dt, v_max)
    at_corner = cap.v_mm_s[int(50.0 / 0.1)]
    assert at_corner == pytest.approx(accel * dt / np.sqrt(2.0))
    assert np.isinf(cap.v_mm_s[0]) and np.isinf(cap.v_mm_s[-1])
    # Sampled positions of a constant 100 mm/s along x: no acceleration inside, 0 at both ends.
    t = np.arange(11) * dt
    pos = np.stack([100.0 * t, np.zeros_like(t)], -1)
    np.testing.assert_allclose(sampled_acceleration_mm_s2(t, pos), 0.0, atol=1e-6)
