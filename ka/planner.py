"""From strokes in plate millimetres to a timed, safe plan (``ka.plan/1``): the orchestration.

One squeeze cycle draws one planned stroke, timed by :func:`ka.timing.squeeze_schedule`
(the nozzle waits for :data:`ka.timing.START_VOLUME_ML` to flow, then moves at

    v(t) = 10 · q̂(t) / λ̂(w)        (mm/s, q̂ in ml/s, λ̂ in ml/cm)

clipped to the cell's speed and acceleration limits, so that the volume laid per length is
the stacking curve's λ̂(w) for the target width w; when the path is done the fingers
release to ``cell.gripper.open_mm``). A squeeze covers at most ∫ v dt of path; a longer
stroke is split at natural points (:func:`ka.paths.choose_break_mm`: corners first, else
where the curvature changes least) into several cycles, with a travel move (lift, move,
lower) between consecutive strokes. Corners are taken slowly enough that the turn stays
within the acceleration limit (:func:`corner_limited_schedule`).
Fill tracking: each cycle's dispensed volume ∫ q̂ dt (squeezing part) lowers the fill, and
the next cycle's flow curve is re-predicted for that fill when a ``flow_for_fill`` is given.

Where the target width cannot be reached (speed or acceleration clipping, widths outside
the stacking curve), each stroke says so with the width that will result
(:func:`ka.curves.width_at` of the laid volume per length) — never silently; with a model's
uncertainty bands each cycle also carries the band of the width it lays
(:func:`ka.uncertainty.width_band_mm`), and a warning where that band is wider than ±15 % of
the target (:func:`ka.uncertainty.width_band_warning`). The plan's
records and file are :mod:`ka.plan`; its geometry :mod:`ka.paths`; its timing :mod:`ka.timing`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ka.cellconfig import CellConfig
from ka.curves import volume_per_length_at, width_at, with_stacking_scaled
from ka.paths import (
    LENGTH_EPS_MM,
    PathSpeedCap,
    arc_length_mm,
    choose_break_mm,
    dedupe_vertices,
    point_at,
    sampled_acceleration_mm_s2,
    sub_path,
)
from ka.plan import Plan, PlanError, PlannedStroke, Travel
from ka.timing import DEFAULT_SAMPLE_HZ, CycleConfig, CycleSchedule, squeeze_schedule, trapezoid_cumulative
from ka.uncertainty import BAND_LEVEL, band_problem, width_band_mm, width_band_warning

if TYPE_CHECKING:  # ka.drawing imports scikit-image and svgelements; the planner does not need them
    from ka.drawing import Drawing

# A deviation of the predicted width from the target larger than this is reported, mm:
# about the labelling noise of a stroke width (sim/deposit.py label noise ~0.3-0.5 mm).
WIDTH_TOLERANCE_MM = 0.5
# ... when it covers at least this much path (or the target width, if wider), mm: a
# deviation over less than the stroke's own width reads as its round end or start (the
# braking ramp at the stop lays such a cap).
WIDTH_WARN_MIN_PATH_MM = 1.0
# A squeeze that covers less path than this at the target width is "flow too low", mm:
# the stroke then needs many release/re-grip cycles (the stacking streams need 20 mm).
LOW_FLOW_CYCLE_MM = 20.0
# Smallest useful cycle, mm: below one nozzle diameter a cycle only lays a blob.
MIN_CYCLE_MM = 3.0
# Predicted widths are reported up to this multiple of the stacking curve's widest width:
# where the nozzle nearly stands still (ramps), λ = q/v grows without bound.
PREDICTED_WIDTH_CAP = 2.0
# Corners: the planner aims the cornering acceleration at this fraction of the cell's limit
# (headroom for re-timing), and re-times a cycle at most this often.
CORNER_ACCEL_FRACTION = 0.9
CORNER_BRAKE_FRACTION = 0.6
CORNER_ITERATIONS = 12
CORNER_SPREAD_SAMPLES = 2
# How to give a valid target width for a line or a whole drawing.
_WIDTH_FIX = "pass a positive, finite --width-mm"


@dataclasses.dataclass(frozen=True, eq=False)
class SauceCurves:
    """One sauce's predicted curves, as the planner uses them.

    Attributes:
      flow_t_s: knot times of the flow curve, s, strictly increasing from 0 to at least the
        squeeze duration. Shape [T] (usually ``ka.curves.FLOW_T_S``).
      flow_ml_s: predicted flow rate under the fixed squeeze at those times, ml/s. Shape [T].
      widths_mm: stroke widths, mm, strictly increasing. Shape [W] (usually STACKING_WIDTHS_MM).
      stacking_ml_cm: volume per length that gives each width, ml/cm, strictly increasing. [W].
      fill_ml: the fill the flow curve holds for, ml (needed for fill tracking), or None.
      flow_band_ml_s: the flow's uncertainty band, rows (low, high), ml/s, [2, T], or None
        for a model without one (``fit.model.Prediction.flow_band_ml_s``).
      stacking_band_ml_cm: the stacking curve's band, rows (low, high), ml/cm, positive,
        [2, W], or None.
      band_level: the share of true curves the bands are calibrated to hold, (0, 1).
    """

    flow_t_s: np.ndarray
    flow_ml_s: np.ndarray
    widths_mm: np.ndarray
    stacking_ml_cm: np.ndarray
    fill_ml: float | None = None
    flow_band_ml_s: np.ndarray | None = None
    stacking_band_ml_cm: np.ndarray | None = None
    band_level: float = BAND_LEVEL

    def __post_init__(self) -> None:
        t = np.asarray(self.flow_t_s, float)
        q = np.asarray(self.flow_ml_s, float)
        w = np.asarray(self.widths_mm, float)
        lam = np.asarray(self.stacking_ml_cm, float)
        if t.ndim != 1 or t.size < 2 or q.shape != t.shape:
            raise PlanError(
                f"sauce curves: flow_t_s and flow_ml_s must be 1-D of one length >= 2, "
                f"got shapes {t.shape} and {q.shape}"
            )
        if w.ndim != 1 or w.size < 2 or lam.shape != w.shape:
            raise PlanError(
                f"sauce curves: widths_mm and stacking_ml_cm must be 1-D of one length >= 2, "
                f"got shapes {w.shape} and {lam.shape}"
            )
        if not all(np.all(np.isfinite(a)) for a in (t, q, w, lam)):
            raise PlanError("sauce curves: the curves contain NaN or infinite values; check the model's prediction")
        if np.any(np.diff(t) <= 0) or np.any(np.diff(w) <= 0):
            raise PlanError("sauce curves: flow_t_s and widths_mm must increase strictly")
        if lam[0] <= 0 or np.any(np.diff(lam) <= 0):
            raise PlanError(
                "sauce curves: the stacking curve must be positive and increase strictly with width "
                "to be inverted; check the model's prediction for this sauce"
            )
        if self.fill_ml is not None and not (math.isfinite(self.fill_ml) and self.fill_ml > 0):
            raise PlanError(f"sauce curves: fill_ml must be a positive number or None, got {self.fill_ml}")
        for name, arr in (("flow_t_s", t), ("flow_ml_s", q), ("widths_mm", w), ("stacking_ml_cm", lam)):
            object.__setattr__(self, name, arr)
        self._check_bands()

    def _check_bands(self) -> None:
        """Refuse a band of the wrong shape, non-finite, with low above high, or (stacking)
        not positive; store the bands as float64."""
        if not (math.isfinite(self.band_level) and 0.0 < self.band_level < 1.0):
            raise PlanError(f"sauce curves: band_level must lie in (0, 1), got {self.band_level}")
        for name, curve, positive in (
            ("flow_band_ml_s", self.flow_ml_s, False),
            ("stacking_band_ml_cm", self.stacking_ml_cm, True),
        ):
            band = getattr(self, name)
            if band is None:
                continue
            problem = band_problem(band, curve, positive=positive)
            if problem is not None:
                raise PlanError(f"sauce curves: {name} {problem}; check the model's uncertainty band")
            object.__setattr__(self, name, np.asarray(band, float))

    @classmethod
    def from_prediction(cls, prediction: Any, fill_ml: float | None = None) -> SauceCurves:
        """Curves from a ``fit.model.Prediction`` (flow_t_s, flow_ml_s, widths_mm, stacking_ml_cm,
        and its bands ``flow_band_ml_s``, ``stacking_band_ml_cm`` when it has them); ``fill_ml``
        defaults to the prediction's ``properties["fill_ml"]`` when it has one."""
        if fill_ml is None:
            fill_ml = (getattr(prediction, "properties", None) or {}).get("fill_ml")
        return cls(
            prediction.flow_t_s,
            prediction.flow_ml_s,
            prediction.widths_mm,
            prediction.stacking_ml_cm,
            None if fill_ml is None else float(fill_ml),
            flow_band_ml_s=getattr(prediction, "flow_band_ml_s", None),
            stacking_band_ml_cm=getattr(prediction, "stacking_band_ml_cm", None),
        )

    def with_flow(self, flow_ml_s: np.ndarray, fill_ml: float | None) -> SauceCurves:
        """The same stacking curve with another flow curve (on the same knot times). A flow
        band moves with the flow, keeping its distance from it (the re-prediction for a
        fill gives no band of its own, and the model's error is the sauce's, not the fill's)."""
        flow = np.asarray(flow_ml_s, float)
        band = self.flow_band_ml_s
        if band is not None and flow.shape == self.flow_ml_s.shape:
            band = band + (flow - self.flow_ml_s)[None]
        return dataclasses.replace(self, flow_ml_s=flow, fill_ml=fill_ml, flow_band_ml_s=band)

    def with_stacking_scale(self, factor: float) -> SauceCurves:
        """The same curves with the stacking curve and its band multiplied by ``factor`` (a
        test line's, or what the widths read between cycles say; > 0)."""
        return with_stacking_scaled(self, factor)

    def vpl_for_width(self, width_mm: float) -> float:
        """Volume per length for ``width_mm``, ml/cm (linear extension outside the curve)."""
        return float(volume_per_length_at(width_mm, self.widths_mm, self.stacking_ml_cm, extrapolate=True))

    def in_range(self, width_mm: float) -> bool:
        return bool(self.widths_mm[0] - 1e-9 <= width_mm <= self.widths_mm[-1] + 1e-9)


