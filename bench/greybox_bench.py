"""Benchmark of the grey-box model on a dataset's test liquids (issue 3's targets).

    python bench/greybox_bench.py --data data/bench.h5 [--seed 0] [--out bench/results/greybox_bench.json]

Fits on the train liquids (all trials, then 10 % of them), predicts every test trial and
reports, in the paper's metric: flow-curve error (ml/s), stacking-curve error (ml/cm),
viscosity estimates (median |log10 error| against the dataset's viscometer readings),
fill error (%), fit wall time (cold: no compilation cache) and prediction time per trial
after compilation; the paper's MLP on the same trials for reference. Writes
``bench/results/greybox_bench.json`` (``bench/benchmeta.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import benchmeta
import numpy as np

from fit.data import trial_arrays
from fit.greybox_fit import FitConfig, fit_greybox
from fit.model import GreyBoxModel, base_config
from fit.train import subsample
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, curve_error
from ka.dataset import load_dataset
from physics.params import geometry_of


def curve_scores(q: np.ndarray, lam: np.ndarray, test) -> dict:
    """The paper's curve errors of predicted curves [n, 18] and [n, 10] on ``test``."""
    flow_err = curve_error(q, test.flow_ml_s, FLOW_T_S)
    has = test.has_stacking
    stack_err = curve_error(lam[has], test.stacking_ml_cm[has], STACKING_WIDTHS_MM) if has.any() else np.array([np.nan])
    return {
        "flow_error_ml_s": float(flow_err.mean()),
        "stacking_error_ml_cm": float(np.nanmean(stack_err)),
        "flow_error_per_liquid": {n: float(flow_err[np.array(test.liquid_names) == n].mean()) for n in test.liquids},
    }


def paper_mlp_run(train, test, seed: int, label: str) -> dict:
    from fit.baselines.paper_mlp import fit_paper_model

    t0 = time.perf_counter()
    model = fit_paper_model(
        train.feature, train.flow_ml_s, np.nan_to_num(train.stacking_ml_cm), train.has_stacking, seed
    )
    fit_s = time.perf_counter() - t0
    q, lam = model.predict(test.feature)
    return {
        "label": label,
        "train_trials": len(train.ids),
        "fit_seconds": round(fit_s, 1),
        **curve_scores(q, lam, test),
    }


def evaluate(model: GreyBoxModel, test) -> dict:
    preds = model.predict_features(test.feature)
    q = np.array([p.flow_ml_s for p in preds])
    lam = np.array([p.stacking_ml_cm for p in preds])
    scores = curve_scores(q, lam, test)
    has = test.has_stacking
    visc = np.array([p.properties["viscosity_cp_at_10_per_s"] for p in preds])
    fill = np.array([p.properties["fill_ml"] for p in preds])
    log_err = np.abs(np.log10(visc) - np.log10(test.viscosity_cp))
    per_liquid = {}
    for name in test.liquids:
        m = np.array(test.liquid_names) == name
        per_liquid[name] = {
            "flow_error_ml_s": scores["flow_error_per_liquid"][name],
            "stacking_error_ml_cm": float(
                curve_error(lam[m & has], test.stacking_ml_cm[m & has], STACKING_WIDTHS_MM).mean()
            )
            if (m & has).any()
            else None,
            "viscosity_true_cp": float(test.viscosity_cp[m][0]),
            "viscosity_pred_cp": float(np.median(visc[m])),
            "fill_error_pct": float(np.mean(np.abs(fill[m] - test.fill_ml[m]) / test.fill_ml[m]) * 100),
        }
    return {
        "flow_error_ml_s": scores["flow_error_ml_s"],
        "stacking_error_ml_cm": scores["stacking_error_ml_cm"],
        "viscosity_median_abs_log10_error": float(np.median(log_err)),
        "fill_mean_abs_error_pct": float(np.mean(np.abs(fill - test.fill_ml) / test.fill_ml) * 100),
        "per_liquid": per_liquid,
    }


def fit_and_score(ds, train, test, cfg: FitConfig, label: str) -> dict:
    geom = geometry_of(ds.bottle, ds.squeeze_profile)
    t0 = time.perf_counter()
    result = fit_greybox(train, geom, cfg)
    fit_s = time.perf_counter() - t0
    model = GreyBoxModel(result.params, base_config(ds.bottle, ds.squeeze_profile, result.normaliser, cfg.seed))
    scores = evaluate(model, test)
    model.predict_features(test.feature[:1])  # compile for batch size 1
    t1 = time.perf_counter()
    reps = 20
    for i in range(reps):
        model.predict_features(test.feature[i % len(test.ids) :][:1])
    predict_ms = (time.perf_counter() - t1) / reps * 1000
    return {
        "label": label,
        "train_trials": len(train.ids),
        "fit_seconds": round(fit_s, 1),
        "predict_ms_per_trial": round(predict_ms, 2),
        **scores,
    }


