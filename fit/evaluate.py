"""The evaluation protocol of the paper (Tables II and III), run on the simulated cell.

For a ``ka.dataset/1`` file collected on the simulated cell (its ``source`` says
"simulated cell seed N"): fit every method on the train liquids (timed), predict every
test trial (timed), and score
- curve errors (``fit.metrics``) against the measured curves of the test trials; Simple
  commands its own constant-speed squeeze, so its flow is scored against the flow
  measured (scale, same processing) when that squeeze runs on the same bottle;
- stroke width: every test trial × target width: a 10 cm straight line planned with the
  method's curves (``ka.planner.plan_line``) and drawn on a copy of the simulated cell in
  the trial's own state — a fresh ``SimCell`` with the dataset's seed, the bottle loaded
  at the trial's fill, weighed and explored exactly as when the trial was recorded (the
  exploration is checked against the file), so every method and the oracle draw from the
  same bottle; widths are read along the line (``SimCell.measure_widths_mm``) and scored
  on its interior (``fit.metrics.LINE_END_TRIM``);
- the oracle: the same lines planned with the cell's true curves (``sim/oracle.py``);
- with ``EvalConfig.calibrate``, the grey-box again after calibrating each test sauce on a
  squeeze over the scale (issue 15 §1): on the trial's own squeeze record
  (:data:`CALIBRATED`), and on another trial of the same sauce at another fill
  (:data:`CALIBRATED_OTHER_FILL`, ``fit.predict.calibration_partners``), planned and
  drawn as the others;
- with ``EvalConfig.test_line``, the calibrated grey-box again with its stacking curve put
  through one test line (``ka.testline``, :func:`draw_test_line`): a 10 cm line at
  ``TEST_LINE_WIDTH_MM`` planned with the calibrated curves and drawn on the trial's bottle,
  its width read, and the volume per length that gave it taken from the scale (``landed``)
  or from the plan (``planned``) (:func:`calibrated_line_name`); those lines are drawn from
  the bottle as the test line left it. ``EvalConfig.test_line_widths_mm`` adds sets of
  several test lines, drawn one after another, that also tilt the curve;
- with ``EvalConfig.attribute``, each method's lines again with its stacking curve, then its
  flow curve, replaced by the truth (:data:`TRUE_STACKING`, :data:`TRUE_FLOW`): which of
  the two curves a method's width error comes from;
- viscosity and fill estimates of the methods that give them;
- data efficiency: grey-box vs paper MLP on a fraction of the train trials.

This module imports ``sim`` (the simulated cell is the measuring instrument here); the
models themselves never do.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import re
import time
from collections.abc import Callable

import numpy as np

from fit.data import TrialArrays, trial_arrays
from fit.metrics import (
    WidthScore,
    flow_curve_errors,
    log10_errors,
    mean_scores,
    relative_errors_pct,
    stacking_curve_errors,
    width_score,
)
from fit.model import METHODS, PLAN_FLOW_T_S, Prediction
from fit.predict import calibration_partners, predict_trials
from fit.train import fit_model, subsample
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, measured_flow_curve
from ka.dataset_records import Dataset
from ka.features import features_of
from ka.testline import TEST_LINE_FORMS, TEST_LINE_WIDTH_MM, CalibrationLine, lay_test_line, plan_test_line

TARGET_WIDTHS_MM = (5.0, 10.0, 15.0, 20.0)
LINE_LENGTH_MM = 100.0
FRACTIONS = (0.1, 0.25, 0.5, 1.0)
ORACLE = "oracle"
CALIBRATED = "greybox-calibrated"
CALIBRATED_OTHER_FILL = "greybox-calibrated-other-fill"
# Suffixes of the attribution line sets (EvalConfig.attribute): a method's lines planned with
# one of its two curves replaced by the cell's true one.
TRUE_STACKING = "+true-stacking"
TRUE_FLOW = "+true-flow"
# Exploration of the re-created cell vs the file: the same seeded draws give the same
# numbers up to float round-off of the HDF5 round trip.
_EXPLORE_MATCH_NM = 1e-9
# Smallest step between stacking knots after the monotone fix, ml/cm (the planner inverts
# the curve and needs it strictly increasing).
_MONOTONE_STEP_ML_CM = 1e-6


class EvaluationError(ValueError):
    """A dataset the evaluation cannot score (not from the simulated cell, no test trials)."""


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What to run. ``quick``: reduced fits (``fit.train --fast``) for tests and demos."""

    seed: int = 0
    methods: tuple[str, ...] = METHODS
    widths_mm: tuple[float, ...] = TARGET_WIDTHS_MM
    fractions: tuple[float, ...] = FRACTIONS
    quick: bool = False
    mlp_epochs: int | None = None
    efficiency_refit: tuple[str, ...] = ("greybox", "paper-mlp")  # others: the 100 % row only
    # FitConfig fields to change for the grey-box fit, as (name, value) pairs (benchmarks of
    # candidate settings; empty: the shipped configuration).
    greybox_overrides: tuple[tuple[str, object], ...] = ()
    # Also score the grey-box calibrated on a squeeze (CALIBRATED, CALIBRATED_OTHER_FILL),
    # with this many steps (None: fit.greybox_fit.CALIBRATE_STEPS).
    calibrate: bool = False
    calibrate_steps: int | None = None
    # Draw lines for these test trials only (None: every test trial); the curves are still
    # scored on all of them. Validation draws on a few fills per held-out liquid.
    line_trials: tuple[str, ...] | None = None
    # Also draw every method's lines twice more, once with the true stacking curve in place
    # of the method's (``METHOD+true-stacking``: what its flow alone costs) and once with the
    # true flow (``METHOD+true-flow``: what its stacking alone costs). Width only; no bands.
    attribute: bool = False
    # With ``calibrate``: also score the calibrated grey-box with its stacking curve put
    # through one test line, its volume per length read in each of these TEST_LINE_FORMS.
    test_line: tuple[str, ...] = ()
    # With ``test_line``: the test lines drawn, one after another from the same bottle, as
    # sets of target widths, mm (one line sets the curve's factor; two or more also tilt it,
    # ka.curves.stacking_through_lines); each set is its own line set.
    test_line_widths_mm: tuple[tuple[float, ...], ...] = ((TEST_LINE_WIDTH_MM,),)

    def __post_init__(self) -> None:
        unknown = [f for f in self.test_line if f not in TEST_LINE_FORMS]
        if unknown or (self.test_line and not self.calibrate):
            raise ValueError(f"EvalConfig.test_line: forms of {TEST_LINE_FORMS}, with calibrate; got {self.test_line}")
        sets = self.test_line_widths_mm
        if not sets or any(not ws or any(not 0 < w < float("inf") for w in ws) for ws in sets):
            raise ValueError(f"EvalConfig.test_line_widths_mm: sets of positive widths, mm; got {sets}")


