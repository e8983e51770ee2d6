"""Shared builders for ``ka`` tests: a tiny, valid ``ka.dataset/1`` Dataset."""

from __future__ import annotations

import numpy as np
import pytest

from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE
from ka.dataset_records import Dataset, Exploration, Liquid, Squeeze, Stacking, Trial

# Sample counts of the tiny records: far below the reference protocol (11000 / 17000 / 86)
# so that the tests stay fast, but enough to hold a shaped signal.
N_EXPLORE = 50
M_SQUEEZE = 40
S_SCALE = 12


def make_liquid(
    name: str = "ketchup",
    *,
    split: str = "train",
    density_g_ml: float = 1.1,
    viscosity_cp: float = 50_000.0,
    stacking: bool = False,
) -> Liquid:
    """A Liquid; with ``stacking`` it carries 4 labelled streams (0.08–0.5 ml/cm)."""
    st = None
    if stacking:
        vpl = np.array([0.08, 0.2, 0.35, 0.5])
        st = Stacking(volume_per_length_ml_cm=vpl, thickness_mm=5.0 + 30.0 * vpl)
    return Liquid(name=name, split=split, density_g_ml=density_g_ml, viscosity_cp=viscosity_cp, stacking=st)


def make_trial(
    trial_id: str,
    liquid: str = "ketchup",
    *,
    seed: int = 0,
    n_explore: int = N_EXPLORE,
    m_squeeze: int = M_SQUEEZE,
    s_scale: int = S_SCALE,
) -> Trial:
    """A Trial with plausible, seeded arrays (exploration 0–11 s, squeeze 0–17 s)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 11.0, n_explore)
    angle = np.clip(t, 0.0, 1.0) * (np.pi / 2)
    torque = 0.3 * np.sin(angle) + 0.01 * rng.standard_normal(n_explore)
    ts = np.linspace(0.0, 17.0, m_squeeze)
    scale_t = np.linspace(0.0, 17.0, s_scale)
    return Trial(
        id=trial_id,
        liquid=liquid,
        fill_ml=300.0 + seed,
        total_mass_g=370.0 + seed,
        explore=Exploration(t_s=t, angle_rad=angle, torque_nm=torque),
        squeeze=Squeeze(
            t_s=ts,
            gripper_mm=DEFAULT_SQUEEZE.gripper_at(ts),
            wrist_force_n=3.6 - 0.05 * ts + 0.01 * rng.standard_normal(m_squeeze),
            scale_t_s=scale_t,
            scale_mass_g=np.cumsum(rng.uniform(0, 2, s_scale)),
        ),
    )


def make_dataset(
    *, source: str = "test fixture", trial_ids: tuple[str, ...] = ("t00000", "t00001", "t00002")
) -> Dataset:
    """Two liquids (``ketchup`` with stacking, ``soy_sauce`` without, NaN viscosity) and
    three trials alternating between them."""
    liquids = {
        "ketchup": make_liquid("ketchup", stacking=True),
        "soy_sauce": make_liquid("soy_sauce", split="test", density_g_ml=1.2, viscosity_cp=float("nan")),
    }
    names = ("ketchup", "soy_sauce")
    trials = {tid: make_trial(tid, names[i % 2], seed=i) for i, tid in enumerate(trial_ids)}
    return Dataset(
        bottle=DEFAULT_BOTTLE, squeeze_profile=DEFAULT_SQUEEZE, source=source, liquids=liquids, trials=trials
    )


@pytest.fixture
def tiny_dataset() -> Dataset:
    return make_dataset()
