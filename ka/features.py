"""The 33-D liquid feature of one exploration record (``DATA_FORMAT.md`` §4), in numpy.

The exploration rotates the bottle 90° in 1 s, then pauses 10 s (the paper, "Kitchen
Artist", Huang, Xiang & Yuan, §III-A). The feature is, in this order:

1. **Rotation** (11 values, N·m): the torque at t = 0.0, 0.1, …, 1.0 s, each the mean of
   the samples inside the closed window [t − 50 ms, t + 50 ms], clipped to the record
   (the t = 0 window is [0, 50 ms]). A window that holds no sample (a record sampled
   slower than 10 Hz) takes the linear interpolation of the torque at t instead.
2. **Pause spectrum** (21 values, N·m): the single-sided amplitude spectrum of the
   mean-removed torque over the pause, read at 21 evenly spaced frequencies 0.1, 0.22,
   0.34, …, 2.5 Hz (0.12 Hz apart). The pause is
   resampled (``np.interp``) to a uniform grid at the record's median sample rate fs:
   ``t_j = 1 s + j/fs``, j = 0 … N−1, with N = round(10 s · fs) for a full record (the
   half-open [1 s, 11 s), so the rFFT bins fall exactly on multiples of 0.1 Hz), fewer
   when the record ends before 11 s. Then mean removal, a periodic Hann window w
   (w_j = ½ − ½cos(2πj/N)), ``X = rfft(w·y)``, amplitude ``2|X|/Σw`` (a sinusoid of
   amplitude A exactly on a bin reads A; its two neighbour bins read A/2), and linear
   interpolation of these amplitudes over the rFFT frequency grid at the 21 frequencies.
   **No zero-padding**: 10 s gives the natural 0.1 Hz bin spacing; 0.1, 0.7, 1.3, 1.9
   and 2.5 Hz fall on bins and the other 16 frequencies are read between two bins, as
   the contract says. Padding adds no resolution (it interpolates between the same
   bins with a sinc kernel instead of linearly) and would make the values depend on a
   pad length the contract does not fix. A shorter pause (at least 2 s) has coarser
   bins (1/duration) and every value is interpolated between them.
3. **Mass** (1 value, g): ``total_mass_g``.

Linear interpolation between bins is first-order sensitive to the window length near a
sharp peak: a record one sample short of 11 s (N = 9999 at 1000 Hz) reads a 1.3 Hz line
0.065 % low. Simulated and measured records should therefore have the same clock.

:func:`feature_matrices` gives the same definition as linear operators on a record's
fixed time grid (``rotation @ torque``, ``|spectrum_dft @ torque|``, then
``spectrum_interp``), so a JAX model can compute the feature of a simulated torque
with matrix products; a test checks it against :func:`liquid_feature`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import scipy.sparse

from ka.dataset_records import Trial

FEATURE_DIM = 33
# Rotation sample times, s (0.1 s steps over the 1 s rotation; DATA_FORMAT.md §4). Shape [11].
ROTATION_SAMPLE_T_S = np.linspace(0.0, 1.0, 11)
# Half-width of the averaging window around each rotation sample, s.
ROTATION_WINDOW_HALF_S = 0.05
# Spectrum read-out frequencies, Hz: 21 evenly spaced from 0.1 to 2.5 Hz, 0.12 Hz apart
# (DATA_FORMAT.md §4). Shape [21].
SPECTRUM_FREQ_HZ = np.linspace(0.1, 2.5, 21)
# The pause: from the end of the rotation for 10 s, s.
PAUSE_START_S = 1.0
PAUSE_END_S = 11.0
# Shortest pause that still gives a spectrum, s: 2 s -> 0.5 Hz bins, five across the band.
MIN_PAUSE_S = 2.0
# Slack on time comparisons, s: time stamps like 0.45 are stored as 0.45000000000000007,
# and a window edge must not lose a sample to that rounding. Far below any sample period.
_TIME_TOL_S = 1e-9
# Slack when counting grid points in the pause, in samples (same rounding reason).
_GRID_TOL_SAMPLES = 1e-6

_N_ROT = ROTATION_SAMPLE_T_S.size
_N_SPEC = SPECTRUM_FREQ_HZ.size


def feature_names() -> list[str]:
    """Names of the 33 feature entries, in order: ``torque_0.0s`` … ``torque_1.0s``,
    ``spectrum_0.10hz`` … ``spectrum_2.50hz``, ``total_mass_g``."""
    return (
        [f"torque_{t:.1f}s" for t in ROTATION_SAMPLE_T_S]
        + [f"spectrum_{f:.2f}hz" for f in SPECTRUM_FREQ_HZ]
        + ["total_mass_g"]
    )


def _check_time(t_s: np.ndarray) -> np.ndarray:
    """Validate an exploration clock, s, shape [N]; return it as float64."""
    t = np.asarray(t_s, dtype=np.float64)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"exploration t_s must be a 1-D array of at least 2 samples, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("exploration t_s contains NaN or infinite values")
    if np.any(np.diff(t) <= 0.0):
        raise ValueError("exploration t_s must increase strictly; sort the samples and drop duplicated time stamps")
    if t[0] > ROTATION_WINDOW_HALF_S + _TIME_TOL_S:
        raise ValueError(
            f"exploration record starts at {t[0]:.3f} s, after the first "
            f"feature window [0, {ROTATION_WINDOW_HALF_S}] s; t_s must be 0 at "
            f"the start of the rotation"
        )
    if t[-1] < ROTATION_SAMPLE_T_S[-1] - _TIME_TOL_S:
        raise ValueError(
            f"exploration record ends at {t[-1]:.3f} s, before the end of the "
            f"1 s rotation; record the rotation and the 10 s pause"
        )
    return t


def _median_rate_hz(t: np.ndarray) -> float:
    """Median sample rate of a clock, Hz (robust to a few irregular gaps)."""
    return float(1.0 / np.median(np.diff(t)))


def _pause_grid(t: np.ndarray) -> tuple[np.ndarray, float]:
    """Uniform resampling grid of the pause, s, shape [N_pause], and its rate fs, Hz.

    ``t_j = 1 s + j/fs`` for j = 0 … N−1: N = round(10 s·fs) for a record that reaches
    11 s, otherwise the grid points up to the record's end.
    """
    fs = _median_rate_hz(t)
    if fs < 2.0 * SPECTRUM_FREQ_HZ[-1] * (1.0 - _GRID_TOL_SAMPLES):  # 5 Hz itself is fine
        raise ValueError(
            f"exploration sample rate {fs:.3g} Hz is below "
            f"{2.0 * SPECTRUM_FREQ_HZ[-1]:.3g} Hz, so the spectrum up to "
            f"{SPECTRUM_FREQ_HZ[-1]} Hz is not defined; record at 5 Hz or faster "
            f"(1000 Hz in the reference protocol)"
        )
    n_full = int(round((PAUSE_END_S - PAUSE_START_S) * fs))
    n_avail = int(np.floor((t[-1] - PAUSE_START_S) * fs + _GRID_TOL_SAMPLES)) + 1
    n = min(n_full, n_avail)
    n_min = int(round(MIN_PAUSE_S * fs))
    if n < n_min:
        raise ValueError(
            f"exploration record ends at {t[-1]:.3f} s: the pause after the "
            f"rotation must cover at least {MIN_PAUSE_S} s (to "
            f"{PAUSE_START_S + MIN_PAUSE_S} s), ideally {PAUSE_END_S} s"
        )
    return PAUSE_START_S + np.arange(n) / fs, fs


def _interp_weights(x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weights of ``np.interp(x, t, ·)`` as a linear map: value = (1−a)·y[lo] + a·y[lo+1].

    Returns (lo, hi, a), each of shape x.shape; queries outside [t[0], t[-1]] take the
    end value, as ``np.interp`` does.
    """
    lo = np.clip(np.searchsorted(t, x, side="right") - 1, 0, t.size - 2)
    hi = lo + 1
    a = np.clip((x - t[lo]) / (t[hi] - t[lo]), 0.0, 1.0)
    return lo, hi, a


