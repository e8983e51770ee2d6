"""The run summary shows the 80 % band of each sauce's predicted width at its targets, and
nothing for a model without bands (issue 13)."""

from __future__ import annotations

import numpy as np

from fit.model import Prediction
from ka.cellconfig import CellConfig
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.planner import SauceCurves, plan_line
from run.runner import ExploredSauce, summary_lines

W = STACKING_WIDTHS_MM
LAM = 0.0015 * W**2 + 0.01 * W
Q = 1.2 * (1.0 - np.exp(-FLOW_T_S / 0.8)) * np.exp(-FLOW_T_S / 30.0)


def _summary(curves: SauceCurves) -> list[str]:
    # The summary reads the name, the properties, the distance and the curves only.
    prediction = Prediction(FLOW_T_S, Q, W, LAM, {"viscosity_cp_at_10_per_s": 4000.0, "fill_ml": 350.0})
    explored = ExploredSauce("mayo", None, 700.0, np.zeros(33), 1.2, prediction, curves)  # type: ignore[arg-type]
    plan = plan_line(curves, CellConfig(), length_mm=100.0, width_mm=10.0, sauce="mayo")
    return summary_lines({"mayo": explored}, plan)


def test_the_summary_shows_the_width_band_at_the_target():
    curves = SauceCurves(
        FLOW_T_S,
        Q,
        W,
        LAM,
        flow_band_ml_s=np.stack([Q * 0.9, Q * 1.1]),
        stacking_band_ml_cm=np.stack([LAM * 0.95, LAM * 1.05]),
    )
    lines = _summary(curves)
    (band,) = [line for line in lines if "band" in line and not line.startswith("warning")]
    assert band.startswith("mayo: width 10 mm target: 80 % band ")
    low, high = (float(v) for v in band.rsplit(" ", 2)[1].split("-"))
    assert 8.5 < low < 10.0 < high < 11.5


def test_no_band_no_band_line():
    assert not any("band" in line for line in _summary(SauceCurves(FLOW_T_S, Q, W, LAM)))
