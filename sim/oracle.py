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

import numpy as np

from ka.config import SqueezeProfile
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from sim.cell import LABEL_DELAY_S, SimCell
from sim.deposit import ML_CM_TO_MM2, BeadLiquid
from sim.world import World

# Bisection steps on log(volume per length): 1e-4..10 ml/cm to float resolution.
_BISECTION_STEPS = 60
_VPL_RANGE_ML_CM = (1e-4, 10.0)


def true_flow_ml_s(cell: SimCell, profile: SqueezeProfile | None = None, t_s: np.ndarray = FLOW_T_S) -> np.ndarray:
    """Noiseless outflow of the bottle in ``cell`` under ``profile`` (default: the cell's
    fixed one, followed by its release), ml/s at ``t_s``. Does not change the cell."""
    cmd_t, cmd_d = cell.world.profile_command(profile or cell.squeeze_profile)
    out = cell.world.true_squeeze(cell._flow_liquid(cell._require_bottle()), cell.bottle, cmd_t, cmd_d)
    return np.interp(t_s, out.t_s, out.flow_ml_s)


def reading_age_s(cell: SimCell) -> float:
    """Age of the middle of a stroke when it is read, s (:func:`age_when_read_s` of the
    cell's squeeze profile and world)."""
    return age_when_read_s(cell.squeeze_profile, cell.world)


def age_when_read_s(profile: SqueezeProfile, world: World) -> float:
    """Age of the middle of a stroke of ``profile`` when it is read on ``world``'s plate, s:
    half a squeeze cycle plus the recording tail and the operator's delay."""
    return 0.5 * profile.duration_s + world.record_after_s + LABEL_DELAY_S


def true_stacking_ml_cm(cell: SimCell, widths_mm: np.ndarray = STACKING_WIDTHS_MM) -> np.ndarray:
    """Volume per length, ml/cm, whose bead is ``widths_mm`` wide when read (deposit law of
    the liquid in ``cell``, no ripple). Shape of ``widths_mm``."""
    bead = cell._bead_liquid(cell._require_bottle())
    return stacking_ml_cm(cell.world, bead, reading_age_s(cell), widths_mm)


def stacking_ml_cm(
    world: World, bead: BeadLiquid, age_s: float, widths_mm: np.ndarray = STACKING_WIDTHS_MM
) -> np.ndarray:
    """Volume per length, ml/cm, that ``world``'s deposit law needs for a bead of ``bead``
    to be ``widths_mm`` wide ``age_s`` after it landed; bisection on log volume per length
    (the width grows with the cross-section). Shape of ``widths_mm``."""
    w = np.asarray(widths_mm, float)
    lo = np.full(w.shape, np.log(_VPL_RANGE_ML_CM[0]))
    hi = np.full(w.shape, np.log(_VPL_RANGE_ML_CM[1]))
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        wide = world.bead_width_mm(np.exp(mid) * ML_CM_TO_MM2, age_s, bead) > w
        hi = np.where(wide, mid, hi)
        lo = np.where(wide, lo, mid)
    return np.exp(0.5 * (lo + hi))
