"""The exploration torque model against analytic references: the linearised slosh as a
damped oscillator (under- and overdamped), statics by hand, the strip statics by brute
force, yield arrest against the quasi-static creep law, orderings by fill and viscosity,
gradients against finite differences, jit/vmap hygiene and the 33-D feature."""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE
from ka.features import feature_matrices, liquid_feature
from physics import slosh
from physics.params import Liquid, geometry_of

GEOM = geometry_of(DEFAULT_BOTTLE, DEFAULT_SQUEEZE)
G = slosh.G_M_S2

# --- tolerances -------------------------------------------------------------------------
# Symplectic Euler with exact damping: the frequency error is (ω dt)²/24 = 3.3e-6 at
# ω = 8.9 rad/s, dt = 1 ms (measured 3.3e-6); 2e-5 leaves room for the zero-crossing
# estimate.
OSC_FREQ_REL_TOL = 2e-5
# The per-step decay is exact (determinant e^{−2ζω dt}); reading it from sampled peaks on a
# 1 ms grid costs ~1e-5 (measured 7e-6).
OSC_DECAY_REL_TOL = 1e-4
# x_k lags the exact solution by half a step (position/velocity staggering): a phase
# error ω dt/2 = 4.4e-3 rad, so the waveform is off by ≤ 4.4e-3 of δ (measured 4.1e-3).
OSC_WAVEFORM_TOL = 6e-3
# Halving dt must quarter the frequency error (second order) within 10 %.
FREQ_ORDER_TOL = 0.1
# Overdamped: the same half-step lag, relative to the fast rate ω(ζ + √(ζ²−1)) dt/2 of the
# short initial transient; 1 % of δ is ~3x the measured 3e-3.
OVERDAMPED_WAVEFORM_TOL = 1e-2
# Statics: float64 rounding of ~10 terms, and a residual slosh amplitude e^{-ζωT}·δ that
# is < 1e-20 m after the 10 s pause at ζ ≈ 0.55.
STATIC_TORQUE_TOL_NM = 1e-9
# Strip statics vs a brute-force centroid on a 1600 x 400 grid (spacing 0.12 mm x
# 0.13 mm): the cut of the grid by the surface rounds each column by ≤ half a cell.
STRIP_CENTROID_TOL_M = 2e-4
# The regularised friction lets the liquid creep below yield at v_ε·atanh(δ/Δ_y): the
# final offset sits below Δ_y by ≤ 10 % after 3 s in the case used (measured 8.5 %).
YIELD_REL_TOL = 0.15
# Quasi-static creep law (overdamped limit, inertia dropped) vs the full model at ζ ≈ 3.7:
# the inertial transient shifts the curve by ≤ 0.2 mm (measured) of a 30 mm move.
QUASI_STATIC_TOL_M = 4e-4
# Central differences with h = 1e-5 (relative) in float64: truncation h² ~ 1e-10 and
# rounding 1e-16/h ~ 1e-11 relative; the Newton solves are converged to ~1e-12.
GRAD_REL_TOL = 1e-5
GRAD_ABS_TOL = 1e-9
# feature_jax vs ka.features.liquid_feature in float64: the same sums in another order.
FEATURE_REL_TOL = 1e-6
# float32 vs float64 torque: ~2000 steps of float32 (eps 6e-8) on ξ ~ 0.1 m.
FLOAT32_TOL_NM = 2e-4
# Saturated bounded transforms: float32 rounding of exp(log(bound)).
BOUND_SLACK = 1e-6
# vmap vs single calls: the same float32 program, batched.
VMAP_TOL_NM = 1e-6


# Jitted once per (shape, dtype, dt): eager calls would compile every op separately.
torque = jax.jit(slosh.torque_nm, static_argnames=("dt_s",))
rollout = jax.jit(slosh.liquid_com_rollout, static_argnames=("dt_s",))


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def water(**kw) -> Liquid:
    base = dict(
        yield_stress_pa=0.0,
        consistency_pa_sn=1e-3,
        flow_index=1.0,
        density_g_ml=1.0,
        fill_ml=300.0,
        wetting_height_mm=3.0,
    )
    base.update(kw)
    return Liquid(**{k: jnp.asarray(v) for k, v in base.items()})


