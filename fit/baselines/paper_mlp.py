"""The paper's method ("Ours" in Huang, Xiang & Yuan): two MLPs from the 33-D liquid
feature to the flow-rate curve (flow at each second, 0..17 s) and to the stacking curve
(volume per length at 10 widths, 5..20 mm) — ``--method paper-mlp``; and the paper's
*PP* baseline, the same two MLPs fed log10 of the true (viscometer) viscosity and the
true fill volume — ``--method pp``.

Exactly as published (paper.tex §IV-A.4): hidden layers (128, 32), Adam, 500 epochs,
batch 32, learning rate 0.005 decayed by 0.9 every 15 epochs, L1 loss, inputs and outputs
normalised. The activation is not stated; ReLU (PyTorch's usual choice) is used.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from fit.data import Normaliser, TrialArrays
from fit.model import (
    ModelConfig,
    ModelError,
    Prediction,
    check_cell_matches,
    check_finite,
    needs_more_than_features,
    no_properties,
    normaliser_from,
    on_flow_grid,
    rms_z_score,
    shape_mismatch,
)
from ka.config import Bottle, SqueezeProfile
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.dataset_records import Liquid, Trial
from ka.features import FEATURE_DIM, liquid_feature

HIDDEN = (128, 32)
EPOCHS = 500
BATCH_SIZE = 32
LEARNING_RATE = 0.005
DECAY_RATE = 0.9
DECAY_EVERY_EPOCHS = 15


class PaperMLP(nn.Module):
    """An MLP with the paper's hidden layers and a linear output."""

    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in HIDDEN:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


@dataclasses.dataclass
class FittedMLP:
    """One fitted MLP with its input and output standardisation."""

    params: Any  # flax variables of PaperMLP(out)
    x_norm: Normaliser
    y_norm: Normaliser
    out: int

    def __call__(self, x: np.ndarray) -> np.ndarray:
        z = PaperMLP(self.out).apply(self.params, jnp.asarray(self.x_norm(x), jnp.float32))
        return self.y_norm.inverse(np.asarray(z, dtype=float))


def learning_rate_schedule(steps_per_epoch: int) -> optax.Schedule:
    """0.005 × 0.9^(epoch // 15), as published."""
    return optax.exponential_decay(
        LEARNING_RATE, transition_steps=DECAY_EVERY_EPOCHS * steps_per_epoch, decay_rate=DECAY_RATE, staircase=True
    )


def fit_mlp(x: np.ndarray, y: np.ndarray, seed: int = 0, epochs: int = EPOCHS) -> FittedMLP:
    """Train one MLP on inputs [n, d] and targets [n, k] with the published recipe."""
    x_norm, y_norm = Normaliser.fit(x), Normaliser.fit(y)
    xs = jnp.asarray(x_norm(x), jnp.float32)
    ys = jnp.asarray(y_norm(y), jnp.float32)
    model = PaperMLP(y.shape[1])
    key = jax.random.PRNGKey(seed)
    params = model.init(key, xs[:1])
    steps_per_epoch = int(np.ceil(len(xs) / BATCH_SIZE))
    opt = optax.adam(learning_rate_schedule(steps_per_epoch))
    state = opt.init(params)

    def loss_fn(p, xb, yb, mask):
        err = jnp.abs(model.apply(p, xb) - yb).mean(axis=1)
        return jnp.sum(err * mask) / jnp.maximum(mask.sum(), 1.0)

    @jax.jit
    def epoch(p, s, perm):
        # One pass over the shuffled data in batches of 32 (the last batch padded and masked).
        n_pad = steps_per_epoch * BATCH_SIZE - len(xs)
        # (repeating the permutation: fewer than 32 trials need more padding than they have)
        idx = jnp.concatenate([perm, jnp.resize(perm, (n_pad,))])
        mask = jnp.concatenate([jnp.ones(len(xs)), jnp.zeros(n_pad)])

        def step(carry, b):
            p, s = carry
            sl = jax.lax.dynamic_slice(idx, (b * BATCH_SIZE,), (BATCH_SIZE,))
            m = jax.lax.dynamic_slice(mask, (b * BATCH_SIZE,), (BATCH_SIZE,))
            grads = jax.grad(loss_fn)(p, xs[sl], ys[sl], m)
            updates, s = opt.update(grads, s, p)
            return (optax.apply_updates(p, updates), s), None

        (p, s), _ = jax.lax.scan(step, (p, s), jnp.arange(steps_per_epoch))
        return p, s

    rng = np.random.default_rng(seed)
    for _ in range(epochs):
        params, state = epoch(params, state, jnp.asarray(rng.permutation(len(xs))))
    return FittedMLP(params, x_norm, y_norm, y.shape[1])


