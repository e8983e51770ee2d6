"""The world seam (sim/world.py): the registry, sources that name a world, and that every
world gives the oracle a noise-free squeeze and an increasing stacking law."""

from __future__ import annotations

import numpy as np
import pytest

from sim.cell import SimCell
from sim.oracle import true_flow_ml_s, true_stacking_ml_cm
from sim.world import REFERENCE, WORLD_NAMES, world_by_name, world_of_source, world_suffix


def test_every_registered_world_loads_with_its_own_test_sauces():
    assert WORLD_NAMES[0] == "reference" and len(WORLD_NAMES) >= 3
    reference_tests = {s.name for s in REFERENCE.test_sauces}
    for name in WORLD_NAMES:
        world = world_by_name(name)
        assert world.name == name
        train = [s.name for s in world.train_sauces]
        test = [s.name for s in world.test_sauces]
        assert len(set(train + test)) == len(train) + len(test)
        assert all(s.split == "test" for s in world.test_sauces) and len(test) >= 5
        assert set(world.watery) <= set(train)
        if name != "reference":
            assert not set(test) & reference_tests  # sauces none of the reference world's models saw


def test_unknown_world_names_the_known_ones():
    with pytest.raises(KeyError, match="unknown world 'mars'; known worlds: reference, springback, meniscus"):
        world_by_name("mars")


@pytest.mark.parametrize("name", ["reference", "springback", "meniscus"])
def test_source_round_trip(name):
    source = f"simulated cell seed 3{world_suffix(name)} (quick)"
    assert world_of_source(source) == name
    assert world_suffix("reference") == ""  # the reference world's sources read as before


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_oracle_curves_are_noise_free_and_stacking_increases(name):
    world = world_by_name(name)
    sauce = world.test_sauces[len(world.test_sauces) // 2].name
    curves = []
    for seed in (0, 0):
        cell = SimCell(seed=seed, world=world)
        cell.load_bottle(sauce, 400.0)
        curves.append((true_flow_ml_s(cell), true_stacking_ml_cm(cell)))
    np.testing.assert_array_equal(curves[0][0], curves[1][0])
    q, lam = curves[0]
    assert np.all(q >= -1e-6) and q.max() > 0.05
    assert np.all(np.diff(lam) > 0)