def ketchup(**kw) -> Liquid:
    base = dict(yield_stress_pa=20.0, consistency_pa_sn=10.0, flow_index=0.3, density_g_ml=1.12)
    base.update(kw)
    return water(**base)


def min_jerk_angle(dt_s: float, duration_s: float = 11.0) -> np.ndarray:
    """The exploration: 90° in 1 s (minimum jerk), then hold. Shape [N]."""
    t = np.arange(int(round(duration_s / dt_s)) + 1) * dt_s
    s = np.clip(t, 0.0, 1.0)
    return np.pi / 2 * (10 * s**3 - 15 * s**4 + 6 * s**5)


def hold_angle(dt_s: float, duration_s: float, angle: float = np.pi / 2) -> jax.Array:
    return jnp.full(int(round(duration_s / dt_s)) + 1, angle)


def static_torque_by_hand(
    cell: slosh.SloshCell, liquid: Liquid, xi_liquid_m: float, u_liquid_m: float, theta: float
) -> float:
    """Rigid + gravity torque with the liquid at rest at (ξ, u), N·m (module docstring)."""
    p = slosh.slosh_cell_physical(cell)
    e, xi_g = float(p.lateral_offset_m), float(p.grip_xi_m)
    m_l = float(liquid.density_g_ml) * float(liquid.fill_ml) * 1e-3
    c, s = math.cos(theta), math.sin(theta)
    return (
        float(p.torque_bias_nm)
        + float(p.gripper_cos_nm) * c
        + float(p.gripper_sin_nm) * s
        - G * GEOM.bottle_mass_kg * (e * c - (GEOM.length_m / 2 - xi_g) * s)
        - G * m_l * ((e + u_liquid_m) * c - (xi_liquid_m - xi_g) * s)
    )


def deviation_m(cell, liquid, dt_s, duration_s, offset_m) -> tuple[np.ndarray, np.ndarray]:
    """Liquid CoM offset read from the torque while the bottle lies still: at θ = π/2 the
    torque deviation is g·m_l·sinθ·(ξ_c − ξ_eq)."""
    angle = hold_angle(dt_s, duration_s)
    tau = torque(cell, liquid, GEOM, angle, dt_s=dt_s, initial_offset_m=offset_m)
    tau_eq = torque(cell, liquid, GEOM, angle, dt_s=dt_s)
    m_l = float(liquid.density_g_ml) * float(liquid.fill_ml) * 1e-3
    t = np.arange(angle.size) * dt_s
    return t, np.asarray(tau - tau_eq) / (G * m_l)


def _frequency_and_decay(t: np.ndarray, x: np.ndarray) -> tuple[float, float]:
    """Damped angular frequency from zero crossings and decay rate from the peaks."""
    i = np.flatnonzero(np.sign(x[:-1]) != np.sign(x[1:]))
    tz = t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])
    omega_d = math.pi / np.mean(np.diff(tz))
    peaks = np.flatnonzero((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:])) + 1
    sigma = -np.polyfit(t[peaks], np.log(x[peaks]), 1)[0]
    return omega_d, sigma


# --- linearised slosh: analytic damped oscillator ----------------------------------------


def test_linear_slosh_matches_underdamped_oscillator(x64):
    cell = slosh.init_slosh_cell()
    liquid = water(consistency_pa_sn=0.03)  # corn-oil-like: ζ ≈ 0.05, no yield
    modes = slosh.slosh_modes(cell, liquid, GEOM)
    omega, zeta = float(modes.omega_hor_rad_s), float(modes.zeta_hor)
    assert 0.02 < zeta < 0.2 and 2 * np.pi * 1.1 < omega < 2 * np.pi * 1.7  # PHYSICS_NOTES §4
    delta, dt = 1e-3, 1e-3
    t, x = deviation_m(cell, liquid, dt, 6.0, delta)
    sigma, omega_d = zeta * omega, omega * math.sqrt(1 - zeta**2)
    ref = delta * np.exp(-sigma * t) * (np.cos(omega_d * t) + sigma / omega_d * np.sin(omega_d * t))
    assert np.max(np.abs(x - ref)) < OSC_WAVEFORM_TOL * delta
    omega_num, sigma_num = _frequency_and_decay(t, x)
    assert omega_num / omega_d - 1 == pytest.approx(0.0, abs=OSC_FREQ_REL_TOL)
    assert sigma_num / sigma - 1 == pytest.approx(0.0, abs=OSC_DECAY_REL_TOL)


