"""The paper's baselines: each fits a reduced dataset and beats the train-set mean curve;
MODEL_DIRs round-trip through the one loader; bad input gives the clear error and writes
nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fit.data import trial_arrays
from fit.metrics import flow_curve_errors
from fit.model import ModelError, load_model
from fit.train import fit_model
from ka.dataset import load_dataset


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """Six liquids on the simulated cell (4 train, 2 test), 3 train fills and 2 test fills."""
    from run.collect import main, parse_args

    out = tmp_path_factory.mktemp("data") / "bench.h5"
    rc = main(
        parse_args(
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
                "maple_syrup,sriracha,ketchup,honey_bbq,kefir,corn_oil",
            ]
        )
    )
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def data(bench):
    ds = load_dataset(bench)
    return ds, trial_arrays(ds, "train"), trial_arrays(ds, "test")


def _flows(model, ds, arrays):
    return np.array([model.predict(ds.trials[i], ds.liquids[ds.trials[i].liquid]).flow_ml_s for i in arrays.ids])


@pytest.mark.parametrize("method", ["paper-mlp", "pp"])
def test_baseline_beats_the_mean_curve_on_its_train_trials(method, data):
    """Fitted on the reduced train set, the MLPs' flow curves beat the train-set mean curve
    on those trials. (WF does not on the simulated cell: its wrist force carries 10 g of
    noise per 100 Hz sample and 8 g of vibration, more than the 5–30 g a squeeze
    dispenses — measured 0.31 vs 0.08 ml/s on this set; see the WF test below.)"""
    ds, train, _ = data
    model, _ = fit_model(method, ds, train, fast=True)
    err = flow_curve_errors(_flows(model, ds, train), train.flow_ml_s).mean()
    mean_curve = flow_curve_errors(np.tile(train.flow_ml_s.mean(axis=0), (len(train.ids), 1)), train.flow_ml_s).mean()
    assert err < 0.8 * mean_curve, (method, err, mean_curve)


def test_wf_recovers_a_known_flow_from_a_noisy_wrist_force():
    """Synthetic records: the held mass falls by a known flow (a 2 s rise to a peak, then a
    slow decay, scaled per trial), read as wrist force at 100 Hz with 0.5 g of white noise (a quiet sensor: at the
    simulated cell's 10 g the filter cannot beat the mean curve, see above).
    The fitted Kalman filter's flow curves beat the mean curve by far, and the fit picks
    an interior q/r (not the grid's ends)."""
    from fit.baselines import wf
    from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE
    from ka.curves import FLOW_T_S
    from ka.dataset_records import Dataset, Exploration, Liquid, Squeeze, Trial

    rng = np.random.default_rng(0)
    t = np.arange(0.0, 19.0, 0.01)
    shape = np.where(t < 2.0, t / 2.0, np.exp(-(t - 2.0) / 6.0)) * (t <= 17.0)
    trials, flows = {}, []
    for k in range(8):
        q_ml_s = (0.4 + 0.3 * k) * shape
        mass_g = 1500.0 - 1.1 * np.concatenate([[0.0], np.cumsum(0.5 * (q_ml_s[1:] + q_ml_s[:-1]) * 0.01)])
        force = mass_g / 1000.0 * wf.G_M_S2 + 0.5e-3 * wf.G_M_S2 * rng.standard_normal(t.size)
        e = Exploration(np.array([0.0, 11.0]), np.zeros(2), np.zeros(2))
        sq = Squeeze(t, np.zeros_like(t), force, t[::20], np.zeros(t[::20].size))
        trials[f"t{k:05d}"] = Trial(f"t{k:05d}", "syrup", 300.0, 700.0, e, sq)
        flows.append(np.interp(FLOW_T_S, t, q_ml_s))
    ds = Dataset(DEFAULT_BOTTLE, DEFAULT_SQUEEZE, "synthetic", {"syrup": Liquid("syrup", "train", 1.1, 100.0)}, trials)
    flows = np.array(flows)
    model, _ = wf.fit_wf(ds, list(trials), flows)
    est = np.array([model.predict(tr, ds.liquids["syrup"]).flow_ml_s for tr in trials.values()])
    err = flow_curve_errors(est, flows).mean()
    mean_curve = flow_curve_errors(np.tile(flows.mean(axis=0), (8, 1)), flows).mean()
    assert err < 0.5 * mean_curve, (err, mean_curve)
    assert wf.Q_OVER_R_GRID[0] < model.q_over_r < wf.Q_OVER_R_GRID[-1]


def test_pp_beats_the_mean_curve_on_unseen_sauces(data):
    """PP is given the true viscosity and fill: it must beat the mean curve on the test sauces."""
    ds, train, test = data
    model, _ = fit_model("pp", ds, train, fast=True)
    err = flow_curve_errors(_flows(model, ds, test), test.flow_ml_s).mean()
    mean_curve = flow_curve_errors(np.tile(train.flow_ml_s.mean(axis=0), (len(test.ids), 1)), test.flow_ml_s).mean()
    assert err < mean_curve
    # (Its stacking MLP sees only the 2 train liquids with stacking data here: not asserted.)


def test_simple_is_the_volume_loss_of_a_constant_speed_squeeze(data):
    """Simple's flow integrates to the train trials' mean dispensed volume (its one fitted
    constant) and it commands one straight ramp between the profile's end points; its
    stacking is the measured curve (+GT)."""
    from ka.curves import FLOW_T_S

    ds, train, test = data
    model, _ = fit_model("simple", ds, train)
    assert model.squeeze_profile.t_s == (0.0, ds.squeeze_profile.duration_s)
    assert model.squeeze_profile.gripper_mm == (ds.squeeze_profile.gripper_mm[0], ds.squeeze_profile.gripper_mm[-1])
    p = model.predict(ds.trials[test.ids[0]], ds.liquids[test.liquid_names[0]])
    # The knots are 1 s apart: the trapezoid of the knots is within 3 % of the exact volume loss.
    assert np.trapezoid(p.flow_ml_s, FLOW_T_S) == pytest.approx(
        np.trapezoid(train.flow_ml_s, FLOW_T_S, axis=1).mean(), rel=0.03
    )
    np.testing.assert_allclose(p.stacking_ml_cm, test.stacking_ml_cm[0])
    model.check_cell(ds.bottle, ds.squeeze_profile)  # derived from the dataset's cell: accepted


@pytest.mark.parametrize("method", ["paper-mlp", "pp", "simple", "wf"])
def test_model_dir_round_trip_and_protocol(method, data, tmp_path):
    from fit.model import write_model_dir

    ds, train, test = data
    model, files = fit_model(method, ds, train, fast=True)
    write_model_dir(tmp_path / "m", files)
    loaded = load_model(tmp_path / "m")
    text = (tmp_path / "m" / "config.json").read_text()
    config = json.loads(text)
    assert config["format"] == "ka.model/1" and config["method"] == method == loaded.method
    # config.json is read once into the model's ModelConfig, which writes it back unchanged.
    assert loaded.config.to_json() == text == files["config.json"]
    assert loaded.config == model.config and loaded.config.method == method
    trial = ds.trials[test.ids[0]]
    liquid = ds.liquids[trial.liquid]
    a, b = model.predict(trial, liquid), loaded.predict(trial, liquid)
    np.testing.assert_allclose(a.flow_ml_s, b.flow_ml_s, rtol=1e-6)
    np.testing.assert_allclose(a.stacking_ml_cm, b.stacking_ml_cm, rtol=1e-6)
    assert set(a.properties.values()) == {None}  # no interpretable estimates
    assert loaded.from_exploration == (method == "paper-mlp")
    if loaded.from_exploration:
        from ka.features import features_of

        np.testing.assert_allclose(loaded.predict_features(features_of([trial]))[0].flow_ml_s, a.flow_ml_s, rtol=1e-6)
    else:
        with pytest.raises(ModelError, match=f"method {method} needs .*call model.predict\\(trial, liquid\\)"):
            loaded.predict_features(np.zeros((1, 33)))


def test_predict_cli_for_a_baseline_writes_the_contract(data, bench, tmp_path):
    from fit.predict import main, parse_args
    from fit.train import main as train_main
    from fit.train import parse_args as train_args

    out = tmp_path / "simple"
    assert train_main(train_args(["--data", str(bench), "--out", str(out), "--method", "simple"])) == 0
    pred = tmp_path / "pred.json"
    assert main(parse_args(["--model", str(out), "--data", str(bench), "--out", str(pred)])) == 0
    doc = json.loads(pred.read_text())
    assert doc["format"] == "ka.predictions/1" and "+GT stacking" in doc["model"]
    ds = data[0]
    for tid, entry in doc["trials"].items():
        assert len(entry["flow_ml_s"]) == 18 and len(entry["stacking_volume_per_length_ml_cm"]) == 10
        assert all(v is None for v in entry["properties"].values())
        # Liquids without stacking measurements (corn oil, kefir) get null, never NaN.
        has = ds.liquids[ds.trials[tid].liquid].stacking is not None
        assert all((v is not None) == has for v in entry["stacking_volume_per_length_ml_cm"]), tid
    # --refine is a grey-box feature: refused, nothing written.
    refused = tmp_path / "refused.json"
    assert main(parse_args(["--model", str(out), "--data", str(bench), "--out", str(refused), "--refine"])) == 2
    assert not refused.exists()


def test_bad_input_gives_the_error_and_writes_nothing(bench, tmp_path, capsys):
    from fit.train import main, parse_args
    from ka.dataset import save_dataset
    from ka.dataset_records import Dataset

    with pytest.raises(SystemExit) as exc:
        parse_args(["--data", str(bench), "--out", str(tmp_path / "m"), "--method", "magic"])
    assert exc.value.code == 2
    assert "invalid choice: 'magic'" in capsys.readouterr().err

    ds = load_dataset(bench)
    only_test = Dataset(
        ds.bottle,
        ds.squeeze_profile,
        ds.source,
        {k: v for k, v in ds.liquids.items() if v.split == "test"},
        {k: v for k, v in ds.trials.items() if ds.liquids[v.liquid].split == "test"},
    )
    path = tmp_path / "test_only.h5"
    save_dataset(only_test, path)
    for method in ("paper-mlp", "simple", "wf"):
        assert main(parse_args(["--data", str(path), "--out", str(tmp_path / method), "--method", method])) == 2
        assert "no trials of liquids with split = 'train'" in capsys.readouterr().err
        assert not (tmp_path / method).exists()

    # A model dir of another method where one is expected, or of an unknown method.
    simple = tmp_path / "simple"
    assert main(parse_args(["--data", str(bench), "--out", str(simple), "--method", "simple"])) == 0
    with pytest.raises(ModelError, match="is a simple model, not greybox"):
        load_model(simple, method="greybox")
    config = json.loads((simple / "config.json").read_text())
    (simple / "config.json").write_text(json.dumps({**config, "method": "magic"}))
    with pytest.raises(ModelError, match="unknown method 'magic'"):
        load_model(simple)
    (simple / "config.json").write_text(json.dumps({**config, "method": "paper-mlp"}))
    with pytest.raises(ModelError, match="missing params.msgpack"):
        load_model(simple)


def test_a_paper_mlp_normaliser_of_the_wrong_length_is_refused_at_load(data, tmp_path):
    from fit.model import write_model_dir

    ds, train, _ = data
    _, files = fit_model("paper-mlp", ds, train, fast=True, mlp_epochs=2)
    write_model_dir(tmp_path / "m", files)
    path = tmp_path / "m" / "config.json"
    good = json.loads(path.read_text())
    for name, key, keep, expected in (
        ("flow", "x", 32, "normalisers.flow.x: 32 means and 33 scales, but the 33-D feature has 33 entries"),
        (
            "stacking",
            "y",
            9,
            "normalisers.stacking.y: 9 means and 10 scales, but the stacking curve has 10 entries",
        ),
    ):
        config = json.loads(json.dumps(good))
        norm = config["normalisers"][name][key]
        norm["mean"] = norm["mean"][:keep]
        path.write_text(json.dumps(config))
        with pytest.raises(ModelError, match=expected) as exc:
            load_model(tmp_path / "m")
        assert "\n" not in str(exc.value) and str(exc.value).endswith("train it again")
