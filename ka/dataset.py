"""HDF5 reading and writing of ``ka.dataset/1`` files (``DATA_FORMAT.md`` §1), the conflict
rules for combining them, and the crash-safe journal of a long collection.

The records are :mod:`ka.dataset_records` (frozen dataclasses of numpy arrays) and their
rules :mod:`ka.dataset_validate`: :func:`load_dataset` validates every group and attribute
and raises :class:`~ka.dataset_records.DatasetError` naming the file, the group and the
problem, and :func:`save_dataset` validates before it writes. Writing is atomic
(temporary file in the same folder, then ``os.replace``) and never overwrites an existing
file unless asked; :func:`append_to_dataset` keeps every trial already present. :class:`TrialJournal` records a long collection one small file
per call, so that an interrupted collection loses at most the trial in flight.

Public API::

    load_dataset(path) -> Dataset
    save_dataset(ds, path, *, overwrite=False) -> None
    append_to_dataset(path, *, liquids=(), trials=(), bottle=None, squeeze_profile=None) -> Dataset
    merge_datasets(datasets) -> Dataset
    TrialJournal(out_path, bottle, squeeze_profile, source)
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from typing import Any

import h5py
import numpy as np

from ka.config import Bottle, ConfigError, SqueezeProfile
from ka.dataset_records import (
    EXPLORE_KEYS,
    FORMAT,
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
from ka.dataset_validate import (
    FIX_LIQUID,
    FIX_ROOT,
    FIX_TRIAL,
    dataset_error,
    is_real_number,
    one_line,
    validate_dataset,
)
from ka.files import atomic_write

# Arrays longer than this are written with gzip + shuffle: an exploration record is about
# 11000 samples at 1000 Hz (DATA_FORMAT.md §1); short records gain nothing from chunking.
_COMPRESS_MIN_SAMPLES = 1000
_GZIP_LEVEL = 4


# --------------------------------------------------------------------------------------
# Comparing records
# --------------------------------------------------------------------------------------


def _same_float(a: float, b: float) -> bool:
    """Exact equality, with NaN equal to NaN (unknown viscosity)."""
    return a == b or (math.isnan(a) and math.isnan(b))


def _same_stacking(a: Stacking, b: Stacking) -> bool:
    return np.array_equal(
        np.asarray(a.volume_per_length_ml_cm, dtype=np.float64), np.asarray(b.volume_per_length_ml_cm, dtype=np.float64)
    ) and np.array_equal(np.asarray(a.thickness_mm, dtype=np.float64), np.asarray(b.thickness_mm, dtype=np.float64))


def _profile_key(profile: SqueezeProfile) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Knots as float tuples, so that (0, 2) and [0.0, 2.0] compare equal."""
    return (tuple(float(v) for v in profile.t_s), tuple(float(v) for v in profile.gripper_mm))


def _cell_difference(
    bottle_a: Bottle, profile_a: SqueezeProfile, bottle_b: Bottle, profile_b: SqueezeProfile
) -> str | None:
    """Which of the cell facts differ, as a phrase, or None when both are the same."""
    if dataclasses.astuple(bottle_a) != dataclasses.astuple(bottle_b):
        return f"a different bottle ({bottle_b.to_json()} vs {bottle_a.to_json()})"
    if _profile_key(profile_a) != _profile_key(profile_b):
        return f"a different squeeze_profile ({profile_b.to_json()} vs {profile_a.to_json()})"
    return None


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------


def _attr_value(attrs: h5py.AttributeManager, key: str, file: str, group: str, fix: str) -> Any:
    """The attribute ``key``, a 0-d array unwrapped to its scalar; missing is an error."""
    if key not in attrs:
        raise dataset_error(file, group, f"missing attribute '{key}'", fix)
    value = attrs[key]
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value[()]
    return value


def _attr_text(attrs: h5py.AttributeManager, key: str, file: str, group: str, fix: str) -> str:
    """A text attribute as ``str``; h5py may return str, bytes or numpy string scalars."""
    value = _attr_value(attrs, key, file, group, fix)
    if isinstance(value, (bytes, np.bytes_)):
        try:
            return bytes(value).decode("utf-8")
        except UnicodeDecodeError:
            raise dataset_error(file, group, f"attribute '{key}' is not UTF-8 text", fix) from None
    if isinstance(value, str):
        return str(value)
    raise dataset_error(file, group, f"attribute '{key}' must be text, got {value!r}", fix)