def test_integrator_frequency_error_is_second_order(x64):
    cell = slosh.init_slosh_cell()
    liquid = water(consistency_pa_sn=0.03)
    modes = slosh.slosh_modes(cell, liquid, GEOM)
    omega, zeta = float(modes.omega_hor_rad_s), float(modes.zeta_hor)
    omega_d = omega * math.sqrt(1 - zeta**2)
    errors = []
    for dt in (8e-3, 4e-3):
        t, x = deviation_m(cell, liquid, dt, 6.0, 1e-3)
        errors.append(_frequency_and_decay(t, x)[0] / omega_d - 1)
    assert errors[0] / errors[1] == pytest.approx(4.0, rel=FREQ_ORDER_TOL)
    # The predicted leading term (ω dt)²/24 of symplectic Euler.
    assert errors[1] == pytest.approx((omega * 4e-3) ** 2 / 24, rel=0.1)


def test_overdamped_slosh_matches_analytic_creep(x64):
    cell = slosh.init_slosh_cell()
    liquid = water(consistency_pa_sn=30.0, density_g_ml=1.4)  # thick honey: ζ ≫ 1
    modes = slosh.slosh_modes(cell, liquid, GEOM)
    omega, zeta = float(modes.omega_hor_rad_s), float(modes.zeta_hor)
    assert zeta > 3.0
    delta, dt = 1e-3, 1e-3
    t, x = deviation_m(cell, liquid, dt, 6.0, delta)
    root = math.sqrt(zeta**2 - 1)
    slow, fast = omega * (zeta - root), omega * (zeta + root)
    ref = delta * (fast * np.exp(-slow * t) - slow * np.exp(-fast * t)) / (fast - slow)
    assert np.max(np.abs(x - ref)) < OVERDAMPED_WAVEFORM_TOL * delta
    assert np.all(np.diff(x) <= 0.0)  # creeps back, never overshoots


def test_stable_at_huge_damping_and_coarse_grid():
    """Pastes (ζ ~ 1e3) and the 20 ms training grid: finite, monotone, no ringing."""
    cell = slosh.init_slosh_cell(shear_rate_1_s=0.05)
    paste = water(consistency_pa_sn=500.0, flow_index=0.15, yield_stress_pa=0.0)
    assert float(slosh.slosh_modes(cell, paste, GEOM).zeta_hor) > 1e3
    t, x = deviation_m(cell, paste, 0.02, 11.0, 5e-3)
    assert np.all(np.isfinite(x)) and np.all(np.diff(x) <= 0.0) and x[-1] > 0.0


# --- statics ------------------------------------------------------------------------------


def test_strip_statics_regimes_match_cylinder_and_brute_force():
    R, L = GEOM.radius_m, GEOM.length_m
    # Nearly upright: the surface crosses both side walls, exact for the cylinder.
    f = 0.5
    h = f * L
    for theta in (0.0, 0.3, 0.9):
        xi, u = slosh.liquid_com_static(GEOM, f, theta)
        assert float(xi) == pytest.approx(h / 2 + R**2 * math.tan(theta) ** 2 / (8 * h), rel=1e-6)
        assert float(u) == pytest.approx(-(R**2) * math.tan(theta) / (4 * h), abs=1e-9)
    xi, _ = slosh.liquid_com_static(GEOM, f, np.pi / 2)
    assert float(xi) == pytest.approx(L / 2, rel=1e-6)
    # Every regime against a brute-force centroid of the strip below the tilted surface.
    W = slosh.STRIP_WIDTH_PER_RADIUS * R
    n_xi, n_u = 1600, 400
    gx, gu = np.meshgrid((np.arange(n_xi) + 0.5) / n_xi * L, (np.arange(n_u) + 0.5) / n_u * W - W / 2, indexing="ij")
    gx, gu = gx.ravel(), gu.ravel()
    for f in (0.08, 0.3, 0.5, 0.7, 0.93):
        for theta in (0.5, 1.0, 1.3, 1.5):
            order = np.argsort(gx * math.cos(theta) + gu * math.sin(theta), kind="stable")
            k = int(round(f * gx.size))
            xi, u = slosh.liquid_com_static(GEOM, f, theta)
            assert float(xi) == pytest.approx(gx[order[:k]].mean(), abs=STRIP_CENTROID_TOL_M)
            assert float(u) == pytest.approx(gu[order[:k]].mean(), abs=STRIP_CENTROID_TOL_M)


