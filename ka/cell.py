"""The ``Cell`` protocol: what the collection and drawing procedures need from a cell.

The real cell (UR5e + WSG50 + wrist F/T, in ``run/``) and the simulated cell
(``sim/``) both implement it, so the identical procedures run on both. Nothing here
talks to hardware.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from ka.config import Bottle, SqueezeProfile
from ka.dataset_records import Exploration, Squeeze


class CellFault(RuntimeError):
    """A fault that ends a run: whoever catches it stops the arm, opens the fingers, saves
    the record and reports ``str(fault)`` as the one-line reason. Raised by the hardware
    adapters (``run/``) and by the simulated cell's fault injection alike."""


class ProtectiveStop(CellFault):
    """The arm's controller is in a protective or emergency stop (or not in normal mode)."""


class ConnectionLost(CellFault):
    """A device (arm, gripper, F/T sensor) stopped answering or closed its connection."""


class SensorFault(CellFault):
    """A sensor gave no data, NaN, a saturated reading, or a signal outside the plausible
    range (e.g. a bottle slipping in the fingers during exploration)."""


class GripperFault(CellFault):
    """The gripper replied with an error or did not reach its target."""


@dataclasses.dataclass(frozen=True)
class Motion:
    """A nozzle path on one clock, in the plate frame.

    Attributes:
      t_s: time, s, from the start of the squeeze cycle, strictly increasing. Shape [P].
      x_mm, y_mm: nozzle position in the plate frame, mm. Shape [P].
      z_mm: nozzle height above the plate, mm. Shape [P].
      gripper_mm: commanded finger separation at each sample, mm, shape [P] — the
        release included (``ka.plan/1`` strokes carry it); None runs the cell's fixed
        squeeze profile followed by a release.
    """

    t_s: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray
    gripper_mm: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, dtype=float)
        shapes = {np.shape(a) for a in (self.t_s, self.x_mm, self.y_mm, self.z_mm)}
        if t.ndim != 1 or len(shapes) != 1 or t.size < 2:
            raise ValueError("Motion: t_s, x_mm, y_mm, z_mm must be 1-D arrays of one length >= 2")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError("Motion: t_s must increase strictly")
        if self.gripper_mm is not None and np.shape(self.gripper_mm) != t.shape:
            raise ValueError("Motion: gripper_mm must have one value per sample of t_s")

    @classmethod
    def hold(cls, x_mm: float, y_mm: float, z_mm: float, duration_s: float) -> Motion:
        """A stationary nozzle (a squeeze over the scale) for ``duration_s`` seconds."""
        t = np.array([0.0, duration_s])
        return cls(t, np.full(2, x_mm), np.full(2, y_mm), np.full(2, z_mm))

    def position_at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nozzle position at times ``t_s`` (linear between samples, held outside), mm."""
        return (
            np.interp(t_s, self.t_s, self.x_mm),
            np.interp(t_s, self.t_s, self.y_mm),
            np.interp(t_s, self.t_s, self.z_mm),
        )


@dataclasses.dataclass(frozen=True)
class Weighing:
    """The bottle weighed at rest with the wrist F/T.

    Attributes:
      mass_g: bottle and liquid, g (NaN when the reading failed).
      sem_g: its standard error, g: the samples' spread over the root of their number, with
        the sensor's drift between two weighings added by the cell where it knows it.
      samples: how many readings were averaged.
      saturated: a reading hit the sensor's range (the mean is then not a mass).
    """

    mass_g: float
    sem_g: float
    samples: int
    saturated: bool = False

    @property
    def usable(self) -> bool:
        return bool(np.isfinite(self.mass_g) and np.isfinite(self.sem_g) and self.sem_g >= 0 and not self.saturated)


class Cell(Protocol):
    """A dispensing cell: an arm holding a squeeze bottle with a two-finger gripper, a
    wrist torque sensor, a scale under the dispensing spot and a plate.

    Attributes:
      bottle: the bottle the cell holds.
      squeeze_profile: the fixed finger motion of every squeeze cycle.
    """

    bottle: Bottle
    squeeze_profile: SqueezeProfile

    def load_bottle(self, liquid: str, fill_ml: float | None) -> None:
        """Put a bottle of ``liquid`` filled with ``fill_ml`` ml into the gripper (an operator
        step on the real cell); ``fill_ml=None`` puts back the bottle of ``liquid`` used
        before (multi-sauce drawings swap bottles; a resumed run puts them back)."""

    def weigh_bottle_g(self) -> float:
        """Total mass of bottle and liquid, g, measured before a trial."""

    def explore(self) -> Exploration:
        """Rotate the bottle 90° in 1 s, hold 10 s, record angle and wrist torque; return
        to the dispensing pose afterwards."""

    def squeeze(self, motion: Motion, *, dispense: bool = True) -> Squeeze:
        """Run one squeeze cycle while the nozzle follows ``motion``: the fingers follow
        ``motion.gripper_mm`` (or the fixed profile, then a release); with
        ``dispense=False`` they stay open (a dry run). Returns the gripper, wrist-force and
        scale records on the squeeze clock (0 at the motion's start)."""

    def travel(self, x_mm: np.ndarray, y_mm: np.ndarray, z_mm: np.ndarray) -> None:
        """Move the nozzle through these plate-frame points (mm, shape [P] each) without
        dispensing, fingers released: the travel move between two squeeze cycles."""

    def read_scale_g(self) -> float:
        """The scale reading now, g."""

    def read_gripper_mm(self) -> float:
        """The finger separation now, mm."""

    def measure_widths_mm(self, motion: Motion) -> np.ndarray:
        """Stroke width along the line last drawn along ``motion``, mm, one value per mm
        of path (an operator's or a camera's labels on the real cell)."""

    def clear_plate(self) -> None:
        """Start on a clean plate (and a tared scale)."""

    def home(self) -> None:
        """Move to the dispensing pose above the scale, fingers open."""

    def stop(self) -> None:
        """Stop the arm and open the fingers; safe to call at any time."""
