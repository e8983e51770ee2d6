"""Calibrated uncertainty bands of the grey-box model's curves (issue 13, "Uncertainty").

A prediction's band is the central ``level`` (0.8) band of where the true curve lies:

    flow:     q(t) ± h_q(t) · s          (ml/s; the low side clipped at 0)
    stacking: λ(w) · exp(± h_λ(w) · s)   (ml/cm; relative, as the curve spans a decade)

with ``s = max(1, d / d_ref)``, ``d`` the trial's RMS z-score of its 33-D feature under the
model's normaliser (how far the sauce lies from the train liquids) and ``d_ref`` that of the
calibration trials. ``h_q`` and ``h_λ`` are per knot the ``level`` quantiles of the absolute
(log) errors of the fitted model on **held-out train liquids** — the liquids the fit keeps
aside for early stopping, whose curves the model was never fitted to — so the band is as wide
as the model's error on liquids it has not seen, and wider for sauces further away.

The coverage this gives on each world's test sauces (the share of true curve points inside
the band) is measured by ``python bench/worlds.py`` (docs/benchmarks.md).
"""

from __future__ import annotations

import dataclasses

import numpy as np

BAND_LEVEL = 0.8
_MIN_FLOW_HALF_ML_S = 1e-3  # a band never collapses to a line
_MIN_STACKING_HALF_LOG = 1e-3


