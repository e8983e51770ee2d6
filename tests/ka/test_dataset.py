"""Tests of ``ka.dataset``: the ``ka.dataset/1`` contract (DATA_FORMAT.md §1), atomic
writes, append/merge conflict rules and the crash-safe collection journal."""

from __future__ import annotations

import dataclasses
import json
import os

import h5py
import numpy as np
import pytest

import ka.dataset as kd
from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE, SqueezeProfile
from ka.dataset import TrialJournal, append_to_dataset, load_dataset, merge_datasets, save_dataset
from ka.dataset_records import FORMAT, Dataset, DatasetError
from tests.ka.conftest import make_dataset, make_liquid, make_trial

# --------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------


def assert_same_dataset(a: Dataset, b: Dataset) -> None:
    """Field-by-field equality; arrays exactly equal (float64 round trips are exact)."""
    assert a.bottle == b.bottle
    assert a.squeeze_profile == b.squeeze_profile
    assert a.source == b.source
    assert list(a.liquids) == list(b.liquids)
    for name, la in a.liquids.items():
        lb = b.liquids[name]
        assert (la.name, la.split, la.density_g_ml) == (lb.name, lb.split, lb.density_g_ml)
        np.testing.assert_array_equal(la.viscosity_cp, lb.viscosity_cp)  # NaN == NaN here
        assert (la.stacking is None) == (lb.stacking is None)
        if la.stacking is not None:
            for f in dataclasses.fields(la.stacking):
                np.testing.assert_array_equal(getattr(la.stacking, f.name), getattr(lb.stacking, f.name))
    assert list(a.trials) == list(b.trials)
    for tid, ta in a.trials.items():
        tb = b.trials[tid]
        assert (ta.id, ta.liquid, ta.fill_ml, ta.total_mass_g) == (tb.id, tb.liquid, tb.fill_ml, tb.total_mass_g)
        for rec in ("explore", "squeeze"):
            ra, rb = getattr(ta, rec), getattr(tb, rec)
            for f in dataclasses.fields(ra):
                np.testing.assert_array_equal(getattr(ra, f.name), getattr(rb, f.name))


def snapshot(path) -> tuple[bytes, int]:
    """File bytes and modification time, ns: both unchanged means untouched."""
    return path.read_bytes(), os.stat(path).st_mtime_ns


def saved(tmp_path, ds: Dataset | None = None, name: str = "data.h5"):
    path = tmp_path / name
    save_dataset(ds if ds is not None else make_dataset(), path)
    return path


def replace_array(f: h5py.File, key: str, data) -> None:
    del f[key]
    f[key] = np.asarray(data)


# --------------------------------------------------------------------------------------
# Round trip and layout
# --------------------------------------------------------------------------------------


def test_round_trip_preserves_every_field(tmp_path, tiny_dataset):
    path = saved(tmp_path, tiny_dataset)
    loaded = load_dataset(path)
    assert_same_dataset(tiny_dataset, loaded)
    assert np.isnan(loaded.liquids["soy_sauce"].viscosity_cp)
    assert loaded.liquids["soy_sauce"].stacking is None
    assert isinstance(loaded.source, str) and isinstance(loaded.trials["t00000"].liquid, str)


def test_trials_come_back_sorted_by_id(tmp_path):
    ds = make_dataset(trial_ids=("t00010", "t00002", "t00007"))
    loaded = load_dataset(saved(tmp_path, ds))
    assert list(loaded.trials) == ["t00002", "t00007", "t00010"]


def test_load_reads_only_the_trials_asked_for(tmp_path):
    ds = make_dataset(trial_ids=("t00010", "t00002", "t00007"))
    path = saved(tmp_path, ds)
    one = load_dataset(path, ["t00007"])
    assert list(one.trials) == ["t00007"]
    assert set(one.liquids) == set(ds.liquids)  # every liquid: a trial needs its record
    np.testing.assert_array_equal(one.trials["t00007"].explore.torque_nm, ds.trials["t00007"].explore.torque_nm)
    with pytest.raises(DatasetError, match=r"/trials: no trial 't00003'; the file has 3 trials \(t00002 … t00010\)"):
        load_dataset(path, ["t00003"])


