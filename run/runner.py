"""The explore-then-draw procedure over any ``ka.cell.Cell`` (real or simulated).

connect (the caller) → check the cell → for each sauce: load the bottle, explore, check the
signal, predict → plan the whole drawing → safety checks on the whole plan → preview and
summary → confirmation → draw cycle by cycle → retract → outcome. Every step is written to
the run record (``run/record.py``) as it happens. Any :class:`ka.cell.CellFault`, a refused
check or Ctrl-C (or SIGTERM, which ``run.draw`` raises as one) ends the run the same way:
arm stopped, fingers open, record saved, a one-line reason, a non-zero exit status.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from ka.cell import Cell, CellFault, Motion, SensorFault
from ka.cellconfig import CellConfig
from ka.curves import FLOW_T_S, stacking_through
from ka.dataset import save_dataset
from ka.dataset_records import Dataset, Exploration, Liquid, Squeeze, Trial
from ka.features import liquid_feature
from ka.plan import Plan, PlanError
from ka.planner import SauceCurves, plan_drawing, plan_line
from ka.testline import TEST_LINE_FORM, CalibrationLine, lay_test_line, plan_test_line
from ka.uncertainty import plan_width_bands, width_band_text
from run.record import EXIT_ABORTED, EXIT_BAD_INPUT, EXIT_OK, EXIT_REFUSED, RunRecord
from run.safety import Reachable, SafetyError, require_safe

if TYPE_CHECKING:  # fit.model imports JAX: loaded with the model, not with the runner
    from fit.model import Model, Prediction, SauceCalibration
    from ka.drawing import Drawing
    from run.adaptation import Adapter

# Feature distance (RMS z-score of the 33-D feature under the model's normaliser) above which
# a sauce counts as far outside the training data: above what the benchmark's own train and
# test trials reach (docs/running.md, step 3).
UNSEEN_DISTANCE = 4.0
# Exploration plausibility (a slipping bottle, a loose gripper): the 90° turn must arrive
# within 5°, and during the pause the torque (10 ms means) may not step by more than this —
# sloshing at ≤ 2.5 Hz and 0.1 N·m changes it by < 0.02 N·m in 10 ms.
ANGLE_TOLERANCE_RAD = math.radians(5.0)
SLIP_STEP_NM = 0.06
# A squeeze cycle's wrist force (along gravity, 10 ms means) may not step by more than this:
# the liquid leaving changes it by < 0.1 N per 10 ms, the arm's accelerations by < 1 N (1 kg
# at the cell's 1 m/s² limit), a bottle slipping ~1 cm and caught by the fingers by ~10 N.
SLIP_FORCE_STEP_N = 2.0


class RunRefused(RuntimeError):
    """The run stops before any drawing motion: a check failed or nobody confirmed."""


class BadRequest(ValueError):
    """The request does not fit the plan (e.g. a fault injected into a cycle the plan does
    not have): nothing is drawn, exit status 2."""


@dataclasses.dataclass(frozen=True)
class DrawRequest:
    """What to draw.

    Attributes:
      sauces: sauce names in exploration order (one bottle each).
      drawing: the drawing, loaded, placed on the plate and ordered (``ka.drawing``), or
        None for a straight line.
      line_mm, width_mm: the straight line's length and the target width, mm (the width
        also overrides a drawing's own widths when given).
      fill_ml: the nominal fill of each bottle, ml (the simulated cell loads this much).
      dry_run: run every motion with the fingers open.
      allow_unseen, allow_extrapolation: accept a sauce far from the training data, a width
        outside the stacking curve.
      calibrate: squeeze once over the scale after exploring (a full ka.dataset/1 trial).
      test_line: after that, draw one test line on the plate and put the sauce's stacking
        curve through its width (``ka.testline``; needs ``calibrate``).
      adapt: weigh the bottle at rest around every cycle and plan the rest of the drawing
        again with the sauce's updated flow and fill (``run.adaptation``).
      read_widths: with ``adapt``, also read each cycle's widths (``Cell.measure_widths_mm``)
        and scale the sauce's stacking curve through them before the rest is planned again.
    """

    sauces: tuple[str, ...]
    drawing: Drawing | None = None
    line_mm: float | None = None
    width_mm: float | None = None
    fill_ml: float = 400.0
    dry_run: bool = False
    allow_unseen: bool = False
    allow_extrapolation: bool = False
    calibrate: bool = False
    test_line: bool = False
    adapt: bool = False
    read_widths: bool = False

    def __post_init__(self) -> None:
        if self.read_widths and (not self.adapt or self.dry_run):
            raise ValueError(
                "read_widths reads what each cycle drew between the cycles adapt weighs: needs adapt, no dry_run"
            )

    @property
    def calibration_cycles(self) -> int:
        """The squeeze cycles before the drawing's: per sauce the calibration squeeze and
        its test line, each where asked."""
        return len(self.sauces) * (1 + self.test_line) if self.calibrate else 0


@dataclasses.dataclass(frozen=True)
class ExploredSauce:
    """One sauce after exploration and prediction."""

    name: str
    explore: Exploration
    total_mass_g: float
    feature: np.ndarray  # [33]
    distance: float  # RMS z-score against the training data
    prediction: Prediction
    curves: SauceCurves
    # The sauce's calibration on a squeeze over the scale (fit.model.SauceCalibration), or
    # None: then the prediction is the exploration's alone.
    calibration: SauceCalibration | None = None
    # The test line the stacking curve was put through (ka.testline), and by what factor.
    test_line: CalibrationLine | None = None
    stacking_factor: float = 1.0


# -- exploration --------------------------------------------------------------------------


def check_exploration(explore: Exploration, cfg: CellConfig) -> None:
    """Raise :class:`SensorFault` when the exploration record cannot be a real one: NaN or
    saturated torque, a turn that did not reach the commanded angle, or a torque step during
    the pause (the bottle slipping in the fingers)."""
    t, angle, torque = explore.t_s, explore.angle_rad, explore.torque_nm
    if not (np.all(np.isfinite(torque)) and np.all(np.isfinite(angle))):
        raise SensorFault("exploration: the F/T sensor sent NaN; check its cable and restart the run")
    if np.any(np.abs(torque) >= 0.99 * cfg.ft.saturation_nm):
        raise SensorFault(
            f"exploration: torque saturated at {cfg.ft.saturation_nm} N·m; check the F/T "
            f"range and the payload, then restart"
        )
    target = math.radians(cfg.robot.explore_angle_deg)
    end_angle = float(np.mean(angle[t >= cfg.robot.explore_rotation_s + 0.5]))
    if abs(abs(end_angle - angle[0]) - target) > ANGLE_TOLERANCE_RAD:
        raise SensorFault(
            f"exploration: the wrist turned {math.degrees(abs(end_angle - angle[0])):.1f}°, "
            f"not {cfg.robot.explore_angle_deg:.0f}°; check the arm and restart"
        )
    pause = t >= cfg.robot.explore_rotation_s + 0.3
    edges = np.arange(t[pause][0], t[-1], 0.01)
    bins = np.digitize(t[pause], edges)
    means = np.bincount(bins, weights=torque[pause]) / np.maximum(np.bincount(bins), 1)
    means = means[np.bincount(bins) > 0]
    steps = np.abs(np.diff(means))
    if steps.size and steps.max() > SLIP_STEP_NM:
        raise SensorFault(
            f"exploration: the torque stepped by {steps.max():.2f} N·m during the pause — the "
            f"bottle slipped in the fingers; re-seat it and restart"
        )


def feature_distance(model: Model, feature: np.ndarray) -> float:
    """RMS z-score of ``feature`` [33] under the model's feature normaliser (``Model.feature_distance``)."""
    return float(model.feature_distance(np.asarray(feature, float)[None])[0])


