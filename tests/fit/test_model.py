"""``fit.model``: config.json read once into a checked :class:`ModelConfig`, the shipped
grey-box model's predictions, and the refusals of damaged or foreign model directories."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import serialization

from fit.data import Normaliser
from fit.model import (
    PLAN_FLOW_T_S,
    GreyBoxModel,
    ModelConfig,
    ModelError,
    Prediction,
    base_config,
    check_version,
    load_model,
    read_config,
    sysid_table,
)
from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE
from ka.curves import FLOW_T_S
from ka.features import FEATURE_DIM
from physics import bead, greybox

SHIPPED = Path(__file__).resolve().parents[2] / "data" / "models" / "greybox-sim"
# The shipped model's first member's predictions (the directory itself, loadable alone: the
# single fit the model was before it became an ensemble) for the feature at its normaliser's
# mean, printed when it was refitted with the squeeze step's two guards (commit ef7db6e; float32
# programs: what another compilation of the same maths may move is ~1e-6).
SHIPPED_FLOW_ML_S = np.array(
    [-1.92265715e-02, 9.17379498e-01, 5.27843571e00, 1.66697562e00, 6.14155233e-01, 4.96229768e-01]
    + [4.68349874e-01, 4.40957367e-01, 4.20320064e-01, 4.37343568e-01, 3.92790884e-01, 4.19356227e-01]
    + [4.24356461e-01, 3.87362659e-01, 3.94577146e-01, 4.25597727e-01, 4.24153835e-01, 3.48779231e-01]
)
SHIPPED_STACKING_ML_CM = np.array(
    [0.04864498, 0.09390156, 0.14317326, 0.20191815, 0.24224925, 0.29473588, 0.33252525, 0.3600207, 0.39482921]
    + [0.43497431]
)
# The fine grid (PLAN_FLOW_T_S) at 0, 0.5, 1, 1.5, 2, 5 and 17 s: the outflow (FitConfig.plan_outflow).
SHIPPED_FINE_IDX = [0, 10, 20, 30, 40, 100, 340]
SHIPPED_FINE_ML_S = np.array([-0.01922657, 0.22334311, 2.41677147, 5.19356516, 8.51432562, 0.46554539, 0.35323098])
SHIPPED_FILL_ML = 347.3975830078125
FLOAT32_ML_S = 1e-5  # float32 rounding of an 850-step rollout, well below a 0.1 ml/s error


@pytest.fixture(scope="module")
def shipped_ensemble():
    return load_model(SHIPPED)


@pytest.fixture(scope="module")
def shipped(shipped_ensemble):
    """The shipped model's first member, a :class:`fit.model.GreyBoxModel`."""
    return shipped_ensemble.members[0]


@pytest.fixture
def model_dir(tmp_path):
    """A copy of the shipped model to damage."""
    out = tmp_path / "m"
    shutil.copytree(SHIPPED, out)
    return out


def _edit_config(path: Path, **changes) -> None:
    config = json.loads((path / "config.json").read_text())
    (path / "config.json").write_text(json.dumps({**config, **changes}, indent=1) + "\n")


def test_shipped_config_round_trips_byte_for_byte():
    text = (SHIPPED / "config.json").read_text()
    config = read_config(SHIPPED)
    assert config.to_json() == text
    assert (config.method, config.seed) == ("greybox", 0)
    assert config.bottle.capacity_ml == 560.0 and config.squeeze_profile.t_s == (0.0, 2.0, 17.0)
    assert config.feature_normaliser is not None and config.feature_normaliser.mean.shape == (FEATURE_DIM,)