def _attr_number(attrs: h5py.AttributeManager, key: str, file: str, group: str, fix: str) -> float:
    """A numeric attribute as ``float`` (range checks are left to validation)."""
    value = _attr_value(attrs, key, file, group, fix)
    if not is_real_number(value):
        raise dataset_error(file, group, f"attribute '{key}' must be a number, got {value!r}", fix)
    return float(value)


def _child(parent: h5py.Group, key: str, kind: type, file: str, fix: str, required: bool = True) -> Any:
    """Member ``key`` of ``parent`` checked to be an h5py ``kind`` (Group or Dataset)."""
    group = parent.name
    if key not in parent:
        if not required:
            return None
        noun = "group" if kind is h5py.Group else "dataset"
        raise dataset_error(file, group, f"missing {noun} '{key}'", fix)
    obj = parent[key]
    if not isinstance(obj, kind):
        noun = "a group" if kind is h5py.Group else "a dataset"
        raise dataset_error(file, group, f"'{key}' must be {noun}", fix)
    return obj


def _read_array(parent: h5py.Group, key: str, file: str, fix: str) -> np.ndarray:
    """Dataset ``key`` of ``parent`` as float64 (any shape; shape checks are validation's)."""
    ds = _child(parent, key, h5py.Dataset, file, fix)
    if ds.dtype.kind not in "fiu":
        raise dataset_error(file, parent.name, f"'{key}' has dtype {ds.dtype}, expected float64", fix)
    return np.asarray(ds[()], dtype=np.float64)


def _read_liquid(name: str, grp: h5py.Group, file: str) -> Liquid:
    group = grp.name
    split = _attr_text(grp.attrs, "split", file, group, FIX_LIQUID)
    density = _attr_number(grp.attrs, "density_g_ml", file, group, FIX_LIQUID)
    viscosity = _attr_number(grp.attrs, "viscosity_cp", file, group, FIX_LIQUID)
    stacking = None
    sgrp = _child(grp, "stacking", h5py.Group, file, FIX_LIQUID, required=False)
    if sgrp is not None:
        present = [k for k in STACKING_KEYS if k in sgrp]
        if len(present) == 1:
            missing = next(k for k in STACKING_KEYS if k not in present)
            raise dataset_error(
                file, sgrp.name, f"'{present[0]}' is present but '{missing}' is missing (both or neither)", FIX_LIQUID
            )
        if present:
            stacking = Stacking(*(_read_array(sgrp, k, file, FIX_LIQUID) for k in STACKING_KEYS))
    return Liquid(name=name, split=split, density_g_ml=density, viscosity_cp=viscosity, stacking=stacking)


def _read_trial(trial_id: str, grp: h5py.Group, file: str) -> Trial:
    group = grp.name
    liquid = _attr_text(grp.attrs, "liquid", file, group, FIX_TRIAL)
    fill_ml = _attr_number(grp.attrs, "fill_ml", file, group, FIX_TRIAL)
    total_mass_g = _attr_number(grp.attrs, "total_mass_g", file, group, FIX_TRIAL)
    egrp = _child(grp, "explore", h5py.Group, file, FIX_TRIAL)
    sgrp = _child(grp, "squeeze", h5py.Group, file, FIX_TRIAL)
    explore = Exploration(*(_read_array(egrp, k, file, FIX_TRIAL) for k in EXPLORE_KEYS))
    squeeze = Squeeze(*(_read_array(sgrp, k, file, FIX_TRIAL) for k in SQUEEZE_KEYS))
    return Trial(
        id=trial_id, liquid=liquid, fill_ml=fill_ml, total_mass_g=total_mass_g, explore=explore, squeeze=squeeze
    )


def _read_config(attrs: h5py.AttributeManager, key: str, parse: Callable[..., Any], file: str) -> Any:
    text = _attr_text(attrs, key, file, "/", FIX_ROOT)
    try:
        return parse(text, where=f"attribute '{key}'")
    except ConfigError as exc:
        raise dataset_error(file, "/", str(exc), FIX_ROOT) from None


def _member_names(grp: h5py.Group, file: str) -> list[str]:
    """Names of ``grp``'s members, sorted; h5py gives bytes for names that are not UTF-8."""
    names = list(grp)
    for name in names:
        if not isinstance(name, str):
            raise dataset_error(file, grp.name, f"member name {name!r} is not UTF-8 text", "rename it")
    return sorted(names)


