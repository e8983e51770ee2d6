"""Fitted models on disk (MODEL_DIR), the one protocol they share, and the loader.

Every method (``greybox``, ``paper-mlp``, ``pp``, ``simple``, ``wf``; DATA_FORMAT.md §5)
writes a self-contained MODEL_DIR with at least ``config.json``: format ``ka.model/1``,
``method``, package version, seed, the bottle and squeeze profile the model is tied to,
and whatever the method needs (normalisers, fitted constants). The grey-box model adds
- ``params.msgpack``: the learned parameters (flax serialisation);
- ``training_log.json``: the loss terms of every stage;
- ``sysid.json`` and ``sysid.md``: the identified physical parameters of the train liquids;
the paper's MLPs (``paper-mlp``, ``pp``) add ``params.msgpack`` with both networks.

``read_config(path)`` reads and checks config.json once into a :class:`ModelConfig`
(refusing a newer version than this package, or a normaliser of the wrong length);
``load_model(path)`` dispatches on its ``method`` and returns an object of the
:class:`Model` protocol, built from that config; ``.predict(trial)`` gives the flow curve, the stacking curve and
the interpretable estimates of one trial; the planner and the runner use it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from fit.bands import BAND_LEVEL as BAND_LEVEL  # the share of held-out curve points a band holds
from fit.bands import BandCalibration
from fit.data import EXPLORE_DT_S, Normaliser
from ka.config import Bottle, SqueezeProfile
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, flow_at, measured_flow_curve, with_stacking_scaled
from ka.dataset_records import Liquid as DatasetLiquid
from ka.dataset_records import Trial
from ka.features import FEATURE_DIM, liquid_feature

if TYPE_CHECKING:  # JAX, flax and optax load with the first model that needs them
    import jax

    from fit.greybox_fit import Physics
    from physics import greybox

MODEL_FORMAT = "ka.model/1"
METHODS = ("greybox", "paper-mlp", "pp", "simple", "wf")

# ka.predictions/1 property keys (DATA_FORMAT.md §2), in that order.
PROPERTY_KEYS = (
    "viscosity_cp_at_10_per_s",
    "yield_stress_pa",
    "consistency_pa_sn",
    "flow_index",
    "fill_ml",
    "density_g_ml",
)
# Files each method's MODEL_DIR must hold (config.json always).
_FILES = {
    "greybox": ("params.msgpack",),
    "paper-mlp": ("params.msgpack",),
    "pp": ("params.msgpack",),
    "simple": (),
    "wf": (),
}


# The flow grid the planner asks for: the contract's curve has 1 s knots, too coarse for the
# flow's onset in the first 2 s, where a thin, fast line is drawn (planning with the true
# flow on 1 s knots instead leaves a larger width error on the simulated cell).
PLAN_FLOW_T_S = np.round(np.arange(0.0, 17.0 + 1e-9, 0.05), 6)


class ModelError(ValueError):
    """A MODEL_DIR that is missing, incomplete or corrupt, or a trial it cannot predict."""


def package_version() -> str:
    try:
        return metadata.version("kitchen-artist")
    except metadata.PackageNotFoundError:
        return "unknown"


def _major_minor(version: str) -> tuple[int, int] | None:
    """(major, minor) of a version string like "0.2.0" or "1.3.0.dev1", None if it has none."""
    m = re.match(r"^(\d+)\.(\d+)", version)
    return None if m is None else (int(m.group(1)), int(m.group(2)))


def check_version(written_by: object, where: str, running: str | None = None) -> str:
    """The version a MODEL_DIR was written by, refused when it is newer (major.minor) than
    the running package: its files may hold what this version cannot read. An older one is
    accepted (its loader says so if its parameters no longer fit); "unknown" (written by an
    uninstalled checkout) cannot be compared and is accepted.

    Raises:
      ModelError: not a version string, or a newer one.
    """
    running = package_version() if running is None else running
    if not isinstance(written_by, str) or (written_by != "unknown" and _major_minor(written_by) is None):
        raise ModelError(f"{where}: version {written_by!r} is not a kitchen-artist version; train the model again")
    mine, theirs = _major_minor(running), _major_minor(written_by)
    if mine is not None and theirs is not None and theirs > mine:
        raise ModelError(
            f"{where}: written by kitchen-artist {written_by}, newer than this one ({running}); "
            f"upgrade kitchen-artist to use it, or train the model again with this version"
        )
    return written_by


def check_normaliser(normaliser: Normaliser, where: str, size: int = FEATURE_DIM, what: str = "33-D feature") -> None:
    """Refuse a normaliser of another length than ``size`` (a broadcast error later), or
    with a non-finite entry or a non-positive scale."""
    n_mean, n_std = normaliser.mean.shape, normaliser.std.shape
    if n_mean != (size,) or n_std != (size,):
        raise ModelError(
            f"{where}: {n_mean[0] if n_mean else 0} means and {n_std[0] if n_std else 0} scales, but the "
            f"{what} has {size} entries; the model directory is damaged, train it again"
        )
    if not (
        np.all(np.isfinite(normaliser.mean)) and np.all(np.isfinite(normaliser.std)) and np.all(normaliser.std > 0)
    ):
        raise ModelError(f"{where}: non-finite or non-positive entries; train the model again")


def normaliser_from(obj: object, where: str, size: int = FEATURE_DIM, what: str = "33-D feature") -> Normaliser:
    """A checked :class:`Normaliser` from its JSON object (:func:`check_normaliser`)."""
    try:
        normaliser = Normaliser.from_json(obj)  # type: ignore[arg-type]
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelError(
            f"{where}: unreadable normaliser ({type(exc).__name__}: {exc}); train the model again"
        ) from None
    check_normaliser(normaliser, where, size, what)
    return normaliser


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """A MODEL_DIR's ``config.json``, read once and checked (:meth:`from_document`).

    Attributes:
      method: one of :data:`METHODS`.
      version: the kitchen-artist version that wrote it.
      seed: the fit's seed.
      bottle, squeeze_profile: the cell the model is tied to.
      feature_normaliser: the 33-D feature's standardisation, for the methods that
        predict from the exploration (greybox: ``normaliser``; paper-mlp: the flow MLP's
        input normaliser ``normalisers.flow.x``); None for the others.
      document: the whole JSON object as read or written, the method's own entries
        (``fit``, ``normalisers``, ``q_over_r`` …) included, in its key order: what
        :meth:`to_json` writes back unchanged. Read it, never modify it.
    """

    method: str
    version: str
    seed: int
    bottle: Bottle
    squeeze_profile: SqueezeProfile
    feature_normaliser: Normaliser | None = dataclasses.field(compare=False)  # derived from the document
    document: Mapping[str, Any]

    @classmethod
    def new(cls, method: str, bottle: Bottle, profile: SqueezeProfile, seed: int, **extra: Any) -> ModelConfig:
        """The config of a new model: the entries every method writes, then ``extra``."""
        document = {
            "format": MODEL_FORMAT,
            "method": method,
            "version": package_version(),
            "seed": seed,
            "bottle": json.loads(bottle.to_json()),
            "squeeze_profile": json.loads(profile.to_json()),
            "flow_t_s": FLOW_T_S.tolist(),
            "widths_mm": STACKING_WIDTHS_MM.tolist(),
            **extra,
        }
        return cls.from_document(json.loads(json.dumps(document)), "<new model>", check_new=False)

    @classmethod
    def from_document(cls, document: object, where: str, *, check_new: bool = True) -> ModelConfig:
        """Check a parsed config.json (``where`` names it in errors). ``check_new``: refuse a
        version newer than the running package (:func:`check_version`).

        Raises:
          ModelError: another format, an unknown method, a newer version, or a missing or
            malformed entry (one line naming it).
        """
        if not isinstance(document, dict) or document.get("format") != MODEL_FORMAT:
            raise ModelError(f"{where}: not a {MODEL_FORMAT} model")
        method = document.get("method")
        if method not in METHODS:
            raise ModelError(
                f"{where}: unknown method {method!r} (known: {', '.join(METHODS)}); "
                f"train the model again with this version"
            )
        version = document.get("version")
        version = check_version(version, where) if check_new else str(version)
        seed = document.get("seed")
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise ModelError(f"{where}: corrupt model (seed {seed!r} is not an integer); train it again")
        try:
            bottle = Bottle.from_dict(document.get("bottle"))
            profile = SqueezeProfile.from_dict(document.get("squeeze_profile"))
        except Exception as exc:  # noqa: BLE001 — a damaged config can fail in many ways
            raise ModelError(f"{where}: corrupt model ({type(exc).__name__}: {exc}); train it again") from None
        normaliser = None
        if method == "greybox":
            normaliser = normaliser_from(document.get("normaliser"), f"{where} normaliser")
        elif method == "paper-mlp":
            flow = (document.get("normalisers") or {}).get("flow") or {}
            normaliser = normaliser_from(flow.get("x"), f"{where} normalisers.flow.x")
        return cls(method, version, seed, bottle, profile, normaliser, document)

    def to_json(self) -> str:
        """config.json's text: the document, one space of indent, a final newline."""
        return json.dumps(self.document, indent=1) + "\n"

    def extra(self, key: str, where: str = "config.json") -> Any:
        """A method's own entry of the document, or ModelError naming it when missing."""
        if key not in self.document:
            raise ModelError(f"{where}: corrupt model (no {key!r}); train it again")
        return self.document[key]


