"""The grey-box model: an encoder from the 33-D liquid feature to physical parameters,
the three physics blocks, and small bounded residual MLPs on the blocks' outputs.

    feature x, liquid mass m  --encoder-->  (tau_y, K, n, rho, h_wet), fill = m / rho
    liquid + nozzle cell      --nozzle-->   flow curve q(t) at 0..17 s  (+ residual)
    liquid + bead cell        --bead-->     stacking curve lambda(w) at 5..20 mm (+ residual)
    liquid + slosh cell       --slosh-->    exploration torque -> 33-D feature (reconstruction)

The fill is not a free output: the bottle's total mass minus the empty bottle's mass is
the liquid mass, so fill = m / rho exactly, and the encoder only has to tell the density.
Residuals are ``phys + bound * tanh(mlp)`` (the stacking one on the curve's level and its
log-increments, so it stays increasing) with zero-initialised last layers, so training
starts from the physics and the regulariser keeps the residuals small.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any, cast

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from physics import bead, nozzle, slosh
from physics.params import Geometry, Liquid, LiquidRaw, bounds_of, liquid_from_raw

Array = jax.Array
FLOW_RESIDUAL_ML_S = 0.25  # default: the flow residual can move a point by at most this
STACKING_RESIDUAL_LOG = 0.25  # ... the stacking curve's level and each log-increment by e^±0.25
N_LIQUID_RAW = 5  # yield stress, consistency, flow index, density, wetting height


class MLP(nn.Module):
    """A small MLP; the last layer starts at zero when ``zero_init`` (residuals)."""

    hidden: Sequence[int]
    out: int
    zero_init: bool = False

    @nn.compact
    def __call__(self, x: Array) -> Array:
        for width in self.hidden:
            x = nn.gelu(nn.Dense(width)(x))
        init = nn.initializers.zeros if self.zero_init else nn.initializers.lecun_normal()
        return nn.Dense(self.out, kernel_init=init)(x)

    def variable_shapes(self, in_dim: int) -> dict[str, Any]:
        """The structure of ``self.init(key, x)`` for inputs of ``in_dim`` entries, with
        ``jax.ShapeDtypeStruct`` leaves, without running flax's init: a compact module
        names its layers Dense_0, Dense_1, … (tests hold this to ``jax.eval_shape``)."""
        widths = (in_dim, *self.hidden, self.out)
        dtype = jnp.result_type(float)
        layers = {
            f"Dense_{i}": {"bias": jax.ShapeDtypeStruct((b,), dtype), "kernel": jax.ShapeDtypeStruct((a, b), dtype)}
            for i, (a, b) in enumerate(zip(widths[:-1], widths[1:]))
        }
        return {"params": layers}


ENCODER = MLP(hidden=(32,), out=N_LIQUID_RAW)
FLOW_RESIDUAL = MLP(hidden=(32,), out=18, zero_init=True)
STACKING_RESIDUAL = MLP(hidden=(32,), out=10, zero_init=True)


@dataclasses.dataclass(frozen=True)
class ResidualBounds:
    """How far the residual MLPs may move the physics' curves (fixed per model, from its
    fit configuration): a flow point by ± ``flow_ml_s`` ml/s; the stacking curve's level
    and each of its log-increments by a factor e^± ``stacking_log``."""

    flow_ml_s: float = FLOW_RESIDUAL_ML_S
    stacking_log: float = STACKING_RESIDUAL_LOG


@struct.dataclass
class GreyBoxParams:
    """Everything the grey-box model learns, and the residuals' fixed bounds (static: not a
    parameter, not saved in params.msgpack; config.json's fit configuration holds them)."""

    encoder: Any  # flax variables of ENCODER
    encoder_bias: Array  # [5]: raw-parameter offset (the system-identified mean)
    nozzle: nozzle.NozzleCell
    slosh: slosh.SloshCell
    bead: bead.BeadCell
    flow_residual: Any  # flax variables of FLOW_RESIDUAL
    stacking_residual: Any  # flax variables of STACKING_RESIDUAL
    bounds: ResidualBounds = struct.field(pytree_node=False, default=ResidualBounds())


def raw_to_liquid(raw5: Array, liquid_mass_g: Array, geom: Geometry) -> Liquid:
    """Liquid parameters from the 5 raw outputs [..., 5] (the fields of
    :class:`physics.params.LiquidRaw`, in order) and the measured liquid mass, g; the fill
    is mass / density, clipped into the bottle."""
    raw = LiquidRaw(*(raw5[..., i] for i in range(N_LIQUID_RAW)))
    density_g_ml = bounds_of(Liquid)["density_g_ml"].to_physical(raw.density)
    fill = jnp.clip(liquid_mass_g / density_g_ml, 0.02 * geom.capacity_ml, 0.98 * geom.capacity_ml)
    return liquid_from_raw(raw, fill)