def test_a_new_config_reads_back_as_written(tmp_path):
    norm = Normaliser(np.linspace(-1.0, 1.0, FEATURE_DIM), np.linspace(0.5, 2.0, FEATURE_DIM))
    config = base_config(DEFAULT_BOTTLE, DEFAULT_SQUEEZE, norm, 7, fit={"steps": 3}, holdout_liquids=["kefir"])
    path = tmp_path / "m"
    path.mkdir()
    (path / "config.json").write_text(config.to_json())
    (path / "params.msgpack").write_bytes(b"")
    back = read_config(path)
    assert back == config  # every field, the document in its key order included
    assert list(back.document)[:6] == ["format", "method", "version", "seed", "bottle", "squeeze_profile"]
    assert back.document["holdout_liquids"] == ["kefir"] and back.seed == 7
    np.testing.assert_array_equal(back.feature_normaliser.std, norm.std)


def test_the_shipped_model_predicts_as_before(shipped):
    x = shipped.normaliser.mean[None]
    p = shipped.predict_features(x)[0]
    np.testing.assert_allclose(p.flow_ml_s, SHIPPED_FLOW_ML_S, rtol=0, atol=FLOAT32_ML_S)
    np.testing.assert_allclose(p.stacking_ml_cm, SHIPPED_STACKING_ML_CM, rtol=1e-5)
    assert p.properties["fill_ml"] == pytest.approx(SHIPPED_FILL_ML, rel=1e-6)
    fine = shipped.predict_features(x, flow_t_s=PLAN_FLOW_T_S)[0]
    np.testing.assert_array_equal(fine.flow_t_s, PLAN_FLOW_T_S)
    np.testing.assert_allclose(fine.flow_ml_s[SHIPPED_FINE_IDX], SHIPPED_FINE_ML_S, rtol=0, atol=FLOAT32_ML_S)
    # A batch gives what one trial at a time gives.
    batch = shipped.predict_features(np.repeat(x, 3, axis=0) * np.array([[1.0], [1.01], [0.99]]))
    np.testing.assert_allclose(batch[0].flow_ml_s, p.flow_ml_s, rtol=0, atol=FLOAT32_ML_S)


def test_the_shipped_model_is_the_mean_of_its_three_members(shipped_ensemble):
    """The shipped model is the default fit, an ensemble of three (seeds 0, 1, 2): its
    curves are the members' mean, its viscosity their geometric mean, and its first member
    is what loading the directory alone as a single fit gives."""
    from fit.model import EnsembleModel, GreyBoxModel

    assert isinstance(shipped_ensemble, EnsembleModel) and len(shipped_ensemble.members) == 3
    assert [m.config.seed for m in shipped_ensemble.members] == [0, 1, 2]
    x = shipped_ensemble.normaliser.mean[None] * np.array([[1.0], [0.97]])
    each = [m.predict_features(x) for m in shipped_ensemble.members]
    got = shipped_ensemble.predict_features(x)
    for i, p in enumerate(got):
        np.testing.assert_allclose(p.flow_ml_s, np.mean([e[i].flow_ml_s for e in each], axis=0), atol=1e-9)
        np.testing.assert_allclose(p.stacking_ml_cm, np.mean([e[i].stacking_ml_cm for e in each], axis=0), rtol=1e-9)
        visc = [e[i].properties["viscosity_cp_at_10_per_s"] for e in each]
        assert p.properties["viscosity_cp_at_10_per_s"] == pytest.approx(np.exp(np.mean(np.log(visc))), rel=1e-9)
    # The members are different fits, so the mean is not any one of them.
    assert not np.allclose(each[0][0].flow_ml_s, each[1][0].flow_ml_s, atol=1e-2)
    alone = GreyBoxModel(shipped_ensemble.members[0].params, shipped_ensemble.config)
    np.testing.assert_array_equal(alone.predict_features(x)[0].flow_ml_s, each[0][0].flow_ml_s)


def test_one_compiled_program_serves_every_flow_grid(shipped):
    """A plan asks for the contract's knots, the fine grid, and the fine grid again at
    other fills: the one-trial program is traced once for all of them."""
    x = shipped.normaliser.mean[None]
    shipped.predict_features(x)
    before = shipped._one._cache_size()
    for grid in (FLOW_T_S, PLAN_FLOW_T_S, np.linspace(0.0, 17.0, 35)):
        for mass in (400.0, 500.0):
            shipped.predict_features(np.concatenate([x[:, :-1], [[mass]]], axis=1), flow_t_s=grid)
    assert shipped._one._cache_size() == before == 1


