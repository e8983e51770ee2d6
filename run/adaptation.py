"""Adapting the plan between squeeze cycles (``run.draw --adapt``, issue 15 §2).

Before a bottle's first cycle and after each of its cycles the arm holds still anyway: the
cell weighs the bottle at rest (``weigh_at_rest``: the wrist F/T averaged over
:data:`WEIGH_HOLD_S`), the difference is the volume that came out, and a
:class:`ka.adapt.ScaleFilter` per sauce turns it into the sauce's flow scale. The fill
is what the weighing says is left. Then the next :data:`REPLAN_CYCLES` cycles are planned
again with the scaled flow at that fill — each as a plan of the whole rest would have it —
joined to the rest of the plan before by the stretch between, and the whole checked by the
same safety checks as the first plan; so every cycle is planned again before it is drawn,
and an update costs the same on a long drawing as on a short one.

With ``--read-widths`` the widths a cycle drew are read too (``Cell.measure_widths_mm``: a
camera, or the operator on the real cell), along the middle of its path as a stream's label
is (``ka.curves.STREAM_LABEL_SPAN``), and a second filter per sauce turns them into the
sauce's stacking scale (``ka.adapt.width_update``): a weighing tells how much came out, never
how wide a bead of it spreads, nor how much of it the line's middle got.

Every cycle's predicted and weighed volumes and the update are kept in the run record
(``adaptation.json``: ``cycles``, and ``widths`` when they are read); ``plan.json`` is always
the plan being drawn (the first one stays as ``plans/initial.json``), so ``--resume`` draws
what was planned last: its next cycles as the last update planned them, the later ones as
an earlier one did.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from ka.adapt import (
    MIN_REST_MM,
    CycleUpdate,
    ScaleFilter,
    TrendScaleFilter,
    WidthUpdate,
    arc_position_mm,
    cycle_update,
    drawing_between,
    new_filter,
    new_width_filter,
    planned_stacking_scale,
    width_update,
)
from ka.cell import Cell, Weighing
from ka.cellconfig import CellConfig
from ka.curves import STREAM_LABEL_SPAN, path_share
from ka.drawing import Drawing, DrawingStroke
from ka.paths import arc_length_mm
from ka.plan import Plan, PlannedStroke
from ka.planner import SauceCurves, assemble_plan, plan_drawing, plan_drawing_ahead
from run.record import RunRecord
from run.safety import Reachable, require_safe

if TYPE_CHECKING:
    from run.runner import DrawRequest, ExploredSauce

# How long the F/T is averaged for each weighing, s: with the simulated cell's sensor (0.1 N
# noise per 500 Hz reading) a 1 s mean has a standard error of about 0.5 g, below the drift
# between two weighings (bench/adapt_bench.py measures what the estimate then reaches).
WEIGH_HOLD_S = 1.0
# How many cycles ahead an update plans again (run.adaptation.Adapter._replanned_from): the
# next one, which is drawn with it, and two more, so that a sauce that will not reach far
# enough is refused a couple of cycles ahead rather than at the last moment. Later cycles are
# planned again when they come this near.
REPLAN_CYCLES = 3


class AdaptationError(RuntimeError):
    """A cell that cannot weigh at rest was asked to adapt."""


def weighing_refusal(cell: Cell) -> str | None:
    """Why ``cell`` cannot adapt — it offers no ``weigh_at_rest(hold_s) -> Weighing``
    (docs/cell.md) — or None when it can."""
    if callable(getattr(cell, "weigh_at_rest", None)):
        return None
    return (
        f"--adapt needs a cell that weighs the bottle at rest (weigh_at_rest, docs/cell.md); "
        f"{type(cell).__name__} does not: draw without --adapt"
    )


def table_flow(fills_ml: np.ndarray, flows_ml_s: np.ndarray) -> Callable[[float], np.ndarray]:
    """The flow at a fill read from a table of the model's flows at ``fills_ml`` [K]
    (increasing, ml) ``flows_ml_s`` [K, T], linear between rows and held beyond them: the
    model's flow changes smoothly with the fill, and re-planning the rest of a drawing then
    runs without the model (``runner.flow_table`` makes the table)."""
    fills = np.asarray(fills_ml, float)
    flows = np.asarray(flows_ml_s, float)

    def flow(fill_ml: float) -> np.ndarray:
        j = int(np.clip(np.searchsorted(fills, fill_ml) - 1, 0, fills.size - 2))
        w = float(np.clip((fill_ml - fills[j]) / max(fills[j + 1] - fills[j], 1e-9), 0.0, 1.0))
        return (1.0 - w) * flows[j] + w * flows[j + 1]

    return flow


def request_drawing(request: DrawRequest, plan: Plan) -> Drawing:
    """The request's drawing as planned: its own, or the straight line from the first
    cycle's start to the last one's end."""
    if request.drawing is not None:
        return request.drawing
    first, last = plan.strokes[0], plan.strokes[-1]
    xy = np.array([[first.x_mm[0], first.y_mm[0]], [last.x_mm[-1], last.y_mm[-1]]])
    return Drawing((DrawingStroke(xy, first.sauce, request.width_mm),))


def _squeezed_ml(stroke: PlannedStroke) -> float:
    """The volume a cycle's schedule expects out over the whole squeeze, ml (its flow
    integrated over its clock)."""
    if stroke.flow_ml_s is None:
        return float("nan")
    return float(np.trapezoid(np.asarray(stroke.flow_ml_s, float), np.asarray(stroke.t_s, float)))


@dataclasses.dataclass
class Adapter:
    """One run's adaptation state: per sauce its filter, its density (the one the scale
    turns into volume), the last weighing and how the flow is predicted at a fill.

    Attributes:
      cell, cfg, request, record: the run's.
      flow_for_fill: per sauce, the model's flow at a fill (``runner.flow_for_fill``), ml/s
        on the plan's flow grid.
      curves: per sauce, the curves the first plan used (the flow is replaced).
      density_g_ml: per sauce, the density its weighings are turned into volumes with, g/ml.
      reachable: the arm's reachability check for the re-planned plans.
      model_density_g_ml: per sauce, the model's own density estimate, g/ml (missing: the
        same as ``density_g_ml``): the fill the model's flow is read at is counted with it
        (:meth:`model_fill_ml`).
    """

    cell: Cell
    cfg: CellConfig
    request: DrawRequest
    record: RunRecord
    flow_for_fill: Mapping[str, Callable[[float], np.ndarray]]
    curves: Mapping[str, SauceCurves]
    density_g_ml: Mapping[str, float]
    reachable: Reachable | None = None
    model_density_g_ml: Mapping[str, float] = dataclasses.field(default_factory=dict)
    filters: dict[str, ScaleFilter | TrendScaleFilter] = dataclasses.field(default_factory=dict)
    stacking: dict[str, ScaleFilter] = dataclasses.field(default_factory=dict)
    last: dict[str, Weighing] = dataclasses.field(default_factory=dict)
    fill_ml: dict[str, float] = dataclasses.field(default_factory=dict)
    # Per sauce, the log of the model's full squeeze at its last cycle's fill (log ml).
    model_log_volume: dict[str, float] = dataclasses.field(default_factory=dict)
    updates: list[CycleUpdate] = dataclasses.field(default_factory=list)
    width_updates: list[WidthUpdate] = dataclasses.field(default_factory=list)

    @classmethod
    def for_run(
        cls,
        cell: Cell,
        cfg: CellConfig,
        request: DrawRequest,
        record: RunRecord,
        explored: Mapping[str, ExploredSauce],
        flow_for_fill: Mapping[str, Callable[[float], np.ndarray] | None],
        density_g_ml: Mapping[str, float | None],
        reachable: Reachable | None,
    ) -> Adapter:
        """The adapter of a run, or AdaptationError when the cell cannot weigh at rest or a
        sauce has no density or fill tracking (nothing to turn a weight into a volume)."""
        refusal = weighing_refusal(cell)
        if refusal is not None:
            raise AdaptationError(refusal)
        flows, rho = {}, {}
        for name in explored:
            f, d = flow_for_fill.get(name), density_g_ml.get(name)
            if f is None or d is None or not np.isfinite(d) or d <= 0:
                raise AdaptationError(
                    f"{name}: adapting needs the sauce's density and fill tracking, which this model does not "
                    f"give; draw without --adapt or use a greybox model"
                )
            flows[name], rho[name] = f, float(d)
        own = {k: float(s.prediction.properties.get("density_g_ml") or rho[k]) for k, s in explored.items()}
        curves = {k: s.curves for k, s in explored.items()}
        return cls(cell, cfg, request, record, flows, curves, rho, reachable, model_density_g_ml=own)

    def weigh(self, sauce: str) -> Weighing:
        w = self.cell.weigh_at_rest(WEIGH_HOLD_S)  # type: ignore[attr-defined]
        self.last[sauce] = w
        return w

    def model_fill_ml(self, sauce: str, fill_ml: float) -> float:
        """``fill_ml`` (the liquid's mass over ``density_g_ml``) as the model counts the fill,
        ml: the same mass over its own density estimate. The model was fitted with every
        bottle's fill counted so, and its flow follows that fill, not the true one, where its
        density is off: planned at the true fill, the first cycles of the adapt bench's five
        train sauces came out 68.6 % off on average against 30.6 % at the model's own fill
        (bench/adapt_bench.py, their open-loop and adapted cycle 1 before this was so)."""
        return fill_ml * self.density_g_ml[sauce] / self.model_density_g_ml.get(sauce, self.density_g_ml[sauce])

    def start(self, sauce: str, i: int, plan: Plan) -> Plan:
        """Weigh a bottle before its first cycle ``i`` of ``plan`` (or after it was put back)
        and return the plan with cycle ``i`` and the rest planned again at the weighed fill
        (``plan`` itself when the weighing is not usable): the first plan is made at the
        fill of the exploration's weighing (or the fill a resumed bottle was assumed to
        have), and a cycle drawn at a wrong fill squeezes out another volume than predicted
        for a reason that is not the flow scale's; the filter would take the miss for one."""
        w = self.weigh(sauce)
        self.filters.setdefault(sauce, new_filter())
        self.record.log(f"{sauce}: weighed {w.mass_g:.1f} ± {w.sem_g:.1f} g at rest before drawing")
        if not w.usable:
            return plan
        self.fill_ml[sauce] = (w.mass_g - self.cell.bottle.mass_empty_g) / self.density_g_ml[sauce]
        return self._replanned_from(i, plan)

    def after_cycle(self, i: int, plan: Plan) -> Plan:
        """Weigh after cycle ``i`` of ``plan``, update its sauce, and return the plan with the
        cycles after ``i`` planned again (checked by the safety checks; ``plan`` itself when
        none are left)."""
        stroke = plan.strokes[i]
        sauce = stroke.sauce
        filt = self.filters.setdefault(sauce, new_filter())
        before = self.last.get(sauce, Weighing(float("nan"), float("nan"), 0))
        after = self.weigh(sauce)
        fill_before = stroke.fill_before_ml if stroke.fill_before_ml is not None else float("nan")
        log_volume = self._model_log_volume_ml(sauce, fill_before)
        previous = self.model_log_volume.get(sauce, log_volume)
        self.model_log_volume[sauce] = log_volume
        update = cycle_update(
            filt,
            i,
            sauce,
            _squeezed_ml(stroke),
            before,
            after,
            self.density_g_ml[sauce],
            self.cell.bottle.mass_empty_g,
            self.fill_ml.get(sauce, fill_before),
            log_volume - previous,
            log_volume,
        )
        self.updates.append(update)
        self.fill_ml[sauce] = update.fill_ml
        note = "" if update.used else f" (not used: {update.reason})"
        self.record.log(
            f"cycle {i}: weighed {update.measured_ml:.2f} ml out, {update.predicted_ml:.2f} ml predicted{note}; "
            f"{sauce} flow scale {update.scale_before:.3f} → {update.scale_after:.3f}, fill {update.fill_ml:.0f} ml"
        )
        doc: dict[str, list] = {"cycles": [u.to_json() for u in self.updates]}
        if self.request.read_widths:
            widths = self._widths_update(i, stroke, update)
            self.width_updates.append(widths)
            doc["widths"] = [u.to_json() for u in self.width_updates]
            note = "" if widths.used else f" (not used: {widths.reason})"
            self.record.log(
                f"cycle {i}: read {widths.read_width_mm:.1f} mm where {widths.planned_width_mm:.1f} mm was planned{note}; "
                f"{sauce} stacking scale {widths.scale_before:.3f} → {widths.scale_after:.3f}"
            )
        self.record.write_json("adaptation.json", doc)
        if i + 1 >= len(plan.strokes):
            return plan
        return self._replanned_from(i + 1, plan)

    def _model_log_volume_ml(self, sauce: str, fill_ml: float) -> float:
        """The log of the volume the model (scale 1) squeezes out over a whole squeeze at the
        plan's ``fill_ml`` (the model's count), log ml; NaN where it cannot say."""
        if not math.isfinite(fill_ml):
            return math.nan
        return _log_volume_ml(np.asarray(self.flow_for_fill[sauce](fill_ml), float), self.curves[sauce].flow_t_s)

    def _widths_update(self, i: int, stroke: PlannedStroke, weighed: CycleUpdate) -> WidthUpdate:
        """Read the widths cycle ``i`` (``stroke``) drew and update its sauce's stacking scale."""
        if stroke.sauce not in self.stacking:
            self.stacking[stroke.sauce] = new_width_filter(weighed.scale_before)
        filt = self.stacking[stroke.sauce]
        try:
            planned_mm, read_mm = self._mean_widths_mm(stroke)
        except ValueError as exc:  # nothing readable (a fault of the cell aborts the run instead)
            self.record.log(f"cycle {i}: no widths read: {exc}")
            planned_mm = read_mm = float("nan")
        base = self.curves[stroke.sauce]
        return width_update(filt, i, stroke.sauce, base.widths_mm, base.stacking_ml_cm, planned_mm, read_mm, weighed)

    def _mean_widths_mm(self, stroke: PlannedStroke) -> tuple[float, float]:
        """(the width the plan expected, the width read), mm, each the mean over the middle of
        the cycle's path (``ka.curves.STREAM_LABEL_SPAN``: its ends are the start and stop)."""
        readings = np.asarray(self.cell.measure_widths_mm(stroke.motion()), float)  # one per mm of path
        s_mm = arc_length_mm(np.column_stack([stroke.x_mm, stroke.y_mm]))
        moving = np.concatenate([[True], np.diff(s_mm) > 0])  # where the path advances
        planned = np.interp(np.arange(readings.size), s_mm[moving], np.asarray(stroke.predicted_width_mm)[moving])
        middle = path_share(STREAM_LABEL_SPAN, readings.size)
        ok = np.isfinite(readings[middle]) & np.isfinite(planned[middle])
        if ok.sum() < 5:
            raise ValueError(f"{int(ok.sum())} widths read along the middle of a {readings.size} mm cycle")
        return float(np.mean(planned[middle][ok])), float(np.mean(readings[middle][ok]))

    def _replanned_from(self, k: int, plan: Plan) -> Plan:
        """``plan``'s first ``k`` cycles (drawn) and the rest of the drawing from cycle ``k``
        planned again with each sauce's scale and fill as they now stand: its next
        :data:`REPLAN_CYCLES` cycles, each exactly as a plan of the whole rest would have it,
        then the stretch up to the first later cycle of ``plan`` that starts beyond them
        (planned whole), then ``plan``'s cycles from there as they were. Every cycle is planned
        again before it is drawn, and an update costs a few cycles' planning, not the whole
        rest's (re-planning 200 cycles took up to 2.9 s: bench/adapt_bench.py, springback)."""
        nxt = plan.strokes[k]
        drawing = request_drawing(self.request, plan)
        rest, first = drawing_between(drawing, nxt.source_stroke, _start_xy(nxt))
        if not rest.strokes:  # what is left is a stub at the drawing's very end: draw it as planned
            return plan
        curves, flows = self._planning_curves({})
        ahead, complete = plan_drawing_ahead(
            rest,
            curves,
            self.cfg,
            max_cycles=REPLAN_CYCLES,
            width_mm=self.request.width_mm,
            flow_for_fill=flows,
            allow_extrapolation=self.request.allow_extrapolation,
            sample_hz=plan.sample_hz,
        )
        ahead = [dataclasses.replace(s, source_stroke=s.source_stroke + first) for s in ahead]
        bridge: list[PlannedStroke] = []
        kept: tuple[PlannedStroke, ...] = ()
        if not complete:
            end = ahead[-1]
            end_xy = np.array([end.x_mm[-1], end.y_mm[-1]])
            b = _first_cycle_beyond(drawing, plan.strokes, k + 1, end.source_stroke, end_xy)
            upto = None if b is None else (plan.strokes[b].source_stroke, _start_xy(plan.strokes[b]))
            stretch, offset = drawing_between(drawing, end.source_stroke, end_xy, upto)
            if stretch.strokes:
                curves, flows = self._planning_curves(_fills_after(ahead))
                bridge = [
                    dataclasses.replace(s, source_stroke=s.source_stroke + offset)
                    for s in plan_drawing(
                        stretch,
                        curves,
                        self.cfg,
                        width_mm=self.request.width_mm,
                        flow_for_fill=flows,
                        allow_extrapolation=self.request.allow_extrapolation,
                        sample_hz=plan.sample_hz,
                    ).strokes
                ]
            kept = plan.strokes[b:] if b is not None else ()
        combined = assemble_plan(_numbered([*plan.strokes[:k], *ahead, *bridge, *kept]), self.cfg, plan.sample_hz)
        require_safe(combined, self.cfg, self.reachable)
        self._keep(k, combined, len(ahead) + len(bridge))
        return combined

    def _planning_curves(
        self, model_fill_ml: Mapping[str, float]
    ) -> tuple[dict[str, SauceCurves], dict[str, Callable[[float], np.ndarray]]]:
        """Each sauce's curves to plan with — the flow at its scale (1: not drawn yet, as
        predicted) and at ``model_fill_ml`` (the model's count; missing: the fill weighed
        last, else the first plan's), the stacking curve at the scale its widths read say —
        and its scaled flow at a fill."""
        curves: dict[str, SauceCurves] = {}
        flows: dict[str, Callable[[float], np.ndarray]] = {}
        t_s = {name: np.asarray(c.flow_t_s, float) for name, c in self.curves.items()}
        for name, base in self.flow_for_fill.items():
            filt = self.filters.get(name)  # none: not drawn yet, as predicted
            weighed = self.fill_ml.get(name)
            fill = model_fill_ml.get(name)
            if fill is None:
                fill = self.model_fill_ml(name, weighed) if weighed is not None else self.curves[name].fill_ml
            fill = float("nan") if fill is None else fill

            def scaled(fill_ml: float, base=base, filt=filt, t_s=t_s[name]) -> np.ndarray:
                flow = np.asarray(base(fill_ml), float)
                if isinstance(filt, TrendScaleFilter):  # the scale at this fill
                    return filt.scale_at(_log_volume_ml(flow, t_s)) * flow
                return (1.0 if filt is None else filt.scale) * flow

            curves[name] = self.curves[name].with_flow(scaled(fill), fill)
            if name in self.stacking:  # the widths read so far
                factor = planned_stacking_scale(self.stacking[name], self.filters.get(name))
                curves[name] = curves[name].with_stacking_scale(factor)
            flows[name] = scaled
        return curves, flows

    def _keep(self, k: int, plan: Plan, planned: int) -> None:
        """``plan.json`` becomes ``plan`` (the first plan kept once as ``plans/initial.json``;
        what each cycle commanded is in ``cycles/`` already). Written compact: a plan of a
        whole drawing is megabytes of JSON, and indenting it doubles the time the arm waits."""
        from ka.plan import write_plan

        folder = self.record.path / "plans"
        folder.mkdir(exist_ok=True)
        initial = folder / "initial.json"
        if not initial.exists():
            initial.write_bytes((self.record.path / "plan.json").read_bytes())
        write_plan(plan, self.record.path / "plan.json", overwrite=True)
        left = len(plan.strokes) - k
        self.record.log(
            f"from cycle {k}: {planned} cycle(s) planned again, {left - planned} as planned before; {left} left"
        )


