"""The paper's *Simple* baseline (paper.tex §IV-B.1): the flow rate is the rate at which
the fingers reduce the bottle's volume, with no liquid physics, under a constant-speed
squeeze; it has no stacking model, so its strokes are planned with the ground-truth
(measured) stacking curve (*Simple+GT*).

Here:
- the squeeze it commands is the cell's profile made constant-speed: the same start and
  end separation and duration, one straight ramp (the paper: "we employ a consistent
  squeezing speed for this approach"). The model stores it as its ``squeeze_profile``;
  the cell's own profile is kept as ``cell_profile`` and is what :meth:`check_cell`
  compares with.
- volume reduction: the round section pressed to a stadium of the same perimeter
  (``physics.nozzle.squeezed_volume_m3``, no spread) over one effective squeezed length
  of the body, the only fitted constant: it makes the volume taken by the fingers over a
  whole cycle equal to the mean volume the train trials dispensed over theirs (the two
  profiles share their end points, so the volume taken over a cycle is the same).
- stacking: the "+GT" curve copied from the dataset's measured stacking curve of the
  trial's liquid (``fit.model.stacking_or_nan``), NaN (null in ``ka.predictions/1``)
  for a liquid without stacking measurements.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fit.data import TrialArrays
from fit.model import (
    ModelConfig,
    ModelError,
    Prediction,
    check_cell_matches,
    needs_more_than_features,
    no_properties,
    stacking_or_nan,
)
from ka.config import Bottle, SqueezeProfile
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.dataset_records import Liquid, Trial

# Grid on which the volume loss is differentiated, s: fine against the 1 s knots.
_DT_S = 0.01


def constant_speed_profile(profile: SqueezeProfile) -> SqueezeProfile:
    """One straight ramp from the profile's first to its last separation over its duration."""
    return SqueezeProfile((0.0, profile.duration_s), (float(profile.gripper_mm[0]), float(profile.gripper_mm[-1])))


def wall_mm() -> float:
    """Both bottle walls between the fingers, mm: the grey-box physics' nominal value (a
    geometric constant, not a fitted liquid property)."""
    from physics import nozzle

    return float(nozzle.nozzle_cell_physical(nozzle.init_nozzle_cell()).wall_mm)


def squeezed_ml(separation_mm: np.ndarray, bottle: Bottle, squeezed_length_m: float) -> np.ndarray:
    """Volume the fingers take from the bottle at each separation, ml (shape of the input)."""
    from physics import nozzle

    v = nozzle.squeezed_volume_m3(
        np.asarray(separation_mm, float), bottle.inner_diameter_mm / 2000.0, squeezed_length_m, 0.0, wall_mm()
    )
    return np.asarray(v, dtype=float) * 1e6


def volume_loss_flow_ml_s(
    profile: SqueezeProfile, bottle: Bottle, squeezed_length_m: float, t_s: np.ndarray = FLOW_T_S
) -> np.ndarray:
    """Rate of bottle-volume reduction under ``profile`` at ``t_s``, ml/s (Simple's flow)."""
    t = np.arange(0.0, profile.duration_s + _DT_S / 2, _DT_S)
    rate = np.gradient(squeezed_ml(profile.gripper_at(t), bottle, squeezed_length_m), t)
    return np.interp(t_s, t, rate)


def fit_squeezed_length_m(arrays: TrialArrays, profile: SqueezeProfile, bottle: Bottle) -> float:
    """The effective squeezed length, m, that makes a cycle's volume loss the train trials'
    mean dispensed volume (trapezoid integral of the measured flow over the cycle)."""
    dispensed_ml = float(np.mean(np.trapezoid(arrays.flow_ml_s, FLOW_T_S, axis=1)))
    per_metre = float(
        squeezed_ml(np.array([profile.gripper_mm[-1]]), bottle, 1.0)[0]
        - squeezed_ml(np.array([profile.gripper_mm[0]]), bottle, 1.0)[0]
    )
    if per_metre <= 0.0 or dispensed_ml <= 0.0:
        raise ModelError(
            "method simple: the squeeze profile does not press the bottle (or the train "
            "trials dispensed nothing), so there is no volume reduction to fit"
        )
    return dispensed_ml / per_metre


class SimpleModel:
    """A loaded Simple model (the ``fit.model.Model`` protocol)."""

    method = "simple"
    from_exploration = False  # its strokes need the ground-truth stacking curve

    def __init__(self, config: ModelConfig, path: Path | str = "<memory>") -> None:
        if config.method != self.method:
            raise ModelError(f"a {config.method} config cannot make a simple model")
        self.config = config
        self.bottle, self.squeeze_profile = config.bottle, config.squeeze_profile
        try:
            self.cell_profile = SqueezeProfile.from_dict(config.document["cell_profile"])
            self.squeezed_length_m = float(config.document["squeezed_length_m"])
        except Exception as exc:  # noqa: BLE001
            raise ModelError(f"{path}: corrupt model ({type(exc).__name__}: {exc}); train it again") from None
        if not np.isfinite(self.squeezed_length_m) or self.squeezed_length_m <= 0:
            raise ModelError(f"{path}: corrupt model (squeezed length {self.squeezed_length_m}); train it again")
        self.flow_ml_s = volume_loss_flow_ml_s(self.squeeze_profile, self.bottle, self.squeezed_length_m)

    @property
    def description(self) -> str:
        return (
            f"simple (bottle volume reduction under a constant-speed squeeze, +GT stacking: the "
            f"dataset's measured curve; kitchen-artist {self.config.version})"
        )

    def check_cell(self, bottle: Bottle, profile: SqueezeProfile, allow_mismatch: bool = False) -> None:
        """The cell must have the bottle and the profile this model was derived from; the
        planner then commands ``self.squeeze_profile`` (the constant-speed ramp)."""
        check_cell_matches(self.bottle, self.cell_profile, bottle, profile, allow_mismatch)

    def feature_distance(self, features: np.ndarray) -> np.ndarray:
        raise needs_more_than_features("simple", "the liquid's measured stacking curve (Simple+GT)")

    def predict_features(self, features: np.ndarray, flow_t_s: np.ndarray = FLOW_T_S) -> list[Prediction]:
        raise needs_more_than_features("simple", "the liquid's measured stacking curve (Simple+GT)")

    def predict(self, trial: Trial, liquid: Liquid | None = None) -> Prediction:
        """The same flow curve for every trial; the stacking curve of ``liquid`` (NaN without)."""
        return Prediction(
            FLOW_T_S.copy(), self.flow_ml_s.copy(), STACKING_WIDTHS_MM.copy(), stacking_or_nan(liquid), no_properties()
        )


def fit_simple(
    arrays: TrialArrays, bottle: Bottle, profile: SqueezeProfile, seed: int = 0, **extra: Any
) -> tuple[SimpleModel, dict[str, bytes | str]]:
    """Fit Simple's one constant on the train trials: (model, MODEL_DIR files)."""
    length = fit_squeezed_length_m(arrays, profile, bottle)
    config = ModelConfig.new(
        "simple",
        bottle,
        constant_speed_profile(profile),
        seed,
        cell_profile={"t_s": list(profile.t_s), "gripper_mm": list(profile.gripper_mm)},
        squeezed_length_m=length,
        wall_mm=wall_mm(),
        **extra,
    )
    return SimpleModel(config), {"config.json": config.to_json()}
