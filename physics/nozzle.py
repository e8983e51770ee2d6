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
is linearly implicit in p (Rosenbrock–Euler): stable for any stiffness at a 20 ms step.
The scale that measures the flow responds with a learned first-order lag, applied to
the model's output so that the predicted curve is comparable with the measured one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from physics.params import Geometry, Liquid, bounded, log_bounded, log_unbounded, unbounded

Array = jax.Array
G_M_S2 = 9.81
P_ATM_PA = 101_325.0
DT_S = 0.02  # integration step: within 0.03 ml/s of a 5 ms step (tests)
ORIENTATION_ALPHA = 0.8  # share of the yield pressure the plug holds at rest (estimated)


@struct.dataclass
class NozzleCell:
    """Learned constants of the squeeze (raw, unconstrained). Physical ranges in
    :func:`nozzle_physical`."""

    squeezed_length: Array
    spread: Array
    wall_mm: Array
    compliance: Array
    nozzle_length: Array
    polytropic: Array
    gripper_lag: Array
    scale_lag: Array
    neck: Array


_RANGES = {
    "squeezed_length": ("log", 0.005, 0.3),  # m: axial length of the squeezed section
    "spread": ("lin", 0.0, 6.0),  # m/m: extra squeezed length per indentation
    "wall_mm": ("lin", 0.0, 4.0),  # mm: both walls between the fingers
    "compliance": ("log", 1e-12, 2e-8),  # m³/Pa: the wall bulges under pressure
    "nozzle_length": ("log", 1e-3, 0.2),  # m: equivalent pipe length
    "polytropic": ("lin", 1.0, 1.4),  # -: isothermal .. adiabatic air
    "gripper_lag": ("log", 1e-3, 0.5),  # s: finger position loop
    "scale_lag": ("log", 1e-2, 2.0),  # s: scale and derivative smoothing
    "neck": ("log", 1e-3, 0.1),  # m: liquid column below the body
}
_DEFAULTS = {
    "squeezed_length": 0.05,
    "spread": 2.0,
    "wall_mm": 2.0,
    "compliance": 2e-9,
    "nozzle_length": 0.02,
    "polytropic": 1.2,
    "gripper_lag": 0.06,
    "scale_lag": 0.3,
    "neck": 0.025,
}


def _to_physical(name: str, raw: Array) -> Array:
    kind, lo, hi = _RANGES[name]
    return log_bounded(raw, lo, hi) if kind == "log" else bounded(raw, lo, hi)


def _to_raw(name: str, value: float) -> float:
    kind, lo, hi = _RANGES[name]
    return float(log_unbounded(value, lo, hi) if kind == "log" else unbounded(value, lo, hi))


def init_nozzle_cell(**physical: float) -> NozzleCell:
    """Raw cell parameters for physical values (defaults: a 16 oz LDPE squeeze bottle,
    estimated); keyword arguments override single fields."""
    values = {**_DEFAULTS, **physical}
    return NozzleCell(**{k: jnp.asarray(_to_raw(k, v), dtype=jnp.float32) for k, v in values.items()})


def nozzle_physical(cell: NozzleCell) -> dict[str, Array]:
    """The cell's parameters in physical units (names as in ``_RANGES``)."""
    return {name: _to_physical(name, getattr(cell, name)) for name in _RANGES}


def _safe_pow(x: Array, p: Array) -> Array:
    """x**p for x > 0, 0 otherwise, with finite gradients at x <= 0 (double where)."""
    positive = x > 0.0
    safe = jnp.where(positive, x, 1.0)
    return jnp.where(positive, safe**p, 0.0)


def hb_tube_flow_m3_s(
    dp_pa: Array, radius_m: Array, length_m: Array, yield_stress_pa: Array, consistency_pa_sn: Array, flow_index: Array
) -> Array:
    """Herschel–Bulkley flow through a tube, m³/s (Chhabra & Richardson §3.2).

    With wall stress tau_w = dp R / (2 L) and x = tau_w - tau_y > 0:
    Q = pi R³ n / (K^(1/n) tau_w³) x^(1+1/n) [x²/(1+3n) + 2 tau_y x/(1+2n) + tau_y²/(1+n)];
    Q = 0 when tau_w <= tau_y (no flow below dp = 2 tau_y L / R). Reduces to
    Hagen–Poiseuille for tau_y = 0, n = 1 and to Buckingham–Reiner for n = 1.
    """
    n = flow_index
    tau_w = dp_pa * radius_m / (2.0 * length_m)
    excess = tau_w - yield_stress_pa
    flowing = excess > 0.0
    tau_w_safe = jnp.where(flowing, tau_w, 1.0)
    x = jnp.where(flowing, excess, 1.0)
    bracket = x**2 / (1.0 + 3.0 * n) + 2.0 * yield_stress_pa * x / (1.0 + 2.0 * n) + yield_stress_pa**2 / (1.0 + n)
    q = jnp.pi * radius_m**3 * n / (consistency_pa_sn ** (1.0 / n) * tau_w_safe**3) * x ** (1.0 + 1.0 / n) * bracket
    return jnp.where(flowing, q, 0.0)


