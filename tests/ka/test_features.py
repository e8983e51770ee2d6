"""The 33-D liquid feature against signals whose feature is known by hand."""

from __future__ import annotations

import numpy as np
import pytest

from ka.config import DEFAULT_SQUEEZE
from ka.dataset_records import Exploration, Squeeze, Trial
from ka.features import (
    FEATURE_DIM,
    ROTATION_SAMPLE_T_S,
    SPECTRUM_FREQ_HZ,
    apply_feature_matrices,
    feature_from_trial,
    feature_matrices,
    feature_names,
    features_of,
    liquid_feature,
)

# Rounding only: every operation is a sum or an FFT of ~10^4 terms of size <= 1.
EXACT = 1e-12
# A sinusoid of an integer number of cycles in the pause, on an rFFT bin, through a
# periodic Hann window reads A on its bin, A/2 on the two neighbours and exactly 0
# elsewhere; resampling onto a grid that coincides with the samples to ~1e-16 s and the
# FFT leave ~1e-14. 1e-10 N·m is far below any real torque resolution (~1e-3 N·m).
SPECTRAL_EXACT_NM = 1e-10
# 1000 Hz rotation clock (the reference protocol), 11 s record ending at 10.999 s.
T_1000 = np.arange(11000) / 1000.0


def _spectrum(feature: np.ndarray) -> np.ndarray:
    return feature[11:32]


def _slot(freq_hz: float) -> int:
    (idx,) = np.flatnonzero(np.isclose(SPECTRUM_FREQ_HZ, freq_hz))
    return int(idx)


def _pause_sine(t: np.ndarray, freq_hz: float, amp_nm: float) -> np.ndarray:
    """A ramp during the rotation, then an offset sinusoid that starts at 1 s."""
    return np.where(t < 1.0, t, 0.3 + amp_nm * np.sin(2 * np.pi * freq_hz * (t - 1.0)))


def test_names_constants_and_layout():
    names = feature_names()
    assert FEATURE_DIM == 33 and len(names) == 33 and len(set(names)) == 33
    assert names[0] == "torque_0.0s" and names[10] == "torque_1.0s"
    assert names[11] == "spectrum_0.10hz" and names[12] == "spectrum_0.22hz"
    assert names[31] == "spectrum_2.50hz" and names[32] == "total_mass_g"
    np.testing.assert_allclose(ROTATION_SAMPLE_T_S, np.arange(11) / 10, atol=EXACT)
    # 21 evenly spaced from 0.1 to 2.5 Hz is a 0.12 Hz step.
    np.testing.assert_allclose(np.diff(SPECTRUM_FREQ_HZ), 0.12, atol=EXACT)
    f = liquid_feature(T_1000, np.zeros_like(T_1000), 412.5)
    assert f.shape == (33,) and f.dtype == np.float64
    assert f[32] == 412.5  # the mass is passed through untouched


def test_sinusoid_1p3hz_at_1000hz():
    amp = 0.05
    spec = _spectrum(liquid_feature(T_1000, _pause_sine(T_1000, 1.3, amp), 300.0))
    k = _slot(1.3)
    assert spec[k] == pytest.approx(amp, abs=SPECTRAL_EXACT_NM)
    # 1.18 Hz and 1.42 Hz lie 0.2 of a bin beyond the neighbour bins 1.2 / 1.4 Hz (A/2)
    # towards bins that read 0: linear interpolation gives 0.8 · A/2 = 0.4 A.
    assert spec[k - 1] == pytest.approx(0.4 * amp, abs=SPECTRAL_EXACT_NM)
    assert spec[k + 1] == pytest.approx(0.4 * amp, abs=SPECTRAL_EXACT_NM)
    far = np.abs(SPECTRUM_FREQ_HZ - 1.3) > 0.2
    assert np.all(np.abs(spec[far]) < SPECTRAL_EXACT_NM)
    assert np.argmax(spec) == k


