"""Adapting between squeeze cycles (issue 15 §2): the flow-scale filter converges on a
simulated bottle whose flow the model got wrong, refuses corrupted weighings without
diverging, and the rest of a drawing is cut where the next cycle starts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ka.adapt import (
    CycleUpdate,
    ScaleFilter,
    TrendScaleFilter,
    arc_position_mm,
    cycle_update,
    dispensed_ml,
    drawing_between,
    new_width_filter,
    planned_stacking_scale,
    width_update,
)
from ka.cell import Motion, Weighing
from ka.curves import volume_per_length_at, width_at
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
    filt = ScaleFilter()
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
    filt = ScaleFilter()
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


def _steady_sauce_falling_model(cycles: int = 20):
    """Per cycle of a sauce that lets out 3 ml every cycle against a model whose squeeze falls
    15 % per cycle (hoisin on the simulated cell, docs/running.md): the cycle, the model's
    volume at scale 1 (ml), and the weighings before and after it."""
    mass_g = 600.0
    for i in range(cycles):
        before = Weighing(mass_g, 0.3, 500)
        mass_g -= 3.0
        yield i, 3.0 * 0.85**i, before, Weighing(mass_g, 0.3, 500)


def test_the_scale_follows_a_model_whose_flow_falls_with_the_fill_where_the_sauce_does_not():
    # The sauce lets out 3 ml every cycle; the model's squeeze falls 15 % per cycle as the
    # fill drops (hoisin on the simulated cell, docs/running.md): the ratio the scale holds
    # grows as fast. Told how much the model's own volume moved, the filter keeps within
    # about a cycle and a half of it (it holds no trend: 0.24 in log against a step of
    # 0.16); with the 5 % per cycle drift alone it falls further behind, to 0.55.
    def run(tell_the_model: bool) -> list[float]:
        filt, misses = ScaleFilter(), []
        for i, model_ml, before, after in _steady_sauce_falling_model():
            change = math.log(0.85) if tell_the_model and i > 0 else 0.0
            up = cycle_update(
                filt, i, "hoisin", model_ml * filt.scale, before, after, 1.0, 200.0, 400.0 - 3 * i, change
            )
            assert up.used, up.reason
            # The next cycle's plan, at the next cycle's fill: how far from the 3 ml out.
            misses.append(abs(math.log(0.85 ** (i + 1) * filt.scale)))
        return misses

    told, alone = run(True), run(False)
    assert max(told) < 0.25 and alone[-1] > 2 * told[-1]
    assert alone[-1] > alone[5] > told[5]  # alone, the miss grows


def test_the_trend_filter_learns_how_much_of_the_models_fill_dependence_is_real():
    # The same sauce and model as above. The trend filter learns that none of the model's
    # fall is the sauce's (g -> -1): after a few cycles its next-cycle miss is the weighing's
    # noise, where the level filter stays a cycle and a half behind.
    filt, misses = TrendScaleFilter(), []
    for i, model_ml, before, after in _steady_sauce_falling_model():
        m = math.log(model_ml)
        planned = model_ml * filt.scale_at(m)
        up = cycle_update(filt, i, "hoisin", planned, before, after, 1.0, 200.0, 400.0 - 3 * i, model_log_volume=m)
        assert up.used, up.reason
        assert up.scale_before == pytest.approx(planned / model_ml)
        next_ml = 3.0 * 0.85 ** (i + 1)
        misses.append(abs(math.log(next_ml * filt.scale_at(math.log(next_ml)) / 3.0)))
    assert max(misses[5:]) < 0.03 and misses[-1] < 0.01, misses  # the level filter: 0.24
    assert filt.mean[1] == pytest.approx(-1.0, abs=0.05)
    # A bump is still refused, and leaves the estimate.
    mean = filt.mean.copy()
    used, reason = filt.update(3.0 * 0.85**20, 30.0, 0.3, math.log(3.0 * 0.85**20))
    assert not used and "sd from the prediction" in reason and np.array_equal(filt.mean, mean)


def test_the_trend_filter_where_the_model_is_right_is_the_level_filter():
    # A model whose fill dependence is the sauce's, 30 % low: the trend stays near 0 and the
    # scale converges to 1 / 0.7 as the level filter's does.
    filt, mass_g = TrendScaleFilter(), 600.0
    for i in range(12):
        true_ml = 3.0 * 0.97**i
        model_ml = 0.7 * true_ml
        before, after = Weighing(mass_g, 0.3, 500), Weighing(mass_g - true_ml, 0.3, 500)
        mass_g -= true_ml
        m = math.log(model_ml)
        cycle_update(filt, i, "x", model_ml * filt.scale_at(m), before, after, 1.0, 200.0, 400.0, model_log_volume=m)
    assert abs(filt.mean[1]) < 0.3
    assert filt.scale == pytest.approx(1 / 0.7, rel=0.05)


def test_a_volume_under_the_floor_at_scale_one_is_used_when_the_scale_expects_more():
    # The model at scale 1 expects 0.2 ml (under MIN_VOLUME_ML), the scale 10 of the cycles
    # before: 2 ml are expected, 2.5 ml weighed, and the weighing is used.
    filt = ScaleFilter(log_scale=math.log(10.0), log_var=0.01)
    used, reason = filt.update(0.2, 2.5, 0.3)
    assert used, reason
    assert filt.scale > 10.0
    # Nothing expected and nothing weighed: not used, and said why.
    used, reason = ScaleFilter().update(0.2, 0.1, 0.3)
    assert not used and "less than 0.3 ml" in reason


def test_dispensed_volume_needs_two_usable_weighings():
    good = Weighing(500.0, 0.5, 500)
    assert dispensed_ml(good, Weighing(495.0, 0.5, 500), 1.25) == pytest.approx((4.0, math.hypot(0.5, 0.5) / 1.25))
    assert all(math.isnan(v) for v in dispensed_ml(good, Weighing(490.0, 0.5, 1, saturated=True), 1.2))
    assert all(math.isnan(v) for v in dispensed_ml(good, good, 0.0))


def test_the_rest_of_a_drawing_starts_where_the_next_cycle_does():
    zigzag = DrawingStroke(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), "ketchup", 8.0)
    second = DrawingStroke(np.array([[20.0, 0.0], [30.0, 0.0]]), "ketchup", 8.0)
    drawing = Drawing((zigzag, second))
    rest, first = drawing_between(drawing, 0, np.array([10.2, 4.0]))  # just off the second segment
    np.testing.assert_allclose(rest.strokes[0].xy_mm, [[10.0, 4.0], [10.0, 10.0]])
    assert rest.strokes[1] is second and rest.strokes[0].width_mm == 8.0 and first == 0
    # At a stroke's very end nothing is left of it: the rest begins with the next stroke.
    rest, first = drawing_between(drawing, 0, np.array([10.0, 10.0]))
    assert rest.strokes == (second,) and first == 1


def test_a_stretch_between_two_points_of_a_drawing():
    zigzag = DrawingStroke(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), "ketchup", 8.0)
    middle = DrawingStroke(np.array([[12.0, 0.0], [12.0, 5.0]]), "ketchup", 8.0)
    last = DrawingStroke(np.array([[20.0, 0.0], [30.0, 0.0]]), "ketchup", 8.0)
    drawing = Drawing((zigzag, middle, last))
    assert arc_position_mm(drawing, 0, np.array([10.1, 4.0])) == pytest.approx(14.0)
    # On one stroke: from 4 mm along its first segment to 3 mm up its second.
    part, first = drawing_between(drawing, 0, np.array([4.0, 0.0]), (0, np.array([10.0, 3.0])))
    assert first == 0 and len(part.strokes) == 1
    np.testing.assert_allclose(part.strokes[0].xy_mm, [[4.0, 0.0], [10.0, 0.0], [10.0, 3.0]])
    # Across strokes: the end of the first, the whole middle one, the start of the last.
    part, first = drawing_between(drawing, 0, np.array([10.0, 6.0]), (2, np.array([25.0, 0.0])))
    assert first == 0 and part.strokes[1] is middle
    np.testing.assert_allclose(part.strokes[0].xy_mm, [[10.0, 6.0], [10.0, 10.0]])
    np.testing.assert_allclose(part.strokes[2].xy_mm, [[20.0, 0.0], [25.0, 0.0]])
    # Up to the very start of a stroke: nothing of it.
    part, _ = drawing_between(drawing, 0, np.array([10.0, 6.0]), (2, np.array([20.0, 0.0])))
    assert len(part.strokes) == 2 and part.strokes[1] is middle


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


# -- the stacking scale from the widths read ---------------------------------------------------

WIDTHS_MM = np.linspace(5.0, 20.0, 10)
PREDICTED_ML_CM = 0.004 * WIDTHS_MM**1.5  # a bead law's shape, ml/cm
TRUE_OVER_PREDICTED_STACKING = 1.6


def _weighed(cycle: int, ratio: float = 1.0) -> CycleUpdate:
    """A cycle's weighing that found ``ratio`` times its predicted 5 ml."""
    return CycleUpdate(cycle, "s", 5.0, 5.0 * ratio, 0.05, 1.0, 1.0, 300.0, True)


