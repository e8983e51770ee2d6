"""Cross-world benchmark: does the grey-box model beat the black box on worlds it was not
written for? (issue 13)

    python bench/worlds.py [--worlds reference,springback,meniscus] [--quick] [--seed 0]
                           [--data-dir data/worlds] [--greybox KEY=VALUE ...] [--calibrate]
                           [--validate [--fold K]] [--out PATH]

For each world variant of the simulated cell (``sim/world.py``): collect its benchmark
(``python -m run.collect --sim --world W``; reused when the file is there and was collected
with the same options), fit every method on its train liquids, predict its test sauces and
score them with the paper's metrics, both against the measured curves and against the
world's noise-free true curves (``sim/oracle.py``); draw the 10 cm lines at 5–20 mm on that
world's cell (``fit.evaluate``). Reports per world and the worst world, and the grey-box /
paper-MLP ratios the issue's targets are written in. ``--calibrate`` also scores the grey-box
calibrated on each test trial's own squeeze and on another fill's (issue 15 §1), open loop,
calibrated and oracle side by side. Writes ``bench/results/worlds.json``
(``bench/results/worlds-calibrated.json`` with ``--calibrate``; rendered into
``docs/benchmarks.md`` by ``python bench/make_docs.py``).

Honesty rules (issue 13): model code never branches on the world; hyper-parameters are
chosen on held-out train liquids; the test sauces are looked at only here, to report.
``--greybox KEY=VALUE`` changes a ``fit.greybox_fit.FitConfig`` field for the grey-box fit
(for measuring candidate settings; the result's command line records it).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import subprocess
import sys
import time
from pathlib import Path

import benchmeta
import numpy as np

from fit.bands import BAND_LEVEL, coverage
from fit.evaluate import (
    CALIBRATED,
    CALIBRATED_OTHER_FILL,
    ORACLE,
    TRUE_FLOW,
    TRUE_STACKING,
    EvalConfig,
    EvaluationError,
    calibrated_line_name,
    evaluate,
)
from fit.metrics import flow_curve_errors, log10_errors, mean_scores, stacking_curve_errors
from ka.dataset import load_dataset
from ka.dataset_records import Dataset
from ka.testline import TEST_LINE_FORMS, TEST_LINE_WIDTH_MM
from ka.uncertainty import WIDTH_BAND_RULE
from sim.world import WORLD_NAMES, world_by_name

METHODS = ("greybox", "paper-mlp")
# --validate: these train liquids (positions in the world's train shelf, least to most
# viscous) play the test sauces, and the test sauces are dropped, so settings can be chosen
# without looking at the test sauces (issue 13's rule). ``--fold K`` holds out the K-th set:
# each spans the shelf's viscosities, and no liquid is in two, so a setting can be judged on
# more liquids than four (the fit's seed moves a three-member validation by ~2 width points,
# the choice of held-out liquids by far more).
VALIDATION_FOLDS = ((2, 7, 12, 17), (4, 9, 14, 19), (0, 5, 10, 15))
VALIDATION_POSITIONS = VALIDATION_FOLDS[0]
TARGET_RATIO = 0.8  # the grey-box's errors at most this share of the paper MLP's (issue 13)
# Issue 15's targets: the width error calibrated on the trial's own squeeze within this many
# percentage points of the oracle's, and calibrated at another fill within the second.
CALIBRATED_MARGIN_PTS = (3.0, 6.0)


def collect(world: str, out: Path, seed: int, quick: bool, liquids: str | None = None) -> None:
    """Collect ``world``'s benchmark into ``out`` unless it is there already (run.collect
    resumes or refuses a file collected with other options)."""
    if out.exists():
        return
    cmd = [sys.executable, "-m", "run.collect", "--sim", "--world", world, "--seed", str(seed), "--out", str(out)]
    cmd += ["--figure", "none"] + (["--quick"] if quick else []) + (["--liquids", liquids] if liquids else [])
    subprocess.run(cmd, check=True, cwd=benchmeta.REPO)


def _median(values: np.ndarray) -> float:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float("nan")


def _mean(values: np.ndarray) -> float:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(np.mean(v)) if v.size else float("nan")


def sysid_log10_error(sysid: dict | None, viscometer_cp: dict[str, float]) -> float:
    """Median |log10| error of the identified train liquids' viscosity at 10 1/s against
    their viscometer readings (NaN without a system identification)."""
    if not sysid:
        return float("nan")
    names = [n for n in sysid if np.isfinite(viscometer_cp.get(n, np.nan))]
    est = np.array([sysid[n]["viscosity_cp_at_10_per_s"] for n in names])
    return _median(log10_errors(est, np.array([viscometer_cp[n] for n in names])))


def score_world(result: dict, viscometer_cp: dict[str, float]) -> dict:
    """Per method: curve errors against truth and measurement, width, viscosity and fill."""
    test = result["test"]
    true_q = np.array([result["oracle"][t].flow_ml_s for t in test.ids])
    true_lam = np.array([result["oracle"][t].stacking_ml_cm for t in test.ids])
    has = np.asarray(test.has_stacking, bool)
    out: dict[str, dict] = {}
    for method in result["strokes"]:  # the runs, the oracle and any attribution line sets
        rows = result["strokes"][method]
        scores = [r["result"].score for r in rows if r["result"].score is not None]
        width = mean_scores(scores)
        per_sauce = {}
        for name in test.liquids:
            sel = [r["result"].score for r in rows if r["liquid"] == name and r["result"].score is not None]
            per_sauce[name] = {"width_error_pct": mean_scores(sel)["error_pct"]}
        entry = {"width_error_pct": width["error_pct"], "width_std_pct": width["std_pct"]}
        entry["per_width"] = {
            f"{w:g}": mean_scores([r["result"].score for r in rows if r["width_mm"] == w and r["result"].score])[
                "error_pct"
            ]
            for w in sorted({r["width_mm"] for r in rows})
        }
        entry["lines"], entry["drawn"] = len(rows), len(scores)
        entry.update(width_band_scores(rows))
        if method in result["runs"]:
            c = result["curves"][method]
            q, lam = c["flow_ml_s"], c["stacking_ml_cm"]
            flow_truth = flow_curve_errors(q, true_q)
            stack_truth = stacking_curve_errors(lam[has], true_lam[has])
            names = np.array(test.liquid_names)
            for name in test.liquids:
                sel = names == name
                per_sauce[name].update(
                    flow_truth_ml_s=_mean(flow_truth[sel]),
                    stacking_truth_ml_cm=_mean(stacking_curve_errors(lam[sel & has], true_lam[sel & has])),
                    viscosity_log10=_median(c["viscosity_log10_error"][sel]),
                )
            run = result["runs"][method]
            preds = run["predictions"]
            if preds and preds[0].flow_band_ml_s is not None:
                flow_band = np.array([p.flow_band_ml_s for p in preds])
                stacking_band = np.array([p.stacking_band_ml_cm for p in preds])
                flow_ratios = band_ratios(q, flow_band[:, 1] - q, true_q)
                stacking_ratios = band_ratios(
                    np.log(lam[has]), np.log(stacking_band[has, 1] / lam[has]), np.log(true_lam[has])
                )
                entry.update(
                    band_coverage_flow=coverage(flow_band, true_q),
                    band_coverage_stacking=coverage(stacking_band[has], true_lam[has]),
                    band_scale_for_level_flow=scale_for_level(flow_ratios),
                    band_scale_for_level_stacking=scale_for_level(stacking_ratios),
                    # Every point's, so that folds can be pooled (bench/band_selection.py).
                    band_ratios_flow=[round(float(r), 4) for r in flow_ratios],
                    band_ratios_stacking=[round(float(r), 4) for r in stacking_ratios],
                )
            entry.update(
                flow_truth_ml_s=_mean(flow_truth),
                flow_measured_ml_s=_mean(c["flow_error_ml_s"]),
                stacking_truth_ml_cm=_mean(stack_truth),
                stacking_measured_ml_cm=_mean(c["stacking_error_ml_cm"]),
                viscosity_log10_median=_median(c["viscosity_log10_error"]),
                sysid_viscosity_log10_median=sysid_log10_error(run.get("sysid"), viscometer_cp),
                fill_error_pct=_mean(c["fill_error_pct"]),
                fit_s=run["fit_s"],
                predict_ms=run["predict_ms"],
            )
        entry["per_sauce"] = per_sauce
        out[method] = entry
    return out


def width_band_scores(rows: list[dict]) -> dict[str, float]:
    """How often each width-band rule's band (``StrokeResult.width_bands_mm``) holds a drawn
    line's mean width, and its median half-width as % of the target, over the lines drawn
    with bands: ``width_band_coverage_<rule>``, ``width_band_half_pct_<rule>``."""
    out: dict[str, float] = {}
    drawn = [r["result"] for r in rows if r["result"].score is not None and r["result"].width_bands_mm]
    for rule in sorted({k for r in drawn for k in r.width_bands_mm}):
        held, half = [], []
        for r in drawn:
            low, high = r.width_bands_mm[rule]
            held.append(low <= r.score.mean_mm <= high)
            half.append(100.0 * (high - low) / 2.0 / r.score.target_mm)
        out[f"width_band_coverage_{rule}"] = float(np.mean(held))
        out[f"width_band_half_pct_{rule}"] = float(np.median(half))
    return out


def band_ratios(pred: np.ndarray, half: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Each true point's distance from the prediction in units of its band's half-width:
    ``|truth − pred| / half`` over the finite points of [n, k] arrays, sorted [m] (≤ 1: inside
    the band; a band scaled by c holds the points whose ratio is ≤ c)."""
    ratio = np.abs(np.asarray(truth) - np.asarray(pred)) / np.maximum(np.asarray(half), 1e-9)
    return np.sort(ratio[np.isfinite(ratio)])


