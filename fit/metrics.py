"""The paper's metrics (paper.tex §IV-C, §IV-D), as pure functions.

- Curve errors: mean |pred − true| at five evenly spaced points of the curve's x-axis
  (``ka.curves.curve_error``), per trial, for the flow curve (ml/s) and the stacking
  curve (ml/cm).
- Stroke width: error = |mean width − target|, variance = std of the width along the line
  (the paper calls the std "variance"), both in mm and as % of the target; measured on the
  line's interior only (:data:`LINE_END_TRIM`).
- Property estimates: |log10 error| of viscosity, relative error of the fill.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, curve_error

# Share of the line skipped at each end before the width is scored: the start and the end
# of a stroke carry the nozzle's start-up blob and the drip after the release, which the
# planner does not control (the paper labels whole lines; collect.py labels 20–80 %).
LINE_END_TRIM = 0.10


def flow_curve_errors(pred_ml_s: np.ndarray, true_ml_s: np.ndarray) -> np.ndarray:
    """Flow-curve error of each trial, ml/s. Shapes [n, 18] -> [n]."""
    return curve_error(pred_ml_s, true_ml_s, FLOW_T_S)


def stacking_curve_errors(pred_ml_cm: np.ndarray, true_ml_cm: np.ndarray) -> np.ndarray:
    """Stacking-curve error of each trial, ml/cm; NaN where either curve is missing
    (a liquid without stacking measurements). Shapes [n, 10] -> [n]."""
    pred = np.atleast_2d(np.asarray(pred_ml_cm, float))
    true = np.atleast_2d(np.asarray(true_ml_cm, float))
    ok = np.all(np.isfinite(pred), axis=1) & np.all(np.isfinite(true), axis=1)
    out = np.full(pred.shape[0], np.nan)
    if ok.any():
        out[ok] = curve_error(pred[ok], true[ok], STACKING_WIDTHS_MM)
    return out


@dataclasses.dataclass(frozen=True)
class WidthScore:
    """One stroke's width score.

    Attributes:
      target_mm: the wanted width, mm.
      mean_mm: mean measured width over the scored interior, mm.
      error_mm: |mean − target|, mm.
      std_mm: std of the width along the scored interior, mm.
      error_pct, std_pct: the same as % of the target.
    """

    target_mm: float
    mean_mm: float
    error_mm: float
    std_mm: float
    error_pct: float
    std_pct: float


def line_interior(widths_mm: np.ndarray, trim: float = LINE_END_TRIM) -> np.ndarray:
    """The widths without the first and last ``trim`` share of the line. Shape [B] -> [B']."""
    w = np.asarray(widths_mm, float)
    if w.ndim != 1 or w.size == 0:
        raise ValueError("widths_mm must be a non-empty 1-D array (one width per mm of line)")
    if not 0.0 <= trim < 0.5:
        raise ValueError(f"trim {trim} must be in [0, 0.5)")
    k = int(np.floor(trim * w.size))
    return w[k : w.size - k]


def width_score(widths_mm: np.ndarray, target_mm: float, trim: float = LINE_END_TRIM) -> WidthScore:
    """The paper's width error and variance of one stroke (widths one per mm of line)."""
    if not target_mm > 0:
        raise ValueError(f"target width {target_mm} mm must be positive")
    w = line_interior(widths_mm, trim)
    mean = float(np.mean(w))
    err = abs(mean - target_mm)
    std = float(np.std(w))
    return WidthScore(float(target_mm), mean, err, std, 100.0 * err / target_mm, 100.0 * std / target_mm)


def log10_errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """|log10 pred − log10 true| per entry (NaN where either is missing or not positive)."""
    p = np.asarray(pred, float)
    t = np.asarray(true, float)
    ok = np.isfinite(p) & np.isfinite(t) & (p > 0) & (t > 0)
    return np.where(ok, np.abs(np.log10(np.where(ok, p, 1.0)) - np.log10(np.where(ok, t, 1.0))), np.nan)


def relative_errors_pct(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """|pred − true| / true in %, per entry (NaN where missing)."""
    p = np.asarray(pred, float)
    t = np.asarray(true, float)
    return np.where(
        np.isfinite(p) & np.isfinite(t) & (t != 0), 100.0 * np.abs(p - t) / np.where(t != 0, t, 1.0), np.nan
    )


def mean_scores(scores: list[WidthScore]) -> dict[str, float]:
    """Means of the width scores' fields over strokes (Table III of the paper)."""
    if not scores:
        return {k: float("nan") for k in ("error_mm", "std_mm", "error_pct", "std_pct")}
    return {k: float(np.mean([getattr(s, k) for s in scores])) for k in ("error_mm", "std_mm", "error_pct", "std_pct")}
