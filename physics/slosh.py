"""Exploration torque block of the grey-box model: rigid rig + bottle + one sloshing mode.

The exploration turns the bottle from hanging nozzle-down (θ = 0) to lying on its side
(θ = π/2) in 1 s, then holds it for 10 s while the wrist torque is recorded (DESIGN.md,
"The grey-box model", item 1). This module maps the *measured* angle θ(t) on a uniform
grid t = k·dt to the wrist torque τ(t), N·m, as a pure, jit-able, vmap-able and
differentiable function of a :class:`SloshCell` (learned rig constants, raw), a
:class:`physics.params.Liquid` and a :class:`physics.params.Geometry`.

Frames (the same as ``sim/geometry.py``): axial coordinate ξ from the nozzle end (0) to
the base (L); lateral coordinate u in the rotation plane from the bottle axis. In these
coordinates gravity points along (−cosθ, −sinθ); a point (ξ, u) sits at horizontal
lever x = (e + u)·cosθ − (ξ − ξ_g)·sinθ from the wrist axis (ξ_g: where the axis crosses
the bottle, e: lateral offset of the bottle axis).

Model, as implemented (g = 9.81 m/s²)::

    τ = b + a_c cosθ + a_s sinθ + I θ̈                                  rig (learned)
        − g m_b [e cosθ − (L/2 − ξ_g) sinθ]                             empty bottle
        − g m_l [(e + u_eq(θ)) cosθ − (ξ_c − ξ_g) sinθ]                 liquid

    ξ_c'' = −ω²(θ)(ξ_c − ξ_eq(θ)) − 2ζω ξ_c' − F_y tanh(ξ_c'/v_ε)
            + θ'²(ξ_c − ξ_g) − θ''(e + u_eq)                            centrifugal, Euler

- Statics ξ_eq(θ), u_eq(θ): the exact centroid of a *2-D strip* of width W = √3·R (same
  second moment of area as the circle, so the nearly-upright regime
  ξ = h/2 + R²tan²θ/(8h) is exact for the cylinder) cut by the tilted free surface, in
  closed form for its four regimes (surface across both side walls, across both end
  caps, liquid corner triangle, air corner triangle), which the simpler blend
  (h/2)cos²θ + (L/2)sin²θ is not at steep tilts (``tests/physics/test_slosh.py`` holds
  the regimes to a brute-force integration of the cylinder).
- Frequency: ω² = cos²θ·ω_up² + sin²θ·ω_hor²; upright first mode
  ω_up² = (g ξ₁/R) tanh(ξ₁ h_up/R), ξ₁ = 1.84118 (Abramson 1966, NASA SP-106);
  lying down, lengthwise ω_hor² = g k tanh(k h), k = π/L, h the depth of the liquid
  lying in the cylinder (circular segment of area fraction f, solved by three Newton
  steps from a cube-root start: residual < 1e-9).
- Damping: ζ = ζ_0 + s_ζ·[C√(ν/√(gR³))·D(h/R) + 3νω/(2 g h_m³ k²)]: wall boundary
  layer (Stephens et al. 1962, NASA TN D-1367; C = 0.83, depth factor
  D = 1 + 0.318/sinh(1.84h/R)·(1 + (1−h/R)/cosh(1.84h/R))) plus lubrication creep of a
  thin layer (rate ρ g h³k²/(3μ) equals ω/(2ζ) of the overdamped mode), with
  ν = K γ̇^(n−1)/ρ at the slosh's own shear rate γ̇ = γ̇_0 + c_γ|ξ_c'|/h_m (γ̇_0, c_γ
  learned; taken at the previous step's speed), so a shear-thinning liquid runs thin while
  it moves and its creep slows as it stiffens near rest; h_m = mean depth (area /
  free-surface width).
- Sensor: the feature's pause spectrum of the model adds a learned noise floor in
  quadrature, √(A² + a_n²) (:func:`with_sensor_noise`): a measured spectrum never falls
  below the sensor's noise, and a model without it would be fitted to noise in the empty
  bins.
- Yield: the surface keeps a slope τ_y/(ρ g h_m) (PHYSICS_NOTES §4), i.e. a residual CoM
  offset Δ_y = s_y τ_y L²/(12 ρ g h_m²) (linear depth profile; s_y a learned factor),
  held by a friction
  F_y = ω²Δ_y with the regularised sign tanh(v/v_ε), v_ε = 0.3 mm/s.

Integration (:func:`liquid_com_rollout`): per step, the velocity is advanced with the
damping integrated exactly (exponential Euler: v⁺ = e^{−c dt}v + φ·(f − F_y tanh(v⁺/v_ε)),
c = 2ζω, φ = (1 − e^{−c dt})/c) and the friction fully implicit (the scalar equation is
monotone; Newton from a bracketing start converges monotonically, and a final Newton
step on stopped gradients gives the implicit-function derivative), then ξ⁺ = ξ + dt·v⁺
(symplectic). Stable for any ζ and any friction stiffness when ω·dt < 2 (ω ≲ 25 rad/s
for a 16 oz bottle: dt up to 80 ms). For the linear mode the amplitude decay per step is
exact (determinant e^{−c dt}), the frequency error is (ω dt)²/24 (3e-6 at dt = 1 ms) and
ξ lags by half a step (phase ω dt/2); ``tests/physics/test_slosh.py`` checks the
second-order frequency error.

Not modelled: the inertia of the liquid about the wrist axis, m_l·((ξ_c − ξ_g)² + e²)·θ̈
(≲ 0.03 N·m at the peak angular acceleration of the turn for 500 ml; the learned I takes
its mean over the fills), the reaction of the liquid's axial acceleration (m_l ξ̈_c e,
≈ ω²e/g ≈ 3 % of the gravity moment of the slosh), and lateral slosh.

Public API::

    SloshCell, SloshCellPhysical, init_slosh_cell(**physical), slosh_cell_physical(cell)
    SloshModes, slosh_modes(cell, liquid, geom)
    liquid_com_static(geom, fill_fraction, angle_rad) -> (xi_m, u_m)
    liquid_com_rollout(cell, liquid, geom, angle_rad, dt_s, initial_offset_m=0.) -> SloshTrajectory
    torque_nm(cell, liquid, geom, angle_rad, dt_s, initial_offset_m=0.) -> Array[N]
    resample_uniform(t_s, values, dt_s, duration_s=11.) -> (t_grid, values_grid)   (numpy)
    FeatureOpsJax, feature_ops_jax(ops), feature_jax(ops, torque_nm, total_mass_g) -> Array[33]
    with_sensor_noise(cell, feature) -> Array[33]
    torque_feature(cell, liquid, geom, angle_grid, dt_s, ops, total_mass_g) -> Array[33]
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ka.features import ROTATION_SAMPLE_T_S, SPECTRUM_FREQ_HZ, FeatureOperators
from physics.params import Geometry, Liquid, learned, physical_params, to_physical, to_raw

Array = jax.Array

G_M_S2 = 9.81
# First zero of J1', the first sloshing mode of an upright cylinder (Abramson 1966).
XI_1 = 1.84118
# Boundary-layer damping constant C of Stephens et al. (1962), measured 0.79–0.92.
BOUNDARY_LAYER_C = 0.83
# Regularisation of sign(v) in the yield friction, m/s: creep below yield is ~ mm over
# the 10 s pause, so 0.3 mm/s separates "stopped" from "moving" (PHYSICS_NOTES §4).
FRICTION_VELOCITY_M_S = 3e-4
# Width of the 2-D strip standing in for the circular cross-section in the statics:
# √3·R has the circle's second moment of area (R²/4 per unit area).
STRIP_WIDTH_PER_RADIUS = math.sqrt(3.0)

# Numerical guards (not physics): the geometry is evaluated at a fill fraction kept in
# [1e-4, 1 − 1e-4] (an empty or brim-full cylinder has no free surface), the free-surface
# width of the lying bottle is floored smoothly at 5 % of the diameter (mean depth of a
# nearly full cylinder), and tan/cot in the statics are evaluated with |cos|, |sin| ≥ 1e-6
# (the branches that need them are not selected there for fills inside the guard).
_MIN_FILL_FRACTION = 1e-4
_MIN_SURFACE_WIDTH = 0.05
_TINY_TRIG = 1e-6
_SEGMENT_NEWTON_STEPS = 3  # residual < 1e-9 of 2πf from the cube-root start
_FRICTION_NEWTON_STEPS = 8  # worst case over r ∈ [1e-3, 1e4]: residual < 1e-15 (1 + |β|) v_ε


# ----------------------------------------------------------------------------- params


@struct.dataclass
class SloshCell:
    """Learned constants of the cell for the exploration torque, unconstrained (raw): the
    raw twin of :class:`SloshCellPhysical` (:func:`slosh_cell_physical`). Each field a scalar."""

    torque_bias: Array
    gripper_cos: Array
    gripper_sin: Array
    grip_xi: Array
    lateral_offset: Array
    inertia: Array
    damping_scale: Array
    shear_rate: Array
    base_damping: Array
    creep_shear: Array
    noise: Array
    yield_scale: Array


# Defaults ([G] = engineering guess, as in PHYSICS_NOTES), for a UR5e wrist with a WSG50
# gripper (1.2 kg datasheet, ≈ 1.25 kg with fingers) holding a 16 oz bottle 45 mm above
# its mid-length [G]: a gripper centre of mass ≈ 6.5 mm lateral and ≈ 16 mm along the
# bottle from the wrist axis [G] gives a_c = g·1.25·0.0065 ≈ 0.08 N·m and
# a_s ≈ −g·1.25·0.016 ≈ −0.2 N·m; with the bottle and 130–500 ml of liquid the torque then
# starts near +0.1 N·m and settles at −0.3 to −0.5 N·m, as in the paper (PAPER.md).
# Inertia: 1.25 kg at ≈ 55 mm radius of gyration [G]. Shear rate γ̇ = γ̇_0 + c_γ|ξ_c'|/h_m:
# at rest γ̇_0 ≈ 0.5 1/s [G]; a slosh whose centre of mass moves at 1 cm/s shears a 2 cm
# layer at ≈ 2.5 1/s, c_γ ≈ 5 (the mean axial velocity of a tilting layer is a few times
# its centre of mass's) [G]. ζ_0 ≈ 0.003: contact-line and rig damping, a few 1e-3 [G].
# Sensor noise floor 5e-5 N·m: the spectrum of a 1 mN·m rms noise over 10 s at
# 100–500 Hz [G].


@physical_params(raw=SloshCell)
class SloshCellPhysical:
    """The cell constants in physical units (bounds and units in the declarations).

    Attributes:
      torque_bias_nm: sensor offset.
      gripper_cos_nm, gripper_sin_nm: gravity moment of the gripper, a_c cosθ + a_s sinθ.
      grip_xi_m: axial position of the rotation axis on the bottle from the nozzle end.
      lateral_offset_m: lateral offset e of the bottle axis from the rotation axis.
      inertia_kg_m2: gripper + holder + bottle about the wrist axis.
      damping_scale: factor on the viscous damping law.
      shear_rate_1_s: shear rate of the liquid at rest (the floor of the slosh's shear
        rate: creep, thermal and contact-line motion).
      base_damping: damping ratio with no viscosity (rig, contact line).
      creep_shear: shear rate per |ξ_c'|/h_m, the shear of the moving layer for a given
        speed of its centre of mass.
      noise_nm: amplitude floor of the sensor noise in the pause spectrum.
      yield_scale: factor on the yield offset Δ_y: the linear depth profile and a stress
        on the bottom alone are estimates (PHYSICS_NOTES §4); a slumping layer's profile
        and the stress on the side walls hold more.
    """

    torque_bias_nm: Array = learned("torque_bias", -0.3, 0.3, "N·m", default=0.0)
    gripper_cos_nm: Array = learned("gripper_cos", -1.0, 1.0, "N·m", default=0.08)
    gripper_sin_nm: Array = learned("gripper_sin", -1.0, 1.0, "N·m", default=-0.20)
    grip_xi_m: Array = learned("grip_xi", 0.0, 0.3, "m", default=0.14)
    lateral_offset_m: Array = learned("lateral_offset", -0.03, 0.03, "m", default=-0.005)
    inertia_kg_m2: Array = learned("inertia", 1e-4, 0.05, "kg·m²", log=True, default=0.004)
    damping_scale: Array = learned("damping_scale", 0.2, 5.0, "-", log=True, default=1.0)
    shear_rate_1_s: Array = learned("shear_rate", 0.05, 50.0, "1/s", log=True, default=0.5)
    base_damping: Array = learned("base_damping", 1e-4, 0.1, "-", log=True, default=0.003)
    creep_shear: Array = learned("creep_shear", 0.1, 100.0, "-", log=True, default=5.0)
    noise_nm: Array = learned("noise", 1e-7, 1e-2, "N·m", log=True, default=5e-5)
    yield_scale: Array = learned("yield_scale", 0.2, 20.0, "-", log=True, default=1.0)


def slosh_cell_physical(cell: SloshCell) -> SloshCellPhysical:
    """Physical cell constants from raw ones (``physics.params.to_physical``)."""
    return to_physical(cell, SloshCellPhysical)


def init_slosh_cell(**physical: float) -> SloshCell:
    """Raw cell constants at the defaults of :class:`SloshCellPhysical`, with any field
    overridden by keyword in physical units, e.g. ``init_slosh_cell(base_damping=1e-3)``.
    Values outside a range are pulled just inside it.

    Raises:
      TypeError: an unknown field name (the message lists the valid ones).
    """
    return to_raw(SloshCell, SloshCellPhysical, **physical)


# ------------------------------------------------------------------------ NaN-safe maths


def _safe_sqrt(x: Array) -> Array:
    """sqrt(x) for x ≥ 0 with a finite gradient at 0 (double where)."""
    pos = x > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _floor_denominator(x: Array, tiny: float) -> Array:
    """x where |x| ≥ tiny, else tiny (for denominators of branches not selected there)."""
    return jnp.where(x >= tiny, x, tiny)


# ---------------------------------------------------------------------------- geometry


def _fill_fraction(liquid: Liquid, geom: Geometry) -> Array:
    """Volume fraction of the cylindrical body, guarded to [1e-4, 1 − 1e-4] (see top)."""
    cylinder_ml = math.pi * geom.radius_m**2 * geom.length_m * 1e6
    f = jnp.asarray(liquid.fill_ml) / cylinder_ml
    return jnp.clip(f, _MIN_FILL_FRACTION, 1.0 - _MIN_FILL_FRACTION)


def _segment_angle(f: Array) -> Array:
    """Central angle α of the circular segment holding area fraction f of a circle.

    Solves α − sin α = 2πf by Newton from α ≈ (12πf)^(1/3) (its small-α limit; mirrored
    for f > ½), on stopped gradients; one last Newton step carries the exact
    implicit derivative dα/df = 2π/(1 − cos α).
    """
    f0 = jax.lax.stop_gradient(f)
    small = (12.0 * math.pi * f0) ** (1.0 / 3.0)
    large = 2.0 * math.pi - (12.0 * math.pi * (1.0 - f0)) ** (1.0 / 3.0)
    alpha = jnp.where(f0 <= 0.5, small, large)
    for _ in range(_SEGMENT_NEWTON_STEPS):
        alpha = alpha - (alpha - jnp.sin(alpha) - 2.0 * math.pi * f0) / (1.0 - jnp.cos(alpha))
        alpha = jnp.clip(alpha, 1e-6, 2.0 * math.pi - 1e-6)
    alpha = jax.lax.stop_gradient(alpha)
    return alpha - (alpha - jnp.sin(alpha) - 2.0 * math.pi * f) / (1.0 - jnp.cos(alpha))


def liquid_com_static(geom: Geometry, fill_fraction: Array, angle_rad: Array) -> tuple[Array, Array]:
    """Static centre of mass of the liquid in the tilted bottle, (ξ, u), m.

    Exact for a 2-D strip of width W = √3·R and length L holding the area fraction f
    (module docstring). With t = tanθ, h = fL, d = fW:
    surface across both side walls: ξ = h/2 + t²W²/(24h), u' = W/2 − tW²/(12h);
    across both end caps: ξ = L/2 − L²cotθ/(12d), u' = d/2 + L²cot²θ/(24d);
    liquid triangle at the (nozzle, lower wall) corner with legs √(2A t), √(2A/t) and
    an air triangle at the opposite corner likewise; u = u' − W/2. Angles outside
    [0, π/2] are mirrored (nozzle up → liquid at the base end).

    Args:
      geom: bottle geometry (radius_m, length_m).
      fill_fraction: liquid volume / cylinder volume, in (0, 1). Scalar.
      angle_rad: tilt θ, rad (0 nozzle down, π/2 lying). Any shape.
    Returns:
      (xi_m, u_m), each of the shape of ``angle_rad``: axial position from the nozzle
      end and lateral position from the axis (negative: towards the lower wall).
    """
    length, width = geom.length_m, STRIP_WIDTH_PER_RADIUS * geom.radius_m
    area = fill_fraction * width * length
    air = (1.0 - fill_fraction) * width * length
    theta = jnp.asarray(angle_rad)
    cos0, sin0 = jnp.cos(theta), jnp.sin(theta)
    c, s = jnp.abs(cos0), jnp.abs(sin0)
    tan = s / _floor_denominator(c, _TINY_TRIG)
    cot = c / _floor_denominator(s, _TINY_TRIG)
    # Liquid area when the surface passes through the corner (0, W), resp. (L, 0).
    area_w = jnp.where(s * width <= c * length, tan * width**2 / 2.0, width * length - length**2 * cot / 2.0)
    area_l = jnp.where(c * length <= s * width, length**2 * cot / 2.0, width * length - tan * width**2 / 2.0)
    h, d = area / width, area / length
    walls = (h / 2.0 + tan**2 * width**2 / (24.0 * h), width / 2.0 - tan * width**2 / (12.0 * h))
    caps = (length / 2.0 - length**2 * cot / (12.0 * d), d / 2.0 + length**2 * cot**2 / (24.0 * d))
    tri = (_safe_sqrt(2.0 * area * tan) / 3.0, _safe_sqrt(2.0 * area * cot) / 3.0)
    air_xi = length - _safe_sqrt(2.0 * air * tan) / 3.0
    air_u = width - _safe_sqrt(2.0 * air * cot) / 3.0
    total = width * length
    air_tri = ((total * length / 2.0 - air * air_xi) / area, (total * width / 2.0 - air * air_u) / area)
    liquid_corner = area < jnp.minimum(area_w, area_l)
    air_corner = area > jnp.maximum(area_w, area_l)
    side_walls = area_w <= area_l

    def pick(i: int) -> Array:
        return jnp.where(
            liquid_corner, tri[i], jnp.where(air_corner, air_tri[i], jnp.where(side_walls, walls[i], caps[i]))
        )

    xi = jnp.where(cos0 < 0.0, length - pick(0), pick(0))
    u = pick(1) - width / 2.0
    return xi, jnp.where(sin0 < 0.0, -u, u)


# ------------------------------------------------------------------------------ modes


@struct.dataclass
class SloshModes:
    """Constants of the equivalent sloshing mode of one liquid in one bottle (SI units).

    Attributes:
      fill_fraction: liquid volume / cylinder volume (guarded), -.
      liquid_mass_kg: ρ·fill.
      upright_height_m: h_up, liquid height with the bottle upright.
      depth_m: h, liquid depth with the bottle lying down.
      mean_depth_m: h_m, area / free-surface width lying down.
      omega_up_rad_s, omega_hor_rad_s: first-mode angular frequencies upright / lying.
      kinematic_viscosity_m2_s: ν at rest (shear rate γ̇_0), m²/s.
      consistency_m2_s: K/ρ, m²/s·s^(n−1); flow_index: n, -.
      shear_rest_1_s: γ̇_0, 1/s; shear_per_speed_1_m: c_γ/h_m, so γ̇ = γ̇_0 + this·|ξ_c'|.
      base_damping: ζ_0, -.
      zeta_per_sqrt_nu: s_ζ·C·D/(g R³)^¼ (boundary layer, ζ = this·√ν), s^½/m.
      zeta_per_nu_omega: s_ζ·3/(2 g h_m³ k²) (creep, ζ = this·ν·ω), s²/m².
      yield_offset_m: Δ_y, residual CoM offset held by the yield stress.
    """

    fill_fraction: Array
    liquid_mass_kg: Array
    upright_height_m: Array
    depth_m: Array
    mean_depth_m: Array
    omega_up_rad_s: Array
    omega_hor_rad_s: Array
    kinematic_viscosity_m2_s: Array
    consistency_m2_s: Array
    flow_index: Array
    shear_rest_1_s: Array
    shear_per_speed_1_m: Array
    base_damping: Array
    zeta_per_sqrt_nu: Array
    zeta_per_nu_omega: Array
    yield_offset_m: Array

    def viscosity_m2_s(self, speed_m_s: Array | float = 0.0) -> Array:
        """Kinematic viscosity K γ̇^(n−1)/ρ at the shear rate of a slosh whose centre
        of mass moves at ``speed_m_s`` (≥ 0), m²/s: shear-thinning liquids run thinner
        while they move and stiffen as the creep slows."""
        gamma = self.shear_rest_1_s + self.shear_per_speed_1_m * speed_m_s
        return self.consistency_m2_s * jnp.exp((self.flow_index - 1.0) * jnp.log(gamma))

    def zeta(self, omega_rad_s: Array, speed_m_s: Array | float = 0.0) -> Array:
        """Damping ratio at angular frequency ω and centre-of-mass speed, -."""
        nu = self.viscosity_m2_s(speed_m_s)
        return self.base_damping + self.zeta_per_sqrt_nu * _safe_sqrt(nu) + self.zeta_per_nu_omega * nu * omega_rad_s

    @property
    def zeta_hor(self) -> Array:
        """Damping ratio lying down (the pause) at rest, -."""
        return self.zeta(self.omega_hor_rad_s)


def slosh_modes(cell: SloshCell, liquid: Liquid, geom: Geometry) -> SloshModes:
    """Mode constants of ``liquid`` in the bottle ``geom`` (module docstring formulas)."""
    phys = slosh_cell_physical(cell)
    radius, length = geom.radius_m, geom.length_m
    f = _fill_fraction(liquid, geom)
    rho = 1000.0 * jnp.asarray(liquid.density_g_ml)
    mass = 1e-6 * jnp.asarray(liquid.fill_ml) * rho
    h_up = f * length
    omega_up2 = G_M_S2 * XI_1 / radius * jnp.tanh(XI_1 * h_up / radius)
    alpha = _segment_angle(f)
    half_sin = jnp.sin(alpha / 2.0)
    depth = radius * (1.0 - jnp.cos(alpha / 2.0))
    surface_width = 2.0 * radius * jnp.sqrt(half_sin**2 + _MIN_SURFACE_WIDTH**2)
    mean_depth = f * math.pi * radius**2 / surface_width
    k = math.pi / length
    omega_hor2 = G_M_S2 * k * jnp.tanh(k * depth)
    # Power-law part of the apparent viscosity at the slosh's shear rate (> 0, so the
    # power is smooth; SloshModes.viscosity_m2_s); the yield part acts as friction below.
    consistency = jnp.asarray(liquid.consistency_pa_sn) / rho
    n = jnp.asarray(liquid.flow_index)
    nu_rest = consistency * jnp.exp((n - 1.0) * jnp.log(phys.shear_rate_1_s))
    h_r = depth / radius
    depth_factor = 1.0 + 0.318 / jnp.sinh(1.84 * h_r) * (1.0 + (1.0 - h_r) / jnp.cosh(1.84 * h_r))
    boundary = BOUNDARY_LAYER_C * depth_factor / (G_M_S2 * radius**3) ** 0.25
    creep = 3.0 / (2.0 * G_M_S2 * mean_depth**3 * k**2)
    yield_offset = (
        phys.yield_scale * jnp.asarray(liquid.yield_stress_pa) * length**2 / (12.0 * rho * G_M_S2 * mean_depth**2)
    )
    return SloshModes(
        fill_fraction=f,
        liquid_mass_kg=mass,
        upright_height_m=h_up,
        depth_m=depth,
        mean_depth_m=mean_depth,
        omega_up_rad_s=jnp.sqrt(omega_up2),
        omega_hor_rad_s=jnp.sqrt(omega_hor2),
        kinematic_viscosity_m2_s=nu_rest,
        consistency_m2_s=consistency,
        flow_index=n,
        shear_rest_1_s=phys.shear_rate_1_s,
        shear_per_speed_1_m=phys.creep_shear / mean_depth,
        base_damping=phys.base_damping,
        zeta_per_sqrt_nu=phys.damping_scale * boundary,
        zeta_per_nu_omega=phys.damping_scale * creep,
        yield_offset_m=yield_offset,
    )


# ---------------------------------------------------------------------------- rollout


@struct.dataclass
class SloshTrajectory:
    """Liquid centre of mass over the grid, each field shape [N].

    Attributes:
      xi_m: axial CoM ξ_c, m. velocity_m_s: ξ_c', m/s (ξ_c⁺ = ξ_c + dt·v⁺, so
      velocity[k] is the mean over (t_{k−1}, t_k]; 0 at k = 0).
      xi_eq_m, u_eq_m: static equilibrium at θ(t), m.
      omega_rad_s: mode frequency at θ(t).
      zeta: damping ratio of the step from t_k (at the speed then; the last repeated).
    """

    xi_m: Array
    velocity_m_s: Array
    xi_eq_m: Array
    u_eq_m: Array
    omega_rad_s: Array
    zeta: Array


def _angle_derivatives(angle: Array, dt_s: float) -> tuple[Array, Array]:
    """θ' and θ'' by central differences, zero at both ends; each shape [N]."""
    zero = jnp.zeros((1,), angle.dtype)
    d1 = (angle[2:] - angle[:-2]) / (2.0 * dt_s)
    d2 = (angle[2:] - 2.0 * angle[1:-1] + angle[:-2]) / dt_s**2
    return jnp.concatenate([zero, d1, zero]), jnp.concatenate([zero, d2, zero])


