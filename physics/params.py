"""Parameter pytrees of the grey-box model and the one place where unconstrained raw
values map to physical units.

Three kinds of parameters:
- :class:`Liquid` — what the model believes about the sauce in one bottle (physical
  units). The encoder predicts it from the 33-D feature (as :class:`LiquidRaw`);
  system identification fits it per liquid.
- :class:`Cell` — learned constants of the cell shared by every trial (squeezed length of
  the bottle, wall compliance, nozzle length, rig moments …), stored raw in
  :class:`CellRaw`.
- :class:`Geometry` — known constants from the dataset's ``bottle`` and
  ``squeeze_profile`` attributes; never learned, never hard-coded.

Raw values are unconstrained floats; :func:`liquid_from_raw` and :func:`cell_from_raw`
apply bounded transforms (exp with bounds, scaled sigmoid) so that every physical value
stays in a plausible range whatever the optimiser does (STYLE.md).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ka.config import Bottle, SqueezeProfile

Array = jax.Array


def bounded(raw: Array, lo: float, hi: float) -> Array:
    """Map an unconstrained value into (lo, hi) with a sigmoid."""
    return lo + (hi - lo) * jax.nn.sigmoid(raw)


def unbounded(value: float | np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Inverse of :func:`bounded` (numpy, for initialisation)."""
    u = np.clip((np.asarray(value, dtype=float) - lo) / (hi - lo), 1e-6, 1 - 1e-6)
    return np.log(u / (1.0 - u))


def log_bounded(raw: Array, lo: float, hi: float) -> Array:
    """Map an unconstrained value into (lo, hi) log-uniformly."""
    return jnp.exp(bounded(raw, math.log(lo), math.log(hi)))


def log_unbounded(value: float | np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Inverse of :func:`log_bounded`."""
    return unbounded(np.log(np.asarray(value, dtype=float)), math.log(lo), math.log(hi))


# Ranges (physical): wide enough for food liquids (PHYSICS_NOTES §1): water to pastes.
YIELD_STRESS_PA = (1e-3, 300.0)
CONSISTENCY_PA_SN = (2e-4, 500.0)
FLOW_INDEX = (0.15, 1.05)
DENSITY_G_ML = (0.85, 1.5)
WETTING_HEIGHT_MM = (0.3, 6.0)


@struct.dataclass
class Liquid:
    """The sauce in one bottle, physical units (each field a scalar or a batch).

    Attributes:
      yield_stress_pa: Herschel–Bulkley yield stress, Pa.
      consistency_pa_sn: Herschel–Bulkley consistency K, Pa·s^n.
      flow_index: Herschel–Bulkley flow index n, -.
      density_g_ml: g/ml.
      fill_ml: liquid in the bottle, ml.
      wetting_height_mm: height of a wide capillary puddle, 2 l_c sin(theta/2), mm.
    """

    yield_stress_pa: Array
    consistency_pa_sn: Array
    flow_index: Array
    density_g_ml: Array
    fill_ml: Array
    wetting_height_mm: Array

    def apparent_viscosity_pa_s(self, shear_rate_1_s: float | Array) -> Array:
        """Herschel–Bulkley apparent viscosity tau_y/g + K g^(n-1), Pa·s."""
        g = jnp.asarray(shear_rate_1_s)
        return self.yield_stress_pa / g + self.consistency_pa_sn * g ** (self.flow_index - 1.0)


@struct.dataclass
class LiquidRaw:
    """Unconstrained counterpart of :class:`Liquid`; ``fill`` is a fraction of capacity."""

    yield_stress: Array
    consistency: Array
    flow_index: Array
    density: Array
    fill: Array
    wetting_height: Array


def liquid_from_raw(raw: LiquidRaw, capacity_ml: float) -> Liquid:
    """Physical liquid parameters from raw ones."""
    return Liquid(
        yield_stress_pa=log_bounded(raw.yield_stress, *YIELD_STRESS_PA),
        consistency_pa_sn=log_bounded(raw.consistency, *CONSISTENCY_PA_SN),
        flow_index=bounded(raw.flow_index, *FLOW_INDEX),
        density_g_ml=bounded(raw.density, *DENSITY_G_ML),
        fill_ml=capacity_ml * bounded(raw.fill, 0.02, 0.98),
        wetting_height_mm=log_bounded(raw.wetting_height, *WETTING_HEIGHT_MM),
    )


def liquid_to_raw(liquid: Liquid, capacity_ml: float) -> LiquidRaw:
    """Raw parameters of a physical liquid (numpy; for initialisation and tests)."""
    return LiquidRaw(
        yield_stress=jnp.asarray(log_unbounded(liquid.yield_stress_pa, *YIELD_STRESS_PA)),
        consistency=jnp.asarray(log_unbounded(liquid.consistency_pa_sn, *CONSISTENCY_PA_SN)),
        flow_index=jnp.asarray(unbounded(liquid.flow_index, *FLOW_INDEX)),
        density=jnp.asarray(unbounded(liquid.density_g_ml, *DENSITY_G_ML)),
        fill=jnp.asarray(unbounded(np.asarray(liquid.fill_ml) / capacity_ml, 0.02, 0.98)),
        wetting_height=jnp.asarray(log_unbounded(liquid.wetting_height_mm, *WETTING_HEIGHT_MM)),
    )


@struct.dataclass
class Geometry:
    """Known constants of the cell, from a dataset's attributes (SI units).

    Attributes:
      radius_m: inner radius of the bottle body.
      length_m: inner height of the body.
      capacity_m3: brim-full volume.
      nozzle_radius_m: orifice radius.
      bottle_mass_kg: empty bottle.
      profile_t_s, profile_mm: the squeeze profile knots (piecewise linear). Shape [K].
    """

    radius_m: float = struct.field(pytree_node=False)
    length_m: float = struct.field(pytree_node=False)
    capacity_m3: float = struct.field(pytree_node=False)
    nozzle_radius_m: float = struct.field(pytree_node=False)
    bottle_mass_kg: float = struct.field(pytree_node=False)
    profile_t_s: tuple[float, ...] = struct.field(pytree_node=False)
    profile_mm: tuple[float, ...] = struct.field(pytree_node=False)

    @property
    def capacity_ml(self) -> float:
        return self.capacity_m3 * 1e6

    @property
    def duration_s(self) -> float:
        return float(self.profile_t_s[-1])


def geometry_of(bottle: Bottle, profile: SqueezeProfile) -> Geometry:
    """The model's view of a dataset's ``bottle`` and ``squeeze_profile`` attributes."""
    return Geometry(
        radius_m=bottle.inner_diameter_mm / 2000.0,
        length_m=bottle.height_mm / 1000.0,
        capacity_m3=bottle.capacity_ml * 1e-6,
        nozzle_radius_m=bottle.nozzle_diameter_mm / 2000.0,
        bottle_mass_kg=bottle.mass_empty_g / 1000.0,
        profile_t_s=tuple(float(v) for v in profile.t_s),
        profile_mm=tuple(float(v) for v in profile.gripper_mm),
    )