def result_tables(runs: list[dict], reference: list[dict], source: str) -> list[dict]:
    """The summary table (grey-box and paper-MLP runs) and the per-sauce table of the first
    grey-box run, as ``benchmeta`` tables."""
    rows = [
        [
            f"grey-box, {r['label']}",
            r["train_trials"],
            round(r["flow_error_ml_s"], 3),
            round(r["stacking_error_ml_cm"], 3),
            round(r["viscosity_median_abs_log10_error"], 2),
            round(r["fill_mean_abs_error_pct"], 1),
            r["fit_seconds"],
            r["predict_ms_per_trial"],
        ]
        for r in runs
    ]
    rows += [
        [
            r["label"],
            r["train_trials"],
            round(r["flow_error_ml_s"], 3),
            round(r["stacking_error_ml_cm"], 3),
            None,
            None,
            r["fit_seconds"],
            None,
        ]
        for r in reference
    ]
    summary = benchmeta.table(
        f"Test sauces of {source}",
        [
            "model",
            "train trials",
            "flow error, ml/s",
            "stacking error, ml/cm",
            "viscosity, median |log10 error|",
            "fill error, %",
            "fit, s",
            "predict, ms/trial",
        ],
        rows,
    )
    first = runs[0]
    per_sauce = benchmeta.table(
        f"Per test sauce, grey-box, {first['label']}",
        ["sauce", "flow error, ml/s", "stacking error, ml/cm", "viscosity true / predicted, cP", "fill error, %"],
        [
            [
                name,
                round(s["flow_error_ml_s"], 3),
                None if s["stacking_error_ml_cm"] is None else round(s["stacking_error_ml_cm"], 3),
                f"{s['viscosity_true_cp']:.0f} / {s['viscosity_pred_cp']:.0f}",
                round(s["fill_error_pct"], 1),
            ]
            for name, s in first["per_liquid"].items()
        ],
    )
    return [summary, per_sauce]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data/bench.h5"))
    p.add_argument("--out", type=Path, default=benchmeta.RESULTS_DIR / "greybox_bench.json")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--full-only", action="store_true", help="skip the 10 %% data-efficiency run")
    p.add_argument("--feature-weight", type=float, default=FitConfig.feature_weight)
    p.add_argument(
        "--stacking-extrapolated-weight",
        type=float,
        default=FitConfig.stacking_extrapolated_weight,
        help="weight of stacking-curve points outside the labelled streams' range",
    )
    p.add_argument("--no-paper-mlp", action="store_true", help="skip the paper-MLP reference runs")
    args = p.parse_args()
    header = benchmeta.start(
        "greybox_bench",
        "Grey-box model on the test sauces",
        "Fit on the dataset's train liquids (all trials, then 10 % spread over the liquids), predict "
        "the 5 test sauces x 4 fills never seen in training; the paper's curve metric (mean |pred - true| "
        "at five evenly spaced points). Fit times are cold (the benchmarks keep no compilation cache).",
    )
    ds = load_dataset(args.data)
    train, test = trial_arrays(ds, "train"), trial_arrays(ds, "test")
    cfg = FitConfig(
        seed=args.seed,
        feature_weight=args.feature_weight,
        stacking_extrapolated_weight=args.stacking_extrapolated_weight,
    )
    runs = [fit_and_score(ds, train, test, cfg, "all train trials")]
    if not args.full_only:
        runs.append(fit_and_score(ds, subsample(train, 0.1, args.seed), test, cfg, "10 % of train trials"))
    reference = [] if args.no_paper_mlp else [paper_mlp_run(train, test, args.seed, "paper MLP, all train trials")]
    if not args.full_only and not args.no_paper_mlp:
        reference.append(
            paper_mlp_run(subsample(train, 0.1, args.seed), test, args.seed, "paper MLP, 10 % of train trials")
        )
    details = {
        "data": str(args.data),
        "source": ds.source,
        "config": dataclasses.asdict(cfg),
        "runs": runs,
        "paper_mlp": reference,
    }
    benchmeta.write(header, result_tables(runs, reference, ds.source), details, out=args.out)
    for r in runs:
        print(
            f"{r['label']:>22}: {r['train_trials']} trials, fit {r['fit_seconds']} s, "
            f"predict {r['predict_ms_per_trial']} ms/trial | flow {r['flow_error_ml_s']:.3f} ml/s, "
            f"stacking {r['stacking_error_ml_cm']:.3f} ml/cm, viscosity median |log10| "
            f"{r['viscosity_median_abs_log10_error']:.2f}, fill {r['fill_mean_abs_error_pct']:.1f} %"
        )
        for name, s in r["per_liquid"].items():
            print(
                f"    {name:18s} flow {s['flow_error_ml_s']:.3f}  stack {s['stacking_error_ml_cm'] or float('nan'):.3f}  "
                f"visc {s['viscosity_pred_cp']:.0f} vs {s['viscosity_true_cp']:.0f} cP  fill {s['fill_error_pct']:.1f} %"
            )
    for r in reference:
        print(
            f"{r['label']:>32}: {r['train_trials']} trials, fit {r['fit_seconds']} s | flow {r['flow_error_ml_s']:.3f} ml/s, "
            f"stacking {r['stacking_error_ml_cm']:.3f} ml/cm"
        )


if __name__ == "__main__":
    main()
