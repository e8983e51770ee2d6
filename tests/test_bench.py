"""The benchmark scripts (``bench/``) stay in step with the library they measure: what they
build and score is what their docstrings and the library's defaults say."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench"


@pytest.fixture(scope="module")
def bench():
    """Import a ``bench/<name>.py`` script by name (bench/ is a folder of scripts)."""
    sys.path.insert(0, str(BENCH))
    try:
        yield importlib.import_module
    finally:
        sys.path.remove(str(BENCH))


def test_plan_bench_plans_twenty_strokes(bench):
    drawing = bench("plan_bench").twenty_strokes()
    assert len(drawing.strokes) == 20
    assert {s.sauce for s in drawing.strokes} == {"ketchup", "chocolate_syrup"}


def test_refine_bench_scores_the_default_refinement(bench):
    from fit.greybox_fit import REFINE_PRIOR_WEIGHT, REFINE_STEPS

    settings = bench("refine_bench").SETTINGS
    assert (0, 0.0) in settings  # the encoder alone, the baseline of every row
    assert (REFINE_STEPS, REFINE_PRIOR_WEIGHT) in settings


def test_jobs_bench_times_the_contract_plan_only_command(bench, tmp_path):
    jobs = bench("jobs_bench").job_commands(Path("data/bench.h5"), "t00420", tmp_path)
    assert set(jobs) == set(bench("jobs_bench").TARGET_S)
    plan = jobs["plan-only"]
    # DATA_FORMAT.md §5: run.draw --model M --explore-from DATA:TRIAL --line-mm --width-mm --plan-only --out
    for flag in ("--model", "--explore-from", "--line-mm", "--width-mm", "--plan-only", "--out"):
        assert flag in plan
    assert plan[plan.index("--explore-from") + 1] == "data/bench.h5:t00420"
    assert jobs["sim-heart"][:6] == ["-m", "run.draw", "--sim", "--drawing", "data/drawings/heart.svg", "--yes"]


def test_greybox_bench_tables_carry_every_run(bench):
    run = {
        "label": "all train trials",
        "train_trials": 420,
        "flow_error_ml_s": 0.09722,
        "stacking_error_ml_cm": 0.05064,
        "viscosity_median_abs_log10_error": 0.1843,
        "fill_mean_abs_error_pct": 7.026,
        "fit_seconds": 27.1,
        "predict_ms_per_trial": 0.36,
        "per_liquid": {
            "maple_syrup": {
                "flow_error_ml_s": 0.035,
                "stacking_error_ml_cm": None,
                "viscosity_true_cp": 152.5,
                "viscosity_pred_cp": 233.2,
                "fill_error_pct": 3.05,
            }
        },
    }
    mlp = {"label": "paper MLP, all train trials", "train_trials": 420, "flow_error_ml_s": 0.103}
    mlp |= {"stacking_error_ml_cm": 0.055, "fit_seconds": 3.8}
    summary, per_sauce = bench("greybox_bench").result_tables([run], [mlp], "simulated cell seed 0")
    assert summary["rows"] == [
        ["grey-box, all train trials", 420, 0.097, 0.051, 0.18, 7.0, 27.1, 0.36],
        ["paper MLP, all train trials", 420, 0.103, 0.055, None, None, 3.8, None],
    ]
    assert per_sauce["rows"] == [["maple_syrup", 0.035, None, "152 / 233", 3.0]]


def test_worlds_validation_split_hides_the_test_sauces(bench):
    from sim.world import REFERENCE

    worlds = bench("worlds")
    shelf = [s.name for s in REFERENCE.train_sauces]
    from ka.dataset_records import Dataset, Liquid

    liquids = {n: Liquid(n, "train", 1.0, 10.0) for n in shelf} | {"maple_syrup": Liquid("maple_syrup", "test", 1.3, 1)}
    ds = Dataset(None, None, "simulated cell seed 0", liquids, {})  # type: ignore[arg-type]
    val = worlds.validation_split(ds, shelf)
    held = sorted(n for n, liq in val.liquids.items() if liq.split == "test")
    assert held == sorted(shelf[i] for i in worlds.VALIDATION_POSITIONS)
    assert "maple_syrup" not in val.liquids
    # The other folds hold out other liquids, none twice.
    folds = [
        {n for n, liq in worlds.validation_split(ds, shelf, k).liquids.items() if liq.split == "test"}
        for k in range(len(worlds.VALIDATION_FOLDS))
    ]
    assert all(len(f) == 4 for f in folds) and len(set().union(*folds)) == 4 * len(folds)


def test_worlds_validation_draws_lines_at_the_test_fills_only(bench):
    """Validation draws lines on each held-out liquid's trials nearest the test sauces' fills
    (as many per liquid as the test draws), never on a train liquid's."""
    from ka.dataset_records import Dataset, Liquid, Trial

    worlds = bench("worlds")
    liquids = {"held": Liquid("held", "test", 1.0, 10.0), "kept": Liquid("kept", "train", 1.0, 10.0)}
    fills = {"held": [130.0, 204.0, 296.5, 407.5, 500.0], "kept": [204.0, 296.5]}
    trials = {
        f"t{liquid}{f:.0f}": Trial(f"t{liquid}{f:.0f}", liquid, f, 0.0, None, None)  # type: ignore[arg-type]
        for liquid, fs in fills.items()
        for f in fs
    }
    ds = Dataset(None, None, "simulated cell seed 0", liquids, trials)  # type: ignore[arg-type]
    picked = worlds.validation_line_trials(ds, [200.0, 300.0, 400.0, 500.0])
    assert picked == ("theld204", "theld296", "theld408", "theld500")