def _solve_friction(beta: Array, r: Array) -> Array:
    """w with w + r·tanh(w) = β (r ≥ 0): the velocity in units of v_ε.

    h(w) = w + r tanh w − β is increasing, concave on the side of the root; the start
    sign(β)·max(|β| − r, |β|/(1 + r), 0) lies between 0 and the root, so Newton
    converges monotonically. Iterates on stopped gradients, then one Newton step with
    gradients gives the implicit-function derivative.
    """
    b0, r0 = jax.lax.stop_gradient(beta), jax.lax.stop_gradient(r)
    mag = jnp.abs(b0)
    w = jnp.sign(b0) * jnp.maximum(mag - r0, mag / (1.0 + r0))
    for _ in range(_FRICTION_NEWTON_STEPS):
        th = jnp.tanh(w)
        w = w - (w + r0 * th - b0) / (1.0 + r0 * (1.0 - th**2))
    w = jax.lax.stop_gradient(w)
    th = jnp.tanh(w)
    return w - (w + r * th - beta) / (1.0 + r * (1.0 - th**2))


def _check_angle(angle_rad: Array) -> Array:
    angle = jnp.asarray(angle_rad)
    if not jnp.issubdtype(angle.dtype, jnp.floating):
        angle = angle.astype(jnp.result_type(float))
    if angle.ndim != 1 or angle.shape[0] < 3:
        raise ValueError(
            f"angle_rad must be a 1-D array of at least 3 samples on the uniform "
            f"grid t = k·dt, got shape {angle.shape}; use resample_uniform for "
            f"a measured record, and jax.vmap for a batch"
        )
    return angle