def _read_dataset(f: h5py.File, file: str, trial_ids: Sequence[str] | None = None) -> Dataset:
    """Read the records of an open file into a Dataset (not yet validated): every liquid,
    and every trial or only those of ``trial_ids``."""
    fmt = _attr_text(f.attrs, "format", file, "/", FIX_ROOT)
    if fmt != FORMAT:
        raise dataset_error(file, "/", f"'format' is {fmt!r}, expected {FORMAT!r}", "convert the file to ka.dataset/1")
    profile = _read_config(f.attrs, "squeeze_profile", SqueezeProfile.from_json, file)
    bottle = _read_config(f.attrs, "bottle", Bottle.from_json, file)
    source = _attr_text(f.attrs, "source", file, "/", FIX_ROOT)
    lgrp = _child(f, "liquids", h5py.Group, file, FIX_ROOT)
    tgrp = _child(f, "trials", h5py.Group, file, FIX_ROOT)
    liquids = {
        name: _read_liquid(name, _child(lgrp, name, h5py.Group, file, FIX_LIQUID), file)
        for name in _member_names(lgrp, file)
    }
    names = _member_names(tgrp, file)
    if trial_ids is not None:
        missing = sorted(set(trial_ids) - set(names))
        if missing:
            first = f" ({names[0]} … {names[-1]})" if names else ""
            raise dataset_error(
                file,
                "/trials",
                f"no trial {missing[0]!r}; the file has {len(names)} trials{first}",
                "check the trial id",
            )
        names = sorted(set(trial_ids))
    trials = {tid: _read_trial(tid, _child(tgrp, tid, h5py.Group, file, FIX_TRIAL), file) for tid in names}
    return Dataset(bottle=bottle, squeeze_profile=profile, source=source, liquids=liquids, trials=trials)


def load_dataset(path: str | os.PathLike[str], trial_ids: Sequence[str] | None = None) -> Dataset:
    """Read and validate a ``ka.dataset/1`` HDF5 file.

    Args:
      path: the ``.h5`` file.
      trial_ids: read only these trials (and every liquid), e.g. the one exploration a
        plan starts from; None reads them all.

    Returns:
      The Dataset; liquids sorted by name, trials sorted by id, every array float64 1-D.

    Raises:
      DatasetError: one line naming the file, the HDF5 group and the problem.
    """
    file = os.fspath(path)
    if not os.path.exists(file):
        raise dataset_error(file, None, "file not found", "check the path")
    if not os.path.isfile(file):
        raise dataset_error(file, None, "not a file", "pass the path of a .h5 dataset file")
    try:
        f = h5py.File(file, "r")
    except OSError as exc:
        raise dataset_error(
            file, None, f"not a readable HDF5 file ({exc})", "check that it is a complete ka.dataset/1 file"
        ) from None
    try:
        with f:
            ds = _read_dataset(f, file, trial_ids)
    except DatasetError:
        raise
    except (OSError, KeyError, RuntimeError, ValueError, TypeError) as exc:
        # h5py raises these for damaged files (truncated data, broken links, bad headers).
        raise dataset_error(file, None, f"the file is damaged ({exc})", "re-copy it or re-record the data") from None
    validate_dataset(ds, file)
    return ds


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------


def _write_array(grp: h5py.Group, key: str, values: np.ndarray) -> None:
    arr = np.asarray(values, dtype=np.float64)
    if arr.size > _COMPRESS_MIN_SAMPLES:
        grp.create_dataset(key, data=arr, compression="gzip", compression_opts=_GZIP_LEVEL, shuffle=True)
    else:
        grp.create_dataset(key, data=arr)