def test_worlds_scores_how_often_each_width_band_rule_holds_the_drawn_width(bench):
    from fit.evaluate import StrokeResult
    from fit.metrics import width_score

    def line(mean_mm: float, bands: dict) -> dict:
        return {"result": StrokeResult(width_score(np.full(100, mean_mm), 10.0), 1, [], None, [], bands)}

    rows = [
        line(11.0, {"extremes": (5.0, 20.0), "quadrature": (8.0, 12.0)}),
        line(14.0, {"extremes": (5.0, 20.0), "quadrature": (8.0, 12.0)}),
        line(9.0, {}),  # curves without bands: not counted
        {"result": StrokeResult(None, 0, [], "refused", [], {"extremes": (1.0, 2.0)})},  # not drawn
    ]
    got = bench("worlds").width_band_scores(rows)
    assert got == {
        "width_band_coverage_extremes": 1.0,
        "width_band_half_pct_extremes": 75.0,
        "width_band_coverage_quadrature": 0.5,
        "width_band_half_pct_quadrature": 20.0,
    }


@pytest.mark.slow
def test_worlds_benchmark_runs_end_to_end_on_a_quick_world(bench, tmp_path):
    """The cross-world benchmark on a few liquids of a quick world: it collects, fits both
    methods, scores against truth and the measurement (and the grey-box calibrated on
    squeezes), draws the lines and writes a result that bench/make_docs.py renders."""
    out = tmp_path / "worlds.json"
    argv = ["--worlds", "meniscus", "--quick", "--data-dir", str(tmp_path), "--out", str(out), "--calibrate"]
    argv += ["--attribute", "--test-line", "landed"]
    argv += ["--liquids", "ketchup,honey_bbq,ranch,sour_cream,hollandaise"]
    assert bench("worlds").main(argv) == 0
    import json

    doc = json.loads(out.read_text())
    scores = doc["details"]["worlds"]["meniscus"]["scores"]
    calibrated = ("greybox-calibrated", "greybox-calibrated-other-fill")
    lined = ("greybox-calibrated-line", "greybox-calibrated-other-fill-line")
    methods = ("greybox", "paper-mlp", *calibrated, *lined)
    attributed = {m + suffix for m in methods for suffix in ("+true-stacking", "+true-flow")}
    assert set(scores) == {*methods, "oracle", *attributed}
    for method in methods:
        s = scores[method]
        assert 0 < s["flow_truth_ml_s"] < 5 and 0 < s["stacking_truth_ml_cm"] < 5
        assert s["drawn"] > 0 and s["lines"] == 2 * 4  # 2 test trials (quick) x 4 widths
    for method in attributed:  # the same lines, width only
        assert scores[method]["lines"] == 2 * 4 and "flow_truth_ml_s" not in scores[method]
        assert set(s["per_width"]) == {"5", "10", "15", "20"}
    # The test line moves the stacking curve, not the flow.
    assert scores["greybox-calibrated-line"]["flow_truth_ml_s"] == scores["greybox-calibrated"]["flow_truth_ml_s"]
    assert (
        scores["greybox-calibrated-line"]["stacking_truth_ml_cm"]
        != scores["greybox-calibrated"]["stacking_truth_ml_cm"]
    )
    # Calibrated on its own squeeze, the flow is nearer what that squeeze measured.
    assert scores["greybox-calibrated"]["flow_measured_ml_s"] < scores["greybox"]["flow_measured_ml_s"]
    assert 0.0 <= scores["greybox"]["band_coverage_flow"] <= 1.0
    # Every point's band ratio is kept (bench/band_selection.py pools them over the folds).
    ratios_flow = np.asarray(scores["greybox"]["band_ratios_flow"])
    assert ratios_flow.size == 2 * 18 and np.all(np.diff(ratios_flow) >= 0)
    assert scores["greybox"]["band_scale_for_level_flow"] == pytest.approx(np.quantile(ratios_flow, 0.8), rel=1e-3)
    assert scores["oracle"]["width_error_pct"] < scores["greybox"]["width_error_pct"] + 50
    ratios = doc["details"]["worlds"]["meniscus"]["ratios"]
    assert ratios["flow_truth_ml_s"] == pytest.approx(
        scores["greybox"]["flow_truth_ml_s"] / scores["paper-mlp"]["flow_truth_ml_s"]
    )
    make_docs = bench("make_docs")
    rendered = "\n".join(make_docs.render_result(doc))
    assert "Grey-box / paper-MLP error ratio" in rendered and "Calibrated on one squeeze" in rendered
    assert "Where the width error comes from" in rendered and "one squeeze and one test line" in rendered


