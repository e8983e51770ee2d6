"""The stacking block of the grey-box model: how much sauce a bead needs to be w wide.

A line laid at volume per length lambda has the cross-section area A = lambda
(1 ml/cm = 100 mm²). Several mechanisms stop a bead of area A from spreading; each
alone would let it reach a width w_i(A), and the bead is as wide as the most limiting
one allows, w = min_i w_i(A). Written the other way round, the area a bead needs to
be w wide is the largest of the areas each mechanism needs, A(w) = max_i A_i(w):

- yield-stress arrest: A = C l_y^(2 - s) (w/2)^s, l_y = tau_y / (rho g). The lubrication
  limit of a wide bead (Liu & Mei 1989, JFM 207:505; Balmforth et al. 2006, JFM 565) is the
  arrested profile h = sqrt(2 l_y (L - |x|)): s = 3/2, C = 4 sqrt(2) / 3, the defaults.
  A bead that stops at a flat top of height ~ l_y instead (a plug arrested over its whole
  width, as pastes no wider than a few heights do) is s = 1. Which of the two a plate's
  pastes follow is not known beforehand, so s (in [1, 2]) and C are learned cell
  constants: every yield-stress sauce shares them, and a world whose beads are
  Liu & Mei's gives its values back;
- capillary equilibrium (de Gennes, Brochard-Wyart & Quéré, "Capillarity and Wetting
  Phenomena", §1.2; PHYSICS_NOTES §3): a partially wetting bead wider than the capillary
  length l_c = sqrt(sigma / (rho g)) stops at the puddle height h_c = 2 l_c sin(theta/2),
  A = h_c w; a narrower one is a circular cap of contact angle theta,
  A = w² (theta - sin theta cos theta) / (4 sin² theta); the bead takes the wider of the
  two shapes, i.e. the smaller area (a smooth min). theta follows from h_c and l_c; the
  surface tension is not identifiable from the curves, so l_c uses a typical food-liquid
  value, :data:`SURFACE_TENSION_N_M`, with the liquid's own density;
- viscous gravity spreading until the width is read, read_time_s after laying (Huppert
  1982, JFM 121:43, planar current x = 1.411 (rho g (A/2)^3 t / (3 mu))^(1/5); the
  power-law generalisation of PHYSICS_NOTES §3):
  w/2 = c (rho g / K)^(1/(2n+3)) (A/2)^((n+2)/(2n+3)) t^(n/(2n+3)), inverted for A.

The max is a smooth one (a p-norm, evaluated as a logsumexp of log areas so that areas
of 1e-12 m² raised to p = 8 do not underflow). A bead is never narrower than the round
thread it was extruded as, w >= sqrt(4A/pi) (PHYSICS_NOTES §3: the arrest law holds for
H << w only), i.e. A(w) <= pi w²/4; this cap is a smooth min with the same p. Every
log A_i is linear in log w with a positive slope (s, 1, (2n+3)/(n+2), 2), and a smooth
max or min of such terms has as log-log slope a weighted mean of theirs, so A(w) is
strictly increasing with d log A / d log w in [1, 2]: the law is invertible, and
:func:`width_mm_for` inverts it by bisection.

Everything here is pure jax (jit, vmap, grad); SI internally, mm / mm² / ml/cm at the
interface. The learned constants of the block live in :class:`BeadCell` as
unconstrained raw scalars, the twin of :class:`BeadCellPhysical` (the convention of
``physics.params``).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from flax import struct

from physics.params import Liquid, learned, physical_params, to_physical, to_raw

Array = jax.Array

G_M_S2 = 9.81
ML_CM_TO_MM2 = 100.0  # 1 ml/cm = 1000 mm³ / 10 mm
_LOG_MM2_PER_M2 = math.log(1e6)

# Defaults.
# Huppert (1982) planar current: x_N = 1.411 (rho g (A/2)^3 t / (3 mu))^(1/5), so
# c = 1.411 / 3^(1/5) in the (rho g / mu)^(1/5) (A/2)^(3/5) t^(1/5) form used here.
DEFAULT_SPREAD_PREFACTOR = 1.411 / 3.0**0.2
# Liu & Mei's arrested profile: A = (4 sqrt(2) / 3) l_y^(1/2) (w/2)^(3/2).
LIU_MEI_YIELD_EXPONENT = 1.5
LIU_MEI_YIELD_PREFACTOR = 4.0 * math.sqrt(2.0) / 3.0
# An engineering guess: an operator reads a line tens of seconds after laying it.
DEFAULT_READ_TIME_S = 30.0
# An engineering guess: p = 4 makes two equal regimes need 2^(1/4) = 1.19x the area of
# either; the crossover is then about a factor 2 wide in area (a factor 2 apart, the
# smaller regime adds (1 + 2^-4)^(1/4) - 1 = 1.5 %).
DEFAULT_SMOOTHNESS = 4.0
# Surface tension behind the capillary length of the cap regime: a typical food liquid
# (emulsion sauces 30–50 mN/m, syrups and water-based sauces 60–72 mN/m; PHYSICS_NOTES §1,
# a guess [G] in between). l_c goes as its square root, so a factor 1.5 off moves l_c 22 %.
SURFACE_TENSION_N_M = 0.05
# Largest contact angle the cap regime uses (sin(theta/2) is clipped): beyond 90° the
# contact line is no longer the widest point of the cap.
_MAX_CAP_ANGLE_RAD = 0.5 * math.pi
# ... and the smallest (sin(theta/2) >= 0.05, theta >= 5.7°): theta - sin theta cos theta
# ~ 2 theta³ / 3 cancels in float32 below that.
_MIN_SIN_HALF_ANGLE = 0.05
# Halvings of the log-width bracket in width_mm_for: ln(400) / 2^60 ~ 5e-18, below float64
# resolution.
_BISECTION_STEPS = 60
# log of the area (m²) a mechanism that does not act needs: e^-1e4 is 0 to any float, yet
# finite, so that p * log A and its derivatives stay finite where -inf would give NaN.
_LOG_NO_AREA = -1e4


@struct.dataclass
class BeadCell:
    """Learned constants of the stacking block, unconstrained raw scalars: the raw twin
    of :class:`BeadCellPhysical` (:func:`bead_cell_physical`); make one with
    :func:`init_bead_cell`."""

    read_time: Array
    spread_prefactor: Array
    smoothness: Array
    yield_exponent: Array
    yield_prefactor: Array


@physical_params(raw=BeadCell)
class BeadCellPhysical:
    """Physical values of a :class:`BeadCell`.

    Attributes:
      read_time_s: time from laying a line to reading its width.
      spread_prefactor: c of the gravity-current law.
      smoothness: exponent p of the smooth max / min between regimes.
      yield_exponent: s of the yield-stress arrest A = C l_y^(2 - s) (w/2)^s, -.
      yield_prefactor: its C, -.
    """

    read_time_s: Array = learned("read_time", 1.0, 600.0, "s", log=True, default=DEFAULT_READ_TIME_S)
    spread_prefactor: Array = learned("spread_prefactor", 0.5, 2.5, "-", default=DEFAULT_SPREAD_PREFACTOR)
    smoothness: Array = learned("smoothness", 2.0, 8.0, "-", default=DEFAULT_SMOOTHNESS)
    yield_exponent: Array = learned("yield_exponent", 1.0, 2.0, "-", default=LIU_MEI_YIELD_EXPONENT)
    yield_prefactor: Array = learned("yield_prefactor", 0.3, 12.0, "-", log=True, default=LIU_MEI_YIELD_PREFACTOR)


def bead_cell_physical(cell: BeadCell) -> BeadCellPhysical:
    """Physical values of the raw ``cell`` (``physics.params.to_physical``)."""
    return to_physical(cell, BeadCellPhysical)


def init_bead_cell(**physical: float) -> BeadCell:
    """A raw :class:`BeadCell` at the defaults of :class:`BeadCellPhysical`, with any field
    overridden by keyword in physical units, e.g. ``init_bead_cell(read_time_s=60.0)``.

    Raises:
      TypeError: an unknown field name (the message lists the valid ones).
    """
    return to_raw(BeadCell, BeadCellPhysical, **physical)


def _positive(x: Array) -> tuple[Array, Array]:
    """(x > 0, x where positive else 1): the inner half of the "double where".

    A mechanism whose parameter is 0 (no yield stress, no viscosity, full wetting) needs
    no area; the log of its area is evaluated at a safe stand-in and then replaced by
    :data:`_LOG_NO_AREA`, so its 1/x never meets the zero cotangent of the unused branch
    (0 * inf = NaN). At exactly 0 the derivative is therefore 0 by convention (the
    one-sided limit ~ x^((2 - s) p - 1) for tau_y, x^(p/(n+2) - 1) for K, is 0 for the default p
    but not for every p); the raw ranges of physics.params keep tau_y >= 1e-3 Pa and
    K >= 2e-4 Pa·s^n, where the law is smooth.
    """
    positive = x > 0.0
    return positive, jnp.where(positive, x, 1.0)


def _log_area_m2(cell: BeadCell, liquid: Liquid, log_width_m: Array) -> Array:
    """log of the area (m²) a bead of width exp(log_width_m) m needs; broadcast shape."""
    const = bead_cell_physical(cell)
    p = const.smoothness
    rho_g = liquid.density_g_ml * 1000.0 * G_M_S2  # N/m³
    n = liquid.flow_index
    log_half_w = log_width_m - math.log(2.0)

    # Yield-stress arrest: A_y = C l_y^(2 - s) (w/2)^s, l_y = tau_y / (rho g).
    has_yield, tau_y = _positive(liquid.yield_stress_pa)
    s = const.yield_exponent
    log_a_yield = jnp.where(
        has_yield,
        jnp.log(const.yield_prefactor) + (2.0 - s) * (jnp.log(tau_y) - jnp.log(rho_g)) + s * log_half_w,
        _LOG_NO_AREA,
    )
    # Capillary equilibrium: the smaller of the puddle, A = h_c w, and the circular cap,
    # A = k(theta) w², with sin(theta/2) = h_c / (2 l_c).
    has_puddle, h_c_mm = _positive(liquid.wetting_height_mm)
    l_c_m = jnp.sqrt(SURFACE_TENSION_N_M / rho_g)
    sin_half = jnp.clip(h_c_mm * 1e-3 / (2.0 * l_c_m), _MIN_SIN_HALF_ANGLE, math.sin(0.5 * _MAX_CAP_ANGLE_RAD))
    theta = 2.0 * jnp.arcsin(sin_half)
    log_k_cap = jnp.log(theta - jnp.sin(theta) * jnp.cos(theta)) - jnp.log(4.0 * jnp.sin(theta) ** 2)
    log_puddle = jnp.log(h_c_mm * 1e-3) + log_width_m
    log_cap = log_k_cap + 2.0 * log_width_m
    log_a_capillary = jnp.where(
        has_puddle,
        -jax.nn.logsumexp(-p * jnp.stack(jnp.broadcast_arrays(log_puddle, log_cap)), axis=0) / p,
        _LOG_NO_AREA,
    )
    # Viscous gravity spreading for read_time_s, Huppert's law solved for A:
    # A_v = 2 ((w/2) / c)^((2n+3)/(n+2)) (K / (rho g))^(1/(n+2)) t^(-n/(n+2)).
    has_viscosity, k = _positive(liquid.consistency_pa_sn)
    log_a_viscous = jnp.where(
        has_viscosity,
        math.log(2.0)
        + (
            (2.0 * n + 3.0) * (log_half_w - jnp.log(const.spread_prefactor))
            + jnp.log(k)
            - jnp.log(rho_g)
            - n * jnp.log(const.read_time_s)
        )
        / (n + 2.0),
        _LOG_NO_AREA,
    )
    # Round extruded thread: A <= pi w² / 4.
    log_a_round = math.log(math.pi / 4.0) + 2.0 * log_width_m

    regimes = jnp.stack(jnp.broadcast_arrays(log_a_yield, log_a_capillary, log_a_viscous))
    log_a_spread = jax.nn.logsumexp(p * regimes, axis=0) / p  # smooth max (p-norm)
    capped = jnp.stack(jnp.broadcast_arrays(log_a_spread, log_a_round))
    return -jax.nn.logsumexp(-p * capped, axis=0) / p  # smooth min (p-norm)


@jax.jit
def area_for_width_mm2(cell: BeadCell, liquid: Liquid, width_mm: Array) -> Array:
    """Cross-section area a bead needs to be ``width_mm`` wide when read, mm².

    Args:
      cell: learned constants of the block (raw).
      liquid: the sauce; each field a scalar or a batch.
      width_mm: width, mm (> 0).
    Returns:
      area, mm²; shape: the broadcast of ``width_mm`` with the liquid's fields (for a
      curve per liquid give the fields shape [B, 1] and the widths [W], or vmap).
    """
    log_width_m = jnp.log(jnp.asarray(width_mm) * 1e-3)
    return jnp.exp(_log_area_m2(cell, liquid, log_width_m) + _LOG_MM2_PER_M2)


@jax.jit
def volume_per_length_ml_cm(cell: BeadCell, liquid: Liquid, width_mm: Array) -> Array:
    """Volume per length a line needs to be ``width_mm`` wide, ml/cm (the stacking
    curve at the given widths); shapes as :func:`area_for_width_mm2`."""
    return area_for_width_mm2(cell, liquid, width_mm) / ML_CM_TO_MM2


def width_mm_for(
    cell: BeadCell, liquid: Liquid, volume_per_length_ml_cm: Array, lo_mm: float = 0.5, hi_mm: float = 200.0
) -> Array:
    """Width of a line laid at ``volume_per_length_ml_cm``, mm: the inverse of
    :func:`volume_per_length_ml_cm`.

    Bisection on log width (60 halvings of [lo_mm, hi_mm]: far below float resolution),
    jit-able and vectorised. The result saturates at ``lo_mm`` / ``hi_mm`` when the
    volume lies outside what those widths need (a volume <= 0 gives ``lo_mm``); callers
    that must know compare with
    ``volume_per_length_ml_cm(cell, liquid, lo_mm or hi_mm)``. Differentiable: the
    derivative comes from the implicit function theorem (zero where saturated).

    Args:
      cell: learned constants (raw).
      liquid: the sauce; fields scalars or batches.
      volume_per_length_ml_cm: ml/cm (> 0); broadcast with the liquid's fields.
      lo_mm, hi_mm: the bracket, mm (Python floats, 0 < lo_mm < hi_mm).
    Returns:
      width, mm; the broadcast shape.
    """
    if not 0.0 < lo_mm < hi_mm:
        raise ValueError(f"bracket [{lo_mm}, {hi_mm}] mm is empty; pass 0 < lo_mm < hi_mm")
    return _width_mm_for_jit(cell, liquid, jnp.asarray(volume_per_length_ml_cm), float(lo_mm), float(hi_mm))


def _residual(cell: BeadCell, liquid: Liquid, log_target_m2: Array, log_width_m: Array) -> Array:
    return _log_area_m2(cell, liquid, log_width_m) - log_target_m2


@functools.partial(jax.custom_jvp, nondiff_argnums=(3, 4))
def _width_mm_for(cell: BeadCell, liquid: Liquid, vpl_ml_cm: Array, lo_mm: float, hi_mm: float) -> Array:
    return jnp.exp(_solve_log_width_m(cell, liquid, vpl_ml_cm, lo_mm, hi_mm)) * 1e3


def _log_target_m2(vpl_ml_cm: Array) -> Array:
    return jnp.log(vpl_ml_cm * ML_CM_TO_MM2) - _LOG_MM2_PER_M2


def _solve_log_width_m(cell: BeadCell, liquid: Liquid, vpl_ml_cm: Array, lo_mm: float, hi_mm: float) -> Array:
    """log of the width (m) where the needed area equals the laid one, by bisection."""
    log_target = _log_target_m2(vpl_ml_cm)
    r_lo = _residual(cell, liquid, log_target, jnp.asarray(math.log(lo_mm * 1e-3)))
    lo = jnp.full_like(r_lo, math.log(lo_mm * 1e-3))
    hi = jnp.full_like(r_lo, math.log(hi_mm * 1e-3))

    def halve(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        too_narrow = _residual(cell, liquid, log_target, mid) < 0.0  # needs less than is laid
        return jnp.where(too_narrow, mid, lo), jnp.where(too_narrow, hi, mid)

    lo, hi = jax.lax.fori_loop(0, _BISECTION_STEPS, halve, (lo, hi))
    return 0.5 * (lo + hi)


# Compiled once per shape and bracket, so eager callers (the planner) do not re-trace the
# loop on every call; under an outer jit it is inlined.
_width_mm_for_jit = jax.jit(_width_mm_for, static_argnums=(3, 4))


@_width_mm_for.defjvp
def _width_mm_for_jvp(lo_mm: float, hi_mm: float, primals: tuple, tangents: tuple) -> tuple[Array, Array]:
    cell, liquid, vpl = primals
    log_w = _solve_log_width_m(cell, liquid, vpl, lo_mm, hi_mm)
    width = jnp.exp(log_w) * 1e3
    log_target = _log_target_m2(vpl)
    # Implicit function theorem on r(log w; theta) = log A(w; theta) - log A_target = 0:
    # d log w = -(dr/dtheta) / (dr/d log w); dr/d log w is the local exponent, in [1, 2].
    _, dr_dtheta = jax.jvp(lambda c, l, v: _residual(c, l, _log_target_m2(v), log_w), primals, tangents)
    _, slope = jax.jvp(lambda u: _residual(cell, liquid, log_target, u), (log_w,), (jnp.ones_like(log_w),))
    # Saturated at a bracket end, the width does not move with the parameters.
    inside = (_residual(cell, liquid, log_target, jnp.asarray(math.log(lo_mm * 1e-3))) < 0.0) & (
        _residual(cell, liquid, log_target, jnp.asarray(math.log(hi_mm * 1e-3))) > 0.0
    )
    return width, jnp.where(inside, -width * dr_dtheta / slope, 0.0)