def check_squeeze(cycle: int, squeeze: Squeeze) -> None:
    """Raise :class:`SensorFault` when a drawing cycle's record shows the wrist F/T failing
    (non-finite force) or the bottle slipping in the fingers (a step of the wrist force,
    10 ms means, over :data:`SLIP_FORCE_STEP_N`)."""
    t, force = np.asarray(squeeze.t_s, float), np.asarray(squeeze.wrist_force_n, float)
    if not np.all(np.isfinite(force)):
        raise SensorFault(
            f"cycle {cycle}: the wrist F/T sent non-finite forces; check its cable, then --resume the run"
        )
    if t.size < 2:
        return
    bins = np.floor((t - t[0]) / 0.01).astype(int)
    counts = np.bincount(bins)
    means = (np.bincount(bins, weights=force) / np.maximum(counts, 1))[counts > 0]
    steps = np.abs(np.diff(means))
    if steps.size and steps.max() > SLIP_FORCE_STEP_N:
        raise SensorFault(
            f"cycle {cycle}: the wrist force jumped by {steps.max():.1f} N — the bottle slipped in the "
            f"fingers; re-seat it, then --resume the run"
        )


def predict_features_with(
    model: Model, features: np.ndarray, flow_t_s: np.ndarray, calibration: SauceCalibration | None = None
) -> list[Prediction]:
    """The predictions for features [n, 33] of one sauce with the flow at ``flow_t_s`` (s):
    from the exploration alone, or with the sauce's ``calibration``
    (``fit.model.SauceCalibration``; a grey-box model's ``predict_calibrated``)."""
    if calibration is None:
        return model.predict_features(features, flow_t_s=flow_t_s)
    return model.predict_calibrated(features, [calibration] * len(features), flow_t_s=flow_t_s)  # type: ignore[attr-defined]


