"""Fitting the grey-box model: it learns, it recovers a known liquid, the step compiles
once, models round-trip through MODEL_DIR, and the CLIs follow the contract."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fit import greybox_fit as gf
from fit.data import VOLUME_T_S, Normaliser, TrialArrays, explore_grid_s, flow_grid_operator
from fit.model import ModelError, load_model, package_version, side_by_side
from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE
from ka.curves import FLOW_T_S, measured_flow_curve
from ka.dataset import load_dataset
from ka.features import FEATURE_DIM
from physics import greybox, nozzle
from physics.params import Liquid, geometry_of

GEOM = geometry_of(DEFAULT_BOTTLE, DEFAULT_SQUEEZE)
FAST = gf.FitConfig(sysid_steps=60, encoder_steps=200, finetune_steps=40, eval_every=10, batch_size=32)


@pytest.fixture(scope="module")
def mini_dataset(tmp_path_factory):
    """Three liquids on the simulated cell (2 train, 1 test), 3 + 2 fills."""
    from run.collect import main, parse_args

    out = tmp_path_factory.mktemp("data") / "mini.h5"
    rc = main(
        parse_args(
            [
                "--sim",
                "--out",
                str(out),
                "--quick",
                "--jobs",
                "1",
                "--figure",
                "none",
                "--liquids",
                "maple_syrup,ketchup,honey_bbq",
            ]
        )
    )
    assert rc == 0
    return out


def test_optimiser_step_compiles_once_for_both_stages():
    traces = {"n": 0}

    def loss(p, data, idx, weight):
        traces["n"] += 1
        return weight * jnp.sum((p - data[idx].sum()) ** 2), {"x": p.sum()}

    trainer = gf.train_step(loss)
    run = gf.OptimiseConfig(steps=25, lr=0.1, batch_size=2, seed=0, desc="test")
    p, log = gf._optimise(trainer, jnp.zeros(3), jnp.arange(4.0), 4, run, args=(1.0,))
    assert log[-1]["loss"] < log[0]["loss"]
    # A second stage: another learning rate, length, trial pool and loss weight, same step.
    run = dataclasses.replace(run, steps=10, lr=0.01, seed=1)
    p, log = gf._optimise(trainer, p, jnp.arange(4.0), np.array([1, 3]), run, args=(0.5,))
    assert traces["n"] == 1
    assert log[-1]["loss"] <= log[0]["loss"]


def test_a_step_with_a_non_finite_loss_is_skipped_and_counted():
    data = jnp.array([0.0, 1.0, 2.0, jnp.nan])  # a minibatch holding the last trial is NaN

    def loss(p, data, idx):
        return jnp.sum((p - data[idx].sum()) ** 2), {}

    run = gf.OptimiseConfig(steps=30, lr=0.1, batch_size=2, seed=3, desc="test")
    p, log = gf._optimise(gf.train_step(loss), jnp.zeros(2), data, 4, run)
    rng = np.random.default_rng(3)  # the minibatches _optimise draws
    poisoned = sum(3 in rng.choice(4, size=2, replace=False) for _ in range(run.steps))
    assert 0 < poisoned < run.steps
    assert log[-1]["skipped"] == poisoned and gf.skipped_steps({"stage": log}) == {"stage": poisoned}
    # The finite steps still trained: the parameters moved, and no NaN reached them.
    assert np.all(np.isfinite(np.asarray(p))) and np.all(np.asarray(p) > 0.1)
    assert gf.skipped_steps({"old": [{"step": 0, "loss": 1.0}], "none": []}) == {"old": 0, "none": 0}


def test_stages_share_one_loss_and_train_what_they_say():
    """System identification moves the per-liquid table, not the encoder; the end-to-end
    stage moves the encoder and the residuals, not the table."""
    arrays = _synthetic_arrays([Liquid(*(jnp.asarray(v, jnp.float32) for v in (5.0, 3.0, 0.5, 1.1, 0.0, 2.0)))])
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM)
    params = params.replace(flow_residual=jax.tree_util.tree_map(lambda a: a + 0.01, params.flow_residual))
    # Compiled once for both stages (the stage is traced data): faster than running it eagerly.
    grad = jax.jit(jax.grad(gf.stage_loss(physics, 0.3), has_aux=True))
    batch = gf.Batch.of(arrays, norm)
    table = jnp.asarray(gf._initial_raw()[None], jnp.float32)
    idx = jnp.arange(batch.size)
    for stage, moved, still in (
        (gf.Stage.for_system_identification(), ("table",), ("encoder", "flow_residual")),
        (gf.Stage.for_end_to_end(FAST), ("encoder", "flow_residual"), ("table",)),
    ):
        (g_table, g_model), _ = grad((table, params), batch, idx, stage)
        norms = {
            "table": float(jnp.abs(g_table).sum()),
            **{
                k: float(sum(jnp.abs(x).sum() for x in jax.tree_util.tree_leaves(getattr(g_model, k))))
                for k in ("encoder", "flow_residual")
            },
        }
        assert all(norms[k] > 0.0 for k in moved), (stage, norms)
        assert all(norms[k] == 0.0 for k in still), (stage, norms)


def test_a_held_scale_lag_gets_no_gradient_and_keeps_its_value():
    """``FitConfig.scale_lag_s``: the stages give the held scale lag no gradient (the other
    nozzle constants still get theirs), so it stays at the value ``with_scale_lag`` set."""
    from physics.nozzle import nozzle_cell_physical

    arrays = _synthetic_arrays([Liquid(*(jnp.asarray(v, jnp.float32) for v in (5.0, 3.0, 0.5, 1.1, 0.0, 2.0)))])
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM)
    params = params.replace(nozzle=gf.with_scale_lag(params.nozzle, 0.25))
    assert float(nozzle_cell_physical(params.nozzle).scale_lag_s) == pytest.approx(0.25, rel=1e-5)
    batch = gf.Batch.of(arrays, norm)
    table = jnp.asarray(gf._initial_raw()[None], jnp.float32)
    idx = jnp.arange(batch.size)
    grads = {}
    for held in (False, True):
        grad = jax.jit(jax.grad(gf.stage_loss(physics, 0.3, fixed_scale_lag=held), has_aux=True))
        (_, g_model), _ = grad((table, params), batch, idx, gf.Stage.for_system_identification())
        grads[held] = g_model.nozzle
    assert float(jnp.abs(grads[False].scale_lag)) > 0.0
    assert float(grads[True].scale_lag) == 0.0
    assert float(jnp.abs(grads[True].gripper_lag)) > 0.0


def test_known_densities_and_viscometer_readings_pull_the_identified_liquid():
    """The labels of a train liquid (DATA_FORMAT §1: its known density, its viscometer
    reading) cost nothing at their values, grow with the miss, and their gradient moves the
    raw parameters towards them."""
    truth = Liquid(*(jnp.asarray(v, jnp.float32) for v in (5.0, 3.0, 0.5, 1.1, 0.0, 2.0)))
    arrays = _synthetic_arrays([truth])
    arrays = dataclasses.replace(arrays, viscosity_cp=np.full(3, float(truth.apparent_viscosity_pa_s(10.0)) * 1e3))
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    b = gf.Batch.of(arrays, norm)
    right = jnp.asarray(np.tile(gf.sauce_raw(5.0, 3.0, 0.5, 1.1), (3, 1)), jnp.float32)
    heavy = jnp.asarray(np.tile(gf.sauce_raw(5.0, 3.0, 0.5, 1.1 * 1.06), (3, 1)), jnp.float32)
    assert np.all(np.asarray(gf.density_loss(physics, right, b)) < 0.02)
    np.testing.assert_allclose(
        np.asarray(gf.density_loss(physics, heavy, b)), np.log(1.06) / gf.DENSITY_SCALE, rtol=0.01
    )
    assert np.all(np.asarray(gf.viscometer_loss(physics, right, b)) < 0.02)
    grad = jax.grad(lambda r: gf.density_loss(physics, r, b).sum())(heavy)
    density_column = [f.name for f in dataclasses.fields(gf.LiquidRaw)].index("density")
    assert np.all(np.asarray(grad)[:, density_column] > 0)  # descent lowers the density
    without = gf.Batch.of(dataclasses.replace(arrays, density_g_ml=np.full(3, np.nan)), norm)
    assert np.all(np.asarray(gf.density_loss(physics, heavy, without)) == 0.0)


def test_the_compiled_loss_does_not_depend_on_the_normaliser():
    """Fits with other feature normalisers (an ensemble's members, another dataset of the
    same cell) lower the loss to the same program, so JAX compiles it once: the std is data
    of the batch, not a constant folded into the program."""
    arrays = _synthetic_arrays([Liquid(*(jnp.asarray(v, jnp.float32) for v in (5.0, 3.0, 0.5, 1.1, 0.0, 2.0)))])
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM)
    table = jnp.asarray(gf._initial_raw()[None], jnp.float32)
    texts = []
    for norm in (Normaliser.fit(arrays.feature), Normaliser.fit(arrays.feature[:2])):
        physics = gf.Physics(GEOM, norm)
        batch = gf.Batch.of(arrays, norm)
        assert np.allclose(batch.feature_std, norm.std[None], rtol=1e-6)
        lowered = jax.jit(gf.stage_loss(physics, 0.3)).lower(
            (table, params), batch, jnp.arange(batch.size), gf.Stage.for_system_identification()
        )
        texts.append(lowered.as_text())
    assert texts[0] == texts[1]


@pytest.mark.slow
def test_a_fit_traces_the_shared_step_once(monkeypatch, request):
    """Stages 1 and 3 of a whole fit run one compiled step, also when the end-to-end
    stage has fewer trials than a minibatch (held-out liquid, small dataset); another fit of
    the same cell (an ensemble's member, with its own normaliser) runs that step too."""
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    truth = [
        Liquid(f(ty), f(k), f(0.6), f(1.1), f(0.0), f(2.0))
        for ty, k in ((0.01, 0.01), (1.0, 0.5), (5.0, 3.0), (20.0, 8.0))
    ]
    arrays = _synthetic_arrays(truth)
    traces = {"n": 0}
    original = gf.stage_loss

    def counting_stage_loss(*args, **kwargs):
        loss = original(*args, **kwargs)

        def counted(*a):
            traces["n"] += 1
            return loss(*a)

        return counted

    monkeypatch.setattr(gf, "stage_loss", counting_stage_loss)
    # A fresh process's programs (another test may have built this cell's), and none built
    # with the counting loss left behind for the tests after this one.
    for builder in (gf.stage_trainer, gf.encoder_trainer):
        builder.cache_clear()
        request.addfinalizer(builder.cache_clear)
    cfg = dataclasses.replace(FAST, sysid_steps=5, encoder_steps=5, finetune_steps=5, eval_every=2)
    # Two members fitted at once in threads, as fit.train fits an ensemble: the step is built
    # and traced once for both (fit.greybox_fit.shared_program), not once per thread, and
    # each member is bit for bit its seed's fit alone (below).
    together = side_by_side(lambda seed: gf.fit_greybox(arrays, GEOM, dataclasses.replace(cfg, seed=seed)), [0, 1], 2)
    assert traces["n"] == 1
    # The encoder's step (stage 2) too: one program, compiled once for both members.
    assert gf.encoder_trainer(cfg.encoder_weight_decay)[1]._cache_size() == 1
    result = gf.fit_greybox(arrays, GEOM, cfg)
    for a, b in zip(jax.tree_util.tree_leaves(together[0].params), jax.tree_util.tree_leaves(result.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert together[0].holdout == result.holdout and together[1].holdout != result.holdout
    assert result.holdout and len(result.log["end_to_end"]) > 0
    assert set(result.sysid) == set(arrays.liquids) and result.fit_seconds > 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.holdout = []  # type: ignore[misc]
    assert traces["n"] == 1
    # The encoder's error on the held-out liquid (FitConfig.predictive_samples' spread): a
    # second moment, symmetric and positive semi-definite, of a miss that is not zero.
    err = result.encoder_error
    assert err is not None and err.shape == (5, 5)
    np.testing.assert_allclose(err, err.T, atol=1e-9)
    assert np.trace(err) > 0 and np.all(np.linalg.eigvalsh(err) > -1e-9 * np.trace(err))
    # An ensemble member that shares the first fit's system identification: no stage 1 of
    # its own (it starts from the same liquids and cells), its own networks.
    assert result.identified is not None
    again = gf.fit_greybox(arrays, GEOM, dataclasses.replace(cfg, seed=1), result.identified)
    assert traces["n"] == 1  # not traced, nor compiled, again
    assert again.log["system_identification"] is result.log["system_identification"]
    assert again.identified is not None
    np.testing.assert_array_equal(np.asarray(again.identified.raw), np.asarray(result.identified.raw))
    enc = [jax.tree_util.tree_leaves(r.params.encoder) for r in (result, again)]
    assert any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(*enc))


def _synthetic_arrays(truth: list[Liquid]) -> TrialArrays:
    """Noise-free curves and features from the grey-box physics itself, at known
    parameters, for 3 fills of each liquid."""
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM)
    physics = gf.Physics(GEOM, Normaliser(np.zeros(FEATURE_DIM), np.ones(FEATURE_DIM)))
    t = explore_grid_s()
    angle = np.where(t < 1.0, np.pi / 2 * (10 * t**3 - 15 * t**4 + 6 * t**5), np.pi / 2)
    rows = []
    for li, liq in enumerate(truth):
        for fill in (180.0, 320.0, 460.0):
            l_fill = dataclasses.replace(liq, fill_ml=jnp.asarray(fill))
            q, lam, scale_flow = physics.curves_and_scale_flow(params, l_fill)
            volume = nozzle.measured_volume_ml(scale_flow, VOLUME_T_S)
            mass = float(liq.density_g_ml) * fill
            feat = physics.feature(params, l_fill, jnp.asarray(angle), jnp.asarray(DEFAULT_BOTTLE.mass_empty_g + mass))
            rows.append((li, np.asarray(q), np.asarray(lam), np.asarray(feat), mass, fill, np.asarray(volume)))
    n = len(rows)
    return TrialArrays(
        ids=[f"s{i}" for i in range(n)],
        liquid_names=[f"liq{r[0]}" for r in rows],
        liquid_index=np.array([r[0] for r in rows]),
        liquids=[f"liq{i}" for i in range(len(truth))],
        feature=np.array([r[3] for r in rows]),
        liquid_mass_g=np.array([r[4] for r in rows]),
        flow_ml_s=np.array([r[1] for r in rows]),
        stacking_ml_cm=np.array([r[2] for r in rows]),
        has_stacking=np.ones(n, bool),
        angle_rad=np.tile(angle, (n, 1)),
        torque_nm=np.zeros((n, t.size)),
        fill_ml=np.array([r[5] for r in rows]),
        density_g_ml=np.array([float(truth[r[0]].density_g_ml) for r in rows]),
        viscosity_cp=np.full(n, np.nan),
        volume_ml=np.array([r[6] for r in rows]),
    )


def test_scale_volumes_cost_nothing_at_the_liquid_and_see_the_residuals_correction():
    """The scale-volume loss (FitConfig.volume_weight) is ~0 at the liquid whose squeezes
    made the volumes, grows for a thicker one, is not computed unless asked, and counts the
    volume a residual flow correction adds: the knot matrix is the volume of the correction
    interpolated between the knots and summed as the physics sums its flow."""
    truth = Liquid(*(jnp.asarray(v, jnp.float32) for v in (5.0, 3.0, 0.5, 1.1, 0.0, 2.0)))
    arrays = _synthetic_arrays([truth])
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    b = gf.Batch.of(arrays, norm)
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM)
    right = jnp.asarray(np.tile(gf.sauce_raw(5.0, 3.0, 0.5, 1.1), (3, 1)), jnp.float32)
    thick = jnp.asarray(np.tile(gf.sauce_raw(5.0, 9.0, 0.5, 1.1), (3, 1)), jnp.float32)
    assert np.all(np.asarray(gf._trial_losses(physics, params, right, b, with_volume=True)[4]) < 0.01)
    assert np.all(np.asarray(gf._trial_losses(physics, params, thick, b, with_volume=True)[4]) > 1.0)
    assert np.all(np.asarray(gf._trial_losses(physics, params, thick, b)[4]) == 0.0)

    correction = np.random.default_rng(0).normal(size=FLOW_T_S.size)
    grid = nozzle.time_grid(GEOM)
    summed = nozzle.measured_volume_ml(jnp.asarray(np.interp(grid, FLOW_T_S, correction)), VOLUME_T_S)
    np.testing.assert_allclose(gf.knot_volume_matrix() @ correction, np.asarray(summed), rtol=1e-5, atol=1e-6)


