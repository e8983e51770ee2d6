"""The ``meniscus`` world: a stiff PET bottle, a capillary nozzle and pinned beads.

Every process of the simulated cell is modelled differently from the reference world
(``sim/explore.py``, ``sim/squeeze.py``, ``sim/deposit.py``); the cell itself
(``sim/cell.py``: batches, temperature, the control loop, faults) is shared. The sauces'
steady shear stays Herschel–Bulkley (HB) with each row's tau_y, K, n; what this world adds
to a row is derived from it deterministically (below) or listed in :data:`TEST_SAUCES`.
All values are estimated (engineering guesses inside the ranges of PHYSICS_NOTES.md),
chosen so the magnitudes of PAPER.md hold: flow peaks ~0.3–8 ml/s, the torque starting
near +0.1 N·m and settling at -0.25..-0.57 N·m with the fill, 0.03–1.6 ml/cm for 5–20 mm.

**Exploration** (:func:`simulate_exploration`; the reference: two lengthwise modes driven by
centrifugal and Euler pseudo-forces, boundary-layer + creep damping, Coulomb friction
smoothed by tanh, a second-order servo with overshoot, white noise, sinusoidal drift):
- the arm follows the minimum-jerk command exactly, 15 ms late (no overshoot);
- one equivalent-pendulum mode on the *tilt of the liquid's distribution*: the liquid lies
  in the bottle as it would lie statically at a tilt theta_s, and gravity pulls theta_s
  towards the bottle's tilt theta through a pendulum of length g/omega² that moves
  linearly in theta from the upright lateral mode (Abramson 1966) to the lying lengthwise
  one; the liquid's centre of mass is the static one (``sim.geometry``) at theta_s;
- damping by the viscous boundary layer only, zeta = 0.83 sqrt(nu / sqrt(g R³)) (Stephens
  et al. 1962, no depth factor, no creep term), nu at a shear rate 2 omega: very viscous
  sauces still ring once instead of creeping;
- yield stress as true stick-slip (the distribution freezes while gravity's pull is below
  the residual tilt tau_y/(rho g h) it can hold), and thixotropic stiffening at rest: over
  the pause tau_y grows by 3 (1 - n) times (time constant 2 s) for yield-stress sauces,
  so structured sauces freeze earlier and further from level;
- the F/T: white noise, a 50 Hz mains line and a bias step (a temperature jump) at a
  random time, all through the sensor's 2nd-order 100 Hz low-pass filter; the angle
  quantised by a 19-bit encoder.

**Squeeze** (:func:`simulate_squeeze`; the reference: a stadium section whose volume grows
faster than the travel, plastic creep, fast + slow viscoelastic walls, polytropic air,
an additive HB cone + tip law with an orifice blend, random bubbles):
- the fingers follow the command slew-limited at 50 mm/s (no lag below that); the wall is
  a stiff PET shell: no volume at all until the pads touch it (1.5 ± 0.3 mm of travel
  from the profile's start, a random seating), then a squeezed volume *linear* in the
  travel past contact (1.2 ml/mm), and one instantaneous elastic bulge 0.15 ml/kPa;
- isothermal air (pV = N) whose free amount falls as air dissolves into the sauce towards
  Henry's equilibrium (Ostwald coefficient 0.05 with the entrained micro-bubbles, 3 s);
- the nozzle: a meniscus pinned at the orifice holds the bottle until the drive exceeds
  its burst pressure 2 sigma/R (plus any yield threshold), so thin sauces start late; a
  flowing stream is a jet (Laplace pressure sigma/R) that pinches off again once its
  drive no longer beats that and the yield thresholds (a burst/pinch hysteresis); at
  rest the meniscus sits retracted, holding a random share (0..1) of sigma/R of suction;
- flow through the tip by the exact HB tube law with its unyielded plug core (the
  Buckingham–Reiner law generalised, Chhabra & Richardson; PHYSICS_NOTES §2), solved
  together with an entrance + exit kinetic (Bernoulli) loss 1.5 rho v²/2;
- delayed onset at low fill: a yield-stress sauce leaves a plug in the neck whose length
  is 0.3 of the air column (capped at the 30 mm neck); it adds 2 tau_y l/R_neck to the
  threshold until its volume has been pushed out;
- thixotropy raises only tau_y, by ``(1 + thixotropy * lambda)``, and lambda breaks down
  with the volume pushed through (e-fold per 0.5 ml), rebuilding after the flow stops;
- a 5 Hz scale with a 2nd-order load cell (2.5 Hz, zeta 0.6) read as 0.2 s averages, the
  stream's impact, noise and 0.1 g steps; a wrist force with the F/T's filtered noise,
  mains line and the jet's reaction.

**Bead** (:func:`bead_width_mm`; the reference: Huppert's power-law gravity current, a
circular cap / puddle at the static angle, the Liu & Mei parabolic yield arrest, a
Gaussian-correlated ripple):
- the stream lands where its horizontal speed carries it (ballistic) and smears along
  the line by a two-sided exponential of 1.5 mm;
- the bead relaxes exponentially from the extruded thread's width towards its target,
  with a viscous-gravity time 30 eta/(rho g l_c) (eta at 1 1/s);
- the target is the exact 2-D capillary ridge (Young–Laplace with gravity) at the
  *advancing* contact angle theta + 8° + 12° (1 - n): the bead spreads to it and stays
  pinned (contact-angle hysteresis: it never recedes);
- a yield-stress bead stops at a plateau height 1.8 tau_y/(rho g) with an elliptic
  cross-section, w = 4 A / (pi h), and never narrower than the extruded thread;
- along the line: a roughness (exponentially correlated, 5 mm, 2.5 %) and, for thin
  liquids without yield stress, Plateau–Rayleigh-like beading: a wave of 3 widths
  wavelength whose amplitude 12 % falls off as exp(-eta / 1 Pa·s).

**Labelling** (:meth:`MeniscusWorld.label_widths_mm`; the reference: a per-stroke bias, a
relative misjudgement and constant noise): one operator for the world's session, whose
additive bias was drawn once (:data:`SESSION_BIAS_MM`), noise proportional to the width
(4 %), readings rounded to the ruler's 0.5 mm.

**Shelf**: the reference's 20 train liquids; six new test sauces (:data:`TEST_SAUCES`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
from scipy.integrate import solve_ivp
from scipy.signal import bilinear, butter, lfilter, lfilter_zi

from ka.config import Bottle, SqueezeProfile
from ka.dataset_records import Exploration
from sim.deposit import ML_CM_TO_MM2, BeadLiquid, Stroke
from sim.explore import PAUSE_S, ROTATION_RAD, ROTATION_S, LiquidState, horizontal_depth_m
from sim.geometry import FILL_GRID, THETA_GRID_RAD, liquid_com_table
from sim.liquids import TRAIN_SAUCES, WATERY_SAUCES, SauceRheology, sauce_row
from sim.squeeze import FlowLiquid, SqueezeOutcome
from sim.world import mean_draws

G_M_S2 = 9.81
P_ATM_PA = 101_325.0
XI_UPRIGHT = 1.84118  # first root of J1': the upright lateral mode (Abramson 1966)
# The one operator of this world's labelling session reads every line this much too wide,
# mm: drawn once from N(0, 0.3 mm) with numpy's default_rng(13) (a fixed draw, so every
# collection of this world shares it, as one operator labels one session).
SESSION_BIAS_MM = float(0.3 * np.random.default_rng(13).standard_normal())


# ----------------------------------------------------------------------------- rigs
@dataclasses.dataclass(frozen=True)
class MeniscusExploreRig:
    """Arm, gripper, slosh and F/T of this world's exploration (estimated).

    Lengths in the tool frame, m; the rotation axis is the wrist joint.
    """

    gripper_mass_kg: float = 1.10
    gripper_com_x_m: float = -0.008  # lateral offset of the gripper's centre of mass
    gripper_com_y_m: float = -0.016  # along the bottle axis, towards the nozzle
    grip_xi_m: float = 0.150  # axial position of the rotation axis on the bottle
    bottle_offset_m: float = -0.004  # lateral offset of the bottle axis
    rig_inertia_kg_m2: float = 0.004  # gripper + holder + bottle about the wrist axis
    servo_delay_s: float = 0.015  # the joint follows its command this late
    boundary_layer_c: float = 0.83  # Stephens et al. (1962) constant, 0.79-0.92
    ageing_per_thinning: float = 3.0  # tau_y grows by this x (1 - n) over a long rest
    ageing_time_s: float = 2.0
    noise_nm: float = 0.006  # white, before the sensor filter (~2.7 mN·m after it)
    mains_nm: float = 0.0015  # 50 Hz pick-up
    mains_hz: float = 50.0
    filter_hz: float = 100.0  # the F/T's own low-pass (2nd-order Butterworth)
    bias_step_nm: float = 0.004  # a temperature jump of the gauges: std of the step
    encoder_bits: int = 19
    sample_hz: float = 1000.0


@dataclasses.dataclass(frozen=True)
class MeniscusSqueezeRig:
    """Bottle, nozzle, fingers and sensors of this world's squeeze (estimated)."""

    contact_mm: float = 62.5  # finger separation at which the pads touch the wall
    contact_jitter_mm: float = 0.3  # seating of the bottle in the fingers, +- (uniform)
    dent_area_m2: float = 1.2e-3  # squeezed volume per m of travel past contact
    wall_compliance_m3_pa: float = 0.15e-9  # elastic bulge of the PET shell
    ostwald: float = 0.05  # dissolved air per liquid volume per unit pressure ratio
    dissolve_time_s: float = 3.0
    tip_length_m: float = 0.012  # capillary tip (the neck's loss folded in)
    kinetic_loss: float = 1.5  # entrance (0.5) + exit jet (1) dynamic heads
    neck_radius_m: float = 0.0025
    neck_length_m: float = 0.030
    plug_per_air: float = 0.3  # plug length per air-column length (yield sauces)
    plug_spread: float = 0.4  # +- relative spread of the plug length (uniform)
    breakdown_ml: float = 0.5  # the structure e-folds per this much flow
    recede_fraction: float = 0.5  # a retracted meniscus holds up to this x 2 sigma/R of suction
    air_inflow_m3_s_pa: float = 2e-9  # air drawn back through the orifice
    finger_speed_mm_s: float = 50.0  # slew limit of the fingers
    release_s: float = 0.4  # the command opens the fingers over this time
    release_open_mm: float = 4.0  # ... to this far past the profile's start
    record_after_s: float = 2.5  # keep recording the drip
    record_hz: float = 100.0
    servo_dt_s: float = 0.002  # resolution of the finger trajectory
    max_phases: int = 400  # meniscus burst / pinch switches in one cycle, at most
    scale_hz: float = 5.0
    scale_natural_hz: float = 2.5  # load cell
    scale_zeta: float = 0.6
    scale_noise_g: float = 0.03
    scale_step_g: float = 0.1
    nozzle_height_m: float = 0.015
    gripper_noise_mm: float = 0.01
    gripper_step_mm: float = 0.05
    force_noise_n: float = 0.15  # white, before the F/T filter (~0.07 N after)
    mains_n: float = 0.03
    gripper_mass_kg: float = 1.10