def _write_dataset(f: h5py.File, ds: Dataset) -> None:
    """Write the records of a validated ``ds`` into an open, empty file (§1 layout)."""
    f.attrs["format"] = FORMAT
    f.attrs["squeeze_profile"] = ds.squeeze_profile.to_json()
    f.attrs["bottle"] = ds.bottle.to_json()
    f.attrs["source"] = str(ds.source)
    lgrp = f.create_group("liquids")
    for name in sorted(ds.liquids):
        liquid = ds.liquids[name]
        grp = lgrp.create_group(name)
        grp.attrs["split"] = str(liquid.split)
        grp.attrs["density_g_ml"] = float(liquid.density_g_ml)
        grp.attrs["viscosity_cp"] = float(liquid.viscosity_cp)
        if liquid.stacking is not None:
            sgrp = grp.create_group("stacking")
            for key in STACKING_KEYS:
                _write_array(sgrp, key, getattr(liquid.stacking, key))
    tgrp = f.create_group("trials")
    for tid in sorted(ds.trials):
        trial = ds.trials[tid]
        grp = tgrp.create_group(tid)
        grp.attrs["liquid"] = str(trial.liquid)
        grp.attrs["fill_ml"] = float(trial.fill_ml)
        grp.attrs["total_mass_g"] = float(trial.total_mass_g)
        egrp = grp.create_group("explore")
        for key in EXPLORE_KEYS:
            _write_array(egrp, key, getattr(trial.explore, key))
        sgrp = grp.create_group("squeeze")
        for key in SQUEEZE_KEYS:
            _write_array(sgrp, key, getattr(trial.squeeze, key))


def _write_h5(ds: Dataset, tmp: str) -> None:
    with h5py.File(tmp, "w") as f:
        _write_dataset(f, ds)


def save_dataset(ds: Dataset, path: str | os.PathLike[str], *, overwrite: bool = False) -> None:
    """Validate ``ds`` and write it to ``path`` as ``ka.dataset/1``, atomically.

    Arrays are written float64; those longer than 1000 samples with gzip (level 4) and
    shuffle. Nothing is written when validation fails, and an existing file is replaced
    only when ``overwrite`` is True (and only once the new file is complete).

    Raises:
      DatasetError: the target exists and ``overwrite`` is False, ``ds`` breaks a rule of
        the contract, or the file cannot be written.
    """
    file = os.fspath(path)
    if os.path.exists(file) and not overwrite:
        raise dataset_error(file, None, "already exists", "pass overwrite=True or choose another --out")
    validate_dataset(ds, file)
    try:
        atomic_write(file, lambda tmp: _write_h5(ds, tmp))
    except OSError as exc:
        raise dataset_error(
            file, None, f"cannot write ({exc})", "check that the folder exists and is writable, or choose another --out"
        ) from exc


# --------------------------------------------------------------------------------------
# Combining datasets: one set of conflict rules for append, merge and the journal
# --------------------------------------------------------------------------------------


def _merge_liquid(old: Liquid, new: Liquid, where: str) -> Liquid:
    """The one record for a liquid given twice, or DatasetError when they conflict.

    Identical records give ``old``; records that differ only in that one of them has
    stacking give the one with stacking; any other difference is a conflict.
    """
    group = f"/liquids/{old.name}"
    fix = "use another name for a different liquid, or correct the record"
    for key in ("split", "density_g_ml", "viscosity_cp"):
        a, b = getattr(old, key), getattr(new, key)
        same = a == b if key == "split" else _same_float(float(a), float(b))
        if not same:
            raise dataset_error(where, group, f"already present with {key} {a!r}, the new record has {b!r}", fix)
    if new.stacking is None:
        return old
    if old.stacking is None:
        return new
    if not _same_stacking(old.stacking, new.stacking):
        raise dataset_error(where, f"{group}/stacking", "already present with different stacking measurements", fix)
    return old


def _as_records(items: Iterable[Any] | Mapping[str, Any]) -> list[Any]:
    """A list of records from a sequence of them or a dict keyed by name/id."""
    return list(items.values()) if isinstance(items, Mapping) else list(items)


def _combine(
    liquids: Mapping[str, Liquid],
    trial_ids: Collection[str],
    new_liquids: Iterable[Liquid],
    new_trials: Iterable[Trial],
    where: str,
) -> dict[str, Liquid]:
    """Apply the conflict rules to adding ``new_liquids`` and ``new_trials``.

    Args:
      liquids: the liquids already present, by name.
      trial_ids: the trial ids already present.
      new_liquids: liquids to add; an identical one is skipped, one that adds stacking
        replaces the stored one, any other difference raises.
      new_trials: trials to add; an id already present (or repeated) raises, as does a
        liquid that is neither present nor among ``new_liquids``.
      where: the file or the operation, for messages.

    Returns:
      The combined liquids by name (sorted); the trials are the caller's to add.
    """
    merged = dict(liquids)
    for liquid in new_liquids:
        if not isinstance(liquid, Liquid):
            raise TypeError(f"expected Liquid records, got {type(liquid).__name__}")
        old = merged.get(liquid.name)
        merged[liquid.name] = liquid if old is None else _merge_liquid(old, liquid, where)
    seen = set(trial_ids)
    for trial in new_trials:
        if not isinstance(trial, Trial):
            raise TypeError(f"expected Trial records, got {type(trial).__name__}")
        group = f"/trials/{trial.id}"
        if trial.id in seen:
            raise dataset_error(
                where,
                group,
                "trial id already present; recorded data is never overwritten",
                "give the new trial another id",
            )
        if trial.liquid not in merged:
            raise dataset_error(
                where, group, f"unknown liquid {trial.liquid!r}", "pass the Liquid record along with the trial"
            )
        seen.add(trial.id)
    return dict(sorted(merged.items()))


