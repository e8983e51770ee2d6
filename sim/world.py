"""World variants: the physics a :class:`sim.cell.SimCell` runs, behind one seam.

A *world* is everything about the simulated cell that a model has to learn: how the
exploration's torque comes about (slosh, arm, sensor), how the squeeze turns finger travel
into outflow (bottle, air, nozzle, sensors), how a stream spreads into a bead and how an
operator reads its width, and the sauces on the shelf. The cell itself (``sim/cell.py``:
seeded bottle loads, batches, the control loop, faults, the scale's bookkeeping) is the
same in every world.

The worlds exist to measure what a model does on physics it was not written beside
(issue 13): the ``reference`` world is the one the grey-box model was developed with;
every other world is structurally different in every process, and its module docstring
says how. Worlds never import ``physics/`` or ``fit/``.

``python -m run.collect --sim --world NAME`` and ``python -m run.draw --sim --world NAME``
select one; :data:`WORLD_NAMES` lists them.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from typing import Protocol, cast

import numpy as np

from ka.config import Bottle, SqueezeProfile
from ka.dataset_records import Exploration
from sim.deposit import BeadLiquid, DepositRig, Stroke, bead_width_mm, lay_stream, stroke_widths_mm
from sim.explore import ExploreRig, LiquidState, simulate_exploration
from sim.liquids import TEST_SAUCES, TRAIN_SAUCES, WATERY_SAUCES, SauceRheology
from sim.squeeze import FlowLiquid, SqueezeOutcome, SqueezeRig, profile_command, simulate_squeeze


class World(Protocol):
    """The physics of one simulated world (all methods pure given their ``rng``).

    Attributes:
      name: the ``--world`` name.
      train_sauces, test_sauces: the shelf; names are unique across both.
      watery: train liquids too thin to hold a shape (no stacking streams).
      release_open_mm: the fingers open this far past the profile's start on release, mm.
      record_after_s: a squeeze record runs this long past its command, s.
    """

    @property
    def name(self) -> str: ...
    @property
    def train_sauces(self) -> tuple[SauceRheology, ...]: ...
    @property
    def test_sauces(self) -> tuple[SauceRheology, ...]: ...
    @property
    def watery(self) -> tuple[str, ...]: ...
    @property
    def release_open_mm(self) -> float: ...
    @property
    def record_after_s(self) -> float: ...

    def explore(self, liquid: LiquidState, bottle: Bottle, rng: np.random.Generator) -> Exploration:
        """The torque record of one exploration (90° in 1 s, 10 s pause)."""
        ...

    def profile_command(self, profile: SqueezeProfile) -> tuple[np.ndarray, np.ndarray]:
        """The fixed profile followed by the release: (t_s [K], gripper_mm [K])."""
        ...

    def squeeze(
        self,
        liquid: FlowLiquid,
        bottle: Bottle,
        command_t_s: np.ndarray,
        command_mm: np.ndarray,
        rng: np.random.Generator,
    ) -> SqueezeOutcome:
        """One squeeze cycle under the commanded finger separation (piecewise linear)."""
        ...

    def true_squeeze(
        self, liquid: FlowLiquid, bottle: Bottle, command_t_s: np.ndarray, command_mm: np.ndarray
    ) -> SqueezeOutcome:
        """The same squeeze with every random input at its mean (no bubbles, no sensor
        noise): the oracle's flow (``sim/oracle.py``)."""
        ...

    def lay_stream(
        self,
        t_s: np.ndarray,
        flow_ml_s: np.ndarray,
        x_mm: np.ndarray,
        y_mm: np.ndarray,
        fall_s: float,
        rng: np.random.Generator,
    ) -> Stroke:
        """Lay the outflow along the nozzle's track (1 mm bins)."""
        ...

    def stroke_widths_mm(self, stroke: Stroke, read_at_s: float, liquid: BeadLiquid) -> np.ndarray:
        """True width along ``stroke`` read at ``read_at_s`` (stroke clock), mm [B]; 0 where
        nothing landed."""
        ...

    def bead_width_mm(self, area_mm2: np.ndarray, age_s: float, liquid: BeadLiquid) -> np.ndarray:
        """Width of a straight, even bead of cross-section ``area_mm2`` read ``age_s`` after
        it landed, mm (no ripple): what the oracle's stacking curve inverts. Must increase
        with the area."""
        ...

    def label_widths_mm(self, widths_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """An operator's reading of the true widths [R] (bias, misjudgement, noise), mm [R]."""
        ...


class _MeanValues:
    """Stands in for ``numpy.random.Generator`` where a world's noise-free run needs every
    draw at its mean (uniform: the middle of the range, normal: 0, Poisson: 0 events)."""

    def uniform(self, low: float = 0.0, high: float = 1.0, size=None):
        mid = 0.5 * (low + high)
        return mid if size is None else np.full(size, mid)

    def standard_normal(self, size=None):
        return 0.0 if size is None else np.zeros(size)

    def normal(self, loc: float = 0.0, scale: float = 1.0, size=None):
        return loc if size is None else np.full(size, loc, float)

    def poisson(self, lam: float = 1.0, size=None):
        return 0 if size is None else np.zeros(size, dtype=int)


def mean_draws() -> np.random.Generator:
    """A generator stand-in whose every draw is its mean (a duck type, hence the cast)."""
    return cast(np.random.Generator, _MeanValues())


@dataclasses.dataclass(frozen=True)
class ReferenceWorld:
    """The world the grey-box model was written beside (``sim/explore.py``,
    ``sim/squeeze.py``, ``sim/deposit.py``, the paper's 25 liquids of ``sim/liquids.py``)."""

    explore_rig: ExploreRig = ExploreRig()
    squeeze_rig: SqueezeRig = SqueezeRig()
    deposit_rig: DepositRig = DepositRig()
    name: str = "reference"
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
        return simulate_exploration(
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
        return simulate_squeeze(liquid, bottle, command_t_s, command_mm, rng, self.squeeze_rig)

    def true_squeeze(self, liquid, bottle, command_t_s, command_mm) -> SqueezeOutcome:
        rig = dataclasses.replace(self.squeeze_rig, bubble_rate_hz=0.0)
        return simulate_squeeze(liquid, bottle, command_t_s, command_mm, mean_draws(), rig)

    def lay_stream(self, t_s, flow_ml_s, x_mm, y_mm, fall_s, rng) -> Stroke:
        return lay_stream(t_s, flow_ml_s, x_mm, y_mm, fall_s, rng, self.deposit_rig)

    def stroke_widths_mm(self, stroke: Stroke, read_at_s: float, liquid: BeadLiquid) -> np.ndarray:
        return stroke_widths_mm(stroke, read_at_s, liquid, self.deposit_rig)

    def bead_width_mm(self, area_mm2: np.ndarray, age_s: float, liquid: BeadLiquid) -> np.ndarray:
        return bead_width_mm(area_mm2, age_s, liquid, self.deposit_rig)

    def label_widths_mm(self, widths_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        rig = self.deposit_rig
        bias = rig.label_bias_mm * rng.standard_normal() + rig.label_relative * rng.standard_normal() * widths_mm
        noisy = widths_mm + bias + rig.label_noise_mm * rng.standard_normal(widths_mm.size)
        return np.where(widths_mm > 0, np.maximum(noisy, 0.0), 0.0)


REFERENCE = ReferenceWorld()

# name -> "module:attribute" of the world object (imported on demand: a world's module may
# be heavy, and a run uses one).
_REGISTRY: dict[str, str] = {
    "reference": "sim.world:REFERENCE",
    "springback": "sim.world_springback:WORLD",
    "meniscus": "sim.world_meniscus:WORLD",
}
WORLD_NAMES: tuple[str, ...] = tuple(_REGISTRY)


def world_by_name(name: str) -> World:
    """The world called ``name``; ``KeyError`` with the known names otherwise."""
    try:
        module_name, attr = _REGISTRY[name].split(":")
    except KeyError:
        raise KeyError(f"unknown world {name!r}; known worlds: {', '.join(WORLD_NAMES)}") from None
    return cast(World, getattr(importlib.import_module(module_name), attr))


def sauce_in(world: World, name: str) -> SauceRheology:
    """The shelf row of ``name`` in ``world``; ``KeyError`` listing the world's sauces."""
    for s in (*world.train_sauces, *world.test_sauces):
        if s.name == name:
            return s
    known = ", ".join(s.name for s in (*world.train_sauces, *world.test_sauces))
    raise KeyError(f"unknown sauce {name!r} in world {world.name}; known sauces: {known}")


def world_suffix(name: str) -> str:
    """What a dataset's ``source`` adds for the world ``name`` (``" world NAME"``; nothing for
    the reference world, so that its sources read as before worlds existed)."""
    return "" if name == "reference" else f" world {name}"


def world_of_source(source: str) -> str:
    """The world a dataset's ``source`` names (``world_suffix``), ``reference`` if none."""
    match = re.search(r" world ([a-z_]+)", source)
    return "reference" if match is None else match.group(1)
