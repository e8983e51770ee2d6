"""Cell factories for ``tests/run/test_cell_driver.py``, named on the command line as
``--cell-driver tests.run.cell_drivers:NAME`` — as a third party's module would be."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from examples.echo_cell import EchoCell, make_cell
from ka.cellconfig import CellConfig
from run.cells import CellOptions

MADE: list[EchoCell] = []  # every cell the ``echo`` factory built, for the test to inspect
NOT_CALLABLE = 42


def echo(config: CellConfig, options: CellOptions) -> EchoCell:
    """The example's factory, keeping the cell it builds."""
    cell = make_cell(config, options)
    MADE.append(cell)
    return cell


def not_a_cell(config: CellConfig, options: CellOptions) -> object:
    """A factory that returns something without the protocol's methods."""
    return object()


@contextlib.contextmanager
def connected(config: CellConfig, options: CellOptions) -> Iterator[EchoCell]:
    """A factory for a cell that connects on entry and closes on exit."""
    cell = echo(config, options)
    cell.calls["connect"] += 1
    try:
        yield cell
    finally:
        cell.calls["close"] += 1


@contextlib.contextmanager
def connected_to_nothing(config: CellConfig, options: CellOptions) -> Iterator[object]:
    """A context manager that yields no cell."""
    yield object()


class LabEchoCell(EchoCell):
    """The example cell with the lab measurements a collection records per liquid."""

    def density_g_ml(self, liquid: str) -> float:
        return self.inner.density_g_ml(liquid)  # type: ignore[attr-defined]

    def viscometer_cp(self, liquid: str) -> float:
        return self.inner.viscometer_cp(liquid)  # type: ignore[attr-defined]


def lab_echo(config: CellConfig, options: CellOptions) -> LabEchoCell:
    """A collecting cell: the simulated one, wrapped, with its lab measurements."""
    cell = LabEchoCell(make_cell(config, options).inner)
    MADE.append(cell)
    return cell