def _apply(module: MLP, variables: Any, x: Array) -> Array:
    """``module.apply`` of one input (flax types its result loosely)."""
    return cast(Array, module.apply(variables, x))


def encode(params: GreyBoxParams, feature_norm: Array) -> Array:
    """Raw liquid parameters [..., 5] from the normalised feature [..., F]."""
    return _apply(ENCODER, params.encoder, feature_norm) + params.encoder_bias


def _squeeze_and_bead(
    params: GreyBoxParams,
    liquid: Liquid,
    geom: Geometry,
    command_mm: Array,
    flow_t_s: np.ndarray,
    widths_mm: np.ndarray,
) -> tuple[dict[str, Array], Array, Array]:
    """One squeeze and the bead law of one liquid: the rollout (``nozzle.simulate_flow``'s
    arrays on its grid), its measured flow at ``flow_t_s`` [len(flow_t_s)] ml/s and the
    stacking curve [len(widths_mm)] ml/cm."""
    rollout = nozzle.simulate_flow(params.nozzle, liquid, geom, command_mm)
    q = rollout["measured_flow_ml_s"][nozzle.grid_index(flow_t_s, command_mm.shape[0])]
    lam = bead.volume_per_length_ml_cm(params.bead, liquid, jnp.asarray(widths_mm))
    return rollout, q, lam


def physics_curves(
    params: GreyBoxParams,
    liquid: Liquid,
    geom: Geometry,
    command_mm: Array,
    flow_t_s: np.ndarray,
    widths_mm: np.ndarray,
) -> tuple[Array, Array]:
    """The physics blocks alone: flow curve [len(flow_t_s)] ml/s and stacking curve
    [len(widths_mm)] ml/cm of one liquid."""
    _, q, lam = _squeeze_and_bead(params, liquid, geom, command_mm, flow_t_s, widths_mm)
    return q, lam


def physics_curves_and_scale_flow(
    params: GreyBoxParams,
    liquid: Liquid,
    geom: Geometry,
    command_mm: Array,
    flow_t_s: np.ndarray,
    widths_mm: np.ndarray,
) -> tuple[Array, Array, Array]:
    """:func:`physics_curves` and, from the same squeeze, the measured flow on the
    rollout's whole grid (``nozzle.time_grid``): flow [len(flow_t_s)] ml/s, stacking
    [len(widths_mm)] ml/cm, measured flow [T] ml/s (for the scale's volume,
    ``nozzle.measured_volume_ml``, or the label's own smoothing,
    ``fit.data.flow_grid_operator``)."""
    rollout, q, lam = _squeeze_and_bead(params, liquid, geom, command_mm, flow_t_s, widths_mm)
    return q, lam, rollout["measured_flow_ml_s"]


def with_residuals(params: GreyBoxParams, feature_norm: Array, q_phys: Array, lam_phys: Array) -> tuple[Array, Array]:
    """Apply the bounded residual corrections to one trial's physics curves."""
    q_in = jnp.concatenate([feature_norm, q_phys])
    q = q_phys + params.bounds.flow_ml_s * jnp.tanh(_apply(FLOW_RESIDUAL, params.flow_residual, q_in))
    log_phys = jnp.log(jnp.maximum(lam_phys, 1e-4))
    lam_in = jnp.concatenate([feature_norm, log_phys])
    r = params.bounds.stacking_log * jnp.tanh(_apply(STACKING_RESIDUAL, params.stacking_residual, lam_in))
    # The residual moves the curve's level (r[0]) and scales each of its log-increments
    # (r[1:]) by a positive factor, so the corrected curve increases wherever the bead
    # law does: the planner inverts it (wider lines need more sauce).
    steps = jnp.diff(log_phys) * jnp.exp(r[1:])
    log_lam = log_phys[0] + r[0] + jnp.concatenate([jnp.zeros(1, log_phys.dtype), jnp.cumsum(steps)])
    return q, jnp.exp(log_lam)


def predict_one(
    params: GreyBoxParams,
    feature_norm: Array,
    liquid_mass_g: Array,
    geom: Geometry,
    command_mm: Array,
    flow_t_s: np.ndarray,
    widths_mm: np.ndarray,
    use_residuals: bool = True,
) -> tuple[Array, Array, Liquid]:
    """Flow curve, stacking curve and liquid parameters of one trial."""
    return predict_from_raw(
        params,
        feature_norm,
        encode(params, feature_norm),
        liquid_mass_g,
        geom,
        command_mm,
        flow_t_s,
        widths_mm,
        use_residuals,
    )