def scale_for_level(ratios: np.ndarray, level: float = BAND_LEVEL) -> float:
    """By how much the bands' half-widths would have to be scaled to hold ``level`` of the
    points whose :func:`band_ratios` these are (> 1: the band is too narrow); NaN for none."""
    return float(np.quantile(ratios, level)) if np.size(ratios) else float("nan")


def score_refined(result: dict, ds: Dataset) -> dict:
    """The grey-box's errors against truth after test-time refinement on each trial's own
    exploration (``fit.predict --refine``)."""
    test = result["test"]
    model = result["runs"]["greybox"]["model"]
    preds = model.predict_refined([ds.trials[i] for i in test.ids])
    q = np.array([p.flow_ml_s for p in preds])
    lam = np.array([p.stacking_ml_cm for p in preds])
    true_q = np.array([result["oracle"][t].flow_ml_s for t in test.ids])
    true_lam = np.array([result["oracle"][t].stacking_ml_cm for t in test.ids])
    has = np.asarray(test.has_stacking, bool)
    visc = np.array([p.properties["viscosity_cp_at_10_per_s"] for p in preds], float)
    return {
        "flow_truth_ml_s": _mean(flow_curve_errors(q, true_q)),
        "stacking_truth_ml_cm": _mean(stacking_curve_errors(lam[has], true_lam[has])),
        "viscosity_log10_median": _median(log10_errors(visc, test.viscosity_cp)),
    }


