"""Adapting between squeeze cycles (issue 15 §2): weigh the bottle at rest before and after
each cycle, turn the difference into the dispensed volume, and update the sauce's flow scale
and fill before the next cycles are planned again.

Pure numpy, no JAX: the update runs between two cycles in well under a millisecond.

The flow scale ``s`` multiplies the model's flow curve (the sauce in the bottle flows ``s``
times what was predicted). Its log is a random walk, filtered by a scalar Kalman filter on
the log of each cycle's volume:

    log V_measured = log s + log V_predicted + noise,   noise sd = sd(V_measured) / V_measured

A weighing that is not finite, saturated, or too noisy, and a volume whose innovation lies
beyond :data:`GATE_SIGMA` standard deviations (a bump of the arm, a bottle touched), leave the
scale as it was and say why. The fill after a cycle is the weighed liquid mass over the
density; without a usable weighing, the fill before minus the scaled predicted volume.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ka.cell import Weighing
from ka.drawing import Drawing

# The open loop's flow error on unseen sauces is about 30 % (docs/benchmarks.md): the prior
# on the log scale. Between cycles the sauce may change (shear thinning recovers, air gets in):
# 5 % per cycle of random walk.
PRIOR_LOG_SD = 0.3
DRIFT_LOG_SD_PER_CYCLE = 0.05
# A volume this many standard deviations from the prediction is not believed (a bump).
GATE_SIGMA = 4.0
# Volumes below this are not used to update the scale (nothing came out: the log is undefined
# and a drip is all noise), ml.
MIN_VOLUME_ML = 0.3
# What is left of a stroke shorter than this is not drawn again, mm.
MIN_REST_MM = 0.5


@dataclasses.dataclass(frozen=True)
class CycleUpdate:
    """What one cycle's weighing did to the estimate (kept per cycle in the run record).

    Attributes:
      cycle: the plan's cycle index. sauce: its sauce.
      predicted_ml: the volume the cycle was planned to squeeze out (scale before), ml.
      measured_ml: the weighed volume, ml (NaN without two usable weighings).
      measured_sd_ml: its standard deviation, ml.
      scale_before, scale_after: the flow scale before and after the update.
      fill_ml: the fill after the cycle, ml (weighed, else predicted).
      used: whether the weighing updated the scale; reason: why not, else "".
    """

    cycle: int
    sauce: str
    predicted_ml: float
    measured_ml: float
    measured_sd_ml: float
    scale_before: float
    scale_after: float
    fill_ml: float
    used: bool
    reason: str = ""

    def to_json(self) -> dict:
        def number(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        doc = dataclasses.asdict(self)
        return {k: number(v) if isinstance(v, float) else v for k, v in doc.items()}


@dataclasses.dataclass
class FlowScaleFilter:
    """A sauce's flow scale, filtered over its cycles (module docstring).

    Attributes:
      log_scale: the estimate's log. log_var: its variance.
      drift_log_sd: the random walk's sd per cycle. gate_sigma: the outlier gate.
    """

    log_scale: float = 0.0
    log_var: float = PRIOR_LOG_SD**2
    drift_log_sd: float = DRIFT_LOG_SD_PER_CYCLE
    gate_sigma: float = GATE_SIGMA

    @property
    def scale(self) -> float:
        return math.exp(self.log_scale)

    def update(self, predicted_ml: float, measured_ml: float, measured_sd_ml: float) -> tuple[bool, str]:
        """One cycle: the random walk's step, then the measurement unless it is refused.
        ``predicted_ml`` is the cycle's volume at scale 1, ml. Returns (used, reason)."""
        self.log_var += self.drift_log_sd**2
        if not all(math.isfinite(v) for v in (predicted_ml, measured_ml, measured_sd_ml)):
            return False, "no usable weighing"
        if predicted_ml < MIN_VOLUME_ML or measured_ml < MIN_VOLUME_ML:
            return False, f"less than {MIN_VOLUME_ML} ml predicted or weighed"
        z = math.log(measured_ml) - math.log(predicted_ml)
        r = (max(measured_sd_ml, 1e-6) / measured_ml) ** 2
        innovation, s = z - self.log_scale, self.log_var + r
        if abs(innovation) > self.gate_sigma * math.sqrt(s):
            return False, f"weighed volume {innovation / math.sqrt(s):+.1f} sd from the prediction (a bump?)"
        gain = self.log_var / s
        self.log_scale += gain * innovation
        self.log_var *= 1.0 - gain
        return True, ""


def new_filter() -> FlowScaleFilter:
    """A sauce's filter at its prior, with the module's drift per cycle as it is now (a
    benchmark may set :data:`DRIFT_LOG_SD_PER_CYCLE` to measure another)."""
    return FlowScaleFilter(drift_log_sd=DRIFT_LOG_SD_PER_CYCLE)


def dispensed_ml(before: Weighing, after: Weighing, density_g_ml: float) -> tuple[float, float]:
    """The volume that left the bottle between two weighings, and its sd, ml (NaN, NaN unless
    both are usable and the density is positive)."""
    if not (before.usable and after.usable and math.isfinite(density_g_ml) and density_g_ml > 0):
        return math.nan, math.nan
    return (before.mass_g - after.mass_g) / density_g_ml, math.hypot(before.sem_g, after.sem_g) / density_g_ml


def cycle_update(
    filt: FlowScaleFilter,
    cycle: int,
    sauce: str,
    predicted_ml: float,
    before: Weighing,
    after: Weighing,
    density_g_ml: float,
    empty_g: float,
    fill_before_ml: float,
) -> CycleUpdate:
    """Update ``filt`` with one cycle (``predicted_ml`` at the filter's scale before, ml) and
    return what changed; the fill after is the weighed one where ``after`` is usable."""
    scale_before = filt.scale
    measured, sd = dispensed_ml(before, after, density_g_ml)
    used, reason = filt.update(predicted_ml / scale_before, measured, sd)
    if after.usable and math.isfinite(density_g_ml) and density_g_ml > 0:
        fill = (after.mass_g - empty_g) / density_g_ml
    else:
        fill = fill_before_ml - predicted_ml / scale_before * filt.scale
    return CycleUpdate(cycle, sauce, predicted_ml, measured, sd, scale_before, filt.scale, max(fill, 0.0), used, reason)


def remaining_drawing(drawing: Drawing, source_stroke: int, start_xy_mm: np.ndarray) -> Drawing:
    """The part of ``drawing`` still to draw when the next cycle starts at ``start_xy_mm``
    (plate mm) on drawing stroke ``source_stroke``: that stroke from the point of it nearest
    the start on, and every later stroke."""
    stroke = drawing.strokes[source_stroke]
    xy = np.asarray(stroke.xy_mm, float)
    p = np.asarray(start_xy_mm, float)
    a, b = xy[:-1], xy[1:]
    d = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0.0, 1.0)
    foot = a + t[:, None] * d
    k = int(np.argmin(np.linalg.norm(foot - p, axis=1)))
    rest = np.concatenate([foot[k : k + 1], xy[k + 1 :]])
    later = drawing.strokes[source_stroke + 1 :]
    if float(np.sum(np.linalg.norm(np.diff(rest, axis=0), axis=1))) < MIN_REST_MM:
        return Drawing(tuple(later))  # the stroke is done: what is left of it is no line
    return Drawing((dataclasses.replace(stroke, xy_mm=rest), *later))