def predict_sauce(
    model: Model, feature: np.ndarray, flow_t_s: np.ndarray, calibration: SauceCalibration | None = None
) -> Prediction:
    """:func:`predict_features_with` for one feature [33]."""
    return predict_features_with(model, feature[None], flow_t_s, calibration)[0]


def flow_for_fill(
    model: Model, feature: np.ndarray, density_g_ml: float | None, calibration: SauceCalibration | None = None
) -> Callable[[float], np.ndarray] | None:
    """Re-predict the flow curve at another fill (:func:`flow_table` at that one fill), with
    the sauce's ``calibration`` where it has one. None when the model gives no density to
    convert volume to mass."""
    if density_g_ml is None or not np.isfinite(density_g_ml):
        return None
    rho = float(density_g_ml)
    return lambda fill_ml: flow_table(model, feature, rho, np.array([fill_ml], float), calibration)[0]


def explore_sauce(
    cell: Cell,
    model: Model,
    cfg: CellConfig,
    sauce: str,
    record: RunRecord,
    *,
    allow_unseen: bool,
    record_name: str | None = None,
) -> ExploredSauce:
    """Explore the bottle in the gripper, check the signal, predict its curves; the record
    keeps the exploration as ``exploration_<record_name or sauce>.npz``."""
    total_mass_g = cell.weigh_bottle_g()
    record.log(f"{sauce}: bottle weighs {total_mass_g:.1f} g; exploring")
    explore = cell.explore()
    record.write_exploration(record_name or sauce, explore, total_mass_g)
    check_exploration(explore, cfg)
    feature = liquid_feature(explore.t_s, explore.torque_nm, total_mass_g)
    distance = feature_distance(model, feature)
    warning = unseen_warning(sauce, distance)
    if warning is not None:
        record.log("warning: " + warning)
        refuse_unseen(sauce, distance, allow_unseen)
    explored = predicted_sauce(model, sauce, explore, total_mass_g)
    props = explored.prediction.properties
    record.log(
        f"{sauce}: predicted viscosity {props.get('viscosity_cp_at_10_per_s')} cP at 10 1/s, "
        f"fill {props.get('fill_ml')} ml, feature distance {distance:.2f}"
    )
    return explored


def unseen_warning(sauce: str, distance: float) -> str | None:
    """The warning for a sauce far outside the training data (feature distance over
    :data:`UNSEEN_DISTANCE`), or None."""
    if distance <= UNSEEN_DISTANCE:
        return None
    return (
        f"{sauce}: the exploration is far outside the training data (feature distance "
        f"{distance:.1f} > {UNSEEN_DISTANCE}); predictions would be guesses"
    )


def refuse_unseen(sauce: str, distance: float, allow_unseen: bool) -> None:
    """Raise :class:`RunRefused` for a sauce far outside the training data unless allowed
    (a live exploration and a recorded one, ``--plan-only``, alike)."""
    warning = unseen_warning(sauce, distance)
    if warning is not None and not allow_unseen:
        raise RunRefused(warning + "; pass --allow-unseen to draw anyway")


def predicted_sauce(model: Model, sauce: str, explore: Exploration, total_mass_g: float) -> ExploredSauce:
    """One exploration (live or recorded) with its feature, its distance from the training
    data and the model's prediction."""
    feature = liquid_feature(explore.t_s, explore.torque_nm, total_mass_g)
    prediction, curves = predict_for_planning(model, feature)
    return ExploredSauce(sauce, explore, total_mass_g, feature, feature_distance(model, feature), prediction, curves)


def flow_table(
    model: Model,
    feature: np.ndarray,
    density_g_ml: float,
    fills_ml: np.ndarray,
    calibration: SauceCalibration | None = None,
) -> np.ndarray:
    """The flow on :data:`fit.model.PLAN_FLOW_T_S` at each of ``fills_ml`` (ml), in one
    batched prediction: the same exploration feature with the total mass of each fill (the
    model reads the fill from the mass): [K, T] ml/s. Between cycles the re-planner reads it
    instead of calling the model again."""
    from fit.model import PLAN_FLOW_T_S

    x = np.repeat(np.asarray(feature, float)[None], len(fills_ml), axis=0)
    x[:, -1] = model.bottle.mass_empty_g + np.maximum(np.asarray(fills_ml, float), 0.0) * density_g_ml
    return np.array([p.flow_ml_s for p in predict_features_with(model, x, PLAN_FLOW_T_S, calibration)], float)


