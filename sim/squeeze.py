"""Simulated squeeze: finger profile -> bottle deformation -> air-pocket pressure ->
nozzle flow, with the scale and the wrist force that record it.

Richer than the grey-box flow model of ``physics/nozzle.py`` on purpose:
- finger servo lag; a perimeter-preserving stadium section whose squeezed length grows
  with the indentation; plastic creep of the wall under the fingers (hysteresis);
- a fast and a slow viscoelastic wall compliance that bulge under pressure;
- polytropic air (kappa = 1.2) whose amount changes when bubbles escape through the
  nozzle or air is sucked back in after release;
- a nozzle made of a cone and a cylindrical tip: Herschel–Bulkley losses by the additive
  lubrication approximation (PHYSICS_NOTES §2), entry yield losses, an orifice
  (Bernoulli) loss blended in, a capillary threshold, and the hydrostatic head of the
  inverted bottle;
- thixotropy: a structure parameter lambda in [0, 1] that flow breaks down and rest
  rebuilds, raising yield stress and consistency by ``(1 + thixotropy * lambda)``;
- random bubbles (more at low fill and high viscosity), drip after the release;
- a 5 Hz scale with a first-order response, stream impact force, noise and 0.1 g
  quantisation; a wrist force with ~10 g noise and motor vibration.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.integrate import solve_ivp

from ka.config import Bottle, SqueezeProfile
from sim.geometry import stadium_area_loss_m2

G_M_S2 = 9.81
P_ATM_PA = 101_325.0


@dataclasses.dataclass(frozen=True)
class SqueezeRig:
    """Bottle wall, nozzle, gripper and sensors of the simulated cell (estimated values,
    tuned so the flow magnitudes match PAPER.md: maple syrup ≈ 2.6 ml/s peak near 2 s at
    500 ml settling near 0.4 ml/s; horseradish ≈ 0.5 ml/s)."""

    wall_mm: float = 1.0  # LDPE wall thickness
    finger_length_m: float = 0.040  # finger pad length along the bottle axis
    spread_per_indent: float = 2.0  # extra squeezed length per m of indentation
    creep_fraction: float = 0.08  # plastic creep of the indented volume
    creep_time_s: float = 8.0
    wall_fast_m3_pa: float = 1.0e-9  # wall bulging under pressure, fast part
    wall_fast_s: float = 0.04
    wall_slow_m3_pa: float = 1.5e-9  # viscoelastic part
    wall_slow_s: float = 3.0
    polytropic: float = 1.2
    tip_length_m: float = 0.012  # slender tip of a 16 oz squeeze bottle
    cone_inlet_radius_m: float = 0.004
    cone_half_angle_rad: float = math.radians(20.0)
    entry_yield_factor: float = 2.0  # entry/exit yield losses, in units of tau_y
    orifice_discharge: float = 0.7
    neck_length_m: float = 0.025  # shoulder + nozzle below the body
    gripper_time_s: float = 0.06  # finger position loop
    release_s: float = 0.3  # fingers open after the profile
    record_after_s: float = 2.0  # keep recording the drip
    air_inflow_m3_s_pa: float = 2e-9  # air sucked back through the orifice
    structure_breakdown_per_ml: float = 0.8  # 1/s per ml/s of flow
    bubble_rate_hz: float = 0.35  # at an empty, very thick bottle
    scale_hz: float = 5.0
    scale_time_s: float = 0.15
    scale_noise_g: float = 0.03
    scale_step_g: float = 0.1
    nozzle_height_m: float = 0.02
    record_hz: float = 100.0
    gripper_noise_mm: float = 0.02
    force_noise_n: float = 0.098  # 10 g (PAPER.md)
    force_vibration_n: float = 0.08
    gripper_mass_kg: float = 1.25
    release_open_mm: float = 4.0  # fingers open this far past the profile's start


@dataclasses.dataclass(frozen=True)
class FlowLiquid:
    """The liquid as the squeeze sees it.

    Attributes:
      fill_ml: liquid volume before the squeeze, ml.
      density_g_ml: g/ml.
      yield_stress_pa, consistency_pa_sn, flow_index: Herschel–Bulkley parameters of the
        fully broken-down liquid, Pa, Pa·s^n, -.
      thixotropy: fractional rise of tau_y and K at full structure, -.
      thixotropy_time_s: structure rebuild time, s.
      structure: structure at the start of the squeeze, in [0, 1].
      surface_tension_n_m: N/m.
    """

    fill_ml: float
    density_g_ml: float
    yield_stress_pa: float
    consistency_pa_sn: float
    flow_index: float
    thixotropy: float
    thixotropy_time_s: float
    structure: float
    surface_tension_n_m: float


@dataclasses.dataclass(frozen=True)
class SqueezeOutcome:
    """Everything a squeeze produced, true and measured.

    Attributes:
      t_s: record clock, s. Shape [M].
      gripper_mm: measured finger separation, mm. Shape [M].
      wrist_force_n: wrist force along gravity, N. Shape [M].
      flow_ml_s: true flow out of the orifice, ml/s. Shape [M].
      dispensed_ml: true cumulative volume out of the orifice, ml. Shape [M].
      scale_t_s, scale_mass_g: the scale record. Shape [S].
      structure: thixotropic structure at the end, -.
    """

    t_s: np.ndarray
    gripper_mm: np.ndarray
    wrist_force_n: np.ndarray
    flow_ml_s: np.ndarray
    dispensed_ml: np.ndarray
    scale_t_s: np.ndarray
    scale_mass_g: np.ndarray
    structure: float


def nozzle_factors(orifice_radius_m: float, flow_index: float, rig: SqueezeRig) -> tuple[float, float]:
    """Geometric factors of the additive Herschel–Bulkley nozzle law
    dp = tau_y G_y + K Q^n G_K (cone + tip, lubrication approximation, PHYSICS_NOTES §2).

    Returns:
      (G_y, G_K): G_y dimensionless; G_K in m^(-3n-1)·... such that K Q^n G_K is Pa.
    """
    n, r, ri, tan_a = flow_index, orifice_radius_m, rig.cone_inlet_radius_m, math.tan(rig.cone_half_angle_rad)
    g_y = 2 * rig.tip_length_m / r + 2.0 / tan_a * math.log(ri / r) + rig.entry_yield_factor
    tip = 2 * rig.tip_length_m / r * ((3 * n + 1) / (n * math.pi * r**3)) ** n
    cone = 2.0 / (3 * n * tan_a) * ((3 * n + 1) / (n * math.pi)) ** n * (r ** (-3 * n) - ri ** (-3 * n))
    return g_y, tip + cone


def nozzle_flow_m3_s(
    dp_pa: float, tau_y: float, k: float, n: float, rho: float, r: float, g_y: float, g_k: float, rig: SqueezeRig
) -> float:
    """Liquid flow through the nozzle for a driving pressure ``dp_pa`` >= 0, m³/s: the
    viscous/yield law blended with the orifice (Bernoulli) limit, 1/Q² = 1/Qv² + 1/Qk²."""
    excess = dp_pa - tau_y * g_y
    if excess <= 0.0:
        return 0.0
    q_visc = (excess / (k * g_k)) ** (1.0 / n)
    q_orifice = rig.orifice_discharge * math.pi * r**2 * math.sqrt(2.0 * dp_pa / rho)
    return q_visc * q_orifice / math.sqrt(q_visc**2 + q_orifice**2)


def _bubbles(
    liquid: FlowLiquid, fill_fraction: float, duration_s: float, rng: np.random.Generator, rig: SqueezeRig
) -> list[tuple[float, float, float, float]]:
    """Random bubble events (start s, duration s, flow blockage -, escaping air m³):
    trapped air is likelier in a thick sauce and a low bottle."""
    thickness = min(1.0, (liquid.consistency_pa_sn + liquid.yield_stress_pa / 10.0) / 5.0)
    rate = rig.bubble_rate_hz * thickness * (1.0 - fill_fraction)
    events = []
    for _ in range(rng.poisson(rate * duration_s)):
        events.append(
            (rng.uniform(0.5, duration_s), rng.uniform(0.1, 0.35), rng.uniform(0.4, 0.9), rng.uniform(0.05e-6, 0.4e-6))
        )
    return events


def _bump(t: float, start: float, width: float) -> float:
    """Smooth raised-cosine bump of unit height on [start, start + width]."""
    if t <= start or t >= start + width:
        return 0.0
    return 0.5 * (1.0 - math.cos(2 * math.pi * (t - start) / width))


def profile_command(profile: SqueezeProfile, rig: SqueezeRig = SqueezeRig()) -> tuple[np.ndarray, np.ndarray]:
    """The fixed profile followed by the release: (t_s [K+1], gripper_mm [K+1])."""
    t = np.append(profile.t_s, profile.duration_s + rig.release_s)
    d = np.append(profile.gripper_mm, profile.gripper_mm[0] + rig.release_open_mm)
    return t, d


def simulate_squeeze(
    liquid: FlowLiquid,
    bottle: Bottle,
    command_t_s: np.ndarray,
    command_mm: np.ndarray,
    rng: np.random.Generator,
    rig: SqueezeRig = SqueezeRig(),
) -> SqueezeOutcome:
    """One squeeze cycle: the commanded finger separation (piecewise linear, held after
    its last sample), recorded until ``rig.record_after_s`` after the command ends.

    Args:
      liquid: the liquid in the bottle now.
      bottle: geometry (inner diameter, height, capacity, nozzle diameter, empty mass).
      command_t_s, command_mm: commanded finger separation, s and mm. Shape [K].
      rng: noise and bubble source.
      rig: wall, nozzle and sensor parameters.
    """
    radius = bottle.inner_diameter_mm / 2000.0
    orifice = bottle.nozzle_diameter_mm / 2000.0
    capacity = bottle.capacity_ml * 1e-6
    rho = liquid.density_g_ml * 1000.0
    v_fill = liquid.fill_ml * 1e-6
    n = liquid.flow_index
    g_y, g_k = nozzle_factors(orifice, n, rig)
    wall = 2.0 * rig.wall_mm
    cmd_t = np.asarray(command_t_s, dtype=float)
    cmd_d = np.asarray(command_mm, dtype=float)
    duration = float(cmd_t[-1])
    t_end = duration + rig.record_after_s
    d_start = float(cmd_d[0])

    def squeezed_m3(d_mm: float) -> float:
        gap = (d_mm - wall) / 1000.0
        indent = max(2 * radius - gap, 0.0)
        return stadium_area_loss_m2(gap, radius) * (rig.finger_length_m + rig.spread_per_indent * indent)

    fill_fraction = v_fill / capacity
    squeezing = bool(np.min(cmd_d) < d_start)
    bubbles = _bubbles(liquid, fill_fraction, duration, rng, rig) if squeezing else []
    # Capillary pressure that holds a pendant meniscus at the orifice.
    p_capillary = 2.0 * liquid.surface_tension_n_m / orifice
    column0 = v_fill / (math.pi * radius**2) + rig.neck_length_m
    tau_rest = liquid.yield_stress_pa * (1 + liquid.thixotropy * liquid.structure)
    hold = min(rho * G_M_S2 * column0, tau_rest * g_y + p_capillary)
    # Inverted bottle at rest: the air pocket is under tension that balances the head,
    # less what the yield plug and the meniscus hold.
    p0_gauge = -rho * G_M_S2 * column0 + hold * rng.uniform(0.6, 1.0)
    # The wall already bulges (inwards: p0 < 0) at the start, consistent with p0.
    v_air0 = capacity - squeezed_m3(d_start) - v_fill + (rig.wall_fast_m3_pa + rig.wall_slow_m3_pa) * p0_gauge
    gas0 = (P_ATM_PA + p0_gauge) * v_air0**rig.polytropic  # p V^kappa, with the amount folded in

    def state_pressure(y: np.ndarray, d_mm: float) -> tuple[float, float]:
        v_out, v_fast, v_slow, v_creep, _, gas_scale = y[0], y[1], y[2], y[3], y[4], y[5]
        v_bottle = capacity - squeezed_m3(d_mm) - v_creep + v_fast + v_slow
        v_air = max(v_bottle - (v_fill - v_out), 1e-7)
        p_abs = gas0 * gas_scale / v_air**rig.polytropic
        return p_abs - P_ATM_PA, v_air

    def rhs(t: float, y: np.ndarray) -> list[float]:
        v_out, v_fast, v_slow, v_creep, structure, gas_scale, d_mm = y
        p_gauge, v_air = state_pressure(y, d_mm)
        column = (v_fill - v_out) / (math.pi * radius**2) + rig.neck_length_m
        drive = p_gauge + rho * G_M_S2 * column - p_capillary
        rise = 1.0 + liquid.thixotropy * min(max(structure, 0.0), 1.0)
        block = sum(depth * _bump(t, start, width) for start, width, depth, _ in bubbles)
        q = 0.0
        if drive > 0.0:
            q = nozzle_flow_m3_s(
                drive, liquid.yield_stress_pa * rise, liquid.consistency_pa_sn * rise, n, rho, orifice, g_y, g_k, rig
            ) * (1.0 - min(block, 0.95))
        # Escaping bubble air, and air sucked back in once the pressure falls below the head.
        d_gas = -sum(v / width * _bump(t, start, width) * 2.0 for start, width, _, v in bubbles) / max(v_air, 1e-7)
        suck = -drive - (liquid.yield_stress_pa * rise * g_y + 2 * p_capillary)
        if suck > 0.0:
            d_gas += rig.air_inflow_m3_s_pa * suck / v_air
        d_cmd = float(np.interp(t, cmd_t, cmd_d))
        indented = squeezed_m3(d_mm)
        return [
            q,
            (rig.wall_fast_m3_pa * p_gauge - v_fast) / rig.wall_fast_s,
            (rig.wall_slow_m3_pa * p_gauge - v_slow) / rig.wall_slow_s,
            (rig.creep_fraction * indented - v_creep) / rig.creep_time_s,
            (1.0 - structure) / liquid.thixotropy_time_s - rig.structure_breakdown_per_ml * q * 1e6 * structure,
            gas_scale * rig.polytropic * d_gas,
            (d_cmd - d_mm) / rig.gripper_time_s,
        ]

    t = np.arange(int(round(t_end * rig.record_hz)) + 1) / rig.record_hz
    y0 = [0.0, rig.wall_fast_m3_pa * p0_gauge, rig.wall_slow_m3_pa * p0_gauge, 0.0, liquid.structure, 1.0, d_start]
    # The record's last sample may round past t_end (a stroke ending at 4.4399999 s).
    sol = solve_ivp(
        rhs,
        (0.0, max(t_end, float(t[-1]))),
        y0,
        method="LSODA",
        t_eval=t,
        rtol=1e-6,
        atol=[1e-11, 1e-13, 1e-13, 1e-12, 1e-6, 1e-8, 1e-6],
        max_step=0.05,
    )
    if not sol.success:
        raise RuntimeError(f"squeeze ODE failed: {sol.message}")
    v_out = np.maximum.accumulate(sol.y[0])
    flow = np.gradient(v_out, t) * 1e6
    dispensed_ml = v_out * 1e6
    gripper = sol.y[6] + rig.gripper_noise_mm * rng.standard_normal(t.size)

    # Scale: the stream lands after its fall, the scale's load cell lags, the impact of
    # the falling stream adds a force, then noise and 0.1 g steps, at 5 Hz.
    fall_s = math.sqrt(2 * rig.nozzle_height_m / G_M_S2)
    landed_g = np.interp(t - fall_s, t, dispensed_ml * liquid.density_g_ml, left=0.0)
    impact_g = (
        liquid.density_g_ml
        * np.interp(t - fall_s, t, flow, left=0.0)
        * (math.sqrt(2 * G_M_S2 * rig.nozzle_height_m) / G_M_S2)
    )
    alpha = 1.0 - math.exp(-1.0 / (rig.record_hz * rig.scale_time_s))
    load = np.empty_like(t)
    acc = 0.0
    for i, target in enumerate(landed_g + impact_g):  # first-order load-cell response
        acc += alpha * (target - acc)
        load[i] = acc
    phase = rng.uniform(0.0, 1.0 / rig.scale_hz)
    scale_t = np.arange(phase, t_end, 1.0 / rig.scale_hz)
    scale_raw = np.interp(scale_t, t, load) + rig.scale_noise_g * rng.standard_normal(scale_t.size)
    scale_mass = np.round(scale_raw / rig.scale_step_g) * rig.scale_step_g

    remaining_kg = (v_fill * 1e6 - dispensed_ml) * liquid.density_g_ml / 1000.0
    force = G_M_S2 * (rig.gripper_mass_kg + bottle.mass_empty_g / 1000.0 + remaining_kg)
    vib_f = rng.uniform(7.0, 12.0)
    force = (
        force
        + rig.force_noise_n * rng.standard_normal(t.size)
        + rig.force_vibration_n * np.sin(2 * np.pi * vib_f * t + rng.uniform(0, 2 * np.pi))
    )
    return SqueezeOutcome(
        t_s=t,
        gripper_mm=gripper,
        wrist_force_n=force,
        flow_ml_s=flow,
        dispensed_ml=dispensed_ml,
        scale_t_s=scale_t,
        scale_mass_g=scale_mass,
        structure=float(sol.y[4, -1]),
    )
