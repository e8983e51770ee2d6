"""The report runs end to end on a small simulated dataset (--quick), and refuses a dataset
it cannot score."""

from __future__ import annotations

import re

import pytest

from fit.report import main, parse_args


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    from run.collect import main as collect
    from run.collect import parse_args as collect_args

    out = tmp_path_factory.mktemp("data") / "small.h5"
    assert (
        collect(
            collect_args(
                [
                    "--sim",
                    "--out",
                    str(out),
                    "--quick",
                    "--jobs",
                    "2",
                    "--figure",
                    "none",
                    "--liquids",
                    "maple_syrup,ketchup,honey_bbq",
                ]
            )
        )
        == 0
    )
    return out


def test_report_end_to_end(small, tmp_path):
    out = tmp_path / "report"
    assert main(parse_args(["--data", str(small), "--out", str(out), "--quick"])) == 0
    text = (out / "report.md").read_text()
    for heading in ("## Table II", "## Table III", "## Per test sauce", "## Data efficiency", "## Timings"):
        assert heading in text
    # The paper's published numbers are there, labelled as the real robot's.
    assert (
        "*paper, real robot:* flow / stacking" in text
        and "0.096 / 0.039" in text
        and "3.06 / 0.98 / 28.8 / 8.4" in text
    )
    # The oracle plans with the cell's true curves: its flow error against the measured curve
    # is the scale's measurement noise (0.06 ml/s measured on such data), far below any model's.
    row = next(line for line in text.splitlines() if line.startswith("| flow-curve error"))
    oracle_flow = float(row.rstrip(" |").split("|")[-1])
    assert oracle_flow < 0.15
    drawn = next(line for line in text.splitlines() if line.startswith("| lines drawn"))
    assert re.findall(r"(\d+)/(\d+)", drawn)[-1] == ("8", "8")  # 2 test trials x 4 widths, all drawn
    for fig in ("curves.png", "width_errors.png", "strokes.png"):
        assert 0 < (out / fig).stat().st_size < 300_000
    # Written once: a second run without --overwrite refuses.
    assert main(parse_args(["--data", str(small), "--out", str(out), "--quick"])) == 2


def test_report_refuses_a_dataset_not_from_the_simulated_cell(small, tmp_path, capsys):
    import dataclasses

    from ka.dataset import load_dataset, save_dataset

    ds = load_dataset(small)
    other = tmp_path / "robot.h5"
    save_dataset(dataclasses.replace(ds, source="ur5e cell 2026-12-01"), other)
    out = tmp_path / "r"
    assert main(parse_args(["--data", str(other), "--out", str(out), "--quick"])) == 2
    assert "is not the simulated cell" in capsys.readouterr().err
    assert not (out / "report.md").exists()