def test_a_normaliser_of_the_wrong_length_is_refused_at_load(model_dir):
    norm = json.loads((model_dir / "config.json").read_text())["normaliser"]
    _edit_config(model_dir, normaliser={"mean": norm["mean"][:32], "std": norm["std"][:32]})
    with pytest.raises(ModelError) as exc:
        load_model(model_dir)
    message = str(exc.value)
    assert "\n" not in message
    assert "config.json normaliser: 32 means and 32 scales, but the 33-D feature has 33 entries" in message
    assert message.endswith("the model directory is damaged, train it again")
    _edit_config(model_dir, normaliser={"mean": norm["mean"], "std": norm["std"][:-1]})
    with pytest.raises(ModelError, match="33 means and 32 scales"):
        load_model(model_dir)
    _edit_config(model_dir, normaliser={"mean": norm["mean"], "std": [0.0] * 33})
    with pytest.raises(ModelError, match="normaliser: non-finite or non-positive entries; train the model again"):
        load_model(model_dir)
    _edit_config(model_dir, normaliser={"mean": norm["mean"]})
    with pytest.raises(ModelError, match=r"unreadable normaliser \(KeyError"):
        load_model(model_dir)


def test_parameters_of_another_shape_are_refused_at_load(model_dir):
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM - 1)
    (model_dir / "params.msgpack").write_bytes(serialization.to_bytes(params))
    with pytest.raises(
        ModelError, match=r"corrupt model \(.*encoder.*kernel.* has shape \(32, 32\), expected \(33, 32\)"
    ):
        load_model(model_dir)


def test_a_model_saved_before_a_cell_constant_existed_loads_at_its_default(model_dir):
    """params.msgpack without the bead's yield-shape constants (as written before they were
    learned) loads with Liu & Mei's values, and predicts as the same parameters with those
    values set."""
    complete = load_model(model_dir).members[0]
    state = serialization.msgpack_restore((model_dir / "params.msgpack").read_bytes())
    for key in ("yield_exponent", "yield_prefactor"):
        state["bead"].pop(key, None)
    (model_dir / "params.msgpack").write_bytes(serialization.msgpack_serialize(state))
    old = load_model(model_dir).members[0]
    got = bead.bead_cell_physical(old.params.bead)
    assert float(got.yield_exponent) == pytest.approx(1.5, rel=1e-6)
    assert float(got.yield_prefactor) == pytest.approx(4.0 * np.sqrt(2.0) / 3.0, rel=1e-6)
    default = bead.init_bead_cell()
    cell = complete.params.bead.replace(yield_exponent=default.yield_exponent, yield_prefactor=default.yield_prefactor)
    want = GreyBoxModel(complete.params.replace(bead=cell), complete.config)
    x = old.normaliser.mean[None]
    np.testing.assert_allclose(
        old.predict_features(x)[0].stacking_ml_cm, want.predict_features(x)[0].stacking_ml_cm, rtol=1e-6
    )


@pytest.mark.parametrize("version", ["9.9.9", "0.3.0", "1.0.0"])
def test_a_newer_version_is_refused_with_how_to_proceed(model_dir, version):
    _edit_config(model_dir, version=version)
    with pytest.raises(ModelError) as exc:
        check_version(version, "m/config.json", running="0.2.0")
    assert str(exc.value) == (
        f"m/config.json: written by kitchen-artist {version}, newer than this one (0.2.0); "
        f"upgrade kitchen-artist to use it, or train the model again with this version"
    )
    with pytest.raises(ModelError, match=f"written by kitchen-artist {version}, newer than this one"):
        load_model(model_dir)


