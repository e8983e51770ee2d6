"""Measured and predicted curves (``DATA_FORMAT.md`` §2): the flow-rate curve q(t) of the
fixed squeeze, ml/s, at t = 0, 1, …, 17 s, and the stacking-pattern curve λ(w), volume
per length against stream width, ml/cm, at 10 widths 5 … 20 mm.

Ground truth, as in the paper ("Kitchen Artist", Huang, Xiang & Yuan, §IV-A):
- flow = d(scale mass)/dt / density (:func:`measured_flow_curve`);
- stacking = a spline through the labelled (thickness, volume per length) streams of a
  liquid (:func:`measured_stacking_curve`).

Helpers the planner and the evaluation share: :func:`flow_at` and
:func:`volume_per_length_at` join knot values with PCHIP splines (the paper "connects the
predicted points with splines"; PCHIP is the monotone, non-overshooting choice),
:func:`width_at` inverts the stacking curve, and :func:`curve_error` is the paper's
metric (mean |pred − true| at five evenly spaced points of the x-axis).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Protocol, TypeVar

import numpy as np
from scipy.interpolate import BSpline, PchipInterpolator, PPoly, make_smoothing_spline
from scipy.optimize import isotonic_regression, minimize_scalar

# Flow-curve knot times, s: every second of the 17 s squeeze (DATA_FORMAT.md §2). Shape [18].
FLOW_T_S = np.arange(18.0)
# Stacking-curve knot widths, mm: 10 from 5 to 20 mm (DATA_FORMAT.md §2). Shape [10].
STACKING_WIDTHS_MM = np.linspace(5.0, 20.0, 10)
# Knots whose least-squares line extends a measured stacking curve past its labels.
STACKING_END_FIT_KNOTS = 3

# Smallest smoothing of the scale-mass spline, as the bandwidth h of its equivalent kernel,
# s (Silverman 1984: h = (λ·Δt)^¼ for Σ(y − f)² + λ∫f''², samples Δt apart). Generalised
# cross-validation alone can collapse to a tiny bandwidth and interpolate the scale's
# quantisation staircase when a slow flow is read at 20–50 Hz by a quiet scale; the floor
# stops that while staying below the bandwidth GCV picks on sharp flow rises.
FLOW_MIN_BANDWIDTH_S = 0.15
# How far past the first/last scale sample a flow value may be held, s: a 5 Hz record
# that starts at 0.2 s or ends at 16.8 s still gives 0 s and 17 s.
FLOW_MAX_HOLD_S = 0.5
# Fewest scale samples for a flow curve: a cubic smoothing spline needs more than 4.
_MIN_SCALE_SAMPLES = 5
# Most steps of width_at's safeguarded Newton iteration: each either halves the bracket (a
# bisection step) or converges quadratically, so 60 bound even the bisection-only case of a
# ≤ 1 m segment to below float resolution; a smooth segment takes 4–6.
_INVERSE_MAX_STEPS = 60


def _as_1d(name: str, values: np.ndarray, min_size: int = 1) -> np.ndarray:
    """A finite float64 1-D array of at least ``min_size`` entries, or a ValueError."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1 or arr.size < min_size:
        raise ValueError(f"{name} must be a 1-D array of at least {min_size} values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def _increasing(name: str, values: np.ndarray, min_size: int = 2) -> np.ndarray:
    arr = _as_1d(name, values, min_size)
    if np.any(np.diff(arr) <= 0.0):
        raise ValueError(f"{name} must increase strictly")
    return arr


# ---------------------------------------------------------------------------------------
# Flow-rate curve


def _floor_lam(t: np.ndarray) -> float:
    """The smoothing spline's λ at the bandwidth floor :data:`FLOW_MIN_BANDWIDTH_S`."""
    return FLOW_MIN_BANDWIDTH_S**4 / float(np.median(np.diff(t)))


def _roughness_factor(t: np.ndarray) -> np.ndarray:
    """M with M Mᵀ = K, the roughness matrix of the cubic smoothing spline at sample times
    ``t`` [S]: the spline's values at the samples are (I + λK)⁻¹ y, the minimiser of
    Σ(y − f)² + λ∫f''² (Green & Silverman 1994, §2.1: K = Q R⁻¹ Qᵀ, Q [S, S-2] the second
    divided differences, R [S-2, S-2] tridiagonal). M = Q L⁻ᵀ with R = L Lᵀ. Shape [S, S-2]."""
    h = np.diff(t)
    j = np.arange(t.size - 2)
    q = np.zeros((t.size, t.size - 2))
    q[j, j] = 1.0 / h[:-1]
    q[j + 1, j] = -1.0 / h[:-1] - 1.0 / h[1:]
    q[j + 2, j] = 1.0 / h[1:]
    r = np.diag((h[:-1] + h[1:]) / 3.0) + np.diag(h[1:-1] / 6.0, 1) + np.diag(h[1:-1] / 6.0, -1)
    return np.linalg.solve(np.linalg.cholesky(r), q.T).T


def _gcv_lam(t: np.ndarray, y: np.ndarray) -> float:
    """The λ that generalised cross-validation picks for the cubic smoothing spline of ``y``
    [S] at ``t`` [S]: the minimiser of n·RSS(λ) / (n − tr A(λ))² over scipy's own interval
    (0, n), by the same bounded Brent search as ``make_smoothing_spline(lam=None)``.

    Why not scipy's: its GCV inverts a banded matrix element by element in Python, 70 ms a
    5 Hz squeeze record, most of the 18.3 s ``fit.data.trial_arrays`` took on 420 trials
    (2.8 s with this). Here K = U diag(d) Uᵀ once (an SVD of :func:`_roughness_factor`), after which
    each λ costs O(S): A(λ) = (I + λK)⁻¹ shrinks the component zᵢ = (Uᵀy)ᵢ by 1/(1 + λdᵢ),
    and K's two null directions (the straight lines) pass unshrunk. The same λ as scipy's
    within its search's tolerance (tests/ka/test_curves.py; 5e-10 relative on 5 Hz records)."""
    u, s, _ = np.linalg.svd(_roughness_factor(t), full_matrices=False)
    d, z, n = s**2, u.T @ y, t.size

    def gcv(lam: float) -> float:
        rss = float(np.sum((lam * d / (1.0 + lam * d) * z) ** 2))
        trace = 2.0 + float(np.sum(1.0 / (1.0 + lam * d)))
        return n * rss / (n - trace) ** 2

    return float(minimize_scalar(gcv, bounds=(0.0, n), method="bounded").x)


@functools.lru_cache(maxsize=1024)
def _smoothing_of_bytes(t: bytes, m: bytes) -> tuple[BSpline, float]:
    tt, mm = np.frombuffer(t, np.float64).copy(), np.frombuffer(m, np.float64).copy()
    lam = max(_gcv_lam(tt, mm), _floor_lam(tt))
    return make_smoothing_spline(tt, mm, lam=lam), lam


def _smoothed_mass(t: np.ndarray, m: np.ndarray) -> tuple[BSpline, float]:
    """Cubic smoothing spline of scale mass, g, against time, s (a scipy BSpline), and its λ.

    λ by generalised cross-validation (:func:`_gcv_lam`, scipy's criterion), floored at
    the λ of :data:`FLOW_MIN_BANDWIDTH_S`. Remembered by value: a fit reads each record's
    curve and then its operator (:func:`measured_flow_operator`) with the same smoothing.
    """
    t64, m64 = np.ascontiguousarray(t, np.float64), np.ascontiguousarray(m, np.float64)
    return _smoothing_of_bytes(t64.tobytes(), m64.tobytes())


def _flow_query(
    scale_t_s: np.ndarray, scale_mass_g: np.ndarray, t_s: np.ndarray, max_hold_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The checked record (times [S], masses [S]) and the query times clipped into it [Q]
    (:func:`measured_flow_curve`'s rules; ValueError otherwise)."""
    t = _increasing("scale_t_s", scale_t_s, _MIN_SCALE_SAMPLES)
    m = _as_1d("scale_mass_g", scale_mass_g)
    if m.shape != t.shape:
        raise ValueError(f"scale_mass_g has {m.size} samples but scale_t_s has {t.size}; they must be the same length")
    tq = _as_1d("t_s", t_s)
    outside = (tq < t[0] - max_hold_s) | (tq > t[-1] + max_hold_s)
    if np.any(outside):
        bad = tq[outside]
        raise ValueError(
            f"flow wanted at {bad.min():.3g}…{bad.max():.3g} s but the scale record "
            f"covers {t[0]:.3g}…{t[-1]:.3g} s (values are held at most "
            f"{max_hold_s} s past its ends); record the whole squeeze or pass a "
            f"larger max_hold_s"
        )
    return t, m, np.clip(tq, t[0], t[-1])


def measured_flow_curve(
    scale_t_s: np.ndarray,
    scale_mass_g: np.ndarray,
    density_g_ml: float,
    t_s: np.ndarray = FLOW_T_S,
    *,
    max_hold_s: float = FLOW_MAX_HOLD_S,
) -> np.ndarray:
    """Measured flow rate, ml/s: the smoothed d(scale mass)/dt divided by the density.

    Derivative: the slope of a cubic smoothing spline of the mass (λ by generalised
    cross-validation, floored at a 0.15 s kernel bandwidth, :data:`FLOW_MIN_BANDWIDTH_S`).
    A spline rather than a fixed Savitzky–Golay / local-regression window because (a) GCV
    sets the smoothing from the record itself, so the same call works from 1 Hz to 50 Hz
    and for quiet or noisy scales, (b) it follows the fast rise of the first squeeze
    seconds that a fixed 1 s window smears, and (c) a spline's slope at
    the record's ends is far less noisy than a one-sided local polynomial's — and the
    curve metric reads the curve at 0 s and 17 s.

    The sign is kept: suck-back (the mass falling, e.g. liquid drawn back into the
    nozzle when the wall springs back) gives a negative flow, and smoothing noise can
    give small negative values where the flow is zero; neither is clipped.

    Ends: the spline is evaluated inside the record only; a query up to ``max_hold_s``
    before the first sample or after the last takes the flow at that end sample (held
    constant), and a query further out is refused.

    Args:
      scale_t_s: scale sample times, s, strictly increasing. Shape [S], S >= 5.
      scale_mass_g: dispensed mass on the scale, g. Shape [S].
      density_g_ml: liquid density, g/ml, > 0.
      t_s: query times, s. Shape [Q]; default 0, 1, …, 17 s.
      max_hold_s: how far outside the record a query may be held at the end value, s.
    Returns:
      flow rate, ml/s, float64 [Q].
    Raises:
      ValueError: bad shapes or values, or a query more than ``max_hold_s`` outside the record.
    """
    t, m, tq = _flow_query(scale_t_s, scale_mass_g, t_s, max_hold_s)
    rho = float(density_g_ml)
    if not np.isfinite(rho) or rho <= 0.0:
        raise ValueError(f"density_g_ml must be a finite positive number, got {density_g_ml!r}")
    slope_g_s = _smoothed_mass(t, m)[0].derivative()(tq)
    return np.asarray(slope_g_s / rho, dtype=np.float64)


def measured_flow_operator(
    scale_t_s: np.ndarray,
    scale_mass_g: np.ndarray,
    t_s: np.ndarray = FLOW_T_S,
    *,
    max_hold_s: float = FLOW_MAX_HOLD_S,
) -> np.ndarray:
    """The linear map that :func:`measured_flow_curve` applies to this record, ml/s per ml.

    GCV picks the smoothing from the record; with that smoothing fixed, the spline's slope
    is linear in the masses, so ``operator @ (scale_mass_g / density)`` equals
    ``measured_flow_curve(scale_t_s, scale_mass_g, density, t_s)`` (to ~1e-9 ml/s), and
    ``operator @ v`` is what the same reading makes of any other volume record ``v`` (ml)
    at the same sample times — a model's, so that it is compared with the label through
    the smoothing that made the label (``fit.data.flow_grid_operator``).

    Args: as :func:`measured_flow_curve` (the masses set the smoothing only).
    Returns:
      float64 [Q, S].
    """
    t, m, tq = _flow_query(scale_t_s, scale_mass_g, t_s, max_hold_s)
    basis = make_smoothing_spline(t, np.eye(t.size), lam=_smoothed_mass(t, m)[1])
    return np.asarray(basis.derivative()(tq), dtype=np.float64)


# ---------------------------------------------------------------------------------------
# Monotone splines with linear ends


def _end_slope(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of y on x (> 0 for strictly increasing knots)."""
    return float(np.polyfit(x, y, 1)[0]) if x.size > 2 else float((y[-1] - y[0]) / (x[-1] - x[0]))


def _pchip_end_slope(h0: np.ndarray, h1: np.ndarray, m0: np.ndarray, m1: np.ndarray) -> np.ndarray:
    """PCHIP's slope at an end knot: the one-sided three-point estimate, kept to the end
    segment's sign and within 3× its slope (Moler, Numerical Computing with MATLAB, §3.6)."""
    d = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    sign_flip = np.sign(d) != np.sign(m0)
    too_steep = ~sign_flip & (np.sign(m0) != np.sign(m1)) & (np.abs(d) > 3.0 * np.abs(m0))
    return np.where(sign_flip, 0.0, np.where(too_steep, 3.0 * m0, d))


@functools.lru_cache(maxsize=256)
def _pchip_of_bytes(x: bytes, y: bytes, y_shape: tuple[int, ...]) -> PPoly:
    """scipy's ``PchipInterpolator(x, y, axis=-1)``, to the bit, built without its input
    checks and array-API dispatch (which cost ~0.4 ms a spline, 15 % of re-planning a long
    drawing; the knots are checked by the callers): the Fritsch–Carlson slopes (a weighted
    harmonic mean of the neighbouring secants, 0 where they differ in sign or one is 0)
    and the cubic Hermite coefficients, in scipy's order of operations."""
    knots = np.frombuffer(x, np.float64).copy()
    values = np.moveaxis(np.frombuffer(y, np.float64).reshape(y_shape), -1, 0)  # [K, ...]
    h = np.diff(knots).reshape((-1,) + (1,) * (values.ndim - 1))
    m = (values[1:] - values[:-1]) / h
    slope = np.empty_like(values)
    if knots.size == 2:  # one segment: the straight line
        slope[0] = slope[1] = m[0]
    else:
        flat = (np.sign(m[1:]) != np.sign(m[:-1])) | (m[1:] == 0) | (m[:-1] == 0)
        w1, w2 = 2 * h[1:] + h[:-1], h[1:] + 2 * h[:-1]
        with np.errstate(divide="ignore", invalid="ignore"):
            mean = (w1 / m[:-1] + w2 / m[1:]) / (w1 + w2)
            slope[1:-1] = np.where(flat, 0.0, 1.0 / mean)
        slope[0] = _pchip_end_slope(h[0], h[1], m[0], m[1])
        slope[-1] = _pchip_end_slope(h[-1], h[-2], m[-1], m[-2])
    t = (slope[:-1] + slope[1:] - 2 * m) / h
    c = np.stack((t / h, (m - slope[:-1]) / h - t, slope[:-1], values[:-1]))
    return PPoly.construct_fast(c, knots, extrapolate=True, axis=len(y_shape) - 1)


def _pchip(x: np.ndarray, y: np.ndarray) -> PPoly:
    """PCHIP through knots ``x`` [K] and values ``y`` [..., K] (along the last axis),
    remembered by value: planning a drawing reads the same few curves thousands of times,
    and building the spline was most of that time (``bench/adapt_bench.py``'s update)."""
    xa = np.ascontiguousarray(x, np.float64)
    ya = np.ascontiguousarray(y, np.float64)
    return _pchip_of_bytes(xa.tobytes(), ya.tobytes(), ya.shape)


def _pchip_linear_ends(x: np.ndarray, y: np.ndarray, end_points: int = 2) -> Callable[[np.ndarray], np.ndarray]:
    """PCHIP through (x, y) inside [x0, x_end], straight lines outside from the end knots
    with the least-squares slope of the ``end_points`` knots at that end (2: the secant of
    the end segment). Strictly increasing knots give positive slopes, so the curve stays
    increasing and invertible.
    """
    pchip = _pchip(x, y)
    k = max(2, min(end_points, x.size))
    slope_lo = _end_slope(x[:k], y[:k])
    slope_hi = _end_slope(x[-k:], y[-k:])

    def curve(xq: np.ndarray) -> np.ndarray:
        xq = np.asarray(xq, dtype=np.float64)
        inside = pchip(np.clip(xq, x[0], x[-1]))
        return np.where(
            xq < x[0], y[0] + slope_lo * (xq - x[0]), np.where(xq > x[-1], y[-1] + slope_hi * (xq - x[-1]), inside)
        )

    return curve


def _range_check(name: str, unit: str, q: np.ndarray, lo: float, hi: float) -> None:
    outside = (q < lo) | (q > hi)
    if np.any(outside):
        bad = q[outside]
        raise ValueError(
            f"{name} {bad.min():.4g}…{bad.max():.4g} {unit} is outside the curve's "
            f"range {lo:.4g}–{hi:.4g} {unit}; pass extrapolate=True to extend it "
            f"linearly from the end segments"
        )


# ---------------------------------------------------------------------------------------
# Stacking-pattern curve


def measured_stacking_curve(
    volume_per_length_ml_cm: np.ndarray, thickness_mm: np.ndarray, widths_mm: np.ndarray = STACKING_WIDTHS_MM
) -> np.ndarray:
    """Measured stacking curve: volume per length, ml/cm, at ``widths_mm``.

    The labels (one per stream) are noisy: widths are labelled by hand, so two streams
    may share a thickness or be out of order. Volume per length must grow with width,
    so the fit is monotone:
    1. sort by thickness and average streams of equal thickness (weighted by count);
    2. weighted isotonic regression of volume per length on thickness (pool adjacent
       violators, ``scipy.optimize.isotonic_regression``);
    3. each pooled block becomes one knot at its mean thickness and value, so the knots
       increase strictly (monotone labels are kept exactly);
    4. PCHIP through the knots (monotone, no overshoot), read at ``widths_mm``; widths
       outside the knots' range extend as straight lines from the end knots with the
       least-squares slope of the ``STACKING_END_FIT_KNOTS`` knots at that end — less
       sensitive to one misread label than the end segment's secant (keeps the curve
       increasing and invertible; far outside the labels the line is a guess, so label
       streams across the 5–20 mm range where the sauce allows).

    Args:
      volume_per_length_ml_cm: dispensed volume per length of each stream, ml/cm. Shape [k].
      thickness_mm: labelled width of each stream, mm. Shape [k], k >= 3.
      widths_mm: where to read the curve, mm. Shape [W]; default 5 … 20 mm (10 values).
    Returns:
      volume per length, ml/cm, float64 [W], non-decreasing in width.
    Raises:
      ValueError: fewer than 3 streams, shapes differ, non-finite or non-positive values,
        or labels with no increasing trend at all (everything pools into one level).
    """
    vpl = _as_1d("volume_per_length_ml_cm", volume_per_length_ml_cm)
    thick = _as_1d("thickness_mm", thickness_mm)
    if vpl.shape != thick.shape:
        raise ValueError(
            f"volume_per_length_ml_cm has {vpl.size} values but thickness_mm has "
            f"{thick.size}; give one thickness per stream"
        )
    if vpl.size < 3:
        raise ValueError(f"a stacking curve needs at least 3 labelled streams, got {vpl.size}")
    if np.any(vpl <= 0.0) or np.any(thick <= 0.0):
        raise ValueError("stacking volume per length and thickness must be positive")
    widths = _as_1d("widths_mm", widths_mm)

    x_unique, inverse, counts = np.unique(thick, return_inverse=True, return_counts=True)
    y_mean = np.bincount(inverse, weights=vpl) / counts
    iso = isotonic_regression(y_mean, weights=counts.astype(np.float64), increasing=True)
    starts, ends = iso.blocks[:-1], iso.blocks[1:]
    if starts.size < 2:
        raise ValueError(
            "stacking labels show no increase of volume per length with "
            "thickness (they pool into one level); check the labels"
        )
    x_knots = np.array([np.average(x_unique[a:b], weights=counts[a:b]) for a, b in zip(starts, ends)])
    y_knots = iso.x[starts]
    return np.asarray(_pchip_linear_ends(x_knots, y_knots, STACKING_END_FIT_KNOTS)(widths), dtype=np.float64)


def volume_per_length_at(
    width_mm: np.ndarray | float, widths_mm: np.ndarray, vpl_ml_cm: np.ndarray, *, extrapolate: bool = False
) -> np.ndarray:
    """Volume per length on a stacking curve given at knot widths, ml/cm (PCHIP).

    Args:
      width_mm: query widths, mm, any shape.
      widths_mm: knot widths, mm, strictly increasing. Shape [W], W >= 2.
      vpl_ml_cm: volume per length at the knots, ml/cm. Shape [W].
      extrapolate: extend the first / last segment linearly instead of refusing widths
        outside [widths_mm[0], widths_mm[-1]].
    Returns:
      float64, the shape of ``width_mm``.
    """
    x = _increasing("widths_mm", widths_mm)
    y = _as_1d("vpl_ml_cm", vpl_ml_cm)
    if y.shape != x.shape:
        raise ValueError(f"vpl_ml_cm has {y.size} values for {x.size} widths")
    w = np.asarray(width_mm, dtype=np.float64)
    if not extrapolate:
        _range_check("width", "mm", w, x[0], x[-1])
    return _pchip_linear_ends(x, y)(w)


def _segment_inverse(c: np.ndarray, h: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The t in [0, h] at which the increasing cubic c0 t³ + c1 t² + c2 t + c3 equals ``v``.

    Newton's method from the segment's secant, safeguarded: the bracket [lo, hi] shrinks
    to each iterate's side, and a Newton step that leaves it (or a flat slope) is replaced
    by the bracket's midpoint. Stops when no step moves t by more than 1e-13 of the segment
    (float resolution) or after :data:`_INVERSE_MAX_STEPS`. The cubic is evaluated
    directly: the spline's own call costs ~50 µs each, and the planner inverts every
    sample of every cycle (``bench/adapt_bench.py``'s update).

    Args:
      c: the segment cubics' coefficients (PCHIP ``c[:, seg]``), shape [4, ...].
      h: the segments' lengths, > 0, shape [...]. v: the values, shape [...].
    Returns:
      t, shape [...].
    """
    v0, v1 = c[3], ((c[0] * h + c[1]) * h + c[2]) * h + c[3]
    t = h * np.clip((v - v0) / np.maximum(v1 - v0, 1e-300), 0.0, 1.0)
    lo, hi = np.zeros_like(t), np.array(h, dtype=np.float64, copy=True)
    for _ in range(_INVERSE_MAX_STEPS):
        f = ((c[0] * t + c[1]) * t + c[2]) * t + c[3] - v
        below = f < 0
        lo = np.where(below, t, lo)
        hi = np.where(below, hi, t)
        slope = (3.0 * c[0] * t + 2.0 * c[1]) * t + c[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            newton = t - f / slope
        step = np.where((slope > 0) & (newton > lo) & (newton < hi), newton, 0.5 * (lo + hi)) - t
        step = np.where(f == 0, 0.0, step)  # on the value already
        t = t + step
        if not np.any(np.abs(step) > 1e-13 * h):
            break
    return t


def width_at(
    vpl_ml_cm: np.ndarray | float, widths_mm: np.ndarray, vpl_curve: np.ndarray, *, extrapolate: bool = False
) -> np.ndarray:
    """Inverse of :func:`volume_per_length_at`: the width, mm, that a volume per length gives.

    The curve must increase strictly (then its PCHIP is strictly increasing and the
    inverse is unique). Inside the range: Newton's method on the PCHIP segment that
    brackets the value, kept inside the bracket by bisection (exact to float resolution);
    outside, with ``extrapolate``, the inverse of the linear end segments.

    Args:
      vpl_ml_cm: query volumes per length, ml/cm, any shape.
      widths_mm: knot widths, mm, strictly increasing. Shape [W], W >= 2.
      vpl_curve: volume per length at the knots, ml/cm, strictly increasing. Shape [W].
      extrapolate: allow values outside [vpl_curve[0], vpl_curve[-1]].
    Returns:
      width, mm, float64, the shape of ``vpl_ml_cm``.
    """
    x = _increasing("widths_mm", widths_mm)
    y = _as_1d("vpl_curve", vpl_curve)
    if y.shape != x.shape:
        raise ValueError(f"vpl_curve has {y.size} values for {x.size} widths")
    if np.any(np.diff(y) <= 0.0):
        raise ValueError(
            "vpl_curve must increase strictly with width to be inverted; "
            "fit it with measured_stacking_curve or make the prediction monotone"
        )
    v = np.asarray(vpl_ml_cm, dtype=np.float64)
    if not extrapolate:
        _range_check("volume per length", "ml/cm", v, y[0], y[-1])
    seg = np.clip(np.searchsorted(y, v, side="right") - 1, 0, x.size - 2)
    inside = x[seg] + _segment_inverse(_pchip(x, y).c[:, seg], x[seg + 1] - x[seg], np.clip(v, y[0], y[-1]))
    slope_lo = (y[1] - y[0]) / (x[1] - x[0])
    slope_hi = (y[-1] - y[-2]) / (x[-1] - x[-2])
    return np.where(v < y[0], x[0] + (v - y[0]) / slope_lo, np.where(v > y[-1], x[-1] + (v - y[-1]) / slope_hi, inside))


# A stream's label (run.collect's stacking streams and the test line of a calibration): the
# scale is read this long after the nozzle stops, so the stream's tail has landed and the
# load cell has settled; its width is the mean over this middle share of the stream (the
# ends are the start and stop blobs).
STREAM_SETTLE_S = 0.5
STREAM_LABEL_SPAN = (0.2, 0.8)


def path_share(share: tuple[float, float], n: int) -> slice:
    """The samples of a reading taken along a path, one per mm ([n]), that lie in ``share``
    (its start and end as fractions of the path): the one rule every label reads a middle by."""
    lo, hi = share
    return slice(int(lo * n), int(hi * n) + 1)


# The most a test line may move a predicted stacking curve (factor, either way): beyond it
# the line, not the prediction, is suspect (a broken stream, a misread width).
STACKING_FACTOR_LIMIT = 4.0
# The most two or more test lines may tilt it (the exponent of the width they multiply it by,
# either way): a predicted curve goes as about width^1-1.5, so beyond 1 the lines would
# flatten it or double its steepness, which no sauce's rheology explains.
STACKING_TILT_LIMIT = 1.0


def stream_label(
    scale_t_s: np.ndarray,
    scale_mass_g: np.ndarray,
    t_start_s: float,
    t_stop_s: float,
    length_mm: float,
    widths_mm: np.ndarray,
    density_g_ml: float,
) -> tuple[float, float]:
    """One labelled stream (paper §IV-A.3): the volume per length it laid and its width.

    Args:
      scale_t_s, scale_mass_g: the scale's record of the stream's squeeze cycle, s and g. [M].
      t_start_s, t_stop_s: when the nozzle left the start and stopped, s (the cycle's clock).
      length_mm: the stream's length, mm.
      widths_mm: its width read along the path, one value per mm, mm. [L].
      density_g_ml: the sauce's density, g/ml.
    Returns:
      (volume per length, ml/cm: the mass landed from ``t_start_s`` to ``STREAM_SETTLE_S``
      after ``t_stop_s`` over density and length; width, mm: the mean over
      ``STREAM_LABEL_SPAN`` of the path).
    """
    t, m = _as_1d("scale_t_s", scale_t_s, 2), _as_1d("scale_mass_g", scale_mass_g, 2)
    landed_g = float(np.interp(t_stop_s + STREAM_SETTLE_S, t, m) - np.interp(t_start_s, t, m))
    w = _as_1d("widths_mm", widths_mm)
    centre = w[path_share(STREAM_LABEL_SPAN, w.size)]
    return max(landed_g, 0.0) / density_g_ml / (length_mm / 10.0), float(np.mean(centre))


def middle_volume_per_length(
    landed_ml_cm: float, read_widths_mm: np.ndarray, widths_mm: np.ndarray, vpl_ml_cm: np.ndarray
) -> float:
    """The volume per length a stream laid in its middle, where :func:`stream_label` reads its
    width, ml/cm: its landed volume per length shared out along it by what its read widths need.

    :func:`stream_label`'s volume is the whole stream's, its width the middle's; that pair
    is one point of the stacking curve only where the stream is even. A line planned with a
    flow that runs early or late is not (thin in the middle, a heavy end where the flow
    caught up), and its whole volume over its middle width reads too high. Here the landed
    volume is spread along the stream in proportion to λ(w(s)), the volume per length that
    the width read at each mm needs on the curve ``vpl_ml_cm`` (clipped at 0, linear beyond
    the knots), and the middle's share is returned: the shape comes from the widths, the
    amount from the scale, and the curve's own scale cancels. An even stream gives
    ``landed_ml_cm`` back; one whose widths need no volume anywhere, 0.

    Args:
      landed_ml_cm: the stream's landed volume per length (:func:`stream_label`), ml/cm.
      read_widths_mm: its width read along the path, one value per mm, mm. [L].
      widths_mm, vpl_ml_cm: a stacking curve of the sauce (the one the line was planned
        with), mm and ml/cm. [W].
    Raises:
      ValueError: non-finite widths, or a curve :func:`volume_per_length_at` refuses.
    """
    w = _as_1d("read_widths_mm", read_widths_mm)
    need = np.maximum(volume_per_length_at(w, widths_mm, vpl_ml_cm, extrapolate=True), 0.0)
    centre = need[path_share(STREAM_LABEL_SPAN, w.size)]
    if not np.mean(need) > 0:  # nothing visible along it: its middle holds nothing either
        return 0.0
    return float(landed_ml_cm * np.mean(centre) / np.mean(need))


def stacking_through(
    widths_mm: np.ndarray, vpl_ml_cm: np.ndarray, width_mm: float, volume_per_length_ml_cm: float
) -> tuple[np.ndarray, float]:
    """A predicted stacking curve scaled to pass through one measured point (a test line).

    One factor for every width: the point says how far off the sauce's curve is, not how
    its shape is (the prediction's shape comes from the sauce's rheology; a single line
    cannot tell a slope). :func:`stacking_through_lines` with one line.

    Args:
      widths_mm: knot widths, mm. Shape [W].
      vpl_ml_cm: the predicted volume per length at the knots, ml/cm. Shape [W].
      width_mm: the test line's measured width, mm.
      volume_per_length_ml_cm: the volume per length that gave it, ml/cm.
    Returns:
      (the scaled curve, ml/cm [W]; the factor).
    Raises:
      ValueError: as :func:`stacking_through_lines`.
    """
    curve, correction = stacking_through_lines(widths_mm, vpl_ml_cm, [(width_mm, volume_per_length_ml_cm)])
    return curve, correction.factor


@dataclasses.dataclass(frozen=True)
class StackingCorrection:
    """What test lines say of a predicted stacking curve: it needs multiplying by
    ``factor * (w / ref_width_mm) ** exponent`` at width w (:func:`stacking_through_lines`).

    Attributes:
      factor: the multiplier at ``ref_width_mm``, -.
      exponent: the tilt, - (0 from one line).
      ref_width_mm: the lines' geometric-mean width, mm.
    """

    factor: float
    exponent: float = 0.0
    ref_width_mm: float = 10.0

    def at(self, widths_mm: np.ndarray) -> np.ndarray:
        """The multiplier at ``widths_mm`` (mm, any shape), float64 of that shape."""
        if self.exponent == 0.0:  # exactly the factor (one line)
            return np.full(np.shape(widths_mm), self.factor)
        return self.factor * (np.asarray(widths_mm, float) / self.ref_width_mm) ** self.exponent

    def to_json(self) -> dict[str, float]:
        return {k: round(float(v), 6) for k, v in dataclasses.asdict(self).items()}


def stacking_through_lines(
    widths_mm: np.ndarray, vpl_ml_cm: np.ndarray, lines: Sequence[tuple[float, float]]
) -> tuple[np.ndarray, StackingCorrection]:
    """A predicted stacking curve corrected to pass through measured points (test lines).

    The correction is a power of the width, ``lambda(w) * factor * (w / w_ref)^exponent``
    with ``w_ref`` the lines' geometric-mean width: one line sets the factor only (exponent
    0; it cannot tell a slope), two or more also the exponent, by least squares of the log
    ratios of measured to predicted volume per length against log width. The curve is read
    at each line's width with :func:`volume_per_length_at` (extrapolated outside the knots).

    Args:
      widths_mm: knot widths, mm. Shape [W].
      vpl_ml_cm: the predicted volume per length at the knots, ml/cm. Shape [W].
      lines: (measured width, mm; the volume per length that gave it, ml/cm) of each line.
    Returns:
      (the corrected curve, ml/cm [W]; the correction).
    Raises:
      ValueError: a point that is not positive and finite, a factor beyond
        :data:`STACKING_FACTOR_LIMIT` at any line, an exponent beyond
        :data:`STACKING_TILT_LIMIT` either way, or two lines of one width.
    """
    if not lines:
        raise ValueError("test line: none given")
    w = np.array([float(a) for a, _ in lines])
    v = np.array([float(b) for _, b in lines])
    bad = ~(np.isfinite(w) & (w > 0) & np.isfinite(v))
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(f"test line: width {w[i]} mm, {v[i]} ml/cm is not a measurement")
    if np.any(v <= 0):
        raise ValueError("test line: it laid no sauce; check the bottle and the scale, then draw it again")
    at = np.asarray(volume_per_length_at(w, widths_mm, vpl_ml_cm, extrapolate=True), float).reshape(w.shape)
    ratio = np.where(at > 0, v / np.where(at > 0, at, 1.0), np.inf)
    worst = int(np.argmax(np.abs(np.log(ratio))))
    if not 1.0 / STACKING_FACTOR_LIMIT <= ratio[worst] <= STACKING_FACTOR_LIMIT:
        raise ValueError(
            f"test line: {v[worst]:.3g} ml/cm at {w[worst]:.1f} mm is {ratio[worst]:.2g} x the predicted "
            f"stacking curve (limit {STACKING_FACTOR_LIMIT:g} x); check the line's width and draw it again"
        )
    log_w, log_r = np.log(w), np.log(ratio)
    ref = float(np.mean(log_w))
    exponent = 0.0
    if w.size > 1:
        spread = float(np.sum((log_w - ref) ** 2))
        if spread < np.log(1.1) ** 2:
            raise ValueError(
                f"test line: lines {w.tolist()} mm are too alike in width to tell a slope; draw them further apart"
            )
        exponent = float(np.sum((log_w - ref) * (log_r - log_r.mean())) / spread)
        if abs(exponent) > STACKING_TILT_LIMIT:
            raise ValueError(
                f"test line: the lines tilt the predicted stacking curve by width^{exponent:.2g} (limit "
                f"{STACKING_TILT_LIMIT:g} either way); check the lines' widths and draw them again"
            )
    # One line: exactly its ratio (no round trip through the log).
    factor = float(ratio[0]) if w.size == 1 else float(np.exp(log_r.mean()))
    correction = StackingCorrection(factor, exponent, float(np.exp(ref)))
    return np.asarray(vpl_ml_cm, float) * correction.at(np.asarray(widths_mm, float)), correction


class _StackingCurves(Protocol):
    """A dataclass with a stacking curve and its band (what :func:`with_stacking_scaled` takes)."""

    __dataclass_fields__: ClassVar[dict[str, Any]]

    @property
    def stacking_ml_cm(self) -> np.ndarray: ...

    @property
    def stacking_band_ml_cm(self) -> np.ndarray | None: ...


_Curves = TypeVar("_Curves", bound=_StackingCurves)


def with_stacking_scaled(curves: _Curves, factor: float) -> _Curves:
    """A copy of ``curves`` (a dataclass with a stacking curve ``stacking_ml_cm`` [W] and a
    band ``stacking_band_ml_cm`` [2, W] or None, ml/cm: ``ka.planner.SauceCurves``,
    ``fit.model.Prediction``) with the curve and the band multiplied by ``factor`` (> 0: a
    test line's, or what the widths read between cycles say)."""
    band = curves.stacking_band_ml_cm
    return dataclasses.replace(
        curves,
        stacking_ml_cm=np.asarray(curves.stacking_ml_cm, float) * factor,
        stacking_band_ml_cm=None if band is None else np.asarray(band, float) * factor,
    )


# ---------------------------------------------------------------------------------------
# Flow between knots, and the curve metric


def flow_at(
    t_s_query: np.ndarray | float, flow_t_s: np.ndarray, flow_ml_s: np.ndarray, *, extrapolate: bool = False
) -> np.ndarray:
    """Flow rate between knot times, ml/s: PCHIP through the knot values.

    PCHIP stays between neighbouring knot values, so non-negative knots never give a
    negative flow in between (a natural cubic spline would undershoot after a peak).

    Args:
      t_s_query: query times, s, any shape Q.
      flow_t_s: knot times, s, strictly increasing. Shape [K], K >= 2.
      flow_ml_s: flow at the knots, ml/s. Shape [..., K] (leading dims: several curves).
      extrapolate: hold the end values outside [flow_t_s[0], flow_t_s[-1]] instead of refusing.
    Returns:
      float64 of shape flow_ml_s.shape[:-1] + Q.
    """
    x = _increasing("flow_t_s", flow_t_s)
    y = np.asarray(flow_ml_s, dtype=np.float64)
    if y.ndim < 1 or y.shape[-1] != x.size:
        raise ValueError(f"flow_ml_s must have {x.size} values on its last axis, got shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError("flow_ml_s contains NaN or infinite values")
    t = np.asarray(t_s_query, dtype=np.float64)
    if not extrapolate:
        _range_check("time", "s", t, x[0], x[-1])
    return _pchip(x, y)(np.clip(t, x[0], x[-1]))


def delayed_flow(flow_t_s: np.ndarray, flow_ml_s: np.ndarray, delay_s: float) -> np.ndarray:
    """The flow ``flow_ml_s`` as it would be ``delay_s`` later, on the same times, ml/s:
    q(t − delay) by linear interpolation, 0 before the squeeze starts and the last value
    held past its end (a negative delay: earlier). A test line's timing
    (``ka.testline.line_timing``) moves a planning flow so.

    Args:
      flow_t_s: times, s, strictly increasing, starting at the squeeze's start. Shape [K].
      flow_ml_s: flow at those times, ml/s. Shape [..., K].
      delay_s: how much later, s.
    """
    x = _increasing("flow_t_s", flow_t_s)
    y = np.asarray(flow_ml_s, dtype=np.float64)
    if y.shape[-1:] != x.shape:
        raise ValueError(f"flow_ml_s must have {x.size} values on its last axis, got shape {y.shape}")
    t = x - float(delay_s)
    rows = y.reshape(-1, x.size)
    out = np.stack([np.interp(t, x, r, left=0.0, right=float(r[-1])) for r in rows])
    return out.reshape(y.shape)


def curve_error(pred_y: np.ndarray, true_y: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
    """The paper's curve error: mean |pred − true| at five evenly spaced points of the x-axis.

    Both curves are joined with the same spline (PCHIP, as :func:`flow_at`) and read at
    ``np.linspace(x[0], x[-1], 5)`` — for the flow curve 0, 4.25, 8.5, 12.75, 17 s, for the
    stacking curve 5, 8.75, 12.5, 16.25, 20 mm.

    Args:
      pred_y: predicted values at ``x``. Shape [..., n], n >= 2.
      true_y: true values at ``x``, broadcastable with ``pred_y``. Shape [..., n].
      x: knot positions, strictly increasing, shape [n]; None means evenly spaced
        (the result is then the same as for any evenly spaced x, e.g. FLOW_T_S).
    Returns:
      mean absolute error in the unit of y (ml/s, ml/cm), shape of the leading dims.
    """
    pred = np.asarray(pred_y, dtype=np.float64)
    true = np.asarray(true_y, dtype=np.float64)
    if pred.ndim < 1 or true.ndim < 1 or pred.shape[-1] != true.shape[-1]:
        raise ValueError(f"pred_y and true_y must have the same last axis, got shapes {pred.shape} and {true.shape}")
    n = pred.shape[-1]
    xs = np.linspace(0.0, 1.0, n) if x is None else _increasing("x", x)
    if xs.size != n:
        raise ValueError(f"x has {xs.size} values for curves of {n}")
    if not (np.all(np.isfinite(pred)) and np.all(np.isfinite(true))):
        raise ValueError("pred_y and true_y must be finite")
    at = np.linspace(xs[0], xs[-1], 5)
    diff = PchipInterpolator(xs, pred, axis=-1)(at) - PchipInterpolator(xs, true, axis=-1)(at)
    return np.mean(np.abs(diff), axis=-1)