def calibrated_line_name(base: str, form: str, widths_mm: tuple[float, ...] = (TEST_LINE_WIDTH_MM,)) -> str:
    """The name of ``base``'s (a calibrated run's) line set with the test lines' ``form``,
    e.g. ``greybox-calibrated-line`` (one line at TEST_LINE_WIDTH_MM, landed),
    ``greybox-calibrated-line-planned``, ``greybox-calibrated-line-7-14`` (two lines)."""
    widths = "" if tuple(widths_mm) == (TEST_LINE_WIDTH_MM,) else "-" + "-".join(f"{w:g}" for w in widths_mm)
    return f"{base}-line" + ("" if form == "landed" else f"-{form}") + widths


def cell_seed(ds: Dataset) -> int:
    """The simulated cell's seed from the dataset's ``source`` ("simulated cell seed N")."""
    m = re.search(r"simulated cell seed (-?\d+)", ds.source)
    if m is None:
        raise EvaluationError(
            f"source {ds.source!r} is not the simulated cell; stroke widths can only be "
            f"measured on a dataset from python -m run.collect --sim"
        )
    return int(m.group(1))


def monotone_stacking(lam_ml_cm: np.ndarray) -> tuple[np.ndarray, bool]:
    """A strictly increasing version of a predicted stacking curve [10] (isotonic
    regression, then a tiny step between equal knots) and whether it had to change."""
    from scipy.optimize import isotonic_regression

    lam = np.asarray(lam_ml_cm, float)
    if np.all(np.diff(lam) > 0) and lam[0] > 0:
        return lam, False
    fixed = isotonic_regression(lam, increasing=True).x
    fixed = np.maximum(fixed, _MONOTONE_STEP_ML_CM) + _MONOTONE_STEP_ML_CM * np.arange(lam.size)
    return fixed, True


