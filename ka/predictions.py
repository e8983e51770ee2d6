"""The predictions file, ``ka.predictions/1`` (``DATA_FORMAT.md`` §2): its reader.

``python -m fit.predict`` (and every run's ``predictions.json``) writes one; any other tool
may too. :func:`read_predictions` validates a whole file — the format, the 18 flow knots and
10 stacking widths, every trial's curves and property keys, and the optional uncertainty
bands (``flow_band_ml_s``, ``stacking_band_volume_per_length_ml_cm``) and calibration
(``"calibrated": true`` with a ``calibration`` object, written by ``fit.predict --calibrate``
and ``run.draw --calibrate``) — and raises
:class:`PredictionsError` naming the first problem, the trial and key, and the fix. Keys it
does not know are ignored, as the contract says.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, TypeGuard

import numpy as np

from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.uncertainty import band_problem

PREDICTIONS_FORMAT = "ka.predictions/1"
# The interpretable estimates every trial names (null where the model has none), in the
# contract's order (fit.model.PROPERTY_KEYS; a test keeps the two equal).
PROPERTY_KEYS = (
    "viscosity_cp_at_10_per_s",
    "yield_stress_pa",
    "consistency_pa_sn",
    "flow_index",
    "fill_ml",
    "density_g_ml",
)
FLOW_BAND_KEY = "flow_band_ml_s"
STACKING_BAND_KEY = "stacking_band_volume_per_length_ml_cm"
# How far the knots may be from the contract's: the widths are written rounded (6.667 mm
# in DATA_FORMAT.md's example), the times are whole seconds.
_KNOT_TOL = 1e-3
# How far outside its band a prediction may lie: the rounding of a float written to JSON.
BAND_CONTAINS_TOL = 1e-6
_FIX = "write the file with python -m fit.predict"


class PredictionsError(ValueError):
    """A predictions file that does not follow ``ka.predictions/1``; the message names the
    problem, where it is and the fix (one line)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Band:
    """A curve's central uncertainty band.

    Attributes:
      level: the share of true curve points it is calibrated to hold, (0, 1).
      low, high: its edges, in the curve's unit, on the curve's knots, low <= high. [n] each.
    """

    level: float
    low: np.ndarray
    high: np.ndarray

    def as_array(self) -> np.ndarray:
        """The band as rows (low, high), the shape of ``fit.model.Prediction``'s bands. [2, n]"""
        return np.stack([self.low, self.high])


@dataclasses.dataclass(frozen=True, eq=False)
class TrialPredictions:
    """One trial's entry.

    Attributes:
      flow_ml_s: the flow curve at the file's ``flow_t_s``, ml/s, NaN where the model has no
        value (written as null). [18]
      stacking_ml_cm: the stacking curve at the file's widths, ml/cm, NaN where unknown. [10]
      properties: the :data:`PROPERTY_KEYS` estimates (None where the model has none), and
        any other numeric property the file holds.
      flow_band: the flow's band, ml/s, or None when the model has none.
      stacking_band: the stacking curve's band, ml/cm, or None.
      calibration: for a sauce calibrated on a squeeze, the trial it was calibrated on and
        its properties before and after; None for a prediction from the exploration alone.
    """

    flow_ml_s: np.ndarray
    stacking_ml_cm: np.ndarray
    properties: dict[str, float | None]
    flow_band: Band | None = None
    stacking_band: Band | None = None
    calibration: Calibration | None = None


@dataclasses.dataclass(frozen=True)
class Calibration:
    """A trial entry's ``calibration`` object.

    Attributes:
      trial: the id of the trial whose squeeze the sauce was calibrated on.
      before, after: the :data:`PROPERTY_KEYS` estimates before and after (None where unknown).
    """

    trial: str
    before: dict[str, float | None]
    after: dict[str, float | None]


@dataclasses.dataclass(frozen=True, eq=False)
class PredictionsFile:
    """A validated ``ka.predictions/1`` document.

    Attributes:
      model: the free-text description of the model that wrote it.
      flow_t_s: the flow knots, s. [18]
      widths_mm: the stacking widths (``stacking_thickness_mm``), mm. [10]
      trials: trial id -> its predictions, in the file's order.
    """

    model: str
    flow_t_s: np.ndarray
    widths_mm: np.ndarray
    trials: dict[str, TrialPredictions]


def _knots(doc: dict, key: str, expected: np.ndarray, unit: str, where: str) -> np.ndarray:
    """The document's knots ``doc[key]``: the contract's ``expected`` [n], to _KNOT_TOL."""
    value = doc.get(key)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.empty(0)
    if arr.shape != expected.shape or not np.all(np.abs(arr - expected) <= _KNOT_TOL):
        shown = ", ".join(f"{v:g}" for v in expected[:2]) + f", …, {expected[-1]:g}"
        raise PredictionsError(
            f"{where}: '{key}' must be the {expected.size} contract knots {shown} {unit}, got {value!r:.80}; {_FIX}"
        )
    return arr