def predict_for_planning(
    model: Model, feature: np.ndarray, calibration: SauceCalibration | None = None
) -> tuple[Prediction, SauceCurves]:
    """The contract's prediction (1 s flow knots, for the record) and the curves the planner
    uses (the flow on the finer :data:`fit.model.PLAN_FLOW_T_S`: the onset of the flow in
    the first 2 s is what a thin, fast line is drawn in); with the sauce's ``calibration``
    where it has one."""
    from fit.model import PLAN_FLOW_T_S

    prediction = predict_sauce(model, feature, FLOW_T_S, calibration)
    fine = predict_sauce(model, feature, PLAN_FLOW_T_S, calibration)
    return prediction, SauceCurves.from_prediction(fine)


def can_calibrate(model: Model) -> bool:
    """Whether ``model`` calibrates a sauce on a squeeze (a grey-box model does)."""
    return callable(getattr(model, "calibrate", None))


def calibrated_sauce(model: Model, sauce: ExploredSauce, trial: Trial, density_g_ml: float) -> ExploredSauce:
    """``sauce`` (its exploration, e.g. after the calibration squeeze) predicted with its
    parameters calibrated on ``trial``'s exploration and squeeze over the scale (issue 15
    §1; the measured flow uses ``density_g_ml``, g/ml). Raises :class:`RunRefused` for a
    model that cannot calibrate or a squeeze that gives no flow curve."""
    from fit.model import ModelError

    if not can_calibrate(model):
        raise RunRefused(f"a {model.method} model cannot calibrate a sauce on a squeeze; use a greybox model")
    try:
        calibration = model.calibrate([trial], [density_g_ml])[0]  # type: ignore[attr-defined]
    except ModelError as exc:
        raise RunRefused(f"{sauce.name}: calibration failed: {exc}") from None
    prediction, curves = predict_for_planning(model, sauce.feature, calibration)
    return dataclasses.replace(sauce, prediction=prediction, curves=curves, calibration=calibration)


def with_calibration(model: Model, sauce: ExploredSauce, calibrated: ExploredSauce) -> ExploredSauce:
    """``sauce`` (explored again after the calibration) predicted with ``calibrated``'s
    calibration and its stacking curve through ``calibrated``'s test line (each where it has one)."""
    if calibrated.calibration is not None:
        prediction, curves = predict_for_planning(model, sauce.feature, calibrated.calibration)
        sauce = dataclasses.replace(sauce, prediction=prediction, curves=curves, calibration=calibrated.calibration)
    if calibrated.test_line is None:
        return sauce
    return with_stacking_factor(sauce, calibrated.test_line, calibrated.stacking_factor)


def with_stacking_factor(sauce: ExploredSauce, line: CalibrationLine, factor: float) -> ExploredSauce:
    """``sauce`` with its stacking curves (the prediction's and the planner's, with their
    bands) scaled by ``factor``, the test ``line``'s."""
    return dataclasses.replace(
        sauce,
        prediction=sauce.prediction.with_stacking_scale(factor),
        curves=sauce.curves.with_stacking_scale(factor),
        test_line=line,
        stacking_factor=factor,
    )


def sauce_through_test_line(
    cell: Cell, cfg: CellConfig, sauce: ExploredSauce, density_g_ml: float, record: RunRecord, hooks: Hooks
) -> ExploredSauce:
    """Draw the test line (``ka.testline``) with ``sauce``'s curves on a clean plate, after
    the safety checks, and return ``sauce`` with its stacking curve through the line's width
    and volume per length (read as :data:`ka.testline.TEST_LINE_FORM`). Raises RunRefused
    when the line cannot be planned or says something implausible, SafetyError when its plan
    fails the checks."""
    try:
        plan, cut = plan_test_line(sauce.curves, cfg, sauce.name)
    except PlanError as exc:
        raise RunRefused(f"{sauce.name}: the test line cannot be planned: {exc}") from None
    if cut:
        record.log(f"{sauce.name}: the test line is cut to what one squeeze cycle lays")
    require_safe(plan, cfg, hooks.reachable)
    record.write_json(f"test_line_{sauce.name}_plan.json", plan.to_json())
    record.log(f"{sauce.name}: test line plan passed the safety checks; drawing it")
    cell.home()  # from the scale, up and to the dispensing pose, as before a drawing's first cycle
    cell.clear_plate()
    laid = lay_test_line(cell, plan.strokes[0], sauce.curves.widths_mm, sauce.curves.stacking_ml_cm, density_g_ml)
    record.write_test_line(sauce.name, plan.strokes[0].motion(), laid.squeeze, laid.widths_mm)
    line = laid.label
    cell.home()
    try:
        through = sauce_through_line(sauce, line)
    except ValueError as exc:
        record.write_json(f"test_line_{sauce.name}.json", {**line.to_json(), "form": TEST_LINE_FORM, "used": False})
        raise RunRefused(f"{sauce.name}: {exc}") from None
    record.write_json(
        f"test_line_{sauce.name}.json",
        {**line.to_json(), "form": TEST_LINE_FORM, "used": True, "factor": through.stacking_factor},
    )
    return through