# -- the simulated cell ----------------------------------------------------------------


def explored_cell(ds: Dataset, seed: int, trial_id: str):
    """A fresh simulated cell (in the world the dataset's source names) in the state of
    ``trial_id`` just after its exploration."""
    from sim.cell import SimCell
    from sim.world import world_by_name, world_of_source

    t = ds.trials[trial_id]
    world = world_by_name(world_of_source(ds.source))
    cell = SimCell(seed=seed, bottle=ds.bottle, squeeze_profile=ds.squeeze_profile, world=world)
    cell.home()
    cell.clear_plate()
    cell.load_bottle(t.liquid, t.fill_ml)
    cell.weigh_bottle_g()
    record = cell.explore()
    if (
        record.torque_nm.shape != t.explore.torque_nm.shape
        or np.max(np.abs(record.torque_nm - t.explore.torque_nm)) > _EXPLORE_MATCH_NM
    ):
        raise EvaluationError(
            f"trial {trial_id}: the simulated cell (seed {seed}) does not reproduce the "
            f"recorded exploration; was the file made by another version of sim/?"
        )
    return cell


def measured_flow_under(cell, profile, density_g_ml: float) -> np.ndarray:
    """The flow measured over the scale (as in the dataset) when ``profile`` runs on a copy of
    ``cell``, ml/s at FLOW_T_S."""
    from ka.cell import Motion

    c = copy.deepcopy(cell)
    t, d = c.world.profile_command(profile)
    motion = Motion(t, np.full(t.size, -150.0), np.zeros(t.size), np.full(t.size, 15.0), gripper_mm=d)
    rec = c.squeeze(motion)
    return measured_flow_curve(rec.scale_t_s, rec.scale_mass_g, density_g_ml)


@dataclasses.dataclass
class StrokeResult:
    """One drawn line: its score, the cycles it took and the true deposit (for figures)."""

    score: WidthScore | None
    cycles: int
    warnings: list[str]
    error: str | None
    deposit: list[tuple[np.ndarray, np.ndarray, np.ndarray]]  # per cycle: x_mm, y_mm, true width_mm
    # The width band of the line's first cycle under each ka.uncertainty.WIDTH_BAND_RULES,
    # (low, high) mm; empty for curves without bands.
    width_bands_mm: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)


def draw_line(cell, curves, planner_cell, width_mm: float, sauce: str) -> StrokeResult:
    """Plan a 10 cm line with ``curves`` and draw it on a copy of ``cell``."""
    from ka.plan import PlanError
    from ka.planner import plan_line
    from ka.uncertainty import WIDTH_BAND_RULE, WIDTH_BAND_RULES, width_band_mm
    from sim.cell import LABEL_DELAY_S

    try:
        plan = plan_line(curves, planner_cell, length_mm=LINE_LENGTH_MM, width_mm=width_mm, sauce=sauce)
    except PlanError as exc:
        return StrokeResult(None, 0, [], str(exc), [])
    c = copy.deepcopy(cell)
    c.clear_plate()
    widths: list[np.ndarray] = []
    deposit: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    warnings: list[str] = []
    for stroke in plan.strokes:
        motion = stroke.motion()
        c.squeeze(motion)
        widths.append(c.measure_widths_mm(motion))
        warnings.extend(stroke.warnings)
        st, end_s, bead = c.strokes[-1]
        deposit.append((st.x_mm, st.y_mm, c.world.stroke_widths_mm(st, end_s + LABEL_DELAY_S, bead)))
        c.travel(np.array([stroke.x_mm[-1]]), np.array([stroke.y_mm[-1]]), np.array([40.0]))
    first = plan.strokes[0]
    window = None if first.t_start_s is None or first.t_stop_s is None else (first.t_start_s, first.t_stop_s)
    # The planner's own rule is the band it wrote into the plan; the others are computed alike.
    bands = {
        rule: width_band_mm(curves, width_mm, during_s=window, rule=rule)
        for rule in WIDTH_BAND_RULES
        if rule != WIDTH_BAND_RULE
    }
    bands[WIDTH_BAND_RULE] = first.predicted_width_band_mm
    return StrokeResult(
        width_score(np.concatenate(widths), width_mm),
        len(plan.strokes),
        warnings,
        None,
        deposit,
        {rule: band for rule, band in bands.items() if band is not None},
    )