@dataclasses.dataclass(frozen=True)
class Prediction:
    """One trial's prediction.

    Attributes:
      flow_t_s: [18] s. flow_ml_s: [18] ml/s.
      widths_mm: [10] mm. stacking_ml_cm: [10] ml/cm.
      properties: interpretable estimates (``ka.predictions/1`` keys), None where unknown.
      flow_band_ml_s: the central :data:`BAND_LEVEL` band of the flow curve, rows (low,
        high), ml/s [2, T]; None for a model without calibrated uncertainty.
      stacking_band_ml_cm: the same for the stacking curve, ml/cm [2, 10], or None.
      calibration: how the sauce was calibrated on a squeeze (:class:`SauceCalibration`),
        or None for a prediction from the exploration alone.
    """

    flow_t_s: np.ndarray
    flow_ml_s: np.ndarray
    widths_mm: np.ndarray
    stacking_ml_cm: np.ndarray
    properties: dict[str, float | None]
    flow_band_ml_s: np.ndarray | None = None
    stacking_band_ml_cm: np.ndarray | None = None
    calibration: SauceCalibration | None = None

    def with_stacking_scale(self, factor: float) -> Prediction:
        """The same prediction with its stacking curve and band multiplied by ``factor`` (a
        test line's; as ``ka.planner.SauceCurves.with_stacking_scale`` for the planner's)."""
        return with_stacking_scaled(self, factor)


@dataclasses.dataclass(frozen=True)
class SauceCalibration:
    """A sauce's parameters fitted to one squeeze over the scale (issue 15 §1;
    ``fit.greybox_fit.calibrate_liquids``).

    Attributes:
      trial_id: the trial whose exploration and squeeze they were fitted to.
      raw: the calibrated raw liquid parameters [5] (``physics.params.LiquidRaw``'s fields).
      before, after: the properties (``ka.predictions/1`` keys) of the encoder's estimate and
        of the calibrated one, both at the calibration trial's fill.
      flow_error_before_ml_s, flow_error_after_ml_s: mean |model − measured| flow over that
        squeeze's knots, ml/s: how much better the calibrated sauce explains it.
      flow_offset_ml_s: added to every calibrated flow curve at :data:`ka.curves.FLOW_T_S`
        (linear between the knots): ``fit.greybox_fit.CALIBRATE_FLOW_CARRY`` of what the
        calibrated model still missed of that squeeze, ml/s [18].
    """

    trial_id: str
    raw: np.ndarray
    before: dict[str, float | None]
    after: dict[str, float | None]
    flow_error_before_ml_s: float
    flow_error_after_ml_s: float
    flow_offset_ml_s: np.ndarray

    def to_json(self) -> dict:
        """The predictions file's ``calibration`` entry (DATA_FORMAT.md §2 allows extra keys)."""
        return {
            "trial": self.trial_id,
            "before": dict(self.before),
            "after": dict(self.after),
            "flow_error_before_ml_s": self.flow_error_before_ml_s,
            "flow_error_after_ml_s": self.flow_error_after_ml_s,
        }


class Model(Protocol):
    """What every loaded model offers (the planner, the runner and ``fit.predict`` use only
    this).

    Attributes:
      method: one of :data:`METHODS`.
      config: the MODEL_DIR's config.json, checked (:class:`ModelConfig`).
      bottle, squeeze_profile: the cell the model is tied to; ``squeeze_profile`` is the
        finger motion the planner must command for the curves to hold.
      from_exploration: True when an exploration and the total mass suffice to predict
        (``predict(trial)`` without a liquid, and ``predict_features``); False for methods
        that need more (PP: the viscometer reading and the true fill; WF: the squeeze's
        wrist force and the true density), which a runner cannot plan with.
      description: one line for ``ka.predictions/1``'s ``model`` field.
    """

    method: str
    config: ModelConfig
    bottle: Bottle
    squeeze_profile: SqueezeProfile
    from_exploration: bool

    @property
    def description(self) -> str: ...

    def check_cell(self, bottle: Bottle, profile: SqueezeProfile, allow_mismatch: bool = False) -> None:
        """Raise :class:`ModelError` when ``bottle`` or ``profile`` differs from the model's cell."""

    def predict(self, trial: Trial, liquid: DatasetLiquid | None = None) -> Prediction:
        """Prediction for one recorded trial; ``liquid`` is its dataset record (needed by
        the methods with ``from_exploration = False`` and by the +GT stacking curves)."""

    def predict_features(self, features: np.ndarray, flow_t_s: np.ndarray = FLOW_T_S) -> list[Prediction]:
        """Predictions for 33-D features [n, 33]; methods that need more raise ModelError.
        ``flow_t_s``: the times of the flow curve, s (the contract's 0..17 s by default; the
        planner asks for a finer grid, :data:`PLAN_FLOW_T_S`)."""

    def feature_distance(self, features: np.ndarray) -> np.ndarray:
        """How far each 33-D feature [n, 33] lies from the training data: the RMS z-score
        under the model's feature normaliser, [n] (dimensionless). The runner refuses a
        sauce far from everything the model was fitted on. Methods without a feature
        normaliser raise ModelError."""


