"""``python -m run.draw`` and the explore-then-draw procedure on the simulated cell.

These run the shipped model (data/models/greybox-sim) and the simulated cell with its loop
unpaced (the default; ``--realtime`` paces it): the same procedure, without the waiting.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from fit.metrics import width_score
from ka.cellconfig import SIM_CELL
from ka.dataset import load_dataset, save_dataset
from ka.dataset_records import Dataset, Liquid
from ka.drawing import Drawing, load_drawing, order_strokes, place_on_plate
from ka.paths import arc_length_mm
from ka.plan import read_plan
from ka.predictions import read_predictions
from ka.testline import TEST_LINE_WIDTH_MM
from run import runner
from run.collect import TrialTask, collect_trial
from run.draw import DEFAULT_MODEL, cli
from run.record import RunRecord
from sim.cell import SimCell
from sim.loop import Faults


@pytest.fixture(scope="module")
def model():
    from fit.model import load_model

    return load_model(DEFAULT_MODEL)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A one-trial dataset of a test sauce the model has never seen."""
    cell = SimCell(seed=5)
    trial = collect_trial(cell, TrialTask("t00001", "maple_syrup", "test", 350.0))
    ds = Dataset(
        SIM_CELL.bottle,
        SIM_CELL.squeeze_profile,
        "test",
        {"maple_syrup": Liquid("maple_syrup", "test", cell.density_g_ml("maple_syrup"), float("nan"))},
        {trial.id: trial},
    )
    path = tmp_path_factory.mktemp("data") / "one.h5"
    save_dataset(ds, path)
    return path


def _draw(argv):
    return cli(argv)


# -- plan only ------------------------------------------------------------------------------


def test_plan_only_writes_a_checked_plan_and_its_preview(recorded, tmp_path):
    out = tmp_path / "plan.json"
    rc = _draw(
        [
            "--explore-from",
            f"{recorded}:t00001",
            "--line-mm",
            "100",
            "--width-mm",
            "10",
            "--plan-only",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["format"] == "ka.plan/1" and doc["strokes"][0]["sauce"] == "maple_syrup"
    plan = read_plan(out)
    # One straight 100 mm line in total, laid at v = q/λ: its length adds up over the cycles.
    assert sum(s.length_mm for s in plan.strokes) == pytest.approx(100.0, abs=0.5)
    assert (tmp_path / "plan.png").stat().st_size > 10_000 and (tmp_path / "plan_speed.png").is_file()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--explore-from", "{data}:t99999"], "no trial 't99999'"),
        (["--explore-from", "{data}"], "write DATA.h5:TRIAL_ID"),
        (["--explore-from", "{data}:t00001", "--width-mm", "-3"], "give a positive width in mm"),
        (["--explore-from", "{data}:t00001", "--width-mm", "60", "--sauces", "maple_syrup"], "width"),
    ],
)
def test_plan_only_bad_input_writes_nothing(recorded, tmp_path, capsys, argv, message):
    out = tmp_path / "plan.json"
    argv = [a.replace("{data}", str(recorded)) for a in argv]
    if "--width-mm" not in argv:
        argv += ["--width-mm", "10"]
    rc = _draw(["--plan-only", "--out", str(out), "--line-mm", "100", *argv])
    err = capsys.readouterr().err
    assert rc == runner.EXIT_BAD_INPUT and message in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_plan_only_never_overwrites(recorded, tmp_path, capsys):
    out = tmp_path / "plan.json"
    out.write_text("keep me")
    rc = _draw(
        [
            "--explore-from",
            f"{recorded}:t00001",
            "--line-mm",
            "100",
            "--width-mm",
            "10",
            "--plan-only",
            "--out",
            str(out),
        ]
    )
    assert rc == runner.EXIT_BAD_INPUT and "pass --overwrite" in capsys.readouterr().err
    assert out.read_text() == "keep me"


def test_plan_only_calibrated_on_the_recorded_squeeze(shared_model, recorded, tmp_path, capsys):
    line = ["--line-mm", "100", "--width-mm", "10", "--plan-only", "--explore-from", f"{recorded}:t00001"]
    plain, calibrated = tmp_path / "plain.json", tmp_path / "calibrated.json"
    assert _draw([*line, "--out", str(plain)]) == 0
    capsys.readouterr()
    assert _draw([*line, "--out", str(calibrated), "--calibrate-from", f"{recorded}:t00001"]) == 0
    out = capsys.readouterr().out
    assert "maple_syrup: calibrated on the squeeze over the scale (t00001)" in out
    # The calibrated sauce flows otherwise, so the line is laid at other speeds.
    v_plain = np.concatenate([s.speed_mm_s for s in read_plan(plain).strokes])
    v_cal = np.concatenate([s.speed_mm_s for s in read_plan(calibrated).strokes])
    assert v_plain.size != v_cal.size or np.max(np.abs(v_plain - v_cal)) > 0.01 * np.max(v_plain)