def _log_volume_ml(flow_ml_s: np.ndarray, flow_t_s: np.ndarray) -> float:
    """The log of a flow curve's volume over the squeeze (knots ``flow_t_s`` s, ``flow_ml_s``
    ml/s, the trapezoid rule), log ml; NaN where nothing flows."""
    volume = float(np.trapezoid(flow_ml_s, np.asarray(flow_t_s, float)))
    return math.log(volume) if volume > 0 else math.nan


def _start_xy(stroke: PlannedStroke) -> np.ndarray:
    return np.array([stroke.x_mm[0], stroke.y_mm[0]])


def _first_cycle_beyond(
    drawing: Drawing, strokes: Sequence[PlannedStroke], start: int, source_stroke: int, xy_mm: np.ndarray
) -> int | None:
    """The index of the first of ``strokes`` from ``start`` on that begins beyond the point
    ``xy_mm`` of drawing stroke ``source_stroke`` — on a later stroke, or at least
    :data:`ka.adapt.MIN_REST_MM` further along the same one (so the stretch between is a
    line) — or None when none does."""
    at = arc_position_mm(drawing, source_stroke, xy_mm)
    for i in range(start, len(strokes)):
        s = strokes[i]
        if s.source_stroke > source_stroke or (
            s.source_stroke == source_stroke
            and arc_position_mm(drawing, source_stroke, _start_xy(s)) >= at + MIN_REST_MM
        ):
            return i
    return None


def _fills_after(cycles: Sequence[PlannedStroke]) -> dict[str, float]:
    """Each sauce's fill after the last of ``cycles`` that squeezes it, ml (the planner's count)."""
    fills = {}
    for s in cycles:
        if s.fill_before_ml is not None and s.dispensed_ml is not None:
            fills[s.sauce] = s.fill_before_ml - s.dispensed_ml
    return fills


def _numbered(strokes: Sequence[PlannedStroke]) -> list[PlannedStroke]:
    """``strokes`` with each one's ``part`` its place among the cycles of its drawing stroke."""
    seen: dict[int, int] = {}
    out = []
    for s in strokes:
        part = seen.get(s.source_stroke, 0)
        seen[s.source_stroke] = part + 1
        out.append(s if s.part == part else dataclasses.replace(s, part=part))
    return out