def ratios(scores: dict) -> dict[str, float]:
    """Grey-box / paper-MLP error ratios of one world (the issue's targets: ≤ 0.8); empty
    unless both were run."""
    if "greybox" not in scores or "paper-mlp" not in scores:
        return {}
    g, m = scores["greybox"], scores["paper-mlp"]
    return {
        key: g[key] / m[key] if m[key] > 0 else float("nan")
        for key in ("flow_truth_ml_s", "stacking_truth_ml_cm", "width_error_pct")
    }


def validation_split(ds: Dataset, train_shelf: list[str], fold: int = 0) -> Dataset:
    """``ds`` with the train liquids at the positions of :data:`VALIDATION_FOLDS` ``[fold]`` of
    ``train_shelf`` as the test split and its test sauces (and their trials) removed."""
    held = {train_shelf[i] for i in VALIDATION_FOLDS[fold] if i < len(train_shelf)}
    liquids = {
        n: dataclasses.replace(liq, split="test" if n in held else "train")
        for n, liq in ds.liquids.items()
        if liq.split == "train"
    }
    trials = {i: t for i, t in ds.trials.items() if t.liquid in liquids}
    return dataclasses.replace(ds, liquids=liquids, trials=trials)


def validation_line_trials(ds: Dataset, fills_ml: list[float]) -> tuple[str, ...]:
    """The held-out trials of the validation split ``ds`` whose lines are drawn: per held-out
    liquid, the trial nearest each of ``fills_ml`` (the test sauces' fills), so validation
    draws as many lines per liquid as the test does."""
    by_liquid: dict[str, list] = {}
    for t in ds.trials.values():
        if ds.liquids[t.liquid].split == "test":
            by_liquid.setdefault(t.liquid, []).append(t)
    picked = {min(ts, key=lambda t: abs(t.fill_ml - f)).id for ts in by_liquid.values() for f in fills_ml}
    return tuple(sorted(picked))


