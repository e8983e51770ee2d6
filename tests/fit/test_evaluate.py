"""fit.evaluate's attribution: a method's line curves with one curve replaced by the truth."""

from __future__ import annotations

import numpy as np
import pytest

from fit.evaluate import TRUE_FLOW, TRUE_STACKING, split_attributed, with_true_curve
from ka.curves import STACKING_WIDTHS_MM
from ka.planner import SauceCurves

T_S = np.linspace(0.0, 17.0, 18)


def _curves(flow_scale: float, stacking_scale: float, band: bool = False) -> SauceCurves:
    q = flow_scale * np.minimum(T_S, 3.0)
    lam = stacking_scale * np.linspace(0.05, 1.0, len(STACKING_WIDTHS_MM))
    return SauceCurves(
        T_S,
        q,
        STACKING_WIDTHS_MM,
        lam,
        flow_band_ml_s=np.stack([0.9 * q, 1.1 * q]) if band else None,
        stacking_band_ml_cm=np.stack([0.9 * lam, 1.1 * lam]) if band else None,
    )


def test_true_stacking_keeps_the_methods_flow_and_true_flow_its_stacking():
    method, truth = _curves(1.0, 2.0, band=True), _curves(3.0, 5.0)
    a = with_true_curve(method, truth, TRUE_STACKING)
    np.testing.assert_array_equal(a.flow_ml_s, method.flow_ml_s)
    np.testing.assert_array_equal(a.stacking_ml_cm, truth.stacking_ml_cm)
    b = with_true_curve(method, truth, TRUE_FLOW)
    np.testing.assert_array_equal(b.flow_ml_s, truth.flow_ml_s)
    np.testing.assert_array_equal(b.stacking_ml_cm, method.stacking_ml_cm)
    # A band of one curve says nothing about the mixed pair: none is carried.
    assert a.flow_band_ml_s is None and b.stacking_band_ml_cm is None


def test_attribution_names_split_into_method_and_suffix():
    assert split_attributed("greybox-calibrated" + TRUE_FLOW) == ("greybox-calibrated", TRUE_FLOW)
    assert split_attributed("paper-mlp" + TRUE_STACKING) == ("paper-mlp", TRUE_STACKING)
    with pytest.raises(ValueError, match="not an attribution"):
        split_attributed("greybox")
    with pytest.raises(ValueError, match="suffix"):
        with_true_curve(_curves(1.0, 1.0), _curves(1.0, 1.0), "+true-fill")
