"""Adapting between squeeze cycles (issue 15 §2): weigh the bottle at rest before and after
each cycle, turn the difference into the dispensed volume, and update the sauce's flow scale
and fill before the next cycles are planned again; with the widths read after each cycle
(``run.draw --adapt --read-widths``), its stacking scale too.

Pure numpy, no JAX: the update runs between two cycles in well under a millisecond.

The flow scale ``s`` multiplies the model's flow curve (the sauce in the bottle flows ``s``
times what was predicted). Its log is a random walk, filtered by a scalar Kalman filter on
the log of each cycle's volume:

    log V_measured = log s + log V_predicted + noise,   noise sd = sd(V_measured) / V_measured

A weighing that is not finite, saturated, or too noisy, and a volume whose innovation lies
beyond :data:`GATE_SIGMA` standard deviations (a bump of the arm, a bottle touched), leave the
scale as it was and say why. The fill after a cycle is the weighed liquid mass over the
density; without a usable weighing, the fill before minus the scaled predicted volume.

The stacking scale ``k`` multiplies the stacking curve λ(w) the same way, from the widths a
cycle drew (:func:`width_update`). A cycle planned with the stacking scale k_i at the width w_p
and read w_r laid λ(w_r)/λ(w_p) times the volume per length it should have (on the sauce's own
curve; λ is the predicted one, whose shape is kept), so the next cycle needs

    log k = log k_i + log λ(w_p) − log λ(w_r) + noise,

the noise the width reading's error times the curve's slope d log λ / d log w. This ``k``
takes in whatever makes a line wider than planned along its middle: the bead spreading
otherwise than predicted, and the flow's miss in the line's window that the weighing's scale
has not caught (a weighing sees the whole cycle: the start, and the drip after the release,
which after a cycle cut short in the squeeze's rapid part is a third of its volume or more on
the simulated cell). The same filter (:class:`ScaleFilter`), its own prior and drift; the
other ways to share the work between the widths and the weighings are :data:`WIDTH_FORMS`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ka.cell import Weighing
from ka.drawing import Drawing, DrawingStroke

# The open loop's flow error on unseen sauces is about 30 % (docs/benchmarks.md): the prior
# on the log scale. Between cycles the sauce may change (shear thinning recovers, air gets in):
# 5 % per cycle of random walk.
PRIOR_LOG_SD = 0.3
DRIFT_LOG_SD_PER_CYCLE = 0.05
# How much of the model's own change of a full squeeze's volume from one cycle's fill to the
# next may be wrong, as more random walk of the log scale in that step (1: all of it). The
# scale corrects the flow at the fill drawn last, but the model's fill dependence is a guess
# too: for a yield-stress sauce near its threshold it can be far steeper than the sauce's
# (hoisin on the simulated cell: the model's squeeze falls from 4.1 to 0.13 ml over 80 ml
# of fill where the sauce's stays near 3 ml), and the ratio the scale holds then moves as
# fast as the model's volume does; 5 % per cycle could not follow it.
MODEL_FILL_DRIFT_FRACTION = 1.0
# The flow filter (new_filter): "level", one scale (ScaleFilter, with the model's change as
# drift), or "trend", a level and the share of the model's fill dependence that is wrong
# (TrendScaleFilter: its prior sd, and its random walk per cycle).
FLOW_FILTERS = ("level", "trend")
FLOW_FILTER = "level"
SLOPE_PRIOR_SD = 1.0
SLOPE_DRIFT_SD_PER_CYCLE = 0.02
# A volume this many standard deviations from the prediction is not believed (a bump).
GATE_SIGMA = 4.0
# Volumes below this are not used to update the scale (nothing came out: the log is undefined
# and a drip is all noise), ml.
MIN_VOLUME_ML = 0.3
# What is left of a stroke shorter than this is not drawn again, mm.
MIN_REST_MM = 0.5
# The stacking scale's prior: the open loop's stacking curves are 40-60 % off on unseen
# sauces of other worlds (docs/benchmarks.md, "Where the width error comes from"). It drifts
# as the flow's does (it takes in the flow's miss in the line's window).
STACKING_PRIOR_LOG_SD = 0.5
STACKING_DRIFT_LOG_SD_PER_CYCLE = DRIFT_LOG_SD_PER_CYCLE
# How far one cycle's mean width, as read, lies from what its plan and the sauce make of it,
# relative: the reading's own error (the simulated cell's operator misjudges a stroke by 3-4 %
# at 15 mm; the per-reading noise averages away over tens of mm) and, larger, the scatter from
# cycle to cycle of what the flow lays in a line's middle (open loop, one sauce's cycles at
# one width lie 5-15 % apart: bench/adapt_bench.py).
WIDTH_READ_REL_SD = 0.1
# A cycle whose weighing found less than half or more than twice its predicted volume drew
# its widths from an anomaly of the flow (a plug that held most of it back, an air pocket):
# they say more of that than of the sauce's stacking curve, and are not used.
MAX_VOLUME_MISS = 2.0
# How the widths read and the weighings share the work (:func:`width_update`,
# :func:`planned_stacking_scale`): ``line``, the filter holds the stacking scale k, from the
# line's own miss, and the flow scale s the weighings set moves the nozzle's speed (s / k) on
# top; ``speed``, the filter holds u = k / s, so that the widths alone set the speed and a
# weighing's correction does not add to theirs; ``volume``, the filter holds k, from the
# width's miss less the weighed volume's. ``line`` and ``speed`` do not read a cycle that
# missed its volume by more than MAX_VOLUME_MISS. Chosen on five train sauces (docs/running.md,
# "Adapting between cycles"): the flow does drift from cycle to cycle as the bottle empties,
# and the weighings follow it sooner than the widths.
WIDTH_FORMS = ("line", "speed", "volume")
WIDTH_FORM = "line"


def _width_form(form: str | None) -> str:
    """``form``, or :data:`WIDTH_FORM` as it is when called (None): read late, as
    :func:`new_filter` reads its drift, so that a bench may set the module's form."""
    return WIDTH_FORM if form is None else form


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
        return _json_of(self)


