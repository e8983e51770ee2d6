"""``fit.train.subsample``: the data-efficiency studies' fraction of the train trials."""

import collections

import numpy as np
import pytest

from fit.data import TrialArrays
from fit.train import FitDataError, subsample


def arrays_of(counts: dict[str, int]) -> TrialArrays:
    """Trial arrays with ``counts[name]`` trials of each liquid (only the bookkeeping
    fields mean anything)."""
    names = [name for name, n in counts.items() for _ in range(n)]
    liquids = sorted(counts)
    n = len(names)
    zeros = np.zeros(n)
    return TrialArrays(
        ids=[f"t{i:03d}" for i in range(n)],
        liquid_names=names,
        liquid_index=np.array([liquids.index(x) for x in names]),
        liquids=liquids,
        feature=np.zeros((n, 33)),
        liquid_mass_g=zeros,
        flow_ml_s=np.zeros((n, 18)),
        stacking_ml_cm=np.zeros((n, 10)),
        has_stacking=np.zeros(n, bool),
        angle_rad=np.zeros((n, 4)),
        torque_nm=np.zeros((n, 4)),
        fill_ml=zeros,
        density_g_ml=zeros,
        viscosity_cp=zeros,
    )


def test_subsample_keeps_every_liquid_and_the_quota():
    arrays = arrays_of({f"liquid_{i:02d}": 21 for i in range(20)})
    for seed in range(5):
        sub = subsample(arrays, 0.1, seed)
        per_liquid = collections.Counter(sub.liquid_names)
        assert len(sub.ids) == 42
        assert set(per_liquid) == set(arrays.liquids)
        assert sorted(per_liquid.values()) == [2] * 18 + [3] * 2
        assert len(set(sub.ids)) == len(sub.ids)


def test_subsample_is_seeded_and_takes_all_of_a_small_liquid():
    arrays = arrays_of({"water": 2, "ketchup": 30, "mayonnaise": 30})
    a, b, c = (subsample(arrays, 0.5, s) for s in (3, 3, 4))
    assert a.ids == b.ids and a.ids != c.ids
    per_liquid = collections.Counter(a.liquid_names)
    assert per_liquid["water"] == 2 and per_liquid["ketchup"] + per_liquid["mayonnaise"] == 29
    assert subsample(arrays, 1.0, 0) is arrays


@pytest.mark.parametrize("fraction", [0.0, -0.1, 1.5])
def test_subsample_refuses_a_fraction_outside_0_1(fraction):
    with pytest.raises(FitDataError, match="must be in"):
        subsample(arrays_of({"water": 3}), fraction, 0)