FlowForFill = Callable[[float], np.ndarray]  # fill_ml -> flow_ml_s on the same flow_t_s


# ---------------------------------------------------------------------------------------
# One cycle on a cell


def cell_schedule(
    curves: SauceCurves,
    cell: CellConfig,
    width_mm: float,
    length_mm: float,
    sample_hz: float = DEFAULT_SAMPLE_HZ,
    *,
    speed_cap_mm_s: np.ndarray | None = None,
    path_cap: PathSpeedCap | None = None,
) -> CycleSchedule:
    """:func:`ka.timing.squeeze_schedule` with a cell's cycle (:meth:`CycleConfig.of_cell`)
    and the volume per length of target width ``width_mm``, mm, along ``length_mm``, mm."""
    if curves.flow_t_s[-1] < cell.squeeze_profile.duration_s - 1e-9:
        raise PlanError(
            f"the flow curve covers 0–{curves.flow_t_s[-1]:g} s but the squeeze lasts "
            f"{cell.squeeze_profile.duration_s:g} s; predict the flow over the whole profile"
        )
    return squeeze_schedule(
        curves.flow_t_s,
        curves.flow_ml_s,
        CycleConfig.of_cell(cell, sample_hz),
        vpl_ml_cm=curves.vpl_for_width(width_mm),
        length_mm=length_mm,
        speed_cap_mm_s=speed_cap_mm_s,
        path_cap=path_cap,
    )