def _json_of(update: CycleUpdate | WidthUpdate) -> dict:
    """An update record as JSON: its fields, with null for a number that is not finite."""

    def number(v: float) -> float | None:
        return float(v) if math.isfinite(v) else None

    doc = dataclasses.asdict(update)
    return {k: number(v) if isinstance(v, float) else v for k, v in doc.items()}


def _unusable_weighing(expected_ml: float, measured_ml: float, measured_sd_ml: float) -> str | None:
    """Why a weighing cannot update a flow scale — not finite, or under :data:`MIN_VOLUME_ML`
    expected (at the scale) or weighed — or None when it can."""
    if not all(math.isfinite(v) for v in (expected_ml, measured_ml, measured_sd_ml)):
        return "no usable weighing"
    if expected_ml < MIN_VOLUME_ML or measured_ml < MIN_VOLUME_ML:
        return f"less than {MIN_VOLUME_ML} ml predicted or weighed"
    return None


@dataclasses.dataclass
class ScaleFilter:
    """A multiplier on one of a sauce's curves (its flow, or its stacking curve), filtered
    over its cycles: a random walk of its log, a scalar Kalman filter (module docstring).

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

    def update(
        self, predicted_ml: float, measured_ml: float, measured_sd_ml: float, extra_drift_log_sd: float = 0.0
    ) -> tuple[bool, str]:
        """One cycle's weighing: the random walk's step, then the measurement unless it is
        refused. ``predicted_ml`` is the cycle's volume at scale 1, ml; the volume expected is
        that times the scale, and one under :data:`MIN_VOLUME_ML` is not used (as a weighed
        one). ``extra_drift_log_sd``: more random walk in this step, in quadrature with
        ``drift_log_sd``. Returns (used, reason)."""
        self.log_var += extra_drift_log_sd**2
        refusal = _unusable_weighing(predicted_ml * self.scale, measured_ml, measured_sd_ml)
        if refusal is not None:
            return self.update_log(math.nan, math.nan, refusal)
        z = math.log(measured_ml) - math.log(predicted_ml)
        return self.update_log(z, (max(measured_sd_ml, 1e-6) / measured_ml) ** 2, "weighed volume")

    def update_log(self, z: float, var: float, what: str) -> tuple[bool, str]:
        """One cycle: the random walk's step, then the measurement ``z`` of the log scale
        (variance ``var``) unless it is not finite (then ``what`` is the reason given) or
        lies beyond the gate. Returns (used, reason)."""
        self.log_var += self.drift_log_sd**2
        if not (math.isfinite(z) and math.isfinite(var)):
            return False, what
        innovation, s = z - self.log_scale, self.log_var + var
        if abs(innovation) > self.gate_sigma * math.sqrt(s):
            return False, f"{what} {innovation / math.sqrt(s):+.1f} sd from the prediction (a bump?)"
        gain = self.log_var / s
        self.log_scale += gain * innovation
        self.log_var *= 1.0 - gain
        return True, ""


@dataclasses.dataclass
class TrendScaleFilter:
    """The flow scale as a level and a share of the model's fill dependence: a two-state
    Kalman filter on each cycle's log volume,

        log V_measured − log V_model(f) = a + g · (log V_model(f) − log V_model(f_0)) + noise,

    V_model(f) the model's full squeeze at the cycle's fill f (scale 1), f_0 the sauce's first
    cycle's. g = 0: the model's fill dependence is right; g = −1: the sauce's volume does not
    follow it at all. The scale at a fill is exp(a + g · (log V_model(f) − log V_model(f_0))),
    so a re-plan's later cycles follow the fill dependence learned, where the level filter
    (:class:`ScaleFilter`) holds one scale and takes a step of the model's change as more
    random walk, a cycle and a half behind a steady miss of it.

    Attributes:
      mean: (a, g). cov: their covariance [2, 2]. ref_log_volume: log V_model(f_0), log ml
        (NaN before the first cycle). last_x: the last cycle's log V_model(f) − ref.
      drift_log_sd, slope_drift_sd: the random walks of a and g per cycle. gate_sigma: the gate.
    """

    mean: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2))
    cov: np.ndarray = dataclasses.field(default_factory=lambda: np.diag([PRIOR_LOG_SD**2, SLOPE_PRIOR_SD**2]))
    ref_log_volume: float = math.nan
    last_x: float = 0.0
    drift_log_sd: float = DRIFT_LOG_SD_PER_CYCLE
    slope_drift_sd: float = SLOPE_DRIFT_SD_PER_CYCLE
    gate_sigma: float = GATE_SIGMA

    @property
    def log_scale(self) -> float:
        return float(self.mean[0] + self.mean[1] * self.last_x)

    @property
    def scale(self) -> float:
        """The scale at the last cycle's fill."""
        return math.exp(self.log_scale)

    def scale_at(self, model_log_volume: float) -> float:
        """The scale at a fill where the model's full squeeze is exp(``model_log_volume``) ml
        (the last cycle's scale where that is not finite or no cycle was weighed yet)."""
        if not (math.isfinite(model_log_volume) and math.isfinite(self.ref_log_volume)):
            return self.scale
        return math.exp(float(self.mean[0] + self.mean[1] * (model_log_volume - self.ref_log_volume)))

    def update(
        self, predicted_ml: float, measured_ml: float, measured_sd_ml: float, model_log_volume: float
    ) -> tuple[bool, str]:
        """One cycle's weighing (as :meth:`ScaleFilter.update`), the cycle's fill giving the
        model a full squeeze of exp(``model_log_volume``) ml. Returns (used, reason)."""
        self.cov = self.cov + np.diag([self.drift_log_sd**2, self.slope_drift_sd**2])
        if math.isfinite(model_log_volume):
            if not math.isfinite(self.ref_log_volume):
                self.ref_log_volume = model_log_volume
            self.last_x = model_log_volume - self.ref_log_volume
        refusal = _unusable_weighing(predicted_ml * self.scale, measured_ml, measured_sd_ml)
        if refusal is not None:
            return False, refusal
        z = math.log(measured_ml) - math.log(predicted_ml)
        h = np.array([1.0, self.last_x])
        innovation = z - float(h @ self.mean)
        s = float(h @ self.cov @ h) + (max(measured_sd_ml, 1e-6) / measured_ml) ** 2
        if abs(innovation) > self.gate_sigma * math.sqrt(s):
            return False, f"weighed volume {innovation / math.sqrt(s):+.1f} sd from the prediction (a bump?)"
        gain = self.cov @ h / s
        self.mean = self.mean + gain * innovation
        self.cov = self.cov - np.outer(gain, h @ self.cov)
        return True, ""


