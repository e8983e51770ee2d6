"""From strokes in plate millimetres to a timed, safe plan (``ka.plan/1``).

One squeeze cycle draws one planned stroke. The fixed squeeze profile starts at the
stroke's t = 0; the nozzle waits at the stroke's start until :data:`START_VOLUME_ML` has
flowed (a stroke never starts before the flow), then moves along the path at

    v(t) = 10 · q̂(t) / λ̂(w)        (mm/s, q̂ in ml/s, λ̂ in ml/cm)

clipped to the cell's speed and acceleration limits, so that the volume laid per length is
the stacking curve's λ̂(w) for the target width w; when the path is done the fingers
release to ``cell.gripper.open_mm``. A squeeze covers at most ∫ v dt of path; a longer
stroke is split at natural points (corners first, else where the curvature changes least)
into several cycles, with a travel move (lift, move, lower) between consecutive strokes.
Fill tracking: each cycle's dispensed volume ∫ q̂ dt (squeezing part) lowers the fill, and
the next cycle's flow curve is re-predicted for that fill when a ``flow_for_fill`` is given.

:func:`squeeze_schedule` is the one place of the cycle's timing; ``run.collect``'s stacking
streams use it too. Where the target width cannot be reached (speed or acceleration
clipping, widths outside the stacking curve), each stroke says so with the width that
will result (:func:`ka.curves.width_at` of the laid volume per length) — never silently.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ka.cell import Motion
from ka.cellconfig import CellConfig
from ka.config import SqueezeProfile
from ka.curves import flow_at, volume_per_length_at, width_at
from ka.files import atomic_write

if TYPE_CHECKING:  # ka.drawing imports scikit-image and svgelements; the planner does not need them
    from ka.drawing import Drawing

PLAN_FORMAT = "ka.plan/1"
# Plan clock, Hz: 10 ms steps resolve the 2 s rapid squeeze and keep a 250 mm/s move
# within 2.5 mm per sample; the runner interpolates to its 500 Hz servo loop.
DEFAULT_SAMPLE_HZ = 100.0
# Volume that must have flowed before the nozzle leaves the stroke's start, ml: the value
# run.collect has used for every stacking stream (so the stacking labels and the plans
# share one start rule); 0.05 ml is a 2 mm blob, hidden under a 5 mm stroke.
START_VOLUME_ML = 0.05
# Time the nozzle stays over the stroke's end after the stop, fingers opening, s: the drip
# after a release lands there (as in the stacking streams, whose scale reading is taken
# then).
DRIP_DWELL_S = 0.5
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
# A vertex turning by at least this much is a corner, where a cycle break hides best, deg.
CORNER_MIN_DEG = 30.0
# Arc-length step on which the curvature change is read for cycle breaks, mm, and the
# half window (steps) over which it is read: a break keeps 3 mm from a change of curvature.
CUT_STEP_MM = 1.0
CUT_WINDOW_STEPS = 3
# Curvature changes closer than this to the least are ties, rad per step (0.01 rad/mm:
# a radius change from 100 mm to infinity, invisible in a stroke).
CURVATURE_TIE_RAD = 0.01
# Predicted widths are reported up to this multiple of the stacking curve's widest width:
# where the nozzle nearly stands still (ramps), λ = q/v grows without bound.
PREDICTED_WIDTH_CAP = 2.0
# Bisection steps of the braking ramp's slope: 2^-50 of accel·dt, far below float noise in mm.
_STOP_BISECTION_STEPS = 50
# Corners: the planner aims the cornering acceleration at this fraction of the cell's limit
# (headroom for re-timing), and re-times a cycle at most this often.
CORNER_ACCEL_FRACTION = 0.9
CORNER_BRAKE_FRACTION = 0.6
CORNER_ITERATIONS = 12
CORNER_SPREAD_SAMPLES = 2
CORNER_GRID_MM = 0.1
# Numerical slack on lengths, mm.
_EPS_MM = 1e-6
# Decimals kept in plan JSON: 1 µm, 1 µs, 0.001 mm/s are far below any cell's resolution.
_JSON_DECIMALS = 6


class PlanError(ValueError):
    """Input the planner cannot turn into a safe plan; the message names the problem and the fix."""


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
    """

    flow_t_s: np.ndarray
    flow_ml_s: np.ndarray
    widths_mm: np.ndarray
    stacking_ml_cm: np.ndarray
    fill_ml: float | None = None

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

    @classmethod
    def from_prediction(cls, prediction: Any, fill_ml: float | None = None) -> SauceCurves:
        """Curves from a ``fit.model.Prediction`` (flow_t_s, flow_ml_s, widths_mm, stacking_ml_cm);
        ``fill_ml`` defaults to the prediction's ``properties["fill_ml"]`` when it has one."""
        if fill_ml is None:
            fill_ml = (getattr(prediction, "properties", None) or {}).get("fill_ml")
        return cls(
            prediction.flow_t_s,
            prediction.flow_ml_s,
            prediction.widths_mm,
            prediction.stacking_ml_cm,
            None if fill_ml is None else float(fill_ml),
        )

    def with_flow(self, flow_ml_s: np.ndarray, fill_ml: float | None) -> SauceCurves:
        """The same stacking curve with another flow curve (on the same knot times)."""
        return dataclasses.replace(self, flow_ml_s=np.asarray(flow_ml_s, float), fill_ml=fill_ml)

    def vpl_for_width(self, width_mm: float) -> float:
        """Volume per length for ``width_mm``, ml/cm (linear extension outside the curve)."""
        return float(volume_per_length_at(width_mm, self.widths_mm, self.stacking_ml_cm, extrapolate=True))

    def in_range(self, width_mm: float) -> bool:
        return bool(self.widths_mm[0] - 1e-9 <= width_mm <= self.widths_mm[-1] + 1e-9)


