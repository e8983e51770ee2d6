"""Flow-rate curve under the fixed squeeze: finger separation -> bottle volume loss ->
air-pocket pressure (ideal gas + wall compliance) + hydrostatic head -> Herschel–Bulkley
pipe flow through the nozzle, integrated over the profile.

The state is (gauge pressure p, dispensed volume V, finger separation d, measured flow
q_m). With the squeezed volume S(d) and the total compliance C = V_air/(kappa p_abs) + C_w,

    dp/dt = (dS/dt - Q(p)) / C,      dV/dt = Q(p),

where Q is the Herschel–Bulkley tube flow (Chhabra & Richardson, "Non-Newtonian Flow and
Applied Rheology", §3.2; PHYSICS_NOTES §2) of an equivalent pipe of the bottle's orifice
radius and a learned length, zero below the yield pressure 2 tau_y L / R. The pressure
equation is stiff for runny liquids (time constant R_h C of milliseconds), so each step
is linearly implicit in p (Rosenbrock–Euler): stable for any stiffness at a 20 ms step;
its outflow is bounded by the mass balance above the stop pressure, and the rollout's
gradient is all finite or all zero per trial, for estimates at the edge of the parameter
box whose law is steep enough to overflow float32 (docs/model.md, "Two guards").
The scale that measures the flow responds with a learned first-order lag, applied to
the model's output so that the predicted curve is comparable with the measured one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.custom_derivatives import CustomVJPPrimal, SymbolicZero

from physics.params import Geometry, Liquid, learned, physical_params, to_physical, to_raw

Array = jax.Array
G_M_S2 = 9.81
P_ATM_PA = 101_325.0
DT_S = 0.02  # integration step: within 0.03 ml/s of a 5 ms step (tests)
ORIENTATION_ALPHA = 0.8  # share of the yield pressure the plug holds at rest (estimated)


@struct.dataclass
class NozzleCell:
    """Learned constants of the squeeze (raw, unconstrained): the raw twin of
    :class:`NozzleCellPhysical` (:func:`nozzle_cell_physical`). Each field a scalar."""

    squeezed_length: Array
    spread: Array
    wall_mm: Array
    compliance: Array
    nozzle_length: Array
    polytropic: Array
    gripper_lag: Array
    scale_lag: Array
    neck: Array


@physical_params(raw=NozzleCell)
class NozzleCellPhysical:
    """The squeeze constants in physical units; defaults: a 16 oz LDPE squeeze bottle
    (estimated).

    Attributes:
      squeezed_length_m: axial length of the squeezed section.
      spread_m_m: extra squeezed length per indentation.
      wall_mm: both walls between the fingers.
      compliance_m3_pa: the wall bulges under pressure.
      nozzle_length_m: length of the equivalent pipe.
      polytropic: exponent of the air pocket, isothermal (1) .. adiabatic (1.4).
      gripper_lag_s: time constant of the finger position loop.
      scale_lag_s: time constant of the scale and its derivative's smoothing.
      neck_m: liquid column below the body.
    """

    squeezed_length_m: Array = learned("squeezed_length", 0.005, 0.3, "m", log=True, default=0.05)
    spread_m_m: Array = learned("spread", 0.0, 6.0, "m/m", default=2.0)
    wall_mm: Array = learned("wall_mm", 0.0, 4.0, "mm", default=2.0)
    compliance_m3_pa: Array = learned("compliance", 1e-12, 2e-8, "m³/Pa", log=True, default=2e-9)
    nozzle_length_m: Array = learned("nozzle_length", 1e-3, 0.2, "m", log=True, default=0.02)
    polytropic: Array = learned("polytropic", 1.0, 1.4, "-", default=1.2)
    gripper_lag_s: Array = learned("gripper_lag", 1e-3, 0.5, "s", log=True, default=0.06)
    scale_lag_s: Array = learned("scale_lag", 1e-2, 2.0, "s", log=True, default=0.3)
    neck_m: Array = learned("neck", 1e-3, 0.1, "m", log=True, default=0.025)


def init_nozzle_cell(**physical: float) -> NozzleCell:
    """Raw cell parameters at the defaults of :class:`NozzleCellPhysical`, with any field
    overridden by keyword in physical units, e.g. ``init_nozzle_cell(compliance_m3_pa=1e-12)``.

    Raises:
      TypeError: an unknown field name (the message lists the valid ones).
    """
    return to_raw(NozzleCell, NozzleCellPhysical, **physical)


def nozzle_cell_physical(cell: NozzleCell) -> NozzleCellPhysical:
    """The cell's parameters in physical units (``physics.params.to_physical``)."""
    return to_physical(cell, NozzleCellPhysical)