def predicted_widths_mm(schedule: CycleSchedule, curves: SauceCurves, target_width_mm: float) -> np.ndarray:
    """Width the stream lays at each sample, mm.

    A bead's width is set by the volume laid within about one width of path, so the laid
    volume per length at a sample is read over the path window [s − w/2, s + w/2] (w the
    target width, clipped to the path): 10 × (volume laid while the nozzle crossed the
    window) / window length, ml/cm, turned into a width by :func:`ka.curves.width_at`
    (linear outside the curve, capped at :data:`PREDICTED_WIDTH_CAP` × its widest width).
    The volume is counted from the nozzle leaving the start to its stop: the start blob
    (:data:`START_VOLUME_ML`) and the drip after the release are not part of the line.
    Shape [P].
    """
    t, s, q = schedule.t_s, schedule.s_mm, schedule.flow_ml_s
    dt = float(t[1] - t[0])
    length = schedule.length_mm
    cap = PREDICTED_WIDTH_CAP * float(curves.widths_mm[-1])
    if length <= LENGTH_EPS_MM:
        return np.full(t.shape, cap)
    volume = trapezoid_cumulative(q, dt)
    during = (t >= schedule.t_start_s - 1e-9) & (t <= schedule.t_stop_s + 1e-9)
    s_in, v_in = s[during], volume[during] - volume[during][0]
    first = np.concatenate([[True], np.diff(s_in) > 0])  # the first sample at each new arc length
    s_u, v_u = s_in[first], v_in[first]
    v_u[-1] = v_in[-1]  # what flows while braking lands at the end
    half = 0.5 * min(target_width_mm, length)
    lo = np.clip(s - half, 0.0, length - 2 * half)
    hi = lo + 2 * half
    lam = 10.0 * (np.interp(hi, s_u, v_u) - np.interp(lo, s_u, v_u)) / (hi - lo)
    w = width_at(np.maximum(lam, 1e-12), curves.widths_mm, curves.stacking_ml_cm, extrapolate=True)
    return np.clip(w, 0.0, cap)


def width_warnings(
    schedule: CycleSchedule, curves: SauceCurves, cell: CellConfig, target_mm: float, widths_mm: np.ndarray
) -> list[str]:
    """Honest notes on the width this cycle will lay (see module docstring)."""
    notes = []
    lo, hi = float(curves.widths_mm[0]), float(curves.widths_mm[-1])
    if not curves.in_range(target_mm):
        notes.append(
            f"target width {target_mm:g} mm is outside the stacking curve's {lo:g}–{hi:g} mm: "
            f"the volume per length is extrapolated and the width is uncertain"
        )
    v = schedule.speed_mm_s
    ds = v * (schedule.t_s[1] - schedule.t_s[0])  # path per sample, mm
    off = (v > 0) & (np.abs(widths_mm - target_mm) > WIDTH_TOLERANCE_MM)
    off_mm = float(np.sum(ds[off]))
    if off_mm >= max(WIDTH_WARN_MIN_PATH_MM, target_mm):
        clipped = off & (schedule.wanted_speed_mm_s > cell.limits.speed_mm_s + 1e-9)
        cause = (
            f"the speed is clipped at the cell's {cell.limits.speed_mm_s:g} mm/s limit"
            if np.sum(ds[clipped]) >= 0.5 * off_mm
            else f"the speed cannot follow the flow within the cell's {cell.limits.accel_mm_s2:g} mm/s² "
            f"acceleration limit"
        )
        notes.append(
            f"width {target_mm:g} mm is not reached over {off_mm:.0f} of {schedule.length_mm:.0f} mm: "
            f"{float(np.min(widths_mm[off])):.1f}–{float(np.max(widths_mm[off])):.1f} mm will result "
            f"where {cause}"
        )
    return notes