def new_filter() -> ScaleFilter | TrendScaleFilter:
    """A sauce's flow-scale filter at its prior (:data:`FLOW_FILTER`'s kind), with the
    module's drift per cycle as it is now (a benchmark may set :data:`DRIFT_LOG_SD_PER_CYCLE`
    or :data:`FLOW_FILTER` to measure another)."""
    if FLOW_FILTER == "trend":
        return TrendScaleFilter(drift_log_sd=DRIFT_LOG_SD_PER_CYCLE)
    return ScaleFilter(drift_log_sd=DRIFT_LOG_SD_PER_CYCLE)


def dispensed_ml(before: Weighing, after: Weighing, density_g_ml: float) -> tuple[float, float]:
    """The volume that left the bottle between two weighings, and its sd, ml (NaN, NaN unless
    both are usable and the density is positive)."""
    if not (before.usable and after.usable and math.isfinite(density_g_ml) and density_g_ml > 0):
        return math.nan, math.nan
    return (before.mass_g - after.mass_g) / density_g_ml, math.hypot(before.sem_g, after.sem_g) / density_g_ml


def cycle_update(
    filt: ScaleFilter | TrendScaleFilter,
    cycle: int,
    sauce: str,
    predicted_ml: float,
    before: Weighing,
    after: Weighing,
    density_g_ml: float,
    empty_g: float,
    fill_before_ml: float,
    model_fill_change_log: float = 0.0,
    model_log_volume: float = math.nan,
) -> CycleUpdate:
    """Update ``filt`` with one cycle (``predicted_ml`` at the scale it was planned with, ml)
    and return what changed; the fill after is the weighed one where ``after`` is usable.
    ``model_fill_change_log``: how much the log of the model's full squeeze changed from the
    sauce's previous cycle's fill to this one's (0 for its first); for a :class:`ScaleFilter`,
    times :data:`MODEL_FILL_DRIFT_FRACTION`, more random walk in this step.
    ``model_log_volume``: that log at this cycle's fill, log ml (a :class:`TrendScaleFilter`'s
    input; the cycle was planned at its scale there)."""
    measured, sd = dispensed_ml(before, after, density_g_ml)
    if isinstance(filt, TrendScaleFilter):
        scale_before = filt.scale_at(model_log_volume)
        used, reason = filt.update(predicted_ml / scale_before, measured, sd, model_log_volume)
    else:
        scale_before = filt.scale
        extra = MODEL_FILL_DRIFT_FRACTION * abs(model_fill_change_log) if math.isfinite(model_fill_change_log) else 0.0
        used, reason = filt.update(predicted_ml / scale_before, measured, sd, extra)
    if after.usable and math.isfinite(density_g_ml) and density_g_ml > 0:
        fill = (after.mass_g - empty_g) / density_g_ml
    else:
        fill = fill_before_ml - predicted_ml / scale_before * filt.scale
    return CycleUpdate(cycle, sauce, predicted_ml, measured, sd, scale_before, filt.scale, max(fill, 0.0), used, reason)