def test_worlds_selection_merges_validation_runs_and_refuses_others(bench, tmp_path, capsys):
    import json

    def run(greybox: dict, flow: float) -> dict:
        scores = {"greybox": {"flow_truth_ml_s": flow}, "paper-mlp": {"flow_truth_ml_s": 0.2}, "oracle": {}}
        return {
            "command": "python bench/worlds.py --validate --out x.json",
            "details": {"config": {"greybox": greybox}, "worlds": {"meniscus": {"scores": scores}}},
        }

    selection = bench("worlds_selection")
    paths = []
    for i, (greybox, flow) in enumerate([({}, 0.1), ({"viscometer_weight": 1.0}, 0.09)]):
        paths.append(tmp_path / f"v{i}.json")
        paths[-1].write_text(json.dumps(run(greybox, flow)))
    out = tmp_path / "sel.json"
    assert selection.main([*map(str, paths), "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["tables"][0]["rows"]
    assert [(r[0], r[1], r[2]) for r in rows] == [
        ("defaults of commit None", "meniscus", 0.1),
        ("(paper MLP)", "meniscus", 0.2),  # once, whichever run had it first
        ("viscometer_weight=1.0", "meniscus", 0.09),
    ]
    # Another fold of held-out liquids is labelled with it.
    folded = run({}, 0.1)
    folded["details"]["config"]["fold"] = 1
    assert selection.rows_of(folded)[0][0] == "defaults of commit None [fold 1]"
    # A run that names its code (bench/worlds.py --label, e.g. a branch) is labelled with
    # that name and its commit, before any overrides.
    named = run({"seed": 1}, 0.1)
    named["details"]["config"]["label"] = "pad play (branch exp)"
    named["run"] = {"commit": "abc1234"}
    assert selection.rows_of(named)[0][0] == "pad play (branch exp) (commit abc1234), seed=1"
    # Overrides measured at a known commit say which (the defaults under them change).
    later = run({"seed": 1}, 0.1)
    later["run"] = {"commit": "abc1234"}
    assert selection.rows_of(later)[0][0] == "seed=1 (commit abc1234)"
    # A calibrated method is labelled as such (with its steps where the run set them).
    doc = run({}, 0.1)
    doc["details"]["config"]["calibrate_steps"] = 75
    doc["details"]["worlds"]["meniscus"]["scores"]["greybox-calibrated"] = {"flow_truth_ml_s": 0.03}
    assert ["defaults of commit None; greybox-calibrated, 75 steps", "meniscus", 0.03] in [
        r[:3] for r in selection.rows_of(doc)
    ]
    # --append keeps the table written before (its inputs gone) and adds the new run's rows.
    for p in paths:
        p.unlink()
    later = tmp_path / "v2.json"
    later.write_text(json.dumps(run({"spline_observation": True}, 0.08)))
    assert selection.main([str(later), "--out", str(out), "--append"]) == 0
    doc = json.loads(out.read_text())
    assert [r[0] for r in doc["tables"][0]["rows"]] == [
        "defaults of commit None",
        "(paper MLP)",
        "viscometer_weight=1.0",
        "spline_observation=True",  # its MLP row is already there
    ]
    assert len(doc["details"]["runs"]) == 3 and doc["command"].endswith(str(later))
    assert selection.main([str(later), "--out", str(tmp_path / "none.json"), "--append"]) == 2
    assert "does not exist" in capsys.readouterr().err
    not_validation = tmp_path / "test.json"
    not_validation.write_text(json.dumps({**run({}, 0.1), "command": "python bench/worlds.py"}))
    assert selection.main([str(not_validation), "--out", str(out)]) == 2
    assert "not bench/worlds.py --validate results" in capsys.readouterr().err


def test_worlds_selection_averages_a_setting_over_its_three_folds(bench):
    selection = bench("worlds_selection")

    def row(label: str, world: str, flow: float, width: float | None) -> list:
        return [label, world, flow, 0.1, width, 0.2, 0.0, *([None] * 6)]

    rows = [
        row("defaults of commit a", "meniscus", 0.09, 40.0),
        row("(paper MLP)", "meniscus", 0.2, 90.0),
        row("x=1", "meniscus", 0.3, 10.0),  # measured again below: the later row counts
        row("defaults of commit a [fold 1]", "meniscus", 0.12, 50.0),
        row("defaults of commit a [fold 2]", "meniscus", 0.06, None),  # not drawn
        row("x=1", "meniscus", 0.08, 30.0),
        row("x=1 [fold 1]", "meniscus", 0.10, 45.0),
        row("x=1 [fold 2]", "meniscus", 0.09, 36.0),
        row("y=2", "meniscus", 0.05, 20.0),  # one fold only: no mean
        row("defaults of commit b", "meniscus", 0.09, 40.0),  # the same numbers as commit a's
        row("defaults of commit b [fold 1]", "meniscus", 0.12, 50.0),
        row("defaults of commit b [fold 2]", "meniscus", 0.06, None),
        row("x=1 [fold 1]; greybox-calibrated", "meniscus", 0.03, 20.0),
    ]
    assert selection.setting_and_fold("x=1 [fold 1]; greybox-calibrated") == ("x=1; greybox-calibrated", 1)
    assert selection.fold_means(rows) == [
        ["defaults of commit a = defaults of commit b", "meniscus", 0.09, 0.1, None, 0.2, "40.0 / 50.0 / –"],
        ["x=1", "meniscus", 0.09, 0.1, 37.0, 0.2, "30.0 / 45.0 / 36.0"],
    ]


def test_adapt_bench_on_another_world_needs_a_model_fitted_there(bench, tmp_path, capsys):
    # The shipped model is the reference world's: on another world it would measure a model
    # on a cell it was not fitted for, so the bench refuses before drawing anything.
    out = tmp_path / "adapt.json"
    with pytest.raises(SystemExit) as exc:
        bench("adapt_bench").main(["--world", "springback", "--out", str(out)])
    assert exc.value.code == 2 and "give --model" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_adapt_bench_scores_every_cycle_open_loop_and_adapted(bench, tmp_path):
    out = tmp_path / "adapt.json"
    argv = ["--sauces", "honey_mustard", "--drawing", "data/drawings/heart.svg", "--width-mm", "15", "--out", str(out)]
    assert bench("adapt_bench").main(argv) == 0
    import json

    doc = json.loads(out.read_text())
    r = doc["details"]["results"]["honey_mustard"]
    for mode in ("open", "adapt"):
        assert r[mode]["rc"] == 0 and len(r[mode]["cycle_error_pct"]) >= 2
        assert all(0 <= e < 200 for e in r[mode]["cycle_error_pct"])
    # The weighed fill at the end is the bottle's; the update is timed once per cycle.
    assert abs(r["adapt"]["estimated_fill_ml"] - r["adapt"]["true_fill_ml"]) < 0.03 * r["adapt"]["true_fill_ml"]
    assert len(r["adapt"]["update_s"]) == len(r["adapt"]["cycle_error_pct"]) and r["open"]["update_s"] == []
    rows = doc["tables"][0]["rows"]
    assert [row[0] for row in rows] == ["honey_mustard", "all these sauces"]  # --sauces: not the test set
    # How each run ended is kept and shown: both drew the whole heart.
    assert r["adapt"]["status"] == r["open"]["status"] == "completed"
    assert rows[0][-2:] == ["drawn", "drawn"] and rows[1][-2:] == ["1 of 1 drawn", "1 of 1 drawn"]
    # With the widths read (--read-widths, the line form named): the title says so, every
    # cycle is still drawn and scored.
    widths = tmp_path / "widths.json"
    assert bench("adapt_bench").main([*argv[:-1], str(widths), "--read-widths", "--width-form", "line"]) == 0
    doc = json.loads(widths.read_text())
    assert "--read-widths (line form)" in doc["title"]
    adapted = doc["details"]["results"]["honey_mustard"]["adapt"]
    assert adapted["rc"] == 0 and len(adapted["cycle_error_pct"]) == len(adapted["update_s"]) >= 2


def test_a_run_is_dirty_for_changed_code_not_for_regenerated_results(bench, tmp_path, monkeypatch):
    """``benchmeta.run_context``'s ``dirty``: a changed source file makes a run dirty; the
    benchmarks' own outputs (results, the report, the generated docs) do not."""
    import subprocess

    meta = bench("benchmeta")
    repo = tmp_path / "repo"
    for rel in ("ka/a.py", "bench/results/r.json", "report/report.md", "docs/benchmarks.md"):
        (repo / rel).parent.mkdir(parents=True, exist_ok=True)
        (repo / rel).write_text("0\n")

    def git(*args: str) -> None:
        subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True)

    git("init", "-q")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "init")
    monkeypatch.setattr(meta, "REPO", repo)
    assert meta.run_context()["dirty"] is False
    for rel in ("bench/results/r.json", "report/report.md", "docs/benchmarks.md"):
        (repo / rel).write_text("1\n")
    assert meta.run_context()["dirty"] is False
    (repo / "ka/a.py").write_text("1\n")
    assert meta.run_context()["dirty"] is True