def corner_limited_schedule(
    curves: SauceCurves, cell: CellConfig, width_mm: float, piece_xy_mm: np.ndarray, sample_hz: float
) -> tuple[CycleSchedule, np.ndarray]:
    """One cycle along ``piece_xy_mm`` [P, 2] whose nozzle acceleration — along the path and
    across it, where the path turns — stays within the cell's limit.

    The schedule limits the speed's change along the path; at a corner the direction turns
    within one sample, an acceleration of about 2·v·sin(θ/2)/dt. Where the sampled
    positions exceed CORNER_ACCEL_FRACTION of the limit, the speed cap there (and on the
    samples either side) is lowered in proportion and the cycle re-timed, until none does
    (the caps only fall, so it settles; a cycle that corners slow down ends where it got).
    Returns (schedule, positions [P', 2]).
    """
    arc = arc_length_mm(piece_xy_mm)
    limit = CORNER_ACCEL_FRACTION * cell.limits.accel_mm_s2
    n = CycleConfig.of_cell(cell, sample_hz).profile_samples
    path_cap = PathSpeedCap.of_path(
        piece_xy_mm,
        limit,
        1.0 / sample_hz,
        cell.limits.speed_mm_s,
        brake_mm_s2=CORNER_BRAKE_FRACTION * cell.limits.accel_mm_s2,
    )
    cap = None
    for _ in range(CORNER_ITERATIONS):
        schedule = cell_schedule(
            curves, cell, width_mm, float(arc[-1]), sample_hz, speed_cap_mm_s=cap, path_cap=path_cap
        )
        pos = point_at(piece_xy_mm, arc, schedule.s_mm)
        accel = sampled_acceleration_mm_s2(schedule.t_s, pos)
        over = accel > cell.limits.accel_mm_s2 * (1.0 + 1e-6)
        if not over.any():
            return schedule, pos
        factor = np.ones(schedule.t_s.size)
        # The turn is read over three samples, and re-timing moves it by a sample or two.
        for shift in range(-CORNER_SPREAD_SAMPLES, CORNER_SPREAD_SAMPLES + 1):
            factor = np.minimum(factor, np.roll(np.where(over, limit / np.maximum(accel, 1e-9), 1.0), shift))
        lowered = np.full(n, np.inf)
        m = min(n, factor.size)
        lowered[:m] = np.where(factor[:m] < 1.0, schedule.speed_mm_s[:m] * factor[:m], np.inf)
        cap = lowered if cap is None else np.minimum(cap, lowered)
    # Not settled (sharp reversals a few mm apart): the whole cycle at its slowest corner's
    # speed — the widths then come out wider, and the warnings say so.
    slowest = float(np.min(path_cap.v_mm_s))
    schedule = cell_schedule(
        curves, cell, width_mm, float(arc[-1]), sample_hz, speed_cap_mm_s=np.full(n, slowest), path_cap=path_cap
    )
    pos = point_at(piece_xy_mm, arc, schedule.s_mm)
    if sampled_acceleration_mm_s2(schedule.t_s, pos).max() > cell.limits.accel_mm_s2 * (1.0 + 1e-6):
        raise PlanError(
            f"a stroke cannot keep the cell's {cell.limits.accel_mm_s2:g} mm/s² acceleration limit at "
            f"its corners; smooth the drawing's sharp corners or raise [limits] accel_mm_s2"
        )
    return schedule, pos


# ---------------------------------------------------------------------------------------
# One drawing stroke