def world_names(p: argparse.ArgumentParser, text: str) -> list[str]:
    """The worlds of a comma-separated ``--worlds`` value; an unknown one is ``p``'s error."""
    names = [w.strip() for w in text.split(",") if w.strip()]
    unknown = [w for w in names if w not in WORLD_NAMES]
    if unknown:
        p.error(f"unknown world(s) {', '.join(unknown)}; known: {', '.join(WORLD_NAMES)}")
    return names


def band_widen(overrides: dict[str, object]) -> dict[str, float]:
    """The grey-box fit's band widening factors (``FitConfig.band_widen_flow`` and
    ``band_widen_stacking``) under ``overrides``: what the run's bands were scaled by, so that
    ``bench/band_selection.py`` can choose new ones from its band ratios."""
    from fit.greybox_fit import FitConfig

    defaults = FitConfig()
    return {
        curve: float(overrides.get(f"band_widen_{curve}", getattr(defaults, f"band_widen_{curve}")))  # type: ignore[arg-type]
        for curve in ("flow", "stacking")
    }


def _override(text: str) -> tuple[str, object]:
    from fit.greybox_fit import FitConfig

    name, eq, value = text.partition("=")
    fields = {f.name for f in dataclasses.fields(FitConfig)}
    if not eq or name not in fields:
        raise argparse.ArgumentTypeError(f"--greybox {text!r}: write FIELD=VALUE with a FitConfig field")
    try:
        return name, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return name, value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", default=",".join(WORLD_NAMES), help="comma-separated world names")
    p.add_argument("--quick", action="store_true", help="quick datasets and reduced fits (tests, smoke runs)")
    p.add_argument("--seed", type=int, default=0, help="cell and fit seed")
    p.add_argument("--data-dir", type=Path, default=Path("data/worlds"), help="where the worlds' datasets go")
    p.add_argument("--greybox", type=_override, action="append", default=[], help="FitConfig FIELD=VALUE")
    p.add_argument("--methods", default=",".join(METHODS), help="comma-separated methods (greybox, paper-mlp)")
    p.add_argument(
        "--validate",
        action="store_true",
        help="score held-out train liquids instead of the test sauces (choosing settings); lines are drawn "
        "at the held-out trials nearest the test sauces' fills",
    )
    p.add_argument(
        "--fold",
        type=int,
        default=0,
        choices=range(len(VALIDATION_FOLDS)),
        help="with --validate: which set of train liquids is held out (bench/worlds.py VALIDATION_FOLDS)",
    )
    p.add_argument(
        "--label",
        default=None,
        help="with --validate: what the run's code is, where the overrides do not say it (e.g. an "
        "experiment's branch); bench/worlds_selection.py labels its rows with it",
    )
    p.add_argument("--refine", action="store_true", help="also score the grey-box after test-time refinement")
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="also score the grey-box calibrated on a squeeze: each trial's own, and another fill's",
    )
    p.add_argument(
        "--calibrate-steps", type=int, default=None, help="with --calibrate: Adam steps (default: the shipped setting)"
    )
    p.add_argument(
        "--attribute",
        action="store_true",
        help="also draw each method's lines with its stacking curve, then its flow curve, replaced by the truth",
    )
    p.add_argument(
        "--test-line",
        default="",
        help="with --calibrate: also put the calibrated stacking curve through one test line, its volume per "
        f"length read as each of these comma-separated forms ({', '.join(TEST_LINE_FORMS)})",
    )
    p.add_argument(
        "--test-line-widths",
        default=f"{TEST_LINE_WIDTH_MM:g}",
        help="with --test-line: the test lines' target widths, mm, as ';'-separated sets of ','-separated widths, "
        "each set its own line set, e.g. '10;7,14' (default: one line at %(default)s mm)",
    )
    p.add_argument("--liquids", default=None, help="collect only these liquids (comma-separated; smoke tests)")
    p.add_argument("--out", type=Path, default=None, help="result file (default bench/results/worlds.json)")
    args = p.parse_args(argv)
    args.worlds = world_names(p, args.worlds)
    args.methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    if not args.methods or any(m not in METHODS for m in args.methods):
        p.error(f"--methods: choose from {', '.join(METHODS)}")
    if args.calibrate_steps is not None and (not args.calibrate or args.calibrate_steps < 1):
        p.error("--calibrate-steps: a positive number, with --calibrate")
    args.test_line = tuple(f.strip() for f in args.test_line.split(",") if f.strip())
    if args.test_line and (not args.calibrate or any(f not in TEST_LINE_FORMS for f in args.test_line)):
        p.error(f"--test-line: forms of {', '.join(TEST_LINE_FORMS)}, with --calibrate")
    try:
        args.test_line_widths = tuple(
            tuple(float(w) for w in group.split(",")) for group in args.test_line_widths.split(";") if group.strip()
        )
    except ValueError:
        args.test_line_widths = ()
    if not args.test_line_widths or any(not all(0 < w < 100 for w in ws) for ws in args.test_line_widths):
        p.error("--test-line-widths: sets of widths in mm, e.g. '10;7,14'")
    if args.test_line_widths != ((TEST_LINE_WIDTH_MM,),) and not args.test_line:
        p.error("--test-line-widths: with --test-line")
    if args.fold and not args.validate:
        p.error("--fold: with --validate")
    if args.label is not None and not (args.validate and args.label.strip()):
        p.error("--label: a non-empty name, with --validate")
    if args.validate and args.out is None:
        p.error("--validate writes no committed result: give --out PATH")
    return args


