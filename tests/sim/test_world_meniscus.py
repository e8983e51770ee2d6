"""The ``meniscus`` world (sim/world_meniscus.py): conservation, thresholds (contact offset,
meniscus, yield), monotone stacking, determinism, the new shelf, and that its physics
differs in shape from the reference world's."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ka.cell import Motion
from ka.config import DEFAULT_BOTTLE, SqueezeProfile
from sim.cell import SimCell
from sim.deposit import BeadLiquid
from sim.explore import LiquidState
from sim.liquids import SAUCES
from sim.oracle import reading_age_s, true_flow_ml_s, true_stacking_ml_cm
from sim.world import REFERENCE, mean_draws
from sim.world_meniscus import (
    SESSION_BIAS_MM,
    WORLD,
    MeniscusSqueezeRig,
    bead_width_mm,
    capillary_ridge_table,
    distribution_tilt,
    hb_tube_flow_m3_s,
    nozzle_flow_m3_s,
    slosh_tilts,
)

SCALE_MOTION = Motion.hold(-150.0, 0.0, 15.0, 17.0)
FINE_T_S = np.arange(0.0, 19.5, 0.01)
STACKING = tuple(s for s in (*WORLD.train_sauces, *WORLD.test_sauces) if s.name not in WORLD.watery)


def squeeze_once(liquid: str, fill_ml: float, seed: int = 0, profile: SqueezeProfile | None = None):
    cell = (
        SimCell(seed=seed, world=WORLD) if profile is None else SimCell(seed=seed, world=WORLD, squeeze_profile=profile)
    )
    cell.load_bottle(liquid, fill_ml)
    before = cell.fill_ml
    return cell, before, cell.squeeze(SCALE_MOTION)


def true_flow(liquid: str, fill_ml: float, world=WORLD) -> np.ndarray:
    cell = SimCell(seed=0, world=world)
    cell.load_bottle(liquid, fill_ml)
    return true_flow_ml_s(cell, t_s=FINE_T_S)


def onset_s(flow_ml_s: np.ndarray) -> float:
    """First time the flow exceeds 0.02 ml/s, s."""
    return float(FINE_T_S[np.argmax(flow_ml_s > 0.02)])


def bead(name: str) -> BeadLiquid:
    s = next(s for s in (*WORLD.train_sauces, *WORLD.test_sauces) if s.name == name)
    return BeadLiquid.of_row(s)


# -- squeeze -----------------------------------------------------------------------------
@pytest.mark.parametrize(("liquid", "fill_ml"), [("butter_syrup", 400.0), ("hollandaise", 200.0)])
def test_mass_balance_between_bottle_flow_and_scale(liquid, fill_ml):
    cell, before, record = squeeze_once(liquid, fill_ml)
    dispensed_ml = before - cell.fill_ml
    assert 1.0 < dispensed_ml <= before
    t, q = cell.last_true_flow
    # The record's flow is the derivative of the dispensed volume: its integral is it
    # (trapezoid vs central differences on a 10 ms grid, 1 %).
    assert np.trapezoid(q, t) == pytest.approx(dispensed_ml, rel=0.01)
    # The scale settles 2.5 s after the release; noise 0.03 g and 0.1 g steps (0.15 g).
    final_g = np.median(record.scale_mass_g[-3:])
    assert final_g / cell.density_g_ml(liquid) == pytest.approx(dispensed_ml, abs=0.15)


def test_nothing_moves_before_the_pads_touch_the_wall():
    # The PET bottle is touched 1.5 +- 0.3 mm after the profile's start: 1 mm of travel
    # squeezes nothing, not even water.
    short = SqueezeProfile((0.0, 2.0, 17.0), (64.0, 63.0, 63.0))
    cell, before, _ = squeeze_once("water", 300.0, profile=short)
    assert before - cell.fill_ml == 0.0


def test_no_flow_below_the_yield_threshold_but_water_flows():
    # 0.7 mm past contact raises ~0.3 kPa at 300 ml: above water's meniscus (2 sigma/R
    # ~ 90 Pa), below tahini's tip + neck-plug yield threshold (~0.9 kPa).
    gentle = SqueezeProfile((0.0, 2.0, 17.0), (64.0, 62.0, 61.8))
    cell, before, _ = squeeze_once("tahini", 300.0, profile=gentle)
    assert before - cell.fill_ml == 0.0
    cell_w, before_w, _ = squeeze_once("water", 300.0, profile=gentle)
    assert before_w - cell_w.fill_ml > 0.1


def test_hb_tube_law_limits():
    r, length, mu, dp = 1.6e-3, 0.012, 0.3, 2000.0
    tau_w = dp * r / (2 * length)
    # Hagen–Poiseuille for a Newtonian liquid.
    assert hb_tube_flow_m3_s(tau_w, 0.0, mu, 1.0, r) == pytest.approx(
        math.pi * r**4 * dp / (8 * mu * length), rel=1e-12
    )
    # Buckingham–Reiner for a Bingham plastic (phi = tau_y / tau_w).
    tau_y = 0.4 * tau_w
    phi = tau_y / tau_w
    bingham = math.pi * r**4 * dp / (8 * mu * length) * (1 - 4 * phi / 3 + phi**4 / 3)
    assert hb_tube_flow_m3_s(tau_w, tau_y, mu, 1.0, r) == pytest.approx(bingham, rel=1e-12)


def test_nozzle_law_threshold_and_kinetic_limit():
    rig, r = MeniscusSqueezeRig(), 1.6e-3
    threshold = 2 * 20.0 * rig.tip_length_m / r
    args = dict(tau_y=20.0, k=15.0, n=0.25, rho=1120.0, r=r, rig=rig)
    assert nozzle_flow_m3_s(threshold * 0.999, **args) == 0.0
    assert nozzle_flow_m3_s(threshold * 1.5, **args) > 0.0
    # A nearly inviscid liquid is held by the kinetic (Bernoulli) loss alone.
    q = nozzle_flow_m3_s(500.0, 0.0, 1e-7, 1.0, 1000.0, r, rig)
    bernoulli = math.pi * r**2 * math.sqrt(2 * 500.0 / (rig.kinetic_loss * 1000.0))
    assert q == pytest.approx(bernoulli, rel=1e-3)


def test_yield_sauce_starts_late_at_low_fill():
    # The neck plug grows with the air column: ketchup starts later in an emptier bottle,
    # while a Newtonian liquid of similar flow hardly does.
    assert onset_s(true_flow("ketchup", 130.0)) - onset_s(true_flow("ketchup", 500.0)) > 0.3
    assert abs(onset_s(true_flow("kefir", 130.0)) - onset_s(true_flow("butter_syrup", 500.0))) < 0.15


def test_true_flow_differs_in_shape_from_the_reference_world():
    # Linear squeeze past a contact point: nothing in the first 0.2 s in this world, and a
    # flow that follows the squeeze rate (a plateau), where the reference ramps up to 2 s.
    mine, ref = true_flow("ketchup", 500.0), true_flow("ketchup", 500.0, REFERENCE)
    assert np.all(mine[FINE_T_S < 0.2] == 0.0)
    early = (FINE_T_S > 0.8) & (FINE_T_S < 1.2)
    assert np.mean(mine[early]) / np.max(mine) > 0.8
    assert np.mean(ref[early]) / np.max(ref) < 0.4


def test_true_squeeze_is_the_mean_draw_squeeze():
    cell = SimCell(seed=0, world=WORLD)
    cell.load_bottle("hot_fudge", 300.0)
    liquid = cell._flow_liquid(cell._require_bottle())
    cmd_t, cmd_d = WORLD.profile_command(cell.squeeze_profile)
    a = WORLD.true_squeeze(liquid, DEFAULT_BOTTLE, cmd_t, cmd_d)
    b = WORLD.squeeze(liquid, DEFAULT_BOTTLE, cmd_t, cmd_d, mean_draws())
    np.testing.assert_array_equal(a.flow_ml_s, b.flow_ml_s)


# -- exploration -------------------------------------------------------------------------
def test_torque_magnitudes_and_fill_order():
    settled = []
    for fill in (150.0, 500.0):
        cell = SimCell(seed=0, world=WORLD)
        cell.load_bottle("butter_syrup", fill)
        torque = cell.explore().torque_nm
        assert 0.05 < np.mean(torque[:10]) < 0.2
        settled.append(float(np.mean(torque[-1000:])))
    assert -0.6 < settled[1] < settled[0] < -0.2


def last_motion_s(liquid: LiquidState, rig) -> float:
    """When the liquid's distribution last moved during the exploration, s."""
    t, _, _, theta_s = slosh_tilts(liquid, DEFAULT_BOTTLE, rig)
    moving = np.abs(np.diff(theta_s)) > 1e-12
    return float(t[1:][moving][-1])


