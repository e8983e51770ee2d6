"""The planner: cycles on a cell, splitting, fill tracking, refused inputs and whole drawings.

The cycle's timing is tested in ``test_timing.py``, cycle breaks in ``test_paths.py`` and
the plan's JSON and file in ``test_plan.py``."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ka.cellconfig import CellConfig, Limits
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, flow_at, width_at
from ka.plan import PlanError, read_plan, write_plan
from ka.planner import WIDTH_TOLERANCE_MM, SauceCurves, plan_drawing, plan_line
from ka.timing import START_VOLUME_ML

CELL = CellConfig()
# A cell whose acceleration limit never binds: the schedule is then v = 10 q / λ exactly.
STIFF = dataclasses.replace(CELL, limits=dataclasses.replace(Limits(), accel_mm_s2=1e7))
DT_S = 0.01


def smooth_flow(peak_ml_s: float = 1.2) -> np.ndarray:
    """A squeeze-like flow curve on FLOW_T_S: rises over ~2 s, then decays slowly. ml/s [18]."""
    return peak_ml_s * (1.0 - np.exp(-FLOW_T_S / 0.8)) * np.exp(-FLOW_T_S / 30.0)


def curves(peak_ml_s: float = 1.2, fill_ml: float | None = 400.0) -> SauceCurves:
    # λ(w) = 0.0015 w² + 0.01 w: 0.09 ml/cm at 5 mm, 0.8 at 20 mm (the stacking streams' range).
    w = STACKING_WIDTHS_MM
    return SauceCurves(FLOW_T_S, smooth_flow(peak_ml_s), w, 0.0015 * w**2 + 0.01 * w, fill_ml=fill_ml)


# -- cycles on the cell -------------------------------------------------------------------


@pytest.mark.parametrize("peak_ml_s, width_mm", [(1.2, 10.0), (4.0, 5.0), (0.3, 20.0)])
def test_schedule_respects_speed_and_acceleration_limits(peak_ml_s, width_mm):
    c = curves(peak_ml_s)
    plan = plan_line(c, CELL, length_mm=200.0, width_mm=width_mm, sauce="s")
    for s in plan.strokes:
        assert np.max(s.speed_mm_s) <= CELL.limits.speed_mm_s + 1e-9
        assert np.max(np.abs(np.diff(s.speed_mm_s))) <= CELL.limits.accel_mm_s2 * DT_S + 1e-6
        # The same from the positions alone, as a safety check on the samples would see them.
        step = np.hypot(np.diff(s.x_mm), np.diff(s.y_mm)) / DT_S
        assert np.max(step) <= CELL.limits.speed_mm_s + 1e-6
        assert np.max(np.abs(np.diff(step))) / DT_S <= CELL.limits.accel_mm_s2 + 1e-3


def test_speed_clipping_is_reported_with_the_resulting_width():
    c = curves(peak_ml_s=4.0)  # 4 ml/s at 5 mm (0.0875 ml/cm) wants ~450 mm/s
    plan = plan_line(c, CELL, length_mm=200.0, width_mm=5.0, sauce="s")
    warns = [w for s in plan.strokes for w in s.warnings]
    assert any("clipped at the cell's 250 mm/s" in w for w in warns)
    s = plan.strokes[0]
    # Where clipped, the laid width is the width of 10 q / 250 mm/s.
    i = int(np.flatnonzero(s.speed_mm_s >= 250.0 - 1e-9)[-1])  # the last, most clipped sample
    t = s.t_s[i]
    q = flow_at(t, FLOW_T_S, c.flow_ml_s)
    expected = width_at(10 * q / 250.0, c.widths_mm, c.stacking_ml_cm)
    assert s.predicted_width_mm[i] == pytest.approx(float(expected), rel=0.02)
    assert s.predicted_width_mm[i] > 5.0 + 0.5
    assert plan.warnings and plan.warnings[0].startswith("stroke 0 (drawing stroke 0, cycle 0): ")


def test_reachable_width_gives_no_warning_and_predicts_the_target():
    plan = plan_line(curves(), CELL, length_mm=100.0, width_mm=10.0, sauce="s")
    s = plan.strokes[0]
    assert plan.warnings == []
    along = s.x_mm + 50.0  # the line runs along x from -50 to 50 mm
    # More than one width (10 mm) from the ends the laid volume per length is exactly λ(w);
    # nearer, the start from rest and the braking move it, but within the 0.5 mm tolerance.
    inner = (along > 10.0) & (along < 90.0)
    np.testing.assert_allclose(s.predicted_width_mm[inner], 10.0, atol=1e-6)
    assert np.max(np.abs(s.predicted_width_mm - 10.0)) < WIDTH_TOLERANCE_MM


# -- splitting ----------------------------------------------------------------------------


def test_long_line_is_split_into_cycles_each_within_its_squeeze():
    c = curves(peak_ml_s=0.25)  # slow: one squeeze covers ~60 mm at 12 mm
    plan = plan_line(c, CELL, length_mm=230.0, width_mm=12.0, sauce="s")
    assert len(plan.strokes) >= 3
    duration = CELL.squeeze_profile.duration_s
    for s in plan.strokes:
        assert s.t_stop_s <= duration + 1e-9
        assert s.gripper_mm[0] == CELL.squeeze_profile.gripper_mm[0] and s.gripper_mm[-1] == CELL.gripper.open_mm
    assert sum(s.length_mm for s in plan.strokes) == pytest.approx(230.0, abs=1e-6)
    # Consecutive cycles continue where the last stopped; a travel move lifts and lowers between.
    assert len(plan.travel) == len(plan.strokes) - 1
    for i, (a, b) in enumerate(zip(plan.strokes, plan.strokes[1:])):
        assert (a.x_mm[-1], a.y_mm[-1]) == pytest.approx((b.x_mm[0], b.y_mm[0]), abs=1e-9)
        m = plan.travel[i]
        assert m.after_stroke == i and m.z_mm.max() == CELL.travel_height_mm
        assert m.z_mm[0] == m.z_mm[-1] == CELL.nozzle_height_mm
        assert b.part == a.part + 1 and b.source_stroke == 0
    # Balanced: no tiny last cycle.
    lengths = [s.length_mm for s in plan.strokes]
    assert min(lengths) > 0.4 * max(lengths)


# -- fill tracking ------------------------------------------------------------------------


def test_fill_tracking_lowers_the_fill_and_repredicts_the_flow():
    c = curves(peak_ml_s=0.25, fill_ml=300.0)
    asked = []

    def flow_for_fill(fill_ml: float) -> np.ndarray:
        asked.append(fill_ml)
        return smooth_flow(0.25 * fill_ml / 300.0)  # less flow as it empties

    plan = plan_line(c, CELL, length_mm=230.0, width_mm=12.0, sauce="s", flow_for_fill=flow_for_fill)
    fills = [s.fill_before_ml for s in plan.strokes]
    assert fills[0] == 300.0
    for a, b in zip(plan.strokes, plan.strokes[1:]):
        assert b.fill_before_ml == pytest.approx(a.fill_before_ml - a.dispensed_ml)
        assert a.dispensed_ml > START_VOLUME_ML
    assert asked[: len(fills) - 1] == pytest.approx(fills[1:])


def test_running_out_of_sauce_says_what_the_drawing_needs_and_what_the_bottle_holds():
    # 230 mm at 12 mm in three cycles of ~2.6 ml each (7.9 ml in all, start blobs included):
    # a 6 ml bottle has 0.76 ml left for the third. With fill tracking the curves' fill falls
    # with each cycle; the message must still name the bottle's 6 ml, not what is left.
    full = plan_line(curves(0.25, fill_ml=None), CELL, length_mm=230.0, width_mm=12.0, sauce="s")
    need_ml = sum(s.dispensed_ml for s in full.strokes)
    for flow_for_fill in (None, lambda fill_ml: smooth_flow(0.25)):
        with pytest.raises(PlanError) as exc:
            plan_line(
                curves(0.25, fill_ml=6.0), CELL, length_mm=230.0, width_mm=12.0, sauce="s", flow_for_fill=flow_for_fill
            )
        message = str(exc.value)
        found = re.fullmatch(
            r"the drawing needs about (\d+\.\d\d) ml of s but the bottle holds 6 ml: (\d\.\d\d) ml are left at "
            r"cycle 2 of drawing stroke 0, with (\d+) of the 230 mm to draw in s still ahead; "
            r"draw less or refill the bottle",
            message,
        )
        assert found, message
        # The estimate rests on the volume per path of the cycles so far, which here is the whole story.
        assert float(found[1]) == pytest.approx(need_ml, rel=0.01)
        left_ml = 6.0 - full.strokes[0].dispensed_ml - full.strokes[1].dispensed_ml
        assert float(found[2]) == pytest.approx(left_ml, abs=0.01)
        assert int(found[3]) == round(full.strokes[2].length_mm)


# -- bad input ----------------------------------------------------------------------------


def test_width_outside_the_range_is_refused_unless_allowed():
    with pytest.raises(PlanError) as exc:
        plan_line(curves(), CELL, length_mm=100.0, width_mm=30.0, sauce="ketchup")
    assert str(exc.value) == (
        "width 30 mm is outside the model's range 5–20 mm for ketchup; pass "
        "--allow-extrapolation or choose a width inside it"
    )
    plan = plan_line(curves(), CELL, length_mm=100.0, width_mm=22.0, sauce="ketchup", allow_extrapolation=True)
    assert any("outside the stacking curve's 5–20 mm" in w for w in plan.warnings)


@pytest.mark.parametrize("width_mm", [0.0, -5.0, math.nan, math.inf])
def test_width_that_is_not_positive_is_refused_as_a_width(width_mm):
    # Even with extrapolation allowed: the stacking curve's linear extension would give a
    # negative or undefined volume per length, which means nothing to the user.
    with pytest.raises(PlanError) as exc:
        plan_line(curves(), CELL, length_mm=100.0, width_mm=width_mm, sauce="s", allow_extrapolation=True)
    assert str(exc.value) == f"stroke width must be > 0 mm, got {width_mm:g}; pass a positive, finite --width-mm"
    from ka.drawing import Drawing

    with pytest.raises(PlanError) as exc:
        plan_drawing(Drawing((_square(50.0, width=width_mm),)), {"s": curves()}, CELL, allow_extrapolation=True)
    assert str(exc.value) == (
        f"drawing stroke 0: stroke width must be > 0 mm, got {width_mm:g}; "
        f"give the stroke a positive stroke-width or pass --width-mm"
    )
    with pytest.raises(PlanError) as exc:
        plan_drawing(Drawing((_square(50.0, width=10.0),)), {"s": curves()}, CELL, width_mm=width_mm)
    assert str(exc.value) == f"stroke width must be > 0 mm, got {width_mm:g}; pass a positive, finite --width-mm"


def test_width_too_narrow_for_the_extended_stacking_curve_is_refused():
    # λ(w) = 0.0015 w² + 0.01 w, extended below 5 mm along its first segment's secant
    # (0.0275 ml/cm per mm), reaches 0 at 5 − 0.0875 / 0.0275 = 1.8 mm.
    with pytest.raises(PlanError) as exc:
        plan_line(curves(), CELL, length_mm=100.0, width_mm=1.0, sauce="s", allow_extrapolation=True)
    assert str(exc.value) == (
        "width 1 mm is too narrow for s: the model's stacking curve, extended below 5 mm, lays no sauce "
        "under 1.8 mm; choose a width inside 5–20 mm"
    )
    plan = plan_line(curves(), CELL, length_mm=100.0, width_mm=3.0, sauce="s", allow_extrapolation=True)
    assert any("outside the stacking curve's 5–20 mm" in w for w in plan.warnings)


def test_line_that_does_not_fit_the_plate():
    with pytest.raises(PlanError, match="a 300 mm line .* does not fit the plate"):
        plan_line(curves(), CELL, length_mm=300.0, width_mm=10.0, sauce="s")


def test_no_flow_is_an_error():
    c = dataclasses.replace(curves(), flow_ml_s=np.zeros(18))
    with pytest.raises(PlanError, match="covers only 0.0 mm per squeeze"):
        plan_line(c, CELL, length_mm=100.0, width_mm=10.0, sauce="s")


def test_curves_must_be_invertible():
    with pytest.raises(PlanError, match="stacking curve must be positive and increase strictly"):
        SauceCurves(FLOW_T_S, smooth_flow(), STACKING_WIDTHS_MM, np.full(10, 0.2))


# -- properties ---------------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(
    length=st.floats(5.0, 230.0), width=st.floats(5.0, 20.0), angle=st.floats(-180.0, 180.0), peak=st.floats(0.2, 5.0)
)
def test_every_line_sample_is_inside_plate_and_workspace(length, width, angle, peak):
    plan = plan_line(curves(peak), CELL, length_mm=length, width_mm=width, sauce="s", angle_deg=angle)
    for s in plan.strokes:
        assert np.all(CELL.plate.contains(s.x_mm, s.y_mm))
        assert np.all(CELL.limits.inside(s.x_mm, s.y_mm, s.z_mm))
        assert np.max(s.speed_mm_s) <= CELL.limits.speed_mm_s + 1e-9
    for m in plan.travel:
        assert np.all(CELL.limits.inside(m.x_mm, m.y_mm, m.z_mm))
    assert sum(s.length_mm for s in plan.strokes) == pytest.approx(length, abs=1e-6)


# -- drawings -----------------------------------------------------------------------------


def _square(side_mm: float, centre=(0.0, 0.0), sauce: str | None = None, width: float | None = None):
    from ka.drawing import DrawingStroke

    h = side_mm / 2
    xy = np.array([[-h, -h], [h, -h], [h, h], [-h, h], [-h, -h]]) + centre
    return DrawingStroke(xy, sauce=sauce, width_mm=width)


def test_plan_drawing_two_sauces_with_separate_fills():
    from ka.drawing import Drawing

    d = Drawing((_square(120.0, sauce="ketchup", width=10.0), _square(40.0, (30, 30), sauce="mustard", width=8.0)))
    # 0.3 ml/s covers ~140 mm per squeeze at 10 mm: more than a side, less than two.
    c = {"ketchup": curves(0.3, fill_ml=300.0), "mustard": curves(1.0, fill_ml=200.0)}
    plan = plan_drawing(d, c, CELL)
    first = [s for s in plan.strokes if s.source_stroke == 0]
    second = [s for s in plan.strokes if s.source_stroke == 1]
    assert {s.sauce for s in first} == {"ketchup"} and {s.sauce for s in second} == {"mustard"}
    assert len(first) == 4 and len(second) == 1  # the fewest cycles: ceil(480 / ~140)
    assert second[0].fill_before_ml == 200.0  # its own bottle, untouched by the ketchup
    # The 480 mm square splits at its corners (x or y = ±60 mm at every break).
    for s in first[1:]:
        assert np.isclose(abs(s.x_mm[0]), 60.0) and np.isclose(abs(s.y_mm[0]), 60.0)
    assert sum(s.length_mm for s in first) == pytest.approx(480.0, abs=1e-6)
    assert len(plan.travel) == len(plan.strokes) - 1


def test_planning_ahead_gives_the_whole_plans_first_cycles_as_they_are_there():
    from ka.drawing import Drawing
    from ka.planner import plan_drawing_ahead

    d = Drawing((_square(120.0, sauce="ketchup", width=10.0), _square(40.0, (30, 30), sauce="mustard", width=8.0)))
    c = {"ketchup": curves(0.3, fill_ml=300.0), "mustard": curves(1.0, fill_ml=200.0)}
    fff = {"ketchup": lambda fill: smooth_flow(0.3 * fill / 300.0), "mustard": lambda fill: smooth_flow(fill / 200.0)}
    whole = plan_drawing(d, c, CELL, flow_for_fill=fff).strokes  # 4 ketchup cycles, 1 mustard
    for n in (1, 3, 4, 5, 9):
        ahead, complete = plan_drawing_ahead(d, c, CELL, max_cycles=n, flow_for_fill=fff)
        assert len(ahead) == min(n, len(whole)) and complete == (n >= len(whole))
        for a, b in zip(ahead, whole):  # the fill each left the next with included
            for key in ("t_s", "x_mm", "y_mm", "gripper_mm", "predicted_width_mm"):
                np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
            assert (a.fill_before_ml, a.part, a.source_stroke) == (b.fill_before_ml, b.part, b.source_stroke)
    with pytest.raises(ValueError, match="max_cycles must be >= 1"):
        plan_drawing_ahead(d, c, CELL, max_cycles=0)


def test_a_stroke_the_planner_cannot_advance_along_is_refused_not_planned_for_ever(monkeypatch):
    import ka.planner

    real = ka.planner.corner_limited_schedule

    def stuck(*args, **kwargs):  # a cycle that gets nowhere (and then 0.01 mm: nearly nowhere)
        schedule, pos = real(*args, **kwargs)
        s = np.minimum(schedule.s_mm, stuck.mm)
        return dataclasses.replace(schedule, s_mm=s), pos

    monkeypatch.setattr(ka.planner, "corner_limited_schedule", stuck)
    # Without fill tracking nothing else ends it (with it, the bottle runs out first).
    for mm, at in ((0.0, "0.0"), (0.01, "4.1")):
        stuck.mm = mm
        with pytest.raises(PlanError, match=f"drawing stroke 0: a squeeze cycle cannot get past {at} of its 120.0 mm"):
            plan_line(curves(fill_ml=None), CELL, length_mm=120.0, width_mm=10.0, sauce="ketchup")


def test_plan_drawing_errors():
    from ka.drawing import Drawing

    c = {"ketchup": curves(), "mustard": curves()}
    with pytest.raises(PlanError) as exc:
        plan_drawing(Drawing((_square(50.0, sauce="ketchup", width=25.0),)), c, CELL)
    assert str(exc.value) == (
        "drawing stroke 0: width 25 mm is outside the model's range 5–20 mm for ketchup; "
        "pass --allow-extrapolation or choose a width inside it"
    )
    with pytest.raises(
        PlanError, match="drawing stroke 0 uses sauce 'mayo' but there are curves only for ketchup, mustard"
    ):
        plan_drawing(Drawing((_square(50.0, sauce="mayo", width=10.0),)), c, CELL)
    with pytest.raises(PlanError, match="drawing stroke 0 has no width; pass --width-mm"):
        plan_drawing(Drawing((_square(50.0, sauce="ketchup"),)), c, CELL)
    with pytest.raises(PlanError) as exc:
        plan_drawing(Drawing((_square(50.0, width=10.0),)), c, CELL)
    assert str(exc.value) == (
        "drawing stroke 0 has no sauce and 2 sauces are given; map its colour to a sauce "
        "(--sauces 'COLOUR=SAUCE,…') or give a default sauce"
    )
    with pytest.raises(PlanError) as exc:
        plan_drawing(Drawing((_square(250.0, sauce="ketchup"),)), c, CELL, width_mm=10.0)
    assert str(exc.value) == (
        "drawing stroke 0 does not fit the plate's drawable area; place the drawing on the plate "
        "(a smaller --scale or another --offset-mm)"
    )
    # One sauce: strokes without one take it; --width-mm sets every width.
    plan = plan_drawing(Drawing((_square(50.0),)), {"ketchup": curves()}, CELL, width_mm=12.0)
    assert plan.strokes[0].sauce == "ketchup" and plan.strokes[0].target_width_mm == 12.0


@st.composite
def drawings(draw):
    from ka.drawing import Drawing, DrawingStroke

    strokes = []
    for _ in range(draw(st.integers(1, 4))):
        n = draw(st.integers(2, 12))
        r = draw(st.lists(st.floats(0.0, 118.0), min_size=n, max_size=n))
        a = draw(st.lists(st.floats(-np.pi, np.pi), min_size=n, max_size=n))
        xy = np.stack([np.array(r) * np.cos(a), np.array(r) * np.sin(a)], -1)
        if np.sum(np.hypot(*np.diff(xy, axis=0).T)) < 1.0:
            xy = np.array([[0.0, 0.0], [10.0, 0.0]])
        strokes.append(DrawingStroke(xy, width_mm=draw(st.floats(5.0, 20.0))))
    return Drawing(tuple(strokes))


@settings(max_examples=20, deadline=None)
@given(d=drawings(), peak=st.floats(0.2, 4.0))
def test_every_drawing_sample_is_inside_and_every_cycle_within_its_squeeze(d, peak):
    plan = plan_drawing(d, {"s": curves(peak, fill_ml=None)}, CELL)
    duration = CELL.squeeze_profile.duration_s
    for s in plan.strokes:
        assert np.all(CELL.plate.contains(s.x_mm, s.y_mm))
        assert np.all(CELL.limits.inside(s.x_mm, s.y_mm, s.z_mm))
        assert s.t_stop_s <= duration + 1e-9
        assert np.max(np.abs(np.diff(s.speed_mm_s))) <= CELL.limits.accel_mm_s2 * DT_S + 1e-6
        # Corners too: the acceleration the arm sees from the sampled positions (second
        # differences, as the runner's safety check reads it) stays within the limit.
        pos = np.stack([s.x_mm, s.y_mm], -1)
        accel = np.linalg.norm(np.diff(pos, 2, axis=0), axis=1) / DT_S**2
        assert accel.max() <= CELL.limits.accel_mm_s2 * (1.0 + 1e-6)
    for m in plan.travel:
        assert np.all(CELL.limits.inside(m.x_mm, m.y_mm, m.z_mm))
    for i, stroke in enumerate(d.strokes):
        parts = [s for s in plan.strokes if s.source_stroke == i]
        # Every sample lies on the drawn polyline; the cycles run from its start to its end,
        # each taking up where the last stopped. (Chords between samples cut a corner by
        # up to speed·dt / 2, so their summed length is not compared with the path's.)
        pts = np.concatenate([np.stack([s.x_mm, s.y_mm], -1) for s in parts])
        assert np.max(_distance_to_polyline(pts, stroke.xy_mm)) < 1e-6
        np.testing.assert_allclose(pts[0], stroke.xy_mm[0], atol=1e-9)
        np.testing.assert_allclose(pts[-1], stroke.xy_mm[-1], atol=1e-6)
        _assert_cycles_join(parts)


def _assert_cycles_join(parts) -> None:
    """Each cycle starts where the last stopped, within a nanometre: the same tolerance as the
    samples' distance to the polyline (a cut on a cusp of a nanometre-long segment is read
    from the two cycles' sides in floating point, e.g. 2.7e-8 mm apart below)."""
    for a, b in zip(parts, parts[1:]):
        np.testing.assert_allclose([a.x_mm[-1], a.y_mm[-1]], [b.x_mm[0], b.y_mm[0]], atol=1e-6)