def test_draw_window_integrates_the_flow_over_the_lines_window(bench):
    """``draw_window.window_volume_ml``: the volume between two times off the grid, ml."""
    window_volume_ml = bench("draw_window").window_volume_ml
    t = np.arange(0.0, 5.01, 0.05)
    assert window_volume_ml(t, np.full_like(t, 2.0), 1.02, 3.02) == pytest.approx(4.0, rel=1e-12)
    ramp = 3.0 * t  # ml/s: the volume from a to b is 1.5 (b² - a²)
    assert window_volume_ml(t, ramp, 0.33, 2.71) == pytest.approx(1.5 * (2.71**2 - 0.33**2), rel=1e-12)
    assert window_volume_ml(t, ramp, 2.0, 2.0) == 0.0


def test_sysid_flow_index_rows_compare_each_liquid_with_its_truth(bench):
    """``sysid_flow_index``: a row per liquid with the identified and the true parameters;
    the mean flow-index error skips liquids without a true row."""
    from sim.liquids import SAUCES

    mod = bench("sysid_flow_index")
    truth = {s.name: s for s in SAUCES}
    identified = {
        "yield_stress_pa": np.array([20.0, 1.0]),
        "consistency_pa_sn": np.array([10.0, 0.5]),
        "flow_index": np.array([0.45, 0.7]),
    }
    rows = mod.identified_rows(["ketchup", "not_a_sauce"], identified, truth)
    assert rows[0][:3] == ["ketchup", 20.0, truth["ketchup"].yield_stress_pa]
    assert rows[0][5:] == [0.45, truth["ketchup"].flow_index]
    assert rows[1][2] is None and rows[1][6] is None
    assert mod.mean_flow_index_error(rows) == pytest.approx(abs(0.45 - truth["ketchup"].flow_index))