def test_stream_excess_reads_a_stacking_label_as_its_middles_curve_plus_the_excess_over_its_length():
    """A stream's label is its whole volume over its 10 cm (FitConfig.stream_excess): with a
    liquid's labels its physics curve plus 0.8 ml / 10 cm, the table's excess column at
    0.8 ml costs nothing on stacking and at 0 ml (its start) costs what a table without the
    column does; its gradient moves the excess towards the labels'. The flow loss does not
    see it."""
    truth = Liquid(*(jnp.asarray(v, jnp.float32) for v in (5.0, 3.0, 0.5, 1.1, 0.0, 2.0)))
    arrays = _synthetic_arrays([truth])
    arrays = dataclasses.replace(arrays, stacking_ml_cm=arrays.stacking_ml_cm + 0.8 / gf.STREAM_LENGTH_CM)
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    b = gf.Batch.of(arrays, norm)
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM)
    raw = jnp.asarray(gf.sauce_raw(5.0, 3.0, 0.5, 1.1, 2.0)[None], jnp.float32)
    plain = gf.with_stream_excess(raw)
    assert float(gf.stream_excess_ml(plain[0, -1])) == pytest.approx(0.0, abs=1e-6)
    lo, hi = gf.STREAM_EXCESS_ML
    at_label = plain.at[0, -1].set(float(np.log((0.8 - lo) / (hi - 0.8))))  # sigmoid⁻¹
    np.testing.assert_allclose(gf.split_table(at_label)[1], [0.08], rtol=1e-5)
    np.testing.assert_array_equal(gf.split_table(raw)[1], [0.0])

    loss = gf.stage_loss(physics, 0.3)
    stage = gf.Stage.for_system_identification()
    idx = jnp.arange(b.size)
    parts = {name: loss((t, params), b, idx, stage)[1] for name, t in (("5", raw), ("0", plain), ("0.8", at_label))}
    assert float(parts["0.8"]["stack"]) < 1e-3 < float(parts["0"]["stack"])
    assert float(parts["0"]["stack"]) == pytest.approx(float(parts["5"]["stack"]), rel=1e-6)
    assert float(parts["0.8"]["flow"]) == pytest.approx(float(parts["5"]["flow"]), rel=1e-6)
    (g_table, _), _ = jax.grad(loss, has_aux=True)((plain, params), b, idx, stage)
    assert float(g_table[0, -1]) < 0.0  # more excess lowers the loss