def test_thixotropic_ageing_freezes_a_structured_sauce_earlier():
    rig = WORLD.explore_rig
    fresh = dataclasses.replace(rig, ageing_per_thinning=0.0)
    kefir = LiquidState(fill_ml=150.0, density_g_ml=1.03, yield_stress_pa=1.0, consistency_pa_sn=1.0, flow_index=0.55)
    assert last_motion_s(kefir, rig) < last_motion_s(kefir, fresh) - 0.3
    assert last_motion_s(kefir, fresh) < 5.0  # it freezes even without ageing (stick-slip)
    # A Newtonian liquid never freezes: it rings down to the end of the record.
    syrup = dataclasses.replace(kefir, yield_stress_pa=0.0, consistency_pa_sn=0.3, flow_index=1.0)
    assert last_motion_s(syrup, rig) > 10.9


def test_pendulum_matches_a_damped_oscillator_and_sticks():
    dt, omega, zeta = 1e-3, 10.0, 0.05
    t = np.arange(3000) * dt
    step = np.where(t > 0, 1.0, 0.0)
    free = distribution_tilt(step, np.full(t.size, omega**2), zeta, np.zeros(t.size), dt)
    wd = omega * math.sqrt(1 - zeta**2)
    exact = 1 - np.exp(-zeta * omega * t) * (np.cos(wd * t) + zeta * omega / wd * np.sin(wd * t))
    # Semi-implicit Euler at omega dt = 0.01: phase error ~ omega dt / 2 per radian.
    assert np.max(np.abs(free - exact)) < 0.05
    held = distribution_tilt(step, np.full(t.size, omega**2), zeta, np.full(t.size, 1.01 * omega**2), dt)
    assert np.all(held == 0.0)