def test_file_layout_follows_contract(tmp_path, tiny_dataset):
    path = saved(tmp_path, tiny_dataset)
    with h5py.File(path, "r") as f:
        assert set(f.attrs) == {"format", "squeeze_profile", "bottle", "source"}
        assert f.attrs["format"] == FORMAT == "ka.dataset/1"
        assert all(isinstance(f.attrs[k], str) for k in f.attrs)
        assert json.loads(f.attrs["squeeze_profile"]) == {
            "t_s": list(DEFAULT_SQUEEZE.t_s),
            "gripper_mm": list(DEFAULT_SQUEEZE.gripper_mm),
        }
        assert json.loads(f.attrs["bottle"]) == dataclasses.asdict(DEFAULT_BOTTLE)
        assert f.attrs["source"] == "test fixture"
        assert set(f) == {"liquids", "trials"}
        assert set(f["liquids"]) == {"ketchup", "soy_sauce"}
        ketchup = f["liquids/ketchup"]
        assert set(ketchup.attrs) == {"split", "density_g_ml", "viscosity_cp"}
        assert ketchup.attrs["split"] == "train"
        assert ketchup.attrs["density_g_ml"] == 1.1
        assert set(ketchup["stacking"]) == {"volume_per_length_ml_cm", "thickness_mm"}
        assert "stacking" not in f["liquids/soy_sauce"]
        assert np.isnan(f["liquids/soy_sauce"].attrs["viscosity_cp"])
        trial = f["trials/t00001"]
        assert dict(trial.attrs) == {"liquid": "soy_sauce", "fill_ml": 301.0, "total_mass_g": 371.0}
        assert set(trial) == {"explore", "squeeze"}
        assert set(trial["explore"]) == {"t_s", "angle_rad", "torque_nm"}
        assert set(trial["squeeze"]) == {"t_s", "gripper_mm", "wrist_force_n", "scale_t_s", "scale_mass_g"}
        datasets = []
        f.visititems(lambda name, obj: datasets.append(obj) if isinstance(obj, h5py.Dataset) else None)
        assert len(datasets) == 2 + 3 * 8
        assert all(d.dtype == np.float64 and d.ndim == 1 for d in datasets)
        assert f["trials/t00001/explore/t_s"].shape == (50,)


def test_long_arrays_are_compressed_short_ones_not(tmp_path):
    ds = make_dataset()
    long_trial = make_trial("t00009", n_explore=11000)  # the reference protocol, 1000 Hz
    ds = dataclasses.replace(ds, trials={**ds.trials, "t00009": long_trial})
    path = saved(tmp_path, ds)
    with h5py.File(path, "r") as f:
        big = f["trials/t00009/explore/torque_nm"]
        assert (big.compression, big.compression_opts, big.shuffle) == ("gzip", 4, True)
        assert f["trials/t00000/explore/torque_nm"].compression is None
    np.testing.assert_array_equal(load_dataset(path).trials["t00009"].explore.torque_nm, long_trial.explore.torque_nm)


def test_load_normalises_bytes_and_numpy_scalar_attributes(tmp_path):
    path = saved(tmp_path)
    with h5py.File(path, "r+") as f:
        # Fixed-length byte strings and float32/int scalars, as other writers may produce.
        f.attrs["source"] = np.bytes_(b"third-party sim")
        f["liquids/ketchup"].attrs["split"] = np.bytes_(b"train")
        f["liquids/ketchup"].attrs["density_g_ml"] = np.float32(1.25)
        f["trials/t00000"].attrs["liquid"] = np.bytes_(b"ketchup")
        f["trials/t00000"].attrs["fill_ml"] = np.int64(250)
    ds = load_dataset(path)
    assert ds.source == "third-party sim" and type(ds.source) is str
    assert type(ds.liquids["ketchup"].split) is str
    assert type(ds.trials["t00000"].liquid) is str
    assert ds.liquids["ketchup"].density_g_ml == 1.25
    assert type(ds.trials["t00000"].fill_ml) is float and ds.trials["t00000"].fill_ml == 250.0


# --------------------------------------------------------------------------------------
# Every validation error of load
# --------------------------------------------------------------------------------------


def _del(key):
    def mutate(f):
        del f[key]

    return mutate


def _del_attr(group, key):
    def mutate(f):
        del f[group].attrs[key]

    return mutate


def _set_attr(group, key, value):
    def mutate(f):
        f[group].attrs[key] = value

    return mutate


def _set_array(key, fn):
    """Replace dataset ``key`` by ``fn(old values)``."""

    def mutate(f):
        replace_array(f, key, fn(f[key][()]))

    return mutate


def _set_index(key, index, value):
    def fn(a):
        a = a.copy()
        a[index] = value
        return a

    return _set_array(key, fn)