def test_system_identification_reads_the_streams_excess_from_the_labels():
    """Two liquids whose stacking labels carry 0.6 ml of excess over a 10 cm stream: system
    identification with the excess column (FitConfig.stream_excess) reads about that much,
    and the identified curves then sit nearer the labels' middle (the physics' own curve)
    than those identified without it."""
    truths = [
        Liquid(*(jnp.asarray(v, jnp.float32) for v in (5.0, 3.0, 0.5, 1.1, 0.0, 2.0))),
        Liquid(*(jnp.asarray(v, jnp.float32) for v in (40.0, 20.0, 0.4, 1.25, 0.0, 3.0))),
    ]
    arrays = _synthetic_arrays(truths)
    middle = arrays.stacking_ml_cm
    arrays = dataclasses.replace(arrays, stacking_ml_cm=middle + 0.6 / gf.STREAM_LENGTH_CM)
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    full = gf.Batch.of(arrays, norm)
    miss = {}
    for excess in (False, True):
        cfg = dataclasses.replace(FAST, sysid_steps=300, stream_excess=excess)
        params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM)
        table, params, _ = gf.system_identification(physics, full, 2, params, cfg)
        raw, offset = gf.split_table(table)
        liquid = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(raw[full.liquid_index], full.mass_g, GEOM)
        _, lam = jax.vmap(physics.curves, (None, 0))(params, liquid)
        miss[excess] = float(np.mean(np.abs(np.asarray(lam) - middle)))
        if excess:
            np.testing.assert_allclose(np.asarray(offset) * gf.STREAM_LENGTH_CM, 0.6, atol=0.2)
    assert miss[True] < 0.5 * miss[False], miss


