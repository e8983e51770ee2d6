"""A template cell driver: ``python -m run.draw --cell-driver examples/echo_cell.py:make_cell``.

``make_cell`` is a cell factory (``docs/cell.md``, "Your own cell"): given the cell config
and the command line's cell options it returns an object implementing ``ka.cell.Cell``.
This one wraps the built-in simulated cell and logs every call, with what it is for; for
your own arm or simulator, replace each method's body with your code and keep its contract
(units in the names, plate-frame mm, times from the motion's start, a ``ka.cell.CellFault``
for anything that must end the run).

Only public interfaces are used: ``ka.cell`` (the protocol and its records), ``ka.config``
and ``ka.cellconfig`` (the config) and ``run.cells`` (the factory signature and the
built-in factories).
"""

from __future__ import annotations

import collections
import logging

import numpy as np

from ka.cell import Cell, Motion
from ka.cellconfig import CellConfig
from ka.config import Bottle, SqueezeProfile
from ka.dataset_records import Exploration, Squeeze
from run.cells import CellOptions, sim_cell

log = logging.getLogger(__name__)


class EchoCell:
    """A ``Cell`` that hands every call to ``inner`` and logs it; ``calls`` counts them by
    method name."""

    def __init__(self, inner: Cell) -> None:
        self.inner = inner
        self.calls: collections.Counter[str] = collections.Counter()
        # The bottle the cell holds and its fixed squeeze: a model is tied to both.
        self.bottle: Bottle = inner.bottle
        self.squeeze_profile: SqueezeProfile = inner.squeeze_profile

    def _called(self, name: str, detail: str = "") -> None:
        self.calls[name] += 1
        log.info("%s %s", name, detail)

    def load_bottle(self, liquid: str, fill_ml: float | None) -> None:
        # Real arm: ask the operator to put the bottle in the fingers (None: the one used before).
        self._called("load_bottle", f"{liquid} {fill_ml} ml")
        self.inner.load_bottle(liquid, fill_ml)

    def weigh_bottle_g(self) -> float:
        # Bottle + liquid, g: a scale, or the wrist F/T at rest.
        self._called("weigh_bottle_g")
        return self.inner.weigh_bottle_g()

    def explore(self) -> Exploration:
        # Rotate 90° in 1 s, hold 10 s, record angle (rad) and wrist torque (N·m); then back.
        self._called("explore")
        return self.inner.explore()

    def squeeze(self, motion: Motion, *, dispense: bool = True) -> Squeeze:
        # Stream the nozzle path (plate frame, mm) and the finger targets on one clock.
        self._called("squeeze", f"{motion.t_s[-1]:.2f} s, dispense={dispense}")
        return self.inner.squeeze(motion, dispense=dispense)

    def travel(self, x_mm: np.ndarray, y_mm: np.ndarray, z_mm: np.ndarray) -> None:
        # Fingers released, move through these plate-frame points.
        self._called("travel", f"{np.size(x_mm)} points")
        self.inner.travel(x_mm, y_mm, z_mm)

    def read_scale_g(self) -> float:
        self._called("read_scale_g")
        return self.inner.read_scale_g()

    def read_gripper_mm(self) -> float:
        self._called("read_gripper_mm")
        return self.inner.read_gripper_mm()

    def measure_widths_mm(self, motion: Motion) -> np.ndarray:
        # One width per mm of the last line: a camera, or an operator's labels.
        self._called("measure_widths_mm")
        return self.inner.measure_widths_mm(motion)

    def clear_plate(self) -> None:
        # A clean plate and a tared scale.
        self._called("clear_plate")
        self.inner.clear_plate()

    def home(self) -> None:
        # The dispensing pose above the scale, fingers open.
        self._called("home")
        self.inner.home()

    def stop(self) -> None:
        # Stop the arm and open the fingers: safe at any time, more than once.
        self._called("stop")
        self.inner.stop()


def make_cell(config: CellConfig, options: CellOptions) -> EchoCell:
    """The factory: the simulated cell of ``config`` (seed, pacing and injected fault from
    ``options``), wrapped. A factory for a real arm would connect here — or return a context
    manager that connects on entry and closes on exit, yielding the cell."""
    return EchoCell(sim_cell(config, options))
