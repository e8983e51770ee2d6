"""Simulated deposition: how wide a stream is where it landed, when someone reads it.

A stream laid along a path at a time-varying speed leaves a volume per length
lambda(s) = dV/ds; the bead of cross-section A = lambda spreads by a law that is richer
than the grey-box stacking law of ``physics/bead.py``:
- gravity spreading of a power-law film until the width is read (Huppert 1982,
  JFM 121:43, for n = 1; the power-law scaling w ~ t^(n/(2n+3)) of PHYSICS_NOTES §3);
- capillary equilibrium for partial wetting: a circular cap for narrow beads and a
  puddle of height 2 l_c sin(theta/2) for wide ones (de Gennes, Brochard-Wyart & Quéré,
  "Capillarity and Wetting Phenomena", §1.2);
- yield-stress arrest (Balmforth et al.; Liu & Mei), w = 2 (3A / (4 sqrt(2 l_y)))^(2/3);
- the extruded bead as a floor; redistribution along the line; along-line
  irregularity (contact-line pinning, surface roughness) with a correlation length.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sim.liquids import SauceRheology

G_M_S2 = 9.81
ML_CM_TO_MM2 = 100.0  # 1 ml/cm = 1000 mm³ / 10 mm


@dataclasses.dataclass(frozen=True)
class BeadLiquid:
    """What spreading depends on: rho g/ml, sigma N/m, contact angle deg, HB tau_y Pa,
    K Pa·s^n, n."""

    density_g_ml: float
    surface_tension_n_m: float
    contact_angle_deg: float
    yield_stress_pa: float
    consistency_pa_sn: float
    flow_index: float

    @classmethod
    def of_row(cls, sauce: SauceRheology) -> BeadLiquid:
        """The nominal bead of a shelf row (``sim.liquids``): its own rheology, without a
        batch's or a temperature's spread."""
        return cls(
            sauce.density_g_ml,
            sauce.surface_tension_n_m,
            sauce.contact_angle_deg,
            sauce.yield_stress_pa,
            sauce.consistency_pa_sn,
            sauce.flow_index,
        )


@dataclasses.dataclass(frozen=True)
class DepositRig:
    """Spreading and measurement details of the simulated plate (estimated)."""

    gravity_prefactor: float = 1.13  # 1.411 / 3^(1/5), Huppert's planar current
    blend_power: float = 4.0  # sharpness of the smooth min/max between regimes
    along_line_smoothing_mm: float = 2.0  # the bead redistributes along the line
    irregularity: float = 0.04  # relative width ripple along the line
    irregularity_length_mm: float = 8.0
    label_bias_mm: float = 0.3  # an operator's systematic misreading, per stroke
    label_relative: float = 0.03
    label_noise_mm: float = 0.25  # per reading


def _smooth_min(a: np.ndarray, b: np.ndarray, p: float) -> np.ndarray:
    return (a**-p + b**-p) ** (-1.0 / p)


def bead_width_mm(
    area_mm2: np.ndarray, age_s: np.ndarray | float, liquid: BeadLiquid, rig: DepositRig = DepositRig()
) -> np.ndarray:
    """Width of a straight bead of cross-section ``area_mm2`` after ``age_s``, mm.

    Args:
      area_mm2: cross-section area, mm², any shape (> 0).
      age_s: time since it landed, s, broadcastable.
    Returns:
      width, mm, same shape.
    """
    area = np.maximum(np.asarray(area_mm2, dtype=float), 1e-6) * 1e-6  # m²
    age = np.maximum(np.asarray(age_s, dtype=float), 0.05)
    rho = liquid.density_g_ml * 1000.0
    n = liquid.flow_index
    extruded = np.sqrt(4.0 * area / np.pi)
    half_area = area / 2.0
    gravity = (
        2.0
        * rig.gravity_prefactor
        * (rho * G_M_S2 / liquid.consistency_pa_sn) ** (1 / (2 * n + 3))
        * half_area ** ((n + 2) / (2 * n + 3))
        * age ** (n / (2 * n + 3))
    )
    theta = np.radians(liquid.contact_angle_deg)
    cap_length = np.sqrt(liquid.surface_tension_n_m / (rho * G_M_S2))
    puddle = area / (2.0 * cap_length * np.sin(theta / 2.0))
    cap = 2.0 * np.sin(theta) * np.sqrt(area / (theta - np.sin(theta) * np.cos(theta)))
    capillary = np.maximum(puddle, cap)
    width = _smooth_min(gravity, capillary, rig.blend_power)
    if liquid.yield_stress_pa > 0.0:
        yield_length = liquid.yield_stress_pa / (rho * G_M_S2)
        arrested = 2.0 * (3.0 * area / (4.0 * np.sqrt(2.0 * yield_length))) ** (2.0 / 3.0)
        width = _smooth_min(width, arrested, rig.blend_power)
    width = (width**rig.blend_power + extruded**rig.blend_power) ** (1.0 / rig.blend_power)
    return width * 1000.0


def _correlated_noise(n: int, length: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance noise with a Gaussian correlation over ``length`` samples."""
    if n == 0:
        return np.zeros(0)
    half = int(3 * length) + 1
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / length) ** 2)
    white = rng.standard_normal(n + 2 * half)
    smooth = np.convolve(white, kernel, mode="valid")[:n]
    return smooth / np.sqrt(np.sum(kernel**2))