@dataclasses.dataclass
class _SauceState:
    """One sauce's bottle as the plan proceeds (fill tracking).

    Attributes:
      sauce: its name, for messages.
      curves: the curves for the fill now (re-predicted after each cycle by ``flow_for_fill``).
      flow_for_fill: the flow re-prediction for a fill, or None.
      path_mm: the path the plan draws with this sauce in all, mm.
      start_fill_ml: the fill before the first cycle, ml, None when untracked.
      fill_ml: the fill now, ml, None when untracked.
      drawn_mm: the path of the cycles planned so far, mm.
    """

    sauce: str
    curves: SauceCurves
    flow_for_fill: FlowForFill | None
    path_mm: float = 0.0
    start_fill_ml: float | None = dataclasses.field(init=False)
    fill_ml: float | None = dataclasses.field(init=False)
    drawn_mm: float = dataclasses.field(init=False, default=0.0)

    def __post_init__(self) -> None:
        self.start_fill_ml = self.fill_ml = self.curves.fill_ml

    def after(self, dispensed_ml: float, length_mm: float, where: str) -> None:
        """Account for one cycle that squeezes ``dispensed_ml``, ml, over ``length_mm`` of path,
        mm; ``where`` names the cycle. Raises PlanError when the bottle cannot give it."""
        start, fill = self.start_fill_ml, self.fill_ml
        self.drawn_mm += length_mm
        if start is None or fill is None:
            return
        left = fill - dispensed_ml
        if left <= 0:
            raise self._runs_out(start, fill, dispensed_ml, length_mm, where)
        self.fill_ml = left
        if self.flow_for_fill is not None:
            flow = np.asarray(self.flow_for_fill(left), float)
            if flow.shape != self.curves.flow_t_s.shape or not np.all(np.isfinite(flow)):
                raise PlanError(
                    f"flow_for_fill({left:.1f}) for {self.sauce} must give {self.curves.flow_t_s.size} "
                    f"finite flow values on the curve's knot times"
                )
            self.curves = self.curves.with_flow(flow, left)

    def _runs_out(
        self, start_ml: float, fill_ml: float, dispensed_ml: float, length_mm: float, where: str
    ) -> PlanError:
        """The bottle that held ``start_ml`` has ``fill_ml`` left, ml, at the cycle ``where``, which
        would squeeze ``dispensed_ml``, ml, over ``length_mm``, mm (already counted in
        ``drawn_mm``): the error says what the whole drawing needs, estimated at the volume
        per path squeezed so far (start blobs and braking included), and how much is left to draw."""
        need_ml = (start_ml - fill_ml + dispensed_ml) / max(self.drawn_mm, LENGTH_EPS_MM) * self.path_mm
        need = f"{need_ml:.0f}" if need_ml >= 10 else f"{need_ml:.2f}"
        ahead_mm = self.path_mm - self.drawn_mm + length_mm
        return PlanError(
            f"the drawing needs about {need} ml of {self.sauce} but the bottle holds {start_ml:g} ml: "
            f"{fill_ml:.2f} ml are left at {where}, with {ahead_mm:.0f} of the {self.path_mm:.0f} mm to draw "
            f"in {self.sauce} still ahead; draw less or refill the bottle"
        )


def _check_inside(stroke: PlannedStroke, cell: CellConfig, index: int) -> None:
    inside_plate = cell.plate.contains(stroke.x_mm, stroke.y_mm)
    inside_box = cell.limits.inside(stroke.x_mm, stroke.y_mm, stroke.z_mm)
    bad = ~(inside_plate & inside_box)
    if bad.any():
        i = int(np.argmax(bad))
        where = "the plate's drawable area" if not inside_plate[i] else "the cell's workspace box"
        raise PlanError(
            f"drawing stroke {index} leaves {where} at ({stroke.x_mm[i]:.1f}, {stroke.y_mm[i]:.1f}) mm; "
            f"place the drawing inside the plate (smaller --scale or another --offset-mm)"
        )


def _max_cycles(length_mm: float) -> int:
    """The most squeeze cycles one drawing stroke of ``length_mm`` may take: ten times what
    cycles of :data:`MIN_CYCLE_MM` need (a cycle reaches at least that far, and corners cut
    few of them short), so that a stroke the planner cannot advance along is refused."""
    return 10 * math.ceil(length_mm / MIN_CYCLE_MM) + 10