def _rotation_weights(t: np.ndarray) -> np.ndarray:
    """The rotation part as a matrix: ``weights @ torque`` gives the 11 window means, N·m.

    Args:
      t: validated clock, s. Shape [N].
    Returns:
      float64 [11, N]; each row sums to 1.
    """
    weights = np.zeros((_N_ROT, t.size))
    for k, tc in enumerate(ROTATION_SAMPLE_T_S):
        lo_edge = max(tc - ROTATION_WINDOW_HALF_S, 0.0) - _TIME_TOL_S
        hi_edge = tc + ROTATION_WINDOW_HALF_S + _TIME_TOL_S
        inside = (t >= lo_edge) & (t <= hi_edge)
        if np.any(inside):
            weights[k, inside] = 1.0 / np.count_nonzero(inside)
        else:  # sparse sampling: no sample within ±50 ms, interpolate at tc
            lo, hi, a = _interp_weights(np.asarray(tc), t)
            weights[k, lo] += 1.0 - a
            weights[k, hi] += a
    return weights


def _periodic_hann(n: int) -> np.ndarray:
    """Periodic (DFT-even) Hann window, shape [n]: ½ − ½cos(2πj/n); Σw = n/2."""
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)


def _check_pair(t_s: np.ndarray, torque_nm: np.ndarray, total_mass_g: float) -> tuple[np.ndarray, np.ndarray, float]:
    t = _check_time(t_s)
    tau = np.asarray(torque_nm, dtype=np.float64)
    if tau.shape != t.shape:
        raise ValueError(
            f"exploration torque_nm has shape {tau.shape} but t_s has shape {t.shape}; they must be the same length"
        )
    if not np.all(np.isfinite(tau)):
        raise ValueError("exploration torque_nm contains NaN or infinite values")
    mass = float(total_mass_g)
    if not np.isfinite(mass):
        raise ValueError(f"total_mass_g must be a finite number, got {total_mass_g!r}")
    return t, tau, mass


