"""The simulated cell's true curves (scoring only): what a perfect model would predict.

- :func:`true_flow_ml_s` — the outflow of the bottle loaded in a :class:`sim.cell.SimCell`
  now (its batch, temperature, fill and thixotropic structure) under a finger profile,
  with every random input of ``sim.squeeze.simulate_squeeze`` at its mean: no bubbles,
  the air pocket's initial pressure at the middle of its range, no sensor noise. It is the
  true nozzle outflow, not a scale reading.
- :func:`true_stacking_ml_cm` — the volume per length that the deposit law
  (``sim.deposit.bead_width_mm``) needs for each width when the line is read as the
  operator reads it (``sim.cell.LABEL_DELAY_S`` after the stroke, at the age of the
  middle of a squeeze cycle), without the along-line ripple or labelling noise.

Strokes planned with these curves are the *oracle* of the evaluation: their width error is
the floor that the cell's noise (bubbles, ripple, thixotropy during the stroke, labelling)
leaves, which no model can beat.
"""

from __future__ import annotations

import dataclasses
from typing import cast

import numpy as np

from ka.config import SqueezeProfile
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from sim.cell import LABEL_DELAY_S, SimCell
from sim.deposit import ML_CM_TO_MM2, bead_width_mm
from sim.squeeze import FlowLiquid, profile_command, simulate_squeeze

# Bisection steps on log(volume per length): 1e-4..10 ml/cm to float resolution.
_BISECTION_STEPS = 60
_VPL_RANGE_ML_CM = (1e-4, 10.0)


class _MeanValues:
    """Stands in for ``numpy.random.Generator`` in ``simulate_squeeze``: every draw takes its
    mean (uniform: the middle of the range, normal: 0, Poisson: 0 events)."""

    def uniform(self, low: float = 0.0, high: float = 1.0, size=None):
        mid = 0.5 * (low + high)
        return mid if size is None else np.full(size, mid)

    def standard_normal(self, size=None):
        return 0.0 if size is None else np.zeros(size)

    def poisson(self, lam: float = 1.0, size=None):
        return 0 if size is None else np.zeros(size, dtype=int)


def flow_liquid(cell: SimCell) -> FlowLiquid:
    """The squeeze model's view of the bottle loaded in ``cell`` now (as ``SimCell.squeeze``
    builds it; keep the two in step)."""
    st = cell._require_bottle()
    return FlowLiquid(
        fill_ml=st.fill_ml,
        density_g_ml=cell.density_g_ml(st.sauce.name),
        yield_stress_pa=st.yield_stress_pa,
        consistency_pa_sn=st.consistency_pa_sn,
        flow_index=st.sauce.flow_index,
        thixotropy=st.sauce.thixotropy,
        thixotropy_time_s=st.sauce.thixotropy_time_s,
        structure=st.structure,
        surface_tension_n_m=st.sauce.surface_tension_n_m,
    )


def true_flow_ml_s(cell: SimCell, profile: SqueezeProfile | None = None, t_s: np.ndarray = FLOW_T_S) -> np.ndarray:
    """Noiseless outflow of the bottle in ``cell`` under ``profile`` (default: the cell's
    fixed one, followed by its release), ml/s at ``t_s``. Does not change the cell."""
    cmd_t, cmd_d = profile_command(profile or cell.squeeze_profile, cell.squeeze_rig)
    rig = dataclasses.replace(cell.squeeze_rig, bubble_rate_hz=0.0)
    # _MeanValues has the three draws simulate_squeeze makes; a duck stand-in, so cast.
    mean_draws = cast(np.random.Generator, _MeanValues())
    out = simulate_squeeze(flow_liquid(cell), cell.bottle, cmd_t, cmd_d, mean_draws, rig)
    return np.interp(t_s, out.t_s, out.flow_ml_s)


def reading_age_s(cell: SimCell) -> float:
    """Age of the middle of a stroke when it is read, s: half a squeeze cycle plus the
    recording tail and the operator's delay."""
    return 0.5 * cell.squeeze_profile.duration_s + cell.squeeze_rig.record_after_s + LABEL_DELAY_S


def true_stacking_ml_cm(cell: SimCell, widths_mm: np.ndarray = STACKING_WIDTHS_MM) -> np.ndarray:
    """Volume per length, ml/cm, whose bead is ``widths_mm`` wide when read (deposit law of
    the liquid in ``cell``, no ripple); bisection on log volume per length (the width grows
    with the cross-section). Shape of ``widths_mm``."""
    bead = cell._bead_liquid(cell._require_bottle())
    age = reading_age_s(cell)
    w = np.asarray(widths_mm, float)
    lo = np.full(w.shape, np.log(_VPL_RANGE_ML_CM[0]))
    hi = np.full(w.shape, np.log(_VPL_RANGE_ML_CM[1]))
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        wide = bead_width_mm(np.exp(mid) * ML_CM_TO_MM2, age, bead, cell.deposit_rig) > w
        hi = np.where(wide, mid, hi)
        lo = np.where(wide, lo, mid)
    return np.exp(0.5 * (lo + hi))