def test_older_same_or_unknown_versions_are_read():
    for version in ("0.2.0", "0.2.9", "0.1.0", "0.2.0.dev3", "unknown"):
        assert check_version(version, "m", running="0.2.0") == version
    # An uninstalled checkout cannot compare: it reads every version.
    assert check_version("9.9.9", "m", running="unknown") == "9.9.9"
    for bad in ("banana", None, 2):
        with pytest.raises(ModelError, match="is not a kitchen-artist version; train the model again"):
            check_version(bad, "m", running="0.2.0")


def test_features_of_another_length_are_a_model_error(shipped):
    with pytest.raises(ModelError, match="feature of 32 entries, but the model's normaliser has 33"):
        shipped.predict_features(np.zeros((1, 32)))
    with pytest.raises(ModelError, match="feature of 34 entries"):
        shipped.feature_distance(np.zeros((2, 34)))


def test_a_config_of_another_method_cannot_make_a_greybox_model(shipped):
    from fit.model import GreyBoxModel

    other = ModelConfig.new("wf", DEFAULT_BOTTLE, DEFAULT_SQUEEZE, 0, q_over_r=1.0)
    with pytest.raises(ModelError, match="a wf config cannot make a grey-box model"):
        GreyBoxModel(shipped.params, other)
    with pytest.raises(ModelError, match=r"corrupt model \(seed 'x' is not an integer\)"):
        ModelConfig.from_document({**shipped.config.document, "seed": "x"}, "m")


def test_predictions_average_the_curves_over_the_encoders_error(shipped):
    """With ``predictive_samples`` and the fit's ``encoder_error_raw``, a prediction's curves
    are the mean of the curves at the encoder's estimate plus each fixed offset (antithetic,
    spread as the recorded error), and its properties stay the estimate's."""
    from fit.model import GreyBoxModel, _predictive_spread

    moment = np.diag([0.3, 0.2, 0.05, 0.01, 0.1]) ** 2
    doc = dict(shipped.config.document)
    doc["fit"] = {**doc["fit"], "predictive_samples": 6, "predictive_stacking": True}
    doc["encoder_error_raw"] = moment.tolist()
    config = ModelConfig.from_document(doc, "test")
    spread = np.asarray(_predictive_spread(config))
    assert spread.shape == (6, 5)
    np.testing.assert_allclose(spread.mean(axis=0), 0.0, atol=1e-7)  # antithetic pairs
    assert np.all(np.abs(spread[:, 2]) < 4 * 0.05 + 1e-6)  # each axis as its own spread
    averaged = GreyBoxModel(shipped.params, config)
    x = shipped.normaliser.mean[None]
    p = averaged.predict_features(x)[0]
    point = shipped.predict_features(x)[0]
    enc = np.asarray(greybox.encode(shipped.params, shipped.normaliser(x)[0].astype(np.float32)))
    each = shipped._predict(np.repeat(x, 6, axis=0), enc[None] + spread)
    np.testing.assert_allclose(p.flow_ml_s, np.mean([e.flow_ml_s for e in each], axis=0), atol=1e-5)
    np.testing.assert_allclose(p.stacking_ml_cm, np.mean([e.stacking_ml_cm for e in each], axis=0), rtol=1e-5)
    assert not np.allclose(p.flow_ml_s, point.flow_ml_s, atol=1e-3)
    assert p.properties == pytest.approx(point.properties, rel=1e-6)
    # Without predictive_stacking only the flow is averaged.
    doc["fit"] = {**doc["fit"], "predictive_stacking": False}
    flow_only = GreyBoxModel(shipped.params, ModelConfig.from_document(doc, "test")).predict_features(x)[0]
    np.testing.assert_array_equal(flow_only.flow_ml_s, p.flow_ml_s)
    np.testing.assert_allclose(flow_only.stacking_ml_cm, point.stacking_ml_cm, rtol=1e-6)
    # Off without the setting or without the recorded error.
    assert _predictive_spread(shipped.config) is None
    doc["fit"] = {**doc["fit"], "predictive_samples": 0}
    assert _predictive_spread(ModelConfig.from_document(doc, "test")) is None