def calibration_tables(per_world: dict) -> list[dict]:
    """Open loop, calibrated and oracle side by side (issue 15's targets), for the worlds
    scored with ``--calibrate``; empty without."""
    rows = []
    for world, w in per_world.items():
        sc = w["scores"]
        if CALIBRATED not in sc:
            continue
        oracle = sc[ORACLE]["width_error_pct"]
        own, other = sc[CALIBRATED]["width_error_pct"], sc[CALIBRATED_OTHER_FILL]["width_error_pct"]
        rows.append(
            [
                world,
                _fmt(sc["greybox"]["width_error_pct"], 1),
                _fmt(own, 1),
                _fmt(other, 1),
                _fmt(oracle, 1),
                _fmt(sc["greybox"]["flow_truth_ml_s"]),
                _fmt(sc[CALIBRATED]["flow_truth_ml_s"]),
                _fmt(sc[CALIBRATED_OTHER_FILL]["flow_truth_ml_s"]),
                bool(own <= oracle + CALIBRATED_MARGIN_PTS[0] and other <= oracle + CALIBRATED_MARGIN_PTS[1]),
            ]
        )
    if not rows:
        return []
    own_pts, other_pts = CALIBRATED_MARGIN_PTS
    return [
        benchmeta.table(
            "Calibrated on one squeeze over the scale (issue 15): grey-box width error, %, and flow vs truth, ml/s",
            [
                "world",
                "width, open loop",
                "width, calibrated (own squeeze)",
                "width, calibrated at another fill",
                "width, oracle",
                "flow, open loop",
                "flow, calibrated",
                "flow, calibrated at another fill",
                f"calibrated ≤ oracle + {own_pts:g} and other fill ≤ oracle + {other_pts:g} points",
            ],
            rows,
        )
    ]