FlowForFill = Callable[[float], np.ndarray]  # fill_ml -> flow_ml_s on the same flow_t_s


# ---------------------------------------------------------------------------------------
# One squeeze cycle


@dataclasses.dataclass(frozen=True, eq=False)
class CycleSchedule:
    """The timing of one squeeze cycle along a path of a given length.

    Attributes:
      t_s: the plan clock, s, from 0 (squeeze start) to the end of the drip dwell. Shape [P].
      s_mm: arc length travelled along the path, mm, 0 .. length. Shape [P].
      speed_mm_s: path speed, mm/s (|Δspeed| <= accel·dt; ds = trapezoid of speeds). [P].
      gripper_mm: commanded finger separation, mm: the profile, then the release. [P].
      flow_ml_s: predicted flow, ml/s (held at its last knot after the profile). [P].
      wanted_speed_mm_s: the unclipped 10·q/λ once the flow has started, mm/s. [P].
      t_start_s: when the nozzle leaves the start, s. t_stop_s: when it stops and the
        fingers start to open, s.
      complete: whether the whole length was covered in this cycle.
      dispensed_ml: ∫ q̂ dt from 0 to t_stop_s, ml.
    """

    t_s: np.ndarray
    s_mm: np.ndarray
    speed_mm_s: np.ndarray
    gripper_mm: np.ndarray
    flow_ml_s: np.ndarray
    wanted_speed_mm_s: np.ndarray
    t_start_s: float
    t_stop_s: float
    complete: bool
    dispensed_ml: float

    @property
    def length_mm(self) -> float:
        return float(self.s_mm[-1])


def _trapezoid_cumulative(y: np.ndarray, dt: float) -> np.ndarray:
    """∫ y dt at each sample (trapezoid rule, 0 at the first). Shape as ``y``."""
    out = np.zeros_like(y)
    out[1:] = np.cumsum(0.5 * (y[1:] + y[:-1]) * dt)
    return out


def _accel_limited(speed_cap: np.ndarray, t_s: np.ndarray, accel: float) -> np.ndarray:
    """The fastest speed profile below ``speed_cap`` whose sample-to-sample change is at most
    ``accel``·dt both ways: a forward and a backward pass, each a running minimum
    (v[i] = min_j cap[j] + a|t_i - t_j|, vectorised). Shapes [P]."""
    forward = accel * t_s + np.minimum.accumulate(speed_cap - accel * t_s)
    return -accel * t_s + np.minimum.accumulate((forward + accel * t_s)[::-1])[::-1]