def test_spline_observation_reads_the_models_flow_as_the_labels_were_read():
    """Labels made as the cell's are (the model's own scale flow summed into a 5 Hz mass
    record, 2 s past the squeeze, and differentiated by ka.curves' smoothing spline): read
    through each trial's operator (FitConfig.spline_observation) the model at its own
    liquid costs nothing, read at the knots it pays for the spline's blur."""
    truth = Liquid(*(jnp.asarray(v, jnp.float32) for v in (5.0, 3.0, 0.5, 1.1, 0.0, 2.0)))
    arrays = _synthetic_arrays([truth])
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM)
    grid = nozzle.time_grid(GEOM)
    t = np.arange(0.07, GEOM.duration_s + 2.0, 0.2)
    labels, ops = [], []
    for fill in (180.0, 320.0, 460.0):  # _synthetic_arrays' fills
        _, _, scale_flow = physics.curves_and_scale_flow(params, dataclasses.replace(truth, fill_ml=jnp.asarray(fill)))
        mass = 1.1 * np.interp(t, grid, np.cumsum(np.asarray(scale_flow, float)) * nozzle.DT_S)
        labels.append(measured_flow_curve(t, mass, 1.1))
        ops.append(flow_grid_operator(t, mass, grid))
    spline = dataclasses.replace(arrays, flow_ml_s=np.array(labels), flow_operator=np.array(ops, np.float32))
    right = jnp.asarray(np.tile(gf.sauce_raw(5.0, 3.0, 0.5, 1.1), (3, 1)), jnp.float32)
    through = np.asarray(gf._trial_losses(physics, params, right, gf.Batch.of(spline, norm, through_spline=True))[0])
    point = np.asarray(gf._trial_losses(physics, params, right, gf.Batch.of(spline, norm))[0])
    assert np.all(through < 1e-3), through
    assert np.all(point > 20.0 * through), (point, through)
    with pytest.raises(ValueError, match="with_flow_operators"):
        gf.Batch.of(arrays, norm, through_spline=True)


@pytest.mark.slow
def test_system_identification_recovers_a_known_liquid():
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    truth = [
        Liquid(f(8.0), f(12.0), f(0.4), f(1.10), f(0.0), f(1.5)),
        Liquid(f(1e-2), f(0.3), f(1.0), f(1.30), f(0.0), f(2.0)),
    ]
    arrays = _synthetic_arrays(truth)
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    params = greybox.init_params(jax.random.PRNGKey(1), FEATURE_DIM)
    cfg = dataclasses.replace(FAST, sysid_steps=500, sysid_lr=0.05)
    raw, _, log = gf.system_identification(physics, gf.Batch.of(arrays, norm), 2, params, cfg, fit_cells=False)
    assert log[-1]["loss"] < 0.1 * log[0]["loss"]
    found = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(raw, jnp.asarray([300.0, 300.0]), GEOM)
    for i, liq in enumerate(truth):
        # The curves fix the apparent viscosity over the nozzle's shear rates (4Q/(pi R³)
        # ~ 30–300 1/s): 20 % after 500 steps on noise-free data (4 % seen; after 300
        # steps, with the circular-cap regime of the stacking law, up to 22 %). The density (and so the
        # fill = mass / density) shows only through the lever of the liquid's centre of
        # mass, which a runny liquid loses once it has re-levelled: 8 % (the issue asks
        # the fill within 10 %).
        for rate in (30.0, 300.0):
            got = float(found.apparent_viscosity_pa_s(rate)[i])
            assert got == pytest.approx(float(liq.apparent_viscosity_pa_s(rate)), rel=0.2), (i, rate)
        assert float(found.density_g_ml[i]) == pytest.approx(float(liq.density_g_ml), rel=0.08)