def test_sinusoid_0p7hz_at_250hz():
    t = np.arange(2750) / 250.0
    amp = 0.02
    spec = _spectrum(liquid_feature(t, _pause_sine(t, 0.7, amp), 150.0))
    k = _slot(0.7)
    assert spec[k] == pytest.approx(amp, abs=SPECTRAL_EXACT_NM)
    assert spec[k - 1] == pytest.approx(0.4 * amp, abs=SPECTRAL_EXACT_NM)  # 0.58 Hz
    assert spec[k + 1] == pytest.approx(0.4 * amp, abs=SPECTRAL_EXACT_NM)  # 0.82 Hz
    far = np.abs(SPECTRUM_FREQ_HZ - 0.7) > 0.2
    assert np.all(np.abs(spec[far]) < SPECTRAL_EXACT_NM)


def test_irregular_clock_is_resampled():
    # ±0.3 ms jitter on a 1 ms clock. The pause is resampled at the median rate (here
    # 998.6 Hz) over the samples the record holds, so the window lasts T_w = N/fs, a hair
    # under 10 s, and bin 13 sits at 13/T_w instead of 1.3 Hz: the 1.3 Hz slot then
    # interpolates a fraction eps = 13 − 1.3·T_w of a bin towards bin 12 (which reads A/2),
    # reading A·(1 − eps/2) (eps ≈ 3e-4 -> 8.6e-6 N·m below A). What is left is the
    # linear-resampling error, at most A(2πf)²Δ²/8 = 0.05·8.17²·(1.6e-3)²/8 ≈ 1.1e-6 N·m
    # for gaps up to 1.6 ms: hence 2e-6 N·m. The sinusoid runs through the whole record
    # here: a jump at 1 s would put the interpolated edge sample anywhere between sides.
    rng = np.random.default_rng(3)
    t = T_1000 + rng.uniform(-3e-4, 3e-4, T_1000.size)
    t[0] = 0.0
    amp = 0.05
    tau = 0.3 + amp * np.sin(2 * np.pi * 1.3 * (t - 1.0))
    spec = _spectrum(liquid_feature(t, tau, 300.0))

    fs = 1.0 / np.median(np.diff(t))
    n = int(np.floor((t[-1] - 1.0) * fs)) + 1  # the record ends before 11 s
    eps = 13.0 - 1.3 * n / fs
    assert 0.0 < eps < 1e-3
    assert spec[_slot(1.3)] == pytest.approx(amp * (1.0 - eps / 2.0), abs=2e-6)
    far = np.abs(SPECTRUM_FREQ_HZ - 1.3) > 0.2
    # Far slots (>= 2 bins away) see the off-bin sinusoid through the Hann response
    # W(d) = sinc(d)/(1 − d²), whose slope at d = k is 1/(k(k² − 1)): at most A·eps/6
    # (≈ 2.8e-6 N·m), plus the resampling error (1e-7 N·m is ample for the spread part).
    assert np.all(spec[far] < amp * eps / 6.0 + 1e-7)


def test_step_at_half_second():
    tau = (T_1000 >= 0.5).astype(float)
    rot = liquid_feature(T_1000, tau, 1.0)[:11]
    # The 0.5 s window [0.45, 0.55] holds 101 samples: 0.450…0.499 (50 zeros) and
    # 0.500…0.550 (51 ones) -> 51/101.
    expected = np.where(ROTATION_SAMPLE_T_S < 0.45, 0.0, 1.0)
    expected[5] = 51.0 / 101.0
    np.testing.assert_allclose(rot, expected, atol=EXACT)


def test_linear_ramp_and_clipped_first_window():
    rot = liquid_feature(T_1000, T_1000.copy(), 1.0)[:11]
    # Symmetric windows average a ramp to their centre; the t = 0 window is clipped to
    # [0, 0.05] s, so it averages to 0.025 s.
    expected = ROTATION_SAMPLE_T_S.copy()
    expected[0] = 0.025
    np.testing.assert_allclose(rot, expected, atol=EXACT)