def test_scale_lag_volumes_and_medians(bench):
    """``scale_lag``: the volume by each time of a flow (trapezoids from 0 s), and the medians
    of each reading's ratio skip the rows without one."""
    mod = bench("scale_lag")
    t = np.arange(0.0, 4.001, 0.02)
    np.testing.assert_allclose(mod.volume_by_ml(t, 2.0 * t), [1.0, 4.0, 9.0, 16.0], rtol=1e-9)
    row = ["water", 200.0]
    rows = [row + [1.0, 0.5, 1.2, 0.9] * 4, row + [0.01, None, None, None] + [2.0, 0.7, 1.0, 1.1] * 3]
    medians = mod.median_ratios(rows)
    assert medians[0] == [1.0, 0.5, 1.2, 0.9, 1]
    assert medians[1] == [2.0, 0.6, 1.1, 1.0, 2]


def test_bead_capacity_holds_the_shape_only_for_liu_and_mei(bench):
    """bench/bead_capacity.py: the fixed law keeps Liu & Mei's shape, the learned one moves
    it and fits the meniscus world's plateau-arrested pastes better."""
    import jax

    from sim.world import world_by_name

    bc = bench("bead_capacity")
    world = world_by_name("meniscus")
    pastes = [s for s in world.train_sauces if s.yield_stress_pa >= 10.0][:5]
    with jax.enable_x64(True):
        truth = np.array([bc.true_stacking_ml_cm(world, s, 40.0) for s in pastes])
        assert np.all(np.diff(truth, axis=1) > 0)
        errors = {}
        for learn in (False, True):
            fitted, const = bc.fit_law(bc.shelf_liquids(pastes), truth, learn, steps=400)
            errors[learn] = float(np.mean(np.abs(np.log(fitted / truth))))
            if not learn:
                assert const["yield_exponent"] == pytest.approx(1.5, rel=1e-6)
            else:
                assert const["yield_exponent"] < 1.4
    assert errors[True] < 0.7 * errors[False]