def test_strip_statics_continuous_across_regimes():
    theta = np.linspace(-0.05, np.pi / 2 + 0.05, 20001)  # 8e-5 rad steps
    for f in (0.05, 0.25, 0.5, 0.75, 0.95):
        xi, u = slosh.liquid_com_static(GEOM, f, jnp.asarray(theta))
        # |dξ/dθ| ≤ L/2 per rad (roughly), so one step moves ≤ 1e-5 m; a regime seam would jump.
        assert np.max(np.abs(np.diff(np.asarray(xi)))) < 2e-4
        assert np.max(np.abs(np.diff(np.asarray(u)))) < 2e-5


def test_torque_settles_to_statics_by_hand(x64):
    cell = slosh.init_slosh_cell()
    liquid = water(consistency_pa_sn=1.0)  # ζ ≈ 0.55: the slosh decays as e^{-ζωt} ~ e^{-49}
    dt = 5e-3
    angle = jnp.asarray(min_jerk_angle(dt))
    tau = torque(cell, liquid, GEOM, angle, dt_s=dt)
    # ξ_eq(π/2) = L/2 (u does not enter: cos θ = 0); start: ξ = h_up/2, u = 0.
    expected_end = static_torque_by_hand(cell, liquid, GEOM.length_m / 2, 0.0, np.pi / 2)
    h_up = float(liquid.fill_ml) * 1e-6 / (math.pi * GEOM.radius_m**2)
    expected_start = static_torque_by_hand(cell, liquid, h_up / 2, 0.0, 0.0)
    assert float(tau[-1]) == pytest.approx(expected_end, abs=STATIC_TORQUE_TOL_NM)
    assert float(tau[0]) == pytest.approx(expected_start, abs=STATIC_TORQUE_TOL_NM)
    # Magnitudes of the paper: starts near +0.1 N·m, settles at −0.3 … −0.5 N·m.
    assert 0.05 < float(tau[0]) < 0.15 and -0.5 < float(tau[-1]) < -0.3


def test_fuller_bottle_larger_plateau():
    dt = 5e-3
    angle = jnp.asarray(min_jerk_angle(dt))
    cell = slosh.init_slosh_cell()
    plateaus = [
        float(jnp.mean(torque(cell, water(fill_ml=v), GEOM, angle, dt_s=dt)[-200:]))
        for v in (130.0, 250.0, 380.0, 500.0)
    ]
    assert np.all(np.diff(np.abs(plateaus)) > 0.02)


def test_viscosity_slows_relaxation():
    dt = 5e-3
    angle = jnp.asarray(min_jerk_angle(dt))
    cell = slosh.init_slosh_cell()
    t = np.arange(angle.size) * dt
    end = t >= 1.0
    t63 = []
    for k in (0.5, 5.0, 50.0):
        liquid = water(consistency_pa_sn=k, density_g_ml=1.3)
        tau = np.asarray(torque(cell, liquid, GEOM, angle, dt_s=dt))
        final = static_torque_by_hand(cell, liquid, GEOM.length_m / 2, 0.0, np.pi / 2)
        gap = np.abs(tau[end] - final)
        t63.append(t[end][np.argmax(gap <= math.exp(-1) * gap[0])] - 1.0)
    assert t63[0] < t63[1] < t63[2]
    assert t63[2] > 3 * t63[1]  # creep: the relaxation time grows ~ with ν


# --- yield ------------------------------------------------------------------------------


