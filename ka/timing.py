"""The timing of one squeeze cycle: when the nozzle leaves the start, how fast it moves along
the path, where it stops and how the fingers release (the one place of this timing: the
planner's strokes and ``run.collect``'s stacking streams both use :func:`squeeze_schedule`).

The fixed squeeze profile starts at t = 0; the nozzle waits at the start until
:data:`START_VOLUME_ML` has flowed (a stroke never starts before the flow), then moves at

    v(t) = 10 · q̂(t) / λ            (mm/s, q̂ in ml/s, λ in ml/cm)

clipped to the speed limit and to the acceleration limit both ways, so that the volume
laid per length is λ; it comes to rest at the path's end or at the end of the profile,
whichever is first, and the fingers then open to the release separation while the nozzle
dwells for the drip. :class:`CycleConfig` holds the fixed rules of every cycle (profile,
limits, release, plan clock); :class:`CycleSchedule` is one timed cycle.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ka.cellconfig import CellConfig
from ka.config import SqueezeProfile
from ka.curves import flow_at
from ka.paths import LENGTH_EPS_MM, PathSpeedCap
from ka.plan import PlanError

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


@dataclasses.dataclass(frozen=True)
class CycleConfig:
    """The fixed rules of every squeeze cycle: profile, motion limits, release and plan clock.

    Attributes:
      profile: the fixed squeeze profile (starts at t = 0).
      speed_max_mm_s: path speed limit, mm/s, > 0.
      accel_max_mm_s2: path acceleration limit, both ways, mm/s², > 0.
      open_mm: finger separation the release opens to, mm.
      release_speed_mm_s: finger speed of the release, mm/s, > 0.
      sample_hz: the plan clock, Hz, > 0.
      start_volume_ml: volume that must have flowed before the nozzle leaves the start, ml, >= 0.
      dwell_s: time the nozzle stays over the path's end after the stop, s, >= 0 (longer
        when the fingers take longer to open).
    """

    profile: SqueezeProfile
    speed_max_mm_s: float
    accel_max_mm_s2: float
    open_mm: float
    release_speed_mm_s: float
    sample_hz: float = DEFAULT_SAMPLE_HZ
    start_volume_ml: float = START_VOLUME_ML
    dwell_s: float = DRIP_DWELL_S

    def __post_init__(self) -> None:
        positive = ("speed_max_mm_s", "accel_max_mm_s2", "release_speed_mm_s", "sample_hz")
        for name in positive + ("open_mm", "start_volume_ml", "dwell_s"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0 or (name in positive and value == 0):
                bound = "> 0" if name in positive else ">= 0"
                raise PlanError(f"squeeze cycle: {name} must be a finite number {bound}, got {value}")

    @classmethod
    def of_cell(cls, cell: CellConfig, sample_hz: float = DEFAULT_SAMPLE_HZ) -> CycleConfig:
        """The cycle of ``cell``: its squeeze profile, speed and acceleration limits and gripper release."""
        return cls(
            profile=cell.squeeze_profile,
            speed_max_mm_s=cell.limits.speed_mm_s,
            accel_max_mm_s2=cell.limits.accel_mm_s2,
            open_mm=cell.gripper.open_mm,
            release_speed_mm_s=cell.gripper.speed_mm_s,
            sample_hz=sample_hz,
        )

    @property
    def profile_samples(self) -> int:
        """Samples of the squeeze profile on the plan clock, 0 .. duration: floor(duration·hz) + 1."""
        return int(math.floor(self.profile.duration_s * self.sample_hz + 1e-9)) + 1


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
        """Path covered by the cycle, mm."""
        return float(self.s_mm[-1])


def trapezoid_cumulative(y: np.ndarray, dt: float) -> np.ndarray:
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


def _ramp_path_mm(speed: np.ndarray, k: int, slope: float, dt: float) -> tuple[float, np.ndarray]:
    """The path of ``speed[: k + 1]`` capped by a ramp down to 0 at sample k falling
    ``slope`` mm/s per sample (the trapezoid rule), mm, and the capped speeds [k + 1]."""
    capped = np.minimum(speed[: k + 1], slope * (k - np.arange(k + 1, dtype=float)))
    return float(np.sum(0.5 * (capped[1:] + capped[:-1]) * dt)), capped


def _ramp_slope(speed: np.ndarray, k: int, length_mm: float, dt: float) -> float:
    """The ramp slope (mm/s per sample) at which :func:`_ramp_path_mm` of ``speed`` and k
    covers ``length_mm``, solved exactly: the path is piecewise linear in the slope, each
    sample i < k following the ramp (slope·(k − i)) below its breakpoint speed_i / (k − i)
    and its own speed above. Sorting the breakpoints gives the pieces; the first whose end
    reaches ``length_mm`` holds the slope. (The trapezoid weighs sample 0 by ½, sample k is
    0.) ``length_mm`` must be reachable: at most the path of ``speed[: k + 1]`` uncapped."""
    steps = k - np.arange(k, dtype=float)  # k − i for i < k, >= 1
    weight = np.ones(k)
    weight[0] = 0.5
    breakpoints = speed[:k] / steps
    order = np.argsort(breakpoints)
    breaks = breakpoints[order]
    saturated = np.cumsum((weight * speed[:k])[order]) * dt  # path of the samples at their own speed
    all_ramp = float(np.sum(weight * steps)) * dt  # path per unit slope with every sample on the ramp
    ramp = all_ramp - np.cumsum((weight * steps)[order]) * dt  # per unit slope, the rest
    j = int(np.searchsorted(saturated + breaks * ramp, length_mm))  # first piece end reaching it
    if j == 0:
        return length_mm / all_ramp
    if j >= k:
        return float(breaks[-1])
    return float(breaks[j - 1] + (length_mm - saturated[j - 1] - breaks[j - 1] * ramp[j - 1]) / ramp[j - 1])


def _stop_at(speed: np.ndarray, s_mm: np.ndarray, length_mm: float, accel: float, dt: float) -> tuple[np.ndarray, int]:
    """Brake so that the path ends exactly at ``length_mm``, at rest on a sample.

    The stop sample k is the earliest at which a ramp down to 0 at ``accel`` (capping the
    speeds before k) still reaches ``length_mm``; the ramp's slope is then lowered
    (:func:`_ramp_slope`) until the trapezoid of the speeds lands on ``length_mm`` exactly,
    which keeps every sample-to-sample change within ``accel``·dt. Returns (speed [P], k).
    """
    n = speed.size
    k = int(np.searchsorted(s_mm, length_mm - LENGTH_EPS_MM))
    while k < n - 1 and _ramp_path_mm(speed, k, accel * dt, dt)[0] < length_mm - LENGTH_EPS_MM:
        k += 1
    slope = min(_ramp_slope(speed, k, length_mm, dt), accel * dt) if k > 0 else accel * dt
    out = np.zeros_like(speed)
    out[: k + 1] = _ramp_path_mm(speed, k, slope, dt)[1]
    return out, k


def squeeze_schedule(
    flow_t_s: np.ndarray,
    flow_ml_s: np.ndarray,
    config: CycleConfig,
    *,
    vpl_ml_cm: float,
    length_mm: float,
    speed_cap_mm_s: np.ndarray | None = None,
    path_cap: PathSpeedCap | None = None,
) -> CycleSchedule:
    """Time one squeeze cycle along a path of ``length_mm`` (``math.inf``: as far as it goes).

    Wait until ``config.start_volume_ml`` has flowed, then v = min(10·q/λ, speed max),
    limited to the acceleration limit both ways and brought to rest at the path's end or
    at the end of the profile, whichever comes first; then release the fingers at the
    release speed to ``config.open_mm`` and dwell ``config.dwell_s`` (or until the fingers
    are open) for the drip.

    Args:
      flow_t_s, flow_ml_s: predicted flow curve knots, s and ml/s. Shape [T] each
        (joined with PCHIP, :func:`ka.curves.flow_at`; negative values count as 0).
      config: the cycle's profile, limits, release and plan clock.
      vpl_ml_cm: wanted volume per length λ, ml/cm, > 0.
      length_mm: path length, mm, > 0, or inf for the cycle's coverage.
      speed_cap_mm_s: a further speed cap per sample of the profile's clock, mm/s, shape
        [config.profile_samples], or None.
      path_cap: a speed cap along the path (corners, :class:`ka.paths.PathSpeedCap`), or None.
    Returns:
      the :class:`CycleSchedule`.
    """
    if not vpl_ml_cm > 0:
        raise PlanError(f"volume per length must be positive, got {vpl_ml_cm} ml/cm")
    profile, accel = config.profile, config.accel_max_mm_s2
    dt = 1.0 / config.sample_hz
    n = config.profile_samples
    t = np.arange(n) * dt
    q = np.maximum(flow_at(t, flow_t_s, flow_ml_s, extrapolate=True), 0.0)
    volume = trapezoid_cumulative(q, dt)
    # Move only once the threshold is met at the previous sample: the first metre of
    # motion starts after START_VOLUME_ML has left the nozzle, not during.
    started = np.zeros(n, bool)
    started[1:] = volume[:-1] >= config.start_volume_ml
    wanted = np.where(started, 10.0 * q / vpl_ml_cm, 0.0)  # ml/s / ml/cm = cm/s -> mm/s
    cap = np.minimum(wanted, config.speed_max_mm_s)
    if speed_cap_mm_s is not None:
        cap = np.minimum(cap, speed_cap_mm_s)
    cap[-1] = 0.0  # at rest when the squeeze ends
    speed = _accel_limited(cap, t, accel)
    if path_cap is not None:
        # The corner caps follow the position; braking for them again in time keeps every
        # sample-to-sample change within the limit (the forward pass alone can overshoot).
        speed = _accel_limited(path_cap.follow(speed, dt, accel), t, accel)
    s = trapezoid_cumulative(speed, dt)
    complete = bool(s[-1] >= length_mm - LENGTH_EPS_MM)
    if complete:
        speed, k = _stop_at(speed, s, length_mm, accel, dt)
        s = np.minimum(trapezoid_cumulative(speed, dt), length_mm)
        s[k:] = length_mm
    else:
        k = n - 1
    moving = speed > 0
    t_start = float(t[np.argmax(moving) - 1]) if moving.any() else float(t[-1])
    t_stop = float(t[k])
    g_stop = float(profile.gripper_at(t_stop))
    open_mm, release_speed = config.open_mm, config.release_speed_mm_s
    release_s = max(open_mm - g_stop, 0.0) / release_speed
    n_total = int(math.ceil((t_stop + max(config.dwell_s, release_s)) * config.sample_hz - 1e-9)) + 1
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
        t_all <= t_stop, profile.gripper_at(t_all), np.minimum(g_stop + release_speed * (t_all - t_stop), open_mm)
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