def test_plan_only_through_a_recorded_test_line(shared_model, recorded, tmp_path, capsys):
    """A run's test line (``test_line_<sauce>.json``) puts the sauce's stacking curve through
    it in a plan made without a cell: a curve scaled by F lays F times the sauce per length."""
    import re

    line = ["--line-mm", "100", "--width-mm", "10", "--plan-only", "--explore-from", f"{recorded}:t00001"]
    label = tmp_path / "test_line_maple_syrup.json"
    label.write_text(json.dumps({"width_mm": 10.0, "landed_ml_cm": 0.3, "planned_ml_cm": 0.2, "form": "landed"}))
    plain, lined = tmp_path / "plain.json", tmp_path / "lined.json"
    assert _draw([*line, "--out", str(plain)]) == 0
    capsys.readouterr()
    assert _draw([*line, "--out", str(lined), "--test-line-from", str(label)]) == 0
    # A record of a run from before lines kept the width they were planned at: not claimed.
    found = re.search(r"maple_syrup: test line came out 10.0 mm .*stacking curve × ([0-9.]+)", capsys.readouterr().out)
    assert found is not None
    factor = float(found.group(1))
    assert factor > 1.2  # 0.3 ml/cm at 10 mm is more than the model's maple syrup needs

    def laid_ml_cm(plan_path):  # the volume per length each plan lays its line with: flow / speed
        s = read_plan(plan_path).strokes[0]
        moving = s.speed_mm_s > 1.0
        return float(np.median(10.0 * s.flow_ml_s[moving] / s.speed_mm_s[moving]))

    assert laid_ml_cm(lined) == pytest.approx(factor * laid_ml_cm(plain), rel=0.02)
    label.write_text(json.dumps({**json.loads(label.read_text()), "target_width_mm": 12.5}))
    assert _draw([*line, "--out", str(tmp_path / "again.json"), "--test-line-from", str(label)]) == 0
    out = capsys.readouterr().out
    assert "maple_syrup: test line planned at 12.5 mm came out 10.0 mm" in out and "uneven" not in out
    # A line whose middle holds far less than its whole mass per length is said to be uneven.
    label.write_text(json.dumps({**json.loads(label.read_text()), "middle_ml_cm": 0.2}))
    assert _draw([*line, "--out", str(tmp_path / "uneven.json"), "--test-line-from", str(label)]) == 0
    assert "warning: maple_syrup's test line came out uneven: its middle holds 0.200 ml/cm of the 0.300" in (
        capsys.readouterr().out
    )