@pytest.mark.slow
def test_reduced_fit_learns_and_round_trips(mini_dataset, tmp_path):
    """A reduced fit of two members (``--ensemble 2``: the first is the plain ``--fast`` fit,
    MODEL_DIR itself): it learns, round-trips, predicts through fit.predict, and the ensemble
    is its members' mean (:func:`_check_ensemble`)."""
    from fit.train import main, parse_args

    out = tmp_path / "model"
    assert main(parse_args(["--data", str(mini_dataset), "--out", str(out), "--fast", "--ensemble", "2"])) == 0
    log = json.loads((out / "training_log.json").read_text())
    sysid = log["system_identification"]
    # System identification starts from the best candidate of the start grid, so it
    # starts lower than from one fixed guess; it still has to nearly halve its loss, and
    # the end-to-end stage has to cut its flow loss well below where it started.
    assert sysid[-1]["loss"] < 0.6 * sysid[0]["loss"]
    e2e = log["end_to_end"]
    assert e2e[-1]["flow"] < 0.5 * e2e[0]["flow"]
    model = load_model(out)
    ds = load_dataset(mini_dataset)
    trial = next(iter(ds.trials.values()))
    a = model.predict(trial)
    b = load_model(out).predict(trial)
    np.testing.assert_array_equal(a.flow_ml_s, b.flow_ml_s)
    np.testing.assert_array_equal(a.stacking_ml_cm, b.stacking_ml_cm)
    assert a.flow_ml_s.shape == (18,) and a.stacking_ml_cm.shape == (10,)
    assert np.all(np.diff(a.stacking_ml_cm) > 0)  # wider lines need more sauce
    assert set(json.loads((out / "sysid.json").read_text())) == {"ketchup", "honey_bbq"}

    # fit.predict writes ka.predictions/1 for every trial.
    from fit.predict import main as predict_main
    from fit.predict import parse_args as predict_args

    pred_path = tmp_path / "pred.json"
    assert predict_main(predict_args(["--model", str(out), "--data", str(mini_dataset), "--out", str(pred_path)])) == 0
    doc = json.loads(pred_path.read_text())
    assert doc["format"] == "ka.predictions/1"
    assert doc["flow_t_s"] == FLOW_T_S.tolist() and len(doc["stacking_thickness_mm"]) == 10
    assert set(doc["trials"]) == set(ds.trials)
    entry = doc["trials"][trial.id]
    assert len(entry["flow_ml_s"]) == 18 and len(entry["stacking_volume_per_length_ml_cm"]) == 10
    assert set(entry["properties"]) == {
        "viscosity_cp_at_10_per_s",
        "yield_stress_pa",
        "consistency_pa_sn",
        "flow_index",
        "fill_ml",
        "density_g_ml",
    }
    assert entry["flow_ml_s"] == pytest.approx(a.flow_ml_s.tolist(), rel=1e-5)
    assert "encoder only" in doc["model"]
    # With --refine the output says so, and every estimate is still a finite number.
    refined_path = tmp_path / "refined.json"
    assert (
        predict_main(
            predict_args(["--model", str(out), "--data", str(mini_dataset), "--out", str(refined_path), "--refine"])
        )
        == 0
    )
    refined = json.loads(refined_path.read_text())
    assert "test-time refinement" in refined["model"]
    assert all(np.isfinite(v) for t in refined["trials"].values() for v in t["properties"].values())
    _check_ensemble(out, model, ds)


def test_missing_or_corrupt_model_dir(tmp_path):
    with pytest.raises(ModelError, match="no such model directory"):
        load_model(tmp_path / "nope")
    d = tmp_path / "m"
    d.mkdir()
    with pytest.raises(ModelError, match="missing config.json"):
        load_model(d)
    (d / "config.json").write_text("{not json")
    (d / "params.msgpack").write_bytes(b"\x00")
    with pytest.raises(ModelError, match="config.json: unreadable"):
        load_model(d)
    config = {
        "format": "ka.model/1",
        "method": "greybox",
        "version": package_version(),
        "seed": 0,
        "normaliser": {"mean": [0.0] * 33, "std": [1.0] * 33},
        "bottle": json.loads(DEFAULT_BOTTLE.to_json()),
        "squeeze_profile": json.loads(DEFAULT_SQUEEZE.to_json()),
    }
    (d / "config.json").write_text(json.dumps(config))
    with pytest.raises(ModelError, match="corrupt model"):
        load_model(d)
    # A model of an older version whose parameters no longer fit says so.
    (d / "config.json").write_text(json.dumps({**config, "version": "0.0.1"}))
    with pytest.raises(ModelError, match=r"trained with kitchen-artist 0\.0\.1.*train it again"):
        load_model(d)


def test_train_cli_errors_write_nothing(tmp_path, capsys):
    from fit.train import main, parse_args

    assert main(parse_args(["--data", str(tmp_path / "missing.h5"), "--out", str(tmp_path / "m")])) == 2
    assert "file not found" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()
    assert (
        main(parse_args(["--data", str(tmp_path / "missing.h5"), "--out", str(tmp_path / "m"), "--method", "wf"])) == 2
    )
    assert "file not found" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


@pytest.mark.slow
def test_refinement_fits_the_exploration_better_than_the_encoder():
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    truth = [Liquid(f(8.0), f(12.0), f(0.4), f(1.10), f(0.0), f(1.5))]
    arrays = _synthetic_arrays(truth)
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    # An encoder that knows nothing: every trial starts at a middling sauce.
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM, jnp.asarray(gf._initial_raw(), jnp.float32))
    params = params.replace(encoder=jax.tree_util.tree_map(jnp.zeros_like, params.encoder))
    b = gf.Batch.of(arrays, norm)
    std = b.feature_std[0]

    def recon(raw):
        liquid = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(raw, b.mass_g, GEOM)
        feat = jax.vmap(physics.feature, (None, 0, 0, 0))(params, liquid, b.angle, b.feature[:, -1])
        return float(jnp.mean(jnp.abs(feat - b.feature) / b.feature_std))

    before = recon(jax.vmap(lambda x: greybox.encode(params, x))(b.x))
    after = recon(
        gf.refine_liquids(params, physics, b.x, b.mass_g, b.angle, b.feature, std, steps=150, prior_weight=0.01)
    )
    assert after < 0.5 * before
    # A second call with the same cell, setting and shapes (new parameter values) reuses
    # the compiled refinement instead of tracing it again.
    refiner = gf._refiner(physics, 150, 0.05, 0.01, 0.0)
    compiled = refiner._cache_size()
    moved = params.replace(encoder_bias=params.encoder_bias + 0.1)
    gf.refine_liquids(moved, physics, b.x, b.mass_g, b.angle, b.feature, std, steps=150, prior_weight=0.01)
    assert refiner._cache_size() == compiled == 1