def draw_test_line(cell, curves, planner_cell, width_mm: float, density_g_ml: float, sauce: str):
    """Plan a test line at ``width_mm`` with ``curves`` (``ka.testline.plan_test_line``) and
    draw it on a copy of ``cell`` (``ka.testline.lay_test_line``): its :class:`ka.testline.CalibrationLine` and the copy
    after it (the bottle that much emptier, its noise drawn on), which the lines planned with
    the line's correction are drawn from, as a run draws them after its test line. Raises
    ``ka.plan.PlanError`` (a ValueError) when the line cannot be planned."""
    stroke = plan_test_line(curves, planner_cell, sauce, width_mm)[0].strokes[0]
    c = copy.deepcopy(cell)
    c.clear_plate()
    return lay_test_line(c, stroke, curves.widths_mm, curves.stacking_ml_cm, density_g_ml).label, c


def through_test_line(run: dict, lines: list[list[CalibrationLine] | None], form: str) -> dict:
    """``run`` (a calibrated run) with each trial's stacking curve (and band) put through its
    test lines (``ka.curves.stacking_through_lines``) and, for a form that times the flow
    (``timed``), its planning flow (and band) delayed by the lines' mean delay
    (``ka.curves.delayed_flow``); a trial without usable lines keeps its curves and is listed
    in ``no_test_line``."""
    from ka.curves import delayed_flow, stacking_through_lines

    preds, missing = [], []
    flows = list(run.get("plan_flows", ()))
    bands = list(run.get("plan_flow_bands", ()))
    for i, (p, trial_lines) in enumerate(zip(run["predictions"], lines)):
        try:
            if not trial_lines:
                raise ValueError("no test line")
            points = [(line.width_mm, line.volume_per_length_ml_cm(form)) for line in trial_lines]
            lam, correction = stacking_through_lines(p.widths_mm, p.stacking_ml_cm, points)
        except ValueError:
            preds.append(p)
            missing.append(i)
            continue
        band = None if p.stacking_band_ml_cm is None else np.asarray(p.stacking_band_ml_cm) * correction.at(p.widths_mm)
        preds.append(dataclasses.replace(p, stacking_ml_cm=lam, stacking_band_ml_cm=band))
        delay = float(np.mean([line.delay_for(form) for line in trial_lines]))
        if delay != 0.0 and i < len(flows):
            t_s, q = flows[i]
            flows[i] = (t_s, delayed_flow(t_s, q, delay))
            if i < len(bands) and bands[i] is not None:
                bands[i] = delayed_flow(t_s, bands[i], delay)
    out = {**run, "predictions": preds, "no_test_line": missing}
    if "plan_flows" in run:
        out["plan_flows"] = flows
    if "plan_flow_bands" in run:
        out["plan_flow_bands"] = bands
    return out


def split_attributed(name: str) -> tuple[str, str]:
    """(method, suffix) of an attribution line set's name, e.g. ("greybox", TRUE_STACKING)."""
    for suffix in (TRUE_STACKING, TRUE_FLOW):
        if name.endswith(suffix):
            return name.removesuffix(suffix), suffix
    raise ValueError(f"{name!r} is not an attribution line set (METHOD{TRUE_STACKING} or METHOD{TRUE_FLOW})")


