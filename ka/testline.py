"""The test line of a calibration (issue 15 §1): one line drawn and read so that the sauce's
predicted stacking curve passes through what the plate shows.

A squeeze over the scale measures the flow, never a bead; a line on the plate does. After
the calibration squeeze, one 10 cm line at :data:`TEST_LINE_WIDTH_MM` is planned with the
calibrated curves and drawn on a clean plate standing on the scale (as ``run.collect``'s stacking
streams are), and its width is read along it (``Cell.measure_widths_mm``: a camera or an
operator). Its label (:class:`CalibrationLine`) is the width read along its middle and the volume per
length that made it: the mass the scale saw land over the whole line (``landed``), that mass
shared out along the line by the widths read, the middle's share (``middle``,
``ka.curves.middle_volume_per_length``), or the plan's (``planned``); the stacking curve is
then scaled through that point (``ka.curves.stacking_through``). The widths along the line
also tell when the sauce came out (:func:`line_timing`): ``timed`` reads the line as
``middle`` does and plans with the flow delayed by that much (``ka.curves.delayed_flow``).

``run.draw --calibrate --test-line`` draws it on a cell (after the safety checks, like
every motion); ``fit.evaluate`` draws it on a copy of a simulated bottle to score it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ka.cell import Cell
from ka.curves import (
    delayed_flow,
    middle_volume_per_length,
    path_share,
    stream_label,
    volume_per_length_at,
)
from ka.dataset_records import Squeeze
from ka.paths import arc_length_mm
from ka.plan import Plan, PlannedStroke

if TYPE_CHECKING:  # the planner only where a line is planned
    from ka.cellconfig import CellConfig
    from ka.planner import SauceCurves

# Its target width, mm: chosen on held-out train liquids of every world among 8-17.5 mm
# (docs/model.md, "Which width"). A wide line lays more sauce, more slowly, so the scale
# reads its mass better; 12.5-17.5 mm were within 0.3 points of each other, 10 mm 2 points
# and 8 mm 9 points worse.
TEST_LINE_WIDTH_MM = 15.0
TEST_LINE_LENGTH_MM = 100.0
# Where its volume per length is read: the mass the scale saw land, its middle's share, the
# middle's share with the flow delayed as the line timed it, or the plan's.
TEST_LINE_FORMS = ("landed", "middle", "timed", "planned")
# The form run.draw uses: chosen on held-out train liquids of every world (docs/model.md, "What
# the scale's mass stands for"). The runner reads only a volume per length: 'timed' also moves
# the flow, which only fit.evaluate does (it drew worse there, so it was not wired in).
TEST_LINE_FORM = "landed"
# A line whose whole mass per length (landed) and middle's share (middle) differ by more than
# this ratio either way came out uneven (a flow early or late against the plan), and its
# landed label may mislead: sriracha's line in the adapt bench read 1.34 and drew the spiral
# 54-59 % off (docs/model.md, "What the scale's mass stands for"). The run says so.
UNEVEN_LINE_RATIO = 1.2
# The 'timed' form also reads when the sauce came out from the widths along the line
# (line_timing): the planned flow delayed by up to this much either way, s, in these steps, s.
# A line laid in the rapid close is drawn in about a second; a flow half a second off its
# timing would have laid most of it off the line.
FLOW_DELAY_LIMIT_S = 0.5
FLOW_DELAY_STEP_S = 0.01
# The share of the line whose widths time the flow: past the start blob, short of the stop's.
TIMING_SPAN = (0.1, 0.95)
# The flow is laid on a grid this much finer than the plan's samples, so that a fast nozzle
# (some 2 mm per plan sample) still puts volume into every 1 mm bin.
_LAY_SUBSAMPLES = 10


@dataclasses.dataclass(frozen=True)
class CalibrationLine:
    """One test line's label.

    Attributes:
      width_mm: its width read along the line (its middle), mm.
      landed_ml_cm: the volume per length the scale saw land, ml/cm.
      planned_ml_cm: the volume per length the plan laid it with, ml/cm (the curves' λ at
        the width the plan expected).
      target_width_mm: the width it was planned at, mm, or None where a record does not say
        (runs recorded before it was kept).
      middle_ml_cm: the landed volume's share that the line's middle holds by the widths
        read along it (``ka.curves.middle_volume_per_length``), ml/cm, or None where a
        record does not say (runs recorded before it was kept).
      flow_delay_s: how much later the sauce came out than the plan's flow said, s, as the
        widths along the line tell it (:func:`line_timing`), or None (as ``middle_ml_cm``).
    """

    width_mm: float
    landed_ml_cm: float
    planned_ml_cm: float
    target_width_mm: float | None = None
    middle_ml_cm: float | None = None
    flow_delay_s: float | None = None

    def volume_per_length_ml_cm(self, form: str) -> float:
        """The volume per length of ``form`` (one of :data:`TEST_LINE_FORMS`), ml/cm.
        Raises ValueError for an unknown form, or one a label (an older record) lacks."""
        if form not in TEST_LINE_FORMS:
            raise ValueError(f"test line form {form!r}: one of {', '.join(TEST_LINE_FORMS)}")
        value = {
            "landed": self.landed_ml_cm,
            "middle": self.middle_ml_cm,
            "timed": self.middle_ml_cm if self.flow_delay_s is not None else None,
            "planned": self.planned_ml_cm,
        }[form]
        if value is None:
            missing = "middle_ml_cm" + (" and flow_delay_s" if form == "timed" else "")
            raise ValueError(
                f"the test line's record has no {missing} (it was recorded before they were kept); "
                "draw the test line again"
            )
        return value

    def uneven_note(self, sauce: str) -> str | None:
        """A warning for ``sauce``'s summary where the line came out uneven (its landed and
        middle readings :data:`UNEVEN_LINE_RATIO` or more apart), else None."""
        middle = self.middle_ml_cm
        if middle is None or not middle > 0 or not self.landed_ml_cm > 0:
            return None
        ratio = self.landed_ml_cm / middle
        if 1.0 / UNEVEN_LINE_RATIO < ratio < UNEVEN_LINE_RATIO:
            return None
        return (
            f"warning: {sauce}'s test line came out uneven: its middle holds {middle:.3f} ml/cm of the "
            f"{self.landed_ml_cm:.3f} it laid over its length (the sauce came out earlier or later than "
            "planned), so its stacking factor may mislead; look at the line before you confirm"
        )

    def delay_for(self, form: str) -> float:
        """How much later than planned the sauce flows, as ``form`` reads the line, s: the
        line's timing for ``timed`` (which reads its volume per length as ``middle``), else 0
        (the other forms leave the flow as it is). Raises ValueError as
        :meth:`volume_per_length_ml_cm`."""
        self.volume_per_length_ml_cm(form)
        return float(self.flow_delay_s) if form == "timed" and self.flow_delay_s is not None else 0.0

    def to_json(self) -> dict[str, float]:
        return {k: round(float(v), 6) for k, v in dataclasses.asdict(self).items() if v is not None}


def read_test_line(path: Path) -> CalibrationLine:
    """The label a run recorded for its test line (``runs/<timestamp>/test_line_<sauce>.json``,
    written by ``run.draw --test-line``). Raises ValueError naming the problem and the fix."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(
            f"{path}: not a readable test line record ({exc}); give a run's test_line_<sauce>.json"
        ) from None
    fields = [f.name for f in dataclasses.fields(CalibrationLine) if f.default is dataclasses.MISSING]
    numbers = [_finite(doc.get(f)) for f in fields] if isinstance(doc, dict) else [None]
    if any(v is None for v in numbers):
        raise ValueError(
            f"{path}: a test line record needs finite numbers {', '.join(fields)}; give a run's test_line_<sauce>.json"
        )
    width_mm, landed_ml_cm, planned_ml_cm = (float(v) for v in numbers if v is not None)
    target, middle, delay = (_finite(doc.get(k)) for k in ("target_width_mm", "middle_ml_cm", "flow_delay_s"))
    return CalibrationLine(
        width_mm,
        landed_ml_cm,
        planned_ml_cm,
        target if target is not None and target > 0 else None,
        middle if middle is not None and middle >= 0 else None,
        delay,
    )


