"""The planner: squeeze-cycle schedule, splitting, fill tracking, plans and their JSON."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ka.cellconfig import CellConfig, Limits
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, flow_at, width_at
from ka.planner import (
    START_VOLUME_ML,
    WIDTH_TOLERANCE_MM,
    Plan,
    PlanError,
    SauceCurves,
    choose_break_mm,
    plan_drawing,
    plan_line,
    read_plan,
    squeeze_schedule,
    write_plan,
)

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


# -- one cycle ----------------------------------------------------------------------------


def test_schedule_integrates_to_length_and_volume_per_length():
    c = curves()
    lam = c.vpl_for_width(10.0)
    sched = squeeze_schedule(
        c.flow_t_s,
        c.flow_ml_s,
        lam,
        120.0,
        CELL.squeeze_profile,
        speed_max_mm_s=1e4,
        accel_max_mm_s2=1e7,
        open_mm=68.0,
        release_speed_mm_s=60.0,
    )
    # Path: the trapezoid of the speeds is the arc length, and it ends exactly at 120 mm.
    assert sched.s_mm[-1] == pytest.approx(120.0, abs=1e-9)
    ds = 0.5 * (sched.speed_mm_s[1:] + sched.speed_mm_s[:-1]) * DT_S
    assert np.cumsum(ds)[-1] == pytest.approx(120.0, abs=1e-6)
    # Volume per length: ∫ q dt over the moving part / length = λ(w). Only the first moving
    # step differs (the nozzle starts at rest while q > 0): q·dt/2 ≈ 0.003 ml of ~2.6 ml,
    # and the one braking sample likewise, so 0.5 % bounds it.
    moving = (sched.t_s >= sched.t_start_s - 1e-9) & (sched.t_s <= sched.t_stop_s + 1e-9)
    q = sched.flow_ml_s[moving]
    volume = np.sum(0.5 * (q[1:] + q[:-1]) * DT_S)
    assert volume / (120.0 / 10.0) == pytest.approx(lam, rel=5e-3)


def test_schedule_waits_for_the_flow_and_releases_at_the_end():
    c = curves()
    sched = squeeze_schedule(
        c.flow_t_s,
        c.flow_ml_s,
        c.vpl_for_width(8.0),
        60.0,
        CELL.squeeze_profile,
        speed_max_mm_s=250.0,
        accel_max_mm_s2=2000.0,
        open_mm=68.0,
        release_speed_mm_s=60.0,
    )
    volume = np.concatenate([[0.0], np.cumsum(0.5 * (sched.flow_ml_s[1:] + sched.flow_ml_s[:-1]) * DT_S)])
    first_move = int(np.argmax(sched.speed_mm_s > 0))
    # No motion before START_VOLUME_ML has flowed (at the sample before the first moving one).
    assert volume[first_move - 1] >= START_VOLUME_ML
    assert volume[first_move - 2] < START_VOLUME_ML
    # Fingers: the fixed profile until the stop, then opening at 60 mm/s to 68 mm, never closing again.
    before = sched.t_s <= sched.t_stop_s
    np.testing.assert_allclose(sched.gripper_mm[before], CELL.squeeze_profile.gripper_at(sched.t_s[before]))
    after = sched.gripper_mm[~before]
    assert np.all(np.diff(after) >= 0) and after[-1] == 68.0
    assert np.max(np.diff(after)) <= 60.0 * DT_S + 1e-9
    assert np.all(sched.speed_mm_s[~before] == 0.0)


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


def test_running_out_of_sauce_is_an_error():
    with pytest.raises(PlanError, match="needs more s than the bottle's 3 ml"):
        plan_line(curves(fill_ml=3.0), CELL, length_mm=200.0, width_mm=15.0, sauce="s")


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


# -- plans and files ----------------------------------------------------------------------


def test_plan_json_round_trip_follows_the_contract(tmp_path):
    plan = plan_line(curves(peak_ml_s=0.25), CELL, length_mm=200.0, width_mm=12.0, sauce="ketchup")
    doc = plan.to_json()
    assert doc["format"] == "ka.plan/1" and doc["sample_hz"] == 100.0
    for s in doc["strokes"]:
        assert {"sauce", "target_width_mm", "t_s", "x_mm", "y_mm", "speed_mm_s", "gripper_mm"} <= set(s)
        assert len({len(s[k]) for k in ("t_s", "x_mm", "y_mm", "speed_mm_s", "gripper_mm", "z_mm")}) == 1
    path = tmp_path / "plan.json"
    write_plan(plan, path)
    back = read_plan(path)
    assert len(back.strokes) == len(plan.strokes) and len(back.travel) == len(plan.travel)
    for a, b in zip(plan.strokes, back.strokes):
        for key in ("t_s", "x_mm", "y_mm", "z_mm", "speed_mm_s", "gripper_mm", "predicted_width_mm"):
            np.testing.assert_allclose(getattr(b, key), getattr(a, key), atol=1e-6)
        assert (b.part, b.source_stroke, b.warnings) == (a.part, a.source_stroke, a.warnings)
    motion = back.strokes[0].motion()
    np.testing.assert_allclose(motion.gripper_mm, plan.strokes[0].gripper_mm, atol=1e-6)


def test_write_plan_refuses_to_overwrite(tmp_path):
    path = tmp_path / "plan.json"
    path.write_text("precious")
    plan = plan_line(curves(), CELL, length_mm=50.0, width_mm=10.0, sauce="s")
    with pytest.raises(PlanError, match="exists; pass --overwrite"):
        write_plan(plan, path)
    assert path.read_text() == "precious"
    write_plan(plan, path, overwrite=True)
    assert json.loads(path.read_text())["format"] == "ka.plan/1"


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.update(format="ka.plan/2"), "'format' must be 'ka.plan/1'"),
        (lambda d: d.update(sample_hz=-1), "'sample_hz' must be a positive number"),
        (lambda d: d.update(strokes=[]), "'strokes' must be a non-empty list"),
        (lambda d: d["strokes"][0].update(x_mm=[0.0]), "'x_mm' has 1 values for"),
        (lambda d: d["strokes"][0].update(t_s=d["strokes"][0]["t_s"][::-1]), "'t_s' must have >= 2 samples"),
        (lambda d: d["strokes"][0].update(t_s=[2 * t for t in d["strokes"][0]["t_s"]]), "not on the plan clock"),
        (lambda d: d["strokes"][0].pop("sauce"), "'sauce' must be a non-empty string"),
        (
            lambda d: d["travel"].append({"after_stroke": 5, "x_mm": [0], "y_mm": [0], "z_mm": [40]}),
            "'after_stroke' must be a stroke index",
        ),
    ],
)
def test_bad_plan_documents_are_refused(tmp_path, mutate, message):
    doc = plan_line(curves(), CELL, length_mm=50.0, width_mm=10.0, sauce="s").to_json()
    mutate(doc)
    with pytest.raises(PlanError, match=message.replace("(", r"\(")):
        Plan.from_json(doc)


def test_unreadable_plan_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(PlanError, match="not a readable JSON plan"):
        read_plan(path)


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
    with pytest.raises(PlanError, match="drawing stroke 0 has no sauce and 2 sauces are given"):
        plan_drawing(Drawing((_square(50.0, width=10.0),)), c, CELL)
    with pytest.raises(PlanError, match="drawing stroke 0 does not fit the plate's drawable area"):
        plan_drawing(Drawing((_square(250.0, sauce="ketchup"),)), c, CELL, width_mm=10.0)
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
        for a, b in zip(parts, parts[1:]):
            np.testing.assert_allclose([a.x_mm[-1], a.y_mm[-1]], [b.x_mm[0], b.y_mm[0]], atol=1e-9)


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