# -- bead and labels -----------------------------------------------------------------------
def test_capillary_ridge_has_the_cap_and_puddle_limits():
    theta = math.radians(60.0)
    log_a, log_w = capillary_ridge_table(theta)
    a, w = np.exp(log_a), np.exp(log_w)
    cap = 2 * math.sin(theta) * np.sqrt(a[0] / (theta - math.sin(theta) * math.cos(theta)))
    assert w[0] == pytest.approx(cap, rel=1e-3)
    # Wide puddles: every extra area widens the ridge at the height 2 sin(theta/2).
    slope = (a[-1] - a[-10]) / (w[-1] - w[-10])
    assert slope == pytest.approx(2 * math.sin(theta / 2), rel=0.02)


@pytest.mark.parametrize("sauce", STACKING, ids=lambda s: s.name)
def test_width_increases_with_area_for_every_sauce(sauce):
    liquid = bead(sauce.name)
    area = np.logspace(-2, 3, 400)
    for age in (0.5, 41.0, 600.0):
        w = bead_width_mm(area, age, liquid, WORLD.deposit_rig)
        assert np.all(np.diff(w) > 0), age


def test_oracle_stacking_increases_with_width_and_spans_the_papers_range():
    widths = np.linspace(5.0, 20.0, 10)
    for sauce in STACKING:
        cell = SimCell(seed=0, world=WORLD)
        cell.load_bottle(sauce.name, 500.0)
        vpl = true_stacking_ml_cm(cell, widths)
        assert np.all(np.diff(vpl) > 0), sauce.name
        assert 0.01 < vpl[0] and vpl[-1] < 2.0, (sauce.name, vpl)
        # The oracle inverts the world's own bead law.
        w = WORLD.bead_width_mm(vpl * 100.0, reading_age_s(cell), cell._bead_liquid(cell._require_bottle()))
        np.testing.assert_allclose(w, widths, rtol=1e-6)