def _plan_path(
    xy_mm: np.ndarray,
    width_mm: float,
    state: _SauceState,
    cell: CellConfig,
    source: int,
    sample_hz: float,
    max_cycles: float = math.inf,
) -> tuple[list[PlannedStroke], bool]:
    """The squeeze cycles of drawing stroke ``source`` (a polyline [P, 2] in plate mm) at target
    width ``width_mm``, mm, with the sauce of ``state`` (whose fill they lower): all of them, or
    the first ``max_cycles`` (each planned as it is in the whole stroke's plan); and whether
    they draw the whole stroke."""
    xy = dedupe_vertices(xy_mm)
    if xy.shape[0] < 2:
        raise PlanError(f"drawing stroke {source} has no length; remove it from the drawing")
    s_vertex = arc_length_mm(xy)
    total = float(s_vertex[-1])
    out: list[PlannedStroke] = []
    s0 = 0.0
    while s0 < total - LENGTH_EPS_MM and len(out) < max_cycles:
        curves = state.curves
        reach = cell_schedule(curves, cell, width_mm, math.inf, sample_hz).length_mm
        fill_note = "" if state.fill_ml is None else f" at a fill of {state.fill_ml:.0f} ml"
        if reach < MIN_CYCLE_MM:
            raise PlanError(
                f"the predicted flow of {state.sauce}{fill_note} covers only {reach:.1f} mm per squeeze at "
                f"{width_mm:g} mm: nothing useful can be drawn; refill the bottle, choose a wider "
                f"width or a thinner sauce"
            )
        s1 = total if reach >= total - s0 - LENGTH_EPS_MM else choose_break_mm(xy, s_vertex, s0, reach)
        schedule, pos = corner_limited_schedule(curves, cell, width_mm, sub_path(xy, s_vertex, s0, s1), sample_hz)
        s1 = s0 + schedule.length_mm  # corners may slow a cycle short of its break
        if not schedule.length_mm > LENGTH_EPS_MM or len(out) > _max_cycles(total):
            # A cycle that gets nowhere would be planned again from the same point for ever.
            raise PlanError(
                f"drawing stroke {source}: a squeeze cycle cannot get past {s0:.1f} of its {total:.1f} mm "
                f"(a turn too sharp for the cell's acceleration limit?); smooth or simplify the drawing there"
            )
        widths = predicted_widths_mm(schedule, curves, width_mm)
        notes = width_warnings(schedule, curves, cell, width_mm, widths)
        if reach < LOW_FLOW_CYCLE_MM:
            notes.append(
                f"flow too low: one squeeze covers only {reach:.0f} mm at {width_mm:g} mm{fill_note}, "
                f"so this stroke needs many release and re-grip cycles"
            )
        # The width band over the time this cycle's nozzle moves: a short stroke is drawn in
        # the squeeze's first seconds, where the flow's band may be relatively wider.
        band = width_band_mm(curves, width_mm, during_s=(schedule.t_start_s, schedule.t_stop_s))
        band_note = width_band_warning(state.sauce, width_mm, band, curves.band_level)
        if band_note is not None:
            notes.append(band_note)
        stroke = PlannedStroke(
            sauce=state.sauce,
            target_width_mm=float(width_mm),
            t_s=schedule.t_s,
            x_mm=pos[:, 0],
            y_mm=pos[:, 1],
            z_mm=np.full(schedule.t_s.size, cell.nozzle_height_mm),
            speed_mm_s=schedule.speed_mm_s,
            gripper_mm=schedule.gripper_mm,
            predicted_width_mm=widths,
            warnings=tuple(notes),
            source_stroke=source,
            part=len(out),
            fill_before_ml=state.fill_ml,
            dispensed_ml=schedule.dispensed_ml,
            t_start_s=schedule.t_start_s,
            t_stop_s=schedule.t_stop_s,
            flow_ml_s=schedule.flow_ml_s,
            predicted_width_band_mm=band,
        )
        _check_inside(stroke, cell, source)
        out.append(stroke)
        state.after(schedule.dispensed_ml, schedule.length_mm, f"cycle {stroke.part} of drawing stroke {source}")
        s0 = s1
    return out, not s0 < total - LENGTH_EPS_MM


# ---------------------------------------------------------------------------------------
# The plan


def travel_between(a: PlannedStroke, b: PlannedStroke, after: int, cell: CellConfig) -> Travel:
    """Lift at the end of ``a`` to the travel height, move above the start of ``b``, lower."""
    x = np.array([a.x_mm[-1], a.x_mm[-1], b.x_mm[0], b.x_mm[0]])
    y = np.array([a.y_mm[-1], a.y_mm[-1], b.y_mm[0], b.y_mm[0]])
    z = np.array([a.z_mm[-1], cell.travel_height_mm, cell.travel_height_mm, b.z_mm[0]])
    if not np.all(cell.limits.inside(x, y, z)):
        raise PlanError(
            f"the travel move after stroke {after} leaves the cell's workspace box; "
            f"check travel_height_mm and the workspace limits in the cell config"
        )
    return Travel(after, x, y, z)


def assemble_plan(strokes: Sequence[PlannedStroke], cell: CellConfig, sample_hz: float) -> Plan:
    """The plan of ``strokes`` in order, with a travel move between each two."""
    travel = tuple(travel_between(strokes[i], strokes[i + 1], i, cell) for i in range(len(strokes) - 1))
    return Plan(float(sample_hz), tuple(strokes), travel)


def _check_width(
    width_mm: float, curves: SauceCurves, sauce: str, *, where: str, fix: str, allow_extrapolation: bool
) -> None:
    """Refuse a target width, mm, that cannot be planned for ``sauce``: not a positive finite
    number (``fix`` says how to give one), outside the stacking curve unless extrapolation is
    allowed, or so narrow that the curve's linear extension gives no volume per length.
    ``where`` prefixes the message (e.g. "drawing stroke 3: ")."""
    if not (math.isfinite(width_mm) and width_mm > 0):
        raise PlanError(f"{where}stroke width must be > 0 mm, got {width_mm:g}; {fix}")
    lo, hi = float(curves.widths_mm[0]), float(curves.widths_mm[-1])
    if not curves.in_range(width_mm) and not allow_extrapolation:
        raise PlanError(
            f"{where}width {width_mm:g} mm is outside the model's range {lo:g}–{hi:g} mm for {sauce}; "
            f"pass --allow-extrapolation or choose a width inside it"
        )
    if not curves.vpl_for_width(width_mm) > 0:
        zero_mm = float(width_at(0.0, curves.widths_mm, curves.stacking_ml_cm, extrapolate=True))
        raise PlanError(
            f"{where}width {width_mm:g} mm is too narrow for {sauce}: the model's stacking curve, extended "
            f"below {lo:g} mm, lays no sauce under {zero_mm:.1f} mm; choose a width inside {lo:g}–{hi:g} mm"
        )