def feature_rows(normaliser: Normaliser, features: np.ndarray) -> np.ndarray:
    """Features as rows [n, d] of the normaliser's length d (float64); another length is a
    ModelError naming both, not a broadcast error later."""
    x = np.atleast_2d(np.asarray(features, dtype=float))
    if x.ndim != 2 or x.shape[1] != normaliser.mean.shape[0]:
        raise ModelError(
            f"feature of {x.shape[-1]} entries, but the model's normaliser has {normaliser.mean.shape[0]}; "
            f"use a model fitted on ka.dataset/1 features"
        )
    return x


def rms_z_score(normaliser: Normaliser, features: np.ndarray) -> np.ndarray:
    """RMS z-score of features [n, d] under ``normaliser`` (d entries), [n]."""
    return np.sqrt(np.mean(normaliser(feature_rows(normaliser, features)) ** 2, axis=1))


def check_cell_matches(
    own_bottle: Bottle,
    own_profile: SqueezeProfile,
    bottle: Bottle,
    profile: SqueezeProfile,
    allow_mismatch: bool = False,
) -> None:
    """Refuse a dataset or cell whose bottle or squeeze profile differs from the model's
    (DESIGN.md: a model is tied to both)."""
    problems = []
    if bottle != own_bottle:
        problems.append(f"bottle {bottle} differs from the model's {own_bottle}")
    if (tuple(profile.t_s), tuple(profile.gripper_mm)) != (tuple(own_profile.t_s), tuple(own_profile.gripper_mm)):
        problems.append("squeeze profile differs from the model's")
    if problems and not allow_mismatch:
        raise ModelError(
            "; ".join(problems) + "; fit a model on data from this cell, or pass --allow-mismatch to predict anyway"
        )


def needs_more_than_features(method: str, what: str) -> ModelError:
    """The error of ``predict_features`` for a method that needs more than the feature."""
    return ModelError(
        f"method {method} needs {what}, not only the exploration feature; call "
        f"model.predict(trial, liquid) with the trial's dataset records, or use a model "
        f"fitted with --method greybox or paper-mlp"
    )


def _predictions(
    q: ArrayLike,
    lam: ArrayLike,
    props: Mapping[str, ArrayLike],
    flow_t_s: np.ndarray = FLOW_T_S,
    *,
    flow_band: ArrayLike | None = None,
    stacking_band: ArrayLike | None = None,
) -> list[Prediction]:
    """One :class:`Prediction` per row of batched curves [n, T], [n, 10] and properties [n];
    ``flow_band`` [n, 2, T] and ``stacking_band`` [n, 2, 10] (rows low, high; ml/s, ml/cm)
    are each row's :data:`BAND_LEVEL` bands, None for a model without them."""
    q_ml_s, lam_ml_cm = np.asarray(q, dtype=float), np.asarray(lam, dtype=float)
    values = {k: np.asarray(v, dtype=float) for k, v in props.items()}
    q_band = None if flow_band is None else np.asarray(flow_band, dtype=float)
    lam_band = None if stacking_band is None else np.asarray(stacking_band, dtype=float)
    return [
        Prediction(
            np.array(flow_t_s, dtype=float),
            q_ml_s[i],
            STACKING_WIDTHS_MM.copy(),
            lam_ml_cm[i],
            {k: float(v[i]) for k, v in values.items()},
            flow_band_ml_s=None if q_band is None else q_band[i],
            stacking_band_ml_cm=None if lam_band is None else lam_band[i],
        )
        for i in range(q_ml_s.shape[0])
    ]


def on_flow_grid(prediction: Prediction, flow_t_s: np.ndarray) -> Prediction:
    """``prediction`` with its flow curve read at ``flow_t_s`` (PCHIP between its knots, as
    the planner joins them) — for models whose flow exists only at the contract's knots.
    A flow band is read the same way; PCHIP is not order-preserving between two curves, so
    its rows are then widened to hold the flow (low ≤ flow ≤ high at every new time)."""
    if np.array_equal(prediction.flow_t_s, flow_t_s):
        return prediction
    t = np.asarray(flow_t_s, float)
    q = flow_at(t, prediction.flow_t_s, prediction.flow_ml_s, extrapolate=True)
    band = prediction.flow_band_ml_s
    if band is not None:
        low, high = flow_at(t, prediction.flow_t_s, np.asarray(band, float), extrapolate=True)
        band = np.stack([np.minimum(low, q), np.maximum(high, q)])
    return dataclasses.replace(prediction, flow_t_s=np.array(t), flow_ml_s=q, flow_band_ml_s=band)


def physics_flow_at(
    flow_t_s: np.ndarray,
    knots_ml_s: np.ndarray,
    physics_grid_ml_s: np.ndarray,
    dt_s: float,
    outflow_grid_ml_s: np.ndarray | None = None,
    blur_s: float = 0.0,
    lag_s: float = 0.0,
) -> np.ndarray:
    """The grey-box flow at times ``flow_t_s`` (s) [T]: the physics' measured flow on its
    integration grid (step ``dt_s``) [n, G] plus the residual correction, learned at the
    contract's knots :data:`ka.curves.FLOW_T_S` (``knots_ml_s`` [n, 18], the corrected
    flow there), interpolated linearly between them (it is smooth and bounded; the physics
    carries the fast onset of the flow that 1 s knots cannot show). With
    ``outflow_grid_ml_s`` [n, G] the correction is added to the physics' outflow instead
    (the flow that leaves the nozzle, not the scale's lagged reading of it). With ``blur_s``
    > 0 the physics' flow is first averaged over a Gaussian of that standard deviation in
    time, s (nothing flows before the squeeze; :class:`fit.greybox_fit.FitConfig`'s ``plan_flow_blur_s`` says why).
    With ``lag_s`` > 0 it first passes through a first-order lag of that time constant, s,
    discretised as the physics' scale lag is (``FitConfig.plan_lag_share``).
    ml/s, [n, T]."""
    from physics.nozzle import grid_index

    grid = np.asarray(physics_grid_ml_s, dtype=float)
    residual = np.asarray(knots_ml_s, dtype=float) - grid[:, grid_index(FLOW_T_S, grid.shape[1], dt_s)]
    base = grid if outflow_grid_ml_s is None else np.asarray(outflow_grid_ml_s, dtype=float)
    if lag_s > 0:
        from scipy.signal import lfilter

        decay = np.exp(-dt_s / lag_s)  # y_k = q_k + (y_(k-1) - q_k) decay, from y = 0
        base = lfilter([1.0 - decay], [1.0, -decay], base, axis=1)
    if blur_s > 0:
        from scipy.ndimage import gaussian_filter1d

        pad = int(np.ceil(4 * blur_s / dt_s))
        before = np.pad(base, ((0, 0), (pad, 0)))  # zeros: the squeeze had not started
        base = gaussian_filter1d(before, blur_s / dt_s, axis=1, mode="nearest")[:, pad:]
    # The nearest grid point of each time taken in float32, as the compiled fine grid always
    # was: a time half-way between two points (0.05 s on the 0.02 s grid) rounds as it did,
    # so plans stay as they were.
    at = base[:, grid_index(np.asarray(flow_t_s, np.float32), grid.shape[1], dt_s)]
    return at + np.stack([np.interp(flow_t_s, FLOW_T_S, r) for r in residual])


