"""Bottle geometry and the fixed squeeze profile: the two facts of a cell that every
dataset carries (root attributes ``bottle`` and ``squeeze_profile`` of ``ka.dataset/1``)
and that a fitted model is tied to.

Both are frozen dataclasses with JSON round trips that follow ``DATA_FORMAT.md`` §1
exactly; validation raises :class:`ConfigError` with a message that names the field.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """A bottle or squeeze-profile description that cannot be used."""


def _parse_json(text: str, where: str) -> Any:
    try:
        return json.loads(text)
    except (TypeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{where}: not valid JSON ({exc})") from None


def _positive_float(obj: dict[str, Any], key: str, where: str) -> float:
    if key not in obj:
        raise ConfigError(f"{where}: missing key '{key}'")
    try:
        value = float(obj[key])
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: '{key}' must be a number, got {obj[key]!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise ConfigError(f"{where}: '{key}' must be a finite positive number, got {value}")
    return value


@dataclasses.dataclass(frozen=True)
class Bottle:
    """A squeeze bottle, as in ``DATA_FORMAT.md`` §1 ``bottle``.

    Attributes:
      mass_empty_g: empty bottle with cap, g.
      capacity_ml: brim-full internal volume, ml.
      inner_diameter_mm: inner diameter of the cylindrical body, mm.
      height_mm: inner height of the body (base to shoulder), mm.
      nozzle_diameter_mm: diameter of the nozzle orifice, mm.
    """

    mass_empty_g: float
    capacity_ml: float
    inner_diameter_mm: float
    height_mm: float
    nozzle_diameter_mm: float

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, obj: Any, where: str = "bottle") -> Bottle:
        if not isinstance(obj, dict):
            raise ConfigError(f"{where}: expected a JSON object, got {type(obj).__name__}")
        fields = [f.name for f in dataclasses.fields(cls)]
        return cls(**{k: _positive_float(obj, k, where) for k in fields})

    @classmethod
    def from_json(cls, text: str, where: str = "bottle") -> Bottle:
        return cls.from_dict(_parse_json(text, where), where)


@dataclasses.dataclass(frozen=True)
class SqueezeProfile:
    """Commanded finger separation over one squeeze cycle, piecewise linear.

    Attributes:
      t_s: knot times, s, strictly increasing from 0. Shape [K].
      gripper_mm: finger separation at each knot, mm. Shape [K].
    """

    t_s: tuple[float, ...]
    gripper_mm: tuple[float, ...]

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, dtype=float)
        g = np.asarray(self.gripper_mm, dtype=float)
        if t.ndim != 1 or g.shape != t.shape or t.size < 2:
            raise ConfigError(
                f"squeeze_profile: 't_s' and 'gripper_mm' must be lists of the same length >= 2, "
                f"got {t.size} and {g.size}"
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(g))):
            raise ConfigError("squeeze_profile: values must be finite numbers")
        if t[0] != 0.0 or np.any(np.diff(t) <= 0.0):
            raise ConfigError("squeeze_profile: 't_s' must start at 0 and increase strictly")
        if np.any(g <= 0.0):
            raise ConfigError("squeeze_profile: 'gripper_mm' must be positive")

    @property
    def duration_s(self) -> float:
        """Length of the squeeze cycle, s."""
        return float(self.t_s[-1])

    def gripper_at(self, t_s: np.ndarray | float) -> np.ndarray:
        """Commanded separation at times ``t_s`` (any shape), mm; held constant outside."""
        return np.interp(np.asarray(t_s, dtype=float), self.t_s, self.gripper_mm)

    def closing_speed_at(self, t_s: np.ndarray | float) -> np.ndarray:
        """Closing speed -d(gripper)/dt at ``t_s``, mm/s (right-continuous; 0 outside)."""
        t = np.asarray(t_s, dtype=float)
        knots = np.asarray(self.t_s)
        slopes = -np.diff(self.gripper_mm) / np.diff(knots)
        idx = np.searchsorted(knots, t, side="right") - 1
        inside = (idx >= 0) & (idx < slopes.size)
        return np.where(inside, slopes[np.clip(idx, 0, slopes.size - 1)], 0.0)

    def to_json(self) -> str:
        return json.dumps({"t_s": list(self.t_s), "gripper_mm": list(self.gripper_mm)})

    @classmethod
    def from_dict(cls, obj: Any, where: str = "squeeze_profile") -> SqueezeProfile:
        if not isinstance(obj, dict) or "t_s" not in obj or "gripper_mm" not in obj:
            raise ConfigError(f"{where}: expected an object with 't_s' and 'gripper_mm' lists")
        try:
            t = tuple(float(v) for v in obj["t_s"])
            g = tuple(float(v) for v in obj["gripper_mm"])
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: 't_s' and 'gripper_mm' must be lists of numbers") from None
        return cls(t, g)

    @classmethod
    def from_json(cls, text: str, where: str = "squeeze_profile") -> SqueezeProfile:
        return cls.from_dict(_parse_json(text, where), where)


# The paper's cell: a 16 oz squeeze bottle (PAPER.md). Dimensions of a common 16 oz
# LDPE squeeze bottle, estimated: 62 mm inner diameter, 190 mm body, about 560 ml brim full,
# a 3.2 mm orifice.
DEFAULT_BOTTLE = Bottle(
    mass_empty_g=38.0,
    capacity_ml=560.0,
    inner_diameter_mm=62.0,
    height_mm=190.0,
    nozzle_diameter_mm=3.2,
)

# The paper's fixed finger motion: 2 s rapid close, then 15 s gradual close (PAPER.md).
# The fingers start touching the bottle (separation = outer diameter, 1 mm wall each side).
DEFAULT_SQUEEZE = SqueezeProfile(t_s=(0.0, 2.0, 17.0), gripper_mm=(64.0, 51.0, 48.0))
