"""Uncertainty bands in the planner (issue 13): the width band of a stroke, its warning, the
bands on SauceCurves and on the plan's strokes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from ka.cellconfig import CellConfig
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, volume_per_length_at, width_at
from ka.plan import Plan, PlanError, read_plan, write_plan
from ka.planner import SauceCurves, plan_line
from ka.uncertainty import (
    WIDTH_BAND_WARN_FRACTION,
    band_problem,
    flow_ratio_band,
    plan_width_bands,
    width_band_mm,
    width_band_text,
    width_band_warning,
)

CELL = CellConfig()
W = STACKING_WIDTHS_MM
LAM = 0.0015 * W**2 + 0.01 * W  # 0.09 ml/cm at 5 mm, 0.8 at 20 mm
Q = 1.2 * (1.0 - np.exp(-FLOW_T_S / 0.8)) * np.exp(-FLOW_T_S / 30.0)  # rises over ~2 s, then decays


def banded(flow_rel: float = 0.0, stacking_rel: float = 0.0, q: np.ndarray = Q, **kw) -> SauceCurves:
    """Curves with a flow band q·(1 ± flow_rel) and a stacking band λ·(1 ± stacking_rel)."""
    return SauceCurves(
        FLOW_T_S,
        q,
        W,
        LAM,
        fill_ml=400.0,
        flow_band_ml_s=np.stack([q * (1 - flow_rel), q * (1 + flow_rel)]),
        stacking_band_ml_cm=np.stack([LAM * (1 - stacking_rel), LAM * (1 + stacking_rel)]),
        **kw,
    )


# -- width_band_mm -----------------------------------------------------------------------


def test_no_band_gives_none_and_a_zero_width_band_gives_the_target():
    assert width_band_mm(SauceCurves(FLOW_T_S, Q, W, LAM), 10.0) is None
    low, high = width_band_mm(banded(0.0, 0.0), 10.0)
    assert low == pytest.approx(10.0, abs=1e-4) and high == pytest.approx(10.0, abs=1e-4)


def test_a_flow_level_band_inverts_the_stacking_curve_at_the_scaled_volume():
    # A band q·(1 ± 0.2): the true sauce lays 0.8–1.2 × λ(10 mm) per length.
    low, high = width_band_mm(banded(flow_rel=0.2), 10.0)
    lam10 = float(volume_per_length_at(10.0, W, LAM))
    assert high == pytest.approx(float(width_at(1.2 * lam10, W, LAM)), abs=1e-3)
    assert low == pytest.approx(float(width_at(0.8 * lam10, W, LAM)), abs=1e-3)
    assert low < 10.0 < high


def test_the_stacking_band_widens_with_its_low_edge_and_narrows_with_its_high():
    low, high = width_band_mm(banded(stacking_rel=0.1), 10.0)
    lam10 = float(volume_per_length_at(10.0, W, LAM))
    # Widest: the target's volume on the lowest curve, λ_low(w') = λ(10 mm).
    assert high == pytest.approx(float(width_at(lam10, W, 0.9 * LAM)), abs=1e-3)
    assert low == pytest.approx(float(width_at(lam10, W, 1.1 * LAM)), abs=1e-3)


def test_both_bands_together_are_wider_than_either():
    both = width_band_mm(banded(0.2, 0.1), 10.0)
    flow = width_band_mm(banded(0.2, 0.0), 10.0)
    stack = width_band_mm(banded(0.0, 0.1), 10.0)
    assert both[0] < min(flow[0], stack[0]) and both[1] > max(flow[1], stack[1])


def test_the_quadrature_rule_adds_the_two_bands_log_deviations_in_quadrature():
    flow = width_band_mm(banded(0.2, 0.0), 10.0)
    stack = width_band_mm(banded(0.0, 0.1), 10.0)
    both = width_band_mm(banded(0.2, 0.1), 10.0, rule="quadrature")
    extremes = width_band_mm(banded(0.2, 0.1), 10.0)
    up = np.hypot(np.log(flow[1] / 10.0), np.log(stack[1] / 10.0))
    down = np.hypot(np.log(10.0 / flow[0]), np.log(10.0 / stack[0]))
    assert both[1] == pytest.approx(10.0 * np.exp(up), rel=1e-4)
    assert both[0] == pytest.approx(10.0 * np.exp(-down), rel=1e-4)
    # Narrower than both edges at once, wider than either band alone.
    assert extremes[0] < both[0] < min(flow[0], stack[0]) and max(flow[1], stack[1]) < both[1] < extremes[1]
    # With one band the rules agree.
    one = width_band_mm(banded(0.2, 0.0), 10.0, rule="quadrature")
    assert one == pytest.approx(flow, rel=1e-4)
    with pytest.raises(ValueError, match="width band rule 'sum'"):
        width_band_mm(banded(0.2, 0.1), 10.0, rule="sum")


def test_a_band_open_only_at_the_flow_onset_barely_moves_the_width():
    # Low edge 0 during the first 0.5 s, where q is near 0: the pointwise ratio is 0 there,
    # but the line laid then is a few mm; the flow-weighted ratio stays near 1.
    low_edge = np.where(FLOW_T_S < 0.5, 0.0, Q)
    c = dataclasses.replace(banded(), flow_band_ml_s=np.stack([low_edge, Q]))
    r_low, r_high = flow_ratio_band(c)
    assert r_high == pytest.approx(1.0) and 0.97 < r_low <= 1.0


def test_the_weighting_reads_only_the_stroke_time_it_is_given():
    # Band ±50 % after 8 s, exact before: a stroke drawn in 1–6 s is not affected.
    rel = np.where(FLOW_T_S > 8.0, 0.5, 0.0)
    c = dataclasses.replace(banded(), flow_band_ml_s=np.stack([Q * (1 - rel), Q * (1 + rel)]))
    early = width_band_mm(c, 10.0, during_s=(1.0, 6.0))
    whole = width_band_mm(c, 10.0)
    assert early[1] - early[0] < 0.05
    assert whole[1] - whole[0] > 1.0


def test_a_stacking_band_edge_that_is_not_increasing_still_gives_an_ordered_band():
    # An edge that dips (a per-width half-width that grows faster than the curve): only an
    # increasing curve can be the truth, so the band is read through one inside it.
    wavy_low = LAM * (1 - 0.1) - np.where(np.arange(10) == 5, 0.1, 0.0)
    assert np.any(np.diff(wavy_low) <= 0)
    c = dataclasses.replace(banded(0.1), stacking_band_ml_cm=np.stack([wavy_low, LAM * 1.1]))
    low, high = width_band_mm(c, 12.0)
    assert np.isfinite(low) and np.isfinite(high) and low < 12.0 < high


# -- the warning ------------------------------------------------------------------------------


def test_the_warning_fires_only_beyond_plus_minus_15_percent():
    half = WIDTH_BAND_WARN_FRACTION * 10.0
    assert width_band_warning("mayo", 10.0, (10.0 - half, 10.0 + half)) is None
    assert width_band_warning("mayo", 10.0, None) is None
    note = width_band_warning("mayo", 10.0, (8.1, 12.3))
    assert note is not None and "sauce mayo: predicted width 8.1-12.3 mm at a 10 mm target" in note
    assert "80 % band wider than ±15 %" in note and "--calibrate" in note and "\n" not in note
    assert width_band_text(10.0, (8.94, 11.4)) == "width 10 mm target: 80 % band 8.9-11.4 mm"


def test_band_problem_names_each_fault():
    curve = np.array([1.0, 2.0, 3.0])
    assert band_problem(np.stack([curve - 0.1, curve + 0.1]), curve, contains_tol=1e-6) is None
    assert "shape" in band_problem(np.ones((2, 2)), curve)
    assert "NaN" in band_problem(np.array([[0.0, np.nan, 1.0], [2.0, 3.0, 4.0]]), curve)
    assert "low above high at index 1" in band_problem(np.array([[0.9, 2.5, 2.9], [1.1, 2.1, 3.1]]), curve)
    assert "positive" in band_problem(np.stack([curve - 1.0, curve + 1.0]), curve, positive=True)
    assert "does not hold" in band_problem(np.stack([curve + 0.1, curve + 0.2]), curve, contains_tol=1e-6)


# -- SauceCurves ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "change, phrase",
    [
        ({"flow_band_ml_s": np.ones((2, 17))}, "flow_band_ml_s has shape"),
        ({"flow_band_ml_s": np.full((2, 18), np.nan)}, "NaN"),
        ({"flow_band_ml_s": np.stack([Q + 0.1, Q])}, "low above high"),
        ({"stacking_band_ml_cm": np.stack([LAM - 0.2, LAM + 0.1])}, "stacking_band_ml_cm must be positive"),
        ({"band_level": 1.0}, "band_level"),
    ],
)
def test_sauce_curves_refuse_a_bad_band(change, phrase):
    with pytest.raises(PlanError, match=phrase):
        dataclasses.replace(banded(0.1, 0.1), **change)


def test_from_prediction_copies_the_bands_and_a_refill_moves_the_flow_band():
    @dataclasses.dataclass
    class Pred:  # the attributes of fit.model.Prediction the planner reads
        flow_t_s: np.ndarray
        flow_ml_s: np.ndarray
        widths_mm: np.ndarray
        stacking_ml_cm: np.ndarray
        properties: dict
        flow_band_ml_s: np.ndarray | None = None
        stacking_band_ml_cm: np.ndarray | None = None

    src = banded(0.2, 0.1)
    c = SauceCurves.from_prediction(
        Pred(FLOW_T_S, Q, W, LAM, {"fill_ml": 300.0}, src.flow_band_ml_s, src.stacking_band_ml_cm)
    )
    np.testing.assert_array_equal(c.flow_band_ml_s, src.flow_band_ml_s)
    np.testing.assert_array_equal(c.stacking_band_ml_cm, src.stacking_band_ml_cm)
    assert SauceCurves.from_prediction(Pred(FLOW_T_S, Q, W, LAM, {})).flow_band_ml_s is None
    refilled = c.with_flow(Q * 0.5, 200.0)
    np.testing.assert_allclose(refilled.flow_band_ml_s - refilled.flow_ml_s, c.flow_band_ml_s - c.flow_ml_s)


# -- the plan ---------------------------------------------------------------------------------

BAND_NOTE = "band wider than ±15 %"


def test_a_wide_band_warns_on_every_cycle_and_rides_on_the_stroke():
    plan = plan_line(banded(0.3, 0.15), CELL, length_mm=120.0, width_mm=10.0, sauce="mayo")
    for s in plan.strokes:
        low, high = s.predicted_width_band_mm
        assert low < 10.0 < high and (high - low) / 2 > 1.5
        assert sum(BAND_NOTE in w and w.startswith("sauce mayo: predicted width") for w in s.warnings) == 1


def test_a_narrow_band_gives_no_warning_and_no_band_gives_no_key():
    narrow = plan_line(banded(0.05, 0.02), CELL, length_mm=120.0, width_mm=10.0, sauce="s")
    assert not any(BAND_NOTE in w for w in narrow.warnings)
    low, high = narrow.strokes[0].predicted_width_band_mm
    assert 9.0 < low < 10.0 < high < 11.0
    plain = plan_line(SauceCurves(FLOW_T_S, Q, W, LAM), CELL, length_mm=120.0, width_mm=10.0, sauce="s")
    assert all(s.predicted_width_band_mm is None for s in plain.strokes)
    assert all("predicted_width_band_mm" not in s for s in plain.to_json()["strokes"])
    assert plan_width_bands(plain) == {}


def test_the_plan_file_keeps_the_band_and_refuses_a_broken_one(tmp_path):
    plan = plan_line(banded(0.3, 0.15), CELL, length_mm=80.0, width_mm=10.0, sauce="mayo")
    write_plan(plan, tmp_path / "p.json")
    back = read_plan(tmp_path / "p.json")
    assert back.strokes[0].predicted_width_band_mm == pytest.approx(plan.strokes[0].predicted_width_band_mm)
    doc = json.loads((tmp_path / "p.json").read_text())
    doc["strokes"][0]["predicted_width_band_mm"] = [12.0, 8.0]
    with pytest.raises(PlanError, match=r"plan stroke 0: 'predicted_width_band_mm' \[12, 8\]"):
        Plan.from_json(doc)
    doc["strokes"][0]["predicted_width_band_mm"] = [8.0]
    with pytest.raises(PlanError, match="list \\[low, high\\]"):
        Plan.from_json(doc)


def test_plan_width_bands_span_each_targets_cycles():
    # A thin flow at a wide target: ~60 mm per squeeze, so the line takes several cycles,
    # the last one short (drawn in the squeeze's first seconds only).
    plan = plan_line(banded(0.3, 0.15, q=0.2 * Q), CELL, length_mm=220.0, width_mm=16.0, sauce="mayo")
    assert len(plan.strokes) > 2
    (bands,) = plan_width_bands(plan).values()
    lows, highs = zip(*(s.predicted_width_band_mm for s in plan.strokes))
    assert bands == {16.0: (min(lows), max(highs))}


def test_width_band_is_capped_where_a_flat_band_edge_is_read_linearly():
    from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
    from ka.planner import SauceCurves
    from ka.uncertainty import WIDTH_BAND_CEILING, width_band_mm

    lam = np.linspace(0.1, 0.5, STACKING_WIDTHS_MM.size)
    flat_low = np.full_like(lam, 0.02)  # a band edge that barely rises: linear reading runs off
    q = np.full(FLOW_T_S.size, 1.0)
    curves = SauceCurves(FLOW_T_S, q, STACKING_WIDTHS_MM, lam, stacking_band_ml_cm=np.stack([flat_low, lam * 3.0]))
    low, high = width_band_mm(curves, 10.0)
    assert high == pytest.approx(WIDTH_BAND_CEILING * STACKING_WIDTHS_MM[-1])
    assert 0.0 <= low < 10.0