class GreyBoxModel:
    """A loaded grey-box model (the :class:`Model` protocol, plus test-time refinement).

    One compiled program per batch size gives everything a prediction needs, for any flow
    grid: the curves at the contract's knots and the physics' flow on its integration
    grid (:func:`physics.greybox.predict_with_flow_grid`); other flow grids are read from
    that in numpy (:func:`physics_flow_at`), without compiling again.
    """

    method = "greybox"
    from_exploration = True

    def __init__(self, params: greybox.GreyBoxParams, config: ModelConfig) -> None:
        import jax
        import jax.numpy as jnp

        from physics import greybox, nozzle
        from physics.params import geometry_of

        if config.method != self.method or config.feature_normaliser is None:
            raise ModelError(f"a {config.method} config cannot make a grey-box model; pass a greybox MODEL_DIR")
        self.params = params
        self.config = config
        self.bottle = config.bottle
        self.squeeze_profile = config.squeeze_profile
        self.normaliser: Normaliser = config.feature_normaliser
        self.geom = geometry_of(self.bottle, self.squeeze_profile)
        self._command = jnp.asarray(nozzle.command_on_grid(self.geom), jnp.float32)
        geom = self.geom

        spread = _predictive_spread(config)
        fit_doc = config.document.get("fit") or {}
        average_stacking = bool(fit_doc.get("predictive_stacking", False))
        # FitConfig.plan_outflow; a model fitted before the option plans as it did.
        self.plans_outflow = bool(fit_doc.get("plan_outflow", False))
        self.plan_blur_s = float(fit_doc.get("plan_flow_blur_s", 0.0))  # FitConfig.plan_flow_blur_s
        # FitConfig.plan_lag_share of this model's learned scale lag, s.
        lag_share = float(fit_doc.get("plan_lag_share", 0.0)) if self.plans_outflow else 0.0
        self.plan_lag_s = (
            lag_share * float(nozzle.nozzle_cell_physical(params.nozzle).scale_lag_s) if lag_share else 0.0
        )
        self.predicts_outflow = bool(fit_doc.get("predict_outflow", False))

        def one(p: greybox.GreyBoxParams, x: jax.Array, mass_g: jax.Array, command: jax.Array, raw=None) -> tuple:
            raw5 = greybox.encode(p, x) if raw is None else raw
            q, q_grid, lam, liquid, outflow = greybox.predict_with_flow_grid(
                p, x, raw5, mass_g, geom, command, FLOW_T_S, STACKING_WIDTHS_MM
            )
            if raw is None and spread is not None:
                # The curves averaged over the encoder's error (its properties stay the
                # point estimate's; the stacking curve too unless predictive_stacking): see
                # FitConfig.predictive_samples.
                lam_point = lam
                q, q_grid, lam, _, outflow = jax.tree.map(
                    lambda a: jnp.mean(a, axis=0),
                    jax.vmap(
                        lambda r: greybox.predict_with_flow_grid(
                            p, x, r, mass_g, geom, command, FLOW_T_S, STACKING_WIDTHS_MM
                        )
                    )(raw5 + spread),
                )
                lam = lam if average_stacking else lam_point
            return q, q_grid, lam, greybox.properties(liquid), outflow

        # The parameters are an argument, not a closure: XLA does not fold them as constants.
        # One trial (a plan, a refill) runs unbatched: vmap's batching makes tracing the
        # physics slower, and a one-line plan traces it on every start. ``raw`` None: the
        # encoder's estimate (traced apart from given raw parameters, and only when used).
        self._one: Callable[..., tuple] = jax.jit(one)
        self._batch: Callable[..., tuple] = jax.jit(jax.vmap(one, (None, 0, 0, None, 0)))
        self.bands = _band_calibration(config)

    def share_compiled(self, other: GreyBoxModel) -> None:
        """Use ``other``'s compiled programs (a model of the same cell: its parameters are
        their argument), so an ensemble's members trace and compile the physics once."""
        check_cell_matches(other.bottle, other.squeeze_profile, self.bottle, self.squeeze_profile)
        self._one, self._batch = other._one, other._batch
        self.__dict__["_physics"] = other._physics

    def feature_distance(self, features: np.ndarray) -> np.ndarray:
        return rms_z_score(self.normaliser, features)

    def predict_features(self, features: np.ndarray, flow_t_s: np.ndarray = FLOW_T_S) -> list[Prediction]:
        """Predictions for features [n, 33] (their last column is the total mass, g), the
        flow curve at ``flow_t_s`` (s; default the contract's 0..17 s)."""
        return self._with_bands(self._predict(features, None, flow_t_s), features)

    def _predict(self, features: np.ndarray, raw: np.ndarray | None, flow_t_s: np.ndarray = FLOW_T_S) -> list:
        """Predictions (without bands) for features [n, 33] from the encoder's raw liquid
        parameters (``raw`` None) or the given ones [n, 5]; flow at ``flow_t_s``, s."""
        import jax

        from physics.nozzle import DT_S

        x = feature_rows(self.normaliser, features)
        z = self.normaliser(x).astype(np.float32)
        mass = (x[:, -1] - self.bottle.mass_empty_g).astype(np.float32)
        r = None if raw is None else np.asarray(raw, np.float32).reshape(x.shape[0], -1)
        if x.shape[0] == 1:  # unbatched, then a batch of one
            one = self._one(self.params, z[0], mass[0], self._command, None if r is None else r[0])
            q, q_grid, lam, props, outflow = jax.tree.map(lambda a: np.asarray(a)[None], one)
        else:
            q, q_grid, lam, props, outflow = self._batch(self.params, z, mass, self._command, r)
        grid = np.asarray(flow_t_s, dtype=float)
        if np.array_equal(grid, FLOW_T_S):
            if self.predicts_outflow:  # the residual-corrected outflow at the knots
                from physics.nozzle import grid_index

                at = grid_index(FLOW_T_S, np.shape(q_grid)[1], DT_S)
                q = np.asarray(q) + np.asarray(outflow)[:, at] - np.asarray(q_grid)[:, at]
            return _predictions(q, lam, props)
        fine = physics_flow_at(
            grid,
            np.asarray(q),
            np.asarray(q_grid),
            DT_S,
            np.asarray(outflow) if self.plans_outflow else None,
            self.plan_blur_s,
            self.plan_lag_s,
        )
        return _predictions(fine, lam, props, flow_t_s=grid)

    def _with_bands(self, preds: list[Prediction], features: np.ndarray) -> list[Prediction]:
        """``preds`` with their calibrated uncertainty bands (``fit.bands``; unchanged for a
        model fitted without held-out liquids, or before bands existed)."""
        if self.bands is None or not preds:
            return preds
        from fit.bands import bands

        flow_band, stacking_band = bands(
            self.bands,
            np.array([p.flow_ml_s for p in preds]),
            np.array([p.stacking_ml_cm for p in preds]),
            rms_z_score(self.normaliser, features),
            flow_t_s=preds[0].flow_t_s,
        )
        return [
            dataclasses.replace(p, flow_band_ml_s=fb, stacking_band_ml_cm=sb)
            for p, fb, sb in zip(preds, flow_band, stacking_band)
        ]

    @functools.cached_property
    def _physics(self) -> Physics:
        """The refinement's cell physics, one per model (shared by an ensemble's members:
        the normaliser's std is the refinement's argument), so its jitted refinement is
        reused."""
        from fit.greybox_fit import Physics

        return Physics(self.geom, self.normaliser)

    def _exploration_inputs(self, trials: list[Trial]) -> tuple[np.ndarray, Any, Any, Any]:
        """Features [n, 33] and, for the refinement's physics, the normalised features, liquid
        masses (g) and exploration angles on the model's grid (JAX arrays) of ``trials``."""
        import jax.numpy as jnp

        from fit.data import explore_grid

        try:
            features = np.array([liquid_feature(t.explore.t_s, t.explore.torque_nm, t.total_mass_g) for t in trials])
        except ValueError as exc:
            raise ModelError(str(exc)) from None
        x = jnp.asarray(self.normaliser(feature_rows(self.normaliser, features)), jnp.float32)
        mass = jnp.asarray(features[:, -1] - self.bottle.mass_empty_g, jnp.float32)
        angle = jnp.asarray(np.array([explore_grid(t.explore.t_s, t.explore.angle_rad) for t in trials]), jnp.float32)
        return features, x, mass, angle

    def predict_refined(self, trials: list[Trial], steps: int | None = None) -> list[Prediction]:
        """Predictions after test-time refinement: each trial's liquid parameters are
        fitted to its own exploration through the torque model, starting from (and held
        near) the encoder's estimate (``fit.greybox_fit.refine_liquids``; ``steps``
        default ``REFINE_STEPS``). What it gains, and where it does not, is measured by
        ``bench/refine_bench.py`` (docs/benchmarks.md)."""
        import jax.numpy as jnp

        from fit.greybox_fit import REFINE_STEPS, refine_liquids

        features, x, mass, angle = self._exploration_inputs(trials)
        steps = REFINE_STEPS if steps is None else steps
        raw = refine_liquids(
            self.params,
            self._physics,
            x,
            mass,
            angle,
            jnp.asarray(features, jnp.float32),
            jnp.asarray(self.normaliser.std, jnp.float32),
            steps=steps,
        )
        return self._with_bands(self._predict(features, np.asarray(raw)), features)

    def calibrate(
        self, trials: list[Trial], density_g_ml: list[float], steps: int | None = None
    ) -> list[SauceCalibration]:
        """Calibrate each trial's sauce on its own exploration and squeeze over the scale
        (``fit.greybox_fit.calibrate_liquids``): the measured flow is d(scale mass)/dt over
        ``density_g_ml`` (g/ml, one per trial: the sauce's known density, or the model's
        estimate), and the calibrated sauce has that density (``CALIBRATE_PIN_DENSITY``), so
        its fill is the weighed liquid mass over it. Returns one :class:`SauceCalibration` per
        trial; a squeeze record that gives no flow curve is a ModelError naming the trial."""
        import jax.numpy as jnp

        from fit.greybox_fit import CALIBRATE_FLOW_CARRY, CALIBRATE_PIN_DENSITY, CALIBRATE_STEPS, calibrate_liquids

        flow = squeeze_flows(trials, density_g_ml)
        features, x, mass, angle = self._exploration_inputs(trials)
        steps = CALIBRATE_STEPS if steps is None else steps
        raw = np.asarray(
            calibrate_liquids(
                self.params,
                self._physics,
                x,
                mass,
                angle,
                jnp.asarray(features, jnp.float32),
                jnp.asarray(flow, jnp.float32),
                jnp.asarray(self.normaliser.std, jnp.float32),
                steps=steps,
                density_g_ml=np.asarray(density_g_ml, float) if CALIBRATE_PIN_DENSITY else None,
            )
        )
        before, after = self._predict(features, None), self._predict(features, raw)

        def miss(p: Prediction, q: np.ndarray) -> float:
            return float(np.nanmean(np.abs(p.flow_ml_s - q)))

        return [
            SauceCalibration(
                t.id,
                raw[i],
                dict(b.properties),
                dict(a.properties),
                miss(b, flow[i]),
                miss(a, flow[i]),
                CALIBRATE_FLOW_CARRY * np.nan_to_num(flow[i] - a.flow_ml_s),
            )
            for i, (t, b, a) in enumerate(zip(trials, before, after))
        ]

    def predict_calibrated(
        self, features: np.ndarray, calibrations: list[SauceCalibration], flow_t_s: np.ndarray = FLOW_T_S
    ) -> list[Prediction]:
        """Predictions for features [n, 33] (each the exploration and total mass of the bottle
        to plan for, e.g. after the calibration squeeze or at another fill) with the sauce
        parameters of ``calibrations`` [n] (:meth:`calibrate`) instead of the encoder's; flow
        at ``flow_t_s``, s, plus each calibration's ``flow_offset_ml_s`` (floored at 0).

        The stacking curve stays the encoder's: a squeeze measures the flow, not the beads,
        and on held-out train liquids the calibrated parameters' stacking was worse on every
        world (reference 0.069 → 0.093, springback 0.088 → 0.113, meniscus 0.092 → 0.105 ml/cm
        at 75 steps; ``python bench/calibration_selection.py``, commit 177fa7a). They carry their
        calibration and no uncertainty band: the bands are calibrated for the encoder's
        errors, which a calibrated sauce no longer has."""
        if len(calibrations) != np.atleast_2d(features).shape[0]:
            raise ModelError(f"{len(calibrations)} calibrations for {np.atleast_2d(features).shape[0]} features")
        raw = np.stack([c.raw for c in calibrations])
        grid = np.asarray(flow_t_s, float)
        calibrated, encoder = self._predict(features, raw, grid), self._predict(features, None, grid)
        return [
            dataclasses.replace(
                p,
                flow_ml_s=np.maximum(p.flow_ml_s + np.interp(grid, FLOW_T_S, c.flow_offset_ml_s), 0.0),
                stacking_ml_cm=e.stacking_ml_cm,
                calibration=c,
            )
            for p, e, c in zip(calibrated, encoder, calibrations)
        ]

    @property
    def description(self) -> str:
        return f"greybox (kitchen-artist {self.config.version}, encoder only)"

    def predict(self, trial: Trial, liquid: DatasetLiquid | None = None) -> Prediction:
        """Prediction for one recorded trial (its exploration and total mass; ``liquid``
        is not used)."""
        return self.predict_features(trial_feature(trial)[None])[0]

    def check_cell(self, bottle: Bottle, profile: SqueezeProfile, allow_mismatch: bool = False) -> None:
        """Refuse a dataset or cell whose bottle or squeeze profile differs from the
        model's (DESIGN.md: a model is tied to both)."""
        check_cell_matches(self.bottle, self.squeeze_profile, bottle, profile, allow_mismatch)