def test_the_planner_can_read_the_outflow_instead_of_the_scale(shipped):
    """``plan_outflow``: the fine flow the planner reads is the physics' outflow plus the same
    residual correction as the measured flow (their difference is outflow − measured flow),
    it has more out early (the scale lags), and the contract's knots stay the measured flow;
    ``predict_outflow`` moves the knots by the same difference."""
    from fit.model import PLAN_FLOW_T_S, GreyBoxModel
    from physics import nozzle

    doc = dict(shipped.config.document)
    doc["fit"] = {**doc["fit"], "plan_outflow": False}
    measured = GreyBoxModel(shipped.params, ModelConfig.from_document(doc, "test"))
    doc["fit"] = {**doc["fit"], "plan_outflow": True}
    planned = GreyBoxModel(shipped.params, ModelConfig.from_document(doc, "test"))
    doc["fit"] = {**doc["fit"], "predict_outflow": True}
    predicted = GreyBoxModel(shipped.params, ModelConfig.from_document(doc, "test"))
    x = shipped.normaliser.mean[None]
    z = shipped.normaliser(x)[0].astype(np.float32)
    liquid = greybox.raw_to_liquid(
        greybox.encode(shipped.params, z), np.float32(x[0, -1] - shipped.bottle.mass_empty_g), shipped.geom
    )
    rollout = nozzle.simulate_flow(shipped.params.nozzle, liquid, shipped.geom, shipped._command)
    lead = np.asarray(rollout["flow_ml_s"]) - np.asarray(rollout["measured_flow_ml_s"])

    fine = planned.predict_features(x, flow_t_s=PLAN_FLOW_T_S)[0].flow_ml_s
    base = measured.predict_features(x, flow_t_s=PLAN_FLOW_T_S)[0].flow_ml_s
    at = nozzle.grid_index(PLAN_FLOW_T_S.astype(np.float32), lead.size)
    np.testing.assert_allclose(fine - base, lead[at], atol=1e-4)
    early = PLAN_FLOW_T_S <= 2.0
    assert fine[early].sum() > 1.2 * base[early].sum()
    knots = measured.predict_features(x)[0].flow_ml_s
    np.testing.assert_array_equal(planned.predict_features(x)[0].flow_ml_s, knots)
    knot_at = nozzle.grid_index(FLOW_T_S, lead.size)
    np.testing.assert_allclose(predicted.predict_features(x)[0].flow_ml_s, knots + lead[knot_at], atol=1e-4)


def test_the_planning_flow_can_be_averaged_over_an_uncertain_delay(shipped):
    """``plan_flow_blur_s``: the planner's fine flow averaged over a Gaussian in time keeps
    the volume it gives, lowers the spike of the rapid close, starts no earlier than a
    blur's reach before the flow does, and leaves the contract's knots as they were."""
    from fit.model import PLAN_FLOW_T_S, GreyBoxModel

    doc = dict(shipped.config.document)
    models = {}
    for blur in (0.0, 0.2):
        doc["fit"] = {**doc["fit"], "plan_flow_blur_s": blur}
        models[blur] = GreyBoxModel(shipped.params, ModelConfig.from_document(doc, "test"))
    x = shipped.normaliser.mean[None]
    sharp, blurred = (models[b].predict_features(x, flow_t_s=PLAN_FLOW_T_S)[0].flow_ml_s for b in (0.0, 0.2))
    dt = float(PLAN_FLOW_T_S[1] - PLAN_FLOW_T_S[0])
    assert blurred.sum() * dt == pytest.approx(sharp.sum() * dt, rel=0.01)
    assert blurred.max() < 0.9 * sharp.max()
    first = PLAN_FLOW_T_S[np.argmax(sharp > 1e-3)]
    assert PLAN_FLOW_T_S[np.argmax(blurred > 1e-3)] >= first - 4 * 0.2 - 1e-9
    np.testing.assert_array_equal(
        models[0.2].predict_features(x)[0].flow_ml_s, models[0.0].predict_features(x)[0].flow_ml_s
    )