def _safe_pow(x: Array, p: Array) -> Array:
    """x**p for x > 0, 0 otherwise, with finite gradients at x <= 0 (double where)."""
    positive = x > 0.0
    safe = jnp.where(positive, x, 1.0)
    return jnp.where(positive, safe**p, 0.0)


def hb_tube_flow_m3_s(
    dp_pa: Array | float,
    radius_m: Array | float,
    length_m: Array | float,
    yield_stress_pa: Array | float,
    consistency_pa_sn: Array | float,
    flow_index: Array | float,
) -> Array:
    """Herschel–Bulkley flow through a tube, m³/s (Chhabra & Richardson §3.2).

    With wall stress tau_w = dp R / (2 L) and x = tau_w - tau_y > 0:
    Q = pi R³ n / (K^(1/n) tau_w³) x^(1+1/n) [x²/(1+3n) + 2 tau_y x/(1+2n) + tau_y²/(1+n)];
    Q = 0 when tau_w <= tau_y (no flow below dp = 2 tau_y L / R). Reduces to
    Hagen–Poiseuille for tau_y = 0, n = 1 and to Buckingham–Reiner for n = 1.

    Evaluated as the exponential of its logarithm: the factors K^(1/n), tau_w³ and
    x^(1+1/n) span hundreds of decades for a thin, strongly shear-thinning estimate
    (K 1e-3 Pa·s^n, n 0.2), and multiplied out in float32 they under- and overflow, which
    made the gradient -inf or NaN just above the yield pressure. The excess stress is
    floored at 1e-6 tau_w (a flow 1e-12 of what tau_w alone would drive: no flow to
    speak of) so that the logarithm's derivative 1/x stays finite at the onset.
    """
    n = flow_index
    tau_w = dp_pa * radius_m / (2.0 * length_m)
    excess = tau_w - yield_stress_pa
    flowing = excess > 0.0
    tau_w_safe = jnp.where(flowing, tau_w, 1.0)
    x = jnp.where(flowing, jnp.maximum(excess, 1e-6 * tau_w_safe), 1.0)
    bracket = x**2 / (1.0 + 3.0 * n) + 2.0 * yield_stress_pa * x / (1.0 + 2.0 * n) + yield_stress_pa**2 / (1.0 + n)
    log_q = (
        jnp.log(jnp.pi * radius_m**3 * n)
        - jnp.log(consistency_pa_sn) / n
        - 3.0 * jnp.log(tau_w_safe)
        + (1.0 + 1.0 / n) * jnp.log(x)
        + jnp.log(bracket)
    )
    return jnp.where(flowing, jnp.exp(log_q), 0.0)


def squeezed_volume_m3(
    separation_mm: Array | np.ndarray | float,
    radius_m: float,
    squeezed_length_m: Array | float,
    spread: Array | float,
    wall_mm: Array | float,
) -> Array:
    """Volume the fingers take from a round bottle, m³: the section is pressed into a
    stadium of the same perimeter (area lost pi R² - (pi (R - g/2) g + pi g²/4) at inner
    gap g), over a squeezed length that grows with the indentation."""
    gap = jnp.clip((separation_mm - wall_mm) / 1000.0, 0.0, 2.0 * radius_m)
    area_lost = jnp.pi * radius_m**2 - (jnp.pi * (radius_m - gap / 2.0) * gap + jnp.pi * gap**2 / 4.0)
    indent = 2.0 * radius_m - gap
    return area_lost * (squeezed_length_m + spread * indent)


