"""``--cell-driver MODULE:FACTORY`` (``run.cells``): any factory's cell drives ``run.draw``;
a bad one is refused before anything moves or is written. And ``--plan-only`` without
``--cell`` plans for the recording's own bottle and squeeze profile."""

from __future__ import annotations

import copy
import dataclasses
import json

import pytest

from examples.echo_cell import EchoCell
from ka.cellconfig import SIM_CELL
from ka.dataset import Dataset, save_dataset
from ka.dataset_records import Liquid
from ka.plan import read_plan
from run.cells import CellDriverError, CellOptions, build_cell, missing_members, resolve_factory
from run.collect import TrialTask, collect_trial
from run.draw import DEFAULT_MODEL, cli
from run.record import EXIT_BAD_INPUT, EXIT_OK
from sim.cell import SimCell
from tests.run import cell_drivers

LINE = ["--line-mm", "60", "--width-mm", "10", "--sauces", "ketchup", "--yes"]
HELPERS = "tests.run.cell_drivers"


@pytest.fixture(scope="module")
def model():
    from fit.model import load_model

    return load_model(DEFAULT_MODEL)


@pytest.fixture
def shipped_model(model, monkeypatch):
    """``run.draw`` loading the module's model (compiled once) for the default --model."""
    from fit import model as fit_model

    monkeypatch.setattr(fit_model, "load_model", lambda path, method=None: model)
    return model


@pytest.mark.parametrize(
    "driver, message",
    [
        ("run.cells.sim_cell", "write MODULE:FACTORY, e.g. run.cells:sim_cell"),
        ("no_such_module_here:make", "cannot import no_such_module_here (ModuleNotFoundError"),
        ("missing/cell.py:make", "cannot import missing/cell.py (FileNotFoundError: no file missing/cell.py)"),
        (f"{HELPERS}:nothing", f"{HELPERS} has no nothing; name its cell factory"),
        (f"{HELPERS}:NOT_CALLABLE", f"{HELPERS}.NOT_CALLABLE is not callable"),
    ],
)
def test_a_bad_driver_is_refused_at_once(driver, message, tmp_path, capsys):
    runs = tmp_path / "runs"
    rc = cli(["--cell-driver", driver, *LINE, "--runs-dir", str(runs)])
    err = capsys.readouterr().err
    assert rc == EXIT_BAD_INPUT and err.count("\n") == 1 and message in err, err
    assert not runs.exists()


def test_a_factory_that_returns_no_cell_is_refused_before_the_record(shipped_model, tmp_path, capsys):
    runs = tmp_path / "runs"
    rc = cli(["--cell-driver", f"{HELPERS}:not_a_cell", *LINE, "--runs-dir", str(runs)])
    err = capsys.readouterr().err
    assert rc == EXIT_BAD_INPUT and err.count("\n") == 1, err
    assert "returned a object without the Cell protocol's bottle, squeeze_profile, load_bottle" in err
    assert not runs.exists()


def test_the_driver_excludes_the_built_in_cells(capsys):
    with pytest.raises(SystemExit) as exc:
        cli(["--sim", "--cell-driver", f"{HELPERS}:echo", *LINE])
    assert exc.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_a_third_party_cell_draws_a_line(shipped_model, tmp_path):
    cell_drivers.MADE.clear()
    runs = tmp_path / "runs"
    rc = cli(["--cell-driver", f"{HELPERS}:echo", *LINE, "--seed", "3", "--runs-dir", str(runs)])
    assert rc == EXIT_OK
    (run,) = runs.iterdir()
    outcome = json.loads((run / "outcome.json").read_text())
    assert outcome["status"] == "completed", outcome
    (cell,) = cell_drivers.MADE
    assert isinstance(cell.inner, SimCell) and cell.inner.seed == 3  # the options reached the factory
    calls = cell.calls
    assert calls["load_bottle"] == 1 and calls["weigh_bottle_g"] == 1 and calls["explore"] == 1
    assert calls["squeeze"] == len(outcome["cycles_done"]) >= 1 and calls["home"] >= 2
    assert not (run / "plate.png").exists()  # a wrapper is not a SimCell: the runner renders nothing


def test_the_example_loads_from_its_file():
    factory = resolve_factory("examples/echo_cell.py:make_cell")
    cell = factory(SIM_CELL, CellOptions(seed=2))
    assert missing_members(cell) == [] and cell.bottle == SIM_CELL.bottle


