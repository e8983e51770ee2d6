"""ka.testline: a test line's labels, and the flow's timing read from its widths."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ka.cellconfig import SIM_CELL
from ka.curves import STACKING_WIDTHS_MM, delayed_flow, middle_volume_per_length, width_at
from ka.planner import SauceCurves
from ka.testline import CalibrationLine, laid_profile_ml_cm, line_timing, plan_test_line

T_S = np.round(np.arange(0.0, 17.0 + 1e-9, 0.05), 6)
LAM = 0.002 * STACKING_WIDTHS_MM**1.5


def _curves() -> SauceCurves:
    """A sauce whose flow spikes at the end of the rapid close, as a thick one's does."""
    q = 0.4 + 3.0 * np.exp(-0.5 * ((T_S - 2.0) / 0.4) ** 2)
    return SauceCurves(T_S, np.where(T_S < 1.0, 0.0, q), STACKING_WIDTHS_MM, LAM)


def test_a_delayed_flow_is_the_same_flow_later():
    t = np.arange(0.0, 5.0, 0.5)
    q = np.array([0.0, 0.0, 1.0, 2.0, 3.0, 3.0, 2.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(delayed_flow(t, q, 0.5), [0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 3.0, 2.0, 1.0, 1.0])
    np.testing.assert_allclose(delayed_flow(t, q, -1.0)[-3:], [1.0, 1.0, 1.0])  # earlier: the end held
    np.testing.assert_allclose(delayed_flow(t, np.stack([q, 2 * q]), 0.5)[1], 2 * delayed_flow(t, q, 0.5))


@pytest.mark.parametrize("delay_s", [-0.12, 0.0, 0.2])
def test_the_widths_along_a_test_line_tell_how_late_the_sauce_came(delay_s):
    """A line drawn while the sauce came ``delay_s`` later than planned, on a sauce that
    needs 1.3 times the predicted volume per length: the widths read along it give the
    delay back whatever the curve's error, and the scale's mass shared out by them the
    middle's volume per length."""
    plan, _ = plan_test_line(_curves(), SIM_CELL, "spiky", 15.0)
    stroke = plan.strokes[0]
    n = int(np.floor(stroke.length_mm)) + 1
    laid = laid_profile_ml_cm(stroke, delay_s, n)  # what came out, as the line shows it
    read = width_at(np.maximum(laid, 1e-4), STACKING_WIDTHS_MM, 1.3 * LAM, extrapolate=True)
    landed = float(laid.mean())
    assert line_timing(stroke, read, STACKING_WIDTHS_MM, LAM) == pytest.approx(delay_s, abs=0.015)
    got_ml_cm = middle_volume_per_length(landed, read, STACKING_WIDTHS_MM, LAM)
    assert got_ml_cm == pytest.approx(float(laid[int(0.2 * n) : int(0.8 * n) + 1].mean()), rel=0.05)
    if delay_s != 0.0:  # an uneven line: its whole volume over its middle width reads otherwise
        assert abs(landed / got_ml_cm - 1.0) > 0.05


def test_a_label_without_a_form_refuses_it():
    line = CalibrationLine(width_mm=12.0, landed_ml_cm=0.3, planned_ml_cm=0.25)
    assert line.delay_for("landed") == 0.0 and line.volume_per_length_ml_cm("planned") == 0.25
    for form in ("middle", "timed"):
        with pytest.raises(ValueError, match="no middle_ml_cm"):
            line.volume_per_length_ml_cm(form)
    with pytest.raises(ValueError, match="no middle_ml_cm and flow_delay_s"):
        line.delay_for("timed")
    timed = CalibrationLine(12.0, 0.3, 0.25, 15.0, 0.28, 0.11)
    assert timed.delay_for("timed") == 0.11 and timed.volume_per_length_ml_cm("timed") == 0.28
    assert timed.delay_for("middle") == 0.0  # only 'timed' moves the flow


def test_a_recorded_label_reads_back_as_written(tmp_path):
    from ka.testline import read_test_line

    line = CalibrationLine(12.0, 0.3, 0.25, 15.0, 0.28, -0.07)
    path = tmp_path / "test_line_x.json"
    path.write_text(json.dumps({**line.to_json(), "form": "landed", "used": True}))
    assert read_test_line(path) == line
    older = CalibrationLine(12.0, 0.3, 0.25)  # a record from before the middle and the delay were kept
    path.write_text(json.dumps(older.to_json()))
    assert read_test_line(path) == older


def test_an_uneven_line_is_named_and_an_even_one_is_not():
    even = CalibrationLine(12.0, 0.30, 0.25, 15.0, 0.28)
    assert even.uneven_note("ketchup") is None
    assert CalibrationLine(12.0, 0.30, 0.25).uneven_note("ketchup") is None  # an older record: nothing to tell
    for middle in (0.2, 0.4):  # a third short, a third over
        note = CalibrationLine(12.0, 0.30, 0.25, 15.0, middle).uneven_note("ketchup")
        assert note is not None and note.startswith("warning: ketchup's test line came out uneven")
