"""The paper's MLP baseline: the published recipe, and that it learns."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from fit.baselines import paper_mlp


def test_hyperparameters_are_the_published_ones():
    # paper.tex §IV-A.4: hidden (128, 32), Adam, 500 epochs, batch 32, lr 0.005 x 0.9 every 15 epochs.
    assert paper_mlp.HIDDEN == (128, 32)
    assert (paper_mlp.EPOCHS, paper_mlp.BATCH_SIZE) == (500, 32)
    schedule = paper_mlp.learning_rate_schedule(steps_per_epoch=10)
    assert np.isclose(float(schedule(0)), 0.005)
    assert np.isclose(float(schedule(149)), 0.005)  # still epoch 14
    assert np.isclose(float(schedule(150)), 0.005 * 0.9)  # epoch 15
    assert np.isclose(float(schedule(300)), 0.005 * 0.81)


def test_learns_better_than_the_mean_curve():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 33))
    w = rng.normal(size=(33, 18)) * 0.1
    y = np.tanh(x @ w) + 0.5
    model = paper_mlp.fit_mlp(x[:150], y[:150], epochs=100)
    err = np.abs(model(x[150:]) - y[150:]).mean()
    baseline = np.abs(y[:150].mean(axis=0) - y[150:]).mean()
    assert err < 0.5 * baseline
    # Inputs and outputs are standardised: the network works in z-scores.
    z = paper_mlp.PaperMLP(18).apply(model.params, jnp.asarray(model.x_norm(x[:5]), jnp.float32))
    assert np.allclose(model.y_norm.inverse(np.asarray(z)), model(x[:5]), atol=1e-5)