def test_line_tables(
    per_world: dict, width_sets: tuple[tuple[float, ...], ...] = ((TEST_LINE_WIDTH_MM,),)
) -> list[dict]:
    """The calibrated grey-box with its stacking curve put through its test lines
    (``--test-line``; one set of lines per ``width_sets`` entry, ``--test-line-widths``)
    beside the squeeze-only calibration and the oracle, per world, form and set; empty
    without those line sets."""
    rows = []
    for world, w in per_world.items():
        sc = w["scores"]
        for form, widths in [(f, ws) for f in TEST_LINE_FORMS for ws in width_sets]:
            own = calibrated_line_name(CALIBRATED, form, widths)
            other = calibrated_line_name(CALIBRATED_OTHER_FILL, form, widths)
            if own not in sc or other not in sc:
                continue
            oracle = sc[ORACLE]["width_error_pct"]
            rows.append(
                [
                    world,
                    form,
                    ", ".join(f"{w:g}" for w in widths),
                    _fmt(sc[CALIBRATED]["width_error_pct"], 1),
                    _fmt(sc[own]["width_error_pct"], 1),
                    _fmt(sc[CALIBRATED_OTHER_FILL]["width_error_pct"], 1),
                    _fmt(sc[other]["width_error_pct"], 1),
                    _fmt(oracle, 1),
                    _fmt(sc[CALIBRATED]["stacking_truth_ml_cm"]),
                    _fmt(sc[own]["stacking_truth_ml_cm"]),
                    bool(
                        sc[own]["width_error_pct"] <= oracle + CALIBRATED_MARGIN_PTS[0]
                        and sc[other]["width_error_pct"] <= oracle + CALIBRATED_MARGIN_PTS[1]
                    ),
                ]
            )
    if not rows:
        return []
    own_pts, other_pts = CALIBRATED_MARGIN_PTS
    return [
        benchmeta.table(
            "Calibrated on one squeeze and one test line (issue 15): grey-box width error, %, and stacking vs "
            "truth, ml/cm (the test line's volume per length from the scale, landed, or from its plan, planned)",
            [
                "world",
                "test line read",
                "test lines, mm",
                "width, calibrated",
                "width, calibrated + test line",
                "width, calibrated at another fill",
                "width, another fill + test line",
                "width, oracle",
                "stacking, calibrated",
                "stacking, + test line",
                f"+ test line ≤ oracle + {own_pts:g} and other fill ≤ oracle + {other_pts:g} points",
            ],
            rows,
        )
    ]


def attribution_tables(per_world: dict) -> list[dict]:
    """Each method's width error beside its lines drawn with the true stacking curve and with
    the true flow curve (``--attribute``); empty without those line sets."""
    rows = []
    for world, w in per_world.items():
        sc = w["scores"]
        for method in sc:
            if method + TRUE_STACKING not in sc:
                continue
            rows.append(
                [
                    world,
                    method,
                    _fmt(sc[method]["width_error_pct"], 1),
                    _fmt(sc[method + TRUE_STACKING]["width_error_pct"], 1),
                    _fmt(sc[method + TRUE_FLOW]["width_error_pct"], 1),
                    _fmt(sc[ORACLE]["width_error_pct"], 1),
                ]
            )
    if not rows:
        return []
    return [
        benchmeta.table(
            "Where the width error comes from: each method's lines with one of its curves replaced by the truth, %",
            [
                "world",
                "method",
                "width, its own curves",
                "its flow, true stacking",
                "true flow, its stacking",
                "width, oracle (both true)",
            ],
            rows,
        )
    ]