def test_the_planning_flow_can_take_a_share_of_the_scale_lag(shipped):
    """``plan_lag_share``: the outflow through that share of the learned scale lag. All of it
    is the scale's reading (``plan_outflow`` off, the physics' own lag); half of it starts
    between the two and lays the same volume by the squeeze's end; the knots stay."""
    from fit.model import PLAN_FLOW_T_S, GreyBoxModel

    member = shipped.members[0] if hasattr(shipped, "members") else shipped
    doc = dict(member.config.document)
    models = {}
    for name, fields in {
        "outflow": {"plan_outflow": True, "plan_lag_share": 0.0},
        "half": {"plan_outflow": True, "plan_lag_share": 0.5},
        "all": {"plan_outflow": True, "plan_lag_share": 1.0},
        "measured": {"plan_outflow": False, "plan_lag_share": 0.0},
    }.items():
        doc["fit"] = {**doc["fit"], **fields}
        models[name] = GreyBoxModel(member.params, ModelConfig.from_document(doc, "test"))
    x = member.normaliser.mean[None]
    fine = {k: m.predict_features(x, flow_t_s=PLAN_FLOW_T_S)[0].flow_ml_s for k, m in models.items()}
    np.testing.assert_allclose(fine["all"], fine["measured"], atol=2e-3)
    by_2s = {k: q[PLAN_FLOW_T_S <= 2.0].sum() for k, q in fine.items()}
    assert by_2s["measured"] < by_2s["half"] < by_2s["outflow"]
    dt = float(PLAN_FLOW_T_S[1] - PLAN_FLOW_T_S[0])
    assert fine["half"].sum() * dt == pytest.approx(fine["outflow"].sum() * dt, rel=0.03)
    np.testing.assert_array_equal(
        models["half"].predict_features(x)[0].flow_ml_s, models["outflow"].predict_features(x)[0].flow_ml_s
    )


def test_a_prediction_scaled_by_a_test_line_scales_its_stacking_curve_and_band_only():
    widths = np.linspace(5.0, 20.0, 10)
    lam = np.linspace(0.05, 0.5, 10)
    p = Prediction(
        FLOW_T_S, np.ones(FLOW_T_S.size), widths, lam, {"fill_ml": 300.0}, None, np.stack([0.8 * lam, 1.25 * lam])
    )
    scaled = p.with_stacking_scale(1.5)
    np.testing.assert_allclose(scaled.stacking_ml_cm, 1.5 * lam)
    np.testing.assert_allclose(scaled.stacking_band_ml_cm, [1.2 * lam, 1.875 * lam])
    np.testing.assert_array_equal(scaled.flow_ml_s, p.flow_ml_s)
    assert scaled.properties == p.properties and scaled.flow_band_ml_s is None
    assert dataclasses.replace(p, stacking_band_ml_cm=None).with_stacking_scale(2.0).stacking_band_ml_cm is None


def test_the_sysid_table_shows_the_stream_excess_where_the_fit_read_one():
    """sysid.md: each labelled liquid's stream excess (FitConfig.stream_excess) in its own
    column, a dash for a liquid without streams; no column for a fit without it."""
    row = {"viscosity_cp_at_10_per_s": 2500.0, "yield_stress_pa": 20.0, "consistency_pa_sn": 3.0}
    row |= {"flow_index": 0.4, "density_g_ml": 1.1}
    plain = sysid_table({"ketchup": row, "water": row})
    assert "excess" not in plain and plain.count("\n") == 4
    table = sysid_table({"ketchup": row | {"stream_excess_ml": 0.734}, "water": row}).splitlines()
    assert table[0].endswith("| stream excess (ml) |") and table[1].count("---") == 7
    assert table[2].startswith("| ketchup |") and table[2].endswith("| 0.73 |")
    assert table[3].startswith("| water |") and table[3].endswith("| – |")
