"""Uncertainty bands from a prediction to the predictions file (issue 13): ``_predictions``
passes each row's bands, ``on_flow_grid`` reads the flow band on a new grid, and
``fit.predict.predictions_document`` writes them as the optional ``ka.predictions/1`` keys."""

from __future__ import annotations

import numpy as np
import pytest

from fit.model import BAND_LEVEL, PLAN_FLOW_T_S, ModelError, Prediction, _predictions, on_flow_grid
from fit.predict import predictions_document
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.predictions import predictions_from_document

# A flow with a sharp onset (where PCHIP of two curves can cross) and a level tail. ml/s [18]
Q = np.concatenate([[0.0, 0.4, 4.8, 1.7], np.full(14, 0.45)])
LAM = 0.0015 * STACKING_WIDTHS_MM**2 + 0.01 * STACKING_WIDTHS_MM


def test_predictions_pass_each_rows_bands_and_none_without():
    q = np.stack([Q, 2 * Q])
    lam = np.stack([LAM, 1.5 * LAM])
    flow_band = np.stack([q - 0.1, q + 0.1], axis=1)  # [2, 2, 18]
    stacking_band = np.stack([lam * 0.9, lam * 1.1], axis=1)
    props = {"fill_ml": np.array([300.0, 200.0])}
    a, b = _predictions(q, lam, props, flow_band=flow_band, stacking_band=stacking_band)
    np.testing.assert_array_equal(b.flow_band_ml_s, flow_band[1])
    np.testing.assert_array_equal(b.stacking_band_ml_cm, stacking_band[1])
    assert a.flow_band_ml_s.shape == (2, 18) and a.stacking_band_ml_cm.shape == (2, 10)
    (plain,) = _predictions(Q[None], LAM[None], {"fill_ml": np.array([1.0])})
    assert plain.flow_band_ml_s is None and plain.stacking_band_ml_cm is None


def test_on_flow_grid_reads_the_band_like_the_flow_and_keeps_it_around_it():
    # A band of uneven width: its edges' PCHIP need not stay on either side of the flow's.
    band = np.stack([np.maximum(Q - np.linspace(0.05, 0.6, 18), 0.0), Q + np.linspace(0.6, 0.05, 18)])
    p = Prediction(FLOW_T_S.copy(), Q, STACKING_WIDTHS_MM.copy(), LAM, {}, flow_band_ml_s=band)
    fine = on_flow_grid(p, PLAN_FLOW_T_S)
    low, high = fine.flow_band_ml_s
    assert fine.flow_band_ml_s.shape == (2, PLAN_FLOW_T_S.size)
    assert np.all(low <= fine.flow_ml_s) and np.all(fine.flow_ml_s <= high)
    at_knots = np.searchsorted(PLAN_FLOW_T_S, FLOW_T_S)
    np.testing.assert_allclose(fine.flow_band_ml_s[:, at_knots], band, atol=1e-12)
    assert on_flow_grid(p, FLOW_T_S) is p
    no_band = on_flow_grid(Prediction(FLOW_T_S.copy(), Q, STACKING_WIDTHS_MM.copy(), LAM, {}), PLAN_FLOW_T_S)
    assert no_band.flow_band_ml_s is None


def test_the_document_carries_the_bands_only_for_a_prediction_with_them():
    banded = Prediction(
        FLOW_T_S.copy(),
        Q,
        STACKING_WIDTHS_MM.copy(),
        LAM,
        {},
        flow_band_ml_s=np.stack([np.maximum(Q - 0.2, 0.0), Q + 0.2]),
        stacking_band_ml_cm=np.stack([LAM * 0.8, LAM * 1.25]),
    )
    plain = Prediction(FLOW_T_S.copy(), Q, STACKING_WIDTHS_MM.copy(), LAM, {})
    doc = predictions_document("m", ["a", "b"], [banded, plain])
    a, b = doc["trials"]["a"], doc["trials"]["b"]
    assert a["flow_band_ml_s"] == {
        "level": BAND_LEVEL,
        "low": banded.flow_band_ml_s[0].tolist(),
        "high": (Q + 0.2).tolist(),
    }
    assert a["stacking_band_volume_per_length_ml_cm"]["level"] == BAND_LEVEL
    assert len(a["stacking_band_volume_per_length_ml_cm"]["high"]) == 10
    assert "flow_band_ml_s" not in b and "stacking_band_volume_per_length_ml_cm" not in b
    read = predictions_from_document(doc)
    np.testing.assert_array_equal(read.trials["a"].stacking_band.as_array(), banded.stacking_band_ml_cm)


def test_a_non_finite_band_is_a_model_error_not_a_broken_file():
    bad = Prediction(FLOW_T_S.copy(), Q, STACKING_WIDTHS_MM.copy(), LAM, {}, flow_band_ml_s=np.full((2, 18), np.nan))
    with pytest.raises(ModelError, match="trial a flow_band_ml_s: the model's uncertainty band"):
        predictions_document("m", ["a"], [bad])


def test_a_band_clipped_at_zero_flow_is_widened_to_hold_a_slightly_negative_prediction():
    # The grey-box flow at 0 s is about -4e-4 ml/s; a band clipped at 0 ml/s leaves it out.
    q = Q.copy()
    q[0] = -4e-4
    band = np.stack([np.maximum(q - 0.2, 0.0), q + 0.2])
    p = Prediction(FLOW_T_S.copy(), q, STACKING_WIDTHS_MM.copy(), LAM, {}, flow_band_ml_s=band)
    doc = predictions_document("m", ["a"], [p])
    assert doc["trials"]["a"]["flow_band_ml_s"]["low"][0] == -4e-4
    assert doc["trials"]["a"]["flow_band_ml_s"]["low"][1:] == band[0, 1:].tolist()
    predictions_from_document(doc)  # reads back: the prediction is inside its band