def _truncate_explore(f):
    for k in ("t_s", "angle_rad", "torque_nm"):
        replace_array(f, f"trials/t00000/explore/{k}", f[f"trials/t00000/explore/{k}"][:1])


def _rename_liquid(f):
    f.move("liquids/ketchup", "liquids/Tomato Ketchup")
    for tid in f["trials"]:
        if f["trials"][tid].attrs["liquid"] == "ketchup":
            f["trials"][tid].attrs["liquid"] = "Tomato Ketchup"


E = "/trials/t00000/explore"
S = "/trials/t00000/squeeze"
K = "/liquids/ketchup"
CORRUPTIONS = [
    # (id, mutation, group named in the message, key phrase)
    ("format missing", _del_attr("/", "format"), "/", "missing attribute 'format'"),
    ("format wrong", _set_attr("/", "format", "ka.dataset/2"), "/", "'ka.dataset/2'"),
    ("format not text", _set_attr("/", "format", 1), "/", "'format' must be text"),
    ("profile missing", _del_attr("/", "squeeze_profile"), "/", "missing attribute 'squeeze_profile'"),
    (
        "profile not json",
        _set_attr("/", "squeeze_profile", "{t_s: 1"),
        "/",
        "attribute 'squeeze_profile': not valid JSON",
    ),
    (
        "profile invalid",
        _set_attr("/", "squeeze_profile", '{"t_s": [0, 5, 2], "gripper_mm": [64, 50, 40]}'),
        "/",
        "increase strictly",
    ),
    ("bottle missing", _del_attr("/", "bottle"), "/", "missing attribute 'bottle'"),
    (
        "bottle invalid",
        _set_attr("/", "bottle", json.dumps({**dataclasses.asdict(DEFAULT_BOTTLE), "capacity_ml": -1.0})),
        "/",
        "'capacity_ml' must be a finite positive number",
    ),
    ("source missing", _del_attr("/", "source"), "/", "missing attribute 'source'"),
    ("no liquids", _del("liquids"), "/", "missing group 'liquids'"),
    ("no trials", _del("trials"), "/", "missing group 'trials'"),
    (
        "liquid not a group",
        lambda f: f["liquids"].create_dataset("mayo", data=[1.0]),
        "/liquids",
        "'mayo' must be a group",
    ),
    ("split missing", _del_attr(K, "split"), K, "missing attribute 'split'"),
    ("density missing", _del_attr(K, "density_g_ml"), K, "missing attribute 'density_g_ml'"),
    ("viscosity missing", _del_attr(K, "viscosity_cp"), K, "missing attribute 'viscosity_cp'"),
    ("split unknown", _set_attr(K, "split", "validation"), K, "'split' must be 'train' or 'test', got 'validation'"),
    ("density zero", _set_attr(K, "density_g_ml", 0.0), K, "'density_g_ml' must be a finite positive number, got 0.0"),
    (
        "density nan",
        _set_attr(K, "density_g_ml", np.nan),
        K,
        "'density_g_ml' must be a finite positive number, got nan",
    ),
    ("density text", _set_attr(K, "density_g_ml", "1.1"), K, "'density_g_ml' must be a number"),
    (
        "viscosity negative",
        _set_attr(K, "viscosity_cp", -3.0),
        K,
        "'viscosity_cp' must be a finite positive number or NaN, got -3.0",
    ),
    (
        "viscosity inf",
        _set_attr(K, "viscosity_cp", np.inf),
        K,
        "'viscosity_cp' must be a finite positive number or NaN, got inf",
    ),
    (
        "liquid name",
        _rename_liquid,
        "/liquids/Tomato Ketchup",
        "not lowercase with '_' for spaces; rename it, e.g. to 'tomato_ketchup'",
    ),
    (
        "stacking half",
        _del(f"{K}/stacking/thickness_mm"),
        f"{K}/stacking",
        "'volume_per_length_ml_cm' is present but 'thickness_mm' is missing",
    ),
    (
        "stacking lengths",
        _set_array(f"{K}/stacking/thickness_mm", lambda a: a[:-1]),
        f"{K}/stacking",
        "mismatched lengths",
    ),
    (
        "stacking nan",
        _set_index(f"{K}/stacking/thickness_mm", 2, np.nan),
        f"{K}/stacking",
        "'thickness_mm' has a non-finite value (nan) at index 2",
    ),
    (
        "stacking nonpositive",
        _set_index(f"{K}/stacking/volume_per_length_ml_cm", 0, 0.0),
        f"{K}/stacking",
        "'volume_per_length_ml_cm' must be positive",
    ),
    ("trial liquid missing", _del_attr("/trials/t00000", "liquid"), "/trials/t00000", "missing attribute 'liquid'"),
    ("trial fill missing", _del_attr("/trials/t00000", "fill_ml"), "/trials/t00000", "missing attribute 'fill_ml'"),
    (
        "trial mass missing",
        _del_attr("/trials/t00000", "total_mass_g"),
        "/trials/t00000",
        "missing attribute 'total_mass_g'",
    ),
    (
        "trial mass nan",
        _set_attr("/trials/t00000", "total_mass_g", np.nan),
        "/trials/t00000",
        "'total_mass_g' must be a finite positive number",
    ),
    ("unknown liquid", _set_attr("/trials/t00000", "liquid", "mayo"), "/trials/t00000", "unknown liquid 'mayo'"),
    ("no explore", _del("trials/t00000/explore"), "/trials/t00000", "missing group 'explore'"),
    ("no squeeze", _del("trials/t00000/squeeze"), "/trials/t00000", "missing group 'squeeze'"),
    ("explore dataset missing", _del("trials/t00000/explore/torque_nm"), E, "missing dataset 'torque_nm'"),
    ("squeeze dataset missing", _del("trials/t00000/squeeze/scale_mass_g"), S, "missing dataset 'scale_mass_g'"),
    (
        "explore nan",
        _set_index("trials/t00000/explore/torque_nm", 5, np.nan),
        E,
        "'torque_nm' has a non-finite value (nan) at index 5; re-record the trial or drop it",
    ),
    (
        "squeeze inf",
        _set_index("trials/t00000/squeeze/scale_mass_g", 3, np.inf),
        S,
        "'scale_mass_g' has a non-finite value (inf) at index 3",
    ),
    (
        "gripper nan",
        _set_index("trials/t00000/squeeze/gripper_mm", 0, np.nan),
        S,
        "'gripper_mm' has a non-finite value",
    ),
    (
        "explore t repeats",
        _set_index("trials/t00000/explore/t_s", 17, 0.0),
        E,
        "'t_s' is not strictly increasing at index 17; re-record the trial or drop it",
    ),
    (
        "squeeze t repeats",
        _set_array("trials/t00000/squeeze/t_s", lambda a: np.concatenate([a[:10], a[9:-1]])),
        S,
        "'t_s' is not strictly increasing at index 10",
    ),
    (
        "scale t decreases",
        _set_array("trials/t00000/squeeze/scale_t_s", lambda a: a[::-1]),
        S,
        "'scale_t_s' is not strictly increasing at index 1",
    ),
    (
        "explore lengths",
        _set_array("trials/t00000/explore/angle_rad", lambda a: a[:-1]),
        E,
        "mismatched lengths: 't_s' has 50 samples but 'angle_rad' has 49",
    ),
    (
        "squeeze lengths",
        _set_array("trials/t00000/squeeze/wrist_force_n", lambda a: a[:-2]),
        S,
        "mismatched lengths: 't_s' has 40 samples but 'wrist_force_n' has 38",
    ),
    (
        "scale lengths",
        _set_array("trials/t00000/squeeze/scale_mass_g", lambda a: a[:-1]),
        S,
        "mismatched lengths: 'scale_t_s' has 12 samples but 'scale_mass_g' has 11",
    ),
    (
        "not 1-D",
        _set_array("trials/t00000/explore/torque_nm", lambda a: a.reshape(10, 5)),
        E,
        "'torque_nm' must be 1-D, got shape (10, 5)",
    ),
    (
        "scalar dataset",
        _set_array("trials/t00000/squeeze/scale_t_s", lambda a: a[0]),
        S,
        "'scale_t_s' must be 1-D, got shape ()",
    ),
    ("too few samples", _truncate_explore, E, "'t_s' has 1 samples, fewer than 2"),
    (
        "text dataset",
        _set_array("trials/t00000/explore/angle_rad", lambda a: np.array([b"x"] * a.size)),
        E,
        "'angle_rad' has dtype |S1, expected float64",
    ),
    (
        "dataset where group",
        lambda f: (f["trials/t00000"].__delitem__("squeeze"), f["trials/t00000"].create_dataset("squeeze", data=[1.0])),
        "/trials/t00000",
        "'squeeze' must be a group",
    ),
]


