"""Physical sanity of the simulated cell: conservation, yield, ordering by viscosity and
fill, magnitudes from the paper, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from ka.cell import Motion
from ka.config import SqueezeProfile
from sim.cell import SimCell
from sim.deposit import BeadLiquid, bead_width_mm, lay_stream, stroke_widths_mm
from sim.geometry import liquid_com_table, stadium_area_loss_m2
from sim.liquids import SAUCES, sauce
from sim.squeeze import SqueezeRig, nozzle_factors, nozzle_flow_m3_s

SCALE_MOTION = Motion.hold(-150.0, 0.0, 15.0, 17.0)


def squeeze_once(liquid: str, fill_ml: float, seed: int = 0, profile: SqueezeProfile | None = None):
    cell = SimCell(seed=seed) if profile is None else SimCell(seed=seed, squeeze_profile=profile)
    cell.load_bottle(liquid, fill_ml)
    before = cell.fill_ml
    record = cell.squeeze(SCALE_MOTION)
    return cell, before, record


def explore_once(liquid: str, fill_ml: float, seed: int = 0):
    cell = SimCell(seed=seed)
    cell.load_bottle(liquid, fill_ml)
    return cell.explore()


def test_mass_conserved_between_bottle_and_scale():
    cell, before, record = squeeze_once("maple_syrup", 400.0)
    dispensed_ml = before - cell.fill_ml
    assert dispensed_ml > 3.0
    # The last scale samples come 2 s after the release, when the flow has stopped; the
    # scale's noise (0.03 g) and 0.1 g steps bound the difference (0.15 g allows both).
    final_g = np.median(record.scale_mass_g[-3:])
    assert final_g == pytest.approx(dispensed_ml * cell.density_g_ml("maple_syrup"), abs=0.15)
    # The wrist also loses that weight: mean force before vs after, 10 g noise / sqrt(n).
    f = record.wrist_force_n
    assert (f[:100].mean() - f[-100:].mean()) / 9.81 * 1000 == pytest.approx(final_g, abs=4.0)


def test_no_flow_below_the_yield_pressure():
    # A squeeze too gentle to reach 2 tau_y L / R: a yield-stress sauce must not move.
    gentle = SqueezeProfile((0.0, 2.0, 17.0), (64.0, 61.5, 61.0))
    cell, before, record = squeeze_once("horseradish_sauce", 300.0, profile=gentle)
    assert before - cell.fill_ml == 0.0
    # The same squeeze drives water out: the threshold is the yield stress, not the squeeze.
    cell_w, before_w, _ = squeeze_once("water", 300.0, profile=gentle)
    assert before_w - cell_w.fill_ml > 0.1


def test_nozzle_law_threshold_is_the_yield_pressure():
    rig = SqueezeRig()
    r = 1.6e-3
    g_y, g_k = nozzle_factors(r, 0.4, rig)
    threshold = 12.0 * g_y
    args = dict(tau_y=12.0, k=25.0, n=0.4, rho=1020.0, r=r, g_y=g_y, g_k=g_k, rig=rig)
    assert nozzle_flow_m3_s(threshold * 0.999, **args) == 0.0
    assert nozzle_flow_m3_s(threshold * 1.5, **args) > 0.0


def test_more_viscous_flows_slower_under_the_same_squeeze():
    volumes = []
    for name in ("water", "maple_syrup", "butter_syrup", "chocolate_syrup"):
        cell, before, _ = squeeze_once(name, 400.0)
        volumes.append(before - cell.fill_ml)
    assert all(a > b for a, b in zip(volumes, volumes[1:])), volumes


def test_flow_magnitudes_near_the_papers():
    # PAPER.md: maple syrup ~2.6 ml/s peak near t ~ 2 s at 500 ml, settling near 0.4 ml/s;
    # horseradish ~0.5 ml/s. The simulator is a stand-in: a factor ~2 band around those.
    cell = SimCell(seed=0)
    cell.load_bottle("maple_syrup", 500.0)
    from sim.squeeze import FlowLiquid, profile_command, simulate_squeeze

    s = sauce("maple_syrup")
    t_cmd, d_cmd = profile_command(cell.squeeze_profile)
    out = simulate_squeeze(
        FlowLiquid(500.0, s.density_g_ml, 0.0, s.consistency_pa_sn, 1.0, 0.0, 1.0, 0.0, s.surface_tension_n_m),
        cell.bottle,
        t_cmd,
        d_cmd,
        np.random.default_rng(0),
    )
    q = out.flow_ml_s
    assert 1.5 < q.max() < 5.0
    assert 1.5 <= out.t_s[np.argmax(q)] <= 3.0
    settled = q[(out.t_s > 10) & (out.t_s < 16)].mean()
    assert 0.2 < settled < 0.8
    s = sauce("horseradish_sauce")
    out = simulate_squeeze(
        FlowLiquid(
            450.0,
            s.density_g_ml,
            s.yield_stress_pa,
            s.consistency_pa_sn,
            s.flow_index,
            s.thixotropy,
            s.thixotropy_time_s,
            0.2,
            s.surface_tension_n_m,
        ),
        cell.bottle,
        t_cmd,
        d_cmd,
        np.random.default_rng(0),
    )
    mean_q = out.flow_ml_s[(out.t_s > 3) & (out.t_s < 17)].mean()
    assert 0.2 < mean_q < 1.0


def test_fuller_bottle_gives_a_larger_static_torque():
    for name in ("water", "ketchup"):
        low = explore_once(name, 130.0).torque_nm[-1000:].mean()
        high = explore_once(name, 500.0).torque_nm[-1000:].mean()
        assert high < low < 0.0, (name, low, high)


def test_exploration_torque_magnitudes():
    # PAPER.md: torque starts near +0.1 N·m and settles at -0.3 to -0.5 N·m, set by the fill.
    for fill in (130.0, 500.0):
        torque = explore_once("maple_syrup", fill).torque_nm
        assert 0.05 < torque[:50].mean() < 0.15
        assert -0.6 < torque[-1000:].mean() < -0.25


def test_water_sloshes_in_the_feature_band_and_thick_sauce_does_not():
    def pause_spectrum(record):
        seg = record.torque_nm[(record.t_s >= 1.0)]
        seg = (seg - seg.mean()) * np.hanning(seg.size)
        amp = 2 * np.abs(np.fft.rfft(seg)) / np.hanning(seg.size).sum()
        return np.fft.rfftfreq(seg.size, 1e-3), amp

    f, amp_w = pause_spectrum(explore_once("water", 300.0))
    band = (f > 0.5) & (f < 2.5)
    peak = f[band][np.argmax(amp_w[band])]
    assert 0.9 < peak < 1.8  # lengthwise mode of a bottle on its side (PAPER.md)
    _, amp_s = pause_spectrum(explore_once("sour_cream", 300.0))
    assert amp_s[band].max() < 0.2 * amp_w[band].max()


def test_yield_stress_stops_relevelling_short():
    # A yield-stress liquid lying on its side stops re-levelling at a residual slope
    # tau_y/(rho g h) (PHYSICS_NOTES §4); the same liquid without yield stress (same K, n)
    # travels further, so its torque relaxes further; more yield stress, shorter travel.
    from sim.explore import LiquidState, simulate_exploration

    s = sauce("ketchup")
    kw = dict(radius_m=0.031, length_m=0.19, bottle_mass_kg=0.038)

    def relevelled(yield_stress_pa: float) -> tuple[float, float]:
        rec = simulate_exploration(
            LiquidState(250.0, s.density_g_ml, yield_stress_pa, s.consistency_pa_sn, s.flow_index),
            rng=np.random.default_rng(0),
            **kw,
        )
        after_turn = rec.torque_nm[(rec.t_s > 1.1) & (rec.t_s < 1.3)].mean()
        final = rec.torque_nm[-500:].mean()
        return final - after_turn, final

    travel, final = relevelled(s.yield_stress_pa)
    free_travel, free_final = relevelled(0.0)
    stiff_travel, _ = relevelled(3.0 * s.yield_stress_pa)
    # Residual offset 20 Pa * L²/(12 rho g h²) ~ 12 mm of 0.28 kg at g: ~0.03 N·m; half of it
    # leaves room for the creep that the regularised friction allows.
    assert final < free_final - 0.015
    assert 0.0 < stiff_travel < travel < free_travel


def test_widths_grow_with_volume_per_length():
    area = np.linspace(5.0, 60.0, 40)
    for s in SAUCES:
        bead = BeadLiquid.of_row(s)
        widths = bead_width_mm(area, 30.0, bead)
        assert np.all(np.diff(widths) > 0), s.name


def test_slower_drawing_gives_a_wider_line():
    s = sauce("sriracha")
    bead = BeadLiquid.of_row(s)
    t = np.linspace(0.0, 10.0, 1001)
    flow = np.full_like(t, 0.5)
    widths = []
    for speed in (10.0, 20.0):
        stroke = lay_stream(t, flow, speed * t, 0 * t, 0.05, np.random.default_rng(0))
        w = stroke_widths_mm(stroke, 40.0, bead)
        widths.append(np.median(w[20:-20]))
        # lambda = q / v: 0.5 ml/s at 10 mm/s = 0.5 ml/cm, along the middle of the line.
        assert np.median(stroke.volume_per_length_ml_cm[20:-20]) == pytest.approx(5.0 / speed, rel=0.02)
    assert widths[0] > widths[1] * 1.2


def test_same_seed_same_trial_other_seed_other_noise():
    a = explore_once("ketchup", 300.0, seed=4)
    b = explore_once("ketchup", 300.0, seed=4)
    c = explore_once("ketchup", 300.0, seed=5)
    np.testing.assert_array_equal(a.torque_nm, b.torque_nm)
    assert not np.array_equal(a.torque_nm, c.torque_nm)
    _, _, r1 = squeeze_once("ketchup", 300.0, seed=4)
    _, _, r2 = squeeze_once("ketchup", 300.0, seed=4)
    np.testing.assert_array_equal(r1.scale_mass_g, r2.scale_mass_g)


def test_batches_differ_between_seeds_but_not_within_one():
    assert SimCell(seed=1).batch_factors("ketchup") == SimCell(seed=1).batch_factors("ketchup")
    assert SimCell(seed=1).batch_factors("ketchup") != SimCell(seed=2).batch_factors("ketchup")


def test_geometry_limits():
    # Upright (theta = 0): the liquid fills the bottom f·L, so its centre is at f·L/2;
    # lying down: at L/2 whatever the fill. 0.5 mm: the point cloud's resolution.
    xi, _ = liquid_com_table(0.031, 0.19)
    assert xi[20, 0] == pytest.approx(0.5 * 0.19 / 2, abs=5e-4)
    assert xi[10, -1] == pytest.approx(0.19 / 2, abs=5e-4)
    assert stadium_area_loss_m2(0.062, 0.031) == 0.0
    assert stadium_area_loss_m2(0.0, 0.031) == pytest.approx(np.pi * 0.031**2)