def with_true_curve(curves, truth, suffix: str):
    """``curves`` (``ka.planner.SauceCurves``) with its stacking curve (``suffix`` =
    :data:`TRUE_STACKING`) or its flow curve (:data:`TRUE_FLOW`) replaced by ``truth``'s;
    without bands (the two curves' bands no longer belong together)."""
    from ka.planner import SauceCurves

    if suffix == TRUE_STACKING:
        return SauceCurves(curves.flow_t_s, curves.flow_ml_s, truth.widths_mm, truth.stacking_ml_cm)
    if suffix == TRUE_FLOW:
        return SauceCurves(truth.flow_t_s, truth.flow_ml_s, curves.widths_mm, curves.stacking_ml_cm)
    raise ValueError(f"suffix {suffix!r}: {TRUE_STACKING!r} or {TRUE_FLOW!r}")


# -- fitting and predicting ------------------------------------------------------------


def _curves_of(preds: list[Prediction]) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([p.flow_ml_s for p in preds], float), np.array([p.stacking_ml_cm for p in preds], float))


def fit_and_predict(method: str, ds: Dataset, train: TrialArrays, test_ids: list[str], cfg: EvalConfig) -> dict:
    """Fit ``method`` (timed) and predict the test trials (timed): the model, predictions
    and the wall times."""
    t0 = time.perf_counter()
    gcfg = None
    if method == "greybox":
        from fit.train import greybox_config

        gcfg = greybox_config(cfg.quick, cfg.seed)
        if cfg.quick:
            gcfg = dataclasses.replace(gcfg, sysid_steps=30, encoder_steps=100, finetune_steps=20, eval_every=5)
        gcfg = dataclasses.replace(gcfg, **dict(cfg.greybox_overrides))
    model, files = fit_model(
        method, ds, train, seed=cfg.seed, fast=cfg.quick, mlp_epochs=cfg.mlp_epochs, greybox_cfg=gcfg
    )
    fit_s = time.perf_counter() - t0
    trials = [ds.trials[i] for i in test_ids]
    preds = predict_trials(model, ds, trials)  # also compiles
    reps = 3
    t1 = time.perf_counter()
    for _ in range(reps):
        for t in trials:
            model.predict(t, ds.liquids[t.liquid])
    predict_ms = (time.perf_counter() - t1) / (reps * len(trials)) * 1000.0
    return {
        "model": model,
        "predictions": preds,
        "fit_s": fit_s,
        "predict_ms": predict_ms,
        **planning_flows(model, preds, trials),
        # The identified parameters of the train liquids (grey-box), by name.
        "sysid": json.loads(files["sysid.json"]) if "sysid.json" in files else None,
    }


def planning_flows(model, preds: list[Prediction], trials: list) -> dict[str, list]:
    """The flow curve each line is planned with, as ``run.draw`` plans: on the fine
    :data:`fit.model.PLAN_FLOW_T_S` where the model computes it (grey-box: its physics), else
    its 1 s knots (the planner joins them with PCHIP). ``plan_flows``: [(t_s, ml/s)] per
    trial; ``plan_flow_bands``: the flow's band on the same times [2, T] ml/s, or None."""
    fine = preds if model.method != "greybox" else model.predict_features(features_of(trials), flow_t_s=PLAN_FLOW_T_S)
    return {
        "plan_flows": [(p.flow_t_s, p.flow_ml_s) for p in fine],
        "plan_flow_bands": [p.flow_band_ml_s for p in fine],
    }


