"""The grey-box composition: the bounded residuals start at the physics and never break
the stacking curve's monotonicity (the planner inverts it)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from physics import greybox


def _randomised(params: greybox.GreyBoxParams, key: jax.Array, scale: float) -> greybox.GreyBoxParams:
    """The residual MLPs with every weight random (their last layers included)."""
    leaves, tree = jax.tree_util.tree_flatten(params.stacking_residual)
    keys = jax.random.split(key, len(leaves))
    noisy = [scale * jax.random.normal(k, leaf.shape) for k, leaf in zip(keys, leaves)]
    return params.replace(stacking_residual=jax.tree_util.tree_unflatten(tree, noisy))


def test_residuals_start_at_the_physics_and_keep_stacking_increasing():
    params = greybox.init_params(jax.random.PRNGKey(0), 33)
    lam_phys = jnp.asarray(np.geomspace(0.05, 1.2, 10), jnp.float32)  # an increasing bead law
    q_phys = jnp.linspace(0.0, 2.0, 18)
    x = jnp.asarray(np.random.default_rng(0).normal(size=33), jnp.float32)
    q, lam = greybox.with_residuals(params, x, q_phys, lam_phys)
    np.testing.assert_allclose(np.asarray(lam), np.asarray(lam_phys), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(q), np.asarray(q_phys), atol=1e-6)
    moved = 0
    for i in range(20):
        p = _randomised(params, jax.random.PRNGKey(i), scale=3.0)
        _, lam = greybox.with_residuals(p, x, q_phys, lam_phys)
        lam = np.asarray(lam)
        assert np.all(np.diff(lam) > 0.0)
        ratio = lam / np.asarray(lam_phys)
        # Bounded: the level by e^±0.25 and each increment likewise.
        assert np.all(np.abs(np.log(ratio)) < 0.25 + (np.exp(0.25) - 1.0) * np.log(1.2 / 0.05) + 1e-5)
        moved += np.max(np.abs(np.log(ratio))) > 0.05
    assert moved >= 15  # the random residuals did change the curve


def test_the_load_template_has_the_structure_and_shapes_of_a_fresh_init():
    """``params_shapes`` builds the template a saved model is read into without running
    flax's init; it must agree with that init, layer names included."""
    for feature_dim in (33, 7):
        built = greybox.params_shapes(feature_dim)
        traced = jax.eval_shape(lambda key, d=feature_dim: greybox.init_params(key, d), jax.random.PRNGKey(0))
        assert jax.tree_util.tree_structure(built) == jax.tree_util.tree_structure(traced)
        assert jax.tree_util.tree_leaves(built) == jax.tree_util.tree_leaves(traced)


def test_the_flow_grid_prediction_is_the_one_trial_prediction():
    """``predict_with_flow_grid`` gives ``predict_one``'s curves and liquid from the same one
    squeeze, plus that squeeze's measured flow and outflow on the whole integration grid."""
    from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE
    from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
    from physics import nozzle
    from physics.params import geometry_of

    geom = geometry_of(DEFAULT_BOTTLE, DEFAULT_SQUEEZE)
    command = jnp.asarray(nozzle.command_on_grid(geom), jnp.float32)
    params = _randomised(greybox.init_params(jax.random.PRNGKey(0), 33), jax.random.PRNGKey(1), 0.3)
    x = jnp.asarray(np.random.default_rng(1).normal(size=33), jnp.float32)
    mass = jnp.asarray(350.0)
    q, q_grid, lam, liquid, outflow_grid = greybox.predict_with_flow_grid(
        params, x, greybox.encode(params, x), mass, geom, command, FLOW_T_S, STACKING_WIDTHS_MM
    )
    q1, lam1, liquid1 = greybox.predict_one(params, x, mass, geom, command, FLOW_T_S, STACKING_WIDTHS_MM)
    np.testing.assert_allclose(q, q1, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(lam, lam1, rtol=1e-6)
    assert float(liquid.fill_ml) == float(liquid1.fill_ml)
    assert q_grid.shape == (nozzle.time_grid(geom).size,)
    phys = nozzle.flow_curve_ml_s(params.nozzle, liquid, geom, command, FLOW_T_S)
    np.testing.assert_allclose(q_grid[nozzle.grid_index(FLOW_T_S, q_grid.shape[0])], phys, rtol=1e-6, atol=1e-7)
    outflow = nozzle.simulate_flow(params.nozzle, liquid, geom, command)["flow_ml_s"]
    np.testing.assert_allclose(outflow_grid, outflow, rtol=1e-6, atol=1e-7)
    # The scale lags the outflow: less has been measured than has left the nozzle.
    assert float(jnp.sum(q_grid[:100])) < float(jnp.sum(outflow_grid[:100]))