def time_grid(geom: Geometry, dt_s: float = DT_S) -> np.ndarray:
    """Integration grid over the squeeze profile, s: 0, dt, ..., duration."""
    steps = int(round(geom.duration_s / dt_s))
    return np.arange(steps + 1) * dt_s


def command_on_grid(geom: Geometry, dt_s: float = DT_S) -> np.ndarray:
    """The profile's commanded finger separation on :func:`time_grid`, mm (numpy: the
    profile is a known constant of the dataset)."""
    return np.interp(time_grid(geom, dt_s), geom.profile_t_s, geom.profile_mm)


@struct.dataclass
class SqueezeState:
    pressure_pa: Array
    dispensed_m3: Array
    separation_mm: Array
    measured_flow_m3_s: Array


def _finite_gradient(f: Callable[[Any, Any, Any], dict[str, Array]]) -> Callable[[Any, Any, Any], dict[str, Array]]:
    """``f(cell, liquid, command)`` with a gradient that is either all finite or all zero, per
    call (so per trial under vmap): the same values forward, the same gradient wherever it is
    finite.

    Why: for an estimate whose law is absurdly steep (a fit's start or its encoder at the
    edge of the parameter box) the rollout's sensitivity grows through the 850 steps until it
    overflows float32 (it is finite in float64), and one such trial's NaN made the fit skip its
    whole minibatch; a springback fit had one member skip 255 of its 300 end-to-end steps.
    Such a trial now gives no gradient through its squeeze for that step (its other terms,
    the viscometer and the exploration, still move it), and the minibatch trains.

    Where neither the cell nor the command is differentiated (a sauce's calibration or
    refinement: only its liquid is), the gradient is taken for the liquid alone, as plain differentiation would
    prune it: a VJP for every input had made a calibration 60 % slower."""

    @jax.custom_vjp
    def guarded(cell: Any, liquid: Any, command: Any) -> dict[str, Array]:
        return f(cell, liquid, command)

    def is_primal(leaf: Any) -> bool:
        return isinstance(leaf, CustomVJPPrimal)

    def forward(cell: Any, liquid: Any, command: Any) -> tuple[dict[str, Array], tuple[Any, ...]]:
        value = lambda tree: jax.tree_util.tree_map(lambda p: p.value, tree, is_leaf=is_primal)  # noqa: E731
        c, l, cmd = value(cell), value(liquid), value(command)
        if any(p.perturbed for p in jax.tree_util.tree_leaves((cell, command), is_leaf=is_primal)):
            out, vjp = jax.vjp(f, c, l, cmd)
            return out, (vjp,)
        out, vjp = jax.vjp(lambda liq: f(c, liq, cmd), l)
        return out, (vjp, jax.tree_util.tree_map(jnp.zeros_like, c), jnp.zeros_like(cmd))

    def backward(residual: tuple[Any, ...], cotangent: dict[str, Array]) -> tuple[Any, ...]:
        dense = jax.tree_util.tree_map(
            lambda t: jnp.zeros(t.shape, t.dtype) if isinstance(t, SymbolicZero) else t,
            cotangent,
            is_leaf=lambda t: isinstance(t, SymbolicZero),
        )
        grads = residual[0](dense)
        leaves = jax.tree_util.tree_leaves(grads)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves]))
        grads = jax.tree_util.tree_map(lambda g: jnp.where(finite, g, jnp.zeros_like(g)), grads)
        if len(residual) == 1:
            return tuple(grads)
        return residual[1], grads[0], residual[2]

    guarded.defvjp(forward, backward, symbolic_zeros=True)
    return guarded


