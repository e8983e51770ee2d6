"""fit.evaluate's attribution (a method's line curves with one curve replaced by the truth) and
the test line of a calibration (a stacking curve put through one drawn line)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fit.evaluate import (
    TRUE_FLOW,
    TRUE_STACKING,
    EvalConfig,
    calibrated_line_name,
    draw_test_line,
    split_attributed,
    through_test_line,
    with_true_curve,
)
from fit.model import PLAN_FLOW_T_S, Prediction
from ka.cellconfig import SIM_CELL
from ka.curves import STACKING_WIDTHS_MM, volume_per_length_at
from ka.planner import SauceCurves
from ka.testline import CalibrationLine, drawn_length_mm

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


def test_drawn_length_counts_only_the_path_between_start_and_stop():
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    x = np.array([0.0, 0.0, 30.0, 60.0, 60.0])  # still, 60 mm in 2 s, still
    assert drawn_length_mm(t, x, 0 * x, 1.0, 3.0) == pytest.approx(60.0)
    assert drawn_length_mm(t, x, 0 * x, 1.5, 2.5) == pytest.approx(30.0)


def _prediction(scale: float) -> Prediction:
    lam = scale * 0.01 * STACKING_WIDTHS_MM**1.5
    return Prediction(
        np.arange(18.0), np.ones(18), STACKING_WIDTHS_MM, lam, {}, stacking_band_ml_cm=np.stack([0.8 * lam, 1.25 * lam])
    )


def test_a_test_line_scales_the_curve_and_its_band_through_its_point():
    run = {"predictions": [_prediction(1.0), _prediction(1.0), _prediction(1.0)], "fit_s": 1.0}
    at_10 = 0.01 * 10.0**1.5
    lines = [
        [CalibrationLine(width_mm=10.0, landed_ml_cm=2.0 * at_10, planned_ml_cm=at_10)],
        None,  # no line drawn: the curve stays
        [CalibrationLine(width_mm=10.0, landed_ml_cm=50.0 * at_10, planned_ml_cm=at_10)],  # implausible: stays
    ]
    landed = through_test_line(run, lines, "landed")
    np.testing.assert_allclose(landed["predictions"][0].stacking_ml_cm, 2.0 * _prediction(1.0).stacking_ml_cm)
    np.testing.assert_allclose(landed["predictions"][0].stacking_band_ml_cm, 2.0 * _prediction(1.0).stacking_band_ml_cm)
    for i in (1, 2):
        np.testing.assert_array_equal(landed["predictions"][i].stacking_ml_cm, _prediction(1.0).stacking_ml_cm)
    assert landed["no_test_line"] == [1, 2] and landed["fit_s"] == 1.0
    # Read from the plan, the same line says the curve was right at 10 mm.
    planned = through_test_line(run, lines, "planned")
    np.testing.assert_allclose(planned["predictions"][0].stacking_ml_cm, _prediction(1.0).stacking_ml_cm)
    # A line that kept its middle's share is read by it; one without it cannot be.
    middle = [[dataclasses.replace(lines[0][0], middle_ml_cm=1.5 * at_10)]]
    got = through_test_line({"predictions": [_prediction(1.0)]}, middle, "middle")["predictions"][0]
    np.testing.assert_allclose(got.stacking_ml_cm, 1.5 * _prediction(1.0).stacking_ml_cm)
    with pytest.raises(ValueError, match="no middle_ml_cm"):
        lines[0][0].volume_per_length_ml_cm("middle")


def test_two_test_lines_tilt_the_curve_and_its_band_through_both_points():
    """Two lines, one on the curve and one 1.5 x above it at twice the width: the corrected
    curve goes through both (a power of the width between them), its band with it."""
    run = {"predictions": [_prediction(1.0)]}
    at = {w: 0.01 * w**1.5 for w in (7.0, 14.0)}
    lines = [
        [
            CalibrationLine(width_mm=7.0, landed_ml_cm=at[7.0], planned_ml_cm=at[7.0]),
            CalibrationLine(width_mm=14.0, landed_ml_cm=1.5 * at[14.0], planned_ml_cm=at[14.0]),
        ]
    ]
    got = through_test_line(run, lines, "landed")["predictions"][0]
    exponent = np.log(1.5) / np.log(2.0)
    want = _prediction(1.0).stacking_ml_cm * (STACKING_WIDTHS_MM / 7.0) ** exponent
    np.testing.assert_allclose(got.stacking_ml_cm, want, rtol=2e-3)
    np.testing.assert_allclose(
        got.stacking_band_ml_cm,
        _prediction(1.0).stacking_band_ml_cm * want / _prediction(1.0).stacking_ml_cm,
        rtol=2e-3,
    )


def test_test_line_names_and_config():
    assert calibrated_line_name("greybox-calibrated", "landed") == "greybox-calibrated-line"
    assert calibrated_line_name("greybox-calibrated", "planned") == "greybox-calibrated-line-planned"
    assert calibrated_line_name("greybox-calibrated", "landed", (7.0, 14.0)) == "greybox-calibrated-line-7-14"
    with pytest.raises(ValueError, match="positive widths"):
        EvalConfig(calibrate=True, test_line=("landed",), test_line_widths_mm=((7.0, -1.0),))
    with pytest.raises(ValueError, match="with calibrate"):
        EvalConfig(test_line=("landed",))
    with pytest.raises(ValueError, match="forms of"):
        EvalConfig(calibrate=True, test_line=("camera",))


def test_a_test_line_planned_with_the_true_curves_reads_the_true_stacking_curve():
    """On the simulated cell, a line planned with the bottle's true curves comes out near its
    target, and the scale's volume per length is the true stacking curve's at the width read."""
    from sim.cell import SimCell
    from sim.oracle import true_flow_ml_s, true_stacking_ml_cm

    cell = SimCell(seed=3)
    cell.home()
    cell.clear_plate()
    cell.load_bottle("honey_mustard", 300.0)
    cell.weigh_bottle_g()
    cell.explore()
    fill = cell.fill_ml
    truth = SauceCurves(
        PLAN_FLOW_T_S, true_flow_ml_s(cell, t_s=PLAN_FLOW_T_S), STACKING_WIDTHS_MM, true_stacking_ml_cm(cell)
    )
    line, after = draw_test_line(cell, truth, SIM_CELL, 10.0, cell.density_g_ml("honey_mustard"), "honey_mustard")
    assert line.width_mm == pytest.approx(10.0, rel=0.15)
    assert line.planned_ml_cm == pytest.approx(
        float(volume_per_length_at(10.0, STACKING_WIDTHS_MM, truth.stacking_ml_cm)), rel=0.05
    )
    true_at_read = float(
        volume_per_length_at(line.width_mm, STACKING_WIDTHS_MM, truth.stacking_ml_cm, extrapolate=True)
    )
    assert line.landed_ml_cm == pytest.approx(true_at_read, rel=0.2)
    assert line.middle_ml_cm == pytest.approx(true_at_read, rel=0.2)
    assert cell.fill_ml == fill  # drawn on a copy: the trial's bottle is untouched
    laid_ml = line.landed_ml_cm * 10.0  # 10 cm
    assert laid_ml < fill - after.fill_ml < 3.0 * laid_ml  # the copy gave the line (and its ends)


def test_a_non_finite_predicted_curve_stops_the_evaluation_naming_its_trials():
    import types

    from fit.evaluate import EvaluationError, curve_table

    def pred(q0: float, lam0: float = 0.1) -> Prediction:
        lam = np.full(len(STACKING_WIDTHS_MM), lam0)
        return Prediction(PLAN_FLOW_T_S, np.full(PLAN_FLOW_T_S.size, q0), STACKING_WIDTHS_MM, lam, {})

    test = types.SimpleNamespace(ids=["t1", "t2", "t3"])
    with pytest.raises(
        EvaluationError, match=r"greybox predicted a non-finite curve for 2 of 3 test trials \(t2, t3\)"
    ):
        curve_table("greybox", [pred(1.0), pred(np.nan), pred(1.0, np.inf)], np.ones((3, PLAN_FLOW_T_S.size)), test)
    # Simple and WF copy the measured stacking curve, gaps and all: only their flow must be finite.
    with pytest.raises(EvaluationError, match="simple predicted a non-finite curve for 1 of 3"):
        curve_table("simple", [pred(1.0, np.nan), pred(np.nan), pred(1.0)], np.ones((3, PLAN_FLOW_T_S.size)), test)
