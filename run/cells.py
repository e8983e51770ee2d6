"""Cell drivers: how ``run.draw`` and ``run.collect`` build the cell they drive.

A cell driver is any importable callable, named on the command line as
``--cell-driver MODULE:FACTORY`` (``MODULE`` a dotted module name or a ``.py`` file)::

    def factory(config: ka.cellconfig.CellConfig, options: run.cells.CellOptions) -> Cell

It returns an object implementing the :class:`ka.cell.Cell` protocol, or — for a cell that
must connect and close (a real arm) — a context manager whose ``with`` yields one. The
built-in ``--sim`` and ``--robot HOST`` are the two factories :func:`sim_cell` and
:func:`robot_cell` of this module; ``docs/cell.md`` ("Your own cell") tells how to write one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import importlib.util
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from ka.cell import Cell
from ka.cellconfig import CellConfig
from sim.loop import Faults

SIM_DRIVER = "run.cells:sim_cell"  # what --sim means
ROBOT_DRIVER = "run.cells:robot_cell"  # what --robot HOST means
CELL_METHODS = tuple(n for n, v in vars(Cell).items() if callable(v) and not n.startswith("_"))
CELL_ATTRIBUTES = tuple(Cell.__annotations__)  # bottle, squeeze_profile


class CellDriverError(ValueError):
    """A ``--cell-driver`` that cannot build a cell (bad input, exit status 2)."""


@dataclasses.dataclass(frozen=True)
class CellOptions:
    """What the command line says about the cell beyond its config; a factory uses what
    applies to its cell and ignores the rest.

    Attributes:
      seed: the simulated cell's seed (≥ 0): its sauce batches and sensor noise.
      realtime: pace the control loop in real time (the simulated cell steps it as fast as
        the CPU allows otherwise).
      fault: a fault to inject (``--inject-fault``, the simulated cell), or None; the
        factory gets its own copy.
      world: the simulated cell's physics (``--world``, a name of ``sim.world.WORLD_NAMES``).
    """

    seed: int = 0
    realtime: bool = False
    fault: Faults | None = None
    world: str = "reference"


CellFactory = Callable[[CellConfig, CellOptions], Any]


def resolve_factory(spec: str) -> CellFactory:
    """The callable that ``spec`` (``MODULE:FACTORY``) names, imported. Raises
    :class:`CellDriverError` with one line naming the problem and the fix."""
    module_name, colon, attr = spec.rpartition(":")
    if not colon or not module_name or not attr:
        raise CellDriverError(f"--cell-driver {spec!r}: write MODULE:FACTORY, e.g. {SIM_DRIVER}")
    try:
        module = _import(module_name)
    except Exception as exc:  # any error of the user's module is theirs to fix: say which
        raise CellDriverError(
            f"--cell-driver {spec}: cannot import {module_name} ({type(exc).__name__}: {exc}); "
            f"give an importable module or a .py file"
        ) from None
    factory = getattr(module, attr, None)
    if factory is None:
        raise CellDriverError(f"--cell-driver {spec}: {module_name} has no {attr}; name its cell factory")
    if not callable(factory):
        raise CellDriverError(f"--cell-driver {spec}: {module_name}.{attr} is not callable; name a factory function")
    return factory


def _import(module_name: str) -> Any:
    """A dotted module, or a ``.py`` file by its path (loaded under its file name)."""
    if not module_name.endswith(".py"):
        return importlib.import_module(module_name)
    path = Path(module_name)
    if not path.is_file():
        raise FileNotFoundError(f"no file {path}")
    name = f"_cell_driver_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None  # a .py file always has a loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up by name
    spec.loader.exec_module(module)
    return module


def missing_members(obj: object) -> list[str]:
    """The :class:`ka.cell.Cell` members ``obj`` lacks (methods must be callable)."""
    missing = [n for n in CELL_ATTRIBUTES if not hasattr(obj, n)]
    return missing + [n for n in CELL_METHODS if not callable(getattr(obj, n, None))]


def require_cell(obj: object, spec: str) -> Cell:
    """``obj`` if it implements the protocol; else :class:`CellDriverError` naming what lacks."""
    missing = missing_members(obj)
    if missing:
        raise CellDriverError(
            f"--cell-driver {spec} returned a {type(obj).__name__} without the Cell protocol's "
            f"{', '.join(missing)}; return an object implementing ka.cell.Cell (docs/cell.md)"
        )
    return obj  # type: ignore[return-value]


def build_cell(spec: str, config: CellConfig, options: CellOptions) -> contextlib.AbstractContextManager[Cell]:
    """Call the factory that ``spec`` names and give its cell as a context manager: a cell
    is checked at once (before anything is written or moves) and used as it is; a context
    manager that is not itself a cell is entered (it connects) and what it yields checked
    before anything moves. Raises :class:`CellDriverError`."""
    made = resolve_factory(spec)(config, options)
    if not missing_members(made) or not (hasattr(made, "__enter__") and hasattr(made, "__exit__")):
        return contextlib.nullcontext(require_cell(made, spec))
    return _checked_on_entry(made, spec)


@contextlib.contextmanager
def _checked_on_entry(manager: contextlib.AbstractContextManager[Any], spec: str) -> Iterator[Cell]:
    with manager as cell:
        yield require_cell(cell, spec)


# -- the built-in factories ---------------------------------------------------------------------


def sim_cell(config: CellConfig, options: CellOptions) -> Cell:
    """``--sim``: the simulated cell (``sim.cell.SimCell``) in the world ``options.world``,
    with this config's bottle, squeeze profile, loop frequency and F/T saturation."""
    from sim.cell import SimCell
    from sim.loop import PeriodicLoop
    from sim.world import world_by_name

    return SimCell(
        seed=options.seed,
        world=world_by_name(options.world),
        bottle=config.bottle,
        squeeze_profile=config.squeeze_profile,
        loop=PeriodicLoop(config.robot.frequency_hz, realtime=options.realtime),
        faults=dataclasses.replace(options.fault) if options.fault is not None else None,
        ft_saturation_nm=config.ft.saturation_nm,
    )


def robot_cell(config: CellConfig, options: CellOptions) -> contextlib.AbstractContextManager[Cell]:
    """``--robot HOST``: the real cell over the UR5e, WSG50 and F/T adapters, connected
    when entered (the operator's steps asked on the console)."""
    from run.robot_cell import ConsoleOperator, connect_robot_cell

    return connect_robot_cell(config, operator=ConsoleOperator())
