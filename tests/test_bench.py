"""The benchmark scripts (``bench/``) stay in step with the library they measure: what they
build and score is what their docstrings and the library's defaults say."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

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