def liquid_feature(t_s: np.ndarray, torque_nm: np.ndarray, total_mass_g: float) -> np.ndarray:
    """The 33-D liquid feature of one exploration record (module docstring, §4 of the contract).

    Args:
      t_s: time, s, 0 at the start of the rotation, strictly increasing. Shape [N].
        Any sample rate of at least 5 Hz; may be slightly irregular.
      torque_nm: wrist torque about the rotation axis, N·m. Shape [N].
      total_mass_g: bottle + liquid, g.
    Returns:
      float64 [33]: 11 rotation torques (N·m), 21 spectrum amplitudes (N·m), mass (g).
    Raises:
      ValueError: lengths differ, non-finite values, a clock that is not increasing, does
        not start by 50 ms or end after 3 s (1 s rotation + 2 s of pause), or a rate < 5 Hz.
    """
    t, tau, mass = _check_pair(t_s, torque_nm, total_mass_g)
    rotation = _rotation_weights(t) @ tau

    grid, fs = _pause_grid(t)
    y = np.interp(grid, t, tau)
    y = y - y.mean()
    w = _periodic_hann(grid.size)
    amplitude = 2.0 * np.abs(np.fft.rfft(w * y)) / w.sum()
    freqs = np.fft.rfftfreq(grid.size, d=1.0 / fs)
    spectrum = np.interp(SPECTRUM_FREQ_HZ, freqs, amplitude)

    return np.concatenate([rotation, spectrum, [mass]])


def feature_from_trial(trial: Trial) -> np.ndarray:
    """:func:`liquid_feature` of a trial's exploration and ``total_mass_g``; float64 [33].

    Raises ValueError naming the trial when its record cannot give a feature.
    """
    try:
        return liquid_feature(trial.explore.t_s, trial.explore.torque_nm, trial.total_mass_g)
    except ValueError as exc:
        raise ValueError(f"trial {trial.id}: {exc}") from exc


def features_of(trials: Sequence[Trial]) -> np.ndarray:
    """Features of several trials, in order; float64 [n, 33] (n may be 0)."""
    rows = [feature_from_trial(trial) for trial in trials]
    return np.stack(rows) if rows else np.zeros((0, FEATURE_DIM))