def test_stream_labels_reads_each_train_streams_excess_over_the_true_curve(bench, monkeypatch, tmp_path):
    """bench/stream_labels.py: a label 0.05 ml/cm above the world's true curve at its width is
    0.5 ml of excess over the 10 cm stream; test sauces and liquids without streams are left
    out."""
    from types import SimpleNamespace

    from ka.cellconfig import SIM_CELL
    from sim.deposit import BeadLiquid
    from sim.oracle import age_when_read_s, stacking_ml_cm
    from sim.world import world_by_name

    sl = bench("stream_labels")
    world = world_by_name("meniscus")
    s = next(r for r in world.train_sauces if r.name == "ketchup")
    bead = BeadLiquid.of_row(s)
    widths = np.array([6.0, 9.0, 14.0])
    truth = stacking_ml_cm(world, bead, age_when_read_s(SIM_CELL.squeeze_profile, world), widths)
    stacking = SimpleNamespace(volume_per_length_ml_cm=truth + 0.05, thickness_mm=widths)
    liquids = {
        "ketchup": SimpleNamespace(split="train", stacking=stacking),
        "water": SimpleNamespace(split="train", stacking=None),
        "tahini": SimpleNamespace(split="test", stacking=stacking),
    }
    seen = []
    monkeypatch.setattr(sl, "load_dataset", lambda path: seen.append(path) or SimpleNamespace(liquids=liquids))
    excess = sl.label_excess_ml("meniscus", tmp_path)
    assert seen == [tmp_path / "meniscus-seed0.h5"]
    assert list(excess) == ["ketchup"]
    np.testing.assert_allclose(excess["ketchup"], 0.5, atol=1e-6)


