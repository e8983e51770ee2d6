"""The springback world (``sim/world_springback.py``): conservation, yield, monotone
stacking, determinism, its shelf of test sauces, and that its physics really differs from
the reference world's."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ka.cell import Motion
from ka.config import DEFAULT_BOTTLE, SqueezeProfile
from sim.cell import SimCell
from sim.liquids import SAUCES
from sim.oracle import reading_age_s, true_flow_ml_s, true_stacking_ml_cm
from sim.world import REFERENCE, mean_draws
from sim.world_springback import WORLD, label_widths_mm, pink_noise, shear_flow_m3_s

SCALE_MOTION = Motion.hold(-150.0, 0.0, 15.0, 17.0)
G_M_S2 = 9.81


def squeezed(liquid: str, fill_ml: float, seed: int = 0, profile: SqueezeProfile | None = None):
    """A springback cell after one squeeze over the scale: (cell, fill before, record)."""
    cell = (
        SimCell(seed=seed, world=WORLD) if profile is None else SimCell(seed=seed, world=WORLD, squeeze_profile=profile)
    )
    cell.load_bottle(liquid, fill_ml)
    before = cell.fill_ml
    return cell, before, cell.squeeze(SCALE_MOTION)


@pytest.mark.parametrize(("liquid", "fill_ml"), [("soy_sauce", 300.0), ("ketchup", 450.0), ("garlic_aioli", 500.0)])
def test_outflow_lands_on_the_scale_and_leaves_the_bottle(liquid, fill_ml):
    cell, before, record = squeezed(liquid, fill_ml)
    dispensed_ml = before - cell.fill_ml
    assert 0.5 < dispensed_ml <= before
    # The integrated true outflow is what left the bottle (trapezoid vs the ODE's own
    # integral: 1 % covers the 100 Hz resampling).
    t, q = cell.last_true_flow
    assert np.trapezoid(q, t) == pytest.approx(dispensed_ml, rel=0.01)
    # The scale settles 2.5 s after the release: its noise (0.03 g) and 0.1 g steps, over the
    # median of the last three readings, stay inside 0.15 g.
    rho = cell.density_g_ml(liquid)
    assert np.median(record.scale_mass_g[-3:]) == pytest.approx(dispensed_ml * rho, abs=0.15)


def test_a_gentle_squeeze_moves_a_yield_stress_sauce_not_at_all():
    # 6 mm of finger travel: 2 mm past the pads' play, a third of a ml off the bottle: the
    # pocket rises ~0.1 kPa, far short of the slip onset of a 60 Pa (aioli) or 40 Pa sauce.
    gentle = SqueezeProfile((0.0, 2.0, 17.0), (64.0, 58.0, 57.5))
    for liquid in ("garlic_aioli", "sweet_bean_sauce"):
        for seed in range(3):
            cell, before, _ = squeezed(liquid, 300.0, seed=seed, profile=gentle)
            assert before - cell.fill_ml == 0.0, (liquid, seed)
    # The same squeeze drives a thin sauce out: the threshold is the yield stress.
    cell, before, _ = squeezed("soy_sauce", 300.0, profile=gentle)
    assert before - cell.fill_ml > 0.2


def test_a_squeeze_inside_the_pads_play_does_not_reach_the_wall():
    # 3.5 mm of travel is taken up by the 4 mm of pad play: not even water moves.
    inside = SqueezeProfile((0.0, 2.0, 17.0), (64.0, 61.0, 60.5))
    cell, before, _ = squeezed("water", 300.0, profile=inside)
    assert before - cell.fill_ml == 0.0


def test_the_cap_vent_relaxes_the_pocket_of_a_thick_sauce():
    # Without the thread's leak the pocket keeps the air it was given: more flows out.
    cell = SimCell(seed=0, world=WORLD)
    cell.load_bottle("garlic_aioli", 500.0)
    sealed = dataclasses.replace(WORLD, squeeze_rig=dataclasses.replace(WORLD.squeeze_rig, thread_leak_m3_s_pa=0.0))
    leaky_q = true_flow_ml_s(cell)
    cell.world = sealed
    sealed_q = true_flow_ml_s(cell)
    assert np.trapezoid(sealed_q) > 1.1 * np.trapezoid(leaky_q)


def test_true_squeeze_is_the_squeeze_at_mean_draws():
    cell = SimCell(seed=0, world=WORLD)
    cell.load_bottle("tahini_sauce", 350.0)
    liquid = cell._flow_liquid(cell._require_bottle())
    cmd_t, cmd_d = WORLD.profile_command(cell.squeeze_profile)
    true = WORLD.true_squeeze(liquid, DEFAULT_BOTTLE, cmd_t, cmd_d)
    mean = WORLD.squeeze(liquid, DEFAULT_BOTTLE, cmd_t, cmd_d, mean_draws())
    np.testing.assert_array_equal(true.flow_ml_s, mean.flow_ml_s)
    # A real load's random inputs (contact point, cap, initial tension) move it, but modestly.
    noisy = WORLD.squeeze(liquid, DEFAULT_BOTTLE, cmd_t, cmd_d, np.random.default_rng(1))
    assert noisy.dispensed_ml[-1] == pytest.approx(true.dispensed_ml[-1], rel=0.3)
    assert not np.array_equal(noisy.flow_ml_s, true.flow_ml_s)


def test_shear_law_has_hagen_poiseuille_as_its_newtonian_limit():
    # Q = pi r^3 tau_w / (4 mu) for tau_y = 0, n = 1 (PHYSICS_NOTES §2); float rounding only.
    r, mu = 1.6e-3, 0.15
    tau_w = np.array([1.0, 10.0, 100.0])
    np.testing.assert_allclose(shear_flow_m3_s(tau_w, 0.0, mu, 1.0, r), np.pi * r**3 * tau_w / (4 * mu), rtol=1e-12)
    # Below the yield stress nothing shears.
    assert np.all(shear_flow_m3_s(np.array([5.0, 19.9]), 20.0, 15.0, 0.25, r) == 0.0)


def stacking_sauces() -> list[str]:
    return [s.name for s in (*WORLD.train_sauces, *WORLD.test_sauces) if s.name not in WORLD.watery]


@pytest.mark.parametrize("liquid", stacking_sauces())
def test_width_increases_with_area_and_stacking_with_width(liquid):
    cell = SimCell(seed=0, world=WORLD)
    cell.load_bottle(liquid, 500.0)
    bead = cell._bead_liquid(cell._require_bottle())
    area = np.geomspace(1.0, 300.0, 200)
    width = WORLD.bead_width_mm(area, reading_age_s(cell), bead)
    assert np.all(np.diff(width) > 0)
    lam = true_stacking_ml_cm(cell)
    assert np.all(np.diff(lam) > 0)
    # The paper's magnitudes: 5-20 mm lines take a few 0.01 to ~1.5 ml/cm.
    assert 0.02 < lam[0] and lam[-1] < 2.0


def test_beads_keep_slumping_while_they_are_read():
    # 50 mm² (0.5 ml/cm) read 20 s and 80 s after landing: a thick syrup's contact line and a
    # yield-stress sauce's creep towards arrest (w_arrest - w ~ t^-n) still widen the bead by
    # more than 3 %; a thin sauce sits at its capillary rest (within 0.5 %).
    area = np.array([50.0])
    for liquid, grows in (("cane_molasses", True), ("sour_cream", True), ("teriyaki_sauce", False)):
        cell = SimCell(seed=0, world=WORLD)
        cell.load_bottle(liquid, 500.0)
        bead = cell._bead_liquid(cell._require_bottle())
        early, late = WORLD.bead_width_mm(area, 20.0, bead)[0], WORLD.bead_width_mm(area, 80.0, bead)[0]
        assert late >= early
        assert (late > 1.03 * early) if grows else (late < 1.005 * early), liquid


def test_labels_come_in_half_millimetres():
    widths = np.linspace(4.0, 21.0, 50)
    labels = label_widths_mm(widths, np.random.default_rng(0))
    np.testing.assert_array_equal(labels, np.round(labels * 2.0) / 2.0)
    assert np.all(label_widths_mm(np.zeros(5), np.random.default_rng(0)) == 0.0)


def run_trial(seed: int):
    cell = SimCell(seed=seed, world=WORLD)
    cell.load_bottle("citrus_fluid_gel", 320.0)
    explore = cell.explore()
    line = Motion(np.array([0.0, 17.0]), np.array([0.0, 80.0]), np.zeros(2), np.full(2, 15.0), gripper_mm=None)
    squeeze = cell.squeeze(line)
    return explore, squeeze, cell.measure_widths_mm(line)


def test_a_seed_fixes_every_record():
    first, second = run_trial(5), run_trial(5)
    for a, b in zip(first, second):
        for x, y in zip(
            dataclasses.astuple(a) if dataclasses.is_dataclass(a) else (a,),
            dataclasses.astuple(b) if dataclasses.is_dataclass(b) else (b,),
        ):
            np.testing.assert_array_equal(x, y)
    other = run_trial(6)
    assert not np.array_equal(first[0].torque_nm, other[0].torque_nm)


def test_the_test_sauces_are_new_and_span_the_range():
    tests = WORLD.test_sauces
    known = {s.name for s in SAUCES}
    assert len(tests) >= 6
    assert all(s.split == "test" and s.name not in known and "estimated" in s.source for s in tests)
    cp = np.array([s.viscosity_cp_at_10_per_s for s in tests])
    assert cp.min() <= 200.0 and cp.max() >= 15_000.0 and cp.max() <= 20_000.0
    assert any(s.yield_stress_pa == 0.0 for s in tests) and any(s.yield_stress_pa >= 20.0 for s in tests)
    assert any(s.flow_index <= 0.35 for s in tests) and any(s.flow_index >= 0.95 for s in tests)
    assert WORLD.train_sauces == REFERENCE.train_sauces and WORLD.watery == REFERENCE.watery


def flow_in(world, liquid: str, fill_ml: float) -> np.ndarray:
    cell = SimCell(seed=0, world=world)
    cell.load_bottle(liquid, fill_ml)
    return true_flow_ml_s(cell)


def test_thick_flow_rises_through_the_squeeze_where_the_reference_peaks_and_settles():
    # Sour cream from a full bottle: the reference bursts at the end of the rapid close and
    # settles; here the pocket keeps charging and the slip layer forms, so the flow rises.
    reference, springback = flow_in(REFERENCE, "sour_cream", 500.0), flow_in(WORLD, "sour_cream", 500.0)
    assert np.argmax(reference) <= 3
    assert np.argmax(springback) >= 12
    assert np.all(np.diff(springback[2:18]) > -0.01)
    # A thin sauce settles in this world too: a burst at the end of the rapid close.
    kefir = flow_in(WORLD, "kefir", 300.0)
    assert np.argmax(kefir) <= 3 and kefir[17] < 0.3 * kefir.max()


def test_exploration_torque_magnitudes_and_fill():
    plateau = {}
    for fill in (150.0, 500.0):
        cell = SimCell(seed=0, world=WORLD)
        cell.load_bottle("ketchup", fill)
        record = cell.explore()
        assert record.t_s.size == 11001 and record.t_s[-1] == pytest.approx(11.0)
        assert 0.05 < np.mean(record.torque_nm[:100]) < 0.15
        plateau[fill] = float(np.mean(record.torque_nm[-2000:]))
    assert -0.6 < plateau[500.0] < plateau[150.0] - 0.05 < -0.2


def test_pink_noise_has_equal_power_per_decade():
    # 1/f: each decade carries the same power; two decades of one long record agree within 30 %.
    hz = 1000.0
    x = pink_noise(2**17, hz, 0.01, np.random.default_rng(0))
    power = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(x.size, 1.0 / hz)
    low, high = power[(f >= 1.0) & (f < 10.0)].sum(), power[(f >= 10.0) & (f < 100.0)].sum()
    assert low / high == pytest.approx(1.0, rel=0.3)
    assert np.sqrt(np.mean(x**2)) == pytest.approx(1.0)