@dataclasses.dataclass(frozen=True)
class WidthUpdate:
    """What one cycle's widths did to the sauce's stacking scale (kept per cycle in the run
    record, beside its :class:`CycleUpdate`).

    Attributes:
      cycle: the plan's cycle index. sauce: its sauce.
      planned_width_mm: the mean width the plan expected over the part read, mm.
      read_width_mm: the mean width read there, mm (NaN when nothing could be read).
      scale_before, scale_after: the stacking scale before (the cycle's) and after the update.
      used: whether the widths updated the scale; reason: why not, else "".
    """

    cycle: int
    sauce: str
    planned_width_mm: float
    read_width_mm: float
    scale_before: float
    scale_after: float
    used: bool
    reason: str = ""

    def to_json(self) -> dict:
        return _json_of(self)


def width_update(
    filt: ScaleFilter,
    cycle: int,
    sauce: str,
    widths_mm: np.ndarray,
    stacking_ml_cm: np.ndarray,
    planned_width_mm: float,
    read_width_mm: float,
    weighed: CycleUpdate,
    form: str | None = None,
) -> WidthUpdate:
    """Update the stacking-scale filter ``filt`` with one cycle's widths (module docstring):
    the sauce's stacking curve at scale 1 (``widths_mm`` [W] mm, ``stacking_ml_cm`` [W] ml/cm,
    increasing) and the mean width the plan expected and the mean width read over the same
    part of the cycle, mm; the cycle was planned at :func:`planned_stacking_scale`. Refused,
    saying why, without a width or where one lies off the curve. ``form``
    (:data:`WIDTH_FORMS`; None: :data:`WIDTH_FORM` as it is now): ``speed`` and ``line`` refuse a cycle whose weighing (``weighed``,
    whose flow scales before and after are the cycle's and the next one's) found a volume
    more than :data:`MAX_VOLUME_MISS` times off its prediction; ``volume`` takes the weighed
    miss out of the width's and refuses a cycle without a usable weighing. The record's
    scales are the stacking scales planned with, this cycle's and the next one's."""
    from ka.curves import volume_per_length_at

    form = _width_form(form)
    flow_now, flow_next = (weighed.scale_before, weighed.scale_after) if form == "speed" else (1.0, 1.0)
    scale_before = filt.scale * flow_now
    lam = lambda w: float(volume_per_length_at(w, widths_mm, stacking_ml_cm, extrapolate=True))  # noqa: E731
    finite = all(math.isfinite(w) and w > 0 for w in (planned_width_mm, read_width_mm))
    miss = weighed.measured_ml / weighed.predicted_ml if weighed.used and weighed.predicted_ml > 0 else math.nan
    if not finite:
        used, reason = filt.update_log(math.nan, math.nan, "no width read")
    elif form == "volume" and not math.isfinite(miss):
        used, reason = filt.update_log(math.nan, math.nan, "no usable weighing to say what was laid")
    elif form != "volume" and math.isfinite(miss) and not 1.0 / MAX_VOLUME_MISS <= miss <= MAX_VOLUME_MISS:
        used, reason = filt.update_log(math.nan, math.nan, f"the cycle let out {miss:.2f} of its predicted volume")
    elif not (lam(planned_width_mm) > 0 and lam(read_width_mm) > 0):
        used, reason = filt.update_log(math.nan, math.nan, "the width read lies off the stacking curve")
    else:
        # The curve's slope d log λ / d log w at the width read turns a width's relative
        # error into the log scale's.
        slope = (math.log(lam(1.05 * read_width_mm)) - math.log(lam(read_width_mm / 1.05))) / (2 * math.log(1.05))
        z = filt.log_scale + math.log(lam(planned_width_mm)) - math.log(lam(read_width_mm))
        var = (slope * WIDTH_READ_REL_SD) ** 2
        if form == "volume":
            z += math.log(miss)
            var += (weighed.measured_sd_ml / weighed.measured_ml) ** 2
        used, reason = filt.update_log(z, var, "width read")
    return WidthUpdate(
        cycle, sauce, planned_width_mm, read_width_mm, scale_before, filt.scale * flow_next, used, reason
    )


