"""The paper's metrics against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from fit import metrics
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM


def test_flow_curve_error_of_a_constant_offset_and_a_ramp():
    true = np.zeros((2, 18))
    pred = np.stack([np.full(18, 0.2), FLOW_T_S / 17.0])  # offset 0.2; a ramp 0..1 over 0..17 s
    # A ramp read at 0, 4.25, 8.5, 12.75, 17 s: 0, .25, .5, .75, 1 -> mean 0.5 (PCHIP is exact on a line).
    np.testing.assert_allclose(metrics.flow_curve_errors(pred, true), [0.2, 0.5], atol=1e-12)


def test_stacking_curve_error_is_nan_without_a_curve():
    true = np.vstack([np.linspace(0.1, 0.5, 10), np.full(10, np.nan)])
    pred = true[[0, 0]] + 0.05
    err = metrics.stacking_curve_errors(pred, true)
    assert err[0] == pytest.approx(0.05, abs=1e-12) and np.isnan(err[1])
    assert STACKING_WIDTHS_MM.size == 10


def test_width_score_skips_the_line_ends():
    # 100 readings: the first and last 10 are blobs of 30 mm, the interior alternates 9 and 11 mm.
    w = np.where(np.arange(100) % 2 == 0, 9.0, 11.0)
    w[:10] = w[-10:] = 30.0
    s = metrics.width_score(w, 12.0)
    assert s.mean_mm == pytest.approx(10.0)
    assert s.error_mm == pytest.approx(2.0) and s.error_pct == pytest.approx(100 * 2 / 12)
    assert s.std_mm == pytest.approx(1.0) and s.std_pct == pytest.approx(100 / 12)
    # Without trimming the blobs count: mean (80*10 + 20*30) / 100 = 14.
    assert metrics.width_score(w, 12.0, trim=0.0).mean_mm == pytest.approx(14.0)
    with pytest.raises(ValueError, match="positive"):
        metrics.width_score(w, 0.0)


def test_property_errors():
    np.testing.assert_allclose(
        metrics.log10_errors([200.0, 10.0, np.nan], [100.0, 1000.0, 5.0]), [np.log10(2), 2.0, np.nan]
    )
    np.testing.assert_allclose(metrics.relative_errors_pct([110.0, 90.0], [100.0, 100.0]), [10.0, 10.0])


def test_mean_scores_averages_fields():
    a = metrics.width_score(np.full(50, 6.0), 5.0)
    b = metrics.width_score(np.full(50, 12.0), 10.0)
    m = metrics.mean_scores([a, b])
    assert m["error_mm"] == pytest.approx(1.5) and m["error_pct"] == pytest.approx(20.0) and m["std_mm"] == 0.0