def squeeze_flows(trials: list[Trial], density_g_ml: list[float]) -> np.ndarray:
    """The measured flow curves of ``trials``' squeezes over the scale, d(scale mass)/dt over
    ``density_g_ml`` (g/ml, one per trial), ml/s [n, 18]; ModelError naming a trial whose
    record gives none."""
    if len(density_g_ml) != len(trials):
        raise ModelError(f"calibration: {len(trials)} trials but {len(density_g_ml)} densities")
    measured = []
    for t, rho in zip(trials, density_g_ml):
        if not (np.isfinite(rho) and rho > 0):
            raise ModelError(f"trial {t.id}: density {rho} g/ml cannot turn its scale record into a flow curve")
        try:
            measured.append(measured_flow_curve(t.squeeze.scale_t_s, t.squeeze.scale_mass_g, float(rho)))
        except ValueError as exc:
            raise ModelError(f"trial {t.id}: its squeeze gives no flow curve to calibrate on ({exc})") from None
    return np.array(measured, float)


# Properties averaged in log space across an ensemble's members: positive, and spread over
# decades between sauces (the others, yield stress included, which may be 0, are averaged).
_LOG_MEAN_PROPERTIES = ("viscosity_cp_at_10_per_s", "consistency_pa_sn")
# The members share the bottle's measured liquid mass m and each has fill m / rho_j: the mean
# fill goes with the harmonic mean density, so the ensemble's fill x density is m, as a
# single fit's is.
_HARMONIC_MEAN_PROPERTIES = ("density_g_ml",)