def new_width_filter(flow_scale: float, form: str | None = None) -> ScaleFilter:
    """A sauce's width filter at its prior (:data:`STACKING_PRIOR_LOG_SD`), made when its first
    widths are read: its cycles so far were planned with the stacking curve as predicted, so
    in the ``speed`` form it starts at 1 / the flow scale they were planned with."""
    filt = ScaleFilter(log_var=STACKING_PRIOR_LOG_SD**2, drift_log_sd=STACKING_DRIFT_LOG_SD_PER_CYCLE)
    if _width_form(form) == "speed":
        filt.log_scale = -math.log(flow_scale)
    return filt


def planned_stacking_scale(
    width_filt: ScaleFilter | None, flow_filt: ScaleFilter | TrendScaleFilter | None, form: str | None = None
) -> float:
    """The factor the next cycles' stacking curve is planned with: 1 before any widths are
    read; the width filter's (``line``, ``volume``), or times the flow filter's (``speed``)."""
    if width_filt is None:
        return 1.0
    flow = flow_filt.scale if _width_form(form) == "speed" and flow_filt is not None else 1.0
    return width_filt.scale * flow


def _foot_on(xy_mm: np.ndarray, point_mm: np.ndarray) -> tuple[int, np.ndarray]:
    """The point of polyline ``xy_mm`` [P, 2] nearest ``point_mm`` [2] (plate mm): the index
    of its segment and the point [2]."""
    a, b = xy_mm[:-1], xy_mm[1:]
    d = b - a
    t = np.clip(np.einsum("ij,ij->i", point_mm - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0.0, 1.0)
    foot = a + t[:, None] * d
    k = int(np.argmin(np.linalg.norm(foot - point_mm, axis=1)))
    return k, foot[k]


def _length_mm(xy_mm: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(xy_mm, axis=0), axis=1)))


