"""The records of the ``ka.dataset/1`` contract (``DATA_FORMAT.md`` §1), as frozen dataclasses
of numpy arrays, and the error every dataset problem raises.

One record per HDF5 group: :class:`Dataset` (the file), :class:`Liquid` (``/liquids/<name>``)
with its :class:`Stacking`, :class:`Trial` (``/trials/<id>``) with its :class:`Exploration`
and :class:`Squeeze`. ``ka.dataset_validate`` checks them against the contract; ``ka.dataset``
reads and writes them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ka.config import Bottle, SqueezeProfile

FORMAT = "ka.dataset/1"
# HDF5 dataset names of each record's arrays, in field order (DATA_FORMAT.md §1).
EXPLORE_KEYS = ("t_s", "angle_rad", "torque_nm")
SQUEEZE_KEYS = ("t_s", "gripper_mm", "wrist_force_n", "scale_t_s", "scale_mass_g")
STACKING_KEYS = ("volume_per_length_ml_cm", "thickness_mm")


class DatasetError(ValueError):
    """A dataset file that does not follow ``ka.dataset/1``, or a write that was refused."""


@dataclasses.dataclass(frozen=True)
class Stacking:
    """Labelled stacking measurements of one liquid (``/liquids/<name>/stacking``).

    Attributes:
      volume_per_length_ml_cm: dispensed volume per length of each stream, ml/cm. Shape [k].
      thickness_mm: labelled stream width of each stream, mm. Shape [k].
    """

    volume_per_length_ml_cm: np.ndarray
    thickness_mm: np.ndarray


@dataclasses.dataclass(frozen=True)
class Liquid:
    """One liquid (``/liquids/<name>``).

    Attributes:
      name: lowercase, ``_`` for spaces.
      split: ``"train"`` or ``"test"``.
      density_g_ml: true density, g/ml.
      viscosity_cp: viscometer reading, cP, or NaN when unknown.
      stacking: labelled streams, or None for liquids that do not hold a shape.
    """

    name: str
    split: str
    density_g_ml: float
    viscosity_cp: float
    stacking: Stacking | None = None


@dataclasses.dataclass(frozen=True)
class Exploration:
    """The exploration record (``/trials/<id>/explore``): 0 s at the start of the 90°
    rotation (1 s), then a 10 s pause.

    Attributes:
      t_s: time, s, strictly increasing. Shape [N].
      angle_rad: measured wrist rotation angle, rad. Shape [N].
      torque_nm: wrist torque about the rotation axis, N·m. Shape [N].
    """

    t_s: np.ndarray
    angle_rad: np.ndarray
    torque_nm: np.ndarray


@dataclasses.dataclass(frozen=True)
class Squeeze:
    """The squeeze record (``/trials/<id>/squeeze``): 0 s at the start of the profile.

    Attributes:
      t_s: time, s. Shape [M].
      gripper_mm: measured finger separation, mm. Shape [M].
      wrist_force_n: wrist force along gravity, N, same clock as ``t_s``. Shape [M].
      scale_t_s: scale sample times, s. Shape [S].
      scale_mass_g: dispensed mass on the scale, g. Shape [S].
    """

    t_s: np.ndarray
    gripper_mm: np.ndarray
    wrist_force_n: np.ndarray
    scale_t_s: np.ndarray
    scale_mass_g: np.ndarray


@dataclasses.dataclass(frozen=True)
class Trial:
    """One exploration + squeeze trial (``/trials/<id>``).

    Attributes:
      id: group name, like ``t00042``.
      liquid: a name under ``/liquids``.
      fill_ml: true fill volume, ml (scoring and the PP baseline only).
      total_mass_g: bottle + liquid measured before the trial, g (an input feature).
      explore: the exploration record.
      squeeze: the squeeze record.
    """

    id: str
    liquid: str
    fill_ml: float
    total_mass_g: float
    explore: Exploration
    squeeze: Squeeze


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A whole ``ka.dataset/1`` file.

    Attributes:
      bottle: root attribute ``bottle``.
      squeeze_profile: root attribute ``squeeze_profile``.
      source: root attribute ``source`` (free text).
      liquids: by name.
      trials: by id, in file order (sorted ids).
    """

    bottle: Bottle
    squeeze_profile: SqueezeProfile
    source: str
    liquids: dict[str, Liquid]
    trials: dict[str, Trial]