def _number(value: Any) -> TypeGuard[float]:
    """A JSON number (``true`` and ``false`` are not)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _curve(entry: dict, key: str, size: int, where: str, *, nullable: bool) -> np.ndarray:
    """``entry[key]`` as a float64 curve [size]; null entries (``nullable``) read as NaN."""
    value = entry.get(key)
    if key not in entry:
        raise PredictionsError(f"{where}: missing '{key}'; {_FIX}")
    if not isinstance(value, list) or len(value) != size:
        got = f"{len(value)} values" if isinstance(value, list) else type(value).__name__
        raise PredictionsError(f"{where}: '{key}' must be a list of {size} numbers, got {got}; {_FIX}")
    bad = [i for i, v in enumerate(value) if not ((v is None and nullable) or (_number(v) and math.isfinite(v)))]
    if bad:
        what = "finite numbers or null" if nullable else "finite numbers"
        raise PredictionsError(f"{where}: '{key}'[{bad[0]}] is {value[bad[0]]!r}; it must hold {what}; {_FIX}")
    return np.array([math.nan if v is None else float(v) for v in value])


def _band(entry: dict, key: str, curve: np.ndarray, where: str, *, positive: bool) -> Band | None:
    """The optional band ``entry[key] = {"level", "low", "high"}`` of ``curve`` [n], or None."""
    if key not in entry:
        return None
    doc = entry[key]
    here = f"{where}: '{key}'"
    if not isinstance(doc, dict):
        raise PredictionsError(f"{here} must be an object {{level, low, high}}; {_FIX}")
    level = doc.get("level")
    if not (_number(level) and 0.0 < level < 1.0):
        raise PredictionsError(f"{here}: 'level' must be a number in (0, 1), e.g. 0.8, got {level!r}; {_FIX}")
    low = _curve(doc, "low", curve.size, here, nullable=False)
    high = _curve(doc, "high", curve.size, here, nullable=False)
    problem = band_problem(np.stack([low, high]), curve, positive=positive, contains_tol=BAND_CONTAINS_TOL)
    if problem is not None:
        raise PredictionsError(f"{here} {problem}; {_FIX}")
    return Band(float(level), low, high)


def _properties(entry: dict, where: str) -> dict[str, float | None]:
    props = entry.get("properties")
    if not isinstance(props, dict):
        raise PredictionsError(f"{where}: 'properties' must be an object with the keys {', '.join(PROPERTY_KEYS)}")
    missing = [k for k in PROPERTY_KEYS if k not in props]
    if missing:
        raise PredictionsError(
            f"{where}: 'properties' lacks {', '.join(missing)}; a property the model cannot estimate "
            f"is null, never omitted ({_FIX})"
        )
    out: dict[str, float | None] = {}
    for k, v in props.items():
        if v is not None and not (_number(v) and math.isfinite(v)):
            raise PredictionsError(f"{where}: property '{k}' is {v!r}; it must be a finite number or null; {_FIX}")
        out[k] = None if v is None else float(v)
    return out


def _calibration(entry: dict, where: str) -> Calibration | None:
    """The optional ``"calibrated": true`` and its ``calibration`` object, or None."""
    flag = entry.get("calibrated", False)
    if flag is not True and flag is not False:
        raise PredictionsError(f"{where}: 'calibrated' must be true or false, got {flag!r}; {_FIX}")
    if not flag:
        return None
    doc = entry.get("calibration")
    here = f"{where}: 'calibration'"
    if not isinstance(doc, dict) or not isinstance(doc.get("trial"), str):
        raise PredictionsError(f"{here} must be an object naming its 'trial' (a calibrated entry has one); {_FIX}")
    before = _properties({"properties": doc.get("before")}, f"{here} 'before'")
    after = _properties({"properties": doc.get("after")}, f"{here} 'after'")
    return Calibration(doc["trial"], before, after)


def _trial(entry: Any, where: str, n_flow: int, n_widths: int) -> TrialPredictions:
    if not isinstance(entry, dict):
        raise PredictionsError(f"{where}: a trial's predictions must be a JSON object; {_FIX}")
    # Null curve values are the contract's "unknown" (fit.predict writes the +GT stacking of
    # a liquid without stacking measurements so); band values never are.
    flow = _curve(entry, "flow_ml_s", n_flow, where, nullable=True)
    stacking = _curve(entry, "stacking_volume_per_length_ml_cm", n_widths, where, nullable=True)
    properties = _properties(entry, where)
    return TrialPredictions(
        flow,
        stacking,
        properties,
        _band(entry, FLOW_BAND_KEY, flow, where, positive=False),
        _band(entry, STACKING_BAND_KEY, stacking, where, positive=True),
        _calibration(entry, where),
    )


def predictions_from_document(doc: Any, where: str = "predictions") -> PredictionsFile:
    """A validated :class:`PredictionsFile` from a parsed document; ``where`` (the file's
    name) prefixes every error.

    Raises:
      PredictionsError: another format, knots that are not the contract's, no trials, or a
        trial whose curves, properties or bands are malformed (the first one found).
    """
    if not isinstance(doc, dict) or doc.get("format") != PREDICTIONS_FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise PredictionsError(f"{where}: not a predictions file ('format' is {found!r}, not {PREDICTIONS_FORMAT!r})")
    model = doc.get("model")
    if not isinstance(model, str):
        raise PredictionsError(f"{where}: 'model' must be a string describing the model; {_FIX}")
    flow_t = _knots(doc, "flow_t_s", FLOW_T_S, "s", where)
    widths = _knots(doc, "stacking_thickness_mm", STACKING_WIDTHS_MM, "mm", where)
    trials = doc.get("trials")
    if not isinstance(trials, dict) or not trials:
        raise PredictionsError(f"{where}: 'trials' must be a non-empty object of trial id -> predictions; {_FIX}")
    parsed = {
        str(tid): _trial(entry, f"{where}: trial {tid}", flow_t.size, widths.size) for tid, entry in trials.items()
    }
    return PredictionsFile(model, flow_t, widths, parsed)


def read_predictions(path: str | os.PathLike[str]) -> PredictionsFile:
    """Read and validate a ``ka.predictions/1`` file (:func:`predictions_from_document`)."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise PredictionsError(f"{path}: no such predictions file; check the path") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PredictionsError(f"{path}: not a readable JSON predictions file ({exc}); {_FIX}") from None
    return predictions_from_document(doc, str(path))
