"""Fitted models on disk (MODEL_DIR), the one protocol they share, and the loader.

Every method (``greybox``, ``paper-mlp``, ``pp``, ``simple``, ``wf``; DATA_FORMAT.md §5)
writes a self-contained MODEL_DIR with at least ``config.json``: format ``ka.model/1``,
``method``, package version, seed, the bottle and squeeze profile the model is tied to,
and whatever the method needs (normalisers, fitted constants). The grey-box model adds
- ``params.msgpack``: the learned parameters (flax serialisation);
- ``training_log.json``: the loss terms of every stage;
- ``sysid.json`` and ``sysid.md``: the identified physical parameters of the train liquids;
the paper's MLPs (``paper-mlp``, ``pp``) add ``params.msgpack`` with both networks.

``load_model(path)`` dispatches on ``method`` and returns an object of the
:class:`Model` protocol; ``.predict(trial)`` gives the flow curve, the stacking curve and
the interpretable estimates of one trial; the planner and the runner use it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from fit.data import EXPLORE_DT_S, Normaliser
from ka.config import Bottle, SqueezeProfile
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, flow_at
from ka.dataset import Liquid as DatasetLiquid
from ka.dataset import Trial
from ka.features import liquid_feature
from physics import greybox, nozzle
from physics.params import geometry_of

MODEL_FORMAT = "ka.model/1"
METHODS = ("greybox", "paper-mlp", "pp", "simple", "wf")
# Files each method's MODEL_DIR must hold (config.json always).
# ka.predictions/1 property keys (DATA_FORMAT.md §2), in that order.
PROPERTY_KEYS = (
    "viscosity_cp_at_10_per_s",
    "yield_stress_pa",
    "consistency_pa_sn",
    "flow_index",
    "fill_ml",
    "density_g_ml",
)
_FILES = {
    "greybox": ("params.msgpack",),
    "paper-mlp": ("params.msgpack",),
    "pp": ("params.msgpack",),
    "simple": (),
    "wf": (),
}


# The flow grid the planner asks for: the contract's curve has 1 s knots, too coarse for the
# flow's onset in the first 2 s (measured: planning with the true flow on 1 s knots leaves an
# 11.5 % mean width error on the simulated cell, on 0.05 s knots 4.2 %).
PLAN_FLOW_T_S = np.round(np.arange(0.0, 17.0 + 1e-9, 0.05), 6)


class ModelError(ValueError):
    """A MODEL_DIR that is missing, incomplete or corrupt, or a trial it cannot predict."""


def package_version() -> str:
    try:
        return metadata.version("kitchen-artist")
    except metadata.PackageNotFoundError:
        return "unknown"


@dataclasses.dataclass(frozen=True)
class Prediction:
    """One trial's prediction.

    Attributes:
      flow_t_s: [18] s. flow_ml_s: [18] ml/s.
      widths_mm: [10] mm. stacking_ml_cm: [10] ml/cm.
      properties: interpretable estimates (``ka.predictions/1`` keys), None where unknown.
    """

    flow_t_s: np.ndarray
    flow_ml_s: np.ndarray
    widths_mm: np.ndarray
    stacking_ml_cm: np.ndarray
    properties: dict[str, float | None]


class Model(Protocol):
    """What every loaded model offers (the planner, the runner and ``fit.predict`` use only
    this).

    Attributes:
      method: one of :data:`METHODS`.
      config: the MODEL_DIR's config.json.
      bottle, squeeze_profile: the cell the model is tied to; ``squeeze_profile`` is the
        finger motion the planner must command for the curves to hold.
      from_exploration: True when an exploration and the total mass suffice to predict
        (``predict(trial)`` without a liquid, and ``predict_features``); False for methods
        that need more (PP: the viscometer reading and the true fill; WF: the squeeze's
        wrist force and the true density), which a runner cannot plan with.
      description: one line for ``ka.predictions/1``'s ``model`` field.
    """

    method: str
    config: dict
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


def rms_z_score(normaliser: Normaliser, features: np.ndarray) -> np.ndarray:
    """RMS z-score of features [n, d] under ``normaliser`` (d entries), [n]. A feature of
    another length is a ModelError, not a broadcast error."""
    x = np.atleast_2d(np.asarray(features, dtype=float))
    if x.shape[1] != normaliser.mean.shape[0]:
        raise ModelError(
            f"feature of {x.shape[1]} entries, but the model's normaliser has {normaliser.mean.shape[0]}; "
            f"use a model fitted on ka.dataset/1 features"
        )
    return np.sqrt(np.mean(normaliser(x) ** 2, axis=1))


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
    q: jax.Array, lam: jax.Array, props: dict[str, jax.Array], flow_t_s: np.ndarray = FLOW_T_S
) -> list[Prediction]:
    """One :class:`Prediction` per row of batched curves [n, T], [n, 10] and properties [n]."""
    q, lam = np.asarray(q, dtype=float), np.asarray(lam, dtype=float)
    props = {k: np.asarray(v, dtype=float) for k, v in props.items()}
    return [
        Prediction(
            np.array(flow_t_s, dtype=float),
            q[i],
            STACKING_WIDTHS_MM.copy(),
            lam[i],
            {k: float(v[i]) for k, v in props.items()},
        )
        for i in range(q.shape[0])
    ]


def on_flow_grid(prediction: Prediction, flow_t_s: np.ndarray) -> Prediction:
    """``prediction`` with its flow curve read at ``flow_t_s`` (PCHIP between its knots, as
    the planner joins them) — for models whose flow exists only at the contract's knots."""
    if np.array_equal(prediction.flow_t_s, flow_t_s):
        return prediction
    q = flow_at(np.asarray(flow_t_s, float), prediction.flow_t_s, prediction.flow_ml_s, extrapolate=True)
    return dataclasses.replace(prediction, flow_t_s=np.array(flow_t_s, dtype=float), flow_ml_s=q)


