"""The ``ka.predictions/1`` reader: documents written by ``fit.predict`` read back as written
(with and without uncertainty bands), and broken ones are refused in one line that names the
trial, the key and the fix."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from fit.model import BAND_LEVEL, PROPERTY_KEYS, Prediction
from fit.predict import predictions_document
from ka import predictions as kp
from ka import uncertainty
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.predictions import PredictionsError, predictions_from_document, read_predictions

Q = 1.2 * (1.0 - np.exp(-FLOW_T_S / 0.8))
LAM = 0.0015 * STACKING_WIDTHS_MM**2 + 0.01 * STACKING_WIDTHS_MM
PROPS = {"viscosity_cp_at_10_per_s": 5000.0, "fill_ml": 320.0, "density_g_ml": 1.1}


def prediction(bands: bool) -> Prediction:
    return Prediction(
        FLOW_T_S.copy(),
        Q,
        STACKING_WIDTHS_MM.copy(),
        LAM,
        dict(PROPS),
        flow_band_ml_s=np.stack([np.maximum(Q - 0.2, 0.0), Q + 0.2]) if bands else None,
        stacking_band_ml_cm=np.stack([LAM / 1.2, LAM * 1.2]) if bands else None,
    )


@pytest.fixture
def doc() -> dict:
    """A two-trial document as fit.predict writes it: t1 with bands, t2 without."""
    return json.loads(json.dumps(predictions_document("m", ["t1", "t2"], [prediction(True), prediction(False)])))


def test_the_contract_constants_are_the_writers():
    assert kp.PROPERTY_KEYS == PROPERTY_KEYS
    assert uncertainty.BAND_LEVEL == BAND_LEVEL


def test_a_written_file_reads_back_with_and_without_bands(tmp_path, doc):
    path = tmp_path / "pred.json"
    path.write_text(json.dumps(doc))
    got = read_predictions(path)
    assert got.model == "m" and list(got.trials) == ["t1", "t2"]
    np.testing.assert_allclose(got.flow_t_s, FLOW_T_S)
    np.testing.assert_allclose(got.widths_mm, STACKING_WIDTHS_MM, atol=1e-6)
    t1, t2 = got.trials["t1"], got.trials["t2"]
    np.testing.assert_array_equal(t1.flow_ml_s, Q)
    np.testing.assert_array_equal(t1.stacking_ml_cm, LAM)
    assert t1.properties["fill_ml"] == 320.0 and t1.properties["yield_stress_pa"] is None
    assert t1.flow_band is not None and t1.flow_band.level == BAND_LEVEL
    np.testing.assert_array_equal(t1.flow_band.as_array(), prediction(True).flow_band_ml_s)
    np.testing.assert_array_equal(t1.stacking_band.as_array(), prediction(True).stacking_band_ml_cm)
    assert t2.flow_band is None and t2.stacking_band is None
    assert "flow_band_ml_s" not in doc["trials"]["t2"]


def test_null_curve_values_read_as_unknown(doc):
    # fit.predict writes the +GT stacking of a liquid without stacking measurements as null.
    doc["trials"]["t2"]["stacking_volume_per_length_ml_cm"] = [None] * 10
    assert np.all(np.isnan(predictions_from_document(doc).trials["t2"].stacking_ml_cm))


def test_unknown_keys_are_ignored(doc):
    doc["comment"] = "x"
    doc["trials"]["t1"]["extra"] = {"anything": 1}
    assert predictions_from_document(doc).trials["t1"].flow_band is not None


def _set(doc: dict, path: tuple, value) -> dict:
    out = copy.deepcopy(doc)
    node = out
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return out


_DELETE = object()
FLOW_BAND = ("trials", "t1", "flow_band_ml_s")
STACK_BAND = ("trials", "t1", "stacking_band_volume_per_length_ml_cm")


@pytest.mark.parametrize(
    "path, value, phrase",
    [
        (("format",), "ka.predictions/2", "not a predictions file"),
        (("flow_t_s",), list(range(17)), "'flow_t_s' must be the 18 contract knots"),
        (("stacking_thickness_mm",), [5.0] * 10, "'stacking_thickness_mm' must be the 10 contract knots"),
        (("trials",), {}, "'trials' must be a non-empty object"),
        (("trials", "t2", "flow_ml_s"), [0.1] * 17, "trial t2: 'flow_ml_s' must be a list of 18 numbers, got 17"),
        (("trials", "t2", "stacking_volume_per_length_ml_cm"), _DELETE, "trial t2: missing 'stacking_volume"),
        (("trials", "t2", "flow_ml_s", 3), "fast", r"trial t2: 'flow_ml_s'\[3\] is 'fast'"),
        (("trials", "t2", "properties", "fill_ml"), _DELETE, "trial t2: 'properties' lacks fill_ml"),
        (("trials", "t2", "properties", "fill_ml"), "full", "trial t2: property 'fill_ml' is 'full'"),
        ((*FLOW_BAND, "low"), [0.0] * 17, r"trial t1: 'flow_band_ml_s': 'low' must be a list of 18 numbers"),
        ((*FLOW_BAND, "high", 4), float("nan"), r"trial t1: 'flow_band_ml_s': 'high'\[4\] is nan"),
        ((*FLOW_BAND, "high"), _DELETE, "trial t1: 'flow_band_ml_s': missing 'high'"),
        ((*FLOW_BAND, "level"), 80, r"'level' must be a number in \(0, 1\)"),
        ((*FLOW_BAND, "level"), _DELETE, r"'level' must be a number in \(0, 1\)"),
        (FLOW_BAND, [1, 2], "trial t1: 'flow_band_ml_s' must be an object"),
        ((*STACK_BAND, "low"), (LAM * 1.5).tolist(), "has low above high at index 0"),
        ((*STACK_BAND, "low"), (LAM * 1.1).tolist(), "does not hold the prediction at index 0"),
        ((*STACK_BAND, "low"), (LAM * 0 - 0.1).tolist(), "must be positive"),
    ],
)
def test_a_broken_document_is_refused_in_one_line(doc, path, value, phrase):
    with pytest.raises(PredictionsError, match=phrase) as err:
        predictions_from_document(_set(doc, path, value), "pred.json")
    message = str(err.value)
    assert message.startswith("pred.json: ") and "\n" not in message
    if path[0] == "trials" and len(path) > 2:  # a trial's problem names the fix too
        assert "python -m fit.predict" in message


def test_a_prediction_just_outside_its_band_is_refused_beyond_json_rounding(doc):
    low = np.array(doc["trials"]["t1"]["flow_band_ml_s"]["low"])
    q = np.array(doc["trials"]["t1"]["flow_ml_s"])
    at = int(np.argmax(q))
    within, beyond = low.copy(), low.copy()
    within[at], beyond[at] = q[at] + 5e-7, q[at] + 1e-4
    predictions_from_document(_set(doc, (*FLOW_BAND, "low"), within.tolist()))
    with pytest.raises(PredictionsError, match=f"does not hold the prediction at index {at}"):
        predictions_from_document(_set(doc, (*FLOW_BAND, "low"), beyond.tolist()))


def test_a_missing_or_unreadable_file_says_so(tmp_path):
    with pytest.raises(PredictionsError, match="no such predictions file"):
        read_predictions(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(PredictionsError, match="not a readable JSON"):
        read_predictions(tmp_path / "bad.json")


def _calibrated_doc() -> dict:
    from fit.model import SauceCalibration

    after = {**PROPS, "viscosity_cp_at_10_per_s": 6100.0}
    cal = SauceCalibration("t9", np.zeros(5), dict(PROPS), after, 0.21, 0.04, np.zeros(FLOW_T_S.size))
    p = Prediction(FLOW_T_S.copy(), Q, STACKING_WIDTHS_MM.copy(), LAM, after, calibration=cal)
    return json.loads(json.dumps(predictions_document("m", ["t1"], [p])))


def test_a_calibrated_entry_reads_back_with_its_calibration():
    doc = _calibrated_doc()
    assert doc["trials"]["t1"]["calibrated"] is True
    cal = predictions_from_document(doc).trials["t1"].calibration
    assert cal is not None and cal.trial == "t9"
    assert cal.before["viscosity_cp_at_10_per_s"] == 5000.0 and cal.after["viscosity_cp_at_10_per_s"] == 6100.0
    assert cal.before["yield_stress_pa"] is None  # unknown keys are written as null, never omitted


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.update(calibrated="yes"), "'calibrated' must be true or false"),
        (lambda t: t.pop("calibration"), "'calibration' must be an object naming its 'trial'"),
        (lambda t: t["calibration"].pop("trial"), "'calibration' must be an object naming its 'trial'"),
        (lambda t: t["calibration"]["after"].pop("fill_ml"), "lacks fill_ml"),
        (lambda t: t["calibration"]["before"].update(fill_ml="full"), "property 'fill_ml' is 'full'"),
    ],
)
def test_a_broken_calibration_is_refused_naming_the_trial(edit, message):
    doc = _calibrated_doc()
    edit(doc["trials"]["t1"])
    with pytest.raises(PredictionsError, match="trial t1") as exc:
        predictions_from_document(doc)
    assert message in str(exc.value) and "\n" not in str(exc.value)