@dataclasses.dataclass(frozen=True)
class BandCalibration:
    """The calibration of a model's bands (config.json's ``"uncertainty"``).

    Attributes:
      level: the share of held-out curve points the band holds, (0, 1).
      flow_half_ml_s: half-width of the flow band at each flow knot, ml/s [18].
      stacking_half_log: half-width of the stacking band in log space at each width [10].
      distance_ref: median RMS feature z-score of the calibration trials (d_ref), > 0.
      liquids: the held-out train liquids it was calibrated on.
      trials: how many trials that was.
    """

    level: float
    flow_half_ml_s: np.ndarray
    stacking_half_log: np.ndarray
    distance_ref: float
    liquids: tuple[str, ...]
    trials: int

    def to_json(self) -> dict:
        return {
            "level": self.level,
            "flow_half_ml_s": [round(float(v), 6) for v in self.flow_half_ml_s],
            "stacking_half_log": [round(float(v), 6) for v in self.stacking_half_log],
            "distance_ref": round(float(self.distance_ref), 6),
            "calibrated_on": list(self.liquids),
            "trials": self.trials,
        }

    @classmethod
    def from_json(cls, doc: object, where: str) -> BandCalibration:
        """Read and check config.json's entry; ``ValueError`` naming ``where`` otherwise."""
        try:
            assert isinstance(doc, dict)
            cal = cls(
                level=float(doc["level"]),
                flow_half_ml_s=np.asarray(doc["flow_half_ml_s"], float),
                stacking_half_log=np.asarray(doc["stacking_half_log"], float),
                distance_ref=float(doc["distance_ref"]),
                liquids=tuple(str(n) for n in doc.get("calibrated_on", [])),
                trials=int(doc.get("trials", 0)),
            )
        except (AssertionError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{where}: corrupt uncertainty calibration ({type(exc).__name__}: {exc})") from None
        arrays = (cal.flow_half_ml_s, cal.stacking_half_log)
        if not 0.0 < cal.level < 1.0 or not cal.distance_ref > 0 or any(a.ndim != 1 for a in arrays):
            raise ValueError(f"{where}: corrupt uncertainty calibration (level, distance or shapes out of range)")
        if not all(np.all(np.isfinite(a) & (a > 0)) for a in arrays):
            raise ValueError(f"{where}: corrupt uncertainty calibration (non-positive or non-finite half-widths)")
        return cal


# Fewest held-out points for a knot's own quantile; a knot with fewer takes the quantile of
# every knot's points together (widths outside the held-out liquids' labelled range).
_MIN_POINTS_PER_KNOT = 8
# The stacking band's half-width, log units, when no held-out liquid has stacking data: a
# factor of 2 either way, about the spread of stacking curves between sauces (it is wide on
# purpose: nothing measured it).
UNCALIBRATED_STACKING_HALF_LOG = float(np.log(2.0))


def _quantile_rows(abs_err: np.ndarray, mask: np.ndarray, level: float, floor: float, empty: float) -> np.ndarray:
    """Per column, the ``level`` quantile of ``abs_err`` [n, k] over rows where ``mask``
    [n, k] (the pooled quantile of all columns where a column has fewer than
    ``_MIN_POINTS_PER_KNOT``; ``empty`` when nothing is masked in), at least ``floor``. [k]"""
    pooled = abs_err[mask]
    fallback = float(np.quantile(pooled, level)) if pooled.size else empty
    out = np.full(abs_err.shape[1], max(fallback, floor))
    for j in range(abs_err.shape[1]):
        v = abs_err[mask[:, j], j]
        if v.size >= _MIN_POINTS_PER_KNOT:
            out[j] = max(float(np.quantile(v, level)), floor)
    return out


def calibrate(
    flow_pred_ml_s: np.ndarray,
    flow_true_ml_s: np.ndarray,
    stacking_pred_ml_cm: np.ndarray,
    stacking_true_ml_cm: np.ndarray,
    stacking_mask: np.ndarray,
    distance: np.ndarray,
    liquids: tuple[str, ...],
    level: float = BAND_LEVEL,
    widen_flow: float = 1.0,
    widen_stacking: float = 1.0,
) -> BandCalibration:
    """The band calibration from predictions of held-out trials and their measured curves.

    ``widen_flow`` and ``widen_stacking`` multiply the half-widths: the held-out liquids are
    few (3 of 20) and from the train shelf, so their errors understate a new sauce's; the
    factors are fit settings chosen on the held-out train liquids of every world
    (``bench/worlds.py --validate``), never on test sauces.

    Args:
      flow_pred_ml_s, flow_true_ml_s: [n, 18] ml/s.
      stacking_pred_ml_cm, stacking_true_ml_cm: [n, 10] ml/cm (any value where not masked).
      stacking_mask: [n, 10] bool, where a measured stacking point exists.
      distance: RMS feature z-score of each trial [n].
      liquids: the held-out liquids' names.
    """
    d = np.asarray(distance, float)
    # Errors scaled back to the reference distance, so that the band's inflation with the
    # distance is calibrated too (a far trial's larger error does not widen the near ones').
    scale = np.maximum(1.0, d / max(float(np.median(d)), 1e-6))[:, None]
    flow_err = np.abs(np.asarray(flow_pred_ml_s) - np.asarray(flow_true_ml_s)) / scale
    mask = np.asarray(stacking_mask, bool)
    pred = np.where(mask, np.asarray(stacking_pred_ml_cm, float), 1.0)
    true = np.where(mask, np.asarray(stacking_true_ml_cm, float), 1.0)
    stack_err = np.abs(np.log(np.maximum(pred, 1e-6)) - np.log(np.maximum(true, 1e-6))) / scale
    return BandCalibration(
        level=level,
        flow_half_ml_s=widen_flow
        * _quantile_rows(flow_err, np.ones_like(flow_err, bool), level, _MIN_FLOW_HALF_ML_S, np.nan),
        stacking_half_log=widen_stacking
        * _quantile_rows(stack_err, mask, level, _MIN_STACKING_HALF_LOG, UNCALIBRATED_STACKING_HALF_LOG),
        distance_ref=max(float(np.median(d)), 1e-6),
        liquids=tuple(liquids),
        trials=int(d.size),
    )


def bands(
    cal: BandCalibration,
    flow_ml_s: np.ndarray,
    stacking_ml_cm: np.ndarray,
    distance: np.ndarray,
    flow_t_s: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The bands of predicted curves: flow [n, T] ml/s (at ``flow_t_s``, default the 18
    knots; the half-widths are interpolated between knots), stacking [n, 10] ml/cm, feature
    distances [n]. Returns (flow band [n, 2, T], stacking band [n, 2, 10]), rows (low, high)."""
    q = np.asarray(flow_ml_s, float)
    lam = np.asarray(stacking_ml_cm, float)
    s = np.maximum(1.0, np.asarray(distance, float) / cal.distance_ref)[:, None]
    half_q = cal.flow_half_ml_s
    if flow_t_s is not None:
        half_q = np.interp(np.asarray(flow_t_s, float), np.arange(cal.flow_half_ml_s.size, dtype=float), half_q)
    dq = half_q[None, :] * s
    # Clipped at no flow, but never above the prediction (the physics' onset can be a hair
    # below 0 ml/s).
    flow_band = np.stack([np.minimum(np.maximum(q - dq, 0.0), q), q + dq], axis=1)
    f = np.exp(cal.stacking_half_log[None, :] * s)
    stacking_band = np.stack([lam / f, lam * f], axis=1)
    return flow_band, stacking_band


def coverage(band: np.ndarray, truth: np.ndarray) -> float:
    """Share of finite true points [n, k] inside the bands [n, 2, k]."""
    t = np.asarray(truth, float)
    ok = np.isfinite(t)
    inside = (band[:, 0] <= t) & (t <= band[:, 1])
    return float(np.mean(inside[ok])) if ok.any() else float("nan")