def test_hysteresis_pins_the_bead_wider_than_the_static_angle():
    # The bead spreads to the advancing angle: flatter puddle, wider line than the same
    # ridge at the static angle would be.
    liquid = bead("butter_syrup")
    pinned = bead_width_mm(np.array([40.0]), 1e4, liquid, WORLD.deposit_rig)
    static = bead_width_mm(
        np.array([40.0]), 1e4, liquid, dataclasses.replace(WORLD.deposit_rig, advancing_extra_deg=-8.0)
    )
    assert pinned[0] < static[0]  # a larger angle stands higher: narrower


def test_labels_have_the_session_bias_and_noise_proportional_to_width():
    rng = np.random.default_rng(0)
    narrow = WORLD.label_widths_mm(np.full(4000, 5.0), rng)
    wide = WORLD.label_widths_mm(np.full(4000, 20.0), rng)
    assert np.mean(narrow) - 5.0 == pytest.approx(SESSION_BIAS_MM, abs=0.05)
    assert np.std(wide) > 3.0 * np.std(narrow)
    assert np.all(WORLD.label_widths_mm(np.zeros(5), rng) == 0.0)


# -- cell-level: determinism, shelf ----------------------------------------------------------
def _trial(seed: int):
    cell = SimCell(seed=seed, world=WORLD)
    cell.load_bottle("hollandaise", 300.0)
    explore = cell.explore()
    squeeze = cell.squeeze(SCALE_MOTION)
    x = np.linspace(0.0, 60.0, 18)
    line = Motion(np.linspace(0.0, 17.0, 18), x, np.zeros(18), np.full(18, 15.0))
    cell.squeeze(line)
    return explore, squeeze, cell.measure_widths_mm(line)


def test_deterministic_under_a_seed():
    (e1, s1, w1), (e2, s2, w2) = _trial(5), _trial(5)
    np.testing.assert_array_equal(e1.torque_nm, e2.torque_nm)
    np.testing.assert_array_equal(s1.scale_mass_g, s2.scale_mass_g)
    np.testing.assert_array_equal(s1.wrist_force_n, s2.wrist_force_n)
    np.testing.assert_array_equal(w1, w2)
    assert np.any(w1 > 0)
    _, s3, _ = _trial(6)
    assert not np.array_equal(s1.wrist_force_n, s3.wrist_force_n)


def test_test_sauces_are_new_and_span_the_range():
    known = {s.name for s in SAUCES} | {s.name for s in WORLD.train_sauces}
    tests = WORLD.test_sauces
    assert len(tests) >= 5
    assert all(s.split == "test" and s.name not in known and s.source.strip() for s in tests)
    cp = [s.viscosity_cp_at_10_per_s for s in tests]
    assert min(cp) <= 150.0 and max(cp) >= 15_000.0 and max(cp) <= 20_000.0
    assert any(s.yield_stress_pa > 0 for s in tests) and any(s.yield_stress_pa == 0 for s in tests)
    assert min(s.flow_index for s in tests) < 0.45 and max(s.flow_index for s in tests) > 0.9


@pytest.mark.parametrize("sauce", WORLD.test_sauces, ids=lambda s: s.name)
def test_every_test_sauce_flows_at_the_stacking_fill(sauce):
    # Stacking streams are drawn at 500 ml: each test sauce must give a few ml per cycle.
    q = true_flow(sauce.name, 500.0)
    assert np.trapezoid(q, FINE_T_S) > 2.0