def predict_from_raw(
    params: GreyBoxParams,
    feature_norm: Array,
    raw5: Array,
    liquid_mass_g: Array,
    geom: Geometry,
    command_mm: Array,
    flow_t_s: np.ndarray,
    widths_mm: np.ndarray,
    use_residuals: bool = True,
) -> tuple[Array, Array, Liquid]:
    """:func:`predict_one` for given raw liquid parameters [5] (e.g. refined ones) instead
    of the encoder's: flow curve, stacking curve and liquid parameters of one trial."""
    liquid = raw_to_liquid(raw5, liquid_mass_g, geom)
    q, lam = physics_curves(params, liquid, geom, command_mm, flow_t_s, widths_mm)
    if use_residuals:
        q, lam = with_residuals(params, feature_norm, q, lam)
    return q, lam, liquid


def predict_with_flow_grid(
    params: GreyBoxParams,
    feature_norm: Array,
    raw5: Array,
    liquid_mass_g: Array,
    geom: Geometry,
    command_mm: Array,
    flow_t_s: np.ndarray,
    widths_mm: np.ndarray,
) -> tuple[Array, Array, Array, Liquid, Array]:
    """:func:`predict_from_raw` (with the residuals) that also returns the physics' flow on
    the whole integration grid (``nozzle.time_grid``), from the same one squeeze, so a
    caller can read the flow at other times without another rollout: (flow at ``flow_t_s``
    [18] ml/s, the physics' measured flow on the grid [T] ml/s, stacking curve
    [len(widths_mm)] ml/cm, liquid, the physics' outflow on the grid [T] ml/s: what leaves
    the nozzle, ahead of the measured flow by the learned scale lag). ``raw5`` [5]: the
    encoder's (:func:`encode`), refined or calibrated raw liquid parameters."""
    liquid = raw_to_liquid(raw5, liquid_mass_g, geom)
    rollout, q_phys, lam_phys = _squeeze_and_bead(params, liquid, geom, command_mm, flow_t_s, widths_mm)
    q, lam = with_residuals(params, feature_norm, q_phys, lam_phys)
    return q, rollout["measured_flow_ml_s"], lam, liquid, rollout["flow_ml_s"]


@functools.partial(jax.jit, static_argnums=1)
def _init_mlps(key: Array, feature_dim: int) -> tuple[Any, Any, Any]:
    """Encoder, flow-residual and stacking-residual weights from ``key``. Jitted: flax's
    init run op by op compiles each of its small operations."""
    k_enc, k_q, k_l = jax.random.split(key, 3)
    return (
        ENCODER.init(k_enc, jnp.zeros(feature_dim)),
        FLOW_RESIDUAL.init(k_q, jnp.zeros(feature_dim + FLOW_RESIDUAL.out)),
        STACKING_RESIDUAL.init(k_l, jnp.zeros(feature_dim + STACKING_RESIDUAL.out)),
    )


def init_params(
    key: Array, feature_dim: int, encoder_bias: Array | None = None, bounds: ResidualBounds = ResidualBounds()
) -> GreyBoxParams:
    """Fresh parameters: encoder and residuals from ``key``, cells at their defaults."""
    encoder, flow_residual, stacking_residual = _init_mlps(key, feature_dim)
    return GreyBoxParams(
        encoder=encoder,
        encoder_bias=jnp.zeros(N_LIQUID_RAW) if encoder_bias is None else jnp.asarray(encoder_bias),
        nozzle=nozzle.init_nozzle_cell(),
        slosh=slosh.init_slosh_cell(),
        bead=bead.init_bead_cell(),
        flow_residual=flow_residual,
        stacking_residual=stacking_residual,
        bounds=bounds,
    )


def params_shapes(feature_dim: int, bounds: ResidualBounds = ResidualBounds()) -> GreyBoxParams:
    """The structure of :func:`init_params` with ``jax.ShapeDtypeStruct`` leaves, nothing
    traced or compiled: the template to read a saved model into."""
    params = GreyBoxParams(
        encoder=ENCODER.variable_shapes(feature_dim),
        encoder_bias=jnp.zeros(N_LIQUID_RAW),
        nozzle=nozzle.init_nozzle_cell(),
        slosh=slosh.init_slosh_cell(),
        bead=bead.init_bead_cell(),
        flow_residual=FLOW_RESIDUAL.variable_shapes(feature_dim + FLOW_RESIDUAL.out),
        stacking_residual=STACKING_RESIDUAL.variable_shapes(feature_dim + STACKING_RESIDUAL.out),
        bounds=bounds,
    )
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), params)


def properties(liquid: Liquid) -> dict[str, Array]:
    """The interpretable estimates of ``ka.predictions/1``."""
    return {
        "viscosity_cp_at_10_per_s": liquid.apparent_viscosity_pa_s(10.0) * 1000.0,
        "yield_stress_pa": liquid.yield_stress_pa,
        "consistency_pa_sn": liquid.consistency_pa_sn,
        "flow_index": liquid.flow_index,
        "fill_ml": liquid.fill_ml,
        "density_g_ml": liquid.density_g_ml,
    }