@pytest.mark.slow
def test_fits_a_dataset_from_another_source(mini_dataset, tmp_path):
    """Another cell's recording: explorations at 500 Hz ending at 10.6 s, the scale at
    10 Hz, a different bottle and profile in the attributes. It must fit and predict with
    no code change, and the model must carry that bottle and profile."""
    from fit.predict import main as predict_main
    from fit.predict import parse_args as predict_args
    from fit.train import main as train_main
    from fit.train import parse_args as train_args
    from ka.config import Bottle, SqueezeProfile
    from ka.dataset import save_dataset
    from ka.dataset_records import Dataset, Exploration, Squeeze

    ds = load_dataset(mini_dataset)
    trials = {}
    for tid, t in ds.trials.items():
        keep = (np.arange(t.explore.t_s.size) % 2 == 0) & (t.explore.t_s <= 10.6)
        e = Exploration(t.explore.t_s[keep], t.explore.angle_rad[keep], t.explore.torque_nm[keep])
        sq = t.squeeze
        scale_t = np.arange(0.05, sq.scale_t_s[-1], 0.1)
        s = Squeeze(sq.t_s, sq.gripper_mm, sq.wrist_force_n, scale_t, np.interp(scale_t, sq.scale_t_s, sq.scale_mass_g))
        trials[tid] = dataclasses.replace(t, explore=e, squeeze=s)
    other = Dataset(
        bottle=Bottle(45.0, 600.0, 64.0, 195.0, 3.0),
        squeeze_profile=SqueezeProfile((0.0, 2.5, 17.0), (66.0, 52.0, 48.0)),
        source="another simulator",
        liquids=ds.liquids,
        trials=trials,
    )
    path = tmp_path / "other.h5"
    save_dataset(other, path)
    out = tmp_path / "model"
    assert train_main(train_args(["--data", str(path), "--out", str(out), "--fast"])) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["bottle"]["inner_diameter_mm"] == 64.0
    assert config["squeeze_profile"]["t_s"] == [0.0, 2.5, 17.0]
    pred = tmp_path / "pred.json"
    assert predict_main(predict_args(["--model", str(out), "--data", str(path), "--out", str(pred)])) == 0
    doc = json.loads(pred.read_text())
    assert all(np.all(np.isfinite(v["flow_ml_s"])) for v in doc["trials"].values())
    # The model is tied to its cell: the original dataset (other bottle) is refused.
    assert (
        predict_main(
            predict_args(["--model", str(out), "--data", str(mini_dataset), "--out", str(tmp_path / "refused.json")])
        )
        == 2
    )
    assert not (tmp_path / "refused.json").exists()


def test_stacking_loss_ignores_extrapolated_widths():
    from fit.data import labelled_widths
    from ka.curves import STACKING_WIDTHS_MM
    from ka.dataset_records import Liquid as DatasetLiquid
    from ka.dataset_records import Stacking

    # Streams labelled 7–14 mm: 5 mm and the widths past 14 mm are the curve's straight-line guess.
    st = Stacking(volume_per_length_ml_cm=np.array([0.1, 0.2, 0.3, 0.4]), thickness_mm=np.array([7.0, 9.0, 12.0, 14.0]))
    liquid = DatasetLiquid(name="x", split="train", density_g_ml=1.0, viscosity_cp=100.0, stacking=st)
    inside = labelled_widths(liquid)
    np.testing.assert_array_equal(inside, (STACKING_WIDTHS_MM >= 7.0) & (STACKING_WIDTHS_MM <= 14.0))
    lam = jnp.zeros(10)
    target = jnp.where(jnp.asarray(inside), 0.02, 5.0)  # wildly off outside the labels
    _, stack = gf._curve_losses(
        jnp.zeros(18), lam, jnp.zeros(18), jnp.ones(18), target, jnp.asarray(1.0), jnp.asarray(inside, jnp.float32)
    )
    assert float(stack) == pytest.approx(0.02 / gf.STACKING_SCALE_ML_CM)


def test_early_flow_knots_weigh_more_in_the_flow_loss():
    """The knot weights keep a mean of 1 (the loss scale is unchanged) and give the rapid
    close's knots ``early_flow_weight`` times the others' weight."""
    w = gf.flow_knot_weights(3.0)
    early = (FLOW_T_S >= 1.0) & (FLOW_T_S <= 3.0)
    assert w.mean() == pytest.approx(1.0)
    assert np.allclose(w[early] / w[~early][0], 3.0) and np.allclose(w[~early], w[~early][0])
    np.testing.assert_array_equal(gf.flow_knot_weights(1.0), np.ones(18, np.float32))
    miss_early = jnp.where(jnp.asarray(early), 0.1, 0.0)  # off by 0.1 ml/s on the early knots only
    flow, _ = gf._curve_losses(
        miss_early, jnp.ones(10), jnp.zeros(18), jnp.asarray(w), jnp.ones(10), jnp.asarray(0.0), jnp.ones(10)
    )
    assert float(flow) == pytest.approx(float(np.mean(w * np.where(early, 0.1, 0.0))) / gf.FLOW_SCALE_ML_S, rel=1e-6)