@dataclasses.dataclass(frozen=True)
class FeatureOperators:
    """The feature of records on one fixed clock as linear maps (see :func:`feature_matrices`).

    For a torque x (N·m, shape [N]) on that clock::

        feature = concat(rotation @ x, spectrum_interp @ |spectrum_dft @ x|, [total_mass_g])

    Attributes:
      rotation: float64 [11, N], the window means (or interpolation) at 0.0 … 1.0 s.
      spectrum_dft: complex128 [K, N], resampling + mean removal + Hann + DFT + 2/Σw
        scaling, for the K lowest rFFT bins (enough to bracket 2.5 Hz).
      spectrum_interp: float64 [21, K], linear interpolation of bin amplitudes at
        :data:`SPECTRUM_FREQ_HZ`.
      bin_freq_hz: float64 [K], the frequencies of those bins, Hz.
    """

    rotation: np.ndarray
    spectrum_dft: np.ndarray
    spectrum_interp: np.ndarray
    bin_freq_hz: np.ndarray


def feature_matrices(t_s: np.ndarray) -> FeatureOperators:
    """The feature definition of :func:`liquid_feature` as matrices on the clock ``t_s``.

    Meant for a simulated torque on a fixed uniform clock (build once, then use the
    matrices as constants in JAX). The amplitude ``|·|`` is not differentiable where a
    bin is exactly zero; a JAX caller should use ``sqrt(re² + im² + eps)`` there.

    Args:
      t_s: time, s, as in :func:`liquid_feature`. Shape [N].
    Returns:
      :class:`FeatureOperators` for that clock.
    """
    t = _check_time(t_s)
    grid, fs = _pause_grid(t)
    n_grid = grid.size
    freqs = np.fft.rfftfreq(n_grid, d=1.0 / fs)
    n_bins = min(freqs.size, int(np.searchsorted(freqs, SPECTRUM_FREQ_HZ[-1], side="left")) + 1)

    # DFT rows of the windowed, scaled signal on the grid: [K, N_grid].
    w = _periodic_hann(n_grid)
    phase = np.outer(np.arange(n_bins), np.arange(n_grid)) % n_grid  # exact integer phase
    dft_grid = np.exp(-2j * np.pi * phase / n_grid) * (w * (2.0 / w.sum()))
    # Mean removal, y − mean(y): D(y − 1·mean) = (D − (D·1)/N)·y.
    dft_grid = dft_grid - dft_grid.sum(axis=1, keepdims=True) / n_grid
    # Resampling as a sparse [N_grid, N] matrix, two entries per row (np.interp weights).
    lo, hi, a = _interp_weights(grid, t)
    rows = np.arange(n_grid)
    resample = scipy.sparse.csr_matrix(
        (np.concatenate([1.0 - a, a]), (np.concatenate([rows, rows]), np.concatenate([lo, hi]))), shape=(n_grid, t.size)
    )
    spectrum_dft = np.asarray((resample.T @ dft_grid.T).T)

    eye = np.eye(n_bins)
    spectrum_interp = np.stack([np.interp(SPECTRUM_FREQ_HZ, freqs[:n_bins], eye[k]) for k in range(n_bins)], axis=1)
    return FeatureOperators(
        rotation=_rotation_weights(t),
        spectrum_dft=spectrum_dft,
        spectrum_interp=spectrum_interp,
        bin_freq_hz=freqs[:n_bins],
    )


def apply_feature_matrices(ops: FeatureOperators, torque_nm: np.ndarray, total_mass_g: float) -> np.ndarray:
    """The feature from :func:`feature_matrices` operators (numpy); float64 [33].

    Args:
      ops: operators for the clock of ``torque_nm``.
      torque_nm: torque on that clock, N·m. Shape [N].
      total_mass_g: bottle + liquid, g.
    """
    tau = np.asarray(torque_nm, dtype=np.float64)
    if tau.shape != (ops.rotation.shape[1],):
        raise ValueError(
            f"torque_nm has shape {tau.shape} but the operators were built for {ops.rotation.shape[1]} samples"
        )
    spectrum = ops.spectrum_interp @ np.abs(ops.spectrum_dft @ tau)
    return np.concatenate([ops.rotation @ tau, spectrum, [float(total_mass_g)]])