def calibrated_runs(run: dict, ds: Dataset, test: TrialArrays, steps: int | None = None) -> dict[str, dict]:
    """The grey-box ``run`` calibrated on squeezes: :data:`CALIBRATED` (each test trial on
    its own squeeze record) and :data:`CALIBRATED_OTHER_FILL` (each on the squeeze of the
    trial of its sauce that ``fit.predict.calibration_partners`` picks, at another fill;
    a trial without one keeps the encoder's prediction and is flagged in ``uncalibrated``).
    Each entry has the keys of :func:`fit_and_predict`'s result; ``fit_s`` is the fit's,
    ``predict_ms`` the calibration's wall time per trial."""
    model = run["model"]
    trials = [ds.trials[i] for i in test.ids]
    t0 = time.perf_counter()
    cals = model.calibrate(trials, [ds.liquids[t.liquid].density_g_ml for t in trials], steps=steps)
    cal_ms = (time.perf_counter() - t0) / len(trials) * 1000.0
    feats = features_of(trials)
    partners = calibration_partners(trials)
    out = {}
    for name, picked in ((CALIBRATED, list(range(len(trials)))), (CALIBRATED_OTHER_FILL, partners)):
        have = [i for i, j in enumerate(picked) if j is not None]
        preds, fine = list(run["predictions"]), list(run["plan_flows"])
        if have:
            chosen = [cals[picked[i]] for i in have]
            for i, p, f in zip(
                have,
                model.predict_calibrated(feats[have], chosen),
                model.predict_calibrated(feats[have], chosen, flow_t_s=PLAN_FLOW_T_S),
            ):
                preds[i], fine[i] = p, (f.flow_t_s, f.flow_ml_s)
        out[name] = {
            "model": model,
            "predictions": preds,
            "fit_s": run["fit_s"],
            "predict_ms": cal_ms,
            "plan_flows": fine,
            "sysid": None,
            "uncalibrated": [test.ids[i] for i, j in enumerate(picked) if j is None],
            "calibrated_on": [None if j is None else test.ids[j] for j in picked],
        }
    return out


def curve_table(method: str, preds: list[Prediction], flow_true: np.ndarray, test: TrialArrays) -> dict:
    """Per-trial curve errors of one method; Simple and WF copy the true stacking curve, so
    their stacking error is not reported (the paper's N/A)."""
    q, lam = _curves_of(preds)
    copied_stacking = method in ("simple", "wf")
    # The copied stacking curve may hold gaps; a fitted curve may not.
    unfinite = ~np.isfinite(q).all(axis=1) | (~np.isfinite(lam).all(axis=1) & (not copied_stacking))
    if unfinite.any():
        bad = [test.ids[i] for i in np.flatnonzero(unfinite)]
        raise EvaluationError(
            f"{method} predicted a non-finite curve for {len(bad)} of {len(preds)} test trials "
            f"({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''}): its fit diverged; fit it again with another "
            f"seed or other settings"
        )
    flow_err = flow_curve_errors(q, flow_true)
    stack_err = np.full(len(preds), np.nan) if copied_stacking else stacking_curve_errors(lam, test.stacking_ml_cm)
    visc = np.array(
        [
            np.nan if p.properties.get("viscosity_cp_at_10_per_s") is None else p.properties["viscosity_cp_at_10_per_s"]
            for p in preds
        ],
        float,
    )
    fill = np.array([np.nan if p.properties.get("fill_ml") is None else p.properties["fill_ml"] for p in preds], float)
    return {
        "flow_error_ml_s": flow_err,
        "stacking_error_ml_cm": stack_err,
        "viscosity_log10_error": log10_errors(visc, test.viscosity_cp),
        "fill_error_pct": relative_errors_pct(fill, test.fill_ml),
        "viscosity_cp": visc,
        "fill_ml": fill,
        "flow_ml_s": q,
        "stacking_ml_cm": lam,
    }


