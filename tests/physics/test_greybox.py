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