def _yield_liquid(cell, target_offset_m: float, consistency: float) -> tuple[Liquid, slosh.SloshModes]:
    """A Newtonian-plus-yield liquid whose Δ_y is ``target_offset_m`` (Δ_y ∝ τ_y)."""
    unit = water(yield_stress_pa=1.0, consistency_pa_sn=consistency)
    tau_y = target_offset_m / float(slosh.slosh_modes(cell, unit, GEOM).yield_offset_m)
    liquid = water(yield_stress_pa=tau_y, consistency_pa_sn=consistency)
    return liquid, slosh.slosh_modes(cell, liquid, GEOM)


def test_yield_stress_stops_short(x64):
    cell = slosh.init_slosh_cell()
    dt, duration, start = 2e-3, 3.0, 0.03
    liquid, modes = _yield_liquid(cell, 0.01, consistency=3.0)  # ζ ≈ 1.3: no overshoot
    angle = hold_angle(dt, duration)
    traj = rollout(cell, liquid, GEOM, angle, dt_s=dt, initial_offset_m=start)
    offset = np.asarray(traj.xi_m - traj.xi_eq_m)
    delta_y = float(modes.yield_offset_m)
    assert offset[-1] == pytest.approx(delta_y, rel=YIELD_REL_TOL)
    assert offset[-1] <= delta_y * 1.001 and np.all(offset > 0.0)
    # The same liquid with (almost) no yield stress relaxes all the way.
    runny = liquid.replace(yield_stress_pa=jnp.asarray(1e-3))
    traj = rollout(cell, runny, GEOM, angle, dt_s=dt, initial_offset_m=start)
    assert abs(float(traj.xi_m[-1] - traj.xi_eq_m[-1])) < 0.02 * delta_y


def test_yield_arrest_follows_quasi_static_creep(x64):
    """Overdamped limit: v solves F_y tanh(v/v_ε) + 2ζω v = ω²δ; dδ/dt = −v."""
    cell = slosh.init_slosh_cell()
    dt, duration, start = 2e-3, 3.0, 0.03
    liquid, modes = _yield_liquid(cell, 0.01, consistency=10.0)  # ζ ≈ 3.7
    traj = rollout(cell, liquid, GEOM, hold_angle(dt, duration), dt_s=dt, initial_offset_m=start)
    offset = np.asarray(traj.xi_m - traj.xi_eq_m)
    omega, zeta = float(modes.omega_hor_rad_s), float(modes.zeta_hor)
    friction, c, v_eps = omega**2 * float(modes.yield_offset_m), 2 * zeta * omega, slosh.FRICTION_VELOCITY_M_S

    def creep_speed(d: float) -> float:
        bound = omega**2 * abs(d) / c + 1e-15
        return brentq(lambda v: friction * math.tanh(v / v_eps) + c * v - omega**2 * d, -bound, bound, xtol=1e-16)

    t = np.arange(offset.size) * dt
    ref = solve_ivp(
        lambda _, y: [-creep_speed(y[0])], (0.0, duration), [start], t_eval=t[::50], rtol=1e-10, atol=1e-13
    ).y[0]
    assert np.max(np.abs(offset[::50] - ref)) < QUASI_STATIC_TOL_M


# --- gradients -------------------------------------------------------------------------


GRAD_LIQUIDS = {
    "ketchup": dict(yield_stress_pa=20.0, consistency_pa_sn=10.0, flow_index=0.3, density_g_ml=1.12, fill_ml=300.0),
    "tiny_yield_newtonian": dict(
        yield_stress_pa=1e-3, consistency_pa_sn=0.05, flow_index=1.0, density_g_ml=1.0, fill_ml=250.0
    ),
}


@jax.jit
def _weighted_torque(cell, liquid, angle, weights):
    """A scalar loss that sees every sample of a 3 s exploration on a 10 ms grid."""
    return jnp.sum(weights * slosh.torque_nm(cell, liquid, GEOM, angle, 0.01))


_weighted_torque_grad = jax.jit(jax.grad(_weighted_torque, argnums=(0, 1)))


