"""Validation of ``ka.dataset/1`` records (``DATA_FORMAT.md`` §1), shared by loading and saving.

:func:`validate_dataset` checks a :class:`ka.dataset_records.Dataset` against every rule of
the contract — names, splits, references, numbers and every array — and raises
:class:`ka.dataset_records.DatasetError` on the first problem, as one line
``"<file>: <group>: <problem>; <fix>"`` (:func:`dataset_error`, which reading uses too).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from ka.config import Bottle, SqueezeProfile
from ka.dataset_records import (
    EXPLORE_KEYS,
    SQUEEZE_KEYS,
    STACKING_KEYS,
    Dataset,
    DatasetError,
    Exploration,
    Liquid,
    Squeeze,
    Stacking,
    Trial,
)

SPLITS = ("train", "test")

# DATA_FORMAT.md §1: "<name> is lowercase, _ for spaces". Digits are allowed ("sauce_2");
# anything else (spaces, capitals, '-', '/') is refused so that names stay CLI-safe.
_LIQUID_NAME = re.compile(r"[a-z0-9]+(?:_[a-z0-9]+)*")

# Fixes appended to messages, one per kind of record.
FIX_TRIAL = "re-record the trial or drop it"
FIX_LIQUID = "fix the liquid's record"
FIX_ROOT = "write the file with ka.dataset.save_dataset"


# --------------------------------------------------------------------------------------
# Messages and names
# --------------------------------------------------------------------------------------


def one_line(text: object) -> str:
    """``str(text)`` with newlines folded into spaces, for one-line error messages."""
    return " ".join(str(text).split())


def dataset_error(file: str, group: str | None, problem: str, fix: str | None = None) -> DatasetError:
    """``DatasetError("<file>: <group>: <problem>; <fix>")``; ``group`` None for file-level."""
    parts = [file] + ([group] if group else []) + [problem]
    message = ": ".join(parts) + (f"; {fix}" if fix else "")
    return DatasetError(one_line(message))


def suggest_liquid_name(name: str) -> str:
    """A valid liquid name close to ``name``: lowercase, ``_`` for spaces and dashes."""
    cleaned = re.sub(r"[^a-z0-9]+", "_", name.strip().lower()).strip("_")
    return cleaned or "liquid"


def is_valid_liquid_name(name: object) -> bool:
    """True when ``name`` is lowercase letters/digits with single ``_`` between words."""
    return isinstance(name, str) and _LIQUID_NAME.fullmatch(name) is not None


def is_valid_trial_id(trial_id: object) -> bool:
    """True when ``trial_id`` can be one HDF5 group name: non-empty, no '/', no NUL, not '.'."""
    return isinstance(trial_id, str) and trial_id not in ("", ".") and "/" not in trial_id and "\0" not in trial_id


# --------------------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------------------


def _check_array(values: Any, key: str, min_samples: int, file: str, group: str, fix: str) -> np.ndarray:
    """``values`` as a finite 1-D float64 array of at least ``min_samples`` samples.

    Raises DatasetError naming ``file``, ``group`` and the dataset ``key``.
    """
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise dataset_error(file, group, f"'{key}' is not an array of numbers", fix) from None
    if arr.ndim != 1:
        raise dataset_error(file, group, f"'{key}' must be 1-D, got shape {arr.shape}", fix)
    if arr.size < min_samples:
        raise dataset_error(file, group, f"'{key}' has {arr.size} samples, fewer than {min_samples}", fix)
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0])
        raise dataset_error(file, group, f"'{key}' has a non-finite value ({arr[i]}) at index {i}", fix)
    return arr


def _check_increasing(arr: np.ndarray, key: str, file: str, group: str, fix: str) -> None:
    """Raise unless ``arr`` (1-D) is strictly increasing; names the first bad index."""
    bad = np.flatnonzero(np.diff(arr) <= 0.0)
    if bad.size:
        raise dataset_error(file, group, f"'{key}' is not strictly increasing at index {int(bad[0]) + 1}", fix)


def _check_same_length(arrays: Mapping[str, np.ndarray], file: str, group: str, fix: str) -> None:
    """Raise unless every array in ``arrays`` (key -> 1-D array) has the same length."""
    (first, ref), *rest = arrays.items()
    for key, arr in rest:
        if arr.size != ref.size:
            raise dataset_error(
                file, group, f"mismatched lengths: '{first}' has {ref.size} samples but '{key}' has {arr.size}", fix
            )


def is_real_number(value: Any) -> bool:
    """True for Python/numpy ints and floats (bool and complex are not numbers here)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _check_number(
    value: Any,
    key: str,
    file: str,
    group: str,
    fix: str,
    *,
    positive: bool = False,
    nonnegative: bool = False,
    allow_nan: bool = False,
) -> float:
    """``value`` as a float; finite (or NaN if ``allow_nan``), and > 0 / >= 0 if asked."""
    if not is_real_number(value):
        raise dataset_error(file, group, f"'{key}' must be a number, got {value!r}", fix)
    x = float(value)
    if allow_nan and math.isnan(x):
        return x
    what = "a finite positive number" if positive else "a finite number >= 0" if nonnegative else "a finite number"
    what += " or NaN" if allow_nan else ""
    if not math.isfinite(x) or (positive and x <= 0.0) or (nonnegative and x < 0.0):
        raise dataset_error(file, group, f"'{key}' must be {what}, got {x}", fix)
    return x


# --------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------


