"""Simulated exploration: wrist torque while the bottle turns 90° in 1 s and rests 10 s.

Deliberately richer than the grey-box torque model of ``physics/slosh.py``:
- the liquid's static centre of mass comes from the exact tilted-cylinder geometry
  (:mod:`sim.geometry`), not a formula;
- two lengthwise sloshing modes whose frequencies move from the upright lateral mode
  (Abramson 1966, NASA SP-106: omega² = (g xi/R) tanh(xi h/R)) to the lying-down
  lengthwise modes (omega² = g k tanh(k h), k = (2n-1) pi/L) as the bottle tilts,
  driven by the centrifugal and Euler pseudo-forces of the rotation;
- damping = boundary layer (Stephens et al. 1962, NASA TN D-1367) + lubrication creep
  of a thin layer (rate rho g h³ k²/(3 mu)), with the shear-thinning apparent viscosity
  at the mode's own shear rate, so viscous sauces creep ever more slowly;
- yield stress as Coulomb friction on each mode (residual surface slope tau_y/(rho g h),
  PHYSICS_NOTES §4), raised by thixotropic structure, so re-levelling can stop short;
- an arm servo with lag and overshoot (the measured angle is not the command),
  gripper/bottle/liquid gravity moments, rig inertia, F/T white noise, motor vibration
  during the rotation, a standing arm vibration and a slow sensor drift.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.integrate import solve_ivp

from ka.dataset_records import Exploration
from sim.geometry import liquid_com_at, liquid_com_table

G_M_S2 = 9.81
ROTATION_S = 1.0
PAUSE_S = 10.0
ROTATION_RAD = np.pi / 2


@dataclasses.dataclass(frozen=True)
class ExploreRig:
    """Mechanics of the arm, gripper and sensor seen in the exploration torque.

    Lengths in the tool frame, m; the rotation axis is the wrist joint. Values estimated
    for a WSG50 (1.2 kg) with aluminium fingers and a bottle holder, chosen so the torque
    starts near +0.1 N·m and settles at -0.3 to -0.5 N·m, set by the fill (PAPER.md).
    """

    gripper_mass_kg: float = 1.25
    gripper_com_x_m: float = -0.007  # lateral offset of the gripper's centre of mass
    gripper_com_y_m: float = -0.016  # along the bottle axis, towards the nozzle
    grip_xi_m: float = 0.145  # axial position of the rotation axis on the bottle
    bottle_offset_m: float = -0.006  # lateral offset of the bottle axis from the rotation axis
    rig_inertia_kg_m2: float = 0.0045  # gripper + holder + bottle about the wrist axis
    servo_omega_rad_s: float = 45.0  # joint position loop bandwidth
    servo_zeta: float = 0.55  # < 1: a small overshoot at the end of the turn
    noise_nm: float = 0.003  # F/T white noise at 1000 Hz (PAPER.md / issue 2)
    motor_vibration_nm: float = 0.004  # 24 Hz ripple while the joint moves
    standing_vibration_nm: float = 0.0015  # arm holding still
    drift_nm: float = 0.002  # slow thermal drift over the record
    sample_hz: float = 1000.0


@dataclasses.dataclass(frozen=True)
class LiquidState:
    """What the exploration needs to know about the liquid in the bottle.

    Attributes:
      fill_ml: liquid volume, ml.
      density_g_ml: g/ml.
      yield_stress_pa, consistency_pa_sn, flow_index: Herschel–Bulkley parameters at the
        structure the liquid has now (thixotropy already applied), Pa, Pa·s^n, -.
    """

    fill_ml: float
    density_g_ml: float
    yield_stress_pa: float
    consistency_pa_sn: float
    flow_index: float


def min_jerk(t_s: float, duration_s: float, distance: float) -> tuple[float, float]:
    """Minimum-jerk position and velocity at ``t_s`` for a move of ``distance`` in
    ``duration_s`` (held at the end)."""
    s = min(max(t_s / duration_s, 0.0), 1.0)
    pos = distance * (10 * s**3 - 15 * s**4 + 6 * s**5)
    vel = distance * (30 * s**2 - 60 * s**3 + 30 * s**4) / duration_s if 0.0 < s < 1.0 else 0.0
    return pos, vel


def horizontal_depth_m(fill_fraction: float, radius_m: float) -> tuple[float, float]:
    """Depth and mean depth of liquid lying in a horizontal cylinder, m.

    Area fraction f = (alpha - sin alpha)/(2 pi) of a circular segment with central angle
    alpha; depth R (1 - cos(alpha/2)); mean depth = area / free-surface width.
    """
    f = min(max(fill_fraction, 1e-4), 1.0 - 1e-4)
    alpha = np.pi
    for _ in range(60):  # Newton on a monotone function; converges in < 10 steps
        alpha -= (alpha - math.sin(alpha) - 2 * np.pi * f) / (1.0 - math.cos(alpha) + 1e-12)
        alpha = min(max(alpha, 1e-6), 2 * np.pi - 1e-6)
    depth = radius_m * (1.0 - math.cos(alpha / 2))
    width = 2 * radius_m * math.sin(alpha / 2)
    return depth, f * np.pi * radius_m**2 / max(width, 1e-3 * radius_m)


def _apparent_viscosity(liquid: LiquidState, shear_rate_1_s: float) -> float:
    """Herschel–Bulkley apparent viscosity without the yield part (Pa·s): the yield part
    acts as friction, below."""
    return liquid.consistency_pa_sn * shear_rate_1_s ** (liquid.flow_index - 1.0)


def simulate_exploration(
    liquid: LiquidState,
    radius_m: float,
    length_m: float,
    bottle_mass_kg: float,
    rng: np.random.Generator,
    rig: ExploreRig = ExploreRig(),
) -> Exploration:
    """Torque record of one exploration.

    Args:
      liquid: the liquid now in the bottle.
      radius_m, length_m: inner radius and length of the bottle body, m.
      bottle_mass_kg: empty bottle, kg.
      rng: noise source.
      rig: arm, gripper and sensor mechanics.
    Returns:
      Exploration with t_s, angle_rad, torque_nm at ``rig.sample_hz`` over 11 s.
    """
    volume_m3 = liquid.fill_ml * 1e-6
    fill_fraction = volume_m3 / (np.pi * radius_m**2 * length_m)
    rho = liquid.density_g_ml * 1000.0
    liquid_mass_kg = rho * volume_m3
    table = liquid_com_table(radius_m, length_m)

    # Mode shapes: participation 8/pi² of the first lengthwise mode of a rectangular
    # tank, the rest in the second (Abramson 1966 §6).
    share = np.array([0.81, 0.19])
    xi_modes = np.array([1.84118, 5.33144])
    k_modes = np.array([1.0, 3.0]) * np.pi / length_m
    upright_height = min(fill_fraction, 1.0) * length_m
    omega_up2 = G_M_S2 * xi_modes / radius_m * np.tanh(xi_modes * upright_height / radius_m)
    depth, mean_depth = horizontal_depth_m(fill_fraction, radius_m)
    omega_hor2 = G_M_S2 * k_modes * np.tanh(k_modes * depth)
    # Stephens et al. (1962) depth factor for the boundary-layer damping.
    h_r = depth / radius_m
    depth_factor = 1.0 + 0.318 / math.sinh(1.84 * h_r) * (1.0 + (1.0 - h_r) / math.cosh(1.84 * h_r))
    # Yield: residual slope tau_y/(rho g h) of a layer of mean depth h gives a centre-of-mass
    # offset slope L²/(12 h) (linear depth profile), held by a Coulomb-like friction.
    yield_offset_m = liquid.yield_stress_pa * length_m**2 / (12.0 * rho * G_M_S2 * mean_depth**2)
    friction_vel_m_s = 3e-4  # regularisation of sign(v): creep below yield is ~ mm over 10 s

    def rhs(t: float, y: np.ndarray) -> list[float]:
        theta, dtheta = y[0], y[1]
        cmd, dcmd = min_jerk(t, ROTATION_S, ROTATION_RAD)
        ddtheta = rig.servo_omega_rad_s**2 * (cmd - theta) + 2 * rig.servo_zeta * rig.servo_omega_rad_s * (
            dcmd - dtheta
        )
        xi_eq, u_eq = liquid_com_at(fill_fraction, theta, table)
        xi_c = y[2] + y[4]
        c2, s2 = math.cos(theta) ** 2, math.sin(theta) ** 2
        # Pseudo-forces of the turning bottle along its axis (centrifugal, Euler), m/s².
        pseudo = dtheta**2 * (xi_c - rig.grip_xi_m) - ddtheta * (rig.bottle_offset_m + u_eq)
        out = [dtheta, ddtheta]
        for n in range(2):
            pos, vel = y[2 + 2 * n], y[3 + 2 * n]
            omega2 = c2 * omega_up2[n] + s2 * omega_hor2[n]
            omega = math.sqrt(omega2)
            shear = max(abs(vel) / mean_depth, 0.05)
            nu = _apparent_viscosity(liquid, shear) / rho
            zeta = (
                0.003
                + 0.83 * math.sqrt(nu / math.sqrt(G_M_S2 * radius_m**3)) * depth_factor
                + 3.0 * nu * omega / (2.0 * G_M_S2 * mean_depth**3 * k_modes[n] ** 2)
            )
            friction = share[n] * omega2 * yield_offset_m * math.tanh(vel / friction_vel_m_s)
            acc = -omega2 * (pos - share[n] * xi_eq) - 2 * zeta * omega * vel - friction + share[n] * pseudo
            out += [vel, acc]
        return out

    xi0, _ = liquid_com_at(fill_fraction, 0.0, table)
    y0 = [0.0, 0.0, share[0] * xi0, 0.0, share[1] * xi0, 0.0]
    t = np.arange(int(round((ROTATION_S + PAUSE_S) * rig.sample_hz)) + 1) / rig.sample_hz
    sol = solve_ivp(rhs, (0.0, t[-1]), y0, method="LSODA", t_eval=t, rtol=1e-6, atol=1e-9, max_step=0.02)
    if not sol.success:
        raise RuntimeError(f"exploration ODE failed: {sol.message}")
    theta, dtheta = sol.y[0], sol.y[1]
    xi_c = sol.y[2] + sol.y[4]
    u_c = np.array([liquid_com_at(fill_fraction, th, table)[1] for th in theta[::10]])
    u_c = np.interp(t, t[::10], u_c)
    ddtheta = np.gradient(dtheta, t)
    ddxi = np.gradient(np.gradient(xi_c, t), t)

    def lever_x(xi: np.ndarray | float, lateral: np.ndarray | float) -> np.ndarray:
        """Horizontal distance from the wrist axis of a bottle-frame point, m."""
        return (rig.bottle_offset_m + lateral) * np.cos(theta) - (xi - rig.grip_xi_m) * np.sin(theta)

    gripper_x = rig.gripper_com_x_m * np.cos(theta) - rig.gripper_com_y_m * np.sin(theta)
    torque = -G_M_S2 * (
        rig.gripper_mass_kg * gripper_x
        + bottle_mass_kg * lever_x(length_m / 2, 0.0)
        + liquid_mass_kg * lever_x(xi_c, u_c)
    )
    torque = torque + rig.rig_inertia_kg_m2 * ddtheta - liquid_mass_kg * ddxi * (rig.bottle_offset_m + u_c)

    # Sensor and arm: white noise, motor ripple while moving, standing vibration, drift.
    speed = np.abs(dtheta) / (1.875 * ROTATION_RAD / ROTATION_S)  # 1.875 = min-jerk peak speed factor
    torque = (
        torque
        + rig.noise_nm * rng.standard_normal(t.size)
        + rig.motor_vibration_nm * speed * np.sin(2 * np.pi * 24.0 * t + rng.uniform(0, 2 * np.pi))
        + rig.standing_vibration_nm * np.sin(2 * np.pi * 9.7 * t + rng.uniform(0, 2 * np.pi))
        + rig.drift_nm * np.sin(2 * np.pi * 0.04 * t + rng.uniform(0, 2 * np.pi))
    )
    angle = theta + 2e-5 * rng.standard_normal(t.size)  # encoder resolution
    return Exploration(t_s=t, angle_rad=angle, torque_nm=torque)