@pytest.mark.parametrize("mutate,group,phrase", [c[1:] for c in CORRUPTIONS], ids=[c[0] for c in CORRUPTIONS])
def test_load_rejects_corrupted_file(tmp_path, mutate, group, phrase):
    path = saved(tmp_path)
    with h5py.File(path, "r+") as f:
        mutate(f)
    with pytest.raises(DatasetError) as info:
        load_dataset(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {group}: "), message
    assert phrase in message
    assert "\n" not in message


def test_load_accepts_unknown_viscosity_and_ignores_unknown_members(tmp_path):
    path = saved(tmp_path)
    with h5py.File(path, "r+") as f:
        f["liquids/ketchup"].attrs["viscosity_cp"] = np.nan
        f["trials/t00000/explore/comment"] = np.arange(3.0)  # readers ignore extra data
        replace_array(
            f,
            "trials/t00000/explore/t_s",  # float32 / int data are numbers too
            np.arange(50, dtype=np.int32),
        )
    ds = load_dataset(path)
    assert np.isnan(ds.liquids["ketchup"].viscosity_cp)
    assert ds.trials["t00000"].explore.t_s.dtype == np.float64


def test_load_missing_file(tmp_path):
    path = tmp_path / "nope.h5"
    with pytest.raises(DatasetError, match=r"nope\.h5: file not found; check the path"):
        load_dataset(path)


def test_load_not_hdf5(tmp_path):
    path = tmp_path / "notes.h5"
    path.write_text("ketchup, mustard\n")
    with pytest.raises(DatasetError) as info:
        load_dataset(path)
    assert str(info.value).startswith(f"{path}: not a readable HDF5 file")


def test_load_truncated_file(tmp_path):
    path = saved(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError) as info:
        load_dataset(path)
    assert str(info.value).startswith(f"{path}: ")
    assert "HDF5" in str(info.value) or "damaged" in str(info.value)


# --------------------------------------------------------------------------------------
# Save: validation, refusal to overwrite, atomicity
# --------------------------------------------------------------------------------------


def _with_trial(ds: Dataset, trial) -> Dataset:
    return dataclasses.replace(ds, trials={**ds.trials, trial.id: trial})


def _bad_datasets():
    ds = make_dataset()
    t = ds.trials["t00000"]
    bad_t = np.array(t.explore.t_s)
    bad_t[17] = bad_t[16]
    return [
        ("unknown liquid", _with_trial(ds, make_trial("t00005", "mayo")), "/trials/t00005: unknown liquid 'mayo'"),
        ("id with slash", _with_trial(ds, make_trial("a/b")), "/trials/a/b: trial id 'a/b' is not a valid HDF5 name"),
        ("empty id", _with_trial(ds, make_trial("")), "trial id '' is not a valid HDF5 name"),
        ("id mismatch", dataclasses.replace(ds, trials={"t00009": t}), "/trials/t00009: the record's id is 't00000'"),
        (
            "liquid name",
            dataclasses.replace(ds, liquids={**ds.liquids, "Hot Sauce": make_liquid("Hot Sauce")}),
            "/liquids/Hot Sauce: liquid name 'Hot Sauce' is not lowercase",
        ),
        (
            "nan array",
            _with_trial(
                ds,
                dataclasses.replace(
                    t, id="t00007", explore=(dataclasses.replace(t.explore, torque_nm=np.full(50, np.nan)))
                ),
            ),
            "/trials/t00007/explore: 'torque_nm' has a non-finite value (nan) at index 0",
        ),
        (
            "time repeats",
            _with_trial(ds, dataclasses.replace(t, id="t00008", explore=(dataclasses.replace(t.explore, t_s=bad_t)))),
            "/trials/t00008/explore: 't_s' is not strictly increasing at index 17",
        ),
        (
            "bad split",
            dataclasses.replace(ds, liquids={**ds.liquids, "ketchup": make_liquid("ketchup", split="dev")}),
            "/liquids/ketchup: 'split' must be 'train' or 'test'",
        ),
        ("source not text", dataclasses.replace(ds, source=7), "/: 'source' must be text"),
    ]


@pytest.mark.parametrize("ds,phrase", [b[1:] for b in _bad_datasets()], ids=[b[0] for b in _bad_datasets()])
def test_save_refuses_invalid_dataset_and_writes_nothing(tmp_path, ds, phrase):
    path = tmp_path / "out.h5"
    with pytest.raises(DatasetError) as info:
        save_dataset(ds, path)
    assert str(info.value).startswith(f"{path}: ")
    assert phrase in str(info.value)
    assert list(tmp_path.iterdir()) == []  # no file, no temporary file


def test_save_refuses_to_overwrite_and_leaves_file_identical(tmp_path):
    path = saved(tmp_path)
    before = snapshot(path)
    other = make_dataset(source="another run")
    with pytest.raises(DatasetError, match="already exists; pass overwrite=True or choose another --out"):
        save_dataset(other, path)
    assert snapshot(path) == before
    save_dataset(other, path, overwrite=True)
    assert load_dataset(path).source == "another run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.h5"]


