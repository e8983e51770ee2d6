"""The paper's *WF* (weight feedback) baseline (paper.tex §IV-B.3): the dispensed volume
is read from the drop of the wrist force along gravity during the squeeze, Kalman-
filtered against sensor noise and motor vibration, divided by the true density; it has
no stacking model, so its strokes use the ground-truth stacking curve (*WF+GT*).

The filter: state [held mass m (g), its rate dm/dt (g/s)], constant-rate dynamics driven
by white noise in dm²/dt² of spectral density q (g²/s³), measurement m + white noise of
variance r (g²) at the record's rate (Bar-Shalom, Li & Kirubarajan, "Estimation with
Applications to Tracking and Navigation", §6.3.2, the discretised continuous white-noise
acceleration model). It runs causally (a filter, not a smoother): what a feedback loop
sees while drawing. The steady-state gain (discrete algebraic Riccati equation) depends
only on q/r, the one fitted constant: the value on a log grid with the smallest
flow-curve error on the train trials. The flow is -dm/dt / density.

In the paper WF is a closed loop while drawing. The simulated cell executes a whole motion
at once, so the evaluation plans a WF stroke with the flow this filter read from the
trial's own recorded squeeze (same bottle, same fill, same profile) — the best a
feedback loop could know, with its lag.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy import linalg, signal

from fit.model import (
    ModelConfig,
    ModelError,
    Prediction,
    check_cell_matches,
    needs_more_than_features,
    no_properties,
    stacking_or_nan,
)
from ka.config import Bottle, SqueezeProfile
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, curve_error
from ka.dataset_records import Dataset, Liquid, Squeeze, Trial

G_M_S2 = 9.81
# q/r values tried by the fit, 1/s³: from a filter that barely moves (1e-6) to one that
# follows the 10 g noise (1e2).
Q_OVER_R_GRID = 10.0 ** np.arange(-6.0, 2.01, 0.5)


def steady_gain(q_over_r: float, dt_s: float) -> np.ndarray:
    """Steady-state Kalman gain [2] of the constant-rate model at step ``dt_s`` (r = 1)."""
    f = np.array([[1.0, dt_s], [0.0, 1.0]])
    h = np.array([[1.0, 0.0]])
    q = q_over_r * np.array([[dt_s**3 / 3.0, dt_s**2 / 2.0], [dt_s**2 / 2.0, dt_s]])
    p = linalg.solve_discrete_are(f.T, h.T, q, np.array([[1.0]]))  # prior covariance
    return (p @ h.T / (h @ p @ h.T + 1.0)).ravel()


def filtered_rate_g_s(t_s: np.ndarray, mass_g: np.ndarray, q_over_r: float) -> np.ndarray:
    """Causal steady-state Kalman estimate of d(mass)/dt, g/s, for a uniformly sampled record.

    The filter x_k = A x_{k-1} + K z_k, A = (I - K H) F, is linear and time-invariant and
    has [c, 0] as fixed point for a constant reading c, so starting at [z_0, 0] equals
    filtering z - z_0 from rest (``scipy.signal.lfilter`` of its transfer function)."""
    t = np.asarray(t_s, float)
    z = np.asarray(mass_g, float)
    dt = float(np.median(np.diff(t)))
    k = steady_gain(q_over_r, dt)
    f = np.array([[1.0, dt], [0.0, 1.0]])
    a = (np.eye(2) - np.outer(k, [1.0, 0.0])) @ f
    c = np.array([[0.0, 1.0]])
    num, den = signal.ss2tf(a, k.reshape(2, 1), c @ a, c @ k.reshape(2, 1))
    return signal.lfilter(num.ravel(), den, z - z[0])


def flow_from_wrist_force(
    squeeze: Squeeze, density_g_ml: float, q_over_r: float, t_s: np.ndarray = FLOW_T_S
) -> np.ndarray:
    """WF's flow curve at ``t_s``, ml/s: the held mass (wrist force / g) falls as liquid leaves."""
    if squeeze.t_s.size < 10 or np.any(np.diff(squeeze.t_s) <= 0):
        raise ModelError("method wf needs a wrist-force record of at least 10 increasing samples")
    mass_g = np.asarray(squeeze.wrist_force_n, float) / G_M_S2 * 1000.0
    rate = filtered_rate_g_s(squeeze.t_s, mass_g, q_over_r)
    return np.interp(t_s, squeeze.t_s, -rate / density_g_ml)