def test_a_context_manager_factory_connects_and_closes():
    cell_drivers.MADE.clear()
    with build_cell(f"{HELPERS}:connected", SIM_CELL, CellOptions()) as cell:
        assert isinstance(cell, EchoCell) and cell.calls["connect"] == 1 and cell.calls["close"] == 0
    assert cell.calls["close"] == 1
    with pytest.raises(CellDriverError, match="returned a object without the Cell protocol's bottle"):
        with build_cell(f"{HELPERS}:connected_to_nothing", SIM_CELL, CellOptions()):
            pass


def test_the_built_in_sim_factory_builds_the_configured_cell():
    from sim.loop import Faults

    fault = Faults.parse("arm-lost@1:2")
    with build_cell("run.cells:sim_cell", SIM_CELL, CellOptions(seed=4, realtime=True, fault=fault)) as cell:
        assert isinstance(cell, SimCell) and cell.seed == 4 and cell.loop.realtime
        assert cell.faults == fault and cell.faults is not fault  # its own copy


# -- --plan-only on another cell's recording -----------------------------------------------------

OTHER_BOTTLE = dataclasses.replace(SIM_CELL.bottle, mass_empty_g=SIM_CELL.bottle.mass_empty_g + 12.0)


@pytest.fixture
def other_cell(model, monkeypatch, tmp_path):
    """A recording on a cell with another bottle, and a model tied to that bottle."""
    sim = SimCell(seed=5, bottle=OTHER_BOTTLE)
    trial = collect_trial(sim, TrialTask("t00001", "ketchup", "train", 350.0))
    liquid = Liquid("ketchup", "train", sim.density_g_ml("ketchup"), float("nan"))
    path = tmp_path / "other.h5"
    save_dataset(Dataset(OTHER_BOTTLE, SIM_CELL.squeeze_profile, "other", {"ketchup": liquid}, {trial.id: trial}), path)
    tied = copy.copy(model)
    tied.bottle = OTHER_BOTTLE
    from fit import model as fit_model

    monkeypatch.setattr(fit_model, "load_model", lambda path, method=None: tied)
    return path


def test_plan_only_plans_for_the_recordings_cell(other_cell, tmp_path, capsys):
    out = tmp_path / "plan.json"
    argv = ["--plan-only", "--explore-from", f"{other_cell}:t00001", "--line-mm", "60", "--width-mm", "10"]
    assert cli([*argv, "--out", str(out)]) == EXIT_OK, capsys.readouterr().err
    assert read_plan(out).strokes[0].sauce == "ketchup"
    # Naming a cell checks the model against it, as before: the default cell's bottle differs.
    rc = cli([*argv, "--cell", "sim", "--out", str(tmp_path / "again.json")])
    err = capsys.readouterr().err
    assert rc == EXIT_BAD_INPUT and "differs from the model's" in err and "fit a model on data from this cell" in err
    assert not (tmp_path / "again.json").exists()


# -- run.collect --------------------------------------------------------------------------------


def _collect(tmp_path, driver, *more):
    from run.collect import main, parse_args

    out = tmp_path / "data.h5"
    argv = ["--cell-driver", driver, "--out", str(out), "--quick", "--jobs", "1", "--figure", "none", *more]
    return out, main(parse_args(argv))


@pytest.mark.parametrize(
    "driver, message",
    [
        (f"{HELPERS}:echo", f"--cell-driver {HELPERS}:echo: its cell has no density_g_ml, viscometer_cp"),
        (f"{HELPERS}:not_a_cell", "returned a object without the Cell protocol's bottle"),
        ("no_such_module_here:make", "cannot import no_such_module_here"),
    ],
)
def test_collect_refuses_a_driver_that_cannot_collect(driver, message, tmp_path, capsys):
    out, rc = _collect(tmp_path, driver)
    err = capsys.readouterr().err
    assert rc == EXIT_BAD_INPUT and err.count("\n") == 1 and message in err, err
    assert list(tmp_path.iterdir()) == []


def test_collect_on_a_third_party_cell(tmp_path):
    from ka.dataset import load_dataset

    cell_drivers.MADE.clear()
    out, rc = _collect(tmp_path, f"{HELPERS}:lab_echo", "--liquids", "maple_syrup", "--seed", "2")
    assert rc == EXIT_OK
    ds = load_dataset(out)
    assert ds.source == f"cell {HELPERS}:lab_echo seed 2 (quick)" and len(ds.trials) == 2
    assert ds.liquids["maple_syrup"].stacking is not None
    # One cell checked at the start, then a fresh one per task: 2 trials and the stacking streams.
    assert len(cell_drivers.MADE) == 1 + 3
    assert sum(c.calls["explore"] for c in cell_drivers.MADE) == 2