def liquid_com_rollout(
    cell: SloshCell,
    liquid: Liquid,
    geom: Geometry,
    angle_rad: Array,
    dt_s: float,
    initial_offset_m: float | Array = 0.0,
) -> SloshTrajectory:
    """Integrate the sloshing mode driven by the measured angle (module docstring).

    Args:
      cell: raw cell constants.
      liquid: the liquid (scalar fields; vmap for a batch).
      geom: bottle geometry.
      angle_rad: measured tilt on the grid t = k·dt, rad. Shape [N], N ≥ 3.
      dt_s: grid step, s (a Python float).
      initial_offset_m: ξ_c(0) − ξ_eq(θ(0)), m (0: the liquid starts at rest in
        equilibrium); ξ_c'(0) = 0.
    Returns:
      :class:`SloshTrajectory` over the N grid points.
    """
    angle = _check_angle(angle_rad)
    return _rollout(slosh_cell_physical(cell), slosh_modes(cell, liquid, geom), geom, angle, dt_s, initial_offset_m)


def _rollout(
    phys: SloshCellPhysical,
    modes: SloshModes,
    geom: Geometry,
    angle: Array,
    dt_s: float,
    initial_offset_m: float | Array,
) -> SloshTrajectory:
    xi_eq, u_eq = liquid_com_static(geom, modes.fill_fraction, angle)
    dtheta, ddtheta = _angle_derivatives(angle, dt_s)
    cos2 = jnp.cos(angle) ** 2
    omega2 = cos2 * modes.omega_up_rad_s**2 + (1.0 - cos2) * modes.omega_hor_rad_s**2
    omega = jnp.sqrt(omega2)
    friction = omega2 * modes.yield_offset_m
    # Forcing per step that does not depend on the state: centrifugal θ'², Euler −θ''(e+u).
    xi_g = phys.grip_xi_m
    euler = -ddtheta * (phys.lateral_offset_m + u_eq)
    forcing = (omega2, omega, xi_eq, dtheta**2, euler, friction)
    dtype = jnp.result_type(*forcing, xi_g, initial_offset_m)
    xs = tuple(jnp.broadcast_to(a, angle.shape)[:-1].astype(dtype) for a in forcing)
    v_eps = FRICTION_VELOCITY_M_S

    def step(
        carry: tuple[Array, Array], k: tuple[Array, ...]
    ) -> tuple[tuple[Array, Array], tuple[Array, Array, Array]]:
        x, v = carry
        om2, om, x_eq, cf, eu, fy = k
        # The damping follows the shear rate of the step before (explicit in ζ: the
        # exponential factors stay in (0, 1], so the step is stable for any ζ).
        speed = _safe_sqrt(v**2 + v_eps**2) - v_eps
        zeta = modes.zeta(om, speed)
        cdt = 2.0 * zeta * om * dt_s
        # Exponential Euler factors: e^{−c dt} and φ = (1 − e^{−c dt})/c (→ dt as c → 0).
        small = cdt < 1e-6
        phi = dt_s * jnp.where(small, 1.0 - 0.5 * cdt, -jnp.expm1(-cdt) / jnp.where(small, 1.0, cdt))
        force = -om2 * (x - x_eq) + cf * (x - xi_g) + eu
        v_new = v_eps * _solve_friction((jnp.exp(-cdt) * v + phi * force) / v_eps, phi * fy / v_eps)
        x_new = x + dt_s * v_new
        return (x_new, v_new), (x_new, v_new, zeta)

    x0 = (xi_eq[0] + initial_offset_m).astype(dtype)
    v0 = jnp.zeros_like(x0)
    # Rematerialised for the gradient, as the squeeze's scan (physics/nozzle.py): fewer
    # stacked intermediates, a cheaper backward loop on the CPU.
    _, (x_path, v_path, zeta_path) = jax.lax.scan(jax.checkpoint(step), (x0, v0), xs)
    return SloshTrajectory(
        xi_m=jnp.concatenate([x0[None], x_path]),
        velocity_m_s=jnp.concatenate([v0[None], v_path]),
        xi_eq_m=xi_eq,
        u_eq_m=u_eq,
        omega_rad_s=omega,
        zeta=jnp.concatenate([zeta_path, zeta_path[-1:]]),
    )