class GreyBoxModel:
    """A loaded grey-box model (the :class:`Model` protocol, plus test-time refinement)."""

    method = "greybox"
    from_exploration = True

    def __init__(self, params: greybox.GreyBoxParams, config: dict) -> None:
        self.params = params
        self.config = config
        self.bottle = Bottle.from_dict(config["bottle"])
        self.squeeze_profile = SqueezeProfile.from_dict(config["squeeze_profile"])
        self.normaliser = Normaliser.from_json(config["normaliser"])
        self.geom = geometry_of(self.bottle, self.squeeze_profile)
        command = jnp.asarray(nozzle.command_on_grid(self.geom), jnp.float32)
        geom = self.geom

        def one(x, mass_g):
            q, lam, liquid = greybox.predict_one(params, x, mass_g, geom, command, FLOW_T_S, STACKING_WIDTHS_MM)
            return q, lam, greybox.properties(liquid)

        def fine(x, mass_g, flow_t_s):
            # The physics on the fine grid; the residual, learned on the contract's knots,
            # interpolated between them (it is smooth and bounded; the physics carries the
            # fast onset of the flow that 1 s knots cannot show).
            q, lam, liquid = greybox.predict_one(params, x, mass_g, geom, command, FLOW_T_S, STACKING_WIDTHS_MM)
            q_phys, _ = greybox.physics_curves(params, liquid, geom, command, FLOW_T_S, STACKING_WIDTHS_MM)
            q_fine, _ = greybox.physics_curves(params, liquid, geom, command, flow_t_s, STACKING_WIDTHS_MM)
            return (
                q_fine + jnp.interp(jnp.asarray(flow_t_s), jnp.asarray(FLOW_T_S), q - q_phys),
                lam,
                greybox.properties(liquid),
            )

        self._predict_batch = jax.jit(jax.vmap(one))
        self._fine_batch: dict[tuple, object] = {}
        self._fine = fine

    def feature_distance(self, features: np.ndarray) -> np.ndarray:
        return rms_z_score(self.normaliser, features)

    def predict_features(self, features: np.ndarray, flow_t_s: np.ndarray = FLOW_T_S) -> list[Prediction]:
        """Predictions for features [n, 33] (their last column is the total mass, g), the
        flow curve at ``flow_t_s`` (s; default the contract's 0..17 s)."""
        features = np.atleast_2d(np.asarray(features, dtype=float))
        x = jnp.asarray(self.normaliser(features).astype(np.float32))
        mass = jnp.asarray((features[:, -1] - self.bottle.mass_empty_g).astype(np.float32))
        grid = np.asarray(flow_t_s, dtype=float)
        if np.array_equal(grid, FLOW_T_S):
            return _predictions(*self._predict_batch(x, mass))
        key = tuple(np.round(grid, 9))
        if key not in self._fine_batch:
            fine, t = self._fine, np.asarray(grid, np.float32)
            self._fine_batch[key] = jax.jit(jax.vmap(lambda xi, mi: fine(xi, mi, t)))
        return _predictions(*self._fine_batch[key](x, mass), flow_t_s=grid)

    @functools.cached_property
    def _physics(self):
        """The refinement's cell physics, one per model, so its jitted refinement is reused."""
        from fit.greybox_fit import Physics

        return Physics(self.geom, self.normaliser)

    def predict_refined(self, trials: list[Trial], steps: int | None = None) -> list[Prediction]:
        """Predictions after test-time refinement: each trial's liquid parameters are
        fitted to its own exploration through the torque model, starting from (and held
        near) the encoder's estimate (``fit.greybox_fit.refine_liquids``; ``steps``
        default ``REFINE_STEPS``). Measured on the simulated benchmark it lowers the fill
        error, and the flow error on held-out liquids, but not reliably on the test sauces
        (README)."""
        from fit.data import explore_grid
        from fit.greybox_fit import REFINE_STEPS, refine_liquids

        steps = REFINE_STEPS if steps is None else steps

        try:
            features = np.array([liquid_feature(t.explore.t_s, t.explore.torque_nm, t.total_mass_g) for t in trials])
        except ValueError as exc:
            raise ModelError(str(exc)) from None
        physics = self._physics
        x = jnp.asarray(self.normaliser(features), jnp.float32)
        mass = jnp.asarray(features[:, -1] - self.bottle.mass_empty_g, jnp.float32)
        angle = jnp.asarray(np.array([explore_grid(t.explore.t_s, t.explore.angle_rad) for t in trials]), jnp.float32)
        raw = refine_liquids(self.params, physics, x, mass, angle, jnp.asarray(features, jnp.float32), steps=steps)
        q, lam, liquid = jax.vmap(
            lambda xi, ri, mi: greybox.predict_from_raw(
                self.params, xi, ri, mi, self.geom, physics.command, FLOW_T_S, STACKING_WIDTHS_MM
            )
        )(x, raw, mass)
        return _predictions(q, lam, greybox.properties(liquid))

    @property
    def description(self) -> str:
        return f"greybox (kitchen-artist {self.config.get('version')}, encoder only)"

    def predict(self, trial: Trial, liquid: DatasetLiquid | None = None) -> Prediction:
        """Prediction for one recorded trial (its exploration and total mass; ``liquid``
        is not used)."""
        try:
            x = liquid_feature(trial.explore.t_s, trial.explore.torque_nm, trial.total_mass_g)
        except ValueError as exc:
            raise ModelError(f"trial {trial.id}: {exc}") from None
        return self.predict_features(x[None])[0]

    def check_cell(self, bottle: Bottle, profile: SqueezeProfile, allow_mismatch: bool = False) -> None:
        """Refuse a dataset or cell whose bottle or squeeze profile differs from the
        model's (DESIGN.md: a model is tied to both)."""
        check_cell_matches(self.bottle, self.squeeze_profile, bottle, profile, allow_mismatch)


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