def test_each_liquid_starts_from_the_candidate_that_explains_it():
    """A water-like liquid starts runny and a paste thick: from one middling start the
    gradient cannot reach a sloshing liquid (an overdamped slosh has no gradient towards
    the peak it should show)."""
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    truth = [
        Liquid(f(1e-2), f(2e-3), f(0.6), f(1.0), f(0.0), f(2.0)),  # water-like
        Liquid(f(30.0), f(10.0), f(0.6), f(1.1), f(0.0), f(2.0)),
    ]  # a paste
    arrays = _synthetic_arrays(truth)
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM)
    raw = gf.initial_raw_per_liquid(physics, gf.Batch.of(arrays, norm), 2, params, feature_weight=0.3)
    start = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(raw, jnp.asarray([300.0, 300.0]), GEOM)
    consistency = np.asarray(start.consistency_pa_sn)
    assert consistency[0] == pytest.approx(2e-3, rel=1e-3)
    assert consistency[1] == pytest.approx(10.0, rel=1e-3)
    assert float(start.yield_stress_pa[1]) == pytest.approx(30.0, rel=1e-3)


def test_the_start_grid_can_try_several_flow_indices():
    """``FitConfig.start_flow_indices``: with 0.3, 0.6 and 1.0 in the start grid, a strongly
    shear-thinning liquid and a Newtonian one of the same consistency each start at their
    own flow index; with the default grid both start at 0.6."""
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    truth = [Liquid(f(1.0), f(1.0), f(n), f(1.1), f(0.0), f(2.0)) for n in (0.3, 1.0)]
    arrays = _synthetic_arrays(truth)
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM)
    assert gf.start_candidates((0.3, 0.6, 1.0)).shape == (3 * len(gf.start_candidates()), 5)
    batch = gf.Batch.of(arrays, norm)
    for indices, expected in (((0.3, 0.6, 1.0), [0.3, 1.0]), (gf.START_FLOW_INDEX, [0.6, 0.6])):
        raw = gf.initial_raw_per_liquid(physics, batch, 2, params, 0.3, indices)
        start = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(raw, jnp.asarray([300.0, 300.0]), GEOM)
        np.testing.assert_allclose(np.asarray(start.flow_index), expected, rtol=1e-4)
    assert gf.FitConfig().start_flow_indices == gf.START_FLOW_INDEX


def test_start_candidates_moved_to_a_viscometer_reading_have_its_viscosity():
    """``at_viscosity``: every candidate keeps its flow index and has the reading's viscosity
    at 10 1/s; a yield stress that alone would exceed it is lowered."""
    from physics.params import bounds_of

    grid = gf.start_candidates((0.3, 0.6, 1.0))
    b = bounds_of(Liquid)
    for reading_cp in (1.0, 450.0, 20_000.0):
        moved = gf.at_viscosity(grid, reading_cp)
        tau_y = np.asarray(b["yield_stress_pa"].to_physical(moved[:, 0]))
        k = np.asarray(b["consistency_pa_sn"].to_physical(moved[:, 1]))
        n = np.asarray(b["flow_index"].to_physical(moved[:, 2]))
        np.testing.assert_allclose(n, np.asarray(b["flow_index"].to_physical(grid[:, 2])), rtol=1e-9)
        np.testing.assert_allclose((tau_y / 10.0 + k * 10.0 ** (n - 1.0)) * 1000.0, reading_cp, rtol=1e-3)
        assert np.all(tau_y / 10.0 <= 0.9 * reading_cp / 1000.0 + 1e-12)


def test_holdout_keeps_a_liquid_with_stacking_data_out_when_there_are_two():
    liquids = [f"l{i:02d}" for i in range(20)]
    for seed in range(10):
        plain = gf.holdout_split(liquids, 0.15, seed)
        assert len(plain) == 3 and set(plain) <= set(liquids)
        for stacking in (["l00", "l01"], liquids[10:]):
            held = gf.holdout_split(liquids, 0.15, seed, stacking)
            assert len(set(held)) == 3 and set(held) & set(stacking)
            assert set(stacking) - set(held)  # one stays in training
    assert gf.holdout_split(liquids, 0.15, 0, ["l05"]) == gf.holdout_split(liquids, 0.15, 0)