def torque_nm(
    cell: SloshCell,
    liquid: Liquid,
    geom: Geometry,
    angle_rad: Array,
    dt_s: float,
    initial_offset_m: float | Array = 0.0,
) -> Array:
    """Wrist torque of the exploration, N·m, on the uniform grid t = k·dt.

    Args:
      cell: raw cell constants (:func:`init_slosh_cell`).
      liquid: the liquid (scalar fields; ``jax.vmap`` over a batch of liquids and angles).
      geom: bottle geometry from the dataset attributes.
      angle_rad: *measured* tilt, rad, on the grid (see :func:`resample_uniform`). Shape [N].
      dt_s: grid step, s (a Python float; static under jit).
      initial_offset_m: initial displacement of the liquid from equilibrium, m (tests).
    Returns:
      Torque, N·m. Shape [N].
    """
    angle = _check_angle(angle_rad)
    phys = slosh_cell_physical(cell)
    modes = slosh_modes(cell, liquid, geom)
    traj = _rollout(phys, modes, geom, angle, dt_s, initial_offset_m)
    _, ddtheta = _angle_derivatives(angle, dt_s)
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    e, xi_g = phys.lateral_offset_m, phys.grip_xi_m
    rig = phys.torque_bias_nm + phys.gripper_cos_nm * cos + phys.gripper_sin_nm * sin + phys.inertia_kg_m2 * ddtheta
    bottle = -G_M_S2 * geom.bottle_mass_kg * (e * cos - (geom.length_m / 2.0 - xi_g) * sin)
    fluid = -G_M_S2 * modes.liquid_mass_kg * ((e + traj.u_eq_m) * cos - (traj.xi_m - xi_g) * sin)
    return rig + bottle + fluid