def _fmt(x: float, digits: int = 3) -> float | None:
    return None if not np.isfinite(x) else round(float(x), digits)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    settings = ", ".join(f"{k}={v}" for k, v in args.greybox)
    header = benchmeta.start(
        # The result's name is its file's stem: a run with other settings written elsewhere
        # is another result, not a second "worlds" (docs/benchmarks.md renders each).
        args.out.stem if args.out is not None else "worlds-calibrated" if args.calibrate else "worlds",
        "Cross-world benchmark (issue 13): grey-box vs paper MLP on every world variant"
        + (", and the grey-box calibrated on one squeeze (issue 15)" if args.calibrate else "")
        + ("; each width error traced to the flow and stacking curves" if args.attribute else "")
        + (f"; grey-box fitted with {settings}" if settings else ""),
        "Each world's benchmark collected on that world's simulated cell, every method fitted on its "
        "train liquids, its test sauces (never used in training) scored against the noise-free truth "
        "and the measured curves; 10 cm lines at 5, 10, 15, 20 mm drawn on that world's cell.",
        argv=None if argv is None else ["bench/worlds.py", *argv],
    )
    cfg = EvalConfig(
        seed=args.seed,
        methods=args.methods,
        fractions=(1.0,),
        quick=args.quick,
        greybox_overrides=tuple(args.greybox),
        calibrate=args.calibrate,
        calibrate_steps=args.calibrate_steps,
        attribute=args.attribute,
        test_line=args.test_line,
        test_line_widths_mm=args.test_line_widths,
    )
    per_world: dict[str, dict] = {}
    for world in args.worlds:
        subset = "" if args.liquids is None else f"-{len(args.liquids.split(','))}liquids"
        path = args.data_dir / f"{world}{'-quick' if args.quick else ''}{subset}-seed{args.seed}.h5"
        path.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        collect(world, path, args.seed, args.quick, args.liquids)
        ds = load_dataset(path)
        world_cfg = cfg
        if args.validate:
            test_fills = sorted({t.fill_ml for t in ds.trials.values() if ds.liquids[t.liquid].split == "test"})
            ds = validation_split(ds, [s.name for s in world_by_name(world).train_sauces], args.fold)
            world_cfg = dataclasses.replace(cfg, line_trials=validation_line_trials(ds, test_fills))
        print(f"[{world}] {len(ds.trials)} trials from {path} ({time.perf_counter() - t0:.0f} s)")
        try:
            result = evaluate(ds, world_cfg, progress=lambda msg, w=world: print(f"[{w}] {msg}", flush=True))
        except EvaluationError as exc:  # nothing is written: a result needs every world
            print(f"error: [{world}] {exc}", file=sys.stderr)
            return 2
        viscometer = {name: liq.viscosity_cp for name, liq in ds.liquids.items()}
        scores = score_world(result, viscometer)
        if args.refine and "greybox" in result["runs"]:
            scores["greybox"]["refined"] = score_refined(result, ds)
        per_world[world] = {"dataset": str(path), "source": ds.source, "scores": scores, "ratios": ratios(scores)}
        for method in [m for m in scores if m in result["runs"]]:
            s = scores[method]
            print(
                f"[{world}] {method}: flow {s['flow_truth_ml_s']:.3f} (truth) {s['flow_measured_ml_s']:.3f} "
                f"(measured) ml/s, stacking {s['stacking_truth_ml_cm']:.3f} / {s['stacking_measured_ml_cm']:.3f} "
                f"ml/cm, width {s['width_error_pct']:.1f} %, viscosity {s['viscosity_log10_median']:.2f}, "
                f"sysid {s['sysid_viscosity_log10_median']:.2f}, fill {s['fill_error_pct']:.1f} %, "
                f"80 % band holds {s.get('band_coverage_flow', np.nan):.2f} (flow) "
                f"{s.get('band_coverage_stacking', np.nan):.2f} (stacking); width band holds "
                + ", ".join(
                    f"{s[k]:.2f} ({k.removeprefix('width_band_coverage_')}, ±"
                    f"{s[k.replace('coverage', 'half_pct')]:.0f} %)"
                    for k in s
                    if k.startswith("width_band_coverage_")
                ),
                flush=True,
            )
            if "refined" in s:
                r = s["refined"]
                print(
                    f"[{world}] {method} refined: flow {r['flow_truth_ml_s']:.3f} (truth) ml/s, stacking "
                    f"{r['stacking_truth_ml_cm']:.3f} ml/cm, viscosity {r['viscosity_log10_median']:.2f}",
                    flush=True,
                )

    rows = []
    for world, w in per_world.items():
        for method in w["scores"]:
            s = w["scores"][method]
            rows.append(
                [
                    world,
                    method,
                    _fmt(s.get("flow_truth_ml_s", np.nan)),
                    _fmt(s.get("flow_measured_ml_s", np.nan)),
                    _fmt(s.get("stacking_truth_ml_cm", np.nan)),
                    _fmt(s.get("stacking_measured_ml_cm", np.nan)),
                    _fmt(s["width_error_pct"], 1),
                    f"{s['drawn']}/{s['lines']}",
                    _fmt(s.get("viscosity_log10_median", np.nan), 2),
                    _fmt(s.get("sysid_viscosity_log10_median", np.nan), 2),
                    _fmt(s.get("fill_error_pct", np.nan), 1),
                    _fmt(s.get("band_coverage_flow", np.nan), 2),
                    _fmt(s.get("band_coverage_stacking", np.nan), 2),
                    _fmt(s.get(f"width_band_coverage_{WIDTH_BAND_RULE}", np.nan), 2),
                    _fmt(s.get("fit_s", np.nan), 1),
                ]
            )
    columns = [
        "world",
        "method",
        "flow vs truth, ml/s",
        "flow vs measured, ml/s",
        "stacking vs truth, ml/cm",
        "stacking vs measured, ml/cm",
        "width error, %",
        "lines drawn",
        "viscosity |log10| (test, median)",
        "system id. |log10| (train, median)",
        "fill error, %",
        "80 % band coverage, flow (truth)",
        "80 % band coverage, stacking (truth)",
        "80 % width band holds the drawn width",
        "fit, s",
    ]
    ratio_rows = [
        [world, *(_fmt(v, 2) for v in w["ratios"].values())]
        + [all(v <= TARGET_RATIO for v in w["ratios"].values() if np.isfinite(v))]
        for world, w in per_world.items()
        if w["ratios"]
    ]
    if ratio_rows:
        worst = [max(w["ratios"][k] for w in per_world.values()) for k in next(iter(per_world.values()))["ratios"]]
        ratio_rows.append(["worst world", *(_fmt(v, 2) for v in worst), all(v <= TARGET_RATIO for v in worst)])
    tables = [
        benchmeta.table("Per world and method (test sauces only)", columns, rows),
        *calibration_tables(per_world),
        *test_line_tables(per_world, args.test_line_widths),
        *attribution_tables(per_world),
        benchmeta.table(
            f"Grey-box / paper-MLP error ratio (target ≤ {TARGET_RATIO} on every world)",
            ["world", "flow vs truth", "stacking vs truth", "width error", f"all ≤ {TARGET_RATIO}"],
            ratio_rows,
        ),
    ]
    details = {
        "config": {
            "seed": args.seed,
            "quick": args.quick,
            "greybox": dict(args.greybox),
            "band_widen": band_widen(dict(args.greybox)),
            "calibrate": args.calibrate,
            "calibrate_steps": args.calibrate_steps,
            "test_line": list(args.test_line),
            "test_line_widths_mm": [list(ws) for ws in args.test_line_widths],
            **({"fold": args.fold} if args.validate else {}),
            **({"label": args.label.strip()} if args.label else {}),
        },
        "worlds": per_world,
    }
    benchmeta.write(header, tables, details, out=args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