@pytest.mark.slow
def test_calibration_on_one_squeeze_recovers_a_known_sauce():
    """Issue 15 §1: from one trial's exploration and flow curve, calibration finds a sauce
    the encoder knows nothing of (every trial starts at a middling sauce), well enough to
    predict its flow at another fill — which the exploration alone does not."""
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    truth = Liquid(f(8.0), f(12.0), f(0.4), f(1.10), f(0.0), f(1.5))
    arrays = _synthetic_arrays([truth])  # fills 180, 320, 460 ml
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(GEOM, norm)
    params = greybox.init_params(jax.random.PRNGKey(0), FEATURE_DIM, jnp.asarray(gf._initial_raw(), jnp.float32))
    params = params.replace(encoder=jax.tree_util.tree_map(jnp.zeros_like, params.encoder))
    b = gf.Batch.of(arrays, norm)
    one = jnp.asarray([1])  # calibrate on the 320 ml trial only
    cal = b.take(one)

    def calibrate(feature=cal.feature, flow=cal.flow, density_g_ml=None):
        """The 320 ml trial calibrated (400 steps every time: one compiled program)."""
        return gf.calibrate_liquids(
            params,
            physics,
            cal.x,
            cal.mass_g,
            cal.angle,
            feature,
            flow,
            cal.feature_std[0],
            steps=400,
            density_g_ml=density_g_ml,
        )

    raw = calibrate()
    refined = gf.refine_liquids(
        params, physics, cal.x, cal.mass_g, cal.angle, cal.feature, cal.feature_std[0], steps=400
    )
    found = greybox.raw_to_liquid(raw[0], cal.mass_g[0], GEOM)
    # One squeeze fixes the apparent viscosity in the middle of the nozzle's shear rates
    # (5 % seen at 100 1/s); the flow index trades against the consistency along the
    # squeeze's narrow range of rates (30 % seen at 30 1/s), so only the middle is asserted.
    got = float(found.apparent_viscosity_pa_s(100.0))
    assert got == pytest.approx(float(truth.apparent_viscosity_pa_s(100.0)), rel=0.15)

    def flow_error_at(raw5, i):  # mean |flow - truth| at trial i's fill, ml/s
        liquid = greybox.raw_to_liquid(raw5, b.mass_g[i], GEOM)
        q, _ = physics.curves(params, liquid)
        return float(jnp.mean(jnp.abs(q - b.flow[i])))

    for other in (0, 2):  # 180 and 460 ml: fills the calibration never saw
        assert flow_error_at(raw[0], other) < 0.05  # 0.027, 0.041 seen; refined 0.11, 0.23
        assert flow_error_at(raw[0], other) < 0.4 * flow_error_at(refined[0], other)
    # With the density its flow was measured with, the calibrated sauce has that density (and
    # so the fill that the weighed mass and it give) and calibrates the rest as well; a NaN
    # density is free, as without one.
    pinned = calibrate(density_g_ml=np.array([1.10]))
    held = greybox.raw_to_liquid(pinned[0], cal.mass_g[0], GEOM)
    assert float(held.density_g_ml) == pytest.approx(1.10, rel=1e-5)
    assert float(held.fill_ml) == pytest.approx(320.0, rel=1e-4)
    assert float(found.density_g_ml) != pytest.approx(1.10, rel=1e-3)  # free, it went elsewhere
    for other in (0, 2):
        assert flow_error_at(pinned[0], other) < 0.05
    free = calibrate(density_g_ml=np.array([np.nan]))
    np.testing.assert_array_equal(np.asarray(free), np.asarray(raw))
    # A measured curve with unmeasured (NaN) knots calibrates on the others.
    gaps = cal.flow.at[:, ::3].set(jnp.nan)
    raw_gaps = calibrate(flow=gaps)
    assert np.all(np.isfinite(np.asarray(raw_gaps)))
    assert flow_error_at(raw_gaps[0], 0) < 0.05
    # A calibration whose loss cannot be computed (an exploration feature that is NaN) keeps
    # the last parameters it could score, the encoder's, instead of returning NaN.
    poisoned = calibrate(feature=cal.feature.at[:, 0].set(jnp.nan))
    encoded = jax.vmap(greybox.encode, (None, 0))(params, cal.x)
    np.testing.assert_allclose(np.asarray(poisoned), np.asarray(encoded), rtol=1e-5, atol=1e-6)


def _check_ensemble(out, model, ds) -> None:
    """``fit.train --ensemble 2``'s MODEL_DIR ``out``: two fits with seeds 0 and 1 (the second
    under members/1/, itself a loadable model); the ensemble's curves and calibrated curves
    are its members' means; a damaged member is refused by name; bad K is refused."""
    from fit.model import EnsembleModel, GreyBoxModel
    from fit.train import parse_args

    assert isinstance(model, EnsembleModel) and len(model.members) == 2
    assert "ensemble of 2" in model.description
    alone = load_model(out / "members" / "1")
    assert isinstance(alone, GreyBoxModel) and alone.config.seed == 1 and model.members[0].config.seed == 0
    trials = list(ds.trials.values())
    ens = model.predict(trials[0])
    first, second = (m.predict(trials[0]) for m in model.members)
    assert not np.allclose(first.flow_ml_s, second.flow_ml_s)  # two different fits
    np.testing.assert_allclose(second.flow_ml_s, alone.predict(trials[0]).flow_ml_s, rtol=1e-6)
    np.testing.assert_allclose(ens.flow_ml_s, (first.flow_ml_s + second.flow_ml_s) / 2, rtol=1e-6)
    np.testing.assert_allclose(ens.stacking_ml_cm, (first.stacking_ml_cm + second.stacking_ml_cm) / 2, rtol=1e-6)
    visc = [p.properties["viscosity_cp_at_10_per_s"] for p in (first, second)]
    assert ens.properties["viscosity_cp_at_10_per_s"] == pytest.approx(np.sqrt(visc[0] * visc[1]), rel=1e-6)

    # Calibration: each member its own sauce parameters; the prediction is their mean.
    density = [ds.liquids[t.liquid].density_g_ml for t in trials[:2]]
    cals = model.calibrate(trials[:2], density, steps=5)
    assert cals[0].raw.shape == (2, 5) and cals[0].flow_offset_ml_s.shape == (2, 18)
    # The members calibrate side by side (threads), each exactly as it does alone.
    for j, m in enumerate(model.members):
        np.testing.assert_array_equal(cals[1].raw[j], m.calibrate(trials[:2], density, steps=5)[1].raw)
    feats = np.array([_feature(t) for t in trials[:2]])
    got = model.predict_calibrated(feats, cals)
    own = [
        m.predict_calibrated(
            feats, [dataclasses.replace(c, raw=c.raw[j], flow_offset_ml_s=c.flow_offset_ml_s[j]) for c in cals]
        )
        for j, m in enumerate(model.members)
    ]
    np.testing.assert_allclose(got[1].flow_ml_s, (own[0][1].flow_ml_s + own[1][1].flow_ml_s) / 2, rtol=1e-6)
    assert got[1].calibration is cals[1]
    assert cals[1].flow_error_after_ml_s == pytest.approx(
        float(np.nanmean(np.abs(got[1].flow_ml_s - _measured(trials[1], density[1])))), rel=1e-5
    )
    single = own[0][0].calibration  # a member's: one row of parameters
    assert single is not None
    with pytest.raises(ModelError, match="not one of this 2-member ensemble's"):
        model.predict_calibrated(feats, [single, single])

    (out / "members" / "1" / "params.msgpack").unlink()
    with pytest.raises(ModelError, match=r"members/1: missing params\.msgpack"):
        load_model(out)
    with pytest.raises(SystemExit):
        parse_args(["--data", "d.h5", "--out", str(out / "x"), "--ensemble", "0"])
    with pytest.raises(SystemExit):
        parse_args(["--data", "d.h5", "--out", str(out / "x"), "--ensemble", "2", "--method", "wf"])


def _feature(trial) -> np.ndarray:
    from fit.model import trial_feature

    return trial_feature(trial)


def _measured(trial, density_g_ml: float) -> np.ndarray:
    from ka.curves import measured_flow_curve

    return measured_flow_curve(trial.squeeze.scale_t_s, trial.squeeze.scale_mass_g, density_g_ml)