def test_calibration_selection_predicts_wholly_from_each_members_own_parameters(bench):
    """The ensemble's members each get their own row of a calibration's raw parameters: given
    every member's encoder estimate as the "calibration", the stacking and flow curves are
    the ensemble's own open-loop ones (a member given another's row, or the encoder's stacking
    kept, would differ: the members' estimates are not the same)."""
    import dataclasses

    from fit.model import SauceCalibration, feature_rows, load_model
    from physics import greybox

    model = load_model(Path(__file__).resolve().parent.parent / "data" / "models" / "greybox-sim")
    features = model.normaliser.mean[None] * np.array([[1.0], [0.97]])
    raws = [
        np.asarray(greybox.encode(m.params, m.normaliser(feature_rows(m.normaliser, features)).astype(np.float32)))
        for m in model.members
    ]
    assert np.max(np.abs(raws[0] - raws[1])) > 1e-3
    blank = SauceCalibration("t", np.zeros(5), {}, {}, 0.0, 0.0, np.zeros(18))
    cals = [dataclasses.replace(blank, raw=np.stack([r[i] for r in raws])) for i in range(features.shape[0])]
    got = bench("calibration_selection").params_predictions(model, features, cals)
    want = model.predict_features(features)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g.stacking_ml_cm, w.stacking_ml_cm, rtol=1e-4)
        np.testing.assert_allclose(g.flow_ml_s, w.flow_ml_s, atol=1e-4)
    swapped = [dataclasses.replace(c, raw=c.raw[::-1]) for c in cals]
    other = bench("calibration_selection").params_predictions(model, features, swapped)
    assert np.max(np.abs(other[0].stacking_ml_cm - want[0].stacking_ml_cm)) > 1e-4


def test_band_selection_pools_the_folds_and_picks_the_factor_that_holds_the_level(bench, tmp_path, capsys):
    import json

    from fit.bands import BAND_LEVEL

    rng = np.random.default_rng(0)

    def run(fold: int, widen: dict, scale: float) -> dict:
        # Unit ratios |error| / unwidened half-width: half-normal, so the factor for 80 % is
        # scale · 1.2816 (meniscus's errors twice the reference world's); a run stores them
        # over its widened half-width.
        worlds = {}
        for world, world_scale in (("reference", scale / 2.0), ("meniscus", scale)):
            unit = {c: np.abs(world_scale * rng.standard_normal(4000)) for c in ("flow", "stacking")}
            scores = {f"band_ratios_{c}": (unit[c] / widen[c]).tolist() for c in unit}
            worlds[world] = {"scores": {"greybox": scores}}
        config = {"greybox": {}, "band_widen": widen, "fold": fold}
        return {
            "command": "python bench/worlds.py --validate --out x.json",
            "details": {"config": config, "worlds": worlds},
        }

    widen = {"flow": 1.3, "stacking": 2.9}
    paths = []
    for fold in range(3):
        paths.append(tmp_path / f"f{fold}.json")
        paths[-1].write_text(json.dumps(run(fold, widen, 0.5)))
    out = tmp_path / "band.json"
    assert bench("band_selection").main([*map(str, paths), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    for curve in ("flow", "stacking"):  # the world that needs the wider band sets it
        assert doc["details"]["chosen"][curve] == pytest.approx(0.5 * 1.2816, abs=0.02)
    rows = {(r[0], r[1]): r for r in doc["tables"][0]["rows"]}
    assert rows[("all worlds", "flow")][2] == 6 * 4000  # three folds of two worlds pooled
    assert rows[("reference", "flow")][4] == pytest.approx(0.25 * 1.2816, abs=0.02)
    # The runs' wide factors held nearly everything; the chosen one holds the level on the
    # world that set it and more on the other.
    assert rows[("meniscus", "stacking")][3] > 0.99
    assert rows[("meniscus", "stacking")][5] == pytest.approx(BAND_LEVEL, abs=0.02)
    assert rows[("meniscus", "stacking")][5] >= BAND_LEVEL and rows[("reference", "stacking")][5] > 0.95
    # Runs of other factors, or of a bench/worlds.py that stored no ratios, are refused.
    other = tmp_path / "other.json"
    other.write_text(json.dumps(run(1, {"flow": 1.0, "stacking": 2.9}, 0.5)))
    assert bench("band_selection").main([str(paths[0]), str(other), "--out", str(out)]) == 2
    assert "different band_widen factors" in capsys.readouterr().err
    old = run(0, widen, 0.5)
    del old["details"]["config"]["band_widen"]
    other.write_text(json.dumps(old))
    assert bench("band_selection").main([str(other), "--out", str(out)]) == 2
    assert "rerun it with this commit's bench/worlds.py" in capsys.readouterr().err