def evaluate(ds: Dataset, cfg: EvalConfig = EvalConfig(), progress: Callable[[str], None] = print) -> dict:
    """Run the whole protocol; returns plain numbers and arrays (``fit.report`` renders them)."""
    from ka.cellconfig import SIM_CELL
    from ka.planner import SauceCurves
    from sim.oracle import true_flow_ml_s, true_stacking_ml_cm

    seed = cell_seed(ds)
    train = trial_arrays(ds, "train")
    test = trial_arrays(ds, "test")
    planner_cell = dataclasses.replace(SIM_CELL, bottle=ds.bottle, squeeze_profile=ds.squeeze_profile)
    progress(f"re-creating {len(test.ids)} test bottles on the simulated cell (seed {seed})")
    cells = {tid: explored_cell(ds, seed, tid) for tid in test.ids}

    runs = {}
    for method in cfg.methods:
        progress(f"fitting {method}")
        runs[method] = fit_and_predict(method, ds, train, test.ids, cfg)
    if cfg.calibrate and "greybox" in runs:
        progress(f"calibrating the {len(test.ids)} test bottles on squeezes")
        runs.update(calibrated_runs(runs["greybox"], ds, test, cfg.calibrate_steps))

    # Ground truth for the curve errors: the measured curves; for Simple, measured under its profile.
    flow_truth = {m: test.flow_ml_s for m in cfg.methods}
    if "simple" in runs:
        prof = runs["simple"]["model"].squeeze_profile
        flow_truth["simple"] = np.array(
            [measured_flow_under(cells[t], prof, test.density_g_ml[i]) for i, t in enumerate(test.ids)]
        )
    oracle = {
        tid: SauceCurves(FLOW_T_S, true_flow_ml_s(c), STACKING_WIDTHS_MM, true_stacking_ml_cm(c))
        for tid, c in cells.items()
    }
    # The oracle plans with the true flow on the planner's fine grid too.
    oracle_plan = {
        tid: SauceCurves(
            PLAN_FLOW_T_S, true_flow_ml_s(c, t_s=PLAN_FLOW_T_S), STACKING_WIDTHS_MM, oracle[tid].stacking_ml_cm
        )
        for tid, c in cells.items()
    }

    def line_curves(method: str, i: int):
        if method == ORACLE:
            return oracle_plan[test.ids[i]], planner_cell, False
        p = runs[method]["predictions"][i]
        lam, fixed = monotone_stacking(p.stacking_ml_cm)
        cell_cfg = planner_cell
        if method == "simple":
            cell_cfg = dataclasses.replace(planner_cell, squeeze_profile=runs[method]["model"].squeeze_profile)
        t_s, q = runs[method]["plan_flows"][i]
        # The bands as run.draw plans with them (the planner's width band; the motion is the same).
        flow_band = runs[method].get("plan_flow_bands", [None] * len(test.ids))[i]
        stacking_band = p.stacking_band_ml_cm if flow_band is not None else None
        curves = SauceCurves(
            t_s, q, STACKING_WIDTHS_MM, lam, flow_band_ml_s=flow_band, stacking_band_ml_cm=stacking_band
        )
        return curves, cell_cfg, fixed

    # The bottles the lines of a test-line set are drawn from: each after its test line.
    line_cells: dict[str, dict] = {}
    bases = [b for b in (CALIBRATED, CALIBRATED_OTHER_FILL) if cfg.test_line and b in runs]
    for base, widths in [(b, ws) for b in bases for ws in cfg.test_line_widths_mm]:
        progress(f"drawing {len(test.ids)} x {len(widths)} test lines at {widths} mm with {base}")
        lines: list[list[CalibrationLine] | None] = []
        after = dict(cells)
        for i, tid in enumerate(test.ids):
            trial_lines: list[CalibrationLine] = []
            for width in widths:  # one after another, each from the bottle the last left
                try:
                    line, after[tid] = draw_test_line(
                        after[tid],
                        line_curves(base, i)[0],
                        planner_cell,
                        width,
                        float(test.density_g_ml[i]),
                        test.liquid_names[i],
                    )
                except ValueError:  # a line that cannot be planned: that trial keeps its curve
                    break
                trial_lines.append(line)
            lines.append(trial_lines if len(trial_lines) == len(widths) else None)
        for form in cfg.test_line:
            runs[calibrated_line_name(base, form, widths)] = through_test_line(runs[base], lines, form)
            line_cells[calibrated_line_name(base, form, widths)] = after

    curves = {m: curve_table(m, r["predictions"], flow_truth.get(m, test.flow_ml_s), test) for m, r in runs.items()}
    curves[ORACLE] = {
        "flow_error_ml_s": flow_curve_errors(np.array([oracle[t].flow_ml_s for t in test.ids]), test.flow_ml_s),
        "stacking_error_ml_cm": stacking_curve_errors(
            np.array([oracle[t].stacking_ml_cm for t in test.ids]), test.stacking_ml_cm
        ),
        "flow_ml_s": np.array([oracle[t].flow_ml_s for t in test.ids]),
        "stacking_ml_cm": np.array([oracle[t].stacking_ml_cm for t in test.ids]),
    }

    def attributed_curves(method: str, i: int):
        base, suffix = split_attributed(method)
        sc, cell_cfg, fixed = line_curves(base, i)
        return with_true_curve(sc, oracle_plan[test.ids[i]], suffix), cell_cfg, fixed and suffix == TRUE_FLOW

    drawn = [i for i, tid in enumerate(test.ids) if cfg.line_trials is None or tid in cfg.line_trials]
    # Simple commands its own squeeze: its flow and the true flow under the dataset's
    # profile do not belong to the same motion, so it is not attributed.
    attributed = [m + suffix for m in runs if m != "simple" for suffix in (TRUE_STACKING, TRUE_FLOW)]
    strokes = {}
    for method in (*runs, ORACLE, *(attributed if cfg.attribute else ())):
        curves_for = attributed_curves if method in attributed else line_curves
        bottles = line_cells.get(split_attributed(method)[0] if method in attributed else method, cells)
        progress(f"drawing {len(drawn) * len(cfg.widths_mm)} lines with {method}")
        rows: list[dict] = []
        for i in drawn:
            tid = test.ids[i]
            try:
                sc, cell_cfg, fixed = curves_for(method, i)
            except ValueError as exc:  # PlanError from SauceCurves: NaN or unusable curves
                rows.extend(
                    {
                        "trial": tid,
                        "liquid": test.liquid_names[i],
                        "fill_ml": float(test.fill_ml[i]),
                        "width_mm": w,
                        "result": StrokeResult(None, 0, [], str(exc), []),
                        "monotone_fix": False,
                    }
                    for w in cfg.widths_mm
                )
                continue
            for w in cfg.widths_mm:
                rows.append(
                    {
                        "trial": tid,
                        "liquid": test.liquid_names[i],
                        "fill_ml": float(test.fill_ml[i]),
                        "width_mm": w,
                        "result": draw_line(bottles[tid], sc, cell_cfg, w, f"{test.liquid_names[i]}"),
                        "monotone_fix": fixed,
                    }
                )
        strokes[method] = rows

    efficiency = []
    for method in [m for m in ("greybox", "paper-mlp") if m in cfg.methods]:
        for frac in cfg.fractions if method in cfg.efficiency_refit else (1.0,):
            if frac == 1.0:
                run, rows = runs[method], strokes[method]
            else:
                progress(f"data efficiency: {method} on {frac:.0%} of the train trials")
                run = fit_and_predict(method, ds, subsample(train, frac, cfg.seed), test.ids, cfg)
                rows = []
                for i in drawn:
                    tid = test.ids[i]
                    lam, _ = monotone_stacking(run["predictions"][i].stacking_ml_cm)
                    t_s, q = run["plan_flows"][i]
                    sc = SauceCurves(t_s, q, STACKING_WIDTHS_MM, lam)
                    rows.extend(
                        {"result": draw_line(cells[tid], sc, planner_cell, w, test.liquid_names[i])}
                        for w in cfg.widths_mm
                    )
            q, _ = _curves_of(run["predictions"])
            scores = [r["result"].score for r in rows if r["result"].score is not None]
            efficiency.append(
                {
                    "method": method,
                    "fraction": frac,
                    "train_trials": len(subsample(train, frac, cfg.seed).ids),
                    "flow_error_ml_s": float(flow_curve_errors(q, test.flow_ml_s).mean()),
                    "fit_s": run["fit_s"],
                    "lines": len(rows),
                    "drawn": len(scores),
                    **mean_scores(scores),
                }
            )

    return {
        "source": ds.source,
        "seed": seed,
        "config": dataclasses.asdict(cfg),
        "test": test,
        "train_trials": len(train.ids),
        "train_liquids": train.liquids,
        "runs": runs,
        "curves": curves,
        "strokes": strokes,
        "efficiency": efficiency,
        "oracle": oracle,
    }