@pytest.mark.parametrize("name", list(GRAD_LIQUIDS))
def test_gradients_match_finite_differences(x64, name):
    angle = jnp.asarray(min_jerk_angle(0.01, duration_s=3.0))
    weights = jnp.asarray(np.random.default_rng(0).standard_normal(angle.size))
    cell = slosh.init_slosh_cell()
    liquid = water(**GRAD_LIQUIDS[name])

    def loss(c, lq):
        return _weighted_torque(c, lq, angle, weights)

    grad_cell, grad_liquid = _weighted_torque_grad(cell, liquid, angle, weights)
    for field in slosh.SloshCell.__dataclass_fields__:
        h = 1e-5
        v = getattr(cell, field)
        fd = (loss(cell.replace(**{field: v + h}), liquid) - loss(cell.replace(**{field: v - h}), liquid)) / (2 * h)
        np.testing.assert_allclose(
            getattr(grad_cell, field), fd, rtol=GRAD_REL_TOL, atol=GRAD_ABS_TOL, err_msg=f"cell.{field}"
        )
    for field in Liquid.__dataclass_fields__:
        v = getattr(liquid, field)
        h = 1e-5 * max(abs(float(v)), 1e-3)
        fd = (loss(cell, liquid.replace(**{field: v + h})) - loss(cell, liquid.replace(**{field: v - h}))) / (2 * h)
        np.testing.assert_allclose(
            getattr(grad_liquid, field), fd, rtol=GRAD_REL_TOL, atol=GRAD_ABS_TOL, err_msg=f"liquid.{field}"
        )


_sum_sq_grad = jax.jit(jax.grad(lambda c, lq, a: jnp.sum(slosh.torque_nm(c, lq, GEOM, a, 0.02) ** 2), argnums=(0, 1)))


@pytest.mark.parametrize(
    "override",
    [
        dict(fill_ml=0.0),
        dict(fill_ml=1e-3),
        dict(consistency_pa_sn=0.0),
        dict(yield_stress_pa=0.0, flow_index=1.0),
        dict(fill_ml=600.0),
    ],
)
def test_finite_at_singular_points(override):
    dt = 0.02
    angle = jnp.asarray(min_jerk_angle(dt))
    cell = slosh.init_slosh_cell()
    liquid = water(**override)
    tau = torque(cell, liquid, GEOM, angle, dt_s=dt)
    grads = _sum_sq_grad(cell, liquid, angle)
    assert np.all(np.isfinite(tau))
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))


def test_float32_default_matches_float64():
    dt = 5e-3
    angle = min_jerk_angle(dt)
    liquid32 = ketchup()
    tau32 = torque(slosh.init_slosh_cell(), liquid32, GEOM, jnp.asarray(angle), dt_s=dt)
    assert tau32.dtype == jnp.float32
    with jax.enable_x64(True):
        liquid64 = jax.tree.map(lambda a: jnp.asarray(np.asarray(a), jnp.float64), liquid32)
        tau64 = torque(slosh.init_slosh_cell(), liquid64, GEOM, jnp.asarray(angle), dt_s=dt)
        assert tau64.dtype == jnp.float64
        tau64 = np.asarray(tau64)
    assert np.max(np.abs(np.asarray(tau32) - tau64)) < FLOAT32_TOL_NM


# --- jit / vmap hygiene -------------------------------------------------------------------


def test_jit_traces_once():
    dt = 5e-3
    traces = []

    @jax.jit
    def run(cell, liquid, angle):
        traces.append(1)  # Python side effect: runs only while tracing
        return slosh.torque_nm(cell, liquid, GEOM, angle, dt)

    angle = min_jerk_angle(dt)
    a = run(slosh.init_slosh_cell(), water(), jnp.asarray(angle))
    b = run(
        slosh.init_slosh_cell(inertia_kg_m2=0.01, grip_xi_m=0.12), ketchup(fill_ml=420.0), jnp.asarray(angle * 1.02)
    )
    b.block_until_ready()
    assert len(traces) == 1 and not np.allclose(a, b)


def test_vmap_over_liquids_equals_single_calls():
    dt = 5e-3
    cell = slosh.init_slosh_cell()
    liquids = [water(), ketchup(fill_ml=200.0), water(consistency_pa_sn=5.0, fill_ml=450.0, density_g_ml=1.3)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *liquids)
    base = min_jerk_angle(dt)
    angles = jnp.asarray(np.stack([base, base * 0.99, base * 1.01]))
    batched = jax.jit(jax.vmap(lambda lq, a: slosh.torque_nm(cell, lq, GEOM, a, dt)))(batch, angles)
    for i, liquid in enumerate(liquids):
        single = torque(cell, liquid, GEOM, angles[i], dt_s=dt)
        np.testing.assert_allclose(batched[i], single, atol=VMAP_TOL_NM)