def _with_trials(trials: Mapping[str, Trial], new_trials: Iterable[Trial]) -> dict[str, Trial]:
    """``trials`` plus ``new_trials`` (ids already checked by _combine), sorted by id."""
    out = dict(trials)
    out.update((t.id, t) for t in new_trials)
    return dict(sorted(out.items()))


def append_to_dataset(
    path: str | os.PathLike[str],
    *,
    liquids: Iterable[Liquid] | Mapping[str, Liquid] = (),
    trials: Iterable[Trial] | Mapping[str, Trial] = (),
    bottle: Bottle | None = None,
    squeeze_profile: SqueezeProfile | None = None,
) -> Dataset:
    """Add liquids and trials to the dataset file at ``path``, keeping every trial there.

    The new full file is written to a temporary file and renamed over ``path``; on any
    refusal the file is left unchanged.

    Args:
      path: an existing ``ka.dataset/1`` file.
      liquids: Liquid records to add (identical ones are skipped; see conflict rules).
      trials: Trial records to add; their ids must be new.
      bottle, squeeze_profile: when given, the cell the new trials were recorded with;
        refused if the file's differs.

    Returns:
      The dataset now in the file.
    """
    file = os.fspath(path)
    base = load_dataset(file)
    if bottle is not None or squeeze_profile is not None:
        diff = _cell_difference(
            base.bottle,
            base.squeeze_profile,
            bottle if bottle is not None else base.bottle,
            squeeze_profile if squeeze_profile is not None else base.squeeze_profile,
        )
        if diff is not None:
            raise dataset_error(file, "/", f"the new trials were recorded with {diff}", "write them to a separate file")
    new_liquids, new_trials = _as_records(liquids), _as_records(trials)
    merged_liquids = _combine(base.liquids, base.trials, new_liquids, new_trials, file)
    ds = dataclasses.replace(base, liquids=merged_liquids, trials=_with_trials(base.trials, new_trials))
    save_dataset(ds, file, overwrite=True)
    return ds


def merge_datasets(datasets: Iterable[Dataset]) -> Dataset:
    """Combine datasets recorded on the same cell into one.

    Liquids and trials follow the same conflict rules as :func:`append_to_dataset`.
    The source is the common source, or the distinct sources joined by ``"; "``.

    Raises:
      DatasetError: no datasets, a different bottle or squeeze profile (named), a
        conflicting liquid or a repeated trial id.
    """
    items = list(datasets)
    if not items:
        raise DatasetError("merge: no datasets given; pass at least one")
    first = items[0]
    liquids: dict[str, Liquid] = {}
    trials: dict[str, Trial] = {}
    for i, ds in enumerate(items):
        where = f"merge (dataset {i + 1} of {len(items)})"
        if not isinstance(ds, Dataset):
            raise TypeError(f"{where}: expected a Dataset, got {type(ds).__name__}")
        diff = _cell_difference(first.bottle, first.squeeze_profile, ds.bottle, ds.squeeze_profile)
        if diff is not None:
            raise dataset_error(
                where,
                "/",
                f"recorded with {diff} than dataset 1",
                "merge only datasets from the same bottle and squeeze profile",
            )
        liquids = _combine(liquids, trials, ds.liquids.values(), ds.trials.values(), where)
        trials = _with_trials(trials, ds.trials.values())
    sources = list(dict.fromkeys(ds.source for ds in items))
    return Dataset(
        bottle=first.bottle,
        squeeze_profile=first.squeeze_profile,
        source="; ".join(sources),
        liquids=liquids,
        trials=trials,
    )


# --------------------------------------------------------------------------------------
# Crash-safe journal for long collections
# --------------------------------------------------------------------------------------

_JOURNAL_META = "journal.json"
_JOURNAL_FORMAT = "ka.journal/1"
_PART_NAME = re.compile(r"part-(\d{6})\.h5")