def arc_position_mm(drawing: Drawing, source_stroke: int, xy_mm: np.ndarray) -> float:
    """How far along drawing stroke ``source_stroke`` the point of it nearest ``xy_mm``
    (plate mm) lies, mm: where a cycle that starts or ends there is on its stroke."""
    xy = np.asarray(drawing.strokes[source_stroke].xy_mm, float)
    k, foot = _foot_on(xy, np.asarray(xy_mm, float))
    return _length_mm(xy[: k + 1]) + float(np.linalg.norm(foot - xy[k]))


def drawing_between(
    drawing: Drawing,
    source_stroke: int,
    start_xy_mm: np.ndarray,
    end: tuple[int, np.ndarray] | None = None,
) -> tuple[Drawing, int]:
    """The part of ``drawing`` from ``start_xy_mm`` (plate mm) on drawing stroke
    ``source_stroke`` — the point of that stroke nearest it — up to ``end`` (drawing stroke,
    point: the same on that stroke, which must come later), or to the drawing's end; and the
    index in ``drawing`` of the part's first stroke. What is left of the first stroke (or
    kept of the last) is left out when shorter than :data:`MIN_REST_MM`: no line.

    The rest of a drawing when the next cycle starts at a point, and the stretch between two
    cycles of an earlier plan (``run.adaptation``)."""
    last = len(drawing.strokes) - 1 if end is None else end[0]
    pieces: list[tuple[int, DrawingStroke]] = []
    for i in range(source_stroke, last + 1):
        stroke = drawing.strokes[i]
        starts, ends = i == source_stroke, end is not None and i == end[0]
        if not (starts or ends):
            pieces.append((i, stroke))
            continue
        xy = np.asarray(stroke.xy_mm, float)
        if starts:
            k, foot = _foot_on(xy, np.asarray(start_xy_mm, float))
            xy = np.concatenate([foot[None], xy[k + 1 :]])
        if ends:
            k, foot = _foot_on(xy, np.asarray(end[1], float))  # type: ignore[index]
            xy = np.concatenate([xy[: k + 1], foot[None]])
        if _length_mm(xy) >= MIN_REST_MM:
            pieces.append((i, dataclasses.replace(stroke, xy_mm=xy)))
    first = pieces[0][0] if pieces else last + 1
    return Drawing(tuple(p for _, p in pieces)), first