def mean_predictions(per_member: Sequence[list[Prediction]]) -> list[Prediction]:
    """The ensemble's predictions from its members' [k][n]: the mean flow and stacking curves
    (a mean of increasing stacking curves still increases, so the planner can invert it),
    the members' properties averaged (:data:`_LOG_MEAN_PROPERTIES` geometrically,
    :data:`_HARMONIC_MEAN_PROPERTIES` harmonically; None when a member has none), and their
    bands' rows averaged when every member has one."""
    out = []
    for preds in zip(*per_member, strict=True):
        props: dict[str, float | None] = {}
        for key in preds[0].properties:
            values = [p.properties.get(key) for p in preds]
            if any(v is None for v in values):
                props[key] = None
            elif key in _LOG_MEAN_PROPERTIES:
                props[key] = float(np.exp(np.mean(np.log(np.maximum(np.array(values, float), 1e-30)))))
            elif key in _HARMONIC_MEAN_PROPERTIES:
                props[key] = float(1.0 / np.mean(1.0 / np.maximum(np.array(values, float), 1e-30)))
            else:
                props[key] = float(np.mean(np.array(values, float)))

        out.append(
            dataclasses.replace(
                preds[0],
                flow_ml_s=np.mean([p.flow_ml_s for p in preds], axis=0),
                stacking_ml_cm=np.mean([p.stacking_ml_cm for p in preds], axis=0),
                properties=props,
                flow_band_ml_s=_mean_band([p.flow_band_ml_s for p in preds]),
                stacking_band_ml_cm=_mean_band([p.stacking_band_ml_cm for p in preds]),
            )
        )
    return out


def _mean_band(bands: list[np.ndarray | None]) -> np.ndarray | None:
    """The rows' mean of the members' bands [2, T]; None unless every member has one."""
    if any(b is None for b in bands):
        return None
    return np.mean(np.array(bands, float), axis=0)


_T = TypeVar("_T")
_R = TypeVar("_R")


def side_by_side(fn: Callable[[_T], _R], items: Sequence[_T], workers: int | None = None) -> list[_R]:
    """``[fn(item) for item in items]`` in threads, ``workers`` at most (default: one per
    CPU core). JAX releases the GIL while a compiled program runs, so an ensemble's members
    fit, refine or calibrate at once on a multi-core CPU, each bit for bit what it gives
    alone. Where each call builds its own jitted programs, call the first member alone
    before (:func:`first_then_side_by_side`), so that it compiles what the others then find
    in the compilation cache instead of each compiling them at once."""
    if len(items) <= 1:
        return [fn(item) for item in items]
    with ThreadPoolExecutor(max_workers=min(len(items), workers or os.cpu_count() or 1)) as pool:
        return list(pool.map(fn, items))


def first_then_side_by_side(fn: Callable[[_T], _R], items: Sequence[_T]) -> list[_R]:
    """``[fn(item) for item in items]``: the first alone, then the others :func:`side_by_side`."""
    return [fn(items[0]), *side_by_side(fn, items[1:])] if items else []