def _stop_at(speed: np.ndarray, s_mm: np.ndarray, length_mm: float, accel: float, dt: float) -> tuple[np.ndarray, int]:
    """Brake so that the path ends exactly at ``length_mm``, at rest on a sample.

    The stop sample k is the earliest at which a ramp down to 0 at ``accel`` (capping the
    speeds before k) still reaches ``length_mm``; the ramp's slope is then lowered (by
    bisection) until the trapezoid of the speeds lands on ``length_mm`` exactly, which
    keeps every sample-to-sample change within ``accel``·dt. Returns (speed [P], k).
    """
    n = speed.size
    steps = np.arange(n, dtype=float)

    def reached(k: int, slope: float) -> tuple[float, np.ndarray]:
        capped = np.minimum(speed[: k + 1], slope * (k - steps[: k + 1]))
        return float(np.sum(0.5 * (capped[1:] + capped[:-1]) * dt)), capped

    k = int(np.searchsorted(s_mm, length_mm - _EPS_MM))
    while k < n - 1 and reached(k, accel * dt)[0] < length_mm - _EPS_MM:
        k += 1
    lo, hi = 0.0, accel * dt
    for _ in range(_STOP_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if reached(k, mid)[0] < length_mm:
            lo = mid
        else:
            hi = mid
    out = np.zeros_like(speed)
    out[: k + 1] = reached(k, hi)[1]
    return out, k


def squeeze_schedule(
    flow_t_s: np.ndarray,
    flow_ml_s: np.ndarray,
    vpl_ml_cm: float,
    length_mm: float,
    profile: SqueezeProfile,
    *,
    speed_max_mm_s: float,
    accel_max_mm_s2: float,
    open_mm: float,
    release_speed_mm_s: float,
    sample_hz: float = DEFAULT_SAMPLE_HZ,
    start_volume_ml: float = START_VOLUME_ML,
    dwell_s: float = DRIP_DWELL_S,
    speed_cap_mm_s: np.ndarray | None = None,
    path_cap: PathSpeedCap | None = None,
) -> CycleSchedule:
    """Time one squeeze cycle along a path of ``length_mm`` (``math.inf``: as far as it goes).

    Wait until ``start_volume_ml`` has flowed, then v = min(10·q/λ, speed max), limited to
    ``accel_max_mm_s2`` both ways and brought to rest at the path's end or at the end of
    the profile, whichever comes first; then release the fingers at ``release_speed_mm_s``
    to ``open_mm`` and dwell ``dwell_s`` (or until the fingers are open) for the drip.

    Args:
      flow_t_s, flow_ml_s: predicted flow curve knots, s and ml/s. Shape [T] each
        (joined with PCHIP, :func:`ka.curves.flow_at`; negative values count as 0).
      vpl_ml_cm: wanted volume per length, ml/cm, > 0.
      length_mm: path length, mm, > 0, or inf for the cycle's coverage.
      profile: the fixed squeeze profile (starts at t = 0).
      sample_hz: the plan clock, Hz.
      speed_cap_mm_s: a further speed cap per sample of the profile's clock, mm/s, shape
        [floor(duration·hz) + 1], or None.
      path_cap: a speed cap along the path (corners, :class:`PathSpeedCap`), or None.
    Returns:
      the :class:`CycleSchedule`.
    """
    if not vpl_ml_cm > 0:
        raise PlanError(f"volume per length must be positive, got {vpl_ml_cm} ml/cm")
    dt = 1.0 / sample_hz
    duration = profile.duration_s
    n = int(math.floor(duration * sample_hz + 1e-9)) + 1
    t = np.arange(n) * dt
    q = np.maximum(flow_at(t, flow_t_s, flow_ml_s, extrapolate=True), 0.0)
    volume = _trapezoid_cumulative(q, dt)
    # Move only once the threshold is met at the previous sample: the first metre of
    # motion starts after START_VOLUME_ML has left the nozzle, not during.
    started = np.zeros(n, bool)
    started[1:] = volume[:-1] >= start_volume_ml
    wanted = np.where(started, 10.0 * q / vpl_ml_cm, 0.0)  # ml/s / ml/cm = cm/s -> mm/s
    cap = np.minimum(wanted, speed_max_mm_s)
    if speed_cap_mm_s is not None:
        cap = np.minimum(cap, speed_cap_mm_s)
    cap[-1] = 0.0  # at rest when the squeeze ends
    speed = _accel_limited(cap, t, accel_max_mm_s2)
    if path_cap is not None:
        # The corner caps follow the position; braking for them again in time keeps every
        # sample-to-sample change within the limit (the forward pass alone can overshoot).
        speed = _accel_limited(path_cap.follow(speed, dt, accel_max_mm_s2), t, accel_max_mm_s2)
    s = _trapezoid_cumulative(speed, dt)
    complete = bool(s[-1] >= length_mm - _EPS_MM)
    if complete:
        speed, k = _stop_at(speed, s, length_mm, accel_max_mm_s2, dt)
        s = np.minimum(_trapezoid_cumulative(speed, dt), length_mm)
        s[k:] = length_mm
    else:
        k = n - 1
    moving = speed > 0
    t_start = float(t[np.argmax(moving) - 1]) if moving.any() else float(t[-1])
    t_stop = float(t[k])
    g_stop = float(profile.gripper_at(t_stop))
    release_s = max(open_mm - g_stop, 0.0) / release_speed_mm_s
    n_total = int(math.ceil((t_stop + max(dwell_s, release_s)) * sample_hz - 1e-9)) + 1
    t_all = np.arange(n_total) * dt
    pad = n_total - n
    if pad > 0:
        speed = np.concatenate([speed, np.zeros(pad)])
        s = np.concatenate([s, np.full(pad, s[-1])])
        wanted = np.concatenate([wanted, np.zeros(pad)])
        q = np.concatenate([q, np.maximum(flow_at(t_all[n:], flow_t_s, flow_ml_s, extrapolate=True), 0.0)])
    else:
        speed, s, wanted, q = speed[:n_total], s[:n_total], wanted[:n_total], q[:n_total]
    # After the stop the nozzle stands still: the part of the path left for the next cycle.
    speed[t_all > t_stop + 1e-9] = 0.0
    wanted[t_all > t_stop + 1e-9] = 0.0
    gripper = np.where(
        t_all <= t_stop, profile.gripper_at(t_all), np.minimum(g_stop + release_speed_mm_s * (t_all - t_stop), open_mm)
    )
    gripper[-1] = open_mm
    return CycleSchedule(
        t_s=t_all,
        s_mm=s,
        speed_mm_s=speed,
        gripper_mm=gripper,
        flow_ml_s=q,
        wanted_speed_mm_s=wanted,
        t_start_s=t_start,
        t_stop_s=t_stop,
        complete=complete,
        dispensed_ml=float(volume[min(k, n - 1)]),
    )


def cell_schedule(
    curves: SauceCurves,
    cell: CellConfig,
    width_mm: float,
    length_mm: float,
    sample_hz: float = DEFAULT_SAMPLE_HZ,
    speed_cap_mm_s: np.ndarray | None = None,
    path_cap: PathSpeedCap | None = None,
) -> CycleSchedule:
    """:func:`squeeze_schedule` with a cell's profile, limits and gripper and a target width."""
    if curves.flow_t_s[-1] < cell.squeeze_profile.duration_s - 1e-9:
        raise PlanError(
            f"the flow curve covers 0–{curves.flow_t_s[-1]:g} s but the squeeze lasts "
            f"{cell.squeeze_profile.duration_s:g} s; predict the flow over the whole profile"
        )
    return squeeze_schedule(
        curves.flow_t_s,
        curves.flow_ml_s,
        curves.vpl_for_width(width_mm),
        length_mm,
        cell.squeeze_profile,
        speed_max_mm_s=cell.limits.speed_mm_s,
        accel_max_mm_s2=cell.limits.accel_mm_s2,
        open_mm=cell.gripper.open_mm,
        release_speed_mm_s=cell.gripper.speed_mm_s,
        sample_hz=sample_hz,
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
    if length <= _EPS_MM:
        return np.full(t.shape, cap)
    volume = _trapezoid_cumulative(q, dt)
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


# ---------------------------------------------------------------------------------------
# Plans


def _array(doc: dict, key: str, where: str, size: int | None = None) -> np.ndarray:
    value = doc.get(key)
    if not isinstance(value, list):
        raise PlanError(f"{where}: '{key}' must be a list of numbers")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise PlanError(f"{where}: '{key}' must be a list of numbers") from None
    if arr.ndim != 1 or not np.all(np.isfinite(arr)):
        raise PlanError(f"{where}: '{key}' must be a flat list of finite numbers")
    if size is not None and arr.size != size:
        raise PlanError(f"{where}: '{key}' has {arr.size} values for {size} samples of 't_s'")
    return arr


def _round(arr: np.ndarray) -> list[float]:
    return np.round(np.asarray(arr, float), _JSON_DECIMALS).tolist()


@dataclasses.dataclass(frozen=True, eq=False)
class PlannedStroke:
    """One squeeze cycle: a ``strokes`` entry of ``ka.plan/1``.

    Attributes:
      sauce: liquid or trial id. target_width_mm: the wanted width, mm.
      t_s: time from the squeeze start, s, on the plan clock. Shape [P].
      x_mm, y_mm: nozzle position in the plate frame, mm. z_mm: nozzle height, mm. [P].
      speed_mm_s: nozzle path speed, mm/s. gripper_mm: commanded finger separation, mm. [P].
      predicted_width_mm: width laid at each sample, mm (NaN where unknown, e.g. read from
        a plan without it). [P].
      warnings: notes on widths that will not be reached, and why.
      source_stroke: index of the drawing stroke it draws (part of).
      part: 0, 1, … the cycles one drawing stroke was split into.
      fill_before_ml: the (predicted) fill at the cycle's start, ml, None when untracked.
      dispensed_ml: predicted volume squeezed out until the stop, ml, None when unknown.
      t_start_s, t_stop_s: when the nozzle leaves the start and stops, s (None when unknown).
      flow_ml_s: the predicted flow the schedule follows, ml/s, [P] (None when unknown).
    """

    sauce: str
    target_width_mm: float
    t_s: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray
    speed_mm_s: np.ndarray
    gripper_mm: np.ndarray
    predicted_width_mm: np.ndarray
    warnings: tuple[str, ...] = ()
    source_stroke: int = 0
    part: int = 0
    fill_before_ml: float | None = None
    dispensed_ml: float | None = None
    t_start_s: float | None = None
    t_stop_s: float | None = None
    flow_ml_s: np.ndarray | None = None

    def motion(self) -> Motion:
        """What ``Cell.squeeze`` executes: path and finger separation on the plan clock."""
        return Motion(self.t_s, self.x_mm, self.y_mm, self.z_mm, gripper_mm=self.gripper_mm)

    @property
    def length_mm(self) -> float:
        """Path length drawn, mm."""
        return float(np.sum(np.hypot(np.diff(self.x_mm), np.diff(self.y_mm))))

    def to_json(self) -> dict:
        doc: dict[str, Any] = {"sauce": self.sauce, "target_width_mm": float(self.target_width_mm)}
        for key in ("t_s", "x_mm", "y_mm", "speed_mm_s", "gripper_mm", "z_mm"):
            doc[key] = _round(getattr(self, key))
        if np.all(np.isfinite(self.predicted_width_mm)):
            doc["predicted_width_mm"] = _round(self.predicted_width_mm)
        if self.flow_ml_s is not None:
            doc["flow_ml_s"] = _round(self.flow_ml_s)
        doc["warnings"] = list(self.warnings)
        doc["source_stroke"] = int(self.source_stroke)
        doc["part"] = int(self.part)
        for key in ("fill_before_ml", "dispensed_ml", "t_start_s", "t_stop_s"):
            value = getattr(self, key)
            if value is not None:
                doc[key] = round(float(value), _JSON_DECIMALS)
        return doc

    @classmethod
    def from_json(cls, doc: Any, where: str, sample_hz: float, index: int) -> PlannedStroke:
        if not isinstance(doc, dict):
            raise PlanError(f"{where}: a stroke must be a JSON object")
        sauce = doc.get("sauce")
        if not isinstance(sauce, str) or not sauce:
            raise PlanError(f"{where}: 'sauce' must be a non-empty string")
        width = doc.get("target_width_mm")
        if isinstance(width, bool) or not isinstance(width, (int, float)) or not width > 0:
            raise PlanError(f"{where}: 'target_width_mm' must be a positive number")
        t = _array(doc, "t_s", where)
        if t.size < 2 or np.any(np.diff(t) <= 0) or t[0] < 0:
            raise PlanError(f"{where}: 't_s' must have >= 2 samples, start at >= 0 and increase strictly")
        if np.max(np.abs(np.diff(t) - 1.0 / sample_hz)) > 1e-4 / sample_hz + 1e-6:
            raise PlanError(f"{where}: 't_s' is not on the plan clock of {sample_hz:g} Hz")
        arrays = {k: _array(doc, k, where, t.size) for k in ("x_mm", "y_mm", "speed_mm_s", "gripper_mm")}
        # z_mm is optional in ka.plan/1: a plan without it reads with unknown (NaN) heights,
        # which previews fine and which run.safety refuses to execute.
        arrays["z_mm"] = _array(doc, "z_mm", where, t.size) if "z_mm" in doc else np.full(t.size, np.nan)
        arrays["predicted_width_mm"] = (
            _array(doc, "predicted_width_mm", where, t.size) if "predicted_width_mm" in doc else np.full(t.size, np.nan)
        )
        arrays["flow_ml_s"] = _array(doc, "flow_ml_s", where, t.size) if "flow_ml_s" in doc else None
        warnings = doc.get("warnings", [])
        if not isinstance(warnings, list) or not all(isinstance(w, str) for w in warnings):
            raise PlanError(f"{where}: 'warnings' must be a list of strings")
        extra = {}
        for key in ("fill_before_ml", "dispensed_ml", "t_start_s", "t_stop_s"):
            value = doc.get(key)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
                raise PlanError(f"{where}: '{key}' must be a number")
            extra[key] = None if value is None else float(value)
        source, part = doc.get("source_stroke", index), doc.get("part", 0)
        if any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in (source, part)):
            raise PlanError(f"{where}: 'source_stroke' and 'part' must be non-negative integers")
        return cls(
            sauce=sauce,
            target_width_mm=float(width),
            t_s=t,
            warnings=tuple(warnings),
            source_stroke=source,
            part=part,
            **arrays,
            **extra,
        )


@dataclasses.dataclass(frozen=True, eq=False)
class Travel:
    """A non-dispensing move after stroke ``after_stroke``: waypoints, plate frame, mm. [P] each."""

    after_stroke: int
    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray

    def to_json(self) -> dict:
        return {
            "after_stroke": int(self.after_stroke),
            "x_mm": _round(self.x_mm),
            "y_mm": _round(self.y_mm),
            "z_mm": _round(self.z_mm),
        }

    @classmethod
    def from_json(cls, doc: Any, where: str, n_strokes: int) -> Travel:
        if not isinstance(doc, dict):
            raise PlanError(f"{where}: a travel move must be a JSON object")
        after = doc.get("after_stroke")
        if isinstance(after, bool) or not isinstance(after, int) or not 0 <= after < n_strokes:
            raise PlanError(f"{where}: 'after_stroke' must be a stroke index 0..{n_strokes - 1}")
        x = _array(doc, "x_mm", where)
        if x.size < 1:
            raise PlanError(f"{where}: 'x_mm' must not be empty")
        return cls(after, x, _array(doc, "y_mm", where, x.size), _array(doc, "z_mm", where, x.size))


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """Everything the cell does for one drawing (``ka.plan/1``)."""

    sample_hz: float
    strokes: tuple[PlannedStroke, ...]
    travel: tuple[Travel, ...] = ()

    @property
    def warnings(self) -> list[str]:
        """Every stroke's warnings, each prefixed with where it applies."""
        return [
            f"stroke {i} (drawing stroke {s.source_stroke}, cycle {s.part}): {w}"
            for i, s in enumerate(self.strokes)
            for w in s.warnings
        ]

    @property
    def duration_s(self) -> float:
        """Total squeeze time of all cycles, s (travel and re-grips not included)."""
        return float(sum(s.t_s[-1] for s in self.strokes))

    def to_json(self) -> dict:
        """The ``ka.plan/1`` document (DATA_FORMAT.md §3) with the optional keys filled."""
        return {
            "format": PLAN_FORMAT,
            "sample_hz": float(self.sample_hz),
            "strokes": [s.to_json() for s in self.strokes],
            "travel": [m.to_json() for m in self.travel],
        }

    @classmethod
    def from_json(cls, doc: Any) -> Plan:
        """A validated plan; :class:`PlanError` naming the first problem of a bad document."""
        if not isinstance(doc, dict) or doc.get("format") != PLAN_FORMAT:
            found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
            raise PlanError(f"not a plan: 'format' must be {PLAN_FORMAT!r}, got {found!r}")
        hz = doc.get("sample_hz")
        if isinstance(hz, bool) or not isinstance(hz, (int, float)) or not (math.isfinite(hz) and hz > 0):
            raise PlanError(f"plan: 'sample_hz' must be a positive number, got {hz!r}")
        strokes = doc.get("strokes")
        if not isinstance(strokes, list) or not strokes:
            raise PlanError("plan: 'strokes' must be a non-empty list")
        parsed = tuple(PlannedStroke.from_json(s, f"plan stroke {i}", float(hz), i) for i, s in enumerate(strokes))
        travel = doc.get("travel", [])
        if not isinstance(travel, list):
            raise PlanError("plan: 'travel' must be a list")
        moves = tuple(Travel.from_json(m, f"plan travel {i}", len(parsed)) for i, m in enumerate(travel))
        return cls(float(hz), parsed, moves)


def write_plan(plan: Plan, path: str | os.PathLike[str], *, overwrite: bool = False) -> None:
    """Write ``plan`` as ``ka.plan/1`` JSON, atomically; an existing file needs ``overwrite``."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise PlanError(f"{path} exists; pass --overwrite to replace it or choose another --out")
    text = json.dumps(plan.to_json(), allow_nan=False)

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)

    atomic_write(path, write)


def read_plan(path: str | os.PathLike[str]) -> Plan:
    """Read and validate a ``ka.plan/1`` file."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise PlanError(f"{path}: no such plan file; check the path") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PlanError(f"{path}: not a readable JSON plan ({exc})") from None
    return Plan.from_json(doc)


# ---------------------------------------------------------------------------------------
# Paths and cycle breaks


def arc_length_mm(xy_mm: np.ndarray) -> np.ndarray:
    """Cumulative arc length at each vertex of a polyline, mm. [P, 2] -> [P], 0 first."""
    xy = np.asarray(xy_mm, float)
    out = np.zeros(xy.shape[0])
    out[1:] = np.cumsum(np.hypot(*np.diff(xy, axis=0).T))
    return out


def _dedupe(xy_mm: np.ndarray) -> np.ndarray:
    """Drop consecutive repeated vertices (zero-length segments). [P, 2] -> [P', 2]."""
    xy = np.asarray(xy_mm, float)
    keep = np.ones(xy.shape[0], bool)
    keep[1:] = np.hypot(*np.diff(xy, axis=0).T) > 1e-9
    return xy[keep]


def point_at(xy_mm: np.ndarray, s_vertex_mm: np.ndarray, s_mm: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s_mm`` [Q] along a polyline [P, 2] with vertex arc lengths [P]. -> [Q, 2]."""
    return np.stack([np.interp(s_mm, s_vertex_mm, xy_mm[:, 0]), np.interp(s_mm, s_vertex_mm, xy_mm[:, 1])], -1)


def sub_path(xy_mm: np.ndarray, s_vertex_mm: np.ndarray, s0_mm: float, s1_mm: float) -> np.ndarray:
    """The part of a polyline between arc lengths s0 < s1, its vertices kept. -> [Q, 2]."""
    inner = (s_vertex_mm > s0_mm + _EPS_MM) & (s_vertex_mm < s1_mm - _EPS_MM)
    ends = point_at(xy_mm, s_vertex_mm, np.array([s0_mm, s1_mm]))
    return np.concatenate([ends[:1], xy_mm[inner], ends[1:]])


def turning_deg(xy_mm: np.ndarray) -> np.ndarray:
    """Turning angle at each vertex of a polyline, degrees (0 at the ends). [P, 2] -> [P]."""
    d = np.diff(np.asarray(xy_mm, float), axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    turn = np.zeros(len(xy_mm))
    turn[1:-1] = np.degrees(np.abs((np.diff(heading) + np.pi) % (2 * np.pi) - np.pi))
    return turn


def choose_break_mm(xy_mm: np.ndarray, s_vertex_mm: np.ndarray, s0_mm: float, reach_mm: float) -> float:
    """Where to end a cycle that starts at arc length ``s0_mm`` and can cover ``reach_mm``.

    The rest of the path needs at least n = ceil(rest / reach) cycles; the break keeps
    that number (what is left after it must fit n - 1 cycles of the same reach) and
    leaves no cycle shorter than half the balanced rest / n: it lies in
    [max(total - (n - 1)·reach, s0 + rest / 2n), s0 + reach]. Inside that window: the
    sharpest corner (turn >= CORNER_MIN_DEG) if there is one, else the point of least
    curvature change (read on a 1 mm resampling), ties going to the point nearest
    s0 + rest / n. Returns the break's arc length, mm.
    """
    total = float(s_vertex_mm[-1])
    rest = total - s0_mm
    n = math.ceil(rest / reach_mm - 1e-9)
    balanced = rest / n
    lo, hi = max(total - (n - 1) * reach_mm, s0_mm + 0.5 * balanced), s0_mm + reach_mm
    turn = turning_deg(xy_mm)
    corners = np.flatnonzero((turn >= CORNER_MIN_DEG) & (s_vertex_mm >= lo) & (s_vertex_mm <= hi))
    if corners.size:
        return float(s_vertex_mm[corners[np.argmax(turn[corners])]])
    s_grid = np.arange(lo, hi + _EPS_MM, CUT_STEP_MM)
    if s_grid.size < 1:
        return hi
    # Curvature change at each candidate: the spread (max - min) of the turn per step
    # (rad per CUT_STEP_MM) within ±CUT_WINDOW_STEPS steps, read on points CUT_STEP_MM apart.
    pad = (CUT_WINDOW_STEPS + 1) * CUT_STEP_MM
    s_read = np.concatenate(
        [
            s_grid[0] - pad + CUT_STEP_MM * np.arange(CUT_WINDOW_STEPS + 1),
            s_grid,
            s_grid[-1] + CUT_STEP_MM * np.arange(1, CUT_WINDOW_STEPS + 2),
        ]
    )
    turn = np.radians(turning_deg(point_at(xy_mm, s_vertex_mm, s_read)))[1:-1]
    windows = np.lib.stride_tricks.sliding_window_view(turn, 2 * CUT_WINDOW_STEPS + 1)
    change = windows.max(axis=1) - windows.min(axis=1)  # one per s_grid point
    best = change <= np.min(change) + CURVATURE_TIE_RAD
    target = s0_mm + balanced
    choice = s_grid[best][np.argmin(np.abs(s_grid[best] - target))]
    return float(min(choice, hi))


# ---------------------------------------------------------------------------------------
# Planning


@dataclasses.dataclass
class _SauceState:
    """A sauce's curves as the plan proceeds (fill tracking)."""

    curves: SauceCurves
    flow_for_fill: FlowForFill | None
    fill_ml: float | None

    def after(self, dispensed_ml: float, sauce: str) -> None:
        if self.fill_ml is None:
            return
        left = self.fill_ml - dispensed_ml
        if left <= 0:
            raise PlanError(
                f"the drawing needs more {sauce} than the bottle's {self.curves.fill_ml:g} ml: "
                f"refill the bottle, draw fewer or thinner strokes, or split the drawing"
            )
        self.fill_ml = left
        if self.flow_for_fill is not None:
            flow = np.asarray(self.flow_for_fill(left), float)
            if flow.shape != self.curves.flow_t_s.shape or not np.all(np.isfinite(flow)):
                raise PlanError(
                    f"flow_for_fill({left:.1f}) for {sauce} must give {self.curves.flow_t_s.size} "
                    f"finite flow values on the curve's knot times"
                )
            self.curves = self.curves.with_flow(flow, left)


def _check_inside(stroke: PlannedStroke, cell: CellConfig, index: int) -> None:
    inside_plate = cell.plate.contains(stroke.x_mm, stroke.y_mm)
    inside_box = cell.limits.inside(stroke.x_mm, stroke.y_mm, stroke.z_mm)
    bad = ~(inside_plate & inside_box)
    if bad.any():
        i = int(np.argmax(bad))
        where = "the plate's drawable area" if not inside_plate[i] else "the cell's workspace box"
        raise PlanError(
            f"drawing stroke {index} leaves {where} at ({stroke.x_mm[i]:.1f}, {stroke.y_mm[i]:.1f}) mm; "
            f"place the drawing inside the plate (smaller --scale or another --offset)"
        )


def _plan_path(
    xy_mm: np.ndarray, sauce: str, width_mm: float, state: _SauceState, cell: CellConfig, source: int, sample_hz: float
) -> list[PlannedStroke]:
    """The squeeze cycles of one drawing stroke (a polyline [P, 2] in plate mm)."""
    xy = _dedupe(xy_mm)
    if xy.shape[0] < 2:
        raise PlanError(f"drawing stroke {source} has no length; remove it from the drawing")
    s_vertex = arc_length_mm(xy)
    total = float(s_vertex[-1])
    out: list[PlannedStroke] = []
    s0 = 0.0
    while s0 < total - _EPS_MM:
        curves = state.curves
        reach = cell_schedule(curves, cell, width_mm, math.inf, sample_hz).length_mm
        fill_note = "" if state.fill_ml is None else f" at a fill of {state.fill_ml:.0f} ml"
        if reach < MIN_CYCLE_MM:
            raise PlanError(
                f"the predicted flow of {sauce}{fill_note} covers only {reach:.1f} mm per squeeze at "
                f"{width_mm:g} mm: nothing useful can be drawn; refill the bottle, choose a wider "
                f"width or a thinner sauce"
            )
        s1 = total if reach >= total - s0 - _EPS_MM else choose_break_mm(xy, s_vertex, s0, reach)
        schedule, pos = corner_limited_schedule(curves, cell, width_mm, sub_path(xy, s_vertex, s0, s1), sample_hz)
        s1 = s0 + schedule.length_mm  # corners may slow a cycle short of its break
        widths = predicted_widths_mm(schedule, curves, width_mm)
        notes = width_warnings(schedule, curves, cell, width_mm, widths)
        if reach < LOW_FLOW_CYCLE_MM:
            notes.append(
                f"flow too low: one squeeze covers only {reach:.0f} mm at {width_mm:g} mm{fill_note}, "
                f"so this stroke needs many release and re-grip cycles"
            )
        stroke = PlannedStroke(
            sauce=sauce,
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
        )
        _check_inside(stroke, cell, source)
        out.append(stroke)
        state.after(schedule.dispensed_ml, sauce)
        s0 = s1
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class PathSpeedCap:
    """The fastest the nozzle may pass each point of a path: at a vertex turning by θ the
    direction changes within one plan sample, an acceleration of 2·v·sin(θ/2)/dt, so
    v ≤ a·dt / (2 sin(θ/2)) there; between vertices the cap rises as sqrt(v_c² + 2·a·|Δs|),
    the speed from which the nozzle can brake to v_c at ``a``.

    Attributes:
      s_mm: grid of arc length, mm, CORNER_GRID_MM apart. Shape [G].
      v_mm_s: the cap on the grid, mm/s (inf on a straight path). Shape [G].
    """

    s_mm: np.ndarray
    v_mm_s: np.ndarray

    @classmethod
    def of_path(
        cls, xy_mm: np.ndarray, accel_mm_s2: float, dt_s: float, v_max_mm_s: float, brake_mm_s2: float | None = None
    ) -> PathSpeedCap:
        """The cap for polyline ``xy_mm`` [P, 2]: corners at ``accel_mm_s2``, braking towards
        them at ``brake_mm_s2`` (default the same; lower leaves headroom for the discrete
        forward pass of :meth:`follow`); corners that allow ``v_max_mm_s`` are ignored."""
        brake = accel_mm_s2 if brake_mm_s2 is None else brake_mm_s2
        arc = arc_length_mm(xy_mm)
        turn = np.radians(turning_deg(xy_mm))
        # Only corners that limit the speed below v_max: 2 sin(θ/2) > a·dt / v_max.
        corners = np.flatnonzero(2.0 * np.sin(turn / 2.0) > accel_mm_s2 * dt_s / v_max_mm_s)
        grid = np.arange(0.0, arc[-1] + CORNER_GRID_MM, CORNER_GRID_MM)
        if corners.size == 0:
            return cls(grid, np.full(grid.size, np.inf))
        v_c = accel_mm_s2 * dt_s / (2.0 * np.sin(turn[corners] / 2.0))
        cap = np.full(grid.size, np.inf)
        # Running minimum over the corners (a [grid × corners] matrix can be 10⁸ on a spiral).
        for s_c, v in zip(arc[corners], v_c):
            reach = (v_max_mm_s**2 - v**2) / (2.0 * brake)  # beyond it the cap is above v_max
            lo, hi = np.searchsorted(grid, [s_c - reach, s_c + reach])
            cap[lo:hi] = np.minimum(cap[lo:hi], np.sqrt(v**2 + 2.0 * brake * np.abs(grid[lo:hi] - s_c)))
            # The grid cells either side of the corner hold the corner's own speed exactly.
            k = min(int(s_c / CORNER_GRID_MM), grid.size - 1)
            cap[k : k + 2] = np.minimum(cap[k : k + 2], v)
        return cls(grid, cap)

    def follow(self, speed_mm_s: np.ndarray, dt_s: float, accel_mm_s2: float) -> np.ndarray:
        """``speed_mm_s`` [P] (already within ``accel`` in time) lowered to the cap at the
        position each sample reaches — a forward pass in time, since where the nozzle is
        depends on how fast it went."""
        out = np.array(speed_mm_s, float)
        if not np.isfinite(self.v_mm_s).any():
            return out
        s, grid, cap, step = 0.0, self.s_mm, self.v_mm_s, CORNER_GRID_MM
        last = grid.size - 1
        for i in range(1, out.size):
            ahead = s + out[i - 1] * dt_s  # where this sample will be, about
            j = min(int(ahead / step), last)
            out[i] = min(out[i], float(cap[j]), out[i - 1] + accel_mm_s2 * dt_s)
            s += 0.5 * (out[i] + out[i - 1]) * dt_s
        return out


def sampled_acceleration_mm_s2(t_s: np.ndarray, pos_mm: np.ndarray) -> np.ndarray:
    """Magnitude of the nozzle's acceleration from sampled positions (second differences;
    ``run.safety`` reads plans with it too), mm/s², at each sample; 0 at both ends. Shapes:
    t_s [P], pos_mm [P, D] (D = 2 or 3) -> [P]."""
    out = np.zeros(t_s.size)
    if t_s.size > 2:
        v = np.diff(pos_mm, axis=0) / np.diff(t_s)[:, None]
        mid = 0.5 * (t_s[1:] + t_s[:-1])
        out[1:-1] = np.linalg.norm(np.diff(v, axis=0) / np.diff(mid)[:, None], axis=1)
    return out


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
    n = int(math.floor(cell.squeeze_profile.duration_s * sample_hz + 1e-9)) + 1  # the profile's samples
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


def _assemble(strokes: Sequence[PlannedStroke], cell: CellConfig, sample_hz: float) -> Plan:
    travel = tuple(travel_between(strokes[i], strokes[i + 1], i, cell) for i in range(len(strokes) - 1))
    return Plan(float(sample_hz), tuple(strokes), travel)


def _width_range_error(width_mm: float, curves: SauceCurves, sauce: str, what: str) -> PlanError:
    lo, hi = float(curves.widths_mm[0]), float(curves.widths_mm[-1])
    return PlanError(
        f"{what}width {width_mm:g} mm is outside the model's range {lo:g}–{hi:g} mm for {sauce}; "
        f"pass --allow-extrapolation or choose a width inside it"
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
    if not (math.isfinite(width_mm) and width_mm > 0):
        raise PlanError(f"width must be a positive number of mm, got {width_mm}")
    if not curves.in_range(width_mm) and not allow_extrapolation:
        raise _width_range_error(width_mm, curves, sauce, "")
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
    state = _SauceState(curves, flow_for_fill, curves.fill_ml)
    return _assemble(_plan_path(xy, sauce, width_mm, state, cell, 0, sample_hz), cell, sample_hz)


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
    if not curves:
        raise PlanError("no sauce curves given; predict the curves of at least one sauce")
    if width_mm is not None and not (math.isfinite(width_mm) and width_mm > 0):
        raise PlanError(f"width must be a positive number of mm, got {width_mm}")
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
                    f"colour to a sauce (--colour COLOUR=SAUCE) or give a default sauce"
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
        if not curves[sauce].in_range(width) and not allow_extrapolation:
            raise _width_range_error(width, curves[sauce], sauce, f"drawing stroke {i}: ")
        if sauce not in states:
            fff = flow_for_fill.get(sauce)
            if fff is not None and curves[sauce].fill_ml is None:
                raise PlanError(
                    f"fill tracking for {sauce} needs the fill its flow curve holds for; give SauceCurves.fill_ml"
                )
            states[sauce] = _SauceState(curves[sauce], fff, curves[sauce].fill_ml)
        xy = np.asarray(stroke.xy_mm, float)
        if not np.all(cell.plate.contains(xy[:, 0], xy[:, 1])):
            raise PlanError(
                f"drawing stroke {i} does not fit the plate's drawable area; place the drawing "
                f"on the plate (a smaller --scale or another --offset)"
            )
        jobs.append((xy, sauce, float(width), i))
    planned: list[PlannedStroke] = []
    for xy, sauce, width, i in jobs:
        planned.extend(_plan_path(xy, sauce, width, states[sauce], cell, i, sample_hz))
    return _assemble(planned, cell, sample_hz)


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