def simulate_flow(
    cell: NozzleCell, liquid: Liquid, geom: Geometry, command_mm: Array, dt_s: float = DT_S
) -> dict[str, Array]:
    """Integrate the squeeze.

    Args:
      cell: learned squeeze constants.
      liquid: the sauce (scalars; vmap for batches).
      geom: bottle and profile (static).
      command_mm: commanded separation on the time grid, mm. Shape [T].
      dt_s: the grid's step, s.
    Returns:
      dict of arrays on the grid [T]: ``flow_ml_s`` (true outflow), ``measured_flow_ml_s``
      (through the scale lag), ``dispensed_ml``, ``pressure_pa``, ``air_ml``. Its gradient is
      all finite or all zero (:func:`_finite_gradient`).
    """
    return _finite_gradient(lambda c, l, cmd: _rollout(c, l, geom, cmd, dt_s))(cell, liquid, command_mm)


def _rollout(cell: NozzleCell, liquid: Liquid, geom: Geometry, command_mm: Array, dt_s: float) -> dict[str, Array]:
    """:func:`simulate_flow`'s integration, without the gradient guard."""
    c = nozzle_cell_physical(cell)
    radius = geom.radius_m
    rho = liquid.density_g_ml * 1000.0
    v_fill = liquid.fill_ml * 1e-6
    r_noz = geom.nozzle_radius_m
    kappa = c.polytropic

    def squeezed(d_mm: Array) -> Array:
        return squeezed_volume_m3(d_mm, radius, c.squeezed_length_m, c.spread_m_m, c.wall_mm)

    def column_m(dispensed: Array | float) -> Array:
        return (v_fill - dispensed) / (jnp.pi * radius**2) + c.neck_m

    def flow(p: Array, dispensed: Array) -> Array:
        drive = p + rho * G_M_S2 * column_m(dispensed)
        return hb_tube_flow_m3_s(
            drive, r_noz, c.nozzle_length_m, liquid.yield_stress_pa, liquid.consistency_pa_sn, liquid.flow_index
        )

    d0 = command_mm[0]
    head0 = rho * G_M_S2 * column_m(0.0)
    yield_dp = 2.0 * liquid.yield_stress_pa * c.nozzle_length_m / r_noz
    p0 = -head0 + ORIENTATION_ALPHA * jnp.minimum(head0, yield_dp)
    v_air0 = jnp.maximum(geom.capacity_m3 - squeezed(d0) - v_fill + c.compliance_m3_pa * p0, 1e-6 * geom.capacity_m3)
    gripper_decay = jnp.exp(-dt_s / c.gripper_lag_s)
    scale_decay = jnp.exp(-dt_s / c.scale_lag_s)

    def step(state: SqueezeState, cmd: Array) -> tuple[SqueezeState, dict[str, Array]]:
        d_new = cmd + (state.separation_mm - cmd) * gripper_decay
        source = (squeezed(d_new) - squeezed(state.separation_mm)) / dt_s  # m³/s squeezed
        v_air = jnp.maximum(
            v_air0
            - (squeezed(state.separation_mm) - squeezed(d0))
            + state.dispensed_m3
            + c.compliance_m3_pa * (state.pressure_pa - p0),
            1e-6 * geom.capacity_m3,
        )
        compliance = v_air / (kappa * (P_ATM_PA + state.pressure_pa)) + c.compliance_m3_pa
        q, dq_dp = jax.value_and_grad(flow)(state.pressure_pa, state.dispensed_m3)
        # Linearly implicit (Rosenbrock–Euler) step in p: stable however stiff R_h C is.
        dp = dt_s * (source - q) / (compliance + dt_s * dq_dp)
        p_new = state.pressure_pa + dp
        # What leaves in the step cannot exceed what the squeeze supplies plus what the air
        # pocket holds above the pressure at which the flow stops (mass balance: the flow
        # stops there, so p cannot fall below it). For a law at least linear in the excess
        # stress (HB, n <= 1) the linearised outflow is below this bound in exact
        # arithmetic; where the law is steep (K 4e-3 Pa·s^n, n 0.19) q + dq/dp·dp cancels
        # in float32, and the bound holds the step to the bottle's volume.
        stop_pa = yield_dp - rho * G_M_S2 * column_m(state.dispensed_m3)
        bound = jnp.maximum(source + compliance * (state.pressure_pa - stop_pa) / dt_s, 0.0)
        q_new = jnp.clip(q + dq_dp * dp, 0.0, bound)
        dispensed = state.dispensed_m3 + dt_s * q_new
        measured = q_new + (state.measured_flow_m3_s - q_new) * scale_decay
        new = SqueezeState(p_new, dispensed, d_new, measured)
        return new, {
            "flow_ml_s": q_new * 1e6,
            "measured_flow_ml_s": measured * 1e6,
            "dispensed_ml": dispensed * 1e6,
            "pressure_pa": p_new,
            "air_ml": v_air * 1e6,
        }

    init = SqueezeState(p0, jnp.zeros_like(p0), jnp.asarray(d0, dtype=p0.dtype), jnp.zeros_like(p0))
    # jax.checkpoint: the gradient recomputes each step instead of stacking its ~30
    # intermediates over the 850 steps; on the CPU the backward loop's cost is per-op
    # overhead, so recomputing is cheaper than storing (bench/step_bench.py).
    _, out = jax.lax.scan(jax.checkpoint(step), init, command_mm[1:])
    first = {
        "flow_ml_s": jnp.zeros_like(p0),
        "measured_flow_ml_s": jnp.zeros_like(p0),
        "dispensed_ml": jnp.zeros_like(p0),
        "pressure_pa": p0,
        "air_ml": v_air0 * 1e6,
    }
    return {k: jnp.concatenate([first[k][None], v]) for k, v in out.items()}