def config_json(config: dict) -> str:
    return json.dumps(config, indent=1) + "\n"


def greybox_files(params: greybox.GreyBoxParams, config: dict, log: dict, sysid: dict) -> dict[str, bytes | str]:
    """The files of a grey-box MODEL_DIR."""
    return {
        "params.msgpack": serialization.to_bytes(params),
        "config.json": config_json(config),
        "training_log.json": json.dumps(log) + "\n",
        "sysid.json": json.dumps(sysid, indent=1) + "\n",
        "sysid.md": sysid_table(sysid),
    }


def save_model(
    out_dir: Path, params: greybox.GreyBoxParams, config: dict, log: dict, sysid: dict, *, overwrite: bool = False
) -> None:
    """Write a grey-box MODEL_DIR atomically (:func:`write_model_dir`)."""
    write_model_dir(out_dir, greybox_files(params, config, log, sysid), overwrite=overwrite)


def sysid_table(sysid: dict) -> str:
    """Markdown table of the identified train liquids."""
    lines = ["| liquid | η at 10 1/s (cP) | τ_y (Pa) | K (Pa·sⁿ) | n | ρ (g/ml) |", "|---|---|---|---|---|---|"]
    for name, p in sysid.items():
        lines.append(
            f"| {name} | {p['viscosity_cp_at_10_per_s']:.4g} | {p['yield_stress_pa']:.3g} | "
            f"{p['consistency_pa_sn']:.3g} | {p['flow_index']:.2f} | {p['density_g_ml']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def read_config(path: Path) -> dict:
    """The config.json of MODEL_DIR ``path`` (format and method checked), or ModelError."""
    if not path.is_dir():
        raise ModelError(
            f"{path}: no such model directory; train one with python -m fit.train --data TRAIN.h5 --out {path}"
        )
    if not (path / "config.json").is_file():
        raise ModelError(f"{path}: missing config.json; the model directory is incomplete, train it again")
    try:
        config = json.loads((path / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}/config.json: unreadable ({exc}); train the model again") from None
    if not isinstance(config, dict) or config.get("format") != MODEL_FORMAT:
        raise ModelError(f"{path}/config.json: not a {MODEL_FORMAT} model")
    method = config.get("method")
    if method not in METHODS:
        raise ModelError(
            f"{path}: unknown method {method!r} (known: {', '.join(METHODS)}); train the model again with this version"
        )
    for name in _FILES[method]:
        if not (path / name).is_file():
            raise ModelError(f"{path}: missing {name}; the model directory is incomplete, train it again")
    return config


def _load_greybox(path: Path, config: dict) -> GreyBoxModel:
    try:
        template = greybox.init_params(jax.random.PRNGKey(0), len(config["normaliser"]["mean"]))
        params = serialization.from_bytes(template, (path / "params.msgpack").read_bytes())
        Bottle.from_dict(config["bottle"]), SqueezeProfile.from_dict(config["squeeze_profile"])
    except Exception as exc:  # noqa: BLE001 — msgpack/flax raise many types on a damaged file
        written_by = config.get("version")
        if written_by is not None and written_by != package_version():
            raise ModelError(
                f"{path}: trained with kitchen-artist {written_by}, whose grey-box parameters "
                f"differ from this version's ({package_version()}); train it again"
            ) from None
        raise ModelError(f"{path}: corrupt model ({type(exc).__name__}: {exc}); train it again") from None
    check_finite(path, params)
    return GreyBoxModel(params, config)


def check_finite(path: Path, params) -> None:
    """Refuse parameters with NaN or infinite leaves."""
    leaves = jax.tree_util.tree_leaves(params)
    if not all(np.all(np.isfinite(np.asarray(x))) for x in leaves):
        raise ModelError(f"{path}/params.msgpack: non-finite parameters; train the model again")


def load_model(path: str | os.PathLike[str], method: str | None = None) -> Model:
    """Load MODEL_DIR of any method (dispatching on config.json's ``method``); a missing,
    incomplete or corrupt one raises :class:`ModelError`, and so does one of another
    method than ``method`` when that is given."""
    path = Path(path)
    config = read_config(path)
    if method is not None and config["method"] != method:
        raise ModelError(
            f"{path} is a {config['method']} model, not {method}; pass a {method} "
            f"MODEL_DIR or train one with python -m fit.train --method {method}"
        )
    if config["method"] == "greybox":
        return _load_greybox(path, config)
    if config["method"] in ("paper-mlp", "pp"):
        from fit.baselines.paper_mlp import load_mlp_model

        return load_mlp_model(path, config)
    if config["method"] == "simple":
        from fit.baselines.simple import SimpleModel

        return SimpleModel.from_config(path, config)
    from fit.baselines.wf import WeightFeedbackModel

    return WeightFeedbackModel.from_config(path, config)


def common_config(method: str, bottle: Bottle, profile: SqueezeProfile, seed: int, **extra) -> dict:
    """The part of config.json every method writes."""
    return {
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


def base_config(bottle: Bottle, profile: SqueezeProfile, normaliser: Normaliser, seed: int, **extra) -> dict:
    """The config.json of a new grey-box model."""
    return common_config(
        "greybox", bottle, profile, seed, normaliser=normaliser.to_json(), explore_dt_s=EXPLORE_DT_S, **extra
    )


def config_bottle_profile(path: Path, config: dict) -> tuple[Bottle, SqueezeProfile]:
    """The bottle and squeeze profile of a config, or ModelError for a damaged one."""
    try:
        return Bottle.from_dict(config["bottle"]), SqueezeProfile.from_dict(config["squeeze_profile"])
    except Exception as exc:  # noqa: BLE001 — a damaged config can fail in many ways
        raise ModelError(f"{path}: corrupt model ({type(exc).__name__}: {exc}); train it again") from None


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