class EnsembleModel:
    """Grey-box fits of one dataset with different seeds, averaged (``FitConfig.ensemble_members``).

    Each member is a whole :class:`GreyBoxModel` fitted with its own seed, and so with its
    own held-out liquids (which judge its early stopping and calibrate its bands), starting
    points and minibatches; the ensemble predicts the mean of their curves
    (:func:`mean_predictions`). Averaging removes the part of the error that is the fit
    seed's, not the model's: on held-out train liquids of every world three members beat the
    members' mean on flow, stacking and width (docs/model.md). Refinement and calibration run
    on every member (each its own sauce parameters) and average the results.

    MODEL_DIR: the first member is the directory itself (an older reader loads it alone); the
    others are ``members/<m>/`` inside it, named by its config.json's ``ensemble_members``.
    """

    method = "greybox"
    from_exploration = True

    def __init__(self, members: Sequence[GreyBoxModel]) -> None:
        if len(members) < 2:
            raise ModelError(f"an ensemble needs 2 or more members, got {len(members)}")
        first = members[0]
        for m in members[1:]:
            m.share_compiled(first)  # ModelError for a member of another cell
        self.members = tuple(members)
        self.config = first.config
        self.bottle = first.bottle
        self.squeeze_profile = first.squeeze_profile
        self.normaliser: Normaliser = first.normaliser

    @property
    def description(self) -> str:
        return f"greybox ensemble of {len(self.members)} (kitchen-artist {self.config.version}, encoder only)"

    def check_cell(self, bottle: Bottle, profile: SqueezeProfile, allow_mismatch: bool = False) -> None:
        check_cell_matches(self.bottle, self.squeeze_profile, bottle, profile, allow_mismatch)

    def feature_distance(self, features: np.ndarray) -> np.ndarray:
        return np.mean([m.feature_distance(features) for m in self.members], axis=0)

    def predict_features(self, features: np.ndarray, flow_t_s: np.ndarray = FLOW_T_S) -> list[Prediction]:
        """The members' mean predictions for features [n, 33] (flow at ``flow_t_s``, s)."""
        return mean_predictions([m.predict_features(features, flow_t_s) for m in self.members])

    def predict(self, trial: Trial, liquid: DatasetLiquid | None = None) -> Prediction:
        return self.predict_features(trial_feature(trial)[None])[0]

    def predict_refined(self, trials: list[Trial], steps: int | None = None) -> list[Prediction]:
        """Every member refined on each trial's exploration (:meth:`GreyBoxModel.predict_refined`), averaged."""
        return mean_predictions(first_then_side_by_side(lambda m: m.predict_refined(trials, steps), self.members))

    def calibrate(
        self, trials: list[Trial], density_g_ml: list[float], steps: int | None = None
    ) -> list[SauceCalibration]:
        """Every member calibrated on each trial (:meth:`GreyBoxModel.calibrate`): one
        :class:`SauceCalibration` per trial whose ``raw`` [k, 5] and ``flow_offset_ml_s``
        [k, 18] hold the members' own, with the ensemble's properties and flow errors."""
        per_member = first_then_side_by_side(lambda m: m.calibrate(trials, density_g_ml, steps), self.members)
        flow = squeeze_flows(trials, density_g_ml)
        features = np.array([trial_feature(t) for t in trials])
        before = self.predict_features(features)
        stacked = [
            dataclasses.replace(
                cals[0],
                raw=np.stack([c.raw for c in cals]),
                flow_offset_ml_s=np.stack([c.flow_offset_ml_s for c in cals]),
            )
            for cals in zip(*per_member)
        ]
        after = self.predict_calibrated(features, stacked)

        def miss(p: Prediction, q: np.ndarray) -> float:
            return float(np.nanmean(np.abs(p.flow_ml_s - q)))

        return [
            dataclasses.replace(
                c,
                before=dict(b.properties),
                after=dict(a.properties),
                flow_error_before_ml_s=miss(b, flow[i]),
                flow_error_after_ml_s=miss(a, flow[i]),
            )
            for i, (c, b, a) in enumerate(zip(stacked, before, after))
        ]

    def predict_calibrated(
        self, features: np.ndarray, calibrations: list[SauceCalibration], flow_t_s: np.ndarray = FLOW_T_S
    ) -> list[Prediction]:
        """Each member's :meth:`GreyBoxModel.predict_calibrated` with its own row of the
        calibrations' ``raw`` and ``flow_offset_ml_s``, averaged; each prediction carries the
        ensemble's calibration."""
        k = len(self.members)
        for c in calibrations:
            if np.shape(c.raw)[0] != k or np.ndim(c.raw) != 2:
                raise ModelError(f"calibration of {c.trial_id} is not one of this {k}-member ensemble's")
        per_member = [
            m.predict_calibrated(
                features,
                [dataclasses.replace(c, raw=c.raw[j], flow_offset_ml_s=c.flow_offset_ml_s[j]) for c in calibrations],
                flow_t_s,
            )
            for j, m in enumerate(self.members)
        ]
        return [dataclasses.replace(p, calibration=c) for p, c in zip(mean_predictions(per_member), calibrations)]


def trial_feature(trial: Trial) -> np.ndarray:
    """The 33-D feature of a recorded trial (its exploration and total mass), or ModelError."""
    try:
        return liquid_feature(trial.explore.t_s, trial.explore.torque_nm, trial.total_mass_g)
    except ValueError as exc:
        raise ModelError(f"trial {trial.id}: {exc}") from None