def squeezed_volume_m3(
    separation_mm: Array, radius_m: float, squeezed_length_m: Array, spread: Array, wall_mm: Array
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
      (through the scale lag), ``dispensed_ml``, ``pressure_pa``, ``air_ml``.
    """
    c = nozzle_physical(cell)
    radius = geom.radius_m
    rho = liquid.density_g_ml * 1000.0
    v_fill = liquid.fill_ml * 1e-6
    r_noz = geom.nozzle_radius_m
    kappa = c["polytropic"]

    def squeezed(d_mm: Array) -> Array:
        return squeezed_volume_m3(d_mm, radius, c["squeezed_length"], c["spread"], c["wall_mm"])

    def column_m(dispensed: Array) -> Array:
        return (v_fill - dispensed) / (jnp.pi * radius**2) + c["neck"]

    def flow(p: Array, dispensed: Array) -> Array:
        drive = p + rho * G_M_S2 * column_m(dispensed)
        return hb_tube_flow_m3_s(
            drive, r_noz, c["nozzle_length"], liquid.yield_stress_pa, liquid.consistency_pa_sn, liquid.flow_index
        )

    d0 = command_mm[0]
    head0 = rho * G_M_S2 * column_m(0.0)
    yield_dp = 2.0 * liquid.yield_stress_pa * c["nozzle_length"] / r_noz
    p0 = -head0 + ORIENTATION_ALPHA * jnp.minimum(head0, yield_dp)
    v_air0 = jnp.maximum(geom.capacity_m3 - squeezed(d0) - v_fill + c["compliance"] * p0, 1e-6 * geom.capacity_m3)
    gripper_decay = jnp.exp(-dt_s / c["gripper_lag"])
    scale_decay = jnp.exp(-dt_s / c["scale_lag"])

    def step(state: SqueezeState, cmd: Array) -> tuple[SqueezeState, dict[str, Array]]:
        d_new = cmd + (state.separation_mm - cmd) * gripper_decay
        source = (squeezed(d_new) - squeezed(state.separation_mm)) / dt_s  # m³/s squeezed
        v_air = jnp.maximum(
            v_air0
            - (squeezed(state.separation_mm) - squeezed(d0))
            + state.dispensed_m3
            + c["compliance"] * (state.pressure_pa - p0),
            1e-6 * geom.capacity_m3,
        )
        compliance = v_air / (kappa * (P_ATM_PA + state.pressure_pa)) + c["compliance"]
        q, dq_dp = jax.value_and_grad(flow)(state.pressure_pa, state.dispensed_m3)
        # Linearly implicit (Rosenbrock–Euler) step in p: stable however stiff R_h C is.
        dp = dt_s * (source - q) / (compliance + dt_s * dq_dp)
        p_new = state.pressure_pa + dp
        q_new = jnp.maximum(q + dq_dp * dp, 0.0)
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
    # overhead, so this halves the gradient's cost (loss and gradient of the physics on
    # 64 trials, the slosh scan done the same way: 35 -> 17 ms, min of 30).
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
    idx = np.clip(np.round(np.asarray(flow_t_s) / dt_s).astype(int), 0, command_mm.shape[0] - 1)
    return out["measured_flow_ml_s"][idx]


def pipe_yield_pressure_pa(cell: NozzleCell, liquid: Liquid, geom: Geometry) -> Array:
    """Pressure below which the nozzle holds the sauce: 2 tau_y L / R, Pa."""
    return 2.0 * liquid.yield_stress_pa * nozzle_physical(cell)["nozzle_length"] / geom.nozzle_radius_m


__all__ = [
    "NozzleCell",
    "init_nozzle_cell",
    "nozzle_physical",
    "hb_tube_flow_m3_s",
    "squeezed_volume_m3",
    "time_grid",
    "command_on_grid",
    "simulate_flow",
    "flow_curve_ml_s",
    "pipe_yield_pressure_pa",
    "DT_S",
]