def test_jitted_call_is_fast():
    """One 11 s torque at dt = 5 ms after compilation (the fitting loop's unit of cost).
    Generous bound: ~1 ms on a laptop CPU."""
    dt = 5e-3
    cell, liquid, angle = slosh.init_slosh_cell(), ketchup(), jnp.asarray(min_jerk_angle(dt))
    torque(cell, liquid, GEOM, angle, dt_s=dt).block_until_ready()
    start = time.perf_counter()
    for _ in range(20):
        torque(cell, liquid, GEOM, angle, dt_s=dt).block_until_ready()
    assert (time.perf_counter() - start) / 20 < 0.05


# --- parameters ---------------------------------------------------------------------------


def test_modes_magnitudes():
    """PHYSICS_NOTES §4: 16 oz bottle upright ≈ 3.7 Hz; lying 1.1–1.7 Hz for 2–5 cm depth;
    water ζ ≈ 0.006 + base; honey overdamped; the segment depth of a half-full cylinder = R."""
    cell = slosh.init_slosh_cell()
    w = slosh.slosh_modes(cell, water(), GEOM)
    assert float(w.omega_up_rad_s) / (2 * np.pi) == pytest.approx(3.8, abs=0.15)
    for fill in (130.0, 300.0, 500.0):
        f_hor = float(slosh.slosh_modes(cell, water(fill_ml=fill), GEOM).omega_hor_rad_s) / (2 * np.pi)
        assert 1.0 < f_hor < 1.75
    assert 0.005 < float(w.zeta_hor) < 0.02
    honey = slosh.slosh_modes(cell, water(consistency_pa_sn=10.0, density_g_ml=1.42), GEOM)
    assert float(honey.zeta_hor) > 1.0
    half = math.pi * GEOM.radius_m**2 * GEOM.length_m * 1e6 / 2
    assert float(slosh.slosh_modes(cell, water(fill_ml=half), GEOM).depth_m) == pytest.approx(GEOM.radius_m, rel=1e-5)


def test_rejects_non_vector_angle():
    with pytest.raises(ValueError, match="1-D array of at least 3 samples"):
        slosh.torque_nm(slosh.init_slosh_cell(), water(), GEOM, jnp.zeros((2, 100)), 0.01)


# --- resampling and the feature -----------------------------------------------------------


@pytest.mark.parametrize("clock", ["1000hz", "500hz", "irregular"])
def test_resample_uniform(clock):
    rng = np.random.default_rng(3)
    if clock == "1000hz":
        t = np.arange(11000) / 1000.0  # ends at 10.999 s
    elif clock == "500hz":
        t = np.arange(5501) / 500.0
    else:
        t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, 12000))
        t = t[t <= 11.0005] - t[0]
    values = 0.3 - 0.05 * t  # linear: interpolation is exact
    grid, out = slosh.resample_uniform(t, values, 5e-3)
    assert grid.shape == (2201,) and grid[-1] == pytest.approx(11.0)
    inside = grid <= t[-1]
    np.testing.assert_allclose(out[inside], 0.3 - 0.05 * grid[inside], atol=1e-12)
    np.testing.assert_allclose(out[~inside], values[-1], atol=1e-12)


def test_resample_uniform_rejects_bad_records():
    t = np.arange(5000) / 1000.0
    with pytest.raises(ValueError, match="pass a shorter duration_s"):
        slosh.resample_uniform(t, np.zeros_like(t), 5e-3)
    with pytest.raises(ValueError, match="must increase strictly"):
        slosh.resample_uniform(t[::-1], np.zeros_like(t), 5e-3, duration_s=4.0)
    with pytest.raises(ValueError, match="same length"):
        slosh.resample_uniform(t, np.zeros(3), 5e-3, duration_s=4.0)