def test_failed_write_removes_temp_file_and_keeps_old_file(tmp_path, monkeypatch):
    path = saved(tmp_path)
    before = snapshot(path)

    def crash(f, ds):  # a write that dies halfway, e.g. disk full or Ctrl-C
        f.attrs["format"] = FORMAT
        raise KeyboardInterrupt

    monkeypatch.setattr(kd, "_write_dataset", crash)
    with pytest.raises(KeyboardInterrupt):
        save_dataset(make_dataset(source="new"), path, overwrite=True)
    assert snapshot(path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.h5"]


def test_save_into_missing_folder_is_a_dataset_error(tmp_path):
    path = tmp_path / "no_such_dir" / "out.h5"
    with pytest.raises(DatasetError, match="cannot write .*choose another --out"):
        save_dataset(make_dataset(), path)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------
# Append and merge
# --------------------------------------------------------------------------------------


def test_append_keeps_existing_trials_and_adds_new(tmp_path):
    path = saved(tmp_path)
    mustard = make_liquid("mustard", split="test", density_g_ml=1.05, viscosity_cp=7000.0)
    new = [make_trial("t00003", "mustard", seed=3), make_trial("t00004", "ketchup", seed=4)]
    result = append_to_dataset(path, liquids=[mustard, make_liquid("ketchup", stacking=True)], trials=new)
    loaded = load_dataset(path)
    assert_same_dataset(result, loaded)
    assert list(loaded.trials) == ["t00000", "t00001", "t00002", "t00003", "t00004"]
    assert set(loaded.liquids) == {"ketchup", "mustard", "soy_sauce"}
    original = make_dataset()
    np.testing.assert_array_equal(
        loaded.trials["t00001"].explore.torque_nm, original.trials["t00001"].explore.torque_nm
    )
    np.testing.assert_array_equal(loaded.trials["t00003"].squeeze.scale_mass_g, new[0].squeeze.scale_mass_g)


def test_append_takes_stacking_added_to_a_stored_liquid(tmp_path):
    path = saved(tmp_path)
    soy = make_dataset().liquids["soy_sauce"]
    with_stacking = dataclasses.replace(soy, stacking=make_liquid(stacking=True).stacking)
    append_to_dataset(path, liquids=[with_stacking])
    got = load_dataset(path).liquids["soy_sauce"].stacking
    np.testing.assert_array_equal(got.thickness_mm, with_stacking.stacking.thickness_mm)
    # ...and a later record without stacking does not remove it.
    append_to_dataset(path, liquids=[soy])
    assert load_dataset(path).liquids["soy_sauce"].stacking is not None


@pytest.mark.parametrize(
    "liquids,trials,group,phrase",
    [
        ((), [make_trial("t00001", "ketchup")], "/trials/t00001", "trial id already present"),
        (
            [make_liquid("ketchup", density_g_ml=1.3, stacking=True)],
            (),
            "/liquids/ketchup",
            "already present with density_g_ml 1.1, the new record has 1.3",
        ),
        (
            [make_liquid("ketchup", split="test", stacking=True)],
            (),
            "/liquids/ketchup",
            "already present with split 'train'",
        ),
        (
            [make_liquid("soy_sauce", split="test", density_g_ml=1.2, viscosity_cp=3.0)],
            (),
            "/liquids/soy_sauce",
            "already present with viscosity_cp nan",
        ),
        (
            [
                dataclasses.replace(
                    make_liquid("ketchup", stacking=True),
                    stacking=make_liquid(stacking=True).stacking.__class__(np.array([0.1, 0.2]), np.array([6.0, 9.0])),
                )
            ],
            (),
            "/liquids/ketchup/stacking",
            "different stacking",
        ),
        ((), [make_trial("t00007", "mayo")], "/trials/t00007", "unknown liquid 'mayo'"),
        ((), [make_trial("t00007"), make_trial("t00007")], "/trials/t00007", "trial id already present"),
    ],
    ids=["duplicate id", "density", "split", "viscosity", "stacking", "unknown liquid", "repeated new id"],
)
def test_append_refusals_leave_file_unchanged(tmp_path, liquids, trials, group, phrase):
    path = saved(tmp_path)
    before = snapshot(path)
    with pytest.raises(DatasetError) as info:
        append_to_dataset(path, liquids=liquids, trials=trials)
    assert str(info.value).startswith(f"{path}: {group}: ")
    assert phrase in str(info.value)
    assert snapshot(path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.h5"]


def test_append_refuses_trials_from_another_cell(tmp_path):
    path = saved(tmp_path)
    before = snapshot(path)
    other = SqueezeProfile(t_s=(0.0, 1.0, 17.0), gripper_mm=(64.0, 50.0, 40.0))
    with pytest.raises(DatasetError, match="different squeeze_profile"):
        append_to_dataset(path, trials=[make_trial("t00009")], squeeze_profile=other)
    assert snapshot(path) == before


def test_merge_combines_and_refuses_conflicts():
    a = make_dataset(trial_ids=("t00000", "t00001"))
    b = make_dataset(trial_ids=("t00002",), source="second")
    merged = merge_datasets([a, b])
    assert list(merged.trials) == ["t00000", "t00001", "t00002"]
    assert merged.source == "test fixture; second"
    with pytest.raises(
        DatasetError,
        match=r"merge \(dataset 2 of 2\): /trials/t00001: "
        "trial id already present",
    ):
        merge_datasets([a, make_dataset(trial_ids=("t00001",))])
    conflicting = dataclasses.replace(
        b, liquids={**b.liquids, "ketchup": make_liquid("ketchup", split="test", stacking=True)}
    )
    with pytest.raises(
        DatasetError,
        match=r"merge \(dataset 2 of 2\): /liquids/ketchup: "
        "already present with split 'train'",
    ):
        merge_datasets([a, conflicting])


def test_merge_names_which_cell_fact_differs():
    a = make_dataset(trial_ids=("t00000",))
    b = dataclasses.replace(
        make_dataset(trial_ids=("t00001",)), bottle=dataclasses.replace(DEFAULT_BOTTLE, nozzle_diameter_mm=4.0)
    )
    with pytest.raises(DatasetError, match="different bottle"):
        merge_datasets([a, b])
    c = dataclasses.replace(
        b, bottle=DEFAULT_BOTTLE, squeeze_profile=SqueezeProfile(t_s=(0.0, 17.0), gripper_mm=(64.0, 40.0))
    )
    with pytest.raises(DatasetError, match="different squeeze_profile"):
        merge_datasets([a, c])
    with pytest.raises(DatasetError, match="no datasets"):
        merge_datasets([])


# --------------------------------------------------------------------------------------
# Journal
# --------------------------------------------------------------------------------------


def _journal(out):
    return TrialJournal(out, DEFAULT_BOTTLE, DEFAULT_SQUEEZE, "journal test")


def _record_three(journal) -> None:
    ds = make_dataset()
    journal.record(liquids=[ds.liquids["ketchup"]], trials=[ds.trials["t00000"]])
    journal.record(liquids=[ds.liquids["soy_sauce"]], trials=[ds.trials["t00001"]])
    journal.record(trials=[ds.trials["t00002"]])  # ketchup known from part 1


def test_journal_records_reopens_and_finishes(tmp_path):
    out = tmp_path / "collect.h5"
    journal = _journal(out)
    assert journal.path == f"{out}.partial"
    _record_three(journal)
    parts = sorted(p.name for p in (tmp_path / "collect.h5.partial").glob("part-*.h5"))
    assert parts == ["part-000001.h5", "part-000002.h5", "part-000003.h5"]
    # Each part is a complete dataset on its own (part 3 carries the ketchup record).
    part3 = load_dataset(tmp_path / "collect.h5.partial" / "part-000003.h5")
    assert list(part3.trials) == ["t00002"] and list(part3.liquids) == ["ketchup"]

    reopened = _journal(out)  # a restart of the collection
    assert reopened.done_ids() == {"t00000", "t00001", "t00002"}
    assert reopened.done_liquids() == {"ketchup"}  # soy_sauce has no stacking
    reopened.record(trials=[make_trial("t00003", "soy_sauce", seed=3)])
    assert (tmp_path / "collect.h5.partial" / "part-000004.h5").exists()

    result = reopened.finish()
    assert not (tmp_path / "collect.h5.partial").exists()
    loaded = load_dataset(out)
    assert_same_dataset(result, loaded)
    assert list(loaded.trials) == ["t00000", "t00001", "t00002", "t00003"]
    expected = make_dataset()
    for tid in ("t00000", "t00001", "t00002"):
        np.testing.assert_array_equal(loaded.trials[tid].explore.torque_nm, expected.trials[tid].explore.torque_nm)
    assert loaded.source == "journal test"
    assert loaded.liquids["ketchup"].stacking is not None


def test_journal_interrupted_record_loses_only_that_trial(tmp_path, monkeypatch):
    out = tmp_path / "collect.h5"
    journal = _journal(out)
    ds = make_dataset()
    journal.record(liquids=ds.liquids, trials=[ds.trials["t00000"]])

    def crash(f, part):
        f.create_group("trials")
        raise KeyboardInterrupt  # the operator stops the collection mid-write

    monkeypatch.setattr(kd, "_write_dataset", crash)
    with pytest.raises(KeyboardInterrupt):
        journal.record(trials=[ds.trials["t00001"]])
    monkeypatch.undo()
    names = sorted(p.name for p in (tmp_path / "collect.h5.partial").iterdir())
    assert names == ["journal.json", "part-000001.h5"]
    assert _journal(out).done_ids() == {"t00000"}


def test_journal_ignores_stray_temp_files(tmp_path):
    out = tmp_path / "collect.h5"
    _record_three(_journal(out))
    stray = tmp_path / "collect.h5.partial" / ".part-000004.h5.tmp-12345"
    stray.write_bytes(b"half a file")  # left by a power cut
    journal = _journal(out)
    assert journal.done_ids() == {"t00000", "t00001", "t00002"}
    assert set(journal.finish().trials) == {"t00000", "t00001", "t00002"}


def test_journal_corrupt_part_is_a_clear_error(tmp_path):
    out = tmp_path / "collect.h5"
    journal = _journal(out)
    _record_three(journal)
    part = tmp_path / "collect.h5.partial" / "part-000002.h5"
    part.write_bytes(part.read_bytes()[:300])
    for action in (journal.finish, lambda: _journal(out)):
        with pytest.raises(DatasetError) as info:
            action()
        message = str(info.value)
        assert message.startswith(f"{part}: journal part cannot be loaded")
        assert "move this part out" in message
    assert not out.exists()
    assert part.exists()


def test_journal_refuses_another_cell_on_reopen(tmp_path):
    out = tmp_path / "collect.h5"
    _record_three(_journal(out))
    other = dataclasses.replace(DEFAULT_BOTTLE, capacity_ml=500.0)
    with pytest.raises(DatasetError, match="recorded with another cell; this collection has a different bottle"):
        TrialJournal(out, other, DEFAULT_SQUEEZE, "journal test")


def test_journal_record_refuses_duplicates_and_writes_nothing(tmp_path):
    out = tmp_path / "collect.h5"
    journal = _journal(out)
    _record_three(journal)
    folder = tmp_path / "collect.h5.partial"
    before = sorted(p.name for p in folder.iterdir())
    with pytest.raises(DatasetError, match="/trials/t00001: trial id already present"):
        journal.record(trials=[make_trial("t00001", "ketchup")])
    with pytest.raises(DatasetError, match="unknown liquid 'mayo'"):
        journal.record(trials=[make_trial("t00009", "mayo")])
    assert sorted(p.name for p in folder.iterdir()) == before


def test_journal_finish_refuses_existing_out_then_appends(tmp_path):
    out = tmp_path / "collect.h5"
    save_dataset(make_dataset(trial_ids=("t00100",)), out)
    before = snapshot(out)
    journal = _journal(out)
    _record_three(journal)
    with pytest.raises(DatasetError, match="already exists; the journal is kept; pass append=True"):
        journal.finish()
    assert snapshot(out) == before
    assert (tmp_path / "collect.h5.partial").is_dir()
    result = journal.finish(append=True)
    assert list(load_dataset(out).trials) == ["t00000", "t00001", "t00002", "t00100"]
    assert list(result.trials) == ["t00000", "t00001", "t00002", "t00100"]
    assert load_dataset(out).source == "test fixture"  # the existing file's source is kept
    assert not (tmp_path / "collect.h5.partial").exists()
    with pytest.raises(DatasetError, match="the journal is finished"):
        journal.record(trials=[make_trial("t00200")])


def test_journal_finish_with_nothing_recorded(tmp_path):
    journal = _journal(tmp_path / "collect.h5")
    with pytest.raises(DatasetError, match="no recorded parts"):
        journal.finish()