@dataclasses.dataclass(frozen=True)
class Stroke:
    """A stream on the plate.

    Attributes:
      s_mm: arc length of the centre line, 1 mm steps. Shape [B].
      x_mm, y_mm: centre line in the plate frame, mm. Shape [B].
      volume_per_length_ml_cm: deposited, after redistribution. Shape [B].
      landed_s: mean landing time of the liquid in each bin, s (stroke clock). Shape [B].
      ripple: relative along-line irregularity. Shape [B].
    """

    s_mm: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    volume_per_length_ml_cm: np.ndarray
    landed_s: np.ndarray
    ripple: np.ndarray


def lay_stream(
    t_s: np.ndarray,
    flow_ml_s: np.ndarray,
    x_mm: np.ndarray,
    y_mm: np.ndarray,
    fall_s: float,
    rng: np.random.Generator,
    rig: DepositRig = DepositRig(),
) -> Stroke:
    """Lay the flow ``flow_ml_s(t)`` along the nozzle track ``(x_mm, y_mm)(t)``.

    Liquid leaving the nozzle at t lands under the nozzle's position at t (the stream
    falls straight, ``fall_s`` later). Volume is binned per mm of arc length and spread
    along the line by a Gaussian, so a pause of the nozzle leaves a blob, not a spike.
    """
    seg = np.hypot(np.diff(x_mm), np.diff(y_mm))
    s_track = np.concatenate([[0.0], np.cumsum(seg)])
    dv = np.concatenate([[0.0], 0.5 * (flow_ml_s[1:] + flow_ml_s[:-1]) * np.diff(t_s)])
    dv = np.maximum(dv, 0.0)
    n_bins = int(np.ceil(s_track[-1])) + 1
    edges = np.arange(n_bins + 1) - 0.5
    vol = np.histogram(s_track, bins=edges, weights=dv)[0]
    when = np.histogram(s_track, bins=edges, weights=dv * (t_s + fall_s))[0]
    sigma = rig.along_line_smoothing_mm
    half = int(4 * sigma) + 1
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    kernel /= kernel.sum()
    vol_s = np.convolve(np.pad(vol, half, mode="reflect"), kernel, mode="valid")
    landed = np.divide(when, vol, out=np.full(n_bins, t_s[-1]), where=vol > 0)
    s_mm = np.arange(n_bins, dtype=float)
    return Stroke(
        s_mm=s_mm,
        x_mm=np.interp(s_mm, s_track, x_mm),
        y_mm=np.interp(s_mm, s_track, y_mm),
        volume_per_length_ml_cm=vol_s * 10.0,  # ml per mm -> ml per cm
        landed_s=landed,
        ripple=rig.irregularity * _correlated_noise(n_bins, rig.irregularity_length_mm, rng),
    )


def stroke_widths_mm(
    stroke: Stroke, read_at_s: float, liquid: BeadLiquid, rig: DepositRig = DepositRig()
) -> np.ndarray:
    """True width of ``stroke`` along its arc length when read at ``read_at_s`` (stroke
    clock), mm; 0 where nothing landed. Shape [B]."""
    area = stroke.volume_per_length_ml_cm * ML_CM_TO_MM2
    width = bead_width_mm(np.maximum(area, 1e-6), read_at_s - stroke.landed_s, liquid, rig)
    return np.where(area > 1e-3, width * (1.0 + stroke.ripple), 0.0)