def _validate_stacking(stacking: Stacking, file: str, group: str) -> None:
    if not isinstance(stacking, Stacking):
        raise dataset_error(
            file, group, f"stacking must be a Stacking record, got {type(stacking).__name__}", FIX_LIQUID
        )
    arrays = {key: _check_array(getattr(stacking, key), key, 1, file, group, FIX_LIQUID) for key in STACKING_KEYS}
    _check_same_length(arrays, file, group, FIX_LIQUID)
    if np.any(arrays["volume_per_length_ml_cm"] <= 0.0):
        raise dataset_error(file, group, "'volume_per_length_ml_cm' must be positive", FIX_LIQUID)


def _validate_liquid(key: str, liquid: Liquid, file: str) -> None:
    """Check one ``/liquids/<key>`` record (name, split, density, viscosity, stacking)."""
    group = f"/liquids/{key}"
    if not isinstance(liquid, Liquid):
        raise dataset_error(file, group, f"expected a Liquid record, got {type(liquid).__name__}")
    if not is_valid_liquid_name(key):
        raise dataset_error(
            file,
            group,
            f"liquid name {key!r} is not lowercase with '_' for spaces",
            f"rename it, e.g. to {suggest_liquid_name(str(key))!r}",
        )
    if liquid.name != key:
        raise dataset_error(
            file, group, f"the record's name is {liquid.name!r}, not {key!r}", "key the liquids dict by Liquid.name"
        )
    if liquid.split not in SPLITS:
        raise dataset_error(file, group, f"'split' must be 'train' or 'test', got {liquid.split!r}", FIX_LIQUID)
    _check_number(liquid.density_g_ml, "density_g_ml", file, group, FIX_LIQUID, positive=True)
    _check_number(liquid.viscosity_cp, "viscosity_cp", file, group, FIX_LIQUID, positive=True, allow_nan=True)
    if liquid.stacking is not None:
        _validate_stacking(liquid.stacking, file, f"{group}/stacking")


def _validate_trial(key: str, trial: Trial, liquids: Mapping[str, Liquid], file: str) -> None:
    """Check one ``/trials/<key>`` record: attributes, references and every array."""
    group = f"/trials/{key}"
    if not isinstance(trial, Trial):
        raise dataset_error(file, group, f"expected a Trial record, got {type(trial).__name__}")
    if not is_valid_trial_id(key):
        raise dataset_error(
            file,
            group,
            f"trial id {key!r} is not a valid HDF5 name (empty, '.', or contains '/')",
            "choose an id like 't00042'",
        )
    if trial.id != key:
        raise dataset_error(
            file, group, f"the record's id is {trial.id!r}, not {key!r}", "key the trials dict by Trial.id"
        )
    if trial.liquid not in liquids:
        raise dataset_error(
            file,
            group,
            f"unknown liquid {trial.liquid!r} (not under /liquids)",
            "add the liquid or fix the trial's 'liquid' attribute",
        )
    _check_number(trial.fill_ml, "fill_ml", file, group, FIX_TRIAL, nonnegative=True)
    _check_number(trial.total_mass_g, "total_mass_g", file, group, FIX_TRIAL, positive=True)

    explore_group = f"{group}/explore"
    if not isinstance(trial.explore, Exploration):
        raise dataset_error(file, explore_group, "expected an Exploration record", FIX_TRIAL)
    explore = {k: _check_array(getattr(trial.explore, k), k, 2, file, explore_group, FIX_TRIAL) for k in EXPLORE_KEYS}
    _check_same_length(explore, file, explore_group, FIX_TRIAL)
    _check_increasing(explore["t_s"], "t_s", file, explore_group, FIX_TRIAL)

    squeeze_group = f"{group}/squeeze"
    if not isinstance(trial.squeeze, Squeeze):
        raise dataset_error(file, squeeze_group, "expected a Squeeze record", FIX_TRIAL)
    squeeze = {k: _check_array(getattr(trial.squeeze, k), k, 2, file, squeeze_group, FIX_TRIAL) for k in SQUEEZE_KEYS}
    _check_same_length({k: squeeze[k] for k in ("t_s", "gripper_mm", "wrist_force_n")}, file, squeeze_group, FIX_TRIAL)
    _check_same_length({k: squeeze[k] for k in ("scale_t_s", "scale_mass_g")}, file, squeeze_group, FIX_TRIAL)
    _check_increasing(squeeze["t_s"], "t_s", file, squeeze_group, FIX_TRIAL)
    _check_increasing(squeeze["scale_t_s"], "scale_t_s", file, squeeze_group, FIX_TRIAL)


def validate_dataset(ds: Dataset, file: str = "<dataset>") -> None:
    """Check ``ds`` against every rule of ``ka.dataset/1``; ``file`` labels the messages.

    The same rules apply to a file being loaded and to a dataset about to be saved.
    Raises DatasetError on the first problem.
    """
    if not isinstance(ds, Dataset):
        raise dataset_error(file, None, f"expected a Dataset, got {type(ds).__name__}")
    if not isinstance(ds.bottle, Bottle):
        raise dataset_error(file, "/", "'bottle' must be a ka.config.Bottle")
    if not isinstance(ds.squeeze_profile, SqueezeProfile):
        raise dataset_error(file, "/", "'squeeze_profile' must be a ka.config.SqueezeProfile")
    if not isinstance(ds.source, str):
        raise dataset_error(file, "/", f"'source' must be text, got {type(ds.source).__name__}")
    for key, liquid in ds.liquids.items():
        _validate_liquid(key, liquid, file)
    for key, trial in ds.trials.items():
        _validate_trial(key, trial, ds.liquids, file)