def _finite(value: Any) -> float | None:
    """``value`` as a float where it is a finite JSON number (not a bool), else None."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


def plan_test_line(
    curves: SauceCurves, cfg: CellConfig, sauce: str, width_mm: float = TEST_LINE_WIDTH_MM
) -> tuple[Plan, bool]:
    """The test line: a :data:`TEST_LINE_LENGTH_MM` line at ``width_mm`` planned with
    ``curves`` (``ka.planner.plan_line``), cut to its first squeeze cycle where it asks more
    sauce than one cycle lays (its label is read over the length drawn,
    ``ka.curves.stream_label``). Returns (that one-cycle plan; whether it was cut). Raises
    ``ka.plan.PlanError`` when the line cannot be planned."""
    from ka.planner import plan_line

    plan = plan_line(curves, cfg, length_mm=TEST_LINE_LENGTH_MM, width_mm=width_mm, sauce=sauce)
    return Plan(plan.sample_hz, plan.strokes[:1]), len(plan.strokes) > 1


def drawn_length_mm(t_s: np.ndarray, x_mm: np.ndarray, y_mm: np.ndarray, t_start_s: float, t_stop_s: float) -> float:
    """Path length between ``t_start_s`` and ``t_stop_s`` of a stroke sampled at ``t_s`` [P], mm."""
    t = np.concatenate([[t_start_s], t_s[(t_s > t_start_s) & (t_s < t_stop_s)], [t_stop_s]])
    return float(np.sum(np.hypot(np.diff(np.interp(t, t_s, x_mm)), np.diff(np.interp(t, t_s, y_mm)))))


@dataclasses.dataclass(frozen=True)
class LaidLine:
    """A test line as drawn: its label and what was measured (kept in the run record).

    Attributes:
      label: the line's :class:`CalibrationLine`.
      squeeze: the cycle's record (fingers, wrist force, scale).
      widths_mm: its width read along the path, one value per mm, mm. [L]
    """

    label: CalibrationLine
    squeeze: Squeeze
    widths_mm: np.ndarray


def lay_test_line(
    cell: Cell, stroke: PlannedStroke, widths_mm: np.ndarray, stacking_ml_cm: np.ndarray, density_g_ml: float
) -> LaidLine:
    """Draw the planned test ``stroke`` on ``cell`` (a clean plate on the scale) and label it.

    Args:
      cell: the cell, nozzle at the stroke's start height, plate clean and scale tared.
      stroke: the test line's one squeeze cycle (``ka.planner.plan_line``), safety-checked.
      widths_mm, stacking_ml_cm: the stacking curve it was planned with, mm and ml/cm. [W].
      density_g_ml: the sauce's density, g/ml (the scale weighs, the curve is a volume).
    Raises:
      ValueError: a stroke that does not say when it draws.
    """
    if stroke.t_start_s is None or stroke.t_stop_s is None:
        raise ValueError(f"{stroke.sauce}: the test line's plan does not say when it draws")
    motion = stroke.motion()
    record = cell.squeeze(motion)
    read_mm = np.asarray(cell.measure_widths_mm(motion), float)
    length = drawn_length_mm(stroke.t_s, stroke.x_mm, stroke.y_mm, stroke.t_start_s, stroke.t_stop_s)
    landed, width = stream_label(
        record.scale_t_s, record.scale_mass_g, stroke.t_start_s, stroke.t_stop_s, length, read_mm, density_g_ml
    )
    drawing = (stroke.t_s >= stroke.t_start_s) & (stroke.t_s <= stroke.t_stop_s)
    expected = stroke.predicted_width_mm[drawing]
    expected = expected[np.isfinite(expected)]
    planned_w = float(np.mean(expected)) if expected.size else stroke.target_width_mm
    planned = float(volume_per_length_at(planned_w, widths_mm, stacking_ml_cm, extrapolate=True))
    middle = middle_volume_per_length(landed, read_mm, widths_mm, stacking_ml_cm)
    # A plan read back without its flow cannot be timed; the other labels still stand.
    delay = None if stroke.flow_ml_s is None else line_timing(stroke, read_mm, widths_mm, stacking_ml_cm)
    label = CalibrationLine(width, landed, planned, stroke.target_width_mm, middle, delay)
    return LaidLine(label, record, read_mm)


def laid_profile_ml_cm(stroke: PlannedStroke, delay_s: float, n_mm: int) -> np.ndarray:
    """The volume per length ``stroke`` would lay along its path if the sauce flowed as its
    plan says but ``delay_s`` later (``ka.curves.delayed_flow``), one value per mm of path
    for the first ``n_mm`` mm, ml/cm: what leaves the nozzle from its leaving the start on,
    binned under the nozzle and averaged over one target width (a bead's width is set by
    the volume within about one width, as ``ka.planner.predicted_widths_mm`` reads it).
    Shape [n_mm]."""
    if stroke.flow_ml_s is None or stroke.t_start_s is None:
        raise ValueError(f"{stroke.sauce}: the test line's plan does not say its flow or when it draws")
    t = np.linspace(stroke.t_s[0], stroke.t_s[-1], _LAY_SUBSAMPLES * (stroke.t_s.size - 1) + 1)
    q = np.interp(t, stroke.t_s, delayed_flow(stroke.t_s, stroke.flow_ml_s, delay_s))
    s = np.interp(t, stroke.t_s, arc_length_mm(np.column_stack([stroke.x_mm, stroke.y_mm])))
    laid = t >= stroke.t_start_s
    dv = q * float(t[1] - t[0])
    per_mm = np.histogram(s[laid], bins=np.arange(n_mm + 1) - 0.5, weights=dv[laid])[0]
    k = max(1, int(round(stroke.target_width_mm)))
    window = np.convolve(np.pad(per_mm, k, mode="edge"), np.ones(k) / k, mode="same")[k:-k]
    return 10.0 * window


def line_timing(
    stroke: PlannedStroke,
    read_widths_mm: np.ndarray,
    widths_mm: np.ndarray,
    stacking_ml_cm: np.ndarray,
) -> float:
    """How much later than planned the sauce of a test line came out, s.

    A line laid while the flow rises or falls fast is thin where the flow came late and
    heavy where it caught up; its widths read along it tell the flow's timing. For each
    delay d of the planned flow (±:data:`FLOW_DELAY_LIMIT_S` in :data:`FLOW_DELAY_STEP_S`),
    the profile it would lay (:func:`laid_profile_ml_cm`) is set beside λ(w(s)), the volume
    per length each width read needs on the curve it was planned with. The flow's amount and
    the stacking curve's error are each one factor along the whole line, so the delay whose
    profile differs from λ(w(s)) by the most nearly constant factor (the least spread of
    their log ratio over :data:`TIMING_SPAN` of the line) is the line's timing. The scale is
    not needed: the widths' shape times the flow, the mass (``middle``) sets the amount.

    Args:
      stroke: the test line's planned cycle (its flow and when it draws).
      read_widths_mm: its width read along the path, one value per mm, mm. [L].
      widths_mm, stacking_ml_cm: the stacking curve it was planned with, mm and ml/cm. [W].
    Returns:
      the delay, s (0 where the plan lays nothing at any delay).
    """
    read = np.asarray(read_widths_mm, float)
    n = read.size
    need = np.maximum(volume_per_length_at(read, widths_mm, stacking_ml_cm, extrapolate=True), 1e-6)
    span = path_share(TIMING_SPAN, n)
    steps = int(round(FLOW_DELAY_LIMIT_S / FLOW_DELAY_STEP_S))
    best: tuple[float, float] | None = None
    for d in FLOW_DELAY_STEP_S * np.arange(-steps, steps + 1):
        laid = laid_profile_ml_cm(stroke, float(d), n)
        if not laid.sum() > 0:
            continue
        ratio = np.log(np.maximum(laid[span], 1e-6)) - np.log(need[span])
        spread = float(np.std(ratio))
        if best is None or spread < best[0] - 1e-12:
            best = (spread, float(d))
    return 0.0 if best is None else best[1]