def flow_curve_ml_s(
    cell: NozzleCell, liquid: Liquid, geom: Geometry, command_mm: Array, flow_t_s: np.ndarray, dt_s: float = DT_S
) -> Array:
    """The model's measured flow-rate curve at ``flow_t_s`` (e.g. 0, 1, …, 17 s), ml/s."""
    out = simulate_flow(cell, liquid, geom, command_mm, dt_s)
    return out["measured_flow_ml_s"][grid_index(flow_t_s, command_mm.shape[0], dt_s)]


def measured_volume_ml(measured_flow_ml_s: Array, t_s: np.ndarray, dt_s: float = DT_S) -> Array:
    """Volume the scale has read by each time ``t_s`` (s) [K], ml: the measured flow on the
    :func:`time_grid` [T] (``simulate_flow``'s ``measured_flow_ml_s``) summed as the
    dispensed volume is (one step's flow times the step)."""
    return (jnp.cumsum(measured_flow_ml_s) * dt_s)[grid_index(t_s, measured_flow_ml_s.shape[0], dt_s)]


def grid_index(t_s: np.ndarray, n_steps: int, dt_s: float = DT_S) -> np.ndarray:
    """Index of the :func:`time_grid` point nearest each time ``t_s`` (s), clipped to the
    grid of ``n_steps`` points. Shape of ``t_s``."""
    return np.clip(np.round(np.asarray(t_s) / dt_s).astype(int), 0, n_steps - 1)


def pipe_yield_pressure_pa(cell: NozzleCell, liquid: Liquid, geom: Geometry) -> Array:
    """Pressure below which the nozzle holds the sauce: 2 tau_y L / R, Pa."""
    return 2.0 * liquid.yield_stress_pa * nozzle_cell_physical(cell).nozzle_length_m / geom.nozzle_radius_m


__all__ = [
    "NozzleCell",
    "NozzleCellPhysical",
    "init_nozzle_cell",
    "nozzle_cell_physical",
    "hb_tube_flow_m3_s",
    "squeezed_volume_m3",
    "time_grid",
    "command_on_grid",
    "simulate_flow",
    "flow_curve_ml_s",
    "grid_index",
    "measured_volume_ml",
    "pipe_yield_pressure_pa",
    "DT_S",
]