@pytest.mark.parametrize(
    "content, argv, message",
    [
        ('{"width_mm": 10}', ["--plan-only"], "needs finite numbers width_mm, landed_ml_cm, planned_ml_cm"),
        ("not json", ["--plan-only"], "not a readable test line record"),
        ('{"width_mm": 10, "landed_ml_cm": 50.0, "planned_ml_cm": 0.2}', ["--plan-only"], "limit 4 x"),
        ('{"width_mm": 10, "landed_ml_cm": 0.3, "planned_ml_cm": 0.2}', ["--sim"], "on a cell use --calibrate"),
    ],
)
def test_bad_test_line_from_writes_nothing(shared_model, recorded, tmp_path, capsys, content, argv, message):
    label = tmp_path / "label" / "test_line.json"
    label.parent.mkdir()
    label.write_text(content)
    out = tmp_path / "plan.json"
    argv = [*argv, "--test-line-from", str(label), "--explore-from", f"{recorded}:t00001", "--out", str(out)]
    rc = _draw([*argv, "--line-mm", "60", "--width-mm", "8", "--runs-dir", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert rc == runner.EXIT_BAD_INPUT and message in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["label"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--plan-only", "--calibrate-from", "{data}:t99999"], "no trial 't99999'"),
        (["--plan-only", "--calibrate-from", "{data}"], "--calibrate-from '{data}': write DATA.h5:TRIAL_ID"),
        (["--sim", "--calibrate-from", "{data}:t00001"], "on a cell use --calibrate"),
        (["--plan-only", "--calibrate", "--calibrate-from", "{data}:t00001"], "give the recorded squeeze"),
    ],
)
def test_bad_calibrate_from_writes_nothing(shared_model, recorded, tmp_path, capsys, argv, message):
    out = tmp_path / "plan.json"
    argv = [a.replace("{data}", str(recorded)) for a in argv]
    rc = _draw([*argv, "--explore-from", f"{recorded}:t00001", "--out", str(out), "--line-mm", "60", "--width-mm", "8"])
    err = capsys.readouterr().err
    assert rc == runner.EXIT_BAD_INPUT and message.replace("{data}", str(recorded)) in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


# -- on the simulated cell ----------------------------------------------------------------------


def _execute(model, tmp_path, cell, request, *, confirm=True):
    record = RunRecord.create(tmp_path / "runs")
    hooks = runner.Hooks(confirm=lambda lines: confirm, loop_stats=cell.loop.stats)
    rc = runner.execute(cell, SIM_CELL, model, request, record, hooks, say=lambda line: None)
    return rc, record, json.loads((record.path / "outcome.json").read_text())


class TrueCurves:
    """A stand-in model that 'predicts' the simulated cell's true curves for the bottle in it
    (``sim/oracle.py``): what the runner and planner achieve when prediction is perfect."""

    def __init__(self, cell, model):
        self.cell, self.model, self.bottle, self.config = cell, model, model.bottle, model.config

    def feature_distance(self, features):
        return self.model.feature_distance(features)

    def predict_features(self, features, flow_t_s=None):
        from fit.model import Prediction
        from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
        from sim.oracle import true_flow_ml_s, true_stacking_ml_cm

        t = FLOW_T_S if flow_t_s is None else flow_t_s
        return [
            Prediction(t, true_flow_ml_s(self.cell, t_s=t), STACKING_WIDTHS_MM, true_stacking_ml_cm(self.cell), {})
            for _ in range(len(features))
        ]


def _line_width_mm(model_for, tmp_path, sauce, width_mm=10.0, seed=11):
    cell = SimCell(seed=seed)
    request = runner.DrawRequest(sauces=(sauce,), line_mm=100.0, width_mm=width_mm, fill_ml=350.0)
    rc, record, outcome = _execute(model_for(cell), tmp_path, cell, request)
    assert rc == 0 and outcome["status"] == "completed"
    plan = read_plan(record.path / "plan.json")
    assert outcome["cycles_done"] == list(range(len(plan.strokes)))
    widths = cell.measure_widths_mm(plan.strokes[-1].motion())
    return float(np.mean(widths[len(widths) // 5 : -len(widths) // 5])), record


@pytest.mark.parametrize("sauce", ["ketchup", "honey_bbq", "chocolate_syrup"])
def test_with_true_curves_the_run_draws_the_wanted_width(model, tmp_path, sauce):
    # With perfect prediction the whole chain (fine flow grid, schedule, execution, reading)
    # must land within 15 % of 10 mm (measured over 7 sauces x 4 widths: mean 4.2 %, worst 12 %).
    width, _ = _line_width_mm(lambda cell: TrueCurves(cell, model), tmp_path, sauce)
    assert abs(width - 10.0) < 1.5


def test_sim_run_with_the_shipped_model(model, tmp_path):
    widths = []
    for sauce in ("ketchup", "honey_bbq", "chocolate_syrup"):
        width, record = _line_width_mm(lambda cell: model, tmp_path, sauce)
        widths.append(width)
    # The model's own error is larger (the report: 30-40 % on unseen sauces over all widths;
    # these three lines: 3.5 mm mean off with the shipped ensemble, 2.9 mm with its first
    # member alone); a broken planner or unit error is off by a factor of several.
    assert np.mean(np.abs(np.array(widths) - 10.0)) < 4.0
    for name in (
        "events.log",
        "predictions.json",
        "preview.png",
        "exploration_chocolate_syrup.npz",
        "cycles/cycle_000.npz",
        "progress.json",
    ):
        assert (record.path / name).is_file(), name
    doc = json.loads((record.path / "predictions.json").read_text())
    assert len(doc["trials"]["chocolate_syrup"]["flow_ml_s"]) == 18  # the contract's knots


def test_not_confirmed_moves_nothing(model, tmp_path):
    cell = SimCell(seed=11)
    request = runner.DrawRequest(sauces=("ketchup",), line_mm=100.0, width_mm=10.0)
    rc, record, outcome = _execute(model, tmp_path, cell, request, confirm=False)
    assert rc == runner.EXIT_REFUSED and outcome["status"] == "refused" and "not confirmed" in outcome["reason"]
    assert cell.strokes == [] and outcome["cycles_done"] == []


@pytest.mark.parametrize(
    "fault, motion, error",
    [
        ("protective-stop", 1, "ProtectiveStop"),
        ("arm-lost", 1, "ConnectionLost"),
        ("gripper-lost", 1, "ConnectionLost"),
        ("gripper-error", 1, "GripperFault"),
        ("interrupt", 1, "Ctrl-C"),
        ("ft-dropout", 0, "SensorFault"),
        ("ft-nan", 0, "NaN"),
        ("ft-saturation", 0, "saturated"),
        ("slip", 0, "slipped"),
        # The sensor and grip faults given for a drawing cycle fire in it, not in the exploration.
        ("ft-dropout", 1, "no data"),
        ("ft-nan", 1, "non-finite reading"),
        ("ft-saturation", 1, "saturation limit"),
        ("slip", 1, "cycle 0: the wrist force jumped"),
    ],
)
def test_faults_stop_the_cell_and_keep_the_record(model, tmp_path, fault, motion, error):
    cell = SimCell(seed=11, faults=Faults(fault, motion=motion, at_s=2.0))
    request = runner.DrawRequest(sauces=("ketchup",), line_mm=100.0, width_mm=10.0)
    rc, record, outcome = _execute(model, tmp_path, cell, request)
    assert rc == runner.EXIT_ABORTED and outcome["status"] == "aborted" and error in outcome["reason"]
    assert outcome["cycles_done"] == []
    # Stopped: fingers open.
    assert cell.read_gripper_mm() > max(SIM_CELL.squeeze_profile.gripper_mm)
    log = (record.path / "events.log").read_text()
    assert "stopped:" in log and "outcome: aborted" in log
    # What came back before the fault is kept (a dropout returns no exploration at all).
    assert (record.path / "exploration_ketchup.npz").is_file() == ((fault, motion) != ("ft-dropout", 0))
    # A fault in the exploration draws nothing; one in the drawing cycle cuts it short (a slip
    # lets it finish: the cycle is recorded, not marked done, so --resume draws it again).
    assert bool(cell.strokes) == (motion == 1)
    assert (record.path / "cycles" / "cycle_000.npz").is_file() == (fault == "slip" and motion == 1)


def test_unseen_sauce_is_refused_unless_allowed(model, tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "UNSEEN_DISTANCE", 0.1)
    cell = SimCell(seed=11)
    request = runner.DrawRequest(sauces=("ketchup",), line_mm=100.0, width_mm=10.0)
    rc, _, outcome = _execute(model, tmp_path, cell, request)
    assert rc == runner.EXIT_REFUSED and "far outside the training data" in outcome["reason"]
    assert "--allow-unseen" in outcome["reason"] and cell.strokes == []


def test_unsafe_plan_never_moves(model, tmp_path):
    import dataclasses

    small = dataclasses.replace(
        SIM_CELL, limits=dataclasses.replace(SIM_CELL.limits, workspace_max_mm=(20.0, 200.0, 150.0))
    )
    cell = SimCell(seed=11)
    record = RunRecord.create(tmp_path / "runs")
    request = runner.DrawRequest(sauces=("ketchup",), line_mm=100.0, width_mm=10.0)
    rc = runner.execute(
        cell, small, model, request, record, runner.Hooks(confirm=lambda lines: True), say=lambda line: None
    )
    outcome = json.loads((record.path / "outcome.json").read_text())
    assert rc == runner.EXIT_REFUSED and "workspace box" in outcome["reason"]
    assert cell.strokes == []


def test_resume_finishes_an_aborted_run(model, tmp_path, capsys):
    runs = tmp_path / "runs"
    argv = ["--sim", "--yes", "--line-mm", "220", "--width-mm", "20", "--sauces", "ketchup", "--runs-dir", str(runs)]
    assert _draw(argv + ["--inject-fault", "protective-stop@2:3"]) == runner.EXIT_ABORTED
    (run_dir,) = runs.iterdir()
    plan = read_plan(run_dir / "plan.json")
    assert len(plan.strokes) >= 2  # 220 mm of 20 mm ketchup needs two squeezes
    assert RunRecord.open(run_dir).cycles_done() == [0]
    assert _draw(["--sim", "--yes", "--resume", str(run_dir)]) == 0
    assert RunRecord.open(run_dir).cycles_done() == list(range(len(plan.strokes)))
    assert json.loads((run_dir / "outcome.json").read_text())["status"] == "completed"
    # A completed run has nothing to resume: refused before anything moves, its record untouched.
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert _draw(["--sim", "--yes", "--resume", str(run_dir)]) == runner.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "nothing to resume" in err and err.count("\n") == 1
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} == before  # plate.png included
    assert (run_dir / "plate.png").is_file()


def _drawn_width_mm(cell: SimCell, record: RunRecord) -> float:
    plan = read_plan(record.path / "plan.json")
    widths = np.concatenate([cell.measure_widths_mm(s.motion()) for s in plan.strokes])
    return float(np.mean(widths[int(0.2 * widths.size) : int(0.8 * widths.size)]))


def test_calibration_makes_a_training_trial_and_its_test_line_corrects_the_stacking(model, tmp_path, monkeypatch):
    """One calibrated run (issue 15 §1) of a model whose stacking curves are twice the truth:
    the squeeze over the scale is kept as a training trial and calibrates the flow, and the
    test line after it sees the lines come out too wide and puts the curve through what the
    plate shows. Honey BBQ: a calibrated ketchup's planned flow is off in the line's window by
    more than the doubled curve (test_a_calibrated_ketchup_line_comes_out_at_its_width, a known
    defect), so that its test line came out 16.1 mm at 15 mm and hid the doubling."""
    import dataclasses

    sauce = "honey_bbq"

    predict = runner.predict_features_with

    def doubled(*args, **kwargs):
        return [
            dataclasses.replace(
                p,
                stacking_ml_cm=2.0 * p.stacking_ml_cm,
                stacking_band_ml_cm=None if p.stacking_band_ml_cm is None else 2.0 * p.stacking_band_ml_cm,
            )
            for p in predict(*args, **kwargs)
        ]

    monkeypatch.setattr(runner, "predict_features_with", doubled)
    cell = SimCell(seed=11)
    request = runner.DrawRequest(sauces=(sauce,), line_mm=60.0, width_mm=10.0, calibrate=True, test_line=True)
    record = RunRecord.create(tmp_path / "runs")
    hooks = runner.Hooks(confirm=lambda lines: True, true_density_g_ml=cell.density_g_ml)
    said: list[str] = []
    assert runner.execute(cell, SIM_CELL, model, request, record, hooks, say=said.append) == 0
    ds = load_dataset(record.path / f"trial_{sauce}.h5")
    (trial,) = ds.trials.values()
    assert ds.liquids[sauce].split == "train" and trial.squeeze.scale_mass_g[-1] > 5.0
    # The trial's exploration is kept; the one after the calibration lies beside it.
    first = np.load(record.path / f"exploration_{sauce}.npz")
    np.testing.assert_array_equal(first["torque_nm"], trial.explore.torque_nm)
    assert (record.path / f"exploration_{sauce}_after_calibration.npz").is_file()
    # The squeeze calibrated the sauce (issue 15 §1): the plan's prediction says so, through
    # the contract's reader, and explains the squeeze better than the exploration alone did.
    from ka.predictions import read_predictions

    entry = read_predictions(record.path / "predictions.json").trials[sauce]
    assert entry.calibration is not None and entry.calibration.trial == trial.id
    assert entry.calibration.after["viscosity_cp_at_10_per_s"] != entry.calibration.before["viscosity_cp_at_10_per_s"]
    doc = json.loads((record.path / "predictions.json").read_text())["trials"][sauce]["calibration"]
    assert doc["flow_error_after_ml_s"] < doc["flow_error_before_ml_s"]
    assert f"{sauce}: calibrated on the squeeze over the scale" in (record.path / "events.log").read_text()

    # The test line, drawn with the doubled curve, came out too wide, and the curve the
    # drawing after it was planned with is lowered (how close a drawing after a test line
    # comes is test_a_calibrated_ketchup_line_comes_out_at_its_width's).
    label = json.loads((record.path / f"test_line_{sauce}.json").read_text())
    target = TEST_LINE_WIDTH_MM
    assert label["target_width_mm"] == target
    # Lowered, and by less than the 4x at which the runner refuses a test line.
    assert label["used"] and label["width_mm"] > 1.1 * target and 0.25 < label["factor"] < 0.95
    laid = np.load(record.path / f"test_line_{sauce}.npz")
    # Too wide a curve asks more sauce than a cycle lays: the line is that cycle's part of it.
    assert laid["scale_mass_g"][-1] > 1.0 and laid["widths_mm"].size > 30
    assert len(read_plan(record.path / f"test_line_{sauce}_plan.json").strokes) == 1
    assert any(f"test line planned at {target:g} mm came out" in line for line in said)


@pytest.mark.parametrize(
    "test_line",
    [
        pytest.param(
            True,
            marks=pytest.mark.xfail(
                strict=True,
                reason="known (issue 15 notes, 2026-12-25): with the test line too the line is off by more "
                "than 20 %: 6.8 mm at 10 mm with the shipped model refitted at 31bdcce and the calibration "
                "holding the known density (cell seeds 12-14: 6.4, 6.7, 2.9 mm; 7.6 / 5.6 / 7.2 / 3.0 mm at "
                "seeds 11-14 with the density free); the model before it passed at seed 11 only (9.0 mm; 6.5 "
                "and 3.6 at seeds 12 and 14), and float rounding in the calibration's gradient alone moved "
                "that to 7.7 mm",
            ),
        ),
        pytest.param(
            False,
            marks=pytest.mark.xfail(
                strict=True,
                reason="known (issue 15 notes, 2026-12-24): the shipped model calibrates ketchup to a spike "
                "that leads the cell's by ~0.25 s and peaks higher, and the line is laid in its rise; without "
                "the test line it comes out 4.0 mm at 10 mm (3.2 mm with the calibration's density free)",
            ),
        ),
    ],
)
def test_a_calibrated_ketchup_line_comes_out_at_its_width(model, tmp_path, test_line):
    """Calibrated on its squeeze (and corrected by a test line), a 60 mm ketchup line at 10 mm
    should come out within 20 % of its width; it does not yet (the marks say by how much). The
    test line's correction itself is tested with a model whose stacking is twice the truth
    (``test_calibration_makes_a_training_trial_and_its_test_line_corrects_the_stacking``)."""
    cell = SimCell(seed=11)
    request = runner.DrawRequest(sauces=("ketchup",), line_mm=60.0, width_mm=10.0, calibrate=True, test_line=test_line)
    record = RunRecord.create(tmp_path / "runs")
    hooks = runner.Hooks(confirm=lambda lines: True, true_density_g_ml=cell.density_g_ml)
    assert runner.execute(cell, SIM_CELL, model, request, record, hooks, say=lambda line: None) == 0
    assert abs(_drawn_width_mm(cell, record) / 10.0 - 1.0) < 0.2


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--sim", "--test-line"], "add --calibrate"),
        (["--sim", "--calibrate", "--test-line", "--dry-run"], "drop it with --dry-run"),
        (["--plan-only", "--explore-from", "none.h5:t00001", "--out", "p.json", "--test-line"], "with --plan-only"),
    ],
)
def test_bad_test_line_requests_exit_2_before_anything(capsys, tmp_path, argv, message):
    line = ["--line-mm", "100", "--width-mm", "10", "--runs-dir", str(tmp_path)]
    assert _draw([*argv, *line]) == runner.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_usage_errors_exit_2_before_anything(capsys, tmp_path):
    assert _draw(["--sim", "--runs-dir", str(tmp_path)]) == runner.EXIT_BAD_INPUT
    assert "say what to draw" in capsys.readouterr().err
    assert _draw(["--line-mm", "100", "--width-mm", "10"]) == runner.EXIT_BAD_INPUT
    assert "choose where to run" in capsys.readouterr().err
    assert _draw(["--sim", "--drawing", str(tmp_path / "none.svg"), "--runs-dir", str(tmp_path)]) == 2
    assert list(tmp_path.iterdir()) == []


def test_dry_run_moves_without_squeezing(model, tmp_path):
    cell = SimCell(seed=11)
    request = runner.DrawRequest(sauces=("ketchup",), line_mm=100.0, width_mm=10.0, fill_ml=350.0, dry_run=True)
    rc, record, outcome = _execute(model, tmp_path, cell, request)
    assert rc == 0 and outcome["status"] == "completed"
    # The whole path was travelled with the fingers open: nothing left the bottle.
    assert cell.fill_ml == pytest.approx(350.0, abs=0.5)
    log = np.load(record.path / "cycles" / "cycle_000.npz")
    assert log["command_x_mm"].max() - log["command_x_mm"].min() == pytest.approx(100.0, abs=0.5)
    assert log["gripper_mm"].min() > max(SIM_CELL.squeeze_profile.gripper_mm) - 0.5


def test_robot_that_does_not_answer_is_a_clean_abort(tmp_path, capfd):
    # Nothing listens on the loopback RTDE port: the arm adapter cannot connect.
    rc = _draw(
        [
            "--robot",
            "127.0.0.1",
            "--line-mm",
            "100",
            "--width-mm",
            "10",
            "--sauces",
            "ketchup",
            "--runs-dir",
            str(tmp_path),
        ]
    )
    assert rc == runner.EXIT_ABORTED
    assert "error: arm: cannot connect to the UR5e at 127.0.0.1" in capfd.readouterr().err
    (run_dir,) = tmp_path.iterdir()
    assert json.loads((run_dir / "outcome.json").read_text())["status"] == "aborted"


def test_two_sauce_drawing_explores_both_bottles_and_draws_each(model, tmp_path):
    from ka.drawing import load_drawing, order_strokes, place_on_plate

    drawing = order_strokes(
        place_on_plate(
            load_drawing(
                "data/drawings/two_sauce.svg", colour_to_sauce={"#d62828": "sriracha", "#5c3317": "chocolate_syrup"}
            ),
            SIM_CELL.plate,
        )
    )
    cell = SimCell(seed=4)
    request = runner.DrawRequest(sauces=("sriracha", "chocolate_syrup"), drawing=drawing)
    rc, record, outcome = _execute(model, tmp_path, cell, request)
    assert rc == 0 and outcome["status"] == "completed"
    plan = read_plan(record.path / "plan.json")
    # Strokes are grouped by sauce (one bottle at a time) and each sauce lands on the plate.
    sauces = [s.sauce for s in plan.strokes]
    assert sauces == sorted(sauces, key=sauces.index) and set(sauces) == {"sriracha", "chocolate_syrup"}
    assert set(cell.stroke_liquids) == {"sriracha", "chocolate_syrup"}
    assert len(json.loads((record.path / "predictions.json").read_text())["trials"]) == 2
    # Fill tracking: each bottle's estimated fill falls from one of its cycles to the next.
    for sauce in ("sriracha", "chocolate_syrup"):
        fills = [s.fill_before_ml for s in plan.strokes if s.sauce == sauce]
        assert all(a > b for a, b in zip(fills, fills[1:]))


# -- every model that predicts from an exploration; checks that need the model ---------------------


@pytest.fixture
def shared_model(model, monkeypatch):
    """``run.draw`` loading the module's grey-box model (compiled once) for the default
    --model, instead of compiling a fresh one per call."""
    from fit import model as fit_model

    real = fit_model.load_model
    monkeypatch.setattr(
        fit_model, "load_model", lambda path, method=None: model if path == DEFAULT_MODEL else real(path)
    )
    return model


@pytest.fixture(scope="module")
def paper_mlp_dir(model, recorded, tmp_path_factory):
    """A paper-mlp MODEL_DIR, untrained so that there is no fit to wait for: whatever the
    input, its curves are the grey-box model's for the recorded maple syrup (the output
    normalisers carry them, with a spread of 0.1 %), and its input normaliser is centred on
    that exploration's feature."""
    import jax
    import jax.numpy as jnp

    from fit.baselines.paper_mlp import FittedMLP, PaperMLP, PaperModel, mlp_files
    from fit.data import Normaliser
    from fit.model import write_model_dir
    from ka.features import FEATURE_DIM, feature_from_trial

    (trial,) = load_dataset(recorded).trials.values()
    feature = feature_from_trial(trial)
    prediction = model.predict(trial)
    x_norm = Normaliser(feature, np.maximum(np.abs(feature), 1e-3))

    def untrained(curve):
        params = PaperMLP(curve.size).init(jax.random.PRNGKey(0), jnp.zeros((1, FEATURE_DIM), jnp.float32))
        return FittedMLP(params, x_norm, Normaliser(curve, 1e-3 * np.abs(curve) + 1e-6), curve.size)

    mlps = PaperModel(untrained(prediction.flow_ml_s), untrained(prediction.stacking_ml_cm))
    _, files = mlp_files("paper-mlp", mlps, SIM_CELL.bottle, SIM_CELL.squeeze_profile, 0, epochs=0)
    path = tmp_path_factory.mktemp("models") / "paper-mlp"
    write_model_dir(path, files)
    return path


@pytest.mark.parametrize("method", ["greybox", "paper-mlp"])
def test_every_exploration_model_plans_and_draws(method, shared_model, paper_mlp_dir, recorded, tmp_path):
    # §3.1: every method whose from_exploration is True drives --plan-only and --sim end to end.
    from fit.model import load_model

    model_dir = DEFAULT_MODEL if method == "greybox" else paper_mlp_dir
    loaded = load_model(model_dir)
    assert loaded.method == method and loaded.from_exploration
    line = ["--model", str(model_dir), "--line-mm", "60", "--width-mm", "10"]
    out = tmp_path / "plan.json"
    assert _draw(["--plan-only", *line, "--explore-from", f"{recorded}:t00001", "--out", str(out)]) == 0
    assert {s.sauce for s in read_plan(out).strokes} == {"maple_syrup"}
    runs = tmp_path / "runs"
    argv = ["--sim", "--yes", *line, "--sauces", "maple_syrup", "--allow-unseen", "--runs-dir", str(runs)]
    assert _draw(argv) == 0
    (run_dir,) = runs.iterdir()
    outcome = json.loads((run_dir / "outcome.json").read_text())
    plan = read_plan(run_dir / "plan.json")
    assert outcome["status"] == "completed" and outcome["cycles_done"] == list(range(len(plan.strokes)))
    doc = json.loads((run_dir / "predictions.json").read_text())
    assert doc["model"].startswith(method)


def test_a_model_that_cannot_calibrate_is_refused(paper_mlp_dir, recorded, tmp_path, capsys):
    out = tmp_path / "plan.json"
    argv = ["--plan-only", "--explore-from", f"{recorded}:t00001", "--calibrate-from", f"{recorded}:t00001"]
    rc = _draw([*argv, "--model", str(paper_mlp_dir), "--line-mm", "60", "--width-mm", "10", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == runner.EXIT_BAD_INPUT and "paper-mlp model cannot calibrate" in err and not out.exists()


def test_plan_only_refuses_an_unseen_sauce(shared_model, recorded, tmp_path, capsys, monkeypatch):
    # §3.9: a recorded exploration is checked like a live one: exit 4, nothing written.
    monkeypatch.setattr(runner, "UNSEEN_DISTANCE", 0.0)
    out = tmp_path / "plan.json"
    argv = ["--plan-only", "--explore-from", f"{recorded}:t00001", "--line-mm", "60", "--width-mm", "10"]
    assert _draw([*argv, "--out", str(out)]) == runner.EXIT_REFUSED
    err = capsys.readouterr().err
    assert "far outside the training data" in err and "pass --allow-unseen" in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []
    assert _draw([*argv, "--out", str(out), "--allow-unseen"]) == 0 and out.is_file()


def test_a_fault_beyond_the_plan_is_refused_once_the_plan_is_known(shared_model, tmp_path, capsys):
    # §3.18 on a fresh run: the number of cycles is known after the exploration; the run is
    # refused there, with exit 2, before the first drawing motion.
    runs = tmp_path / "runs"
    argv = ["--sim", "--yes", "--line-mm", "60", "--width-mm", "10", "--sauces", "ketchup", "--runs-dir", str(runs)]
    assert _draw([*argv, "--inject-fault", "protective-stop@99:3"]) == runner.EXIT_BAD_INPUT
    out = capsys.readouterr().out
    assert "the run has 1 squeeze cycle(s); choose a cycle from 1 to 1" in out and "nothing was drawn" in out
    (run_dir,) = runs.iterdir()
    outcome = json.loads((run_dir / "outcome.json").read_text())
    assert outcome["status"] == "refused" and outcome["cycles_done"] == []
    assert list((run_dir / "cycles").iterdir()) == [] and not (run_dir / "plan.json").exists()


def test_a_refusal_after_exploring_draws_an_empty_plate_quietly(shared_model, tmp_path, monkeypatch, recwarn):
    # §3.19: no "No artists with labels" warning from the plate picture of a refused drawing.
    monkeypatch.setattr(runner, "UNSEEN_DISTANCE", 0.0)
    runs = tmp_path / "runs"
    argv = ["--sim", "--yes", "--drawing", "data/drawings/heart.svg", "--sauces", "ketchup", "--runs-dir", str(runs)]
    assert _draw(argv) == runner.EXIT_REFUSED
    (run_dir,) = runs.iterdir()
    assert (run_dir / "plate.png").is_file() and (run_dir / "exploration_ketchup.npz").is_file()
    assert not [w for w in recwarn if "No artists with labels" in str(w.message)]


SPIRAL = Path(__file__).resolve().parents[2] / "data" / "drawings" / "spiral.svg"


# -- adapting between cycles ----------------------------------------------------------------------


def test_adapt_weighs_every_cycle_and_draws_the_replanned_rest(model, tmp_path):
    cell = SimCell(seed=2)
    request = runner.DrawRequest(sauces=("horseradish_sauce",), line_mm=240.0, width_mm=18.0, adapt=True)
    record = RunRecord.create(tmp_path / "runs")
    hooks = runner.Hooks(confirm=lambda lines: True, true_density_g_ml=cell.density_g_ml)
    assert runner.execute(cell, SIM_CELL, model, request, record, hooks, say=lambda line: None) == 0
    cycles = json.loads((record.path / "adaptation.json").read_text())["cycles"]
    plan = read_plan(record.path / "plan.json")
    assert len(cycles) == len(plan.strokes) >= 3 and [c["cycle"] for c in cycles] == list(range(len(cycles)))
    # Every weighing but the last cycle's (a stub at the line's end) updated the flow scale.
    assert all(c["used"] and c["measured_ml"] > 0.3 for c in cycles[:-1]), cycles
    # The first plan is kept; plan.json is the one drawn (re-planned), every cycle done. The
    # first cycle too was planned again, at the fill weighed before it (the weighing after it
    # plus what it let out), counted as the model counts a fill: that mass over the model's
    # own density, not the cell's (the record's fills are the true ones).
    initial = read_plan(record.path / "plans" / "initial.json")
    weighed_fill_ml = cycles[0]["fill_ml"] + cycles[0]["measured_ml"]
    rho_model = (
        read_predictions(record.path / "predictions.json").trials["horseradish_sauce"].properties["density_g_ml"]
    )
    rho_cell = cell.density_g_ml("horseradish_sauce")
    assert abs(rho_model / rho_cell - 1.0) > 0.01  # the two counts differ, or the test says nothing
    assert plan.strokes[0].fill_before_ml == pytest.approx(weighed_fill_ml * rho_cell / rho_model, rel=1e-3)
    assert [s.dispensed_ml for s in initial.strokes[1:]] != [s.dispensed_ml for s in plan.strokes[1:]]
    assert json.loads((record.path / "progress.json").read_text())["cycles_done"] == list(range(len(plan.strokes)))
    # The line is still one 240 mm line, and the weighed fill at the end is the bottle's.
    assert sum(s.length_mm for s in plan.strokes) == pytest.approx(240.0, abs=1.0)
    assert cycles[-1]["fill_ml"] == pytest.approx(cell._require_bottle().fill_ml, rel=0.01)


def test_adapt_plans_a_few_cycles_ahead_and_draws_what_planning_the_whole_rest_draws(model, tmp_path, monkeypatch):
    from run import adaptation

    def run(replan_cycles: int, where: str):
        monkeypatch.setattr(adaptation, "REPLAN_CYCLES", replan_cycles)
        cell = SimCell(seed=2)
        request = runner.DrawRequest(sauces=("horseradish_sauce",), line_mm=240.0, width_mm=20.0, adapt=True)
        record = RunRecord.create(tmp_path / where)
        hooks = runner.Hooks(confirm=lambda lines: True, true_density_g_ml=cell.density_g_ml)
        assert runner.execute(cell, SIM_CELL, model, request, record, hooks, say=lambda line: None) == 0
        return cell, record.path

    whole_cell, whole = run(10_000, "whole")
    ahead_cell, ahead = run(1, "ahead")
    # One cycle ahead, the later ones as planned before (then each planned again in its turn).
    log = (ahead / "events.log").read_text()
    assert re.search(r"\d+ cycle\(s\) planned again, [1-9]\d* as planned before", log), log
    assert "0 as planned before" in (whole / "events.log").read_text()
    # The same cycles drawn: the plans equal, and so the deposits' widths.
    a, b = read_plan(whole / "plan.json"), read_plan(ahead / "plan.json")
    assert len(a.strokes) == len(b.strokes) >= 4
    for x, y in zip(a.strokes, b.strokes):
        for key in ("t_s", "x_mm", "y_mm", "gripper_mm"):
            np.testing.assert_array_equal(getattr(x, key), getattr(y, key))
        assert (x.part, x.source_stroke) == (y.part, y.source_stroke)
    for x, y in zip(whole_cell.true_widths_mm(), ahead_cell.true_widths_mm()):
        np.testing.assert_array_equal(x, y)


def test_an_update_plan_is_the_whole_drawing_joined_up(model, tmp_path, monkeypatch):
    # After the first update of a spiral, plan.json holds the drawn cycle, one planned again
    # and the rest from the first plan, bridged: one path, each cycle starting where the one
    # before ended, numbered in order.
    from run import adaptation

    monkeypatch.setattr(adaptation, "REPLAN_CYCLES", 1)
    plans: list = []
    real = adaptation.Adapter.after_cycle

    def first_update_only(self, i, plan):
        new = real(self, i, plan)
        plans.append(new)
        raise KeyboardInterrupt("stop after the first update")

    monkeypatch.setattr(adaptation.Adapter, "after_cycle", first_update_only)
    drawing = order_strokes(place_on_plate(load_drawing(SPIRAL), SIM_CELL.plate))
    drawing = Drawing(tuple(dataclasses.replace(s, sauce="honey_mustard") for s in drawing.strokes))
    cell = SimCell(seed=3)
    request = runner.DrawRequest(sauces=("honey_mustard",), drawing=drawing, width_mm=15.0, fill_ml=400.0, adapt=True)
    record = RunRecord.create(tmp_path / "runs")
    hooks = runner.Hooks(confirm=lambda lines: True, true_density_g_ml=cell.density_g_ml)
    assert runner.execute(cell, SIM_CELL, model, request, record, hooks, say=lambda line: None) == runner.EXIT_ABORTED
    (plan,) = plans
    initial = read_plan(record.path / "plans" / "initial.json")
    assert len(plan.strokes) >= 5
    np.testing.assert_allclose(
        plan.strokes[-1].x_mm, initial.strokes[-1].x_mm, atol=1e-6
    )  # kept as it was (read rounded)
    for before, after in zip(plan.strokes[:-1], plan.strokes[1:]):
        if after.source_stroke == before.source_stroke:
            assert after.part == before.part + 1
            assert np.hypot(after.x_mm[0] - before.x_mm[-1], after.y_mm[0] - before.y_mm[-1]) < 1e-6
        else:
            assert after.part == 0
    path_mm = sum(float(arc_length_mm(np.asarray(s.xy_mm))[-1]) for s in drawing.strokes)
    assert sum(s.length_mm for s in plan.strokes) == pytest.approx(path_mm, abs=0.5)
    written = read_plan(record.path / "plan.json")  # the plan the update wrote is this one
    assert len(written.strokes) == len(plan.strokes)
    np.testing.assert_allclose(written.strokes[1].x_mm, plan.strokes[1].x_mm, atol=1e-6)


def test_the_cycles_are_drawn_with_the_runs_earlier_objects_frozen_out_of_the_collector(model, tmp_path, monkeypatch):
    import gc

    seen = []
    real = runner.draw_cycles

    def drawing(*args, **kwargs):
        seen.append(gc.get_freeze_count())  # the model, the plan ... moved out of gc's way
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "draw_cycles", drawing)
    frozen_before = gc.get_freeze_count()
    cell = SimCell(seed=2)
    request = runner.DrawRequest(sauces=("ketchup",), line_mm=60.0, width_mm=12.0)
    record = RunRecord.create(tmp_path / "runs")
    hooks = runner.Hooks(confirm=lambda lines: True)
    assert runner.execute(cell, SIM_CELL, model, request, record, hooks, say=lambda line: None) == 0
    assert len(seen) == 1 and seen[0] > frozen_before + 1000
    assert gc.get_freeze_count() == frozen_before  # handed back


def _spiral_cycle_errors_pct(model, tmp_path: Path, sauce: str, seed: int, **adapt) -> tuple[list[float], Path]:
    """The width error of each squeeze cycle of ``sauce``'s spiral at 15 mm from a 400 ml
    bottle on the simulated cell ``seed``, % of the target, scored against the deposit's
    true widths, and the run's record (``adapt``: the request's adapt / read_widths)."""
    drawing = order_strokes(place_on_plate(load_drawing(SPIRAL), SIM_CELL.plate))
    drawing = Drawing(tuple(dataclasses.replace(s, sauce=sauce) for s in drawing.strokes))
    cell = SimCell(seed=seed)
    request = runner.DrawRequest(sauces=(sauce,), drawing=drawing, width_mm=15.0, fill_ml=400.0, **adapt)
    record = RunRecord.create(tmp_path / "runs")
    hooks = runner.Hooks(confirm=lambda lines: True, true_density_g_ml=cell.density_g_ml)
    assert runner.execute(cell, SIM_CELL, model, request, record, hooks, say=lambda line: None) == 0
    return [width_score(w, 15.0).error_pct for w in cell.true_widths_mm()], record.path


def test_adapt_reading_widths_brings_the_later_cycles_to_the_width(model, tmp_path):
    # Honey mustard's spiral at 15 mm (bench/adapt_bench.py's, cell seed 3): open loop its
    # cycles drift wider as the bottle empties (18-57 % from the third on, with the shipped
    # model at e0e690a).
    open_loop, _ = _spiral_cycle_errors_pct(model, tmp_path / "open", "honey_mustard", 3)
    errors, path = _spiral_cycle_errors_pct(model, tmp_path, "honey_mustard", 3, adapt=True, read_widths=True)
    doc = json.loads((path / "adaptation.json").read_text())
    widths = doc["widths"]
    assert [w["cycle"] for w in widths] == [c["cycle"] for c in doc["cycles"]] and len(widths) >= 6
    assert sum(w["used"] for w in widths) >= len(widths) - 1, [w["reason"] for w in widths]
    # Scored against the deposit's true widths: the cycles after two readings within 10 % on
    # average, less than half of what the open loop's drift to.
    assert np.mean(errors[2:]) < 10.0 and np.mean(errors[2:]) < 0.5 * np.mean(open_loop[2:]), (errors, open_loop)
    # Each cycle after the first was planned with the curve scaled by what the widths said.
    log = (path / "events.log").read_text()
    assert f"stacking scale {widths[1]['scale_before']:.3f} → {widths[1]['scale_after']:.3f}" in log


def test_adapt_on_a_cell_that_cannot_weigh_is_refused_before_anything_moves(model, tmp_path):
    class NoScaleCell(SimCell):
        weigh_at_rest = None  # type: ignore[assignment]

    cell = NoScaleCell(seed=2)
    request = runner.DrawRequest(sauces=("ketchup",), line_mm=60.0, width_mm=10.0, adapt=True)
    record = RunRecord.create(tmp_path / "runs")
    hooks = runner.Hooks(confirm=lambda lines: True)
    assert runner.execute(cell, SIM_CELL, model, request, record, hooks, say=lambda line: None) == runner.EXIT_BAD_INPUT
    outcome = json.loads((record.path / "outcome.json").read_text())
    assert "weighs the bottle at rest" in outcome["reason"] and cell.strokes == []


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--plan-only", "--explore-from", "x.h5:t1", "--out", "p.json", "--adapt"], "drop it with --plan-only"),
        (["--sim", "--resume", "runs/x", "--adapt"], "drop --adapt"),
        (["--sim", "--line-mm", "60", "--width-mm", "8", "--read-widths"], "add --adapt"),
        (["--sim", "--line-mm", "60", "--width-mm", "8", "--adapt", "--read-widths", "--dry-run"], "draws nothing"),
    ],
)
def test_adapt_usage_errors(argv, message, capsys):
    assert _draw(argv + (["--line-mm", "60", "--width-mm", "8"] if "--plan-only" in argv else [])) == 2
    assert message in capsys.readouterr().err


def test_a_request_reads_widths_only_of_cycles_adapt_draws():
    for adapt, dry_run in ((False, False), (True, True)):
        with pytest.raises(ValueError, match="needs adapt, no dry_run"):
            runner.DrawRequest(
                sauces=("ketchup",), line_mm=60.0, width_mm=10.0, adapt=adapt, dry_run=dry_run, read_widths=True
            )
