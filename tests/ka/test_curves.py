"""Measured and predicted curves against cases whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from ka.curves import (
    FLOW_T_S,
    STACKING_WIDTHS_MM,
    curve_error,
    flow_at,
    measured_flow_curve,
    measured_flow_operator,
    measured_stacking_curve,
    volume_per_length_at,
    width_at,
)

# Rounding only (sums of a few float64 terms of size <= 100).
EXACT = 1e-12
DENSITY_G_ML = 1.1
# The reference scale: 0.1 g display step, plus 0.02 g of Gaussian noise (seeded).
SCALE_STEP_G = 0.1
SCALE_NOISE_G = 0.02


def _flow(t):
    """Synthetic flow, ml/s: q(t) = 2·exp(−t/3) + 0.4."""
    return 2.0 * np.exp(-t / 3.0) + 0.4


def _mass(t):
    """Scale mass, g, for _flow: ρ·∫₀ᵗ q = ρ·(6(1 − exp(−t/3)) + 0.4 t)."""
    return DENSITY_G_ML * (6.0 * (1.0 - np.exp(-t / 3.0)) + 0.4 * t)


def _scale(mass_g, t, seed=0):
    rng = np.random.default_rng(seed)
    noisy = mass_g + rng.normal(0.0, SCALE_NOISE_G, t.size)
    return np.round(noisy / SCALE_STEP_G) * SCALE_STEP_G


def _quiet_slow_record(rate_hz: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """0.02 g/s read at 50 Hz by a noiseless 0.1 g scale: GCV would interpolate the
    staircase, so the smoothing sits at the bandwidth floor."""
    t = np.arange(0.1, 17.3, 1.0 / rate_hz)
    return t, np.round(0.02 * t / SCALE_STEP_G) * SCALE_STEP_G


# The 50 Hz record is 6 s long: scipy's own GCV takes 7 s on the whole squeeze's 860 samples.
@pytest.mark.parametrize(
    ("rate_hz", "seed", "end_s"), [(5.0, 0, 17.3), (5.0, 1, 17.3), (20.0, 2, 17.3), (50.0, 3, 6.1)]
)
def test_gcv_smoothing_is_scipys(rate_hz, seed, end_s):
    """The smoothing GCV picks (ka.curves._gcv_lam, the O(S)-per-λ criterion) is the one
    scipy's make_smoothing_spline(lam=None) picks on the same noisy record, and so is the
    flow curve read through it; scipy's λ is recovered from its spline by the jump of the
    third derivative at each sample, (y_i − f(x_i))/λ."""
    from scipy.interpolate import make_smoothing_spline

    from ka.curves import _gcv_lam

    t = np.arange(0.1, end_s, 1.0 / rate_hz)
    mass = _scale(_mass(t), t, seed)
    scipy_fit = make_smoothing_spline(t, mass)
    residual = mass - scipy_fit(t)
    third = scipy_fit.derivative(3)(0.5 * (t[1:] + t[:-1]))
    jump = np.concatenate([third[:1], np.diff(third), -third[-1:]])
    scipy_lam = float(np.sum(residual**2) / np.sum(residual * jump))
    # Both searches stop within Brent's absolute tolerance of λ, 1e-5 (a 50 Hz record's GCV
    # is flat near its minimum).
    assert _gcv_lam(t, mass) == pytest.approx(scipy_lam, abs=2e-5)
    knots = FLOW_T_S[FLOW_T_S <= t[-1]]
    ours = make_smoothing_spline(t, mass, lam=_gcv_lam(t, mass)).derivative()(knots)
    np.testing.assert_allclose(ours, scipy_fit.derivative()(knots), atol=1e-5)


@pytest.mark.parametrize("record", ["gcv", "floor"])
def test_flow_operator_is_the_curve_as_a_linear_map(record):
    """measured_flow_curve is linear in the masses once the record's own smoothing is set
    (GCV's on a noisy 5 Hz record, the bandwidth floor on a quiet slow one): the operator
    gives the same curve from the mass over the density, twice the record reads twice the
    flow, and a tare reads none."""
    if record == "gcv":
        t = np.arange(0.1, 17.3, 0.2)
        mass = _scale(_mass(t), t)
    else:
        t, mass = _quiet_slow_record()
    op = measured_flow_operator(t, mass)
    assert op.shape == (18, t.size)
    np.testing.assert_allclose(op @ (mass / DENSITY_G_ML), measured_flow_curve(t, mass, DENSITY_G_ML), atol=1e-9)
    np.testing.assert_allclose(op @ (2.0 * mass), 2.0 * (op @ mass), atol=1e-9)
    assert np.all(np.abs(op @ np.ones(t.size)) < 1e-9)


def test_constants():
    np.testing.assert_array_equal(FLOW_T_S, np.arange(18.0))
    np.testing.assert_allclose(STACKING_WIDTHS_MM, 5.0 + np.arange(10) * 15.0 / 9.0, atol=EXACT)


@pytest.mark.parametrize(
    ("rate_hz", "max_tol", "rms_tol"),
    # Tolerances, ml/s, on 1…16 s: the worst over 40 seeds (prototype) rounded up — 5 Hz:
    # max 0.093, RMS 0.044; 20 Hz: max 0.057, RMS 0.029. For scale: the paper's own
    # prediction error is 0.096 ml/s, so the ground truth is well inside it. Seed 0 reads
    # 0.039 / 0.016 (5 Hz) and 0.031 / 0.014 (20 Hz).
    [(5.0, 0.1, 0.05), (20.0, 0.06, 0.03)],
)
def test_flow_from_known_integral(rate_hz, max_tol, rms_tol):
    t = np.arange(0.0, 17.0 + 1e-9, 1.0 / rate_hz)
    flow = measured_flow_curve(t, _scale(_mass(t), t), DENSITY_G_ML)
    assert flow.shape == (18,) and flow.dtype == np.float64
    err = flow[1:17] - _flow(FLOW_T_S[1:17])
    assert np.max(np.abs(err)) < max_tol
    assert np.sqrt(np.mean(err**2)) < rms_tol


def test_flow_of_exact_quadratic():
    # Noise-free mass ρ(a t + b t²/2) -> flow a + b t. Away from the ends the cubic
    # smoothing spline reproduces it (its equivalent kernel is of 4th order). The natural
    # end condition f'' = 0 bends the fit near each end, an error that shrinks 50-fold
    # or more per second inwards: 0.014 ml/s at 0 / 17 s, 5.5e-5 at 1 / 16 s, 1.2e-6 at
    # 2 / 15 s, 4.5e-9 at 3 / 14 s. Tolerances: 1e-7 on 3…14 s, 1e-5 at 2 / 15 s, 1e-3 at
    # 1 / 16 s, 0.03 at the ends (2–20× the values seen; the data are exact).
    t = np.arange(0.0, 17.0 + 1e-9, 0.2)
    a, b = 0.5, 0.1
    flow = measured_flow_curve(t, DENSITY_G_ML * (a * t + b * t**2 / 2.0), DENSITY_G_ML)
    err = np.abs(flow - (a + b * FLOW_T_S))
    assert np.all(err[3:15] < 1e-7)
    assert np.all(err[[2, 15]] < 1e-5)
    assert np.all(err[[1, 16]] < 1e-3)
    assert np.all(err[[0, 17]] < 0.03)


def test_flat_scale_reads_zero_flow_at_start():
    # The liquid reaches the scale only after 1 s. 0.1 ml/s: the spread of the 0 s value
    # over 40 seeds is ±0.08 ml/s (a spline's end slope is its noisiest reading); seed 0
    # gives −0.04. A flat noise-free record reads 0 to rounding.
    tt = np.linspace(0.0, 18.0, 18001)
    q = np.where(tt < 1.0, 0.0, 1.5 * (1.0 - np.exp(-(tt - 1.0) / 0.5)))
    volume_ml = np.concatenate([[0.0], np.cumsum(0.5 * (q[1:] + q[:-1]) * np.diff(tt))])
    mass_fine = DENSITY_G_ML * volume_ml
    t = np.arange(0.0, 17.0 + 1e-9, 0.2)
    flow = measured_flow_curve(t, _scale(np.interp(t, tt, mass_fine), t), DENSITY_G_ML)
    assert abs(flow[0]) < 0.1
    flat = measured_flow_curve(t, np.full(t.size, 3.7), DENSITY_G_ML)
    np.testing.assert_allclose(flat, 0.0, atol=1e-9)


def test_suck_back_keeps_its_sign():
    # q(t) = 0.5·cos(πt/17) ml/s turns negative after 8.5 s (the mass falls): the measured
    # curve must follow it below zero, not be clipped. 0.05 ml/s: the noise level of the
    # 5 Hz test above (RMS 0.044 worst case), on a smoother curve.
    t = np.arange(0.0, 17.0 + 1e-9, 0.2)
    mass = DENSITY_G_ML * 0.5 * 17.0 / np.pi * np.sin(np.pi * t / 17.0)
    flow = measured_flow_curve(t, _scale(mass, t), DENSITY_G_ML)
    true = 0.5 * np.cos(np.pi * FLOW_T_S / 17.0)
    np.testing.assert_allclose(flow, true, atol=0.05)
    assert np.all(flow[12:] < -0.1)


def test_flow_ends_are_held_then_refused():
    t = np.arange(0.2, 16.8 + 1e-9, 0.2)  # starts and ends 0.2 s inside the 17 s squeeze
    mass = _scale(_mass(t), t)
    flow = measured_flow_curve(t, mass, DENSITY_G_ML)
    inner = measured_flow_curve(t, mass, DENSITY_G_ML, t_s=np.array([0.2, 16.8]))
    assert flow[0] == inner[0] and flow[-1] == inner[1]  # held at the end samples
    short = np.arange(0.0, 15.0 + 1e-9, 0.2)
    with pytest.raises(ValueError, match=r"flow wanted at 16…17 s but the scale record covers 0…15 s"):
        measured_flow_curve(short, _scale(_mass(short), short), DENSITY_G_ML)
    held = measured_flow_curve(short, _scale(_mass(short), short), DENSITY_G_ML, max_hold_s=2.0)
    assert held[16] == held[15] == held[17]


@pytest.mark.parametrize(
    ("t", "m", "rho", "message"),
    [
        (np.arange(4.0), np.zeros(4), 1.0, r"scale_t_s must be a 1-D array of at least 5 values"),
        (np.arange(20.0), np.zeros(19), 1.0, r"scale_mass_g has 19 samples but scale_t_s has 20"),
        (np.r_[0.0, 0.0, np.arange(2.0, 20.0)], np.zeros(20), 1.0, r"scale_t_s must increase strictly"),
        (np.arange(20.0), np.zeros(20), 0.0, r"density_g_ml must be a finite positive number"),
        (np.arange(20.0), np.r_[np.nan, np.zeros(19)], 1.0, r"scale_mass_g contains NaN"),
    ],
)
def test_flow_bad_input(t, m, rho, message):
    with pytest.raises(ValueError, match=message):
        measured_flow_curve(t, m, rho)


def _vpl_power(w_mm):
    """A yield-stress-like stacking law, ml/cm: λ = 0.0056·w^1.5 (w in mm)."""
    return 0.0056 * w_mm**1.5


def test_stacking_recovers_exact_monotone_points():
    thick = np.linspace(4.0, 22.0, 12)
    got = measured_stacking_curve(_vpl_power(thick), thick)
    # PCHIP through 12 exact points 1.6 mm apart on a smooth curve: the interpolation
    # error measured here is 6.6e-5 ml/cm; 2e-4 ml/cm bounds it with margin and is 1/200
    # of the paper's stacking-curve error (0.039 ml/cm).
    np.testing.assert_allclose(got, _vpl_power(STACKING_WIDTHS_MM), atol=2e-4)


def test_stacking_linear_law_is_exact_with_extrapolation():
    # A straight line is reproduced by PCHIP and by the linear end segments, so the
    # widths 5…20 mm read outside the labels 7…16 mm come out exact too.
    thick = np.array([16.0, 7.0, 10.0, 13.0])  # unsorted on purpose
    vpl = 0.02 * thick - 0.05
    got = measured_stacking_curve(vpl, thick)
    np.testing.assert_allclose(got, 0.02 * STACKING_WIDTHS_MM - 0.05, atol=EXACT)


def test_stacking_noisy_labels_give_monotone_curve():
    # Hand case: (6, 0.2) and (8, 0.15) violate the order and pool to one knot at
    # (7, 0.175); the two streams at 12 mm average to 0.35.
    thick = np.array([4.0, 6.0, 8.0, 10.0, 12.0, 12.0, 14.0])
    vpl = np.array([0.10, 0.20, 0.15, 0.30, 0.32, 0.38, 0.45])
    got = measured_stacking_curve(vpl, thick, widths_mm=np.array([4.0, 7.0, 10.0, 12.0, 14.0]))
    np.testing.assert_allclose(got, [0.10, 0.175, 0.30, 0.35, 0.45], atol=EXACT)
    rng = np.random.default_rng(5)
    noisy_thick = np.linspace(4.0, 22.0, 12) + rng.normal(0.0, 1.0, 12)
    noisy = _vpl_power(noisy_thick) + rng.normal(0.0, 0.03, 12)
    curve = measured_stacking_curve(noisy, noisy_thick, np.linspace(5.0, 20.0, 200))
    assert np.all(np.diff(curve) >= 0.0)


@pytest.mark.parametrize(
    ("vpl", "thick", "message"),
    [
        (np.array([0.1, 0.2]), np.array([5.0, 6.0]), r"needs at least 3 labelled streams, got 2"),
        (np.array([0.1, 0.2, 0.3]), np.array([5.0, 6.0]), r"has 3 values but thickness_mm has 2"),
        (np.array([0.3, 0.2, 0.1]), np.array([5.0, 6.0, 7.0]), r"show no increase"),
        (np.array([0.1, -0.2, 0.3]), np.array([5.0, 6.0, 7.0]), r"must be positive"),
    ],
)
def test_stacking_bad_input(vpl, thick, message):
    with pytest.raises(ValueError, match=message):
        measured_stacking_curve(vpl, thick)


def test_width_inverts_volume_per_length():
    vpl_curve = _vpl_power(STACKING_WIDTHS_MM)
    w = np.linspace(5.0, 20.0, 301)
    back = width_at(volume_per_length_at(w, STACKING_WIDTHS_MM, vpl_curve), STACKING_WIDTHS_MM, vpl_curve)
    # Bisection to float resolution on a strictly increasing PCHIP: 1e-9 mm.
    np.testing.assert_allclose(back, w, atol=1e-9)
    np.testing.assert_allclose(width_at(vpl_curve, STACKING_WIDTHS_MM, vpl_curve), STACKING_WIDTHS_MM, atol=1e-9)
    w_out = np.array([2.0, 3.5, 22.0, 30.0])
    lam_out = volume_per_length_at(w_out, STACKING_WIDTHS_MM, vpl_curve, extrapolate=True)
    back_out = width_at(lam_out, STACKING_WIDTHS_MM, vpl_curve, extrapolate=True)
    np.testing.assert_allclose(back_out, w_out, atol=1e-9)


def test_stacking_helpers_refuse_out_of_range_and_non_monotone():
    vpl_curve = _vpl_power(STACKING_WIDTHS_MM)
    with pytest.raises(
        ValueError,
        match=r"width 30…30 mm is outside the curve's range 5–20 mm; "
        r"pass extrapolate=True",
    ):
        volume_per_length_at(30.0, STACKING_WIDTHS_MM, vpl_curve)
    with pytest.raises(ValueError, match=r"volume per length 1…1 ml/cm is outside"):
        width_at(1.0, STACKING_WIDTHS_MM, vpl_curve)
    bumpy = vpl_curve.copy()
    bumpy[4] = bumpy[5]
    with pytest.raises(ValueError, match=r"vpl_curve must increase strictly"):
        width_at(0.2, STACKING_WIDTHS_MM, bumpy)


def test_flow_at_interpolates_without_undershoot():
    knots = np.array([0.0, 0.0, 3.0, 0.2, 0.0, 0.0, 1.0, 1.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(flow_at(FLOW_T_S, FLOW_T_S, knots), knots, atol=EXACT)
    dense = flow_at(np.linspace(0.0, 17.0, 1701), FLOW_T_S, knots)
    assert dense.min() >= 0.0  # PCHIP stays between neighbouring knots
    batch = flow_at(np.array([0.5, 2.0]), FLOW_T_S, np.stack([knots, 2.0 * knots]))
    assert batch.shape == (2, 2) and batch[1, 1] == 6.0
    with pytest.raises(ValueError, match=r"time 18…18 s is outside the curve's range 0–17 s"):
        flow_at(18.0, FLOW_T_S, knots)
    assert flow_at(18.0, FLOW_T_S, knots, extrapolate=True) == knots[-1]


def test_curve_error_hand_cases():
    # 9 knots on 0…8: the five points 0, 2, 4, 6, 8 are knots, so the error is the mean
    # of |pred − true| there: (|1−0| + |2−2| + |0−3| + |5−5| + |1−3|)/5 = 6/5.
    x = np.arange(9.0)
    true = np.array([0.0, 9.0, 2.0, 9.0, 3.0, 9.0, 5.0, 9.0, 3.0])
    pred = np.array([1.0, -9.0, 2.0, 0.0, 0.0, 7.0, 5.0, 1.0, 1.0])
    assert curve_error(pred, true, x) == pytest.approx(1.2, abs=EXACT)
    # A ramp t/17 against 0 on the flow axis, read at 0, 4.25, 8.5, 12.75, 17 s:
    # (0 + 0.25 + 0.5 + 0.75 + 1)/5 = 0.5; evenly spaced knots make x optional.
    ramp = FLOW_T_S / 17.0
    assert curve_error(ramp, np.zeros(18), FLOW_T_S) == pytest.approx(0.5, abs=EXACT)
    assert curve_error(ramp, np.zeros(18)) == pytest.approx(0.5, abs=EXACT)
    both = curve_error(np.stack([ramp, 2.0 * ramp]), np.zeros(18))
    np.testing.assert_allclose(both, [0.5, 1.0], atol=EXACT)
    with pytest.raises(ValueError, match=r"same last axis"):
        curve_error(np.zeros(18), np.zeros(10))


def test_stacking_extrapolation_is_robust_to_one_misread_end_label():
    # Labels on a straight law up to 13 mm, the last one misread 0.4 mm too wide: the
    # extension to 20 mm follows the last three knots, not the last segment alone.
    thickness = np.array([5.0, 7.0, 9.0, 11.0, 13.0])
    vpl = 0.03 * thickness
    true_20 = 0.03 * 20.0
    misread = thickness.copy()
    misread[-2] += 0.4  # the 11 mm stream labelled 11.4 mm
    got_20 = measured_stacking_curve(vpl, misread, np.array([20.0]))[0]
    secant_slope = (vpl[-1] - vpl[-2]) / (misread[-1] - misread[-2])
    secant_20 = vpl[-1] + secant_slope * (20.0 - misread[-1])
    assert abs(got_20 - true_20) < 0.5 * abs(secant_20 - true_20)


# -- a stream's label and a stacking curve through one point --------------------------------


def test_a_stream_label_is_the_mass_landed_per_length_and_the_middle_width():
    from ka.curves import STREAM_SETTLE_S, stream_label

    t = np.linspace(0.0, 10.0, 51)
    mass = 2.0 * np.clip(t - 1.0, 0.0, None)  # 2 g/s from 1 s on
    widths = np.concatenate([np.full(20, 30.0), np.full(61, 8.0), np.full(20, 30.0)])  # blobs at both ends
    vpl, width = stream_label(t, mass, 2.0, 4.0, 100.0, widths, 1.25)
    landed_g = 2.0 * (4.0 + STREAM_SETTLE_S - 2.0)
    assert vpl == pytest.approx(landed_g / 1.25 / 10.0)
    assert width == pytest.approx(8.0)
    with pytest.raises(ValueError, match="NaN"):
        stream_label(t, mass * np.nan, 2.0, 4.0, 100.0, widths, 1.25)


def test_a_streams_middle_gets_the_share_of_its_volume_that_its_widths_need():
    """An even stream gives its landed volume per length back; one thin in the middle with a
    heavy end (a flow that came late) gives the middle the share its widths need, which a
    deposit made along the curve itself recovers exactly."""
    from ka.curves import middle_volume_per_length, width_at

    lam = 0.01 * STACKING_WIDTHS_MM**1.5
    even = np.full(101, 12.0)
    assert middle_volume_per_length(0.3, even, STACKING_WIDTHS_MM, lam) == pytest.approx(0.3)
    # The true deposit, ml/cm per mm of path: thin in the middle, a lump in the last fifth.
    laid = np.concatenate([np.full(80, 0.2), np.full(21, 0.8)])
    read = width_at(laid, STACKING_WIDTHS_MM, lam, extrapolate=True)
    landed = float(laid.mean())  # what the scale says: the whole line's volume over its length
    got = middle_volume_per_length(landed, read, STACKING_WIDTHS_MM, lam)
    assert got == pytest.approx(float(laid[20:81].mean()), rel=1e-6)
    assert landed > 1.4 * got  # the whole line's label reads the middle far too heavy
    # The curve's scale cancels: only its shape shares the volume out.
    assert middle_volume_per_length(landed, read, STACKING_WIDTHS_MM, 3.0 * lam) == pytest.approx(got)
    assert middle_volume_per_length(0.3, np.zeros(50), STACKING_WIDTHS_MM, lam) == 0.0  # nothing to see
    with pytest.raises(ValueError, match="NaN"):
        middle_volume_per_length(0.3, np.full(10, np.nan), STACKING_WIDTHS_MM, lam)


def test_a_stacking_curve_is_scaled_through_a_measured_point():
    from ka.curves import STACKING_FACTOR_LIMIT, stacking_through

    lam = 0.01 * STACKING_WIDTHS_MM**1.5
    scaled, factor = stacking_through(STACKING_WIDTHS_MM, lam, 10.0, 2.0 * 0.01 * 10.0**1.5)
    assert factor == pytest.approx(2.0, rel=1e-3)  # PCHIP through the knots, read between them
    np.testing.assert_allclose(scaled, factor * lam)
    # A line wider than the curve's last knot is read on its straight extension.
    _, wide = stacking_through(STACKING_WIDTHS_MM, lam, 24.0, float(lam[-1]))
    assert wide < 1.0
    for width, vpl, match in [
        (10.0, 0.0, "laid no sauce"),
        (float("nan"), 0.3, "not a measurement"),
        (10.0, 1.01 * STACKING_FACTOR_LIMIT * 0.01 * 10.0**1.5, "limit"),
    ]:
        with pytest.raises(ValueError, match=match):
            stacking_through(STACKING_WIDTHS_MM, lam, width, vpl)


def test_two_or_more_lines_also_tilt_the_stacking_curve():
    from ka.curves import STACKING_TILT_LIMIT, stacking_through_lines

    lam = 0.01 * STACKING_WIDTHS_MM**1.5
    # The truth goes as width^1.2 where the prediction says 1.5: lines at 7 and 14 mm on it.
    truth = lambda w: 0.02 * w**1.2  # noqa: E731
    curve, c = stacking_through_lines(STACKING_WIDTHS_MM, lam, [(7.0, truth(7.0)), (14.0, truth(14.0))])
    assert c.exponent == pytest.approx(-0.3, abs=5e-3) and c.ref_width_mm == pytest.approx(np.sqrt(98.0))
    np.testing.assert_allclose(curve, truth(STACKING_WIDTHS_MM), rtol=5e-3)
    np.testing.assert_allclose(c.at(STACKING_WIDTHS_MM) * lam, curve)
    assert c.factor == pytest.approx(truth(np.sqrt(98.0)) / (0.01 * 98.0**0.75), rel=5e-3)
    # Three lines with noise: the least-squares tilt, between the pairs'.
    three = [(6.0, truth(6.0) * 1.05), (10.0, truth(10.0)), (16.0, truth(16.0) * 0.97)]
    _, c3 = stacking_through_lines(STACKING_WIDTHS_MM, lam, three)
    assert -0.4 < c3.exponent < -0.3
    # One line: the factor alone, as stacking_through.
    one, c1 = stacking_through_lines(STACKING_WIDTHS_MM, lam, [(10.0, truth(10.0))])
    assert c1.exponent == 0.0 and np.array_equal(one, c1.factor * lam)
    steep = [(7.0, 0.01 * 7.0**1.5), (14.0, 0.01 * 14.0 ** (1.5 + 1.01 * STACKING_TILT_LIMIT) * 7.0 ** (-1.01))]
    for lines, match in [
        (steep, "tilt"),
        ([(10.0, 0.3), (10.2, 0.31)], "too alike"),
        ([], "none given"),
        ([(7.0, truth(7.0)), (14.0, 0.0)], "laid no sauce"),
    ]:
        with pytest.raises(ValueError, match=match):
            stacking_through_lines(STACKING_WIDTHS_MM, lam, lines)


def test_width_inverts_a_curve_with_a_nearly_flat_segment():
    # A segment rising by 1e-7 ml/cm between steep ones: Newton steps from its secant
    # overshoot the bracket there, and the bisection that replaces them must still land.
    vpl_curve = _vpl_power(STACKING_WIDTHS_MM)
    vpl_curve[6:] += 1.0
    vpl_curve[6] = vpl_curve[5] + 1e-7
    w = np.linspace(5.0, 20.0, 601)
    back = width_at(volume_per_length_at(w, STACKING_WIDTHS_MM, vpl_curve), STACKING_WIDTHS_MM, vpl_curve)
    lam = volume_per_length_at(back, STACKING_WIDTHS_MM, vpl_curve)
    # Where the curve is flat a width is only as exact as the volume it is read from.
    np.testing.assert_allclose(lam, volume_per_length_at(w, STACKING_WIDTHS_MM, vpl_curve), atol=1e-13)
    steep = (w <= STACKING_WIDTHS_MM[5]) | (w >= STACKING_WIDTHS_MM[6])
    np.testing.assert_allclose(back[steep], w[steep], atol=1e-9)


@pytest.mark.parametrize("shape", [(12,), (3, 12), (2, 2, 12), (2,)])
def test_the_planners_pchip_is_scipys_to_the_bit(shape):
    from scipy.interpolate import PchipInterpolator

    from ka.curves import _pchip

    rng = np.random.default_rng(7)
    for _ in range(50):
        x = np.cumsum(rng.uniform(0.05, 2.0, shape[-1]))
        # Sign changes, zero runs and monotone rows: each branch of the slope rule.
        y = rng.normal(size=shape) * (rng.uniform(size=shape) < 0.7)
        y[..., ::4] = np.abs(np.cumsum(y[..., ::4], axis=-1))
        q = rng.uniform(x[0], x[-1], 40)
        expected = PchipInterpolator(x, y, axis=-1)
        assert np.array_equal(_pchip(x, y).c, expected.c)
        assert np.array_equal(_pchip(x, y)(q), expected(q))