@dataclasses.dataclass(frozen=True)
class MeniscusDepositRig:
    """Landing, spreading, irregularity and labelling on this world's plate (estimated)."""

    advancing_extra_deg: float = 8.0  # advancing angle = static + this + ...
    advancing_per_thinning_deg: float = 12.0  # ... + this x (1 - n) (particles pin)
    spread_time_factor: float = 30.0  # relaxation time in units of eta / (rho g l_c)
    yield_height_factor: float = 1.8  # plateau height in units of tau_y / (rho g)
    smear_mm: float = 1.5  # along-line redistribution (two-sided exponential)
    roughness: float = 0.025  # relative width roughness along the line
    roughness_length_mm: float = 5.0
    beading_amplitude: float = 0.12  # relative, for an inviscid liquid
    beading_viscosity_pa_s: float = 1.0  # beading dies out as exp(-eta / this)
    beading_wavelength_widths: float = 3.0
    label_bias_mm: float = SESSION_BIAS_MM
    label_relative: float = 0.04  # per-reading noise, x the width
    label_step_mm: float = 0.5  # the ruler's resolution


# ----------------------------------------------------------------------------- shelf
_NEWT = "thixotropy 0 (Newtonian; time 1 s is a placeholder)"
# Columns: name, split, tau_y [Pa], K [Pa s^n], n, rho [g/ml], sigma [N/m], theta [deg],
# thixotropy, thixotropy time [s], batch_cv, source. Least to most viscous at 10 1/s.
TEST_SAUCES: tuple[SauceRheology, ...] = (
    sauce_row(
        "thick_ponzu",
        "test",
        0.0,
        0.10,
        1.0,
        1.08,
        0.048,
        30.0,
        0.0,
        1.0,
        0.04,
        "estimated: a citrus-soy ponzu dressing thickened with a little starch or xanthan to "
        "~100 cP, taken as Newtonian (n 1, no yield); rho 1.08 (salt and sugar); sigma "
        "48 mN/m like soy sauce; theta 30 deg; " + _NEWT + ".",
    ),
    sauce_row(
        "hot_fudge",
        "test",
        6.0,
        4.0,
        0.55,
        1.30,
        0.055,
        60.0,
        0.2,
        20.0,
        0.12,
        "estimated: a cocoa + milk-solids fudge sauce served warm-ish, shear-thinning with a "
        "small yield stress (fat crystals and cocoa particles): tau_y 6 Pa, K 4 Pa s^n, n 0.55 "
        "(~2,000 cP at 10 1/s); rho 1.30 (sugar-rich); sigma 55 mN/m; theta 60 deg; "
        "thixotropy 0.2 / 20 s.",
    ),
    sauce_row(
        "balsamic_glaze",
        "test",
        0.0,
        3.4,
        0.95,
        1.30,
        0.060,
        55.0,
        0.0,
        1.0,
        0.08,
        "estimated: a reduced balsamic vinegar (must and sugars), nearly Newtonian, n 0.95, "
        "K 3.4 Pa s^n (~3,000 cP at 10 1/s), no yield stress; rho 1.30 like a 60-65 Brix "
        "syrup; sigma 60 mN/m; theta 55 deg; " + _NEWT + ".",
    ),
    sauce_row(
        "hollandaise",
        "test",
        18.0,
        13.0,
        0.40,
        0.98,
        0.035,
        65.0,
        0.5,
        30.0,
        0.15,
        "estimated: an egg-yolk + butter emulsion, a yield-stress, strongly shear-thinning "
        "fluid like a thinned mayonnaise (PHYSICS_NOTES mayonnaise 30-100 Pa [L], here "
        "warmer and looser): tau_y 18 Pa, K 13 Pa s^n, n 0.40 (~5,000 cP at 10 1/s); rho 0.98 "
        "(butterfat); sigma 35 mN/m (emulsion); theta 65 deg; thixotropy 0.5 / 30 s.",
    ),
    sauce_row(
        "tahini",
        "test",
        25.0,
        33.0,
        0.35,
        1.10,
        0.035,
        40.0,
        0.3,
        40.0,
        0.15,
        "estimated: sesame paste thinned with water and lemon for a squeeze bottle: a "
        "particle paste in oil, yield stress 25 Pa, strongly shear-thinning K 33 Pa s^n, "
        "n 0.35 (~10,000 cP at 10 1/s); rho 1.10; sigma 35 mN/m (oil-continuous); theta "
        "40 deg (oil wets the glaze); thixotropy 0.3 / 40 s.",
    ),
    sauce_row(
        "thick_caramel",
        "test",
        0.0,
        20.5,
        0.95,
        1.38,
        0.070,
        65.0,
        0.05,
        20.0,
        0.10,
        "estimated: a thick caramel sauce (cooked sugar, cream) at room temperature, nearly "
        "Newtonian like honey (PHYSICS_NOTES honey 2-40 Pa s [M]): K 20.5 Pa s^n, n 0.95 "
        "(~18,000 cP at 10 1/s), no yield stress; rho 1.38; sigma 70 mN/m (sugar raises "
        "it); theta 65 deg; a slight thixotropy 0.05 / 20 s (milk proteins).",
    ),
)