# --------------------------------------------------------------------------- features


def resample_uniform(
    t_s: np.ndarray, values: np.ndarray, dt_s: float, duration_s: float = 11.0
) -> tuple[np.ndarray, np.ndarray]:
    """A measured record on the model's uniform grid t = k·dt, k = 0 … round(duration/dt).

    Linear interpolation (``np.interp``); the grid may reach past the record's last
    sample by at most one record sample period + one grid step (the end value is held).

    Args:
      t_s: record clock, s, strictly increasing, starting within one grid step of 0. [M]
      values: the record (angle, torque …). Shape [M].
      dt_s: grid step, s (> 0).
      duration_s: grid length, s.
    Returns:
      (t_grid [N], values_grid [N]), float64, N = round(duration_s/dt_s) + 1.
    Raises:
      ValueError: mismatched shapes, a clock that does not increase, or a record that
        starts late or ends early.
    """
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(values, dtype=np.float64)
    if t.ndim != 1 or t.size < 2 or y.shape != t.shape:
        raise ValueError(
            f"resample_uniform: t_s and values must be 1-D arrays of the same "
            f"length >= 2, got shapes {t.shape} and {y.shape}"
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ValueError("resample_uniform: t_s or values contain NaN or infinite samples")
    if np.any(np.diff(t) <= 0.0):
        raise ValueError(
            "resample_uniform: t_s must increase strictly; sort the samples and drop duplicated time stamps"
        )
    if not (dt_s > 0.0 and duration_s > 0.0):
        raise ValueError(f"resample_uniform: dt_s and duration_s must be positive, got {dt_s} and {duration_s}")
    n = int(round(duration_s / dt_s))
    grid = np.arange(n + 1) * dt_s
    slack = float(np.median(np.diff(t))) + dt_s + 1e-9
    if t[0] > dt_s + 1e-9:
        raise ValueError(
            f"resample_uniform: the record starts at {t[0]:.4f} s, later than one "
            f"grid step ({dt_s} s) after 0; t_s must be 0 at the start of the rotation"
        )
    if t[-1] < grid[-1] - slack:
        raise ValueError(
            f"resample_uniform: the record ends at {t[-1]:.4f} s, before the grid "
            f"end {grid[-1]:.4f} s; pass a shorter duration_s"
        )
    return grid, np.interp(grid, t, y)


@struct.dataclass
class FeatureOpsJax:
    """:class:`ka.features.FeatureOperators` as JAX arrays, complex DFT split in two.

    Attributes: rotation [11, N]; dft_re, dft_im [K, N]; interp [21, K].
    """

    rotation: Array
    dft_re: Array
    dft_im: Array
    interp: Array


def feature_ops_jax(ops: FeatureOperators, dtype: jnp.dtype | None = None) -> FeatureOpsJax:
    """Convert ``ka.features.feature_matrices(t_grid)`` to a JAX pytree (default float dtype)."""
    dt = jnp.result_type(float) if dtype is None else dtype
    return FeatureOpsJax(
        rotation=jnp.asarray(ops.rotation, dt),
        dft_re=jnp.asarray(ops.spectrum_dft.real, dt),
        dft_im=jnp.asarray(ops.spectrum_dft.imag, dt),
        interp=jnp.asarray(ops.spectrum_interp, dt),
    )


def feature_jax(ops: FeatureOperators | FeatureOpsJax, torque_nm: Array, total_mass_g: float | Array) -> Array:
    """The 33-D feature (``ka.features.liquid_feature``) of a torque on the model grid.

    Args:
      ops: operators of that grid, ``ka.features.feature_matrices(t_grid)`` or
        :func:`feature_ops_jax` of them (convert once outside a training loop).
      torque_nm: torque, N·m. Shape [N].
      total_mass_g: bottle + liquid, g.
    Returns:
      [33]: 11 rotation torques (N·m), 21 spectrum amplitudes (N·m), mass (g). The bin
      magnitude is √(re² + im²) with a zero-safe gradient.
    """
    if isinstance(ops, FeatureOperators):
        ops = feature_ops_jax(ops)
    tau = jnp.asarray(torque_nm)
    if tau.shape != (ops.rotation.shape[1],):
        raise ValueError(
            f"torque_nm has shape {tau.shape} but the operators were built for "
            f"{ops.rotation.shape[1]} samples; build them with "
            f"ka.features.feature_matrices on the same grid"
        )
    re, im = ops.dft_re @ tau, ops.dft_im @ tau
    spectrum = ops.interp @ _safe_sqrt(re**2 + im**2)
    mass = jnp.reshape(jnp.asarray(total_mass_g, spectrum.dtype), (1,))
    return jnp.concatenate([ops.rotation @ tau, spectrum, mass])


def with_sensor_noise(cell: SloshCell, feature: Array) -> Array:
    """A model feature [33] with the cell's sensor-noise floor added in quadrature to its
    21 spectrum amplitudes (N·m): what a noisy sensor would read for that torque."""
    noise = slosh_cell_physical(cell).noise_nm
    start = ROTATION_SAMPLE_T_S.size  # the spectrum follows the rotation samples
    stop = start + SPECTRUM_FREQ_HZ.size
    spectrum = jnp.sqrt(feature[start:stop] ** 2 + noise**2)
    return jnp.concatenate([feature[:start], spectrum, feature[stop:]])


def torque_feature(
    cell: SloshCell,
    liquid: Liquid,
    geom: Geometry,
    angle_grid: Array,
    dt_s: float,
    ops: FeatureOperators | FeatureOpsJax,
    total_mass_g: float | Array,
) -> Array:
    """The model's 33-D feature of an exploration: :func:`feature_jax` of :func:`torque_nm`
    with the sensor's noise floor (:func:`with_sensor_noise`). Shape [33]."""
    return with_sensor_noise(cell, feature_jax(ops, torque_nm(cell, liquid, geom, angle_grid, dt_s), total_mass_g))