def write_model_dir(out_dir: Path, files: dict[str, bytes | str], *, overwrite: bool = False) -> None:
    """Write MODEL_DIR atomically: every file (name -> content) goes to a temporary folder
    beside it, which then replaces it; a failure leaves no partial directory."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise ModelError(f"{out_dir} exists; pass --overwrite to replace it or choose another --out")
    if "config.json" not in files:
        raise ModelError("a model directory needs a config.json")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        for name, content in files.items():
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)  # an ensemble's members/<m>/
            if isinstance(content, bytes):
                (tmp / name).write_bytes(content)
            else:
                (tmp / name).write_text(content)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def greybox_files(params: greybox.GreyBoxParams, config: ModelConfig, log: dict, sysid: dict) -> dict[str, bytes | str]:
    """The files of a grey-box MODEL_DIR."""
    from flax import serialization

    return {
        "params.msgpack": serialization.to_bytes(params),
        "config.json": config.to_json(),
        "training_log.json": json.dumps(log) + "\n",
        "sysid.json": json.dumps(sysid, indent=1) + "\n",
        "sysid.md": sysid_table(sysid),
    }


def save_model(
    out_dir: Path,
    params: greybox.GreyBoxParams,
    config: ModelConfig,
    log: dict,
    sysid: dict,
    *,
    overwrite: bool = False,
) -> None:
    """Write a grey-box MODEL_DIR atomically (:func:`write_model_dir`)."""
    write_model_dir(out_dir, greybox_files(params, config, log, sysid), overwrite=overwrite)


def sysid_table(sysid: dict) -> str:
    """Markdown table of the identified train liquids (with the stream excess their stacking
    labels were read with, ml, where the fit read one: ``FitConfig.stream_excess``)."""
    excess = any("stream_excess_ml" in p for p in sysid.values())
    head = "| liquid | η at 10 1/s (cP) | τ_y (Pa) | K (Pa·sⁿ) | n | ρ (g/ml) |"
    lines = [
        head + (" stream excess (ml) |" if excess else ""),
        "|---|---|---|---|---|---|" + ("---|" if excess else ""),
    ]
    for name, p in sysid.items():
        row = (
            f"| {name} | {p['viscosity_cp_at_10_per_s']:.4g} | {p['yield_stress_pa']:.3g} | "
            f"{p['consistency_pa_sn']:.3g} | {p['flow_index']:.2f} | {p['density_g_ml']:.3f} |"
        )
        if excess:
            row += f" {p['stream_excess_ml']:.2f} |" if "stream_excess_ml" in p else " – |"
        lines.append(row)
    return "\n".join(lines) + "\n"


def read_config(path: Path) -> ModelConfig:
    """The checked config.json of MODEL_DIR ``path`` (:meth:`ModelConfig.from_document`;
    the method's files present), or ModelError."""
    if not path.is_dir():
        raise ModelError(
            f"{path}: no such model directory; train one with python -m fit.train --data TRAIN.h5 --out {path}"
        )
    if not (path / "config.json").is_file():
        raise ModelError(f"{path}: missing config.json; the model directory is incomplete, train it again")
    try:
        document = json.loads((path / "config.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}/config.json: unreadable ({exc}); train the model again") from None
    method = document.get("method") if isinstance(document, dict) else None
    for name in _FILES.get(method, ()) if isinstance(method, str) else ():
        if not (path / name).is_file():
            raise ModelError(f"{path}: missing {name}; the model directory is incomplete, train it again")
    return ModelConfig.from_document(document, f"{path}/config.json")


def shape_mismatch(template: Any, params: Any) -> str | None:
    """The first leaf whose shape differs between two pytrees of one structure, as text."""
    import jax

    found = jax.tree_util.tree_flatten_with_path(template)[0]
    got = jax.tree_util.tree_leaves(params)
    for (path, want), have in zip(found, got):
        if tuple(want.shape) != tuple(np.shape(have)):
            return f"{jax.tree_util.keystr(path)} has shape {tuple(np.shape(have))}, expected {tuple(want.shape)}"
    return None


def _predictive_spread(config: ModelConfig):
    """Raw parameter offsets [S, 5] that the model's predictions average its curves over
    (``FitConfig.predictive_samples`` S, spread as config.json's ``encoder_error_raw``, the
    encoder's error second moment [5, 5] on held-out liquids), or None: fixed standard
    normal draws (seed 0, in antithetic pairs) through its Cholesky factor, so a prediction
    is deterministic."""
    import jax.numpy as jnp

    samples = int((config.document.get("fit") or {}).get("predictive_samples", 0))
    moment = config.document.get("encoder_error_raw")
    if samples <= 0 or moment is None:
        return None
    try:
        m = np.asarray(moment, float)
        chol = np.linalg.cholesky(m + 1e-6 * np.eye(m.shape[0]))
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ModelError(f"config.json: corrupt encoder_error_raw ({exc}); train the model again") from None
    # Antithetic pairs: the offsets average to exactly 0.
    half = np.random.default_rng(0).standard_normal(((samples + 1) // 2, m.shape[0]))
    z = np.concatenate([half, -half])[:samples]
    return jnp.asarray(z @ chol.T, jnp.float32)


def _band_calibration(config: ModelConfig) -> BandCalibration | None:
    """config.json's uncertainty calibration, or None (a model fitted without held-out
    liquids, or before bands existed). Raises ModelError on a corrupt one."""
    from fit.bands import BandCalibration

    doc = config.document.get("uncertainty")
    if doc is None:
        return None
    try:
        return BandCalibration.from_json(doc, "config.json")
    except ValueError as exc:
        raise ModelError(f"{exc}; train the model again") from None


def _load_greybox(path: Path, config: ModelConfig) -> GreyBoxModel | EnsembleModel:
    """The grey-box model of MODEL_DIR ``path``: an :class:`EnsembleModel` when its config
    lists members (``ensemble_members``: folders inside it, which list none themselves)."""
    model = _load_greybox_member(path, config)
    members = config.document.get("ensemble_members")
    if members is None:
        return model
    if not isinstance(members, list) or not members or not all(_is_member_dir(m) for m in members):
        raise ModelError(f"{path}/config.json: 'ensemble_members' must list members/<m> folders; train the model again")
    loaded = [model]
    for name in members:
        member_config = read_config(path / name)
        if member_config.document.get("ensemble_members") is not None:
            raise ModelError(f"{path / name}: an ensemble member lists members of its own; train the model again")
        loaded.append(_load_greybox_member(path / name, member_config))
    return EnsembleModel(loaded)


def _is_member_dir(name: object) -> bool:
    return isinstance(name, str) and name.startswith("members/") and name[len("members/") :].isdigit()


def _load_greybox_member(path: Path, config: ModelConfig) -> GreyBoxModel:
    """The one grey-box model whose parameters are ``path``/params.msgpack."""
    from flax import serialization

    from physics import greybox

    # The template's structure and shapes only, traced but not run (nothing compiled); the
    # residuals' bounds are the fit's (a model from before they were configurable: the defaults).
    fit = config.document.get("fit") or {}
    bounds = greybox.ResidualBounds(
        float(fit.get("flow_residual_ml_s", greybox.FLOW_RESIDUAL_ML_S)),
        float(fit.get("stacking_residual_log", greybox.STACKING_RESIDUAL_LOG)),
    )
    template = greybox.params_shapes(FEATURE_DIM, bounds)
    try:
        state = serialization.msgpack_restore((path / "params.msgpack").read_bytes())
        params = serialization.from_state_dict(template, with_default_cell_constants(state))
        problem = shape_mismatch(template, params)
    except Exception as exc:  # noqa: BLE001 — msgpack/flax raise many types on a damaged file
        problem = f"{type(exc).__name__}: {exc}"
    if problem is not None:
        if config.version != package_version():
            raise ModelError(
                f"{path}: trained with kitchen-artist {config.version}, whose grey-box parameters "
                f"differ from this version's ({package_version()}); train it again"
            )
        raise ModelError(f"{path}: corrupt model ({problem}); train it again")
    check_finite(path, params)
    return GreyBoxModel(params, config)


def with_default_cell_constants(state: Any) -> Any:
    """A params.msgpack state dict with each cell constant it lacks (nozzle, slosh, bead) at
    its default raw value: a model saved before a constant existed loads, and predicts as it
    did, because a constant is only ever added with the default that gives the law it
    generalises (``physics.bead``'s yield exponent 3/2: Liu & Mei's arrest). Anything else
    is left to the shape check."""
    from flax import serialization

    from physics import bead, nozzle, slosh

    if not isinstance(state, dict):
        return state
    defaults = {
        "nozzle": nozzle.init_nozzle_cell(),
        "slosh": slosh.init_slosh_cell(),
        "bead": bead.init_bead_cell(),
    }
    out = dict(state)
    for name, cell in defaults.items():
        if isinstance(out.get(name), dict):
            filled = {k: np.asarray(v) for k, v in serialization.to_state_dict(cell).items()}
            out[name] = {**filled, **out[name]}
    return out


def check_finite(path: Path, params: Any) -> None:
    """Refuse parameters with NaN or infinite leaves."""
    import jax

    leaves = jax.tree_util.tree_leaves(params)
    if not all(np.all(np.isfinite(np.asarray(x))) for x in leaves):
        raise ModelError(f"{path}/params.msgpack: non-finite parameters; train the model again")


def load_model(path: str | os.PathLike[str], method: str | None = None) -> Model:
    """Load MODEL_DIR of any method (dispatching on config.json's ``method``); a missing,
    incomplete or corrupt one raises :class:`ModelError`, and so does one of another
    method than ``method`` when that is given."""
    path = Path(path)
    config = read_config(path)
    if method is not None and config.method != method:
        raise ModelError(
            f"{path} is a {config.method} model, not {method}; pass a {method} "
            f"MODEL_DIR or train one with python -m fit.train --method {method}"
        )
    if config.method == "greybox":
        return _load_greybox(path, config)
    if config.method in ("paper-mlp", "pp"):
        from fit.baselines.paper_mlp import load_mlp_model

        return load_mlp_model(path, config)
    if config.method == "simple":
        from fit.baselines.simple import SimpleModel

        return SimpleModel(config, path)
    from fit.baselines.wf import WeightFeedbackModel

    return WeightFeedbackModel(config, path)


def base_config(
    bottle: Bottle, profile: SqueezeProfile, normaliser: Normaliser, seed: int, **extra: Any
) -> ModelConfig:
    """The config of a new grey-box model."""
    return ModelConfig.new(
        "greybox", bottle, profile, seed, normaliser=normaliser.to_json(), explore_dt_s=EXPLORE_DT_S, **extra
    )


def stacking_or_nan(liquid: DatasetLiquid | None) -> np.ndarray:
    """The measured (ground-truth) stacking curve of a dataset liquid at the 10 widths, ml/cm,
    NaN where the liquid has none (watery liquids) or none is given: the "+GT" curves of
    the methods without a stacking model."""
    from fit.data import stacking_curve_of

    curve = stacking_curve_of(liquid) if liquid is not None else None
    return curve if curve is not None else np.full(STACKING_WIDTHS_MM.size, np.nan)


def no_properties() -> dict[str, float | None]:
    """The interpretable estimates of a method that gives none (all null)."""
    return {k: None for k in PROPERTY_KEYS}