def _read_width_mm(filt, planned_mm: float, laid_over_planned: float, rng) -> float:
    """The width a cycle planned at ``planned_mm`` with ``filt``'s scale draws on a sauce whose
    true curve is TRUE_OVER_PREDICTED_STACKING times the predicted one, when its line's middle
    got ``laid_over_planned`` times the planned volume per length, read with 3 % error."""
    laid = laid_over_planned * filt.scale * float(volume_per_length_at(planned_mm, WIDTHS_MM, PREDICTED_ML_CM))
    true = width_at(laid, WIDTHS_MM, TRUE_OVER_PREDICTED_STACKING * PREDICTED_ML_CM, extrapolate=True)
    return float(true) * (1.0 + 0.03 * rng.standard_normal())


def test_the_widths_read_bring_the_line_to_its_width():
    rng = np.random.default_rng(0)
    filt = new_width_filter(1.0, "speed")
    for cycle in range(8):
        read = _read_width_mm(filt, 10.0, 1.0, rng)
        up = width_update(filt, cycle, "s", WIDTHS_MM, PREDICTED_ML_CM, 10.0, read, _weighed(cycle))
        assert up.used, up.reason
    # 47 % off (log 0.47) at the start, within 6 % after eight cycles read with 3 % errors.
    assert abs(math.log(filt.scale / TRUE_OVER_PREDICTED_STACKING)) < 0.06
    # A line whose middle gets 20 % more than planned (the flow's miss in its window) reads
    # as a curve 20 % lower: the scale brings that line to its width too.
    for cycle in range(8, 20):
        width_update(
            filt,
            cycle,
            "s",
            WIDTHS_MM,
            PREDICTED_ML_CM,
            10.0,
            _read_width_mm(filt, 10.0, 1.2, rng),
            _weighed(cycle, 1.2),
        )
    assert abs(math.log(filt.scale / (TRUE_OVER_PREDICTED_STACKING / 1.2))) < 0.06
    final = _read_width_mm(filt, 10.0, 1.2, np.random.default_rng(5))
    assert final == pytest.approx(10.0, rel=0.1)


