"""The plan, ``ka.plan/1`` (``DATA_FORMAT.md`` §3): its records, their JSON and the plan file.

A :class:`Plan` is what the cell executes for one drawing: one :class:`PlannedStroke` per
squeeze cycle, on the plan clock, and a :class:`Travel` move (lift, move, lower) between
consecutive cycles. :func:`write_plan` writes a plan atomically and never over an existing
file unless asked; :func:`read_plan` validates a plan file (a hand-edited one included)
and raises :class:`PlanError` naming the first problem. ``ka.planner`` makes plans;
``run.safety`` checks them before anything moves.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ka.cell import Motion
from ka.files import atomic_write

PLAN_FORMAT = "ka.plan/1"
# Decimals kept in plan JSON: 1 µm, 1 µs, 0.001 mm/s are far below any cell's resolution.
_JSON_DECIMALS = 6


class PlanError(ValueError):
    """Input the planner cannot turn into a safe plan; the message names the problem and the fix."""


def _array(doc: dict, key: str, where: str, size: int | None = None) -> np.ndarray:
    """``doc[key]`` as a finite 1-D float64 array, of ``size`` samples when given. [size]"""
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


def _optional_number(doc: dict, key: str, where: str) -> float | None:
    """``doc[key]`` as a float, None when absent or null; anything but a number is refused."""
    value = doc.get(key)
    if value is not None and (
        isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
    ):
        raise PlanError(f"{where}: '{key}' must be a finite number")
    return None if value is None else float(value)


def _round(arr: np.ndarray, *, as_array: bool = False) -> list[float] | np.ndarray:
    """``arr`` rounded to :data:`_JSON_DECIMALS` decimals, as a JSON list (or, ``as_array``,
    as the float64 array that orjson's numpy option writes to the same bytes, 2.4× faster
    than through a list: :func:`plan_json_bytes`)."""
    rounded = np.round(np.asarray(arr, float), _JSON_DECIMALS)
    return rounded if as_array else rounded.tolist()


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
      predicted_width_band_mm: (low, high), mm, the band of the width this cycle lays
        within the model's uncertainty bands (``ka.uncertainty.width_band_mm``); None for a
        model without bands. JSON: the optional ``predicted_width_band_mm: [low, high]``.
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
    predicted_width_band_mm: tuple[float, float] | None = None

    def motion(self) -> Motion:
        """What ``Cell.squeeze`` executes: path and finger separation on the plan clock."""
        return Motion(self.t_s, self.x_mm, self.y_mm, self.z_mm, gripper_mm=self.gripper_mm)

    @property
    def length_mm(self) -> float:
        """Path length drawn, mm."""
        return float(np.sum(np.hypot(np.diff(self.x_mm), np.diff(self.y_mm))))

    def to_json(self, *, arrays: bool = False) -> dict:
        """The ``strokes`` entry; ``arrays``: its sample lists as numpy arrays (for orjson)."""
        doc: dict[str, Any] = {"sauce": self.sauce, "target_width_mm": float(self.target_width_mm)}
        for key in ("t_s", "x_mm", "y_mm", "speed_mm_s", "gripper_mm", "z_mm"):
            doc[key] = _round(getattr(self, key), as_array=arrays)
        if np.all(np.isfinite(self.predicted_width_mm)):
            doc["predicted_width_mm"] = _round(self.predicted_width_mm, as_array=arrays)
        if self.flow_ml_s is not None:
            doc["flow_ml_s"] = _round(self.flow_ml_s, as_array=arrays)
        if self.predicted_width_band_mm is not None:
            doc["predicted_width_band_mm"] = _round(np.asarray(self.predicted_width_band_mm))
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
        """Stroke ``index`` of a plan on a ``sample_hz`` clock, validated; ``where`` prefixes errors."""
        if not isinstance(doc, dict):
            raise PlanError(f"{where}: a stroke must be a JSON object")
        sauce = doc.get("sauce")
        if not isinstance(sauce, str) or not sauce:
            raise PlanError(f"{where}: 'sauce' must be a non-empty string")
        width = doc.get("target_width_mm")
        if isinstance(width, bool) or not isinstance(width, (int, float)) or not (math.isfinite(width) and width > 0):
            raise PlanError(f"{where}: 'target_width_mm' must be a positive number")
        t = _array(doc, "t_s", where)
        if t.size < 2 or np.any(np.diff(t) <= 0) or t[0] < 0:
            raise PlanError(f"{where}: 't_s' must have >= 2 samples, start at >= 0 and increase strictly")
        if np.max(np.abs(np.diff(t) - 1.0 / sample_hz)) > 1e-4 / sample_hz + 1e-6:
            raise PlanError(f"{where}: 't_s' is not on the plan clock of {sample_hz:g} Hz")
        x, y, speed, gripper = (_array(doc, k, where, t.size) for k in ("x_mm", "y_mm", "speed_mm_s", "gripper_mm"))
        # z_mm is optional in ka.plan/1: a plan without it reads with unknown (NaN) heights,
        # which previews fine and which run.safety refuses to execute.
        z = _array(doc, "z_mm", where, t.size) if "z_mm" in doc else np.full(t.size, np.nan)
        widths = (
            _array(doc, "predicted_width_mm", where, t.size) if "predicted_width_mm" in doc else np.full(t.size, np.nan)
        )
        flow = _array(doc, "flow_ml_s", where, t.size) if "flow_ml_s" in doc else None
        band = _width_band(doc, where)
        warnings = doc.get("warnings", [])
        if not isinstance(warnings, list) or not all(isinstance(w, str) for w in warnings):
            raise PlanError(f"{where}: 'warnings' must be a list of strings")
        fill, dispensed, t_start, t_stop = (
            _optional_number(doc, k, where) for k in ("fill_before_ml", "dispensed_ml", "t_start_s", "t_stop_s")
        )
        source, part = doc.get("source_stroke", index), doc.get("part", 0)
        if any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in (source, part)):
            raise PlanError(f"{where}: 'source_stroke' and 'part' must be non-negative integers")
        return cls(
            sauce=sauce,
            target_width_mm=float(width),
            t_s=t,
            x_mm=x,
            y_mm=y,
            z_mm=z,
            speed_mm_s=speed,
            gripper_mm=gripper,
            predicted_width_mm=widths,
            warnings=tuple(warnings),
            source_stroke=source,
            part=part,
            fill_before_ml=fill,
            dispensed_ml=dispensed,
            t_start_s=t_start,
            t_stop_s=t_stop,
            flow_ml_s=flow,
            predicted_width_band_mm=band,
        )


def _width_band(doc: dict, where: str) -> tuple[float, float] | None:
    """The optional ``predicted_width_band_mm: [low, high]`` of a stroke, mm (0 <= low <= high)."""
    if "predicted_width_band_mm" not in doc:
        return None
    value = doc["predicted_width_band_mm"]
    if not isinstance(value, list) or len(value) != 2:
        raise PlanError(f"{where}: 'predicted_width_band_mm' must be a list [low, high] of two widths in mm")
    low, high = _array(doc, "predicted_width_band_mm", where)
    if not 0.0 <= low <= high:
        raise PlanError(
            f"{where}: 'predicted_width_band_mm' [{low:g}, {high:g}] must satisfy 0 <= low <= high; "
            f"plan again or remove the key"
        )
    return float(low), float(high)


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

    def to_json(self, *, arrays: bool = False) -> dict:
        """The ``ka.plan/1`` document (DATA_FORMAT.md §3) with the optional keys filled;
        ``arrays``: the strokes' sample lists as numpy arrays (for orjson)."""
        return {
            "format": PLAN_FORMAT,
            "sample_hz": float(self.sample_hz),
            "strokes": [s.to_json(arrays=arrays) for s in self.strokes],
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
    if path.is_dir():
        raise PlanError(f"{path} is a directory; give --out the name of a plan file, e.g. {path / 'plan.json'}")
    if path.exists() and not overwrite:
        raise PlanError(f"{path} exists; pass --overwrite to replace it or choose another --out")
    text = plan_json_bytes(plan)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(text)

    atomic_write(path, write)


def plan_json_bytes(plan: Plan) -> bytes:
    """``plan`` as ``ka.plan/1`` JSON (UTF-8, compact). orjson writes a non-finite number as
    null, which no reader takes for a number: such a plan is refused here instead."""
    import orjson

    if not math.isfinite(plan.sample_hz):
        raise PlanError("plan: 'sample_hz' is not finite; the plan cannot be written")
    items: list[tuple[str, int, PlannedStroke | Travel]] = [
        *(("stroke", i, s) for i, s in enumerate(plan.strokes)),
        *(("travel", i, m) for i, m in enumerate(plan.travel)),
    ]
    for what, i, item in items:
        for field in dataclasses.fields(item):
            value = getattr(item, field.name)
            if field.name == "predicted_width_mm" or isinstance(value, str) or value is None:
                continue  # predicted_width_mm: NaN means unknown, and is left out
            arr = np.asarray(value)
            if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
                raise PlanError(f"plan {what} {i}: '{field.name}' is not finite; the plan cannot be written")
    return orjson.dumps(plan.to_json(arrays=True), option=orjson.OPT_SERIALIZE_NUMPY)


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
