"""The *springback* world: a simulated cell whose physics differs from the reference world
(``sim/explore.py``, ``sim/squeeze.py``, ``sim/deposit.py``) in the structure of every
process, not only in its constants. Every number below is an estimate unless a source is
named; magnitudes were tuned to the paper's (PAPER.md: flow peaks 0.3-3 ml/s, torque from
about +0.1 N·m to a fill-set plateau of -0.3..-0.5 N·m, 0.1-0.7 ml/cm for 5-20 mm lines).

Exploration (90° in 1 s, 10 s pause; :func:`explore_torque`)
  - Arm: a first-order joint lag behind the minimum-jerk command plus a transport delay
    (no overshoot), where the reference has an under-damped second-order servo.
  - Two *coupled* modes: the liquid's centre of mass sliding along the bottle axis (one
    lengthwise slosh mode) and the bottle *rocking* in the compliant finger pads (a
    torsional spring, ~10 Hz, its frequency set by the fill through the bottle's inertia).
    They are coupled through a 2x2 mass matrix (the sliding liquid's moment about the
    wrist and the Euler force of the rocking bottle). The wrist sees the rocking spring,
    not the liquid directly. The reference has a rigid grip and two slosh modes.
  - Mode frequency blended linearly in cos/sin of the tilt (reference: in cos²/sin²).
  - Damping grows with amplitude: a quadratic drag |v| v (breaking waves, pad friction)
    on both modes, on top of a Stokes-layer + Lamb viscous decay at the shear-thinning
    apparent viscosity; the reference has only linear (viscosity-dependent) damping.
  - Yield stress as an elastic-perfectly-plastic (Prandtl) element: a play operator whose
    anchor is dragged by the liquid once the elastic force exceeds the yield force, so
    small motions ring as a stiff jelly and large ones flow; the reference uses a
    regularised Coulomb friction.
  - Sensor: pink (1/f) noise, a linear bias drift and a constant per-load offset; the
    reference has white noise, motor ripple and a sinusoidal drift.

Squeeze (:func:`squeeze_cycle`)
  - Bottle: the volume the fingers take grows with the *square* of the wall indentation,
    V = c δ² (ovalising a thin tube at constant perimeter loses area quadratically), with
    no stadium geometry and no squeezed length growing with the indentation.
  - Wall hysteresis: the foam finger pads have *play* (a backlash of ``pad_play_mm``
    before the wall moves, so a light squeeze moves nothing at all); the wall takes a
    ratcheting plastic set (a share of its deepest indentation, never recovered within a
    cycle) and springs back to it *elastically with a delay* once the fingers retreat,
    against the pocket's pressure (a dented, under-pressured bottle stays dented). The
    reference has a reversible creep and two viscoelastic bulge compliances.
  - Air pocket: polytropic, with an *instant* bulge compliance of the rest of the wall,
    and a cap that *leaks*: air vents out through the thread above a small overpressure
    (so the pocket relaxes during the gradual close) and comes back in only past a larger
    suction (the liner is drawn onto the lip, so the inverted bottle's column still
    hangs). No bubbles and no air sucked back through the orifice (reference).
  - Nozzle: one equivalent straight capillary (no cone) with the Herschel–Bulkley tube
    law (PHYSICS_NOTES §2) *plus wall slip* for sauces with a yield stress: a
    Yoshimura–Navier slip velocity u_s = β (τ_w − τ_s)₊ of a depleted solvent layer
    (β = δ / η_s, onset τ_s a share of τ_y) that *forms over a few seconds* once the wall
    stress passes the onset; a Bernoulli kinetic loss is added in series as a pressure
    drop (reference: a harmonic blend of the viscous and orifice flows, no slip).
  - Thixotropy breaks down with the wall shear rate 4Q/(π r³) (reference: with the flow).
  - Result: a thick sauce's pocket keeps charging through the gradual close while its
    slip layer forms, so its flow *rises monotonically* through the squeeze; a thin one
    follows the squeeze rate (a burst at the end of the rapid close, then settling at
    the slow rate), as does a shear-thinning sauce from a full bottle.
  - Sensors: a second-order (under-damped) load cell read with a latency, stream impact,
    noise, 0.1 g steps; wrist force with a cross-talk of the squeeze force and a slow
    linear drift; a finger encoder quantised to 0.05 mm.

Deposit (:func:`bead_width_mm`, :func:`lay_stream`)
  - The bead slumps from its extruded width while it waits to be read, the width rate
    limited by two resistances in series (their times add): the bulk, where a power-law
    gravity current (exponent n/(2n+3)) and a plate-slip current (exponent 1/4, sauces
    that slip) run in parallel, and the contact line (Cox–Voinov, at the sauce's
    apparent viscosity at 10 1/s and the *advancing* contact angle: contact-angle
    hysteresis). Thick syrups are still spreading when the operator reads them.
  - Yield arrest by a slump-test law: the bead stops at the height h_y = c √(l_y w₀)
    (l_y = τ_y/(ρ g), w₀ the extruded width), i.e. w = A / h_y ∝ A^(3/4) l_y^(-1/2)
    (reference: the Balmforth–Liu–Mei parabola, A^(2/3) l_y^(-1/3)), approached
    algebraically, w_arrest − w ~ t^(-n) (Matson & Hogg 2007): still creeping when read.
    The reference blends closed-form regimes by a smooth minimum at one instant.
  - Along-line: a top-hat spreading of the landing footprint, and an AR(1) irregularity
    whose amplitude grows with the local flow rate (a viscous thread coils more the
    faster it is fed; Ribe 2004), where the reference has a fixed Gaussian ripple.
  - Labels: a panel of operators each with a multiplicative bias, a per-stroke
    misjudgement, per-reading noise, and readings rounded to 0.5 mm (reference: an
    additive bias and unrounded readings).

Sauces: the reference's train liquids and watery list, and six new test sauces
(:data:`TEST_SAUCES`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.integrate import odeint
from scipy.signal import lfilter, lfilter_zi

from ka.config import Bottle, SqueezeProfile
from ka.dataset_records import Exploration
from sim.deposit import BeadLiquid, Stroke
from sim.explore import PAUSE_S, ROTATION_RAD, ROTATION_S, LiquidState, horizontal_depth_m, min_jerk
from sim.geometry import FILL_GRID, THETA_GRID_RAD, liquid_com_table
from sim.liquids import TRAIN_SAUCES, WATERY_SAUCES, SauceRheology, sauce_row
from sim.squeeze import FlowLiquid, SqueezeOutcome
from sim.world import mean_draws

G_M_S2 = 9.81
P_ATM_PA = 101_325.0
ML_CM_TO_MM2 = 100.0  # 1 ml/cm = 1000 mm³ / 10 mm


# ---------------------------------------------------------------------------------------
# Sauces
# ---------------------------------------------------------------------------------------


# Least to most viscous at 10 1/s.
TEST_SAUCES: tuple[SauceRheology, ...] = (
    sauce_row(
        "teriyaki_sauce",
        "test",
        0.0,
        0.15,
        0.98,
        1.15,
        0.050,
        40.0,
        0.0,
        1.0,
        0.08,
        "estimated: a thin soy-and-sugar sauce, nearly Newtonian (n 0.98), K 0.15 Pa s^n "
        "(~140 cP at 10 1/s, between soy sauce and maple syrup); rho 1.15 (salt and sugar); "
        "sigma 50 mN/m; theta 40 deg; no yield stress, no thixotropy (time 1 s a placeholder).",
    ),
    sauce_row(
        "raspberry_coulis",
        "test",
        3.0,
        9.0,
        0.30,
        1.10,
        0.060,
        55.0,
        0.2,
        20.0,
        0.12,
        "estimated: sieved fruit puree with sugar; pectin and pulp make it strongly "
        "shear-thinning (n 0.30) with a small yield stress 3 Pa; K 9 Pa s^n (~2,100 cP at "
        "10 1/s); rho 1.10; sigma 60 mN/m; theta 55 deg; thixotropy 0.2 / 20 s (pulp network).",
    ),
    sauce_row(
        "citrus_fluid_gel",
        "test",
        12.0,
        6.0,
        0.50,
        1.05,
        0.055,
        60.0,
        0.4,
        20.0,
        0.12,
        "estimated: a sheared gellan/agar fluid gel (a medium gel of gel particles), "
        "tau_y 12 Pa, K 6 Pa s^n, n 0.5 (~3,100 cP at 10 1/s); rho 1.05 (juice base); "
        "sigma 55 mN/m; theta 60 deg; thixotropy 0.4 / 20 s (particle network re-forms).",
    ),
    sauce_row(
        "cane_molasses",
        "test",
        0.0,
        6.6,
        0.96,
        1.40,
        0.065,
        55.0,
        0.0,
        1.0,
        0.10,
        "estimated: a thick, nearly Newtonian cane syrup (n 0.96), K 6.6 Pa s^n (~6,000 "
        "cP at 10 1/s, within honey's 2-40 Pa s of PHYSICS_NOTES §1); rho 1.40 (~78 Brix); "
        "sigma 65 mN/m; theta 55 deg; no yield stress, no thixotropy (time 1 s a placeholder).",
    ),
    sauce_row(
        "tahini_sauce",
        "test",
        25.0,
        20.0,
        0.45,
        1.10,
        0.040,
        60.0,
        0.2,
        40.0,
        0.15,
        "estimated: sesame paste thinned with water and lemon, a dense particle "
        "suspension in oil: tau_y 25 Pa, K 20 Pa s^n, n 0.45 (~8,100 cP at 10 1/s); rho 1.10; "
        "sigma 40 mN/m (oil-rich); theta 60 deg (apparent, paste); thixotropy 0.2 / 40 s.",
    ),
    sauce_row(
        "garlic_aioli",
        "test",
        60.0,
        44.0,
        0.38,
        0.95,
        0.035,
        65.0,
        0.5,
        30.0,
        0.15,
        "estimated: a high-oil emulsion like mayonnaise (tau_y 30-100 Pa, K 5-30, n "
        "0.3-0.6 in PHYSICS_NOTES §1 [L]): tau_y 60 Pa, K 44 Pa s^n, n 0.38 (~16,600 cP at "
        "10 1/s, the thickest test sauce); rho 0.95 (oil-rich, mayonnaise 0.91-0.95); "
        "sigma 35 mN/m (emulsion); theta 65 deg; thixotropy 0.5 / 30 s (mayonnaise-like).",
    ),
)


# ---------------------------------------------------------------------------------------
# Rigs
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SpringbackExploreRig:
    """Arm, compliant grip and sensor of the exploration (estimated).

    Lengths in the bottle frame, m; the rotation axis is the wrist joint, ``grip_xi_m``
    along the bottle from its nozzle end.
    """

    gripper_mass_kg: float = 1.20
    gripper_com_x_m: float = -0.008  # lateral offset of the gripper's centre of mass
    gripper_com_y_m: float = -0.014  # along the bottle axis, towards the nozzle
    gripper_inertia_kg_m2: float = 0.0035  # gripper + holder about the wrist axis
    grip_xi_m: float = 0.140
    bottle_offset_m: float = -0.005  # lateral offset of the bottle axis from the wrist axis
    servo_lag_s: float = 0.025  # first-order joint lag behind the command
    servo_delay_s: float = 0.008  # command-to-motion transport delay
    rock_stiffness_nm_rad: float = 8.0  # finger pads in torsion: ~3° under 0.4 N·m
    rock_damping_nms_rad: float = 0.02  # lossy rubber: damping ratio ~0.1
    rock_drag_nms2_rad2: float = 0.02  # quadratic pad friction
    liquid_own_inertia: float = 0.3  # share of a rigid slab's own inertia the liquid carries
    slosh_drag: float = 0.3  # quadratic slosh drag |v| v / depth, dimensionless
    stokes_layer_factor: float = 1.0  # decay rate sqrt(nu omega / 2) / depth
    shear_floor_1_s: float = 0.05  # shear rate of a creeping layer
    jelly_ratio: float = 3.0  # elastic stiffness of the yielded sauce, in units of omega²
    jelly_ref_pa: float = 2.0  # the jelly stiffens as tau_y / (tau_y + this)
    plastic_time_s: float = 0.01  # how fast the anchor follows once the sauce yields
    noise_nm: float = 0.003  # pink-noise rms
    pink_low_hz: float = 0.05  # 1/f below this is flat
    drift_nm_s: float = 0.0004  # rms slope of the linear bias drift
    offset_nm: float = 0.006  # rms constant bias per load
    encoder_rad: float = 2e-5
    sample_hz: float = 1000.0
    table_points: int = 91  # tilt grid of the static centre of mass


@dataclasses.dataclass(frozen=True)
class SpringbackSqueezeRig:
    """Bottle wall, cap, nozzle, gripper and sensors of the squeeze (estimated; tuned so that
    a 150 cP syrup at 500 ml peaks near 3 ml/s at the end of the rapid close and settles
    near 0.4 ml/s, as the paper's maple syrup, and the thickest sauces rise to 0.2-0.5 ml/s)."""

    wall_mm: float = 1.0
    dimple_m3_m2: float = 0.097  # squeezed volume = this × indentation²: 14 ml at 12 mm
    pad_play_mm: float = 4.0  # the foam pads (2 mm a side) close this much before the wall moves
    pad_time_s: float = 0.01
    contact_spread_mm: float = 0.3  # bottle diameter tolerance: where the pads first touch
    contact_time_s: float = 0.03  # the wall follows the pads
    return_time_s: float = 0.6  # elastic spring-back of the LDPE wall once free
    set_fraction: float = 0.25  # plastic set: share of the indentation kept
    set_time_s: float = 3.0
    wall_m_pa: float = 4e-7  # free-wall indentation lost per Pa of pocket pressure
    bulge_m3_pa: float = 2.0e-9  # instant bulge of the rest of the wall: 2 ml per kPa
    polytropic: float = 1.25
    vent_out_pa: float = 500.0  # the cap vents through its thread above this overpressure
    vent_in_pa: float = 3500.0  # and lets air back in only past this suction (liner drawn onto the lip)
    thread_leak_m3_s_pa: float = 1e-10  # air leak beyond either threshold
    thread_leak_log_sd: float = 0.3  # how tight the cap was screwed, per load
    nozzle_length_m: float = 0.020  # equivalent straight capillary of the nozzle
    kinetic_loss: float = 1.8  # exit + contraction, in units of rho v²/2
    neck_length_m: float = 0.025
    slip_layer_m: float = 5e-6  # depleted solvent layer at the wall of a slipping sauce
    slip_onset: float = 0.8  # slip starts at this share of the yield stress
    slip_build_s: float = 6.0  # the depleted layer forms over this time once the wall stress passes the onset
    slip_heal_s: float = 20.0  # and fills in again at rest
    breakdown_per_shear: float = 0.003  # thixotropic breakdown, 1/s per 1/s of wall shear
    gripper_time_s: float = 0.04
    release_s: float = 0.4
    release_open_mm: float = 5.0
    record_after_s: float = 2.5
    record_hz: float = 100.0
    nozzle_height_m: float = 0.02
    scale_hz: float = 5.0
    scale_natural_hz: float = 3.0  # load cell + pan, under-damped
    scale_zeta: float = 0.5
    scale_latency_s: float = 0.1
    scale_noise_g: float = 0.03
    scale_step_g: float = 0.1
    gripper_mass_kg: float = 1.20
    gripper_step_mm: float = 0.05
    gripper_noise_mm: float = 0.01
    force_noise_n: float = 0.098
    force_drift_n: float = 0.03  # slow cable/thermal drift, rms over a record
    crosstalk: float = 0.02  # share of the squeeze force (pocket pressure × pad area) seen
    pad_area_m2: float = 6e-4


@dataclasses.dataclass(frozen=True)
class SpringbackDepositRig:
    """Spreading, along-line irregularity and labelling (estimated)."""

    gravity_prefactor: float = 1.13  # Huppert's planar current, 1.411 / 3^(1/5)
    slip_prefactor: float = 1.0
    plate_slip_factor: float = 0.5  # plate slip mobility relative to the nozzle wall's
    arrest_height: float = 0.7  # h_y = this × √(l_y w₀), the slump-test scaling's prefactor
    hysteresis_deg: float = 15.0  # advancing minus static contact angle
    contact_line_log: float = 12.0  # Cox–Voinov ln(macroscopic / microscopic length)
    contact_shear_1_s: float = 10.0  # shear rate of the apparent viscosity at the contact line
    width_grid_points: int = 48
    footprint_mm: float = 3.0  # top-hat spreading of the landing stream along the line
    ripple_base: float = 0.02
    ripple_per_ml_s: float = 0.025  # coiling: more irregular the faster it is fed
    ripple_max: float = 0.12
    ripple_length_mm: float = 5.0
    operator_bias: tuple[float, ...] = (0.96, 1.00, 1.05)  # the panel of labellers
    label_relative: float = 0.02  # per-stroke misjudgement
    label_noise_mm: float = 0.2
    label_step_mm: float = 0.5


# ---------------------------------------------------------------------------------------
# Exploration
# ---------------------------------------------------------------------------------------


def com_along_tilt(
    fill_fraction: float, radius_m: float, length_m: float, n_points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Static centre of mass of the liquid along the tilt at one fill (bilinear in the
    geometry table): (tilt_rad [P], xi_m [P], u_m [P])."""
    xi_tab, u_tab = liquid_com_table(radius_m, length_m)
    tilt = np.linspace(0.0, np.pi / 2, n_points)
    f = min(max(fill_fraction, 0.0), 1.0) * (FILL_GRID.size - 1)
    i0 = min(int(f), FILL_GRID.size - 2)
    a = f - i0
    xi_row = (1 - a) * xi_tab[i0] + a * xi_tab[i0 + 1]
    u_row = (1 - a) * u_tab[i0] + a * u_tab[i0 + 1]
    return tilt, np.interp(tilt, THETA_GRID_RAD, xi_row), np.interp(tilt, THETA_GRID_RAD, u_row)


def min_jerk_velocity(t_s: np.ndarray, duration_s: float, distance: float) -> np.ndarray:
    """Minimum-jerk velocity at times ``t_s`` [M] (0 outside the move), units/s [M]."""
    s = np.clip(t_s / duration_s, 0.0, 1.0)
    return distance * (30 * s**2 - 60 * s**3 + 30 * s**4) / duration_s


def pink_noise(n: int, sample_hz: float, low_hz: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-rms noise with a 1/f power spectrum above ``low_hz`` (flat below), [n]: white
    noise shaped in the frequency domain. All zeros when the generator's draws are zero."""
    white = np.asarray(rng.standard_normal(n), float)
    spectrum = np.fft.rfft(white)
    freq = np.fft.rfftfreq(n, 1.0 / sample_hz)
    spectrum = spectrum / np.sqrt(np.maximum(freq, low_hz))
    spectrum[0] = 0.0
    shaped = np.fft.irfft(spectrum, n)
    rms = float(np.sqrt(np.mean(shaped**2)))
    return shaped / rms if rms > 0 else shaped


def explore_torque(
    liquid: LiquidState,
    radius_m: float,
    length_m: float,
    bottle_mass_kg: float,
    rng: np.random.Generator,
    rig: SpringbackExploreRig = SpringbackExploreRig(),
) -> Exploration:
    """Torque record of one exploration in the springback world.

    Args:
      liquid: the liquid now in the bottle (thixotropy applied).
      radius_m, length_m: inner radius and length of the bottle body, m.
      bottle_mass_kg: empty bottle, kg.
      rng: sensor noise source.
      rig: arm, grip and sensor.
    Returns:
      Exploration with t_s, angle_rad, torque_nm at ``rig.sample_hz`` over 11 s.
    """
    volume_m3 = liquid.fill_ml * 1e-6
    fill_fraction = volume_m3 / (np.pi * radius_m**2 * length_m)
    rho = liquid.density_g_ml * 1000.0
    m_l = rho * volume_m3
    tilt_grid, xi_grid, u_grid = com_along_tilt(fill_fraction, radius_m, length_m, rig.table_points)
    dtilt = tilt_grid[1]
    n_grid = tilt_grid.size
    xi_list, u_list = xi_grid.tolist(), u_grid.tolist()

    k_mode = np.pi / length_m  # first lengthwise mode
    upright_height = min(fill_fraction, 1.0) * length_m
    omega_up2 = G_M_S2 * 1.84118 / radius_m * math.tanh(1.84118 * upright_height / radius_m)
    depth, mean_depth = horizontal_depth_m(fill_fraction, radius_m)
    omega_hor2 = G_M_S2 * k_mode * math.tanh(k_mode * depth)
    # Residual centre-of-mass offset a yielded layer can hold: surface slope l_y / h over
    # the length gives a centre-of-mass shift l_y L² / (12 h²) (PHYSICS_NOTES §4), capped
    # by the geometry (the liquid cannot pile up beyond a quarter length).
    l_y = liquid.yield_stress_pa / (rho * G_M_S2)
    yield_offset_m = min(l_y * length_m**2 / (12.0 * mean_depth**2), length_m / 4.0)
    jelly = rig.jelly_ratio * liquid.yield_stress_pa / (liquid.yield_stress_pa + rig.jelly_ref_pa)
    play_m = yield_offset_m / jelly if jelly > 0 else 0.0
    k_l, n_l = liquid.consistency_pa_sn, liquid.flow_index
    # Bottle about the wrist axis: a thin shell of length L, and the liquid's own inertia.
    i_bottle = bottle_mass_kg * (length_m**2 / 12 + (length_m / 2 - rig.grip_xi_m) ** 2 + radius_m**2 / 2)
    i_own = rig.liquid_own_inertia * m_l * (radius_m**2 / 4 + (fill_fraction * length_m) ** 2 / 12)
    off, grip = rig.bottle_offset_m, rig.grip_xi_m

    def static_com(psi: float) -> tuple[float, float]:
        pos = min(max(psi, 0.0), np.pi / 2) / dtilt
        i = min(int(pos), n_grid - 2)
        a = pos - i
        return (1 - a) * xi_list[i] + a * xi_list[i + 1], (1 - a) * u_list[i] + a * u_list[i + 1]

    def gravity_moment(psi: float, x: float, u: float) -> float:
        """Moment of gravity on bottle + liquid about the wrist axis (+ along the turn), N·m."""
        c, s = math.cos(psi), math.sin(psi)
        x_bottle = off * c - (length_m / 2 - grip) * s
        x_liquid = (off + u) * c - (x - grip) * s
        return -G_M_S2 * (bottle_mass_kg * x_bottle + m_l * x_liquid)

    def arm(t: float, theta: float) -> tuple[float, float]:
        """Joint rate and acceleration of the lagging, delayed servo."""
        cmd, dcmd = min_jerk(t - rig.servo_delay_s, ROTATION_S, ROTATION_RAD)
        dtheta = (cmd - theta) / rig.servo_lag_s
        return dtheta, (dcmd - dtheta) / rig.servo_lag_s

    def rhs(t: float, y: np.ndarray) -> list[float]:
        theta, phi, dphi, x, dx, anchor = y
        dtheta, ddtheta = arm(t, theta)
        psi, dpsi = theta + phi, dtheta + dphi
        xi_eq, u = static_com(psi)
        c, s = math.cos(psi), math.sin(psi)
        omega2 = omega_up2 * max(c, 0.0) + omega_hor2 * max(s, 0.0)
        omega = math.sqrt(omega2)
        # Viscous decay at the apparent viscosity of the mode's own shear: a Stokes layer on
        # the walls and Lamb's bulk decay 2 nu k²; amplitude-dependent drag on top.
        shear = max(abs(dx) / mean_depth, rig.shear_floor_1_s)
        nu = k_l * shear ** (n_l - 1.0) / rho
        decay = rig.stokes_layer_factor * math.sqrt(nu * omega / 2.0) / mean_depth + 2.0 * nu * k_mode**2
        stretch = x - anchor
        elastic = jelly * omega2 * stretch
        f_slosh = -omega2 * (x - xi_eq) - 2.0 * decay * dx - rig.slosh_drag * abs(dx) * dx / mean_depth - elastic
        lat, arm_b = off + u, x - grip
        tau_f = (
            -rig.rock_stiffness_nm_rad * phi
            - rig.rock_damping_nms_rad * dphi
            - rig.rock_drag_nms2_rad2 * abs(dphi) * dphi
        )
        # Mass matrix [[I_b, m lat], [lat, 1]] [psi'', x''] eliminated by hand.
        i_eff = i_bottle + i_own + m_l * arm_b**2
        ddpsi = (
            tau_f + gravity_moment(psi, x, u) - 2.0 * m_l * dpsi * arm_b * dx - m_l * lat * (f_slosh + dpsi**2 * arm_b)
        ) / i_eff
        ddx = f_slosh + dpsi**2 * arm_b - lat * ddpsi
        # Play operator: the anchor moves only by what exceeds the elastic range.
        excess = stretch - min(max(stretch, -play_m), play_m)
        return [dtheta, dphi, ddpsi - ddtheta, dx, ddx, excess / rig.plastic_time_s]

    xi0, u0 = static_com(0.0)
    phi0 = 0.0
    for _ in range(3):  # the pads already twist under the hanging bottle's small moment
        phi0 = gravity_moment(phi0, xi0, u0) / rig.rock_stiffness_nm_rad
    t = np.arange(int(round((ROTATION_S + PAUSE_S) * rig.sample_hz)) + 1) / rig.sample_hz
    y0 = [0.0, phi0, 0.0, xi0, 0.0, xi0]
    # odeint (LSODA) steps internally and only interpolates to the 1 kHz record: far fewer
    # Python round trips than solve_ivp's per-step dense output.
    y, info = odeint(rhs, y0, t, tfirst=True, rtol=1e-6, atol=1e-8, hmax=0.02, full_output=True)
    if info["message"] != "Integration successful.":
        raise RuntimeError(f"springback exploration ODE failed: {info['message']}")
    theta, phi, dphi = y[:, 0], y[:, 1], y[:, 2]
    cmd = np.array([min_jerk(tt - rig.servo_delay_s, ROTATION_S, ROTATION_RAD)[0] for tt in t[::10]])
    cmd = np.interp(t, t[::10], cmd)
    dtheta = (cmd - theta) / rig.servo_lag_s
    ddtheta = (min_jerk_velocity(t - rig.servo_delay_s, ROTATION_S, ROTATION_RAD) - dtheta) / rig.servo_lag_s
    gripper_x = rig.gripper_com_x_m * np.cos(theta) - rig.gripper_com_y_m * np.sin(theta)
    # The wrist carries the gripper and whatever the twisted pads pass on.
    pads = (
        rig.rock_stiffness_nm_rad * phi
        + rig.rock_damping_nms_rad * dphi
        + rig.rock_drag_nms2_rad2 * np.abs(dphi) * dphi
    )
    torque = -G_M_S2 * rig.gripper_mass_kg * gripper_x - rig.gripper_inertia_kg_m2 * ddtheta + pads
    # Sensor: 1/f noise, a linear bias drift and a constant offset of this load.
    slope = rig.drift_nm_s * rng.standard_normal()
    offset = rig.offset_nm * rng.standard_normal()
    torque = torque + rig.noise_nm * pink_noise(t.size, rig.sample_hz, rig.pink_low_hz, rng) + offset + slope * t
    angle = theta + rig.encoder_rad * np.asarray(rng.standard_normal(t.size), float)
    return Exploration(t_s=t, angle_rad=angle, torque_nm=torque)


# ---------------------------------------------------------------------------------------
# Squeeze
# ---------------------------------------------------------------------------------------


def slip_mobility_m_pa_s(yield_stress_pa: float, consistency_pa_sn: float, slip_layer_m: float) -> float:
    """Yoshimura–Navier wall-slip mobility β = δ / η_s of a sauce, m/(Pa·s): only sauces with
    a yield stress (a particle or droplet network) leave a depleted solvent layer of
    thickness δ at the wall; its viscosity η_s is estimated as 1 mPa·s (water) plus 0.02 %
    of the consistency (a sugar- or starch-rich continuous phase). Homogeneous liquids do
    not slip."""
    if yield_stress_pa <= 0.0:
        return 0.0
    solvent_pa_s = 1e-3 * (1.0 + 0.2 * consistency_pa_sn)
    return slip_layer_m / solvent_pa_s


def shear_flow_m3_s(wall_stress_pa: np.ndarray, tau_y: float, k: float, n: float, radius_m: float) -> np.ndarray:
    """Herschel–Bulkley flow through a straight tube at wall stress τ_w, without slip, m³/s
    (shape of ``wall_stress_pa``; PHYSICS_NOTES §2, Chhabra & Richardson); 0 below τ_y."""
    tw = np.maximum(np.asarray(wall_stress_pa, float), 1e-12)
    ex = np.maximum(tw - tau_y, 0.0)
    bracket = ex**2 / (1 + 3 * n) + 2 * tau_y * ex / (1 + 2 * n) + tau_y**2 / (1 + n)
    return np.pi * radius_m**3 * n / (k ** (1 / n) * tw**3) * ex ** (1 + 1 / n) * bracket


@dataclasses.dataclass(frozen=True)
class NozzleTable:
    """The nozzle law of one sauce on a grid of base wall stress (ascending).

    Attributes:
      wall_stress_pa: wall stress at structure factor 1, Pa; the first entry is where
        anything starts to move (slip onset, or τ_y). Shape [G].
      shear_m3_s: Herschel–Bulkley flow at each stress, m³/s. Shape [G].
      slip_m3_s: plug flow of the fully formed slip layer, m³/s. Shape [G].
      friction_pa_per_pa: the capillary's drop per Pa of wall stress, 2 L / r, -.
      kinetic_pa_s2_m6: Bernoulli loss per (m³/s)², k ρ / (2 (π r²)²), Pa·s²/m⁶.
    """

    wall_stress_pa: np.ndarray
    shear_m3_s: np.ndarray
    slip_m3_s: np.ndarray
    friction_pa_per_pa: float
    kinetic_pa_s2_m6: float

    def flow_m3_s(self, drive_pa: float, rise: float, slip_share: float) -> float:
        """Flow at a driving pressure, m³/s, when τ_y and K are ``rise`` times their base
        values (the laws scale: Q(τ_w; rτ_y, rK) = Q(τ_w / r; τ_y, K)) and the slip layer
        is ``slip_share`` formed: the drop 2 L τ_w / r + k ρ v² / 2 is inverted on the grid."""
        flow = self.shear_m3_s + slip_share * self.slip_m3_s
        drop = rise * self.friction_pa_per_pa * self.wall_stress_pa + self.kinetic_pa_s2_m6 * flow**2
        return float(np.interp(drive_pa, drop, flow, left=0.0))

    def onset_pa(self, rise: float) -> float:
        """Driving pressure below which nothing moves, Pa."""
        return rise * self.friction_pa_per_pa * float(self.wall_stress_pa[0])


def nozzle_table(liquid: FlowLiquid, radius_m: float, rig: SpringbackSqueezeRig, points: int = 200) -> NozzleTable:
    """Tabulate the nozzle law of ``liquid``: wall stress on a log grid above the onset of
    motion, up to what pushes ~100 ml/s by shear alone."""
    tau_y, k, n = liquid.yield_stress_pa, liquid.consistency_pa_sn, liquid.flow_index
    beta = slip_mobility_m_pa_s(tau_y, k, rig.slip_layer_m)
    onset = rig.slip_onset * tau_y if beta > 0 else tau_y
    top = tau_y + k * (4 * 1e-4 / (np.pi * radius_m**3) * (3 * n + 1) / (4 * n)) ** n
    tw = np.concatenate([[onset], onset + np.geomspace(1e-6 * max(top, 1.0), top, points - 1)])
    slip = np.pi * radius_m**2 * beta * (tw - onset)
    rho = liquid.density_g_ml * 1000.0
    return NozzleTable(
        wall_stress_pa=tw,
        shear_m3_s=shear_flow_m3_s(tw, tau_y, k, n, radius_m),
        slip_m3_s=slip,
        friction_pa_per_pa=2.0 * rig.nozzle_length_m / radius_m,
        kinetic_pa_s2_m6=rig.kinetic_loss * rho / (2.0 * (np.pi * radius_m**2) ** 2),
    )


def profile_command(profile: SqueezeProfile, rig: SpringbackSqueezeRig) -> tuple[np.ndarray, np.ndarray]:
    """The fixed profile followed by the release: (t_s [K+1], gripper_mm [K+1])."""
    t = np.append(profile.t_s, profile.duration_s + rig.release_s)
    d = np.append(profile.gripper_mm, profile.gripper_mm[0] + rig.release_open_mm)
    return t, d


def load_cell_g(t_s: np.ndarray, load_g: np.ndarray, natural_hz: float, zeta: float) -> np.ndarray:
    """Response of an under-damped second-order load cell to the load ``load_g`` [M] sampled
    at the uniform times ``t_s`` [M], g [M] (bilinear transform of ω²/(s² + 2ζωs + ω²))."""
    dt = float(t_s[1] - t_s[0])
    w = 2 * np.pi * natural_hz
    c = 2.0 / dt
    a0 = c**2 + 2 * zeta * w * c + w**2
    b = np.array([w**2, 2 * w**2, w**2]) / a0
    a = np.array([1.0, (2 * w**2 - 2 * c**2) / a0, (c**2 - 2 * zeta * w * c + w**2) / a0])
    # Start at rest on the initial load.
    zi = lfilter_zi(b, a) * load_g[0]
    return lfilter(b, a, load_g, zi=zi)[0]


def squeeze_cycle(
    liquid: FlowLiquid,
    bottle: Bottle,
    command_t_s: np.ndarray,
    command_mm: np.ndarray,
    rng: np.random.Generator,
    rig: SpringbackSqueezeRig = SpringbackSqueezeRig(),
) -> SqueezeOutcome:
    """One squeeze cycle in the springback world: the commanded finger separation
    (piecewise linear, held after its last sample), recorded ``rig.record_after_s`` past
    the command.

    Args:
      liquid: the liquid in the bottle now.
      bottle: geometry (inner diameter, height, capacity, nozzle diameter, empty mass).
      command_t_s, command_mm: commanded finger separation, s and mm. Shape [K].
      rng: the load's random inputs (contact point, cap tightness, initial pocket
        pressure) and sensor noise; :func:`sim.world.mean_draws` for the noise-free run.
      rig: wall, cap, nozzle and sensors.
    """
    radius = bottle.inner_diameter_mm / 2000.0
    orifice = bottle.nozzle_diameter_mm / 2000.0
    capacity = bottle.capacity_ml * 1e-6
    rho = liquid.density_g_ml * 1000.0
    v_fill = liquid.fill_ml * 1e-6
    cmd_t = np.asarray(command_t_s, dtype=float)
    cmd_d = np.asarray(command_mm, dtype=float)
    t_end = float(cmd_t[-1]) + rig.record_after_s
    table = nozzle_table(liquid, orifice, rig)
    slipping = bool(table.slip_m3_s[-1] > 0.0)

    # Random inputs of this load: where the pads first touch, how tight the cap is.
    contact_mm = bottle.inner_diameter_mm + 2 * rig.wall_mm + float(rng.uniform(-1.0, 1.0)) * rig.contact_spread_mm
    leak = rig.thread_leak_m3_s_pa * math.exp(rig.thread_leak_log_sd * float(rng.standard_normal()))
    play = rig.pad_play_mm / 1000.0
    p_capillary = 2.0 * liquid.surface_tension_n_m / orifice
    column0 = v_fill / (math.pi * radius**2) + rig.neck_length_m
    rise0 = 1.0 + liquid.thixotropy * liquid.structure
    # At rest the pocket's tension balances the head less what the plug and meniscus hold.
    head0 = rho * G_M_S2 * column0
    hold = min(head0, table.onset_pa(rise0) + p_capillary)
    p0 = -head0 + hold * float(rng.uniform(0.55, 0.95))
    delta0 = (contact_mm - cmd_d[0]) / 1000.0

    def dimple_m3(delta_m: float) -> float:
        return rig.dimple_m3_m2 * delta_m * abs(delta_m)

    def air_m3(v_out: float, p: float, delta_w: float) -> float:
        return capacity - dimple_m3(delta_w) - (v_fill - v_out) + rig.bulge_m3_pa * p

    v_air0 = air_m3(0.0, p0, max(delta0 - play, 0.0))
    if v_air0 <= 0.0:
        raise ValueError(f"fill {liquid.fill_ml} ml leaves no air in a {bottle.capacity_ml} ml bottle")

    def rhs(t: float, y: np.ndarray) -> list[float]:
        v_out, p, delta_w, set_m, pad, d_mm, structure, slip = y
        d_cmd = float(np.interp(t, cmd_t, cmd_d))
        finger = (contact_mm - d_mm) / 1000.0
        # Pads: a play operator; the wall: pushed by the pads, springing back when free.
        gap = finger - pad
        d_pad = (gap - min(max(gap, -play), play)) / rig.pad_time_s
        push = max(pad, 0.0)
        free = set_m - rig.wall_m_pa * p
        d_wall = max((push - delta_w) / rig.contact_time_s, (free - delta_w) / rig.return_time_s)
        d_set = max(rig.set_fraction * delta_w - set_m, 0.0) / rig.set_time_s
        column = (v_fill - v_out) / (math.pi * radius**2) + rig.neck_length_m
        drive = p + rho * G_M_S2 * column - p_capillary
        rise = 1.0 + liquid.thixotropy * min(max(structure, 0.0), 1.0)
        q = table.flow_m3_s(drive, rise, min(max(slip, 0.0), 1.0))
        # The depleted slip layer forms while the wall stress exceeds the onset (shear-induced
        # migration, Barnes 1995 J. Non-Newtonian Fluid Mech. 56:221) and fills in at rest.
        if not slipping:
            d_slip = 0.0
        elif drive > table.onset_pa(rise):
            d_slip = (1.0 - slip) / rig.slip_build_s
        else:
            d_slip = -slip / rig.slip_heal_s
        q *= min(max((v_fill - v_out) / 1e-6, 0.0), 1.0)  # the last ml cannot leave
        q_leak = leak * (max(p - rig.vent_out_pa, 0.0) + min(p + rig.vent_in_pa, 0.0))
        v_air = max(air_m3(v_out, p, delta_w), 1e-7)
        stiff = rig.polytropic * (P_ATM_PA + p) / v_air
        d_dimple = 2.0 * rig.dimple_m3_m2 * abs(delta_w) * d_wall
        d_p = stiff * (d_dimple - q - q_leak) / (1.0 + stiff * rig.bulge_m3_pa)
        shear = 4.0 * q / (math.pi * orifice**3)
        d_structure = (1.0 - structure) / liquid.thixotropy_time_s - rig.breakdown_per_shear * shear * structure
        return [q, d_p, d_wall, d_set, d_pad, (d_cmd - d_mm) / rig.gripper_time_s, d_structure, d_slip]

    t = np.arange(int(round(t_end * rig.record_hz)) + 1) / rig.record_hz
    # The wall starts where the pads or the pocket's tension hold it, with the set that
    # holding leaves (the fixed point of the set's ratchet: free = set + C |p0|).
    wall0 = max(delta0 - play, -rig.wall_m_pa * p0 / (1.0 - rig.set_fraction), 0.0)
    y0 = [0.0, p0, wall0, rig.set_fraction * wall0, delta0 - play, float(cmd_d[0]), liquid.structure, 0.0]
    # The record's last sample may round past t_end (a stroke ending at 4.4399999 s).
    t_stop = max(t_end, float(t[-1]))
    y, info = odeint(
        rhs,
        y0,
        t if t[-1] >= t_stop else np.append(t, t_stop),
        tfirst=True,
        rtol=1e-6,
        atol=[1e-11, 1e-3, 1e-9, 1e-9, 1e-9, 1e-6, 1e-6, 1e-6],
        hmax=0.05,
        full_output=True,
    )
    if info["message"] != "Integration successful.":
        raise RuntimeError(f"springback squeeze ODE failed: {info['message']}")
    y = y[: t.size]
    v_out = np.maximum.accumulate(np.maximum(y[:, 0], 0.0))
    flow = np.gradient(v_out, t) * 1e6
    dispensed_ml = v_out * 1e6
    pressure = y[:, 1]
    noise = lambda size: np.asarray(rng.standard_normal(size), float)  # noqa: E731
    gripper = y[:, 5] + rig.gripper_noise_mm * noise(t.size)
    gripper = np.round(gripper / rig.gripper_step_mm) * rig.gripper_step_mm

    # Scale: the stream lands after its fall and pushes with its momentum; the load cell
    # rings (second order); readings come late, noisy and in 0.1 g steps, at 5 Hz.
    fall_s = math.sqrt(2 * rig.nozzle_height_m / G_M_S2)
    landed_g = np.interp(t - fall_s, t, dispensed_ml * liquid.density_g_ml, left=0.0)
    impact_g = (
        liquid.density_g_ml * np.interp(t - fall_s, t, flow, left=0.0) * math.sqrt(2 * rig.nozzle_height_m / G_M_S2)
    )
    load = load_cell_g(t, landed_g + impact_g, rig.scale_natural_hz, rig.scale_zeta)
    phase = float(rng.uniform(0.0, 1.0 / rig.scale_hz))
    scale_t = np.arange(phase, t_end, 1.0 / rig.scale_hz)
    scale_raw = np.interp(scale_t - rig.scale_latency_s, t, load, left=0.0)
    scale_raw = scale_raw + rig.scale_noise_g * noise(scale_t.size)
    scale_mass = np.round(scale_raw / rig.scale_step_g) * rig.scale_step_g

    # Wrist force along gravity: the held weight, a cross-talk of the squeeze force, a slow
    # linear drift and noise.
    remaining_kg = (v_fill * 1e6 - dispensed_ml) * liquid.density_g_ml / 1000.0
    force = G_M_S2 * (rig.gripper_mass_kg + bottle.mass_empty_g / 1000.0 + remaining_kg)
    force = (
        force
        + rig.crosstalk * rig.pad_area_m2 * np.maximum(pressure, 0.0)
        + rig.force_drift_n * float(rng.standard_normal()) * (t / t_end - 0.5)
        + rig.force_noise_n * noise(t.size)
    )
    return SqueezeOutcome(
        t_s=t,
        gripper_mm=gripper,
        wrist_force_n=force,
        flow_ml_s=flow,
        dispensed_ml=dispensed_ml,
        scale_t_s=scale_t,
        scale_mass_g=scale_mass,
        structure=float(y[-1, 6]),
    )


# ---------------------------------------------------------------------------------------
# Deposit
# ---------------------------------------------------------------------------------------


def cap_shape(theta_rad: np.ndarray | float) -> np.ndarray:
    """A / w² of a circular-cap ridge with edge angle ``theta_rad`` (de Gennes, Brochard-Wyart
    & Quéré §1.2: w = 2 sin θ √(A / (θ − sin θ cos θ))), -; increasing on (0, π)."""
    theta = np.asarray(theta_rad, float)
    return (theta - np.sin(theta) * np.cos(theta)) / (4.0 * np.sin(theta) ** 2)


_CAP_THETA_RAD = np.linspace(1e-3, np.pi - 0.05, 400)
_CAP_SHAPE_TABLE = cap_shape(_CAP_THETA_RAD)


def cap_angle_rad(shape: np.ndarray) -> np.ndarray:
    """Edge angle of a circular-cap ridge of A / w² = ``shape`` (inverse of the cap law,
    tabulated; capped just short of π for a freshly extruded thread), rad."""
    return np.interp(shape, _CAP_SHAPE_TABLE, _CAP_THETA_RAD)


def plate_slip_m_pa_s(liquid: BeadLiquid, rig: SpringbackDepositRig, slip_layer_m: float) -> float:
    """Slip mobility of the bead on the glazed plate, m/(Pa·s): the nozzle wall's
    (:func:`slip_mobility_m_pa_s`) scaled by ``rig.plate_slip_factor``."""
    beta = slip_mobility_m_pa_s(liquid.yield_stress_pa, liquid.consistency_pa_sn, slip_layer_m)
    return rig.plate_slip_factor * beta


def bead_width_mm(
    area_mm2: np.ndarray,
    age_s: np.ndarray | float,
    liquid: BeadLiquid,
    rig: SpringbackDepositRig = SpringbackDepositRig(),
    slip_layer_m: float = SpringbackSqueezeRig().slip_layer_m,
) -> np.ndarray:
    """Width of a straight, even bead of cross-section ``area_mm2`` read ``age_s`` after it
    landed, mm (shape of ``area_mm2`` broadcast with ``age_s``). Increases with the area.

    The bead slumps from its extruded width w₀ = √(4A/π); the width rate dw/dt is limited
    by two resistances in series (their times add: dt/dw = 1/U_bulk + 1/U_line):
      - the bulk: a power-law gravity current (Huppert 1982 for n = 1: w = a t^(n/(2n+3)),
        a ∝ (ρg/K)^(1/(2n+3)) (A/2)^((n+2)/(2n+3))) and a plate-slip current (flux β ρ g h²
        h_x: w = b t^(1/4), b ∝ (β ρ g)^(1/4) (A/2)^(1/2)) in parallel (their rates add),
        both stopped by the yield stress at the slump-test width A / √(l_y w₀);
      - the contact line (Cox–Voinov): U_line = 2 σ / (9 ℓ η) (θ_d³ − θ_a³), η the apparent
        viscosity at ``rig.contact_shear_1_s``, θ_d the bead's edge angle (a circular cap or a
        puddle 2 arcsin(h / (2 l_c)), the larger), θ_a the advancing angle.
    The width grows until the yield arrest or until the edge angle falls to θ_a.
    """
    area_in = np.maximum(np.asarray(area_mm2, dtype=float), 1e-6) * 1e-6  # m²
    area_b, age_b = np.broadcast_arrays(area_in, np.maximum(np.asarray(age_s, dtype=float), 0.0))
    shape = area_b.shape
    area, age = area_b.ravel(), age_b.ravel()
    rho = liquid.density_g_ml * 1000.0
    n = liquid.flow_index
    extruded = np.sqrt(4.0 * area / np.pi)
    half = area / 2.0
    alpha = n / (2 * n + 3)
    a_visc = (
        2.0
        * rig.gravity_prefactor
        * (rho * G_M_S2 / liquid.consistency_pa_sn) ** (1 / (2 * n + 3))
        * half ** ((n + 2) / (2 * n + 3))
    )
    beta = plate_slip_m_pa_s(liquid, rig, slip_layer_m)
    b4_slip = (2.0 * rig.slip_prefactor) ** 4 * 4.0 * beta * rho * G_M_S2 * half**2  # w⁴ = b⁴ t
    theta_a = math.radians(liquid.contact_angle_deg + rig.hysteresis_deg)
    cap_length = math.sqrt(liquid.surface_tension_n_m / (rho * G_M_S2))
    equilibrium = np.maximum(np.sqrt(area / cap_shape(theta_a)), area / (2.0 * cap_length * math.sin(theta_a / 2.0)))
    if liquid.yield_stress_pa > 0.0:
        yield_length = liquid.yield_stress_pa / (rho * G_M_S2)
        arrest = area / (rig.arrest_height * np.sqrt(yield_length * extruded))
    else:
        arrest = np.full(area.shape, np.inf)
    limit = np.maximum(np.minimum(equilibrium, arrest), extruded * (1.0 + 1e-9))
    eta = liquid.yield_stress_pa / rig.contact_shear_1_s + liquid.consistency_pa_sn * rig.contact_shear_1_s ** (n - 1.0)
    line_speed = 2.0 * liquid.surface_tension_n_m / (9.0 * rig.contact_line_log * eta)

    # Widths from w0 to (just short of) the limit, denser near the limit; [K, S].
    closing = np.geomspace(1.0, 1e-6, rig.width_grid_points)[:, None]
    w = limit - (limit - extruded) * closing
    bulk = alpha * a_visc ** (1.0 / alpha) * w ** (1.0 - 1.0 / alpha) + 0.25 * b4_slip * w**-3.0
    # A viscoplastic current creeps towards its arrest algebraically, w_arrest - w ~ t^(-n)
    # (Matson & Hogg 2007, J. Non-Newtonian Fluid Mech. 142:79): it is still creeping when read.
    bulk = bulk * np.maximum(1.0 - w / arrest, 0.0) ** (1.0 + 1.0 / n)
    edge = np.maximum(cap_angle_rad(area / w**2), 2.0 * np.arcsin(np.minimum(area / (2.0 * w * cap_length), 1.0)))
    line = line_speed * np.maximum(edge**3 - theta_a**3, 0.0)
    with np.errstate(divide="ignore"):
        dt_dw = 1.0 / bulk + 1.0 / line
    dt_dw = np.minimum(dt_dw, 1e12)  # the limit itself is never reached
    t = np.concatenate(
        [np.zeros((1, area.size)), np.cumsum(0.5 * (dt_dw[1:] + dt_dw[:-1]) * np.diff(w, axis=0), axis=0)]
    )
    # Read w(age) off each column's t(w), linearly between grid points.
    k = np.clip(np.sum(t <= age, axis=0) - 1, 0, rig.width_grid_points - 2)
    cols = np.arange(area.size)
    t0, t1, w0, w1 = t[k, cols], t[k + 1, cols], w[k, cols], w[k + 1, cols]
    frac = np.clip((age - t0) / np.maximum(t1 - t0, 1e-30), 0.0, 1.0)
    return ((w0 + frac * (w1 - w0)) * 1000.0).reshape(shape)


def ar1_noise(n: int, length: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance AR(1) noise with correlation exp(-1/length) per sample, [n]."""
    if n == 0:
        return np.zeros(0)
    a = math.exp(-1.0 / length)
    white = np.asarray(rng.standard_normal(n), float)
    white[1:] *= math.sqrt(1.0 - a * a)  # the first sample already has the stationary variance
    return lfilter([1.0], [1.0, -a], white)


def lay_stream(
    t_s: np.ndarray,
    flow_ml_s: np.ndarray,
    x_mm: np.ndarray,
    y_mm: np.ndarray,
    fall_s: float,
    rng: np.random.Generator,
    rig: SpringbackDepositRig = SpringbackDepositRig(),
) -> Stroke:
    """Lay the flow ``flow_ml_s(t)`` [M] along the nozzle track ``(x_mm, y_mm)(t)`` [M] in
    1 mm bins: liquid leaving at t lands under the nozzle's position at t, ``fall_s``
    later, spread along the line over the stream's footprint (a top hat); the along-line
    irregularity of each bin grows with the flow that fed it (coiling)."""
    seg = np.hypot(np.diff(x_mm), np.diff(y_mm))
    s_track = np.concatenate([[0.0], np.cumsum(seg)])
    dv = np.concatenate([[0.0], 0.5 * (flow_ml_s[1:] + flow_ml_s[:-1]) * np.diff(t_s)])
    dv = np.maximum(dv, 0.0)
    n_bins = int(np.ceil(s_track[-1])) + 1
    edges = np.arange(n_bins + 1) - 0.5
    vol = np.histogram(s_track, bins=edges, weights=dv)[0]
    when = np.histogram(s_track, bins=edges, weights=dv * (t_s + fall_s))[0]
    fed = np.histogram(s_track, bins=edges, weights=dv * np.maximum(flow_ml_s, 0.0))[0]
    half = max(int(round(rig.footprint_mm / 2.0)), 0)
    kernel = np.ones(2 * half + 1) / (2 * half + 1)
    vol_s = np.convolve(np.pad(vol, half, mode="reflect"), kernel, mode="valid")
    landed = np.divide(when, vol, out=np.full(n_bins, float(t_s[-1])), where=vol > 0)
    feed_ml_s = np.divide(fed, vol, out=np.zeros(n_bins), where=vol > 0)
    amplitude = np.minimum(rig.ripple_base + rig.ripple_per_ml_s * feed_ml_s, rig.ripple_max)
    s_mm = np.arange(n_bins, dtype=float)
    return Stroke(
        s_mm=s_mm,
        x_mm=np.interp(s_mm, s_track, x_mm),
        y_mm=np.interp(s_mm, s_track, y_mm),
        volume_per_length_ml_cm=vol_s * 10.0,  # ml per mm -> ml per cm
        landed_s=landed,
        ripple=amplitude * ar1_noise(n_bins, rig.ripple_length_mm, rng),
    )


def stroke_widths_mm(
    stroke: Stroke, read_at_s: float, liquid: BeadLiquid, rig: SpringbackDepositRig = SpringbackDepositRig()
) -> np.ndarray:
    """True width along ``stroke`` read at ``read_at_s`` (stroke clock), mm; 0 where nothing
    landed. Shape [B]."""
    area = stroke.volume_per_length_ml_cm * ML_CM_TO_MM2
    width = bead_width_mm(np.maximum(area, 1e-6), read_at_s - stroke.landed_s, liquid, rig)
    return np.where(area > 1e-3, width * (1.0 + stroke.ripple), 0.0)


def label_widths_mm(
    widths_mm: np.ndarray, rng: np.random.Generator, rig: SpringbackDepositRig = SpringbackDepositRig()
) -> np.ndarray:
    """One operator of the panel reads the true widths [R]: their own multiplicative bias,
    a per-stroke misjudgement and per-reading noise, rounded to ``rig.label_step_mm``; mm [R]."""
    pick = min(int(float(rng.uniform(0.0, 1.0)) * len(rig.operator_bias)), len(rig.operator_bias) - 1)
    factor = rig.operator_bias[pick] * (1.0 + rig.label_relative * float(rng.standard_normal()))
    noisy = widths_mm * factor + rig.label_noise_mm * np.asarray(rng.standard_normal(widths_mm.size), float)
    read = np.round(np.maximum(noisy, 0.0) / rig.label_step_mm) * rig.label_step_mm
    return np.where(widths_mm > 0, read, 0.0)


# ---------------------------------------------------------------------------------------
# The world
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SpringbackWorld:
    """The springback world (module docstring): the reference's train shelf, six new test
    sauces, and its own exploration, squeeze and deposit physics."""

    explore_rig: SpringbackExploreRig = SpringbackExploreRig()
    squeeze_rig: SpringbackSqueezeRig = SpringbackSqueezeRig()
    deposit_rig: SpringbackDepositRig = SpringbackDepositRig()
    name: str = "springback"
    train_sauces: tuple[SauceRheology, ...] = TRAIN_SAUCES
    test_sauces: tuple[SauceRheology, ...] = TEST_SAUCES
    watery: tuple[str, ...] = WATERY_SAUCES

    @property
    def release_open_mm(self) -> float:
        return self.squeeze_rig.release_open_mm

    @property
    def record_after_s(self) -> float:
        return self.squeeze_rig.record_after_s

    def explore(self, liquid: LiquidState, bottle: Bottle, rng: np.random.Generator) -> Exploration:
        return explore_torque(
            liquid,
            radius_m=bottle.inner_diameter_mm / 2000.0,
            length_m=bottle.height_mm / 1000.0,
            bottle_mass_kg=bottle.mass_empty_g / 1000.0,
            rng=rng,
            rig=self.explore_rig,
        )

    def profile_command(self, profile: SqueezeProfile) -> tuple[np.ndarray, np.ndarray]:
        return profile_command(profile, self.squeeze_rig)

    def squeeze(self, liquid, bottle, command_t_s, command_mm, rng) -> SqueezeOutcome:
        return squeeze_cycle(liquid, bottle, command_t_s, command_mm, rng, self.squeeze_rig)

    def true_squeeze(self, liquid, bottle, command_t_s, command_mm) -> SqueezeOutcome:
        # Every random input at its mean: contact point, cap tightness, initial tension.
        return squeeze_cycle(liquid, bottle, command_t_s, command_mm, mean_draws(), self.squeeze_rig)

    def lay_stream(self, t_s, flow_ml_s, x_mm, y_mm, fall_s, rng) -> Stroke:
        return lay_stream(t_s, flow_ml_s, x_mm, y_mm, fall_s, rng, self.deposit_rig)

    def stroke_widths_mm(self, stroke: Stroke, read_at_s: float, liquid: BeadLiquid) -> np.ndarray:
        return stroke_widths_mm(stroke, read_at_s, liquid, self.deposit_rig)

    def bead_width_mm(self, area_mm2: np.ndarray, age_s: float, liquid: BeadLiquid) -> np.ndarray:
        return bead_width_mm(area_mm2, age_s, liquid, self.deposit_rig, self.squeeze_rig.slip_layer_m)

    def label_widths_mm(self, widths_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return label_widths_mm(widths_mm, rng, self.deposit_rig)


WORLD = SpringbackWorld()