def fit_q_over_r(ds: Dataset, ids: list[str], flow_ml_s: np.ndarray) -> tuple[float, list[dict]]:
    """The q/r of :data:`Q_OVER_R_GRID` with the smallest mean flow-curve error on the given
    train trials (their measured flow curves [n, 18]); also the error of every grid value."""
    log = []
    for ratio in Q_OVER_R_GRID:
        est = np.array(
            [
                flow_from_wrist_force(ds.trials[i].squeeze, ds.liquids[ds.trials[i].liquid].density_g_ml, ratio)
                for i in ids
            ]
        )
        log.append({"q_over_r": float(ratio), "flow_error_ml_s": float(curve_error(est, flow_ml_s, FLOW_T_S).mean())})
    best = min(log, key=lambda e: e["flow_error_ml_s"])
    return best["q_over_r"], log


class WeightFeedbackModel:
    """A loaded WF model (the ``fit.model.Model`` protocol)."""

    method = "wf"
    from_exploration = False

    def __init__(self, config: ModelConfig, path: Path | str = "<memory>") -> None:
        if config.method != self.method:
            raise ModelError(f"a {config.method} config cannot make a wf model")
        self.config = config
        self.bottle, self.squeeze_profile = config.bottle, config.squeeze_profile
        ratio = config.document.get("q_over_r")
        if not isinstance(ratio, (int, float)) or not np.isfinite(ratio) or ratio <= 0:
            raise ModelError(f"{path}: corrupt model (q_over_r {ratio!r}); train it again")
        self.q_over_r = float(ratio)

    @property
    def description(self) -> str:
        return (
            f"wf (Kalman-filtered wrist force / true density, q/r = {self.q_over_r:.3g} 1/s³; +GT stacking: "
            f"the dataset's measured curve; kitchen-artist {self.config.version})"
        )

    def check_cell(self, bottle: Bottle, profile: SqueezeProfile, allow_mismatch: bool = False) -> None:
        check_cell_matches(self.bottle, self.squeeze_profile, bottle, profile, allow_mismatch)

    def feature_distance(self, features: np.ndarray) -> np.ndarray:
        raise needs_more_than_features("wf", "the squeeze's wrist-force record and the liquid's true density")

    def predict_features(self, features: np.ndarray, flow_t_s: np.ndarray = FLOW_T_S) -> list[Prediction]:
        raise needs_more_than_features("wf", "the squeeze's wrist-force record and the liquid's true density")

    def predict(self, trial: Trial, liquid: Liquid | None = None) -> Prediction:
        if liquid is None:
            raise ModelError(f"trial {trial.id}: method wf needs the liquid's true density; pass its dataset record")
        q = flow_from_wrist_force(trial.squeeze, liquid.density_g_ml, self.q_over_r)
        return Prediction(FLOW_T_S.copy(), q, STACKING_WIDTHS_MM.copy(), stacking_or_nan(liquid), no_properties())


def fit_wf(
    ds: Dataset, ids: list[str], flow_ml_s: np.ndarray, seed: int = 0, **extra: Any
) -> tuple[WeightFeedbackModel, dict[str, bytes | str]]:
    """Fit WF's q/r on the train trials ``ids`` with measured flows [n, 18]: (model, files)."""
    ratio, log = fit_q_over_r(ds, ids, flow_ml_s)
    config = ModelConfig.new("wf", ds.bottle, ds.squeeze_profile, seed, q_over_r=ratio, grid_errors=log, **extra)
    return WeightFeedbackModel(config), {"config.json": config.to_json()}