# ----------------------------------------------------------------------------- shared sensor
@functools.lru_cache(maxsize=4)
def _lowpass(cutoff_hz: float, sample_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """2nd-order Butterworth low-pass (b, a) of the F/T's own filter."""
    b, a = butter(2, cutoff_hz, fs=sample_hz)
    return np.asarray(b), np.asarray(a)


def ft_sensor(
    true: np.ndarray,
    sample_hz: float,
    noise: float,
    mains: float,
    mains_hz: float,
    filter_hz: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """An F/T channel: white noise and a mains line added to ``true`` [M] (sampled at
    ``sample_hz``), then the sensor's low-pass filter started at rest on the first sample.
    Same unit and shape as ``true``."""
    t = np.arange(true.size) / sample_hz
    raw = true + noise * rng.standard_normal(true.size)
    raw = raw + mains * np.sin(2 * np.pi * mains_hz * t + rng.uniform(0.0, 2 * np.pi))
    b, a = _lowpass(filter_hz, sample_hz)
    out, _ = lfilter(b, a, raw, zi=lfilter_zi(b, a) * raw[0])
    return np.asarray(out)


# ----------------------------------------------------------------------------- exploration
def min_jerk_profile(t_s: np.ndarray, duration_s: float, distance: float) -> tuple[np.ndarray, ...]:
    """Minimum-jerk position, velocity and acceleration at ``t_s`` [M] (held outside the move)."""
    s = np.clip(t_s / duration_s, 0.0, 1.0)
    inside = (t_s > 0.0) & (t_s < duration_s)
    pos = distance * (10 * s**3 - 15 * s**4 + 6 * s**5)
    vel = np.where(inside, distance * (30 * s**2 - 60 * s**3 + 30 * s**4) / duration_s, 0.0)
    acc = np.where(inside, distance * (60 * s - 180 * s**2 + 120 * s**3) / duration_s**2, 0.0)
    return pos, vel, acc


def _bilinear(table: np.ndarray, fill_fraction: float, theta_rad: np.ndarray) -> np.ndarray:
    """Read ``table`` [fill grid, theta grid] at one fill fraction and tilts in [0, pi/2]."""
    f = min(max(fill_fraction, 0.0), 1.0) * (FILL_GRID.size - 1)
    i0 = min(int(f), FILL_GRID.size - 2)
    a = f - i0
    row = (1 - a) * table[i0] + a * table[i0 + 1]
    return np.interp(theta_rad, THETA_GRID_RAD, row)


def liquid_com_mirrored(
    fill_fraction: float, theta_rad: np.ndarray, table: tuple[np.ndarray, np.ndarray], length_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Static centre of mass (xi, u) of the liquid at tilts ``theta_rad`` [M], m, also a
    little outside [0, pi/2]: a tilt -x is the mirror image in u of +x, a tilt pi/2 + x that
    of pi/2 - x in xi about the middle of the (cylindrical) body."""
    below = theta_rad < 0.0
    above = theta_rad > np.pi / 2
    th = np.where(below, -theta_rad, np.where(above, np.pi - theta_rad, theta_rad))
    th = np.clip(th, 0.0, np.pi / 2)
    xi = _bilinear(table[0], fill_fraction, th)
    u = _bilinear(table[1], fill_fraction, th)
    return np.where(above, length_m - xi, xi), np.where(below, -u, u)


def slosh_frequency_rad_s(fill_fraction: float, theta_rad: np.ndarray, radius_m: float, length_m: float) -> np.ndarray:
    """The equivalent pendulum's angular frequency at bottle tilts ``theta_rad`` [M], rad/s:
    its length g/omega² moves linearly in the tilt from the upright lateral mode
    (omega² = g xi/R tanh(xi h/R)) to the lying lengthwise one (omega² = g k tanh(k d),
    k = pi/L, d the depth)."""
    upright = G_M_S2 * XI_UPRIGHT / radius_m * math.tanh(XI_UPRIGHT * fill_fraction * length_m / radius_m)
    depth, _ = horizontal_depth_m(fill_fraction, radius_m)
    k = np.pi / length_m
    lying = G_M_S2 * k * math.tanh(k * depth)
    share = np.clip(theta_rad / (np.pi / 2), 0.0, 1.0)
    pendulum_m = G_M_S2 / upright + (G_M_S2 / lying - G_M_S2 / upright) * share
    return np.sqrt(G_M_S2 / pendulum_m)


def boundary_layer_zeta(liquid: LiquidState, omega_rad_s: float, radius_m: float, c: float) -> float:
    """Damping ratio of the viscous boundary layer alone, c sqrt(nu / sqrt(g R³)), with the
    HB viscosity (no yield part) at the wall's shear rate 2 omega, -."""
    rate = 2.0 * omega_rad_s
    nu = liquid.consistency_pa_sn * rate ** (liquid.flow_index - 1.0) / (liquid.density_g_ml * 1000.0)
    return c * math.sqrt(nu / math.sqrt(G_M_S2 * radius_m**3))


def aged_yield_stress_pa(liquid: LiquidState, t_s: np.ndarray, rig: MeniscusExploreRig) -> np.ndarray:
    """Yield stress at ``t_s`` [M], Pa: a structured (yield-stress) sauce stiffens at rest
    after the turn, by ``ageing_per_thinning * (1 - n)`` at long times."""
    if liquid.yield_stress_pa <= 0.0:
        return np.zeros_like(t_s)
    rest = np.maximum(t_s - ROTATION_S, 0.0)
    gain = rig.ageing_per_thinning * (1.0 - liquid.flow_index)
    return liquid.yield_stress_pa * (1.0 + gain * (1.0 - np.exp(-rest / rig.ageing_time_s)))


def distribution_tilt(
    theta: np.ndarray, omega2: np.ndarray, zeta: float, friction: np.ndarray, dt_s: float
) -> np.ndarray:
    """The tilt theta_s [M] at which the liquid lies, rad: a pendulum pulled towards the
    bottle's tilt ``theta`` [M] (omega² [M], rad²/s²), damped by the walls (``zeta``) and
    held by a Coulomb friction ``friction`` [M] (rad/s²) with true sticking, stepped by
    semi-implicit Euler at ``dt_s``."""
    omega = np.sqrt(omega2)
    out = np.empty_like(theta)
    ths, vel = float(theta[0]), 0.0
    out[0] = ths
    th_l, w2_l, w_l, f_l = theta.tolist(), omega2.tolist(), omega.tolist(), friction.tolist()
    for k in range(theta.size - 1):
        pull = -w2_l[k] * (ths - th_l[k]) - 2.0 * zeta * w_l[k] * vel
        fk = f_l[k]
        if vel == 0.0:
            # Stuck: it breaks loose only when gravity's pull beats the yield friction.
            acc = 0.0 if abs(pull) <= fk else pull - math.copysign(fk, pull)
        else:
            acc = pull - math.copysign(fk, vel)
        new = vel + acc * dt_s
        if fk > 0.0 and vel != 0.0 and new * vel < 0.0:
            new = 0.0  # friction stops the motion at a reversal instead of reversing it
        vel = new
        ths += vel * dt_s
        out[k + 1] = ths
    return out


def slosh_tilts(
    liquid: LiquidState, bottle: Bottle, rig: MeniscusExploreRig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The exploration's kinematics: (t_s, bottle tilt theta, its acceleration, the tilt
    theta_s at which the liquid lies), each [M] at ``rig.sample_hz`` over 11 s, rad and rad/s²."""
    radius = bottle.inner_diameter_mm / 2000.0
    length = bottle.height_mm / 1000.0
    fill_fraction = min(liquid.fill_ml * 1e-6 / (np.pi * radius**2 * length), 1.0)
    rho = liquid.density_g_ml * 1000.0
    t = np.arange(int(round((ROTATION_S + PAUSE_S) * rig.sample_hz)) + 1) / rig.sample_hz
    theta, _, ddtheta = min_jerk_profile(t - rig.servo_delay_s, ROTATION_S, ROTATION_RAD)
    omega = slosh_frequency_rad_s(fill_fraction, theta, radius, length)
    _, mean_depth = horizontal_depth_m(fill_fraction, radius)
    zeta = boundary_layer_zeta(liquid, float(omega[-1]), radius, rig.boundary_layer_c)
    # Residual tilt a yield stress holds in a layer of mean depth h: tau_y / (rho g h).
    hold_rad = np.arctan(aged_yield_stress_pa(liquid, t, rig) / (rho * G_M_S2 * mean_depth))
    theta_s = distribution_tilt(theta, omega**2, zeta, omega**2 * hold_rad, 1.0 / rig.sample_hz)
    return t, theta, ddtheta, theta_s


def simulate_exploration(
    liquid: LiquidState, bottle: Bottle, rng: np.random.Generator, rig: MeniscusExploreRig
) -> Exploration:
    """Torque record of one exploration (90° in 1 s, 10 s pause) at ``rig.sample_hz``.

    Args:
      liquid: the liquid now (tau_y and K with the cell's thixotropic rise applied).
      bottle: geometry and empty mass.
      rng: noise source.
      rig: arm, slosh and sensor constants.
    """
    radius = bottle.inner_diameter_mm / 2000.0
    length = bottle.height_mm / 1000.0
    volume = liquid.fill_ml * 1e-6
    fill_fraction = min(volume / (np.pi * radius**2 * length), 1.0)
    mass = liquid.density_g_ml * 1000.0 * volume
    t, theta, ddtheta, theta_s = slosh_tilts(liquid, bottle, rig)
    xi_c, u_c = liquid_com_mirrored(fill_fraction, theta_s, liquid_com_table(radius, length), length)

    cos, sin = np.cos(theta), np.sin(theta)
    lateral = rig.bottle_offset_m + u_c
    axial = xi_c - rig.grip_xi_m
    moment = (
        rig.gripper_mass_kg * (rig.gripper_com_x_m * cos - rig.gripper_com_y_m * sin)
        + bottle.mass_empty_g / 1000.0 * (rig.bottle_offset_m * cos - (length / 2 - rig.grip_xi_m) * sin)
        + mass * (lateral * cos - axial * sin)
    )
    inertia = rig.rig_inertia_kg_m2 + mass * (lateral**2 + axial**2)
    torque = -G_M_S2 * moment + inertia * ddtheta

    step_at = rng.uniform(0.0, float(t[-1]))
    torque = torque + rig.bias_step_nm * rng.standard_normal() * (t >= step_at)
    measured = ft_sensor(torque, rig.sample_hz, rig.noise_nm, rig.mains_nm, rig.mains_hz, rig.filter_hz, rng)
    tick = 2 * np.pi / 2**rig.encoder_bits
    angle = np.round(theta / tick) * tick
    return Exploration(t_s=t, angle_rad=angle, torque_nm=measured)


# ----------------------------------------------------------------------------- squeeze
def slew_limited_mm(command_t_s: np.ndarray, command_mm: np.ndarray, t_s: np.ndarray, speed_mm_s: float) -> np.ndarray:
    """The fingers' separation at ``t_s`` [M] (uniform steps from 0), mm: the piecewise linear
    command, followed exactly except where it moves faster than ``speed_mm_s``."""
    cmd = np.interp(t_s, command_t_s, command_mm).tolist()
    dt = float(t_s[1] - t_s[0])
    step = speed_mm_s * dt
    out = np.empty(len(cmd))
    d = cmd[0]
    for i, c in enumerate(cmd):
        d += min(max(c - d, -step), step)
        out[i] = d
    return out


def hb_tube_flow_m3_s(tau_w: float, tau_y: float, k: float, n: float, r: float) -> float:
    """Exact Herschel–Bulkley flow through a tube of radius ``r`` (m) at wall stress
    ``tau_w`` (Pa), with its unyielded plug core, m³/s (Chhabra & Richardson; PHYSICS_NOTES §2):
    Q = pi r³ n/(K^(1/n) tau_w³) (tau_w - tau_y)^(1+1/n) [x²/(1+3n) + 2 tau_y x/(1+2n) + tau_y²/(1+n)]."""
    x = tau_w - tau_y
    if x <= 0.0:
        return 0.0
    bracket = x * x / (1 + 3 * n) + 2 * tau_y * x / (1 + 2 * n) + tau_y * tau_y / (1 + n)
    return math.pi * r**3 * n / (k ** (1 / n) * tau_w**3) * x ** (1 + 1 / n) * bracket


def nozzle_flow_m3_s(
    dp_pa: float, tau_y: float, k: float, n: float, rho: float, r: float, rig: MeniscusSqueezeRig
) -> float:
    """Flow through the capillary tip for an excess drive ``dp_pa`` (Pa), m³/s: the HB tube
    loss 2 tau_w L/r in series with the kinetic loss c rho v²/2, solved by Newton on the wall
    stress (the residual is convex and increasing, so Newton from the kinetic-free upper bound
    descends monotonically onto the root). Zero below the yield threshold 2 tau_y L/r."""
    length = rig.tip_length_m
    tau_hi = dp_pa * r / (2.0 * length)
    if tau_hi <= tau_y:
        return 0.0
    kin = rig.kinetic_loss * rho / (2.0 * (math.pi * r * r) ** 2)
    tw = tau_hi
    for _ in range(60):
        q = hb_tube_flow_m3_s(tw, tau_y, k, n, r)
        g = 2.0 * tw * length / r + kin * q * q - dp_pa
        if g <= 1e-9 * dp_pa:
            break
        rate = ((tw - tau_y) / k) ** (1.0 / n)
        dq = (math.pi * r**3 * rate - 3.0 * q) / tw  # from d(Q tau_w³)/d tau_w = pi r³ tau_w² rate
        new = tw - g / (2.0 * length / r + 2.0 * kin * q * dq)
        new = max(new, 0.5 * (tw + tau_y))  # never below the plug limit (safeguard only)
        if abs(new - tw) <= 1e-12 * tw:
            break
        tw = new
    return hb_tube_flow_m3_s(tw, tau_y, k, n, r)


def gas_pressure_pa(geometric_m3: float, gas_pa_m3: float, compliance_m3_pa: float) -> float:
    """Gauge pressure p of isothermal air (P + p)(V + C p) = N in a bottle whose air volume
    is ``geometric_m3`` at p = 0 and whose wall bulges by C p, Pa (the root of the quadratic,
    in its cancellation-free form)."""
    b = geometric_m3 + compliance_m3_pa * P_ATM_PA
    excess = gas_pa_m3 - P_ATM_PA * geometric_m3
    return 2.0 * excess / (b + math.sqrt(max(b * b + 4.0 * compliance_m3_pa * excess, 0.0)))


def simulate_squeeze(
    liquid: FlowLiquid,
    bottle: Bottle,
    command_t_s: np.ndarray,
    command_mm: np.ndarray,
    rng: np.random.Generator,
    rig: MeniscusSqueezeRig,
) -> SqueezeOutcome:
    """One squeeze cycle under the commanded finger separation (piecewise linear, held after
    its last sample), recorded at ``rig.record_hz`` until ``rig.record_after_s`` after it.

    Args:
      liquid: the liquid in the bottle now.
      bottle: geometry (inner diameter, capacity, nozzle diameter, empty mass).
      command_t_s, command_mm: commanded finger separation, s and mm. Shape [K].
      rng: the bottle's seating, the meniscus at rest, the neck plug and sensor noise
        (``sim.world.mean_draws()`` for the noise-free run).
      rig: bottle, nozzle and sensor constants.
    """
    cmd_t = np.asarray(command_t_s, dtype=float)
    cmd_d = np.asarray(command_mm, dtype=float)
    t_end = float(cmd_t[-1]) + rig.record_after_s
    # Random inputs first (their means give the noise-free run).
    contact_mm = rig.contact_mm + rng.uniform(-rig.contact_jitter_mm, rig.contact_jitter_mm)
    retracted = rng.uniform(0.0, 1.0)
    plug_factor = rng.uniform(1.0 - rig.plug_spread, 1.0 + rig.plug_spread)

    radius = bottle.inner_diameter_mm / 2000.0
    area = math.pi * radius**2
    rho = liquid.density_g_ml * 1000.0
    fill = liquid.fill_ml * 1e-6
    capacity = bottle.capacity_ml * 1e-6
    orifice = bottle.nozzle_diameter_mm / 2000.0
    sigma = liquid.surface_tension_n_m
    n, k = liquid.flow_index, liquid.consistency_pa_sn
    thixo = liquid.thixotropy * liquid.structure

    # Finger trajectory and squeezed volume on a fine grid (read by index in the ODE).
    grid_t = np.arange(int(math.ceil(t_end / rig.servo_dt_s)) + 2) * rig.servo_dt_s
    fingers = slew_limited_mm(cmd_t, cmd_d, grid_t, rig.finger_speed_mm_s)
    squeezed = (rig.dent_area_m2 * np.maximum(contact_mm - fingers, 0.0) / 1000.0).tolist()

    def squeezed_m3(t: float) -> float:
        x = t / rig.servo_dt_s
        i = min(int(x), len(squeezed) - 2)
        a = x - i
        return (1 - a) * squeezed[i] + a * squeezed[i + 1]

    air_column = max(capacity - fill, 0.0) / area
    plug = 0.0
    if liquid.yield_stress_pa > 0.0:
        plug = min(rig.plug_per_air * air_column * plug_factor, rig.neck_length_m)
    head0 = rho * G_M_S2 * (fill / area + rig.neck_length_m)
    recede = rig.recede_fraction * 2.0 * sigma / orifice
    p0 = -head0 - retracted * recede  # the air's tension holds the head and the retracted meniscus
    gas0 = (P_ATM_PA + p0) * (capacity - squeezed_m3(0.0) - fill + rig.wall_compliance_m3_pa * p0)
    burst_pa = 2.0 * sigma / orifice  # a meniscus bulged to a hemisphere
    jet_pa = sigma / orifice  # Laplace pressure of the flowing jet
    plug_m3 = math.pi * rig.neck_radius_m**2 * plug

    def yield_pa(v_out: float) -> float:
        """Structured yield stress after ``v_out`` m³ have flowed, Pa."""
        return liquid.yield_stress_pa * (1.0 + thixo * math.exp(-v_out * 1e6 / rig.breakdown_ml))

    def thresholds(v_out: float) -> tuple[float, float, float]:
        """(tau_y Pa, tip yield threshold Pa, neck plug threshold Pa) after ``v_out``."""
        tau = yield_pa(v_out)
        tip = 2.0 * tau * rig.tip_length_m / orifice
        left = max(1.0 - v_out / plug_m3, 0.0) if plug_m3 > 0 else 0.0
        neck = 2.0 * tau * plug / rig.neck_radius_m * left
        return tau, tip, neck

    def pressure_and_drive(t: float, y: np.ndarray) -> tuple[float, float]:
        v_out, dissolved, drawn = y[0], y[1], y[2]
        liquid_m3 = fill - v_out
        geometric = capacity - squeezed_m3(t) - liquid_m3
        p = gas_pressure_pa(geometric, gas0 - dissolved + drawn, rig.wall_compliance_m3_pa)
        return p, p + rho * G_M_S2 * (liquid_m3 / area + rig.neck_length_m)

    def flow_m3_s(y: np.ndarray, drive: float) -> float:
        if y[0] >= fill:
            return 0.0
        tau, _, neck = thresholds(y[0])
        excess = drive - neck - jet_pa
        return nozzle_flow_m3_s(excess, tau, k, n, rho, orifice, rig) if excess > 0.0 else 0.0

    def rhs(t: float, y: np.ndarray, flowing: bool) -> list[float]:
        p, drive = pressure_and_drive(t, y)
        q = flow_m3_s(y, drive) if flowing else 0.0
        liquid_m3 = fill - y[0]
        d_dissolved = (rig.ostwald * liquid_m3 * (p - p0) - y[1]) / rig.dissolve_time_s
        _, tip, _ = thresholds(y[0])
        suction = -drive - (recede + tip)
        d_drawn = P_ATM_PA * rig.air_inflow_m3_s_pa * suction if (not flowing and suction > 0.0) else 0.0
        return [q, d_dissolved, d_drawn]

    def burst(t: float, y: np.ndarray, *args: object) -> float:
        """> 0 once the drive beats the meniscus and the yield thresholds (solve_ivp passes
        the rhs's ``args`` along)."""
        drive = pressure_and_drive(t, y)[1]
        tip, neck = thresholds(y[0])[1:]
        return drive - neck - tip - burst_pa

    def pinch(t: float, y: np.ndarray, *args: object) -> float:
        """< 0 once the jet's drive no longer beats its Laplace pressure and the thresholds."""
        drive = pressure_and_drive(t, y)[1]
        tip, neck = thresholds(y[0])[1:]
        return drive - neck - jet_pa - tip

    burst.terminal, burst.direction = True, 1.0  # type: ignore[attr-defined]
    pinch.terminal, pinch.direction = True, -1.0  # type: ignore[attr-defined]

    t = np.arange(int(round(t_end * rig.record_hz)) + 1) / rig.record_hz
    t_stop = max(t_end, float(t[-1]))
    states = np.zeros((3, t.size))
    y = np.zeros(3)
    t0, flowing, done, phases = 0.0, False, 0, 0
    last_flow_s = 0.0
    while done < t.size:
        # A phase may start already past its switch (the switch is a threshold, not only a crossing).
        if phases < rig.max_phases and (pinch(t0, y) < 0.0 if flowing else burst(t0, y) > 0.0):
            flowing = not flowing
            phases += 1
            continue
        event = (pinch if flowing else burst) if phases < rig.max_phases else None
        sol = solve_ivp(
            rhs,
            (t0, t_stop),
            y,
            method="LSODA",
            t_eval=t[done:],
            args=(flowing,),
            events=event,
            rtol=1e-6,
            atol=[1e-12, 1e-7, 1e-7],
            max_step=0.05,
        )
        if not sol.success:
            raise RuntimeError(f"squeeze ODE failed: {sol.message}")
        m = sol.t.size
        states[:, done : done + m] = sol.y
        done += m
        if flowing:
            last_flow_s = float(sol.t_events[0][0]) if sol.status == 1 else t_stop
        if sol.status != 1:
            break
        t0, y = float(sol.t_events[0][0]), np.asarray(sol.y_events[0][0], float)
        flowing = not flowing
        phases += 1
    v_out = np.minimum(np.maximum.accumulate(states[0]), fill)
    dispensed_ml = v_out * 1e6
    flow = np.gradient(v_out, t) * 1e6

    structure = liquid.structure
    if liquid.thixotropy > 0.0:
        broken = liquid.structure * math.exp(-dispensed_ml[-1] / rig.breakdown_ml)
        rest_s = max(t_stop - last_flow_s, 0.0) if dispensed_ml[-1] > 0 else t_stop
        structure = 1.0 - (1.0 - broken) * math.exp(-rest_s / liquid.thixotropy_time_s)

    scale_t, scale_g = _scale_record(t, dispensed_ml, flow, liquid.density_g_ml, orifice, t_end, rng, rig)
    force = _wrist_force_n(t, dispensed_ml, flow, liquid, bottle, orifice, rng, rig)
    fingers_t = np.interp(t, grid_t, fingers) + rig.gripper_noise_mm * rng.standard_normal(t.size)
    return SqueezeOutcome(
        t_s=t,
        gripper_mm=np.round(fingers_t / rig.gripper_step_mm) * rig.gripper_step_mm,
        wrist_force_n=force,
        flow_ml_s=flow,
        dispensed_ml=dispensed_ml,
        scale_t_s=scale_t,
        scale_mass_g=scale_g,
        structure=float(min(max(structure, 0.0), 1.0)),
    )


def _scale_record(
    t: np.ndarray,
    dispensed_ml: np.ndarray,
    flow_ml_s: np.ndarray,
    density_g_ml: float,
    orifice_m: float,
    t_end: float,
    rng: np.random.Generator,
    rig: MeniscusSqueezeRig,
) -> tuple[np.ndarray, np.ndarray]:
    """The 5 Hz scale: what landed plus the stream's impact through a 2nd-order load cell,
    each reading the mean over its 0.2 s period, noise and 0.1 g steps. (t_s [S], g [S])."""
    fall_s = math.sqrt(2 * rig.nozzle_height_m / G_M_S2)
    landed_g = np.interp(t - fall_s, t, dispensed_ml * density_g_ml, left=0.0)
    q_m3_s = np.interp(t - fall_s, t, flow_ml_s, left=0.0) * 1e-6
    exit_m_s = q_m3_s / (math.pi * orifice_m**2)
    impact_g = density_g_ml * 1000.0 * q_m3_s * np.sqrt(exit_m_s**2 + 2 * G_M_S2 * rig.nozzle_height_m) / G_M_S2 * 1e3
    w = 2 * np.pi * rig.scale_natural_hz
    bz, az = bilinear([w * w], [1.0, 2 * rig.scale_zeta * w, w * w], fs=rig.record_hz)
    load = lfilter(bz, az, landed_g + impact_g)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (load[1:] + load[:-1]) * np.diff(t))])
    period = 1.0 / rig.scale_hz
    scale_t = np.arange(rng.uniform(0.0, period), t_end, period)
    window = np.minimum(scale_t, period)
    mean = (np.interp(scale_t, t, integral) - np.interp(scale_t - window, t, integral)) / np.maximum(window, 1e-9)
    raw = mean + rig.scale_noise_g * rng.standard_normal(scale_t.size)
    return scale_t, np.round(raw / rig.scale_step_g) * rig.scale_step_g


def _wrist_force_n(
    t: np.ndarray,
    dispensed_ml: np.ndarray,
    flow_ml_s: np.ndarray,
    liquid: FlowLiquid,
    bottle: Bottle,
    orifice_m: float,
    rng: np.random.Generator,
    rig: MeniscusSqueezeRig,
) -> np.ndarray:
    """Wrist force along gravity at ``t`` [M], N: gripper, bottle and what is left in it,
    less the jet's reaction, through the F/T channel (noise, mains, 100 Hz filter) sampled
    at 1 kHz and read at the record rate."""
    remaining_kg = (liquid.fill_ml - dispensed_ml) * liquid.density_g_ml / 1000.0
    q = flow_ml_s * 1e-6
    jet_n = liquid.density_g_ml * 1000.0 * q * q / (math.pi * orifice_m**2)
    true = G_M_S2 * (rig.gripper_mass_kg + bottle.mass_empty_g / 1000.0 + remaining_kg) - jet_n
    fine_hz = 1000.0
    fine_t = np.arange(int(round(t[-1] * fine_hz)) + 1) / fine_hz
    fine = ft_sensor(np.interp(fine_t, t, true), fine_hz, rig.force_noise_n, rig.mains_n, 50.0, 100.0, rng)
    return np.interp(t, fine_t, fine)


# ----------------------------------------------------------------------------- bead
def advancing_angle_rad(liquid: BeadLiquid, rig: MeniscusDepositRig) -> float:
    """Advancing contact angle: the static angle plus a hysteresis that grows with the
    particles of a shear-thinning sauce, rad (capped below 170°)."""
    extra = rig.advancing_extra_deg + rig.advancing_per_thinning_deg * (1.0 - min(liquid.flow_index, 1.0))
    return math.radians(min(liquid.contact_angle_deg + extra, 170.0))


@functools.lru_cache(maxsize=64)
def capillary_ridge_table(theta_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact 2-D sessile ridge (Young–Laplace with gravity) at contact angle ``theta_rad``,
    in capillary lengths: (log area [M], log width [M]), area increasing.

    With the surface angle phi (0 at the apex), the apex curvature beta and depth zeta below
    the apex, curvature = beta + zeta gives cos(phi) = 1 - beta zeta - zeta²/2, so
    q(phi) = beta + zeta = sqrt(beta² + 2 (1 - cos phi)); the half-width is
    int_0^theta cos(phi)/q dphi and the area 2 int_0^theta (H - zeta) cos(phi)/q dphi,
    H = zeta(theta). beta -> 0 is the puddle of height 2 sin(theta/2); beta large the cap.
    """
    beta = np.logspace(-7.0, 4.0, 240)[:, None]
    phi = theta_rad * np.concatenate([[0.0], np.logspace(-8.0, 0.0, 500)])[None, :]
    q = np.sqrt(beta**2 + 2.0 * (1.0 - np.cos(phi)))
    depth = q - beta
    height = depth[:, -1:]
    dphi = np.diff(phi, axis=1)

    def integral(f: np.ndarray) -> np.ndarray:
        return np.sum(0.5 * (f[:, 1:] + f[:, :-1]) * dphi, axis=1)

    half_width = integral(np.cos(phi) / q)
    area = 2.0 * integral((height - depth) * np.cos(phi) / q)
    order = np.argsort(area)
    return np.log(area[order]), np.log(2.0 * half_width[order])


def ridge_width_m(area_m2: np.ndarray, theta_rad: float, capillary_length_m: float) -> np.ndarray:
    """Width of the capillary ridge of cross-section ``area_m2`` (any shape), m; beyond the
    table, the cap (w ~ sqrt(A)) and the puddle (each extra area widens it at the puddle's
    height 2 l_c sin(theta/2)) asymptotes."""
    log_a, log_w = capillary_ridge_table(round(theta_rad, 9))
    x = np.maximum(area_m2, 1e-18) / capillary_length_m**2
    inside = np.exp(np.interp(np.log(x), log_a, log_w))
    small = np.exp(log_w[0]) * np.sqrt(x / np.exp(log_a[0]))
    large = np.exp(log_w[-1]) + (x - np.exp(log_a[-1])) / (2.0 * math.sin(theta_rad / 2.0))
    width = np.where(x < np.exp(log_a[0]), small, np.where(x > np.exp(log_a[-1]), large, inside))
    return width * capillary_length_m


def spreading_time_s(liquid: BeadLiquid, rig: MeniscusDepositRig) -> float:
    """Viscous-gravity relaxation time of a bead, s: c eta / (rho g l_c) with the HB
    viscosity at 1 1/s (the yield part is the arrest's business)."""
    rho = liquid.density_g_ml * 1000.0
    cap_length = math.sqrt(liquid.surface_tension_n_m / (rho * G_M_S2))
    return rig.spread_time_factor * liquid.consistency_pa_sn / (rho * G_M_S2 * cap_length)


def bead_width_mm(
    area_mm2: np.ndarray, age_s: np.ndarray | float, liquid: BeadLiquid, rig: MeniscusDepositRig
) -> np.ndarray:
    """Width of an even, straight bead of cross-section ``area_mm2`` (mm², any shape, > 0)
    ``age_s`` after it landed (s, broadcastable), mm: it relaxes from the extruded thread
    towards the smaller of the pinned capillary ridge and the yield plateau. Increases with
    the area (every term does, and the relaxation fraction does not depend on it)."""
    area = np.maximum(np.asarray(area_mm2, dtype=float), 1e-6) * 1e-6
    age = np.maximum(np.asarray(age_s, dtype=float), 0.0)
    rho = liquid.density_g_ml * 1000.0
    cap_length = math.sqrt(liquid.surface_tension_n_m / (rho * G_M_S2))
    extruded = np.sqrt(4.0 * area / np.pi)
    target = ridge_width_m(area, advancing_angle_rad(liquid, rig), cap_length)
    if liquid.yield_stress_pa > 0.0:
        plateau_m = rig.yield_height_factor * liquid.yield_stress_pa / (rho * G_M_S2)
        target = np.minimum(target, 4.0 * area / (np.pi * plateau_m))
    target = np.maximum(target, extruded)
    spread = 1.0 - np.exp(-age / spreading_time_s(liquid, rig))
    return (extruded + (target - extruded) * spread) * 1000.0


def exponential_noise(n: int, length: float, rng: np.random.Generator) -> np.ndarray:
    """Stationary unit-variance noise [n] with correlation exp(-|lag| / length samples)."""
    white = rng.standard_normal(max(n, 1))
    a = math.exp(-1.0 / length)
    out, _ = lfilter([math.sqrt(1.0 - a * a)], [1.0, -a], white[1:], zi=[a * white[0]])
    return np.concatenate([white[:1], out])[:n]


def lay_stream(
    t_s: np.ndarray,
    flow_ml_s: np.ndarray,
    x_mm: np.ndarray,
    y_mm: np.ndarray,
    fall_s: float,
    rng: np.random.Generator,
    rig: MeniscusDepositRig,
) -> Stroke:
    """Lay ``flow_ml_s`` [M] along the nozzle track ``(x_mm, y_mm)`` [M]: what leaves at t
    lands ``fall_s`` later, carried ahead by the nozzle's speed along the track
    (ballistic, so a tail lands past the track's end), binned per mm and smeared by a
    two-sided exponential. The ripple field is unit-variance, exponentially correlated noise; :func:`stroke_widths_mm` turns it into
    roughness and beading."""
    seg = np.hypot(np.diff(x_mm), np.diff(y_mm))
    s_track = np.concatenate([[0.0], np.cumsum(seg)])
    speed = np.gradient(s_track, t_s) if t_s.size > 1 else np.zeros_like(s_track)
    # What is carried past the end lands past it (the line gets a tail; labels stop at the end).
    s_land = np.maximum(s_track + speed * fall_s, 0.0)
    dv = np.concatenate([[0.0], 0.5 * (flow_ml_s[1:] + flow_ml_s[:-1]) * np.diff(t_s)])
    dv = np.maximum(dv, 0.0)
    n_bins = int(np.ceil(max(float(s_land.max()), float(s_track[-1])))) + 1
    edges = np.arange(n_bins + 1) - 0.5
    vol = np.histogram(s_land, bins=edges, weights=dv)[0]
    when = np.histogram(s_land, bins=edges, weights=dv * (t_s + fall_s))[0]
    half = int(6 * rig.smear_mm) + 1
    kernel = np.exp(-np.abs(np.arange(-half, half + 1)) / rig.smear_mm)
    kernel /= kernel.sum()
    vol_s = np.convolve(np.pad(vol, half, mode="reflect"), kernel, mode="valid")
    landed = np.divide(when, vol, out=np.full(n_bins, float(t_s[-1])), where=vol > 0)
    s_mm = np.arange(n_bins, dtype=float)
    return Stroke(
        s_mm=s_mm,
        x_mm=np.interp(s_mm, s_track, x_mm),
        y_mm=np.interp(s_mm, s_track, y_mm),
        volume_per_length_ml_cm=vol_s * 10.0,
        landed_s=landed,
        ripple=exponential_noise(n_bins, rig.roughness_length_mm, rng),
    )


def beading_amplitude(liquid: BeadLiquid, rig: MeniscusDepositRig) -> float:
    """Relative amplitude of the Plateau–Rayleigh-like beading of a thin liquid's line, -:
    none for a yield-stress sauce (the bead is arrested), dying out with the viscosity."""
    if liquid.yield_stress_pa > 0.0:
        return 0.0
    return rig.beading_amplitude * math.exp(-liquid.consistency_pa_sn / rig.beading_viscosity_pa_s)


def stroke_widths_mm(stroke: Stroke, read_at_s: float, liquid: BeadLiquid, rig: MeniscusDepositRig) -> np.ndarray:
    """True width along ``stroke`` read at ``read_at_s`` (stroke clock), mm [B]; 0 where
    nothing landed: the even bead's width times roughness and beading (a wave of
    ``beading_wavelength_widths`` mean widths whose phase wanders with the ripple field)."""
    area = stroke.volume_per_length_ml_cm * ML_CM_TO_MM2
    width = bead_width_mm(np.maximum(area, 1e-6), read_at_s - stroke.landed_s, liquid, rig)
    wet = area > 1e-3
    mean_w = float(np.mean(width[wet])) if np.any(wet) else 1.0
    phase = 2 * np.pi * stroke.s_mm / (rig.beading_wavelength_widths * mean_w) + 2.0 * stroke.ripple
    factor = 1.0 + rig.roughness * stroke.ripple + beading_amplitude(liquid, rig) * np.sin(phase)
    return np.where(wet, width * np.maximum(factor, 0.1), 0.0)


# ----------------------------------------------------------------------------- world
@dataclasses.dataclass(frozen=True)
class MeniscusWorld:
    """The ``meniscus`` world (module docstring): stiff PET bottle, pinned meniscus and
    plug-flow nozzle, one-mode sticking slosh, pinned capillary beads."""

    explore_rig: MeniscusExploreRig = MeniscusExploreRig()
    squeeze_rig: MeniscusSqueezeRig = MeniscusSqueezeRig()
    deposit_rig: MeniscusDepositRig = MeniscusDepositRig()
    name: str = "meniscus"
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
        return simulate_exploration(liquid, bottle, rng, self.explore_rig)

    def profile_command(self, profile: SqueezeProfile) -> tuple[np.ndarray, np.ndarray]:
        rig = self.squeeze_rig
        t = np.append(profile.t_s, profile.duration_s + rig.release_s)
        d = np.append(profile.gripper_mm, profile.gripper_mm[0] + rig.release_open_mm)
        return t, d

    def squeeze(
        self,
        liquid: FlowLiquid,
        bottle: Bottle,
        command_t_s: np.ndarray,
        command_mm: np.ndarray,
        rng: np.random.Generator,
    ) -> SqueezeOutcome:
        return simulate_squeeze(liquid, bottle, command_t_s, command_mm, rng, self.squeeze_rig)

    def true_squeeze(
        self, liquid: FlowLiquid, bottle: Bottle, command_t_s: np.ndarray, command_mm: np.ndarray
    ) -> SqueezeOutcome:
        return simulate_squeeze(liquid, bottle, command_t_s, command_mm, mean_draws(), self.squeeze_rig)

    def lay_stream(
        self,
        t_s: np.ndarray,
        flow_ml_s: np.ndarray,
        x_mm: np.ndarray,
        y_mm: np.ndarray,
        fall_s: float,
        rng: np.random.Generator,
    ) -> Stroke:
        return lay_stream(t_s, flow_ml_s, x_mm, y_mm, fall_s, rng, self.deposit_rig)

    def stroke_widths_mm(self, stroke: Stroke, read_at_s: float, liquid: BeadLiquid) -> np.ndarray:
        return stroke_widths_mm(stroke, read_at_s, liquid, self.deposit_rig)

    def bead_width_mm(self, area_mm2: np.ndarray, age_s: float, liquid: BeadLiquid) -> np.ndarray:
        return bead_width_mm(area_mm2, age_s, liquid, self.deposit_rig)

    def label_widths_mm(self, widths_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The session's operator: their fixed bias, noise proportional to the width, the
        ruler's 0.5 mm steps; 0 where nothing landed, mm [R]."""
        rig = self.deposit_rig
        noisy = widths_mm * (1.0 + rig.label_relative * rng.standard_normal(widths_mm.size)) + rig.label_bias_mm
        read = np.round(np.maximum(noisy, 0.0) / rig.label_step_mm) * rig.label_step_mm
        return np.where(widths_mm > 0, read, 0.0)


WORLD = MeniscusWorld()