def test_cycles_join_at_a_cusp_of_a_nanometre_long_segment():
    # Found by the property test above: 14 mm out, back to 6e-8 mm from the start, then 63 mm.
    from ka.drawing import Drawing, DrawingStroke

    xy = np.array([[0, 0]] * 5 + [[14, 0], [3.22045270e-08, 5.01555791e-08], [0, 0], [63, 0]], float)
    plan = plan_drawing(Drawing((DrawingStroke(xy, width_mm=18.0),)), {"s": curves(0.5, fill_ml=None)}, CELL)
    assert len(plan.strokes) == 2
    _assert_cycles_join(plan.strokes)
    pts = np.concatenate([np.stack([s.x_mm, s.y_mm], -1) for s in plan.strokes])
    assert np.max(_distance_to_polyline(pts, xy)) < 1e-6


def _distance_to_polyline(pts: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Distance of each point [Q, 2] to the nearest segment of a polyline [P, 2], mm. [Q]."""
    a, b = xy[:-1], xy[1:]
    d = b - a
    t = np.clip(np.einsum("qsk,sk->qs", pts[:, None] - a, d) / np.maximum(np.sum(d * d, -1), 1e-300), 0, 1)
    closest = a + t[..., None] * d
    return np.min(np.hypot(*(pts[:, None] - closest).transpose(2, 0, 1)), axis=1)


def test_drawing_file_pipeline_plans_the_examples(tmp_path):
    from pathlib import Path

    from ka.planner import plan_drawing_file

    drawings = Path(__file__).resolve().parents[2] / "data" / "drawings"
    c = {"ketchup": curves(1.0), "chocolate_syrup": curves(0.6)}
    plan = plan_drawing_file(
        drawings / "two_sauce.svg", c, CELL, colour_to_sauce={"#d62828": "ketchup", "#5c3317": "chocolate_syrup"}
    )
    assert [s.sauce for s in plan.strokes] == sorted(
        (s.sauce for s in plan.strokes), key=["ketchup", "chocolate_syrup"].index
    )  # one bottle change
    write_plan(plan, tmp_path / "p.json")
    assert len(read_plan(tmp_path / "p.json").strokes) == len(plan.strokes)
    # Too large a scale: the placement error, and nothing written.
    from ka.drawing import DrawingError

    with pytest.raises(DrawingError, match="does not fit the plate at scale 5"):
        plan_drawing_file(drawings / "heart.svg", {"ketchup": curves()}, CELL, scale=5.0)


def test_a_stacking_scale_plans_the_same_width_with_that_much_more_sauce_per_length():
    base = curves()
    band = np.stack([0.8 * base.stacking_ml_cm, 1.25 * base.stacking_ml_cm])
    scaled = dataclasses.replace(base, stacking_band_ml_cm=band).with_stacking_scale(1.5)
    assert isinstance(scaled, SauceCurves)
    assert scaled.vpl_for_width(12.0) == pytest.approx(1.5 * base.vpl_for_width(12.0))
    np.testing.assert_allclose(scaled.stacking_band_ml_cm, 1.5 * band)
    np.testing.assert_array_equal(scaled.flow_ml_s, base.flow_ml_s)
    assert base.with_stacking_scale(2.0).stacking_band_ml_cm is None