class TrialJournal:
    """A folder ``<out_path>.partial/`` that records a collection one part file per call.

    Each :meth:`record` writes one small, complete ``ka.dataset/1`` file
    ``part-000001.h5``, ``part-000002.h5``, ... atomically, so an interrupted collection
    loses at most the trial in flight. Re-creating the journal for the same ``out_path``
    after a restart reopens it; :meth:`finish` merges every part into ``out_path`` and
    removes the folder. ``journal.json`` holds the cell (bottle, squeeze profile) and the
    source; the source of the first session is kept on reopen.

    Args:
      out_path: the final dataset file.
      bottle, squeeze_profile: the cell; a reopened journal must match them.
      source: free text for the root attribute ``source``.

    Raises:
      DatasetError: the journal was recorded on another cell, or a part cannot be read.
    """

    def __init__(
        self, out_path: str | os.PathLike[str], bottle: Bottle, squeeze_profile: SqueezeProfile, source: str
    ) -> None:
        self.out_path = os.fspath(out_path)
        self.path = self.out_path + ".partial"
        self._finished = False
        if os.path.exists(self.path) and not os.path.isdir(self.path):
            raise dataset_error(
                self.path, None, "exists and is not a journal folder", "move it away or choose another --out"
            )
        os.makedirs(self.path, exist_ok=True)
        meta_path = os.path.join(self.path, _JOURNAL_META)
        if os.path.exists(meta_path):
            self.bottle, self.squeeze_profile, self.source = self._read_meta(meta_path)
            diff = _cell_difference(self.bottle, self.squeeze_profile, bottle, squeeze_profile)
            if diff is not None:
                raise dataset_error(
                    self.path,
                    None,
                    f"the journal was recorded with another cell; this collection has {diff}",
                    "resume with the journal's cell, or choose another --out",
                )
        else:
            if self._part_paths():
                raise dataset_error(
                    self.path,
                    None,
                    f"has part files but no {_JOURNAL_META}",
                    "move the folder away or restore the file",
                )
            self.bottle, self.squeeze_profile, self.source = bottle, squeeze_profile, source
            self._write_meta(meta_path)
        self._liquids: dict[str, Liquid] = {}
        self._trial_ids: set[str] = set()
        for _, part in self._load_parts():
            self._liquids = _combine(
                self._liquids, self._trial_ids, part.liquids.values(), part.trials.values(), self.path
            )
            self._trial_ids.update(part.trials)

    # -- metadata ----------------------------------------------------------------------

    def _write_meta(self, meta_path: str) -> None:
        meta = {
            "format": _JOURNAL_FORMAT,
            "out": os.path.basename(self.out_path),
            "bottle": json.loads(self.bottle.to_json()),
            "squeeze_profile": json.loads(self.squeeze_profile.to_json()),
            "source": self.source,
        }
        text = json.dumps(meta, indent=1, sort_keys=True) + "\n"

        def write(tmp: str) -> None:
            with open(tmp, "w", encoding="utf-8") as fh:
                fh.write(text)

        atomic_write(meta_path, write)

    def _read_meta(self, meta_path: str) -> tuple[Bottle, SqueezeProfile, str]:
        fix = "move the journal folder away to start a new collection"
        try:
            with open(meta_path, encoding="utf-8") as fh:
                meta = json.load(fh)
            if not isinstance(meta, dict) or meta.get("format") != _JOURNAL_FORMAT:
                raise ValueError(f"'format' is not {_JOURNAL_FORMAT!r}")
            return (
                Bottle.from_dict(meta.get("bottle"), where="bottle"),
                SqueezeProfile.from_dict(meta.get("squeeze_profile"), where="squeeze_profile"),
                str(meta.get("source", "")),
            )
        except (OSError, ValueError) as exc:  # ConfigError and JSONDecodeError included
            raise dataset_error(meta_path, None, f"unreadable journal metadata ({exc})", fix) from None

    # -- parts -------------------------------------------------------------------------

    def _part_paths(self) -> list[str]:
        """Part files in recording order; temporary and unknown files are ignored."""
        names = sorted(n for n in os.listdir(self.path) if _PART_NAME.fullmatch(n))
        return [os.path.join(self.path, n) for n in names]

    def _load_parts(self) -> list[tuple[str, Dataset]]:
        """Every part, loaded and checked against the journal's cell."""
        parts = []
        for part_path in self._part_paths():
            try:
                part = load_dataset(part_path)
            except DatasetError as exc:
                detail = str(exc).removeprefix(f"{part_path}: ")
                raise DatasetError(
                    one_line(
                        f"{part_path}: journal part cannot be loaded ({detail}); move this part "
                        f"out of {self.path} and resume: its trials will be recorded again"
                    )
                ) from None
            diff = _cell_difference(self.bottle, self.squeeze_profile, part.bottle, part.squeeze_profile)
            if diff is not None:
                raise dataset_error(
                    part_path, "/", f"journal part recorded with {diff}", f"move this part out of {self.path}"
                )
            parts.append((part_path, part))
        return parts

    def _next_part_path(self) -> str:
        """The part after the highest one present (``part-000001.h5`` in a new journal)."""
        paths = self._part_paths()
        match = _PART_NAME.fullmatch(os.path.basename(paths[-1])) if paths else None  # paths are all parts
        last = int(match.group(1)) if match else 0
        return os.path.join(self.path, f"part-{last + 1:06d}.h5")

    def _check_open(self) -> None:
        if self._finished:
            raise dataset_error(self.path, None, "the journal is finished", "open a new TrialJournal to record more")

    # -- public ------------------------------------------------------------------------

    def done_ids(self) -> set[str]:
        """Ids of the trials already recorded in the journal."""
        return set(self._trial_ids)

    def done_liquids(self) -> set[str]:
        """Names of the liquids already recorded with stacking measurements."""
        return {name for name, liquid in self._liquids.items() if liquid.stacking is not None}

    def record(
        self,
        *,
        liquids: Iterable[Liquid] | Mapping[str, Liquid] = (),
        trials: Iterable[Trial] | Mapping[str, Trial] = (),
    ) -> str | None:
        """Write one part holding ``liquids``, ``trials`` and the liquids they refer to.

        Checked against everything already recorded (same conflict rules as
        :func:`append_to_dataset`) and against the contract before anything is written.

        Returns:
          The part file written, or None when there was nothing to record.
        """
        self._check_open()
        new_liquids, new_trials = _as_records(liquids), _as_records(trials)
        if not new_liquids and not new_trials:
            return None
        part_path = self._next_part_path()
        merged = _combine(self._liquids, self._trial_ids, new_liquids, new_trials, part_path)
        # A part must be a complete dataset: it carries every liquid its trials refer to.
        names = {l.name for l in new_liquids} | {t.liquid for t in new_trials}
        part = Dataset(
            bottle=self.bottle,
            squeeze_profile=self.squeeze_profile,
            source=self.source,
            liquids={n: merged[n] for n in sorted(names)},
            trials=_with_trials({}, new_trials),
        )
        save_dataset(part, part_path)
        self._liquids = merged
        self._trial_ids.update(t.id for t in new_trials)
        return part_path

    def finish(self, overwrite: bool = False, *, append: bool = False) -> Dataset:
        """Merge every part into ``out_path`` atomically, then remove the journal folder.

        Args:
          overwrite: replace an existing ``out_path``.
          append: add the recorded liquids and trials to an existing ``out_path`` (via
            :func:`append_to_dataset`); creates it when missing.

        Returns:
          The dataset now in ``out_path``.

        Raises:
          DatasetError: nothing recorded, ``out_path`` exists and neither flag is given,
            both flags are given, or a part or the append is refused. The journal is kept
            whenever finishing fails.
        """
        self._check_open()
        if overwrite and append:
            raise dataset_error(self.out_path, None, "overwrite=True and append=True both given", "choose one")
        parts = self._load_parts()
        if not parts:
            raise dataset_error(self.path, None, "the journal has no recorded parts", "record trials before finishing")
        ds = merge_datasets([part for _, part in parts])
        if os.path.exists(self.out_path) and append:
            ds = append_to_dataset(
                self.out_path,
                liquids=ds.liquids,
                trials=ds.trials,
                bottle=ds.bottle,
                squeeze_profile=ds.squeeze_profile,
            )
        elif os.path.exists(self.out_path) and not overwrite:
            raise dataset_error(
                self.out_path,
                None,
                "already exists; the journal is kept",
                "pass append=True to add the new trials to it, overwrite=True to replace it, or choose another --out",
            )
        else:
            save_dataset(ds, self.out_path, overwrite=overwrite)
        shutil.rmtree(self.path)
        self._finished = True
        return ds