def plan_line(
    curves: SauceCurves,
    cell: CellConfig,
    *,
    length_mm: float,
    width_mm: float,
    sauce: str,
    flow_for_fill: FlowForFill | None = None,
    start_xy_mm: tuple[float, float] | None = None,
    angle_deg: float = 0.0,
    allow_extrapolation: bool = False,
    sample_hz: float = DEFAULT_SAMPLE_HZ,
) -> Plan:
    """Plan one straight stroke of ``length_mm`` at ``width_mm`` (split into cycles if long).

    Args:
      curves: the sauce's predicted curves.
      cell: the cell (profile, limits, plate, heights, gripper).
      length_mm: line length, mm, > 0. width_mm: target width, mm, > 0.
      sauce: the name written into the plan.
      flow_for_fill: re-predicts the flow for the fill left after each cycle (fill tracking).
      start_xy_mm: the line's start in the plate frame, mm; None centres it on the plate.
      angle_deg: the line's direction from the plate's x axis, degrees.
      allow_extrapolation: plan widths outside the stacking curve (with a warning).
      sample_hz: the plan clock, Hz.
    Raises:
      PlanError: bad lengths or widths, a line off the plate, flow that cannot draw.
    """
    if not (math.isfinite(length_mm) and length_mm > 0):
        raise PlanError(f"line length must be a positive number of mm, got {length_mm}")
    _check_width(width_mm, curves, sauce, where="", fix=_WIDTH_FIX, allow_extrapolation=allow_extrapolation)
    if flow_for_fill is not None and curves.fill_ml is None:
        raise PlanError("fill tracking needs the fill the flow curve holds for; give SauceCurves.fill_ml")
    direction = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    start = -0.5 * length_mm * direction if start_xy_mm is None else np.asarray(start_xy_mm, float)
    xy = np.stack([start, start + length_mm * direction])
    if not np.all(cell.plate.contains(xy[:, 0], xy[:, 1])):
        hx, hy = cell.plate.drawable_half_extent_mm()
        raise PlanError(
            f"a {length_mm:g} mm line from ({start[0]:.0f}, {start[1]:.0f}) mm does not fit the plate "
            f"(drawable half extent {hx:g} × {hy:g} mm inside the margin); shorten the line"
        )
    state = _SauceState(sauce, curves, flow_for_fill, path_mm=length_mm)
    return assemble_plan(_plan_path(xy, width_mm, state, cell, 0, sample_hz)[0], cell, sample_hz)


def plan_drawing(
    drawing: Drawing,
    curves: Mapping[str, SauceCurves],
    cell: CellConfig,
    *,
    width_mm: float | None = None,
    flow_for_fill: Mapping[str, FlowForFill] | None = None,
    allow_extrapolation: bool = False,
    sample_hz: float = DEFAULT_SAMPLE_HZ,
) -> Plan:
    """Plan every stroke of a drawing already placed on the plate and ordered.

    Args:
      drawing: strokes in plate-frame mm (``ka.drawing.place_on_plate``, ``order_strokes``).
      curves: each sauce's curves; a stroke without a sauce takes the only one given.
      cell: the cell.
      width_mm: one target width for every stroke, mm (else each stroke's own width).
      flow_for_fill: per sauce, the flow re-prediction for a fill (fill tracking).
      allow_extrapolation: plan widths outside the stacking curve (with a warning).
      sample_hz: the plan clock, Hz.
    Raises:
      PlanError: a stroke with an unknown sauce or no width, a width out of range, a
        stroke off the plate, a sauce that runs out or cannot flow.
    """
    strokes, _ = _plan_strokes(drawing, curves, cell, width_mm, flow_for_fill, allow_extrapolation, sample_hz, math.inf)
    return assemble_plan(strokes, cell, sample_hz)


def plan_drawing_ahead(
    drawing: Drawing,
    curves: Mapping[str, SauceCurves],
    cell: CellConfig,
    *,
    max_cycles: int,
    width_mm: float | None = None,
    flow_for_fill: Mapping[str, FlowForFill] | None = None,
    allow_extrapolation: bool = False,
    sample_hz: float = DEFAULT_SAMPLE_HZ,
) -> tuple[list[PlannedStroke], bool]:
    """The first ``max_cycles`` (>= 1) squeeze cycles of :func:`plan_drawing`'s plan of the
    same arguments, each exactly as planned there (the planner lays cycles one after the
    other, each from the fill and the point the one before left), at a cost in proportion to
    them, not to the drawing: what ``run.adaptation`` re-plans between two cycles; and
    whether they draw the whole drawing (fewer cycles when it needs fewer). Raises PlanError
    as :func:`plan_drawing` does for those cycles (and for any stroke of the drawing that
    cannot be planned at all)."""
    if max_cycles < 1:
        raise ValueError(f"max_cycles must be >= 1, got {max_cycles}")
    return _plan_strokes(drawing, curves, cell, width_mm, flow_for_fill, allow_extrapolation, sample_hz, max_cycles)


