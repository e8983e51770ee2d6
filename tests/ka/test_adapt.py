"""Adapting between squeeze cycles (issue 15 §2): the flow-scale filter converges on a
simulated bottle whose flow the model got wrong, refuses corrupted weighings without
diverging, and the rest of a drawing is cut where the next cycle starts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ka.adapt import FlowScaleFilter, cycle_update, dispensed_ml, remaining_drawing
from ka.cell import Motion, Weighing
from ka.drawing import Drawing, DrawingStroke
from sim.cell import SimCell

TRUE_OVER_PREDICTED = 1.5  # the model predicts two thirds of what comes out


def _squeezes(sauce: str, cycles: int, seed: int = 0):
    """(true volume, weighing before, weighing after) of ``cycles`` squeezes of the fixed
    profile on a simulated bottle, ml and :class:`Weighing`."""
    cell = SimCell(seed=seed)
    cell.home()
    cell.load_bottle(sauce, 400.0)
    t, d = cell.world.profile_command(cell.squeeze_profile)
    motion = Motion(t, np.full(t.size, -150.0), np.zeros(t.size), np.full(t.size, 15.0), gripper_mm=d)
    before = cell.weigh_at_rest(1.0)
    out = []
    for _ in range(cycles):
        fill = cell._require_bottle().fill_ml
        cell.squeeze(motion)
        after = cell.weigh_at_rest(1.0)
        out.append((fill - cell._require_bottle().fill_ml, before, after))
        before = after
    return cell, out


@pytest.mark.parametrize("sauce", ["ketchup", "chocolate_syrup"])
def test_the_filter_finds_a_wrong_flow_scale_from_weighings(sauce):
    cell, cycles = _squeezes(sauce, 8)
    rho = cell.density_g_ml(sauce)
    filt = FlowScaleFilter()
    errors = []
    for i, (true_ml, before, after) in enumerate(cycles):
        predicted = true_ml / TRUE_OVER_PREDICTED * filt.scale  # the plan's volume at the current scale
        up = cycle_update(filt, i, sauce, predicted, before, after, rho, cell.bottle.mass_empty_g, 400.0)
        assert up.used, up.reason
        errors.append(abs(math.log(filt.scale / TRUE_OVER_PREDICTED)))
    # From 41 % off (log 0.405) to within 12 % after eight weighings (0.5 g drift each), and
    # closer at the end than after the first.
    assert errors[-1] < 0.12 and errors[-1] < errors[0]
    # The fill after the last cycle is the weighed one: within 1 % of the truth.
    assert up.fill_ml == pytest.approx(cell._require_bottle().fill_ml, rel=0.01)


def test_corrupted_weighings_leave_the_estimate_and_say_why():
    cell, cycles = _squeezes("ketchup", 6)
    rho = cell.density_g_ml("ketchup")
    filt = FlowScaleFilter()
    nan = Weighing(float("nan"), float("nan"), 500)
    saturated = Weighing(900.0, 0.5, 500, saturated=True)
    reasons = []
    for i, (true_ml, before, after) in enumerate(cycles):
        predicted = true_ml / TRUE_OVER_PREDICTED * filt.scale
        bad = {1: nan, 2: saturated, 3: Weighing(after.mass_g - 40.0, after.sem_g, 500)}.get(i)  # 3: a bump
        scale = filt.scale
        up = cycle_update(filt, i, "ketchup", predicted, before, bad or after, rho, cell.bottle.mass_empty_g, 400.0)
        if bad is not None:
            assert not up.used and up.scale_after == pytest.approx(scale) and up.reason
            assert math.isfinite(up.fill_ml) and up.fill_ml > 0
            reasons.append(up.reason)
    assert reasons[0] == reasons[1] == "no usable weighing" and "sd from the prediction" in reasons[2]
    # The good weighings around them still carry the scale towards the truth.
    assert abs(math.log(filt.scale / TRUE_OVER_PREDICTED)) < 0.25


def test_dispensed_volume_needs_two_usable_weighings():
    good = Weighing(500.0, 0.5, 500)
    assert dispensed_ml(good, Weighing(495.0, 0.5, 500), 1.25) == pytest.approx((4.0, math.hypot(0.5, 0.5) / 1.25))
    assert all(math.isnan(v) for v in dispensed_ml(good, Weighing(490.0, 0.5, 1, saturated=True), 1.2))
    assert all(math.isnan(v) for v in dispensed_ml(good, good, 0.0))


def test_the_rest_of_a_drawing_starts_where_the_next_cycle_does():
    zigzag = DrawingStroke(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), "ketchup", 8.0)
    second = DrawingStroke(np.array([[20.0, 0.0], [30.0, 0.0]]), "ketchup", 8.0)
    drawing = Drawing((zigzag, second))
    rest = remaining_drawing(drawing, 0, np.array([10.2, 4.0]))  # just off the second segment
    np.testing.assert_allclose(rest.strokes[0].xy_mm, [[10.0, 4.0], [10.0, 10.0]])
    assert rest.strokes[1] is second and rest.strokes[0].width_mm == 8.0
    # At a stroke's very end nothing is left of it.
    assert remaining_drawing(drawing, 0, np.array([10.0, 10.0])).strokes == (second,)


def test_weighing_at_rest_is_near_the_truth_and_leaves_the_cell_stream_alone():
    a, b = SimCell(seed=4), SimCell(seed=4)
    for c in (a, b):
        c.home()
        c.load_bottle("ketchup", 300.0)
    truth = a.bottle.mass_empty_g + 300.0 * a.density_g_ml("ketchup")
    w = [a.weigh_at_rest(1.0) for _ in range(20)]
    errs = np.array([x.mass_g - truth for x in w])
    assert np.all(np.abs(errs) < 4 * w[0].sem_g) and 0.3 < w[0].sem_g < 1.5 and w[0].samples == 500
    np.testing.assert_array_equal(a.explore().torque_nm, b.explore().torque_nm)