def sauce_through_line(sauce: ExploredSauce, line: CalibrationLine) -> ExploredSauce:
    """``sauce`` with its stacking curve through a test ``line``: its width and the volume
    per length of :data:`ka.testline.TEST_LINE_FORM` (``ka.curves.stacking_through``, which
    raises ValueError for a line that is not plausible)."""
    _, factor = stacking_through(
        sauce.curves.widths_mm,
        sauce.curves.stacking_ml_cm,
        line.width_mm,
        line.volume_per_length_ml_cm(TEST_LINE_FORM),
    )
    return with_stacking_factor(sauce, line, factor)


def calibration_lines(sauce: ExploredSauce) -> list[str]:
    """The summary's before → after of a calibrated sauce and its test line (nothing for an
    uncalibrated one)."""
    line = sauce.test_line
    lines = [] if line is None else [line_summary_of(sauce)]
    note = None if line is None else line.uneven_note(sauce.name)
    if note is not None:
        lines.append(note)
    c = sauce.calibration
    if c is None:
        return lines

    def change(key: str, unit: str) -> str:
        a, b = c.before.get(key), c.after.get(key)
        return "?" if a is None or b is None else f"{a:.3g} → {b:.3g}" + (f" {unit}" if unit else "")

    return [
        f"{sauce.name}: calibrated on the squeeze over the scale ({c.trial_id}): viscosity "
        f"{change('viscosity_cp_at_10_per_s', 'cP')}, yield stress {change('yield_stress_pa', 'Pa')}, "
        f"flow index {change('flow_index', '')}; the model's miss of that squeeze's flow "
        f"{c.flow_error_before_ml_s:.3f} → {c.flow_error_after_ml_s:.3f} ml/s"
    ] + lines


def line_summary_of(sauce: ExploredSauce) -> str:
    """The summary's line on a sauce's test line."""
    line = sauce.test_line
    assert line is not None
    planned = "" if line.target_width_mm is None else f" planned at {line.target_width_mm:g} mm"
    return (
        f"{sauce.name}: test line{planned} came out {line.width_mm:.1f} mm with "
        f"{line.volume_per_length_ml_cm(TEST_LINE_FORM):.3f} ml/cm ({TEST_LINE_FORM}): stacking curve "
        f"× {sauce.stacking_factor:.2f}"
    )


def calibration_trial(cell: Cell, cfg: CellConfig, sauce: ExploredSauce, density_g_ml: float, fill_ml: float) -> Trial:
    """Squeeze the fixed profile once over the scale: with the exploration, a complete
    ``ka.dataset/1`` trial."""
    cell.clear_plate()
    squeeze = cell.squeeze(Motion.hold(*cfg.scale_xy_mm, cfg.nozzle_height_mm, cfg.squeeze_profile.duration_s))
    return Trial(
        id="t00000",
        liquid=sauce.name,
        fill_ml=fill_ml,
        total_mass_g=sauce.total_mass_g,
        explore=sauce.explore,
        squeeze=squeeze,
    )


def save_calibration(record: RunRecord, cfg: CellConfig, trial: Trial, density_g_ml: float) -> Path:
    """The calibration trial as ``trial_<sauce>.h5`` (``ka.dataset/1``, split "train"). The
    density is the model's estimate unless the operator knows better; the viscometer
    reading is unknown (NaN)."""
    path = record.path / f"trial_{trial.liquid}.h5"
    ds = Dataset(
        bottle=cfg.bottle,
        squeeze_profile=cfg.squeeze_profile,
        source=f"run.draw {record.path.name}",
        liquids={trial.liquid: Liquid(trial.liquid, "train", density_g_ml, float("nan"))},
        trials={trial.id: trial},
    )
    save_dataset(ds, path)
    return path


# -- planning -------------------------------------------------------------------------------


def build_plan(request: DrawRequest, explored: Mapping[str, ExploredSauce], cfg: CellConfig, model: Model) -> Plan:
    """The whole plan for the request, with fill tracking through the model."""
    refill = {
        name: flow_for_fill(model, s.feature, s.prediction.properties.get("density_g_ml"), s.calibration)
        for name, s in explored.items()
    }
    flows = {k: v for k, v in refill.items() if v is not None}
    if request.drawing is None:
        if request.line_mm is None or request.width_mm is None:
            raise BadRequest("say what to draw: a drawing, or a straight line's length and width")
        sauce = request.sauces[0]
        return plan_line(
            explored[sauce].curves,
            cfg,
            length_mm=float(request.line_mm),
            width_mm=float(request.width_mm),
            sauce=sauce,
            flow_for_fill=flows.get(sauce),
        )
    unknown = sorted({str(s.sauce) for s in request.drawing.strokes} - set(explored))
    if unknown:
        raise RunRefused(
            f"the drawing uses sauce(s) {', '.join(unknown)} that were not explored; list them in --sauces"
        )
    return plan_drawing(
        request.drawing,
        {k: s.curves for k, s in explored.items()},
        cfg,
        width_mm=request.width_mm,
        flow_for_fill=flows,
        allow_extrapolation=request.allow_extrapolation,
    )