def _plan_strokes(
    drawing: Drawing,
    curves: Mapping[str, SauceCurves],
    cell: CellConfig,
    width_mm: float | None,
    flow_for_fill: Mapping[str, FlowForFill] | None,
    allow_extrapolation: bool,
    sample_hz: float,
    max_cycles: float,
) -> tuple[list[PlannedStroke], bool]:
    """The squeeze cycles of :func:`plan_drawing`, at most ``max_cycles`` of them, and
    whether they draw the whole drawing."""
    if not curves:
        raise PlanError("no sauce curves given; predict the curves of at least one sauce")
    if width_mm is not None and not (math.isfinite(width_mm) and width_mm > 0):
        raise PlanError(f"stroke width must be > 0 mm, got {width_mm:g}; {_WIDTH_FIX}")
    if not drawing.strokes:
        raise PlanError("the drawing has no strokes; give a drawing with at least one path")
    flow_for_fill = flow_for_fill or {}
    states: dict[str, _SauceState] = {}
    jobs = []
    for i, stroke in enumerate(drawing.strokes):
        sauce = stroke.sauce
        if sauce is None:
            if len(curves) != 1:
                raise PlanError(
                    f"drawing stroke {i} has no sauce and {len(curves)} sauces are given; map its "
                    f"colour to a sauce (--sauces 'COLOUR=SAUCE,…') or give a default sauce"
                )
            sauce = next(iter(curves))
        if sauce not in curves:
            raise PlanError(
                f"drawing stroke {i} uses sauce {sauce!r} but there are curves only for "
                f"{', '.join(sorted(curves))}; explore that sauce or change the colour map"
            )
        width = width_mm if width_mm is not None else stroke.width_mm
        if width is None:
            raise PlanError(f"drawing stroke {i} has no width; pass --width-mm or give the drawing stroke widths")
        _check_width(
            width,
            curves[sauce],
            sauce,
            where=f"drawing stroke {i}: ",
            fix="give the stroke a positive stroke-width or pass --width-mm",
            allow_extrapolation=allow_extrapolation,
        )
        if sauce not in states:
            fff = flow_for_fill.get(sauce)
            if fff is not None and curves[sauce].fill_ml is None:
                raise PlanError(
                    f"fill tracking for {sauce} needs the fill its flow curve holds for; give SauceCurves.fill_ml"
                )
            states[sauce] = _SauceState(sauce, curves[sauce], fff)
        xy = np.asarray(stroke.xy_mm, float)
        if not np.all(cell.plate.contains(xy[:, 0], xy[:, 1])):
            raise PlanError(
                f"drawing stroke {i} does not fit the plate's drawable area; place the drawing "
                f"on the plate (a smaller --scale or another --offset-mm)"
            )
        states[sauce].path_mm += float(arc_length_mm(xy)[-1])
        jobs.append((xy, sauce, float(width), i))
    planned: list[PlannedStroke] = []
    for xy, sauce, width, i in jobs:
        if len(planned) >= max_cycles:
            return planned, False
        cycles, finished = _plan_path(xy, width, states[sauce], cell, i, sample_hz, max_cycles - len(planned))
        planned.extend(cycles)
        if not finished:
            return planned, False
    return planned, True


def plan_drawing_file(
    path: str | os.PathLike[str],
    curves: Mapping[str, SauceCurves],
    cell: CellConfig,
    *,
    colour_to_sauce: Mapping[str, str] | None = None,
    default_sauce: str | None = None,
    width_mm: float | None = None,
    scale: float | None = None,
    offset_mm: tuple[float, float] | None = None,
    allow_extrapolation: bool = False,
    flow_for_fill: Mapping[str, FlowForFill] | None = None,
    sample_hz: float = DEFAULT_SAMPLE_HZ,
) -> Plan:
    """Load, place on the plate, order (from the plate centre) and plan a drawing file: the
    whole ``--drawing FILE --plan-only`` pipeline. Raises ``ka.drawing.DrawingError`` for
    the file and placement, :class:`PlanError` for the plan (both ValueErrors)."""
    from ka.drawing import load_drawing, order_strokes, place_on_plate

    drawing = load_drawing(path, colour_to_sauce=colour_to_sauce, default_sauce=default_sauce, width_mm=width_mm)
    placed = order_strokes(place_on_plate(drawing, cell.plate, scale=scale, offset_mm=offset_mm))
    return plan_drawing(
        placed, curves, cell, allow_extrapolation=allow_extrapolation, flow_for_fill=flow_for_fill, sample_hz=sample_hz
    )