def test_sparse_sampling_interpolates_empty_windows():
    t = np.arange(56) / 5.0  # 5 Hz: windows at 0.1, 0.3, … s hold no sample
    rot = liquid_feature(t, t**2, 1.0)[:11]
    # Windows on a sample read it (t² at 0, 0.2, …); empty ones interpolate linearly
    # between the neighbours, e.g. 0.1 s -> (0 + 0.04)/2 = 0.02 (not 0.1² = 0.01).
    expected = [0.0, 0.02, 0.04, 0.1, 0.16, 0.26, 0.36, 0.5, 0.64, 0.82, 1.0]
    np.testing.assert_allclose(rot, expected, atol=EXACT)


def test_matrix_form_matches_reference():
    # Same definition as linear operators (for the JAX model): agreement to rounding on a
    # broadband signal with an irregular clock and a shortened (6 s) pause.
    rng = np.random.default_rng(0)
    t = np.arange(7000) / 1000.0 + rng.uniform(-2e-4, 2e-4, 7000)
    t[0] = 0.0
    tau = rng.normal(size=t.size) + np.sin(2 * np.pi * 0.9 * t)
    ops = feature_matrices(t)
    np.testing.assert_allclose(apply_feature_matrices(ops, tau, 250.0), liquid_feature(t, tau, 250.0), atol=EXACT)


def _trial(trial_id: str, t: np.ndarray, tau: np.ndarray, mass: float) -> Trial:
    squeeze = Squeeze(
        t_s=np.array([0.0, 17.0]),
        gripper_mm=np.array(DEFAULT_SQUEEZE.gripper_mm[:2]),
        wrist_force_n=np.zeros(2),
        scale_t_s=np.array([0.0, 17.0]),
        scale_mass_g=np.zeros(2),
    )
    return Trial(
        id=trial_id,
        liquid="water",
        fill_ml=300.0,
        total_mass_g=mass,
        explore=Exploration(t_s=t, angle_rad=np.zeros_like(t), torque_nm=tau),
        squeeze=squeeze,
    )


def test_trials_helpers():
    a = _trial("t00001", T_1000, _pause_sine(T_1000, 1.3, 0.05), 338.0)
    b = _trial("t00002", T_1000, T_1000.copy(), 420.0)
    feats = features_of([a, b])
    assert feats.shape == (2, 33)
    np.testing.assert_array_equal(feats[0], liquid_feature(T_1000, a.explore.torque_nm, 338.0))
    np.testing.assert_array_equal(feats[1], feature_from_trial(b))
    assert features_of([]).shape == (0, 33)
    short = _trial("t00003", T_1000[:2000], T_1000[:2000], 1.0)
    with pytest.raises(ValueError, match=r"^trial t00003: exploration record ends at 1\.999 s"):
        features_of([a, short])


@pytest.mark.parametrize(
    ("t", "tau", "message"),
    [
        (np.arange(900) / 1000.0, np.zeros(900), r"ends at 0\.899 s, before the end of the 1 s rotation"),
        (
            np.arange(2500) / 1000.0,
            np.zeros(2500),
            r"ends at 2\.499 s: the pause after the rotation must cover at least 2\.0 s",
        ),
        (T_1000, np.zeros(10999), r"torque_nm has shape \(10999,\) but t_s has shape \(11000,\)"),
        (T_1000 + 0.2, np.zeros(11000), r"starts at 0\.200 s, after the first feature window"),
        (T_1000[::-1], np.zeros(11000), r"t_s must increase strictly"),
        (T_1000, np.r_[np.nan, np.zeros(10999)], r"torque_nm contains NaN"),
        (np.arange(34) / 3.0, np.zeros(34), r"sample rate 3 Hz is below 5 Hz"),
    ],
)
def test_bad_input(t, tau, message):
    with pytest.raises(ValueError, match=message):
        liquid_feature(t, tau, 300.0)


def test_bad_mass():
    with pytest.raises(ValueError, match=r"total_mass_g must be a finite number"):
        liquid_feature(T_1000, np.zeros_like(T_1000), float("nan"))