def summary_lines(explored: Mapping[str, ExploredSauce], plan: Plan) -> list[str]:
    """What a person reads before confirming: the sauce estimates (with the band of the
    width at each target, from a model with uncertainty bands), the time, the warnings."""
    lines = []
    bands = plan_width_bands(plan)
    for s in explored.values():
        p = s.prediction.properties

        def fmt(key: str, unit: str, spec: str = ".3g", p: Mapping[str, float | None] = p) -> str:
            v = p.get(key)
            return "?" if v is None else f"{v:{spec}} {unit}"

        lines.append(
            f"{s.name}: viscosity ≈ {fmt('viscosity_cp_at_10_per_s', 'cP')} at 10 1/s, yield stress "
            f"{fmt('yield_stress_pa', 'Pa')}, fill ≈ {fmt('fill_ml', 'ml', '.0f')}, "
            f"feature distance {s.distance:.2f}"
        )
        lines += calibration_lines(s)
        if s.name in bands:
            texts = (width_band_text(t, b, s.curves.band_level) for t, b in bands[s.name].items())
            lines.append(f"{s.name}: " + "; ".join(texts))
    lines.append(
        f"plan: {len(plan.strokes)} squeeze cycle(s), {plan.duration_s:.0f} s of drawing, "
        f"{len(plan.warnings)} warning(s)"
    )
    lines += [f"warning: {w}" for w in plan.warnings]
    return lines


# -- drawing -------------------------------------------------------------------------------


def draw_cycles(
    cell: Cell,
    plan: Plan,
    record: RunRecord,
    *,
    dry_run: bool,
    done: Sequence[int] = (),
    current_sauce: str | None = None,
    adapter: Adapter | None = None,
) -> Plan:
    """Draw every cycle not in ``done``, in order: travel to the start, squeeze while moving,
    mark the cycle done. Swaps the bottle (an operator step) when the sauce changes. With an
    ``adapter`` the bottle is weighed around each cycle and the cycles after it are planned
    again (``run.adaptation``). Returns the plan drawn (the last re-planned one)."""
    skip = set(done)
    bar = tqdm(total=len(plan.strokes) - len(skip), desc="drawing", unit="cycle")
    i = 0
    while i < len(plan.strokes):
        if i in skip:
            i += 1
            continue
        stroke = plan.strokes[i]
        loaded = stroke.sauce != current_sauce
        if loaded:
            record.log(f"cycle {i}: load the bottle of {stroke.sauce}")
            cell.load_bottle(stroke.sauce, None)
            current_sauce = stroke.sauce
        if adapter is not None and (loaded or stroke.sauce not in adapter.last):
            # Weighed at rest, and this cycle and the rest planned again at the weighed fill.
            plan = adapter.start(stroke.sauce, i, plan)
            bar.total = len(plan.strokes) - len(skip)
            stroke = plan.strokes[i]
        travel = {tr.after_stroke: tr for tr in plan.travel}
        if (i - 1) in travel:
            tr = travel[i - 1]
            cell.travel(np.asarray(tr.x_mm), np.asarray(tr.y_mm), np.asarray(tr.z_mm))
        motion = stroke.motion()
        record.log(
            f"cycle {i}: {stroke.sauce}, {stroke.target_width_mm:.1f} mm, {motion.t_s[-1]:.1f} s"
            + (" (dry run)" if dry_run else "")
        )
        squeeze = cell.squeeze(motion, dispense=not dry_run)
        record.write_cycle(i, motion, squeeze)
        check_squeeze(i, squeeze)  # a cycle whose bottle slipped is kept but not done: --resume redraws it
        record.mark_cycle_done(i)
        if adapter is not None:
            plan = adapter.after_cycle(i, plan)
            bar.total = len(plan.strokes) - len(skip)
        bar.update(1)
        i += 1
    bar.close()
    return plan


def safe_stop(cell: Cell, record: RunRecord, reason: str) -> None:
    """Stop the arm and open the fingers (never raises), and log why."""
    try:
        cell.stop()
    except Exception as exc:  # noqa: BLE001 — the stop must not hide the original fault
        record.log(f"stop raised {type(exc).__name__}: {exc}")
    record.log(f"stopped: {reason}")


# -- the whole procedure ----------------------------------------------------------------------


