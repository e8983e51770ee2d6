"""The safety checks refuse every kind of unsafe plan and pass the planner's own plans."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ka.cellconfig import SIM_CELL
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.planner import SauceCurves, plan_line
from run.safety import SafetyError, check_plan, require_safe


@pytest.fixture(scope="module")
def plan():
    curves = SauceCurves(
        FLOW_T_S, np.clip(FLOW_T_S * 0.8, 0.0, 1.5), STACKING_WIDTHS_MM, np.linspace(0.08, 0.5, STACKING_WIDTHS_MM.size)
    )
    return plan_line(curves, SIM_CELL, length_mm=200.0, width_mm=15.0, sauce="ketchup")


def _with_stroke(plan, **changes):
    return dataclasses.replace(plan, strokes=(dataclasses.replace(plan.strokes[0], **changes),) + plan.strokes[1:])


def test_planner_plans_pass(plan):
    assert check_plan(plan, SIM_CELL) == []
    require_safe(plan, SIM_CELL, lambda x, y, z: np.ones(np.shape(x), bool))


def test_each_kind_of_problem_is_named(plan):
    s = plan.strokes[0]
    cases = {
        "outside the workspace box": _with_stroke(plan, z_mm=s.z_mm - 14.0),
        "off the plate": _with_stroke(plan, x_mm=s.x_mm + 200.0),
        "exceeds the cell's limit": _with_stroke(plan, x_mm=s.x_mm * 3.0),  # speed ×3 along x
        "tighter than the squeeze profile": _with_stroke(plan, gripper_mm=s.gripper_mm - 5.0),
        "wider than open": _with_stroke(plan, gripper_mm=s.gripper_mm + 10.0),
        "non-finite positions": _with_stroke(plan, y_mm=np.where(np.arange(s.y_mm.size) == 3, np.nan, s.y_mm)),
    }
    for message, bad in cases.items():
        problems = check_plan(bad, SIM_CELL)
        assert any(message in p for p in problems), (message, problems)


def test_acceleration_limit(plan):
    s = plan.strokes[0]
    jolt = s.x_mm + np.where(np.arange(s.x_mm.size) == s.x_mm.size // 2, 0.5, 0.0)  # a 0.5 mm spike
    assert any("acceleration" in p for p in check_plan(_with_stroke(plan, x_mm=jolt), SIM_CELL))


def test_unreachable_poses_and_force_limit(plan):
    far = lambda x, y, z: np.asarray(x) < 50.0  # an arm that cannot reach x >= 50 mm
    assert any("not reachable by the arm" in p for p in check_plan(plan, SIM_CELL, far))
    strong = dataclasses.replace(SIM_CELL, limits=dataclasses.replace(SIM_CELL.limits, gripper_force_n=120.0))
    with pytest.raises(SafetyError, match="grip force limit 120 N exceeds the WSG50's 80 N"):
        require_safe(plan, strong)


def test_a_plan_without_heights_reads_but_is_refused(plan, tmp_path):
    import json

    from ka.plan import read_plan

    doc = plan.to_json()
    for stroke in doc["strokes"]:
        del stroke["z_mm"]  # optional in ka.plan/1
    path = tmp_path / "third_party.json"
    path.write_text(json.dumps(doc))
    read = read_plan(path)
    assert np.isnan(read.strokes[0].z_mm).all()
    assert any("non-finite positions" in p for p in check_plan(read, SIM_CELL))
