"""The plan format ``ka.plan/1``: its JSON, the plan file, and plans refused on reading."""

from __future__ import annotations

import json

import numpy as np
import orjson
import pytest

from ka.cellconfig import CellConfig
from ka.plan import Plan, PlanError, read_plan, write_plan
from ka.planner import plan_line
from tests.ka.test_planner import curves

CELL = CellConfig()


def test_plan_json_round_trip_follows_the_contract(tmp_path):
    plan = plan_line(curves(peak_ml_s=0.25), CELL, length_mm=200.0, width_mm=12.0, sauce="ketchup")
    doc = plan.to_json()
    assert doc["format"] == "ka.plan/1" and doc["sample_hz"] == 100.0
    for s in doc["strokes"]:
        assert {"sauce", "target_width_mm", "t_s", "x_mm", "y_mm", "speed_mm_s", "gripper_mm"} <= set(s)
        assert len({len(s[k]) for k in ("t_s", "x_mm", "y_mm", "speed_mm_s", "gripper_mm", "z_mm")}) == 1
    path = tmp_path / "plan.json"
    write_plan(plan, path)
    # Written from numpy arrays (orjson's numpy option): the same bytes as from the lists.
    assert path.read_bytes() == orjson.dumps(doc)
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


def test_write_plan_refuses_a_non_finite_plan_and_keeps_the_old_file(tmp_path):
    import dataclasses

    path = tmp_path / "plan.json"
    good = plan_line(curves(), CELL, length_mm=50.0, width_mm=10.0, sauce="s")
    write_plan(good, path)
    before = path.read_bytes()
    x = good.strokes[0].x_mm.copy()
    x[3] = np.nan
    bad = dataclasses.replace(good, strokes=(dataclasses.replace(good.strokes[0], x_mm=x), *good.strokes[1:]))
    with pytest.raises(PlanError, match="plan stroke 0: 'x_mm' is not finite"):
        write_plan(bad, path, overwrite=True)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["plan.json"]
    # Unknown predicted widths (NaN) are a plan's normal state: left out, not refused.
    unknown = dataclasses.replace(
        good.strokes[0], predicted_width_mm=np.full_like(good.strokes[0].predicted_width_mm, np.nan)
    )
    write_plan(dataclasses.replace(good, strokes=(unknown, *good.strokes[1:])), path, overwrite=True)
    assert "predicted_width_mm" not in json.loads(path.read_text())["strokes"][0]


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
            lambda d: d["strokes"][0].update(dispensed_ml="lots"),
            "plan stroke 0: 'dispensed_ml' must be a finite number",
        ),
        (lambda d: d["strokes"][0].update(fill_before_ml=float("nan")), "'fill_before_ml' must be a finite number"),
        (lambda d: d["strokes"][0].update(target_width_mm=float("inf")), "'target_width_mm' must be a positive number"),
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


def test_write_plan_refuses_a_directory_and_writes_nothing(tmp_path):
    out = tmp_path / "runs"
    out.mkdir()
    plan = plan_line(curves(), CELL, length_mm=50.0, width_mm=10.0, sauce="s")
    with pytest.raises(PlanError) as exc:
        write_plan(plan, out, overwrite=True)
    assert str(exc.value) == f"{out} is a directory; give --out the name of a plan file, e.g. {out / 'plan.json'}"
    assert list(out.iterdir()) == [] and list(tmp_path.iterdir()) == [out]


def test_plan_without_optional_keys_reads_with_unknowns():
    doc = plan_line(curves(), CELL, length_mm=50.0, width_mm=10.0, sauce="s").to_json()
    for key in ("z_mm", "predicted_width_mm", "flow_ml_s", "dispensed_ml", "fill_before_ml"):
        doc["strokes"][0].pop(key)
    stroke = Plan.from_json(doc).strokes[0]
    assert np.all(np.isnan(stroke.z_mm)) and np.all(np.isnan(stroke.predicted_width_mm))
    assert stroke.flow_ml_s is None and stroke.dispensed_ml is None and stroke.fill_before_ml is None
    assert stroke.t_start_s == doc["strokes"][0]["t_start_s"]