@dataclasses.dataclass
class Hooks:
    """What differs between the simulated and the real cell, outside the Cell protocol.

    Attributes:
      confirm: asks a person to go ahead with the summary shown; True to draw.
      reachable: the arm's IK check on plate-frame positions (safety), or None.
      after_drawing: called with the record when the drawing is finished or aborted
        (the simulated cell renders the plate).
      loop_stats: the control loop's period statistics, for the outcome.
      true_density_g_ml: the sauce's known density for a calibration trial (sim), or None
        to use the model's estimate.
      check_plan: called with the whole plan before its safety checks; raises
        :class:`BadRequest` when the request does not fit it (an injected fault's cycle).
    """

    confirm: Callable[[list[str]], bool]
    reachable: Reachable | None = None
    after_drawing: Callable[[RunRecord], None] | None = None
    loop_stats: Callable[[], dict] | None = None
    true_density_g_ml: Callable[[str], float] | None = None
    check_plan: Callable[[Plan], None] | None = None


def _predictions_doc(model: Model, explored: Mapping[str, ExploredSauce]) -> dict:
    from fit.predict import predictions_document

    name = f"{model.config.method} model, kitchen-artist {model.config.version}"
    return predictions_document(name, list(explored), [s.prediction for s in explored.values()])


def prepare(
    cell: Cell, cfg: CellConfig, model: Model, request: DrawRequest, record: RunRecord, hooks: Hooks
) -> tuple[dict[str, ExploredSauce], Plan]:
    """Everything before the first drawing motion: explore each sauce, predict, plan, check,
    preview. Raises RunRefused, SafetyError, CellFault or a planning error."""
    from ka.preview import write_preview

    cell.home()
    cell.clear_plate()
    explored: dict[str, ExploredSauce] = {}
    for sauce in request.sauces:
        record.log(f"load the bottle of {sauce} ({request.fill_ml:.0f} ml)")
        cell.load_bottle(sauce, request.fill_ml)
        explored[sauce] = s = explore_sauce(cell, model, cfg, sauce, record, allow_unseen=request.allow_unseen)
        if request.calibrate:
            rho = sauce_density_g_ml(hooks, s)
            if rho is None:
                raise RunRefused(
                    f"{sauce}: the model estimates no density, which a calibration trial needs; "
                    f"draw without --calibrate or use a greybox model"
                )
            trial = calibration_trial(cell, cfg, s, rho, request.fill_ml)
            record.log(f"{sauce}: calibration squeeze saved to {save_calibration(record, cfg, trial, rho).name}")
            if can_calibrate(model):
                s = calibrated_sauce(model, s, trial, rho)
            else:
                record.log(f"{sauce}: a {model.method} model cannot calibrate; planning from the exploration")
            if request.test_line:
                s = sauce_through_test_line(cell, cfg, s, rho, record, hooks)
            # Explored again at the fill the calibration (and the test line) left (kept beside
            # the first, never over it), and predicted with what they found.
            again = explore_sauce(
                cell,
                model,
                cfg,
                sauce,
                record,
                allow_unseen=request.allow_unseen,
                record_name=f"{sauce}_after_calibration",
            )
            explored[sauce] = s = with_calibration(model, again, s)
            for line in calibration_lines(s):
                record.log(line)
        cell.clear_plate()
    record.write_json("predictions.json", _predictions_doc(model, explored))
    plan = build_plan(request, explored, cfg, model)
    if hooks.check_plan is not None:
        hooks.check_plan(plan)
    record.write_json("plan.json", plan.to_json())
    write_preview(plan, cfg, record.path / "preview.png", speed_plot_path=record.path / "preview_speed.png")
    require_safe(plan, cfg, hooks.reachable)
    record.log(f"plan passed the safety checks: {len(plan.strokes)} cycle(s)")
    return explored, plan


def sauce_density_g_ml(hooks: Hooks, sauce: ExploredSauce) -> float | None:
    """The density a scale or F/T mass of ``sauce`` is turned into volume with, g/ml: the
    known one where the cell gives it (the simulated cell), else the model's estimate (None
    when the model has none)."""
    if hooks.true_density_g_ml is not None:
        return hooks.true_density_g_ml(sauce.name)
    return sauce.prediction.properties.get("density_g_ml")


def make_adapter(
    cell: Cell,
    cfg: CellConfig,
    model: Model,
    request: DrawRequest,
    record: RunRecord,
    hooks: Hooks,
    explored: Mapping[str, ExploredSauce],
) -> Adapter:
    """The run's :class:`run.adaptation.Adapter`: each sauce's fill tracking and the density
    its weighings are turned into volumes with (the known one where the cell has it, else the
    model's estimate). Raises RunRefused when a sauce has neither."""
    from run.adaptation import AdaptationError, Adapter, table_flow

    rho = {name: sauce_density_g_ml(hooks, s) for name, s in explored.items()}
    refill: dict[str, Callable[[float], np.ndarray] | None] = {}
    for name, s in explored.items():
        est = s.prediction.properties.get("density_g_ml")
        fill = s.curves.fill_ml
        if est is None or not np.isfinite(est) or fill is None:
            refill[name] = None
            continue
        # The weighed fill may lie above the model's estimate: the table reaches past it.
        fills = np.linspace(0.0, min(1.25 * fill, model.bottle.capacity_ml), 41)
        refill[name] = table_flow(fills, flow_table(model, s.feature, est, fills, s.calibration))
    try:
        return Adapter.for_run(cell, cfg, request, record, explored, refill, rho, hooks.reachable)
    except AdaptationError as exc:
        raise RunRefused(str(exc)) from None


