"""Parameter pytrees of the grey-box model and the one place where unconstrained raw
values map to physical units.

Three kinds of parameters:
- :class:`Liquid` — what the model believes about the sauce in one bottle (physical
  units). The encoder predicts it from the 33-D feature (as :class:`LiquidRaw`);
  system identification fits it per liquid.
- the cells' learned constants shared by every trial (``physics.nozzle``,
  ``physics.slosh``, ``physics.bead``: squeezed length of the bottle, wall compliance,
  rig moments …).
- :class:`Geometry` — known constants from the dataset's ``bottle`` and
  ``squeeze_profile`` attributes; never learned, never hard-coded.

One convention for every learned parameter (STYLE.md): a *physical* dataclass
(``@physical_params(raw=...)``) declares each field once, with :func:`learned`: its
bounds, its unit, its default and the name of its unconstrained twin in the *raw*
dataclass (the pytree the optimiser moves and ``params.msgpack`` stores). One generic
pair maps between the two: :func:`to_physical` (bounded transforms — a scaled sigmoid,
or its exponential for quantities that span decades — so every physical value stays in
its range whatever the optimiser does) and :func:`to_raw` (the numpy inverse, for
initialisation and tests).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.typing import ArrayLike

from ka.config import Bottle, SqueezeProfile

Array = jax.Array
_P = TypeVar("_P")
_R = TypeVar("_R")
_SPEC = "learned"  # the key of a learned field's Bounds in its dataclass metadata


def bounded(raw: ArrayLike, lo: float, hi: float) -> Array:
    """Map an unconstrained value into (lo, hi) with a sigmoid."""
    return lo + (hi - lo) * jax.nn.sigmoid(raw)


def unbounded(value: ArrayLike, lo: float, hi: float) -> np.ndarray:
    """Inverse of :func:`bounded` (numpy, for initialisation); values outside (lo, hi)
    are pulled just inside it."""
    u = np.clip((np.asarray(value, dtype=float) - lo) / (hi - lo), 1e-6, 1 - 1e-6)
    return np.log(u / (1.0 - u))


def log_bounded(raw: ArrayLike, lo: float, hi: float) -> Array:
    """Map an unconstrained value into (lo, hi) log-uniformly."""
    return jnp.exp(bounded(raw, math.log(lo), math.log(hi)))


def log_unbounded(value: ArrayLike, lo: float, hi: float) -> np.ndarray:
    """Inverse of :func:`log_bounded`."""
    return unbounded(np.log(np.asarray(value, dtype=float)), math.log(lo), math.log(hi))


@dataclasses.dataclass(frozen=True)
class Bounds:
    """The range of one learned parameter and how its raw twin maps into it.

    Attributes:
      raw: the name of the raw twin's field (a ``params.msgpack`` key: never rename).
      lo, hi: the open range, in ``unit``.
      unit: the physical unit ("-" for a dimensionless number).
      log: log-uniform (:func:`log_bounded`, for positive quantities spanning decades),
        else linear (:func:`bounded`).
    """

    raw: str
    lo: float
    hi: float
    unit: str
    log: bool = False

    def to_physical(self, raw: ArrayLike) -> Array:
        """Physical value of a raw one, in ``unit``."""
        return log_bounded(raw, self.lo, self.hi) if self.log else bounded(raw, self.lo, self.hi)

    def to_raw(self, value: ArrayLike) -> np.ndarray:
        """Raw value of a physical one (numpy float64)."""
        return log_unbounded(value, self.lo, self.hi) if self.log else unbounded(value, self.lo, self.hi)


def learned(raw: str, lo: float, hi: float, unit: str, *, log: bool = False, default: Any = dataclasses.MISSING) -> Any:
    """A learned field of a physical-parameter dataclass: its :class:`Bounds` and its
    default physical value (none: the field must be given)."""
    return struct.field(default=default, metadata={_SPEC: Bounds(raw, lo, hi, unit, log)})


@typing.dataclass_transform(frozen_default=True, field_specifiers=(struct.field, learned))
def physical_params(raw: type) -> Callable[[type[_P]], type[_P]]:
    """Decorator of a physical-parameter dataclass (a ``flax.struct`` pytree) whose
    learned fields (:func:`learned`) are the fields of the raw dataclass ``raw``, in its
    order.

    Raises:
      TypeError: at import, when the two disagree.
    """

    def make(cls: type[_P]) -> type[_P]:
        out = struct.dataclass(cls)
        twins = tuple(b.raw for b in bounds_of(out).values())
        fields = tuple(f.name for f in dataclasses.fields(raw))
        if twins != fields:
            raise TypeError(f"{cls.__name__}'s learned fields map to {twins}, but {raw.__name__} has {fields}")
        return out

    return make


def bounds_of(physical_cls: type) -> dict[str, Bounds]:
    """The :class:`Bounds` of each learned field of a physical-parameter dataclass, by
    field name, in declaration order."""
    return {f.name: f.metadata[_SPEC] for f in dataclasses.fields(physical_cls) if _SPEC in f.metadata}


def to_physical(raw: Any, physical_cls: type[_P], **known: ArrayLike) -> _P:
    """``physical_cls`` of its raw twin ``raw``: every learned field through its
    :class:`Bounds`; the fields that are not learned (``Liquid.fill_ml``) from ``known``."""
    values: dict[str, Any] = dict(known)
    for name, b in bounds_of(physical_cls).items():
        values[name] = b.to_physical(getattr(raw, b.raw))
    return physical_cls(**values)


def raw_values(physical_cls: type, values: Mapping[str, ArrayLike]) -> dict[str, np.ndarray]:
    """Raw values (numpy float64, by raw field name) of the learned fields of
    ``physical_cls`` given in physical units, each defaulting to the field's default.

    Raises:
      TypeError: a name that is not a learned field of ``physical_cls``, or a field
        without a default that is not given (the message lists the valid names).
    """
    spec = bounds_of(physical_cls)
    unknown = sorted(set(values) - set(spec))
    if unknown:
        raise TypeError(f"{physical_cls.__name__}: unknown field(s) {unknown}; valid fields are {sorted(spec)}")
    defaults = {f.name: f.default for f in dataclasses.fields(physical_cls)}
    out = {}
    for name, b in spec.items():
        value = values.get(name, defaults[name])
        if value is dataclasses.MISSING:
            raise TypeError(f"{physical_cls.__name__}: {name} has no default; give it in {b.unit}")
        out[b.raw] = b.to_raw(value)
    return out


def to_raw(raw_cls: type[_R], physical_cls: type, **physical: ArrayLike) -> _R:
    """The raw twin ``raw_cls`` of physical values (keyword, units of ``physical_cls``;
    defaults for the rest). Values outside a range are pulled just inside it."""
    return raw_cls(**{k: jnp.asarray(v) for k, v in raw_values(physical_cls, physical).items()})


def physical_dict(physical: Any) -> dict[str, Any]:
    """The learned fields of a physical-parameter dataclass instance, by name (what
    :func:`to_raw` takes back)."""
    return {name: getattr(physical, name) for name in bounds_of(type(physical))}


@struct.dataclass
class LiquidRaw:
    """Unconstrained counterpart of :class:`Liquid`'s learned fields: the encoder's five
    outputs, in this order (``physics.greybox.N_LIQUID_RAW``). The fill is not learned
    (``physics.greybox.raw_to_liquid``: the liquid mass over the density)."""

    yield_stress: Array
    consistency: Array
    flow_index: Array
    density: Array
    wetting_height: Array


@physical_params(raw=LiquidRaw)
class Liquid:
    """The sauce in one bottle, physical units (each field a scalar or a batch); the
    learned ranges are wide enough for food liquids, water to pastes (PHYSICS_NOTES §1).

    Attributes:
      yield_stress_pa: Herschel–Bulkley yield stress, Pa.
      consistency_pa_sn: Herschel–Bulkley consistency K, Pa·s^n.
      flow_index: Herschel–Bulkley flow index n, -.
      density_g_ml: g/ml.
      fill_ml: liquid in the bottle, ml (not learned).
      wetting_height_mm: height of a wide capillary puddle, 2 l_c sin(theta/2), mm.
    """

    yield_stress_pa: Array = learned("yield_stress", 1e-3, 300.0, "Pa", log=True)
    consistency_pa_sn: Array = learned("consistency", 2e-4, 500.0, "Pa·s^n", log=True)
    flow_index: Array = learned("flow_index", 0.15, 1.05, "-")
    density_g_ml: Array = learned("density", 0.85, 1.5, "g/ml")
    fill_ml: Array = struct.field()
    wetting_height_mm: Array = learned("wetting_height", 0.3, 6.0, "mm", log=True)

    def apparent_viscosity_pa_s(self, shear_rate_1_s: float | Array) -> Array:
        """Herschel–Bulkley apparent viscosity tau_y/g + K g^(n-1), Pa·s."""
        g = jnp.asarray(shear_rate_1_s)
        return self.yield_stress_pa / g + self.consistency_pa_sn * g ** (self.flow_index - 1.0)


def liquid_from_raw(raw: LiquidRaw, fill_ml: ArrayLike) -> Liquid:
    """Physical liquid parameters from raw ones, with the given fill (ml)."""
    return to_physical(raw, Liquid, fill_ml=fill_ml)


def liquid_to_raw(liquid: Liquid) -> LiquidRaw:
    """Raw parameters of a physical liquid (its fill is not learned; numpy inverse, for
    initialisation and tests)."""
    return to_raw(LiquidRaw, Liquid, **physical_dict(liquid))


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
