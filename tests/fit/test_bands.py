"""Uncertainty bands (fit/bands.py): calibration on held-out errors, inflation with the
feature distance, the config.json round trip and its refusals."""

from __future__ import annotations

import numpy as np
import pytest

from fit.bands import BandCalibration, bands, calibrate, coverage


def _held_out(n: int = 400, seed: int = 0, flow_sd: float = 0.1, stack_sd_log: float = 0.2):
    """Predictions with known Gaussian errors: the truth is the prediction plus noise."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(0.2, 2.0, (n, 18))
    lam = np.sort(rng.uniform(0.05, 0.6, (n, 10)), axis=1)
    q_true = q + flow_sd * rng.standard_normal(q.shape)
    lam_true = lam * np.exp(stack_sd_log * rng.standard_normal(lam.shape))
    return q, q_true, lam, lam_true


def test_band_holds_its_level_on_new_draws_of_the_same_errors():
    q, q_true, lam, lam_true = _held_out(seed=0)
    cal = calibrate(q, q_true, lam, lam_true, np.ones(lam.shape, bool), np.ones(q.shape[0]), ("a",))
    # Half-width of an 80 % band of N(0, 0.1): 1.2816 · 0.1.
    np.testing.assert_allclose(cal.flow_half_ml_s, 0.128, rtol=0.15)
    np.testing.assert_allclose(cal.stacking_half_log, 0.256, rtol=0.15)
    q2, q2_true, lam2, lam2_true = _held_out(seed=1)
    flow_band, stack_band = bands(cal, q2, lam2, np.ones(q2.shape[0]))
    assert coverage(flow_band, q2_true) == pytest.approx(0.8, abs=0.03)
    assert coverage(stack_band, lam2_true) == pytest.approx(0.8, abs=0.03)
    assert np.all(flow_band[:, 0] <= q2) and np.all(q2 <= flow_band[:, 1])
    assert np.all(flow_band[:, 0] >= 0.0)


def test_band_widens_with_the_feature_distance_and_calibrates_that_too():
    rng = np.random.default_rng(3)
    n = 600
    d = rng.uniform(0.5, 3.0, n)
    q = np.ones((n, 18))
    # Errors that grow with the distance past the median, as the band's model assumes.
    ref = np.median(d)
    q_true = q + 0.1 * np.maximum(1.0, d / ref)[:, None] * rng.standard_normal((n, 18))
    lam = np.full((n, 10), 0.3)
    cal = calibrate(q, q_true, lam, lam, np.ones((n, 10), bool), d, ("a",))
    near, _ = bands(cal, q[:1], lam[:1], np.array([0.1]))
    far, _ = bands(cal, q[:1], lam[:1], np.array([4.0 * ref]))
    assert (far[0, 1] - far[0, 0]) == pytest.approx(4.0 * (near[0, 1] - near[0, 0]))
    flow_band, _ = bands(cal, q, lam, d)
    far_ones = d > 1.4 * ref
    assert coverage(flow_band[far_ones], q_true[far_ones]) == pytest.approx(0.8, abs=0.08)


def test_stacking_mask_leaves_out_missing_points():
    q, q_true, lam, lam_true = _held_out(n=50)
    lam_true[:, 5:] = 1e3  # wildly off where nothing was measured
    mask = np.zeros(lam.shape, bool)
    mask[:, :5] = True
    mask[:3, 5] = True  # too few points for a knot of its own: it takes the pooled quantile
    lam_true[:3, 5] = lam[:3, 5]
    cal = calibrate(q, q_true, lam, np.where(mask, lam_true, np.nan), mask, np.ones(50), ("a",))
    pooled = np.quantile(np.abs(np.log(lam[:, :5] / lam_true[:, :5])).ravel().tolist() + [0.0] * 3, 0.8)
    np.testing.assert_allclose(cal.stacking_half_log[5:], pooled)
    assert np.all(cal.stacking_half_log[:5] > 0.1)


def test_no_held_out_stacking_gives_the_wide_uncalibrated_band():
    from fit.bands import UNCALIBRATED_STACKING_HALF_LOG

    q, q_true, lam, lam_true = _held_out(n=20)
    cal = calibrate(q, q_true, lam, lam_true, np.zeros(lam.shape, bool), np.ones(20), ("water",))
    np.testing.assert_allclose(cal.stacking_half_log, UNCALIBRATED_STACKING_HALF_LOG)


def test_flow_band_on_another_grid_interpolates_the_knots():
    q, q_true, lam, lam_true = _held_out(n=200)
    cal = calibrate(q, q_true, lam, lam_true, np.ones(lam.shape, bool), np.ones(200), ("a",))
    t = np.array([0.0, 0.5, 17.0])
    flow_band, _ = bands(cal, np.ones((1, 3)), lam[:1], np.ones(1), flow_t_s=t)
    half = 0.5 * (flow_band[0, 1] - flow_band[0, 0])
    np.testing.assert_allclose(half[[0, 2]], cal.flow_half_ml_s[[0, 17]])
    assert half[1] == pytest.approx(0.5 * (cal.flow_half_ml_s[0] + cal.flow_half_ml_s[1]))


def test_config_round_trip_and_refusals():
    q, q_true, lam, lam_true = _held_out(n=60)
    cal = calibrate(q, q_true, lam, lam_true, np.ones(lam.shape, bool), np.ones(60), ("honey", "ketchup"))
    back = BandCalibration.from_json(cal.to_json(), "config.json")
    np.testing.assert_allclose(back.flow_half_ml_s, cal.flow_half_ml_s, atol=1e-6)
    assert back.liquids == ("honey", "ketchup") and back.trials == 60 and back.level == 0.8
    doc = cal.to_json()
    for broken in (
        {**doc, "level": 1.5},
        {**doc, "flow_half_ml_s": [0.1, float("nan")]},
        {**doc, "stacking_half_log": [-0.1] * 10},
        {k: v for k, v in doc.items() if k != "distance_ref"},
        "not a dict",
    ):
        with pytest.raises(ValueError, match="config.json: corrupt uncertainty calibration"):
            BandCalibration.from_json(broken, "config.json")
