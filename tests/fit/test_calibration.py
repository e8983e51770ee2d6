"""Calibrating a sauce on a squeeze over the scale (issue 15 §1) through ``fit.predict``:
``--calibrate`` on each trial's own squeeze or on another fill's, written to the contract
and read back by its reader; bad combinations refused with nothing written.

These use the shipped grey-box model and a small dataset of one unseen sauce at two fills
recorded on the simulated cell."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fit.predict import calibration_partners, main, parse_args
from ka.cellconfig import SIM_CELL
from ka.curves import measured_flow_curve
from ka.dataset import load_dataset, save_dataset
from ka.dataset_records import Dataset, Liquid
from ka.predictions import read_predictions
from run.collect import TrialTask, collect_trial
from run.draw import DEFAULT_MODEL
from sim.cell import SimCell

SAUCE = "honey_mustard"  # a test sauce of the reference world: never in training


@pytest.fixture(scope="module")
def two_fills(tmp_path_factory):
    """``honey_mustard`` at 250 and 400 ml, and ``sriracha`` at 300 ml (no other fill)."""
    cell = SimCell(seed=3)
    tasks = [TrialTask("t00001", SAUCE, "test", 250.0), TrialTask("t00002", SAUCE, "test", 400.0)]
    tasks.append(TrialTask("t00003", "sriracha", "test", 300.0))
    trials = {t.id: collect_trial(cell, t) for t in tasks}
    liquids = {name: Liquid(name, "test", cell.density_g_ml(name), float("nan")) for name in (SAUCE, "sriracha")}
    path = tmp_path_factory.mktemp("cal") / "two_fills.h5"
    save_dataset(Dataset(SIM_CELL.bottle, SIM_CELL.squeeze_profile, "test", liquids, trials), path)
    return path


@pytest.fixture(scope="module")
def shipped():
    from fit.model import load_model

    return load_model(DEFAULT_MODEL)


@pytest.fixture(autouse=True)
def shared_model(shipped, monkeypatch):
    """fit.predict loading the module's model (its calibration compiled once) instead of a
    fresh one per call."""
    import fit.predict

    monkeypatch.setattr(fit.predict, "load_model", lambda path, method=None: shipped)


def _predict(argv):
    return main(parse_args(["--model", str(DEFAULT_MODEL), *argv]))


def test_other_fill_partners_are_the_nearest_larger_fill_else_the_nearest_smaller(two_fills):
    ds = load_dataset(two_fills)
    trials = list(ds.trials.values())
    assert calibration_partners(trials) == [1, 0, None]


@pytest.mark.slow
def test_calibrated_predictions_follow_the_squeeze_and_the_contract(two_fills, tmp_path):
    ds = load_dataset(two_fills, ["t00001", "t00002"])
    sub = tmp_path / "one_sauce.h5"
    save_dataset(ds, sub)
    own, other, plain = tmp_path / "own.json", tmp_path / "other.json", tmp_path / "plain.json"
    assert _predict(["--data", str(sub), "--out", str(plain)]) == 0
    assert _predict(["--data", str(sub), "--out", str(own), "--calibrate"]) == 0
    assert _predict(["--data", str(sub), "--out", str(other), "--calibrate", "--calibrate-with", "other-fill"]) == 0
    p_plain, p_own, p_other = (read_predictions(p) for p in (plain, own, other))
    assert "calibration on its own squeeze" in p_own.model and "another fill" in p_other.model
    rho = ds.liquids[SAUCE].density_g_ml
    for tid, partner in (("t00001", "t00002"), ("t00002", "t00001")):
        t = ds.trials[tid]
        measured = measured_flow_curve(t.squeeze.scale_t_s, t.squeeze.scale_mass_g, rho)
        assert p_plain.trials[tid].calibration is None
        cal = p_own.trials[tid].calibration
        assert cal is not None and cal.trial == tid and p_other.trials[tid].calibration.trial == partner
        # The calibrated curve explains the squeeze it was calibrated on better than the
        # exploration alone did, and its estimate moved.
        miss_plain = np.mean(np.abs(p_plain.trials[tid].flow_ml_s - measured))
        miss_own = np.mean(np.abs(p_own.trials[tid].flow_ml_s - measured))
        assert miss_own < 0.7 * miss_plain
        assert cal.after != cal.before and cal.before == p_plain.trials[tid].properties
        # Calibrated at the other fill, the fill is still this bottle's: its mass over the
        # calibrated density.
        props = p_other.trials[tid].properties
        liquid_g = t.total_mass_g - ds.bottle.mass_empty_g
        assert props["fill_ml"] * props["density_g_ml"] == pytest.approx(liquid_g, rel=1e-4)
        # ... and the density the squeeze's flow was measured with (the dataset's, known) is
        # the calibrated sauce's, so that fill is the bottle's true one.
        assert props["density_g_ml"] == pytest.approx(rho, rel=1e-5)
        assert props["fill_ml"] == pytest.approx(t.fill_ml, rel=1e-3)
        assert cal.before["density_g_ml"] != pytest.approx(rho, rel=1e-3)
        # No band: the bands are calibrated for the encoder's errors.
        assert p_own.trials[tid].flow_band is None and p_plain.trials[tid].flow_band is not None
    doc = json.loads(own.read_text())
    assert doc["trials"]["t00001"]["calibrated"] is True


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--calibrate-with", "own"], "--calibrate-with needs --calibrate"),
        (["--calibrate", "--refine"], "choose one"),
        (["--calibrate", "--calibrate-with", "other-fill"], "no other trial of liquid 'sriracha'"),
    ],
)
def test_bad_calibration_requests_write_nothing(two_fills, tmp_path, capsys, extra, message):
    out = tmp_path / "pred.json"
    try:
        rc = _predict(["--data", str(two_fills), "--out", str(out), *extra])
    except SystemExit as exc:  # argparse's own refusals
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and message in err
    assert not out.exists()