@contextlib.contextmanager
def settled_heap() -> Iterator[None]:
    """While the cycles are drawn, the objects the run made before (the model, JAX's compiled
    code, the first plan) are kept out of the garbage collector's way (``gc.freeze``, after
    one collection); what drawing makes is still collected, and the frozen objects are handed
    back at the end (``gc.unfreeze``). A full collection walks every live object: in a process
    holding the model it took 0.2-0.45 s, and one that fell inside an update made it 0.60 s
    against 0.07 s median (``bench/adapt_bench.py --read-widths --world springback``, garlic
    aioli); on the real cell such a pause inside a squeeze stalls the 500 Hz servo stream."""
    ours = gc.get_freeze_count() == 0  # unfreezing hands back all: only when none were frozen before
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        if ours:
            gc.unfreeze()


def execute(
    cell: Cell,
    cfg: CellConfig,
    model: Model,
    request: DrawRequest,
    record: RunRecord,
    hooks: Hooks,
    *,
    resume_plan: Plan | None = None,
    say: Callable[[str], None] = print,
) -> int:
    """The whole run on a connected cell; returns the exit status. Never raises for a
    fault, a refusal or Ctrl-C: each ends with the cell stopped and ``outcome.json``."""
    status, reason, code = "completed", "drawing finished", EXIT_OK
    try:
        adapter = None
        if resume_plan is None:
            if request.adapt:
                from run.adaptation import weighing_refusal

                refusal = weighing_refusal(cell)
                if refusal is not None:
                    raise BadRequest(refusal)
            explored, plan = prepare(cell, cfg, model, request, record, hooks)
            lines = summary_lines(explored, plan)
            if request.adapt:
                adapter = make_adapter(cell, cfg, model, request, record, hooks, explored)
                lines.append(
                    "adapting: the bottle is weighed at rest around every cycle"
                    + (" and the widths it drew read" if request.read_widths else "")
                    + " and the rest re-planned"
                )
            done: list[int] = []
            current = request.sauces[-1]
        else:
            plan, done, current = resume_plan, record.cycles_done(), None
            require_safe(plan, cfg, hooks.reachable)
            lines = [f"resume {record.path}: {len(plan.strokes) - len(done)} of {len(plan.strokes)} cycle(s) left"]
        for line in lines:
            say(line)
            record.log(line)
        say(f"preview: {record.path / 'preview.png'}")
        if not hooks.confirm(lines):
            raise RunRefused("not confirmed; nothing was drawn (pass --yes to skip the question)")
        record.log("confirmed")
        with settled_heap():
            draw_cycles(cell, plan, record, dry_run=request.dry_run, done=done, current_sauce=current, adapter=adapter)
        cell.home()
    except BadRequest as exc:
        status, reason, code = "refused", str(exc), EXIT_BAD_INPUT
    except (RunRefused, SafetyError, PlanError) as exc:
        status, reason, code = "refused", str(exc), EXIT_REFUSED
    except CellFault as exc:
        status, reason, code = "aborted", f"{type(exc).__name__}: {exc}", EXIT_ABORTED
    except KeyboardInterrupt as exc:
        # Ctrl-C, or a signal handled like it (run.draw raises SIGTERM as one, with its reason).
        status, reason, code = "aborted", str(exc) or "interrupted by the operator (Ctrl-C)", EXIT_ABORTED
    except BaseException as exc:
        # A bug or an unexpected error: still stop safely and keep the record, then let it show.
        safe_stop(cell, record, f"unexpected {type(exc).__name__}: {exc}")
        record.write_outcome("error", f"{type(exc).__name__}: {exc}", cycles_done=record.cycles_done())
        raise
    if code != EXIT_OK:
        safe_stop(cell, record, reason)
    extra: dict[str, object] = {"cycles_done": record.cycles_done()}
    if hooks.loop_stats is not None:
        extra["loop"] = hooks.loop_stats()
    if hooks.after_drawing is not None:
        hooks.after_drawing(record)
    record.write_outcome(status, reason, **extra)
    record.log(f"outcome: {status}: {reason}")
    say(f"{status}: {reason} (record: {record.path})")
    return code
