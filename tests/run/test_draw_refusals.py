"""``python -m run.draw`` refuses bad input before anything is loaded, moves or is written.

Every case: a one-line error naming the problem and its fix, the documented exit status,
and no run record or partial file. These refusals come from the option check
(``run.draw.parse_args``), so they need neither the model nor the simulated cell.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ka.cellconfig import SIM_CELL
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.planner import SauceCurves, plan_line
from run.draw import DEFAULT_MODEL, cli, parse_args
from run.record import EXIT_ABORTED, EXIT_BAD_INPUT, RunRecord

LINE = ["--line-mm", "100", "--width-mm", "10"]


def _refused(argv, capsys, runs, *message):
    """Run ``argv`` (with ``--runs-dir runs``); assert exit 2, one line naming ``message`` and
    nothing written. Returns the error line."""
    rc = cli([*argv, "--runs-dir", str(runs)])
    err = capsys.readouterr().err
    assert rc == EXIT_BAD_INPUT, err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    for part in message:
        assert part in err, err
    assert not runs.exists()
    return err


@pytest.mark.parametrize(
    "argv, message",
    [
        # §3.2: an unknown sauce, listing the known ones.
        (["--sauces", "unicorn_tears"], ("unknown sauce(s) unicorn_tears", "known sauces: water, soy_sauce")),
        # §3.3: the fill within the bottle (560 ml).
        (["--fill-ml", "0"], ("--fill-ml 0: give a fill between 0 and the bottle's capacity, 560 ml",)),
        (["--fill-ml", "-10"], ("--fill-ml -10:", "560 ml")),
        (["--fill-ml", "1e6"], ("--fill-ml 1e+06:", "560 ml")),
        (["--fill-ml", "nan"], ("--fill-ml nan:", "560 ml")),
        # §3.4
        (["--seed", "-1"], ("--seed -1: give a non-negative integer",)),
        # §3.5: NaN and inf pass float(); they must not pass the check.
        (["--width-mm", "nan"], ("--width-mm nan: give a positive width in mm",)),
        (["--width-mm", "inf"], ("--width-mm inf: give a positive width in mm",)),
        (["--scale", "nan"], ("--scale nan: give a positive scale",)),
        (["--scale", "0"], ("--scale 0.0: give a positive scale",)),
        (["--offset-mm", "nan,0"], ("--offset-mm 'nan,0': write X,Y in mm",)),
        (["--offset-mm", "1,2,3"], ("--offset-mm '1,2,3': write X,Y in mm",)),
        # §3.10: a bad fault, named before a record exists.
        (["--inject-fault", "meteor"], ("unknown fault kind 'meteor'", "choose one of protective-stop, arm-lost")),
        (["--inject-fault", "meteor@1:2"], ("unknown fault kind 'meteor'", "choose one of protective-stop")),
        (["--inject-fault", "protective-stop@x:y"], ("write KIND or KIND@CYCLE:SECONDS",)),
        # §3.11: no sauce at all.
        (["--sauces", ","], ("--sauces ',' names no sauce; give one or more names",)),
        (["--sauces", "#ff0000="], ("write COLOUR=SAUCE pairs",)),
        # §3.18: a fault time beyond its motion never fires: refused at once.
        (["--inject-fault", "protective-stop@1:1e9"], ("squeeze cycle 1 lasts 17 s; give a time from 0 to 17 s",)),
        (["--inject-fault", "ft-nan@0:12"], ("the exploration lasts 11 s",)),
        (["--inject-fault", "slip@-1:2"], ("the cycle must be 0 or more",)),
        # A world that does not exist, and a sauce that is not on a world's shelf.
        (["--world", "mars"], ("--world 'mars': unknown world; choose one of reference, springback, meniscus",)),
        (
            ["--world", "meniscus", "--sauces", "maple_syrup"],
            ("unknown sauce(s) maple_syrup for the simulated cell (world meniscus)", "known sauces: water"),
        ),
    ],
)
def test_bad_numbers_sauces_and_faults_are_refused_before_anything(tmp_path, capsys, argv, message):
    _refused(["--sim", *LINE, *argv], capsys, tmp_path / "runs", *message)


def test_the_line_needs_positive_numbers(tmp_path, capsys):
    _refused(["--sim", "--line-mm", "nan", "--width-mm", "10"], capsys, tmp_path / "runs", "--line-mm nan:")
    _refused(["--sim", "--line-mm", "100"], capsys, tmp_path / "runs", "--line-mm needs the target width")


def test_a_world_off_the_simulated_cell_is_refused(tmp_path, capsys):
    argv = ["--plan-only", "--explore-from", "x.h5:t1", "--out", str(tmp_path / "plan.json"), *LINE]
    _refused([*argv, "--world", "springback"], capsys, tmp_path / "runs", "--world chooses the simulated cell's")
    assert not (tmp_path / "plan.json").exists()


def test_a_world_and_its_own_sauces_are_accepted():
    options = parse_args(["--sim", *LINE, "--world", "meniscus", "--sauces", "hollandaise"])
    assert options.world == "meniscus" and options.sauces == ("hollandaise",)
    assert parse_args(["--sim", *LINE]).world == "reference"


def test_a_colour_map_naming_an_unknown_sauce_is_refused(tmp_path, capsys):
    argv = ["--sim", "--drawing", "data/drawings/heart.svg", "--sauces", "#c0392b=unicorn_tears"]
    _refused(argv, capsys, tmp_path / "runs", "unknown sauce(s) unicorn_tears for the simulated cell")


def test_a_directory_as_drawing_says_so(tmp_path, capsys):
    # §3.17: not "no such drawing file".
    _refused(["--sim", "--drawing", str(tmp_path)], capsys, tmp_path / "runs", f"--drawing {tmp_path} is a directory")


@pytest.mark.parametrize(
    "where, message",
    [
        (["--plan-only", "--explore-from", "x.h5:t1", "--out", "{tmp}/plan.json"], "--plan-only moves nothing"),
        (["--robot", "127.0.0.1", "--sauces", "ketchup"], "--inject-fault is for the simulated cell (--sim)"),
    ],
)
def test_a_fault_off_the_simulated_cell_is_refused(tmp_path, capsys, where, message):
    # §3.18: --inject-fault with --plan-only (or --robot) is not silently ignored.
    argv = [a.replace("{tmp}", str(tmp_path)) for a in where]
    _refused([*argv, *LINE, "--inject-fault", "interrupt"], capsys, tmp_path / "runs", message)
    assert not (tmp_path / "plan.json").exists()


def test_plan_only_out_naming_a_directory_writes_nothing(tmp_path, capsys):
    # §3.14: refused, no previews beside it.
    folder = tmp_path / "plans"
    folder.mkdir()
    argv = ["--plan-only", "--overwrite", "--out", str(folder), "--explore-from", "x.h5:t1", *LINE]
    _refused(argv, capsys, tmp_path / "runs", f"--out {folder} is a directory", "plan.json")
    assert list(tmp_path.iterdir()) == [folder] and list(folder.iterdir()) == []
    argv = ["--plan-only", "--out", str(tmp_path / "none" / "plan.json"), "--explore-from", "x.h5:t1", *LINE]
    _refused(argv, capsys, tmp_path / "runs", "no folder")


def _run_folder(tmp_path, sauce):
    """A run record with a plan for ``sauce`` and nothing drawn yet."""
    curves = SauceCurves(
        FLOW_T_S, np.clip(FLOW_T_S * 0.8, 0.0, 1.5), STACKING_WIDTHS_MM, np.linspace(0.08, 0.5, STACKING_WIDTHS_MM.size)
    )
    plan = plan_line(curves, SIM_CELL, length_mm=100.0, width_mm=10.0, sauce=sauce)
    record = RunRecord.create(tmp_path / "runs")
    record.write_json("request.json", {"argv": []})
    record.write_json("plan.json", plan.to_json())
    return record.path, len(plan.strokes)


def _files(folder):
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize(
    "sauce, extra, message",
    [
        # §3.2: a resumed plan naming a sauce the simulated cell does not have.
        ("unicorn_tears", [], ("plan.json: unknown sauce(s) unicorn_tears", "known sauces: water")),
        # §3.18: a fault in a cycle the plan does not have, or beyond its cycle's end.
        ("ketchup", ["--inject-fault", "protective-stop@99:3"], ("the run has 1 squeeze cycle(s); choose a cycle",)),
        ("ketchup", ["--inject-fault", "interrupt@2:1"], ("the run has 1 squeeze cycle(s)",)),
        # Cycle 0 is the exploration, which a resumed run does not repeat: it would never fire
        # (a bare F/T or slip fault means cycle 0).
        ("ketchup", ["--inject-fault", "protective-stop@0:3"], ("a resumed run explores no bottle",)),
        ("ketchup", ["--inject-fault", "ft-nan"], ("--inject-fault ft-nan@0", "a resumed run explores no bottle")),
        # --resume draws the run's own plan.
        ("ketchup", LINE, ("--resume draws the run's own plan",)),
    ],
)
def test_resume_is_checked_before_anything_moves(tmp_path, capsys, sauce, extra, message):
    folder, _ = _run_folder(tmp_path, sauce)
    before = _files(folder)
    rc = cli(["--sim", "--yes", "--resume", str(folder), *extra])
    err = capsys.readouterr().err
    assert rc == EXIT_BAD_INPUT and err.count("\n") == 1 and all(m in err for m in message), err
    assert _files(folder) == before  # untouched: no log line, no outcome


def test_help_is_not_cut_mid_sentence(capsys):
    # §3.19
    with pytest.raises(SystemExit) as exc:
        parse_args(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert exc.value.code == 0
    assert "plan the drawing, check it, preview it and draw it — on the simulated cell" in out
    assert "Exit status: 0 done, 2 bad input" in out and "4 refused by a check or not confirmed." in out


def test_sigterm_is_handled_like_ctrl_c(tmp_path, monkeypatch, capsys):
    # §3.15: the stop is sent, the outcome written, exit 3 — not killed on the spot.
    from sim.cell import SimCell

    def explore_until_terminated(self):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(30.0)  # the handler raises here
        raise AssertionError("SIGTERM was not handled")

    monkeypatch.setattr(SimCell, "explore", explore_until_terminated)
    before = signal.getsignal(signal.SIGTERM)
    runs = tmp_path / "runs"
    rc = cli(["--sim", "--yes", *LINE, "--sauces", "ketchup", "--runs-dir", str(runs)])
    assert rc == EXIT_ABORTED
    (run_dir,) = runs.iterdir()
    outcome = json.loads((run_dir / "outcome.json").read_text())
    assert outcome["status"] == "aborted" and "SIGTERM" in outcome["reason"]
    log = (run_dir / "events.log").read_text()
    assert "stopped: terminated by SIGTERM" in log and "outcome: aborted" in log
    assert signal.getsignal(signal.SIGTERM) is before  # restored after the run
    assert "aborted: terminated by SIGTERM" in capsys.readouterr().out


def test_bad_input_is_refused_without_loading_jax(tmp_path):
    # §4: the option check needs neither the model nor JAX, so a refusal is immediate.
    code = (
        "import sys; from run.draw import cli; "
        f"rc = cli(['--sim', '--line-mm', '100', '--width-mm', 'nan', '--runs-dir', {str(tmp_path)!r}]); "
        "sys.exit(10 + rc if 'jax' in sys.modules or 'fit.model' in sys.modules else rc)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == EXIT_BAD_INPUT, done.stderr
    assert "--width-mm nan: give a positive width in mm" in done.stderr
    assert DEFAULT_MODEL.is_dir() and list(tmp_path.iterdir()) == []