def test_feature_jax_equals_liquid_feature(x64):
    dt = 5e-3
    grid = np.arange(2201) * dt
    rng = np.random.default_rng(7)
    signal = 0.1 * rng.standard_normal(grid.size) + 0.05 * np.sin(2 * np.pi * 1.37 * grid)
    ops = feature_matrices(grid)
    ref = liquid_feature(grid, signal, 412.5)
    direct = slosh.feature_jax(ops, jnp.asarray(signal), 412.5)  # numpy operators
    jitted = jax.jit(slosh.feature_jax)(slosh.feature_ops_jax(ops), jnp.asarray(signal), 412.5)
    for got in (direct, jitted):
        np.testing.assert_allclose(np.asarray(got), ref, rtol=FEATURE_REL_TOL, atol=1e-12)


def test_feature_gradient_finite_at_zero_torque():
    dt = 0.02
    ops = feature_matrices(np.arange(551) * dt)
    grad = jax.grad(lambda x: jnp.sum(slosh.feature_jax(ops, x, 400.0)))(jnp.zeros(551))
    assert np.all(np.isfinite(grad))


def test_torque_feature_composes(x64):
    dt = 5e-3
    grid = np.arange(2201) * dt
    ops = feature_matrices(grid)
    cell, liquid = slosh.init_slosh_cell(), ketchup()
    angle = jnp.asarray(min_jerk_angle(dt))
    feature = jax.jit(lambda c, lq, a: slosh.torque_feature(c, lq, GEOM, a, dt, ops, 374.0))(cell, liquid, angle)
    tau = np.asarray(torque(cell, liquid, GEOM, angle, dt_s=dt))
    expected = liquid_feature(grid, tau, 374.0)
    noise = float(slosh.slosh_cell_physical(cell).noise_nm)
    expected[11:32] = np.sqrt(expected[11:32] ** 2 + noise**2)  # the sensor's noise floor
    np.testing.assert_allclose(feature, expected, rtol=FEATURE_REL_TOL, atol=1e-12)


def test_sensor_noise_floor_fills_empty_bins_only(x64):
    """A still torque reads the noise floor in every spectrum bin; a strong line is not
    changed by it; rotation torques and mass pass through."""
    cell = slosh.init_slosh_cell(noise_nm=1e-4)
    feature = jnp.concatenate([jnp.full(11, -0.3), jnp.zeros(21).at[8].set(1e-2), jnp.array([400.0])])
    noisy = np.asarray(slosh.with_sensor_noise(cell, feature))
    np.testing.assert_allclose(np.delete(noisy[11:32], 8), 1e-4, rtol=1e-6)
    assert noisy[19] == pytest.approx(1e-2, rel=1e-4)
    np.testing.assert_array_equal(noisy[:11], np.asarray(feature[:11]))
    assert noisy[32] == 400.0


def test_shear_thinning_liquid_runs_thin_while_it_moves():
    """ζ falls with the centre of mass's speed for n < 1 and does not depend on it for a
    Newtonian liquid; so a shear-thinning liquid's creep slows down as it comes to rest,
    more than an exponential (a Newtonian liquid of the same rest viscosity) would."""
    cell = slosh.init_slosh_cell()
    thinning = water(consistency_pa_sn=20.0, flow_index=0.4, density_g_ml=1.1)  # overdamped
    newtonian = water(consistency_pa_sn=1.0, density_g_ml=1.1)
    m_thin, m_newt = slosh.slosh_modes(cell, thinning, GEOM), slosh.slosh_modes(cell, newtonian, GEOM)
    omega = float(m_thin.omega_hor_rad_s)
    assert float(m_thin.zeta(omega, 0.01)) < 0.5 * float(m_thin.zeta(omega, 0.0))
    assert float(m_newt.zeta(omega, 0.01)) == pytest.approx(float(m_newt.zeta(omega, 0.0)), rel=1e-6)
    dt = 0.01
    _, x = deviation_m(cell, thinning, dt, 10.0, 0.02)
    assert np.all(x > 0.0) and np.all(np.diff(x) <= 0.0)  # creeps back, no overshoot
    # Decay rate of the offset early (0.2–1 s) and late (6–9 s): slower late.
    t = np.arange(x.size) * dt
    early, late = ((t > 0.2) & (t < 1.0)), ((t > 6.0) & (t < 9.0))
    rate = lambda w: -np.polyfit(t[w], np.log(x[w]), 1)[0]  # noqa: E731
    assert rate(late) < 0.6 * rate(early)