def test_width_readings_that_say_nothing_leave_the_stacking_scale():
    rng = np.random.default_rng(1)
    filt = new_width_filter(1.0, "speed")
    for cycle in range(3):
        width_update(
            filt, cycle, "s", WIDTHS_MM, PREDICTED_ML_CM, 10.0, _read_width_mm(filt, 10.0, 1.0, rng), _weighed(cycle)
        )
    scale = filt.scale
    nothing = width_update(filt, 3, "s", WIDTHS_MM, PREDICTED_ML_CM, 10.0, math.nan, _weighed(3))
    misread = width_update(filt, 4, "s", WIDTHS_MM, PREDICTED_ML_CM, 10.0, 60.0, _weighed(4))  # a smear
    # A cycle that let out a sixth of its volume (a plug held it back) drew a thin line: that
    # says nothing of how the sauce stacks.
    held_back = _read_width_mm(filt, 10.0, 1 / 6, rng)
    plug = width_update(filt, 5, "s", WIDTHS_MM, PREDICTED_ML_CM, 10.0, held_back, _weighed(5, 1 / 6))
    assert nothing.reason == "no width read" and "sd from the prediction" in misread.reason
    assert plug.reason == "the cycle let out 0.17 of its predicted volume"
    assert not (nothing.used or misread.used or plug.used)
    assert filt.scale == pytest.approx(scale)
    assert nothing.to_json()["read_width_mm"] is None  # JSON: null, not NaN


def test_a_flow_miss_the_weighing_corrects_is_not_corrected_twice():
    # A cycle planned with the predicted curves (k = 1, s = 1) let out 0.75 of its flow: its
    # line, on a sauce whose stacking curve is the predicted one, came out laid with 0.75 of
    # the planned volume per length, and the weighing's filter took the flow scale to 0.75.
    laid = 0.75 * float(volume_per_length_at(10.0, WIDTHS_MM, PREDICTED_ML_CM))
    read = float(width_at(laid, WIDTHS_MM, PREDICTED_ML_CM))
    weighed = CycleUpdate(0, "s", 5.0, 3.75, 0.05, 1.0, 0.75, 300.0, True)
    flow = ScaleFilter(log_scale=math.log(0.75))
    planned = {}
    for form in ("speed", "line"):
        filt = new_width_filter(weighed.scale_before, form)
        up = width_update(filt, 0, "s", WIDTHS_MM, PREDICTED_ML_CM, 10.0, read, weighed, form)
        assert up.used
        planned[form] = planned_stacking_scale(filt, flow, form)
        assert up.scale_after == pytest.approx(planned[form])
    # The widths set the speed: the next cycle moves at 0.75 of the first's and lays the
    # planned volume per length, the stacking curve left within 10 % of the prediction...
    assert planned["speed"] == pytest.approx(1.0, abs=0.1)
    # ... where a stacking scale of its own would add the same correction to the flow's.
    assert planned["line"] > 1.25