@dataclasses.dataclass
class PaperModel:
    """The paper's two MLPs."""

    flow: FittedMLP
    stacking: FittedMLP | None

    def predict(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flow curves [n, 18] ml/s and stacking curves [n, 10] ml/cm (NaN without stacking data)."""
        q = self.flow(features)
        lam = self.stacking(features) if self.stacking is not None else np.full((len(features), 10), np.nan)
        return q, lam


def fit_paper_model(
    features: np.ndarray,
    flow: np.ndarray,
    stacking: np.ndarray,
    has_stacking: np.ndarray,
    seed: int = 0,
    epochs: int = EPOCHS,
) -> PaperModel:
    """Fit both MLPs: the flow MLP on every trial, the stacking MLP on the trials of
    liquids with stacking data."""
    flow_mlp = fit_mlp(features, flow, seed, epochs)
    stack_mlp = (
        fit_mlp(features[has_stacking], stacking[has_stacking], seed + 1, epochs) if has_stacking.sum() >= 2 else None
    )
    return PaperModel(flow_mlp, stack_mlp)


# -- MODEL_DIR (paper-mlp and pp) ---------------------------------------------------------

INPUTS = {
    "paper-mlp": "the 33-D exploration feature (DATA_FORMAT.md §4)",
    "pp": "log10 of the viscometer reading (cP) and the true fill volume (ml)",
}


def pp_inputs(viscosity_cp: np.ndarray, fill_ml: np.ndarray) -> np.ndarray:
    """PP's input rows [n, 2]: log10 viscosity (cP) and fill (ml), as in paper.tex §IV-B.2."""
    return np.stack([np.log10(np.asarray(viscosity_cp, float)), np.asarray(fill_ml, float)], axis=1)


def method_inputs(method: str, arrays: TrialArrays) -> np.ndarray:
    """The MLPs' input rows for the trials of ``arrays``."""
    if method == "paper-mlp":
        return arrays.feature
    if not np.all(np.isfinite(arrays.viscosity_cp) & (arrays.viscosity_cp > 0)):
        raise ModelError(
            "method pp needs a viscometer reading (viscosity_cp > 0) for every train "
            "liquid; record it in /liquids/<name> or use --method paper-mlp"
        )
    return pp_inputs(arrays.viscosity_cp, arrays.fill_ml)


class MLPModel:
    """A loaded paper-mlp or pp model (the ``fit.model.Model`` protocol). Gives no
    interpretable estimates (all properties null)."""

    def __init__(self, mlps: PaperModel, config: ModelConfig) -> None:
        if config.method not in ("paper-mlp", "pp"):
            raise ModelError(f"a {config.method} config cannot make a paper-mlp or pp model")
        self.method = config.method
        self.mlps = mlps
        self.config = config
        self.bottle, self.squeeze_profile = config.bottle, config.squeeze_profile
        self.from_exploration = self.method == "paper-mlp"

    @property
    def description(self) -> str:
        what = (
            "the paper's two MLPs" if self.method == "paper-mlp" else "PP: the paper's MLPs on true viscosity and fill"
        )
        return f"{self.method} ({what}, kitchen-artist {self.config.version})"

    def check_cell(self, bottle: Bottle, profile: SqueezeProfile, allow_mismatch: bool = False) -> None:
        check_cell_matches(self.bottle, self.squeeze_profile, bottle, profile, allow_mismatch)

    def _predict_inputs(self, x: np.ndarray) -> list[Prediction]:
        q, lam = self.mlps.predict(np.atleast_2d(np.asarray(x, float)))
        return [
            Prediction(FLOW_T_S.copy(), q[i], STACKING_WIDTHS_MM.copy(), lam[i], no_properties())
            for i in range(q.shape[0])
        ]

    def feature_distance(self, features: np.ndarray) -> np.ndarray:
        if self.method != "paper-mlp":
            raise needs_more_than_features(self.method, "the liquid's viscometer reading and the true fill")
        # The flow MLP's input normaliser was learned on the train trials' 33-D features.
        return rms_z_score(self.mlps.flow.x_norm, features)

    def predict_features(self, features: np.ndarray, flow_t_s: np.ndarray = FLOW_T_S) -> list[Prediction]:
        if self.method != "paper-mlp":
            raise needs_more_than_features(self.method, "the liquid's viscometer reading and the true fill")
        rms_z_score(self.mlps.flow.x_norm, features)  # another feature length: a ModelError, not a broadcast
        return [on_flow_grid(p, flow_t_s) for p in self._predict_inputs(features)]

    def predict(self, trial: Trial, liquid: Liquid | None = None) -> Prediction:
        if self.method == "paper-mlp":
            try:
                x = liquid_feature(trial.explore.t_s, trial.explore.torque_nm, trial.total_mass_g)
            except ValueError as exc:
                raise ModelError(f"trial {trial.id}: {exc}") from None
            return self._predict_inputs(x[None])[0]
        if liquid is None or not np.isfinite(liquid.viscosity_cp) or liquid.viscosity_cp <= 0:
            raise ModelError(
                f"trial {trial.id}: method pp needs the liquid's viscometer reading "
                f"(viscosity_cp > 0); pass its dataset record with one"
            )
        return self._predict_inputs(pp_inputs(np.array([liquid.viscosity_cp]), np.array([trial.fill_ml])))[0]


def _mlp_state(m: FittedMLP | None) -> dict | None:
    return (
        None
        if m is None
        else {"params": m.params, "x_norm": m.x_norm.to_json(), "y_norm": m.y_norm.to_json(), "out": m.out}
    )


def mlp_files(
    method: str, mlps: PaperModel, bottle: Bottle, profile: SqueezeProfile, seed: int, **extra: Any
) -> tuple[ModelConfig, dict[str, bytes | str]]:
    """(config, files) of a paper-mlp or pp MODEL_DIR."""
    state = {"flow": _mlp_state(mlps.flow), "stacking": _mlp_state(mlps.stacking)}
    epochs = extra.pop("epochs", EPOCHS)
    config = ModelConfig.new(
        method,
        bottle,
        profile,
        seed,
        inputs=INPUTS[method],
        input_dim=int(mlps.flow.x_norm.mean.size),
        has_stacking_mlp=mlps.stacking is not None,
        recipe={
            "hidden": list(HIDDEN),
            "epochs": epochs,
            "batch_size": BATCH_SIZE,
            "learning_rate": LEARNING_RATE,
            "decay_rate": DECAY_RATE,
            "decay_every_epochs": DECAY_EVERY_EPOCHS,
            "loss": "L1",
            "activation": "relu",
        },
        **extra,
        normalisers={k: (None if v is None else {"x": v["x_norm"], "y": v["y_norm"]}) for k, v in state.items()},
    )
    params = {k: (None if v is None else v["params"]) for k, v in state.items()}
    return config, {
        "config.json": config.to_json(),
        "params.msgpack": serialization.to_bytes({k: v for k, v in params.items() if v is not None}),
    }


def _template(input_dim: int, out: int) -> Any:
    return jax.eval_shape(lambda: PaperMLP(out).init(jax.random.PRNGKey(0), jnp.zeros((1, input_dim), jnp.float32)))


def _fitted(path: Path, config: ModelConfig, params: Any, name: str, input_dim: int, out: int) -> FittedMLP:
    """The MLP ``name`` ("flow", "stacking") of a config, its normalisers checked against
    its input and output sizes."""
    where = f"{path}/config.json normalisers.{name}"
    norms = (config.extra("normalisers") or {}).get(name) or {}
    x_norm = normaliser_from(norms.get("x"), f"{where}.x", input_dim, f"{config.method} input")
    y_norm = normaliser_from(norms.get("y"), f"{where}.y", out, f"{name} curve")
    return FittedMLP(params[name], x_norm, y_norm, out)


def load_mlp_model(path: Path, config: ModelConfig) -> MLPModel:
    """Load a paper-mlp or pp MODEL_DIR (``fit.model.load_model`` dispatches here)."""
    try:
        dim = int(config.extra("input_dim"))
        with_stacking = bool(config.extra("has_stacking_mlp"))
        template = {"flow": _template(dim, FLOW_T_S.size)}
        if with_stacking:
            template["stacking"] = _template(dim, STACKING_WIDTHS_MM.size)
        params = serialization.from_bytes(template, (path / "params.msgpack").read_bytes())
        problem = shape_mismatch(template, params)
    except ModelError:
        raise
    except Exception as exc:  # noqa: BLE001 — msgpack/flax raise many types on a damaged file
        problem = f"{type(exc).__name__}: {exc}"
    if problem is not None:
        raise ModelError(f"{path}: corrupt model ({problem}); train it again")
    if config.method == "paper-mlp" and dim != FEATURE_DIM:
        raise ModelError(f"{path}: corrupt model (input_dim {dim}, the feature has {FEATURE_DIM}); train it again")
    check_finite(path, params)
    mlps = PaperModel(
        _fitted(path, config, params, "flow", dim, FLOW_T_S.size),
        _fitted(path, config, params, "stacking", dim, STACKING_WIDTHS_MM.size) if with_stacking else None,
    )
    return MLPModel(mlps, config)


def fit_mlp_method(
    method: str,
    arrays: TrialArrays,
    bottle: Bottle,
    profile: SqueezeProfile,
    seed: int = 0,
    epochs: int = EPOCHS,
    **extra: Any,
) -> tuple[MLPModel, dict[str, bytes | str]]:
    """Fit ``paper-mlp`` or ``pp`` on the train trials: (model, MODEL_DIR files)."""
    x = method_inputs(method, arrays)
    mlps = fit_paper_model(x, arrays.flow_ml_s, np.nan_to_num(arrays.stacking_ml_cm), arrays.has_stacking, seed, epochs)
    config, files = mlp_files(method, mlps, bottle, profile, seed, epochs=epochs, **extra)
    return MLPModel(mlps, config), files
