"""Tests of the liquid table against the paper's facts and the Herschel–Bulkley law."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from sim.liquids import SAUCES, TEST_SAUCES, TRAIN_SAUCES, SauceRheology, sauce

# The paper's Table: training liquids and test liquids, each least to most viscous.
PAPER_TRAIN = (
    "water",
    "soy_sauce",
    "blueberry_syrup",
    "corn_oil",
    "heavy_cream",
    "strawberry_syrup",
    "butter_syrup",
    "kefir",
    "orange_sauce",
    "katsu_sauce",
    "french_sauce",
    "fry_sauce",
    "oyster_sauce",
    "ranch",
    "ketchup",
    "honey_bbq",
    "hoisin_sauce",
    "sour_cream",
    "char_shiu_sauce",
    "sweet_bean_sauce",
)
PAPER_TEST = ("maple_syrup", "chocolate_syrup", "sriracha", "honey_mustard", "horseradish_sauce")
NEWTONIAN = (
    "water",
    "soy_sauce",
    "blueberry_syrup",
    "corn_oil",
    "heavy_cream",
    "strawberry_syrup",
    "butter_syrup",
    "maple_syrup",
)
YIELD_STRESS_TEST_SAUCES = ("sriracha", "honey_mustard", "horseradish_sauce")

G_M_S2 = 9.81
# HB evaluations below differ from hand arithmetic by float64 round-off only.
HB_REL_TOL = 1e-12
# Widths read off the paper's figure (~±10 %) and the arrested-bead / puddle formulas'
# thin-film assumptions (H ≪ w holds only roughly at 20 mm): 15 % covers both.
PAPER_WIDTH_REL_TOL = 0.15


def test_table_has_the_papers_25_liquids_in_order():
    assert len(SAUCES) == 25
    assert tuple(s.name for s in SAUCES) == PAPER_TRAIN + PAPER_TEST
    assert tuple(s.name for s in TRAIN_SAUCES) == PAPER_TRAIN
    assert tuple(s.name for s in TEST_SAUCES) == PAPER_TEST
    assert all(s.split == "train" for s in TRAIN_SAUCES)
    assert all(s.split == "test" for s in TEST_SAUCES)
    assert SAUCES == TRAIN_SAUCES + TEST_SAUCES


def test_names_unique_and_valid():
    names = [s.name for s in SAUCES]
    assert len(set(names)) == len(names)
    for name in names:
        assert re.fullmatch(r"[a-z]+(_[a-z]+)*", name), name


@pytest.mark.parametrize("group", [TRAIN_SAUCES, TEST_SAUCES], ids=["train", "test"])
def test_viscosity_non_decreasing_in_papers_order(group):
    eta = [s.viscosity_cp_at_10_per_s for s in group]
    for (a, ea), (b, eb) in zip(zip(group, eta), zip(group[1:], eta[1:])):
        assert ea <= eb, f"{a.name} ({ea:.0f} cP) is more viscous than {b.name} ({eb:.0f} cP)"


def test_viscosity_range_matches_paper():
    eta = {s.name: s.viscosity_cp_at_10_per_s for s in SAUCES}
    assert min(eta.values()) < 2.0
    assert eta["water"] == pytest.approx(1.0, rel=0.05)
    # The paper: 1 to 70,000 cP, read on a rotational viscometer at low speed. At 10 1/s
    # the pastes read lower (shear thinning); at 1 1/s the thickest train sauce is past
    # 70,000 cP. Both the ordering and the span must hold.
    assert max(eta, key=eta.get) == "sweet_bean_sauce"
    assert 10_000.0 < eta["sweet_bean_sauce"] <= 70_000.0
    low_rate = float(sauce("sweet_bean_sauce").apparent_viscosity_pa_s(1.0)) * 1000.0
    assert low_rate >= 70_000.0


def test_named_magnitudes():
    assert 10.0 <= sauce("heavy_cream").viscosity_cp_at_10_per_s <= 40.0
    assert sauce("maple_syrup").viscosity_cp_at_10_per_s == pytest.approx(150.0, rel=0.05)
    choc = sauce("chocolate_syrup")
    assert 1_000.0 <= choc.viscosity_cp_at_10_per_s <= 10_000.0
    assert 0.8 <= choc.flow_index <= 1.0


def test_every_row_has_a_source():
    for s in SAUCES:
        assert s.source.strip(), s.name
        # Each row either cites something or says what it estimated.
        assert ("estimated" in s.source) or re.search(r"(19|20)\d\d|\.com|\.org", s.source), s.name


def test_physical_bounds():
    for s in SAUCES:
        assert 0.9 <= s.density_g_ml <= 1.45, s.name
        assert 0.025 <= s.surface_tension_n_m <= 0.073, s.name
        assert 10.0 <= s.contact_angle_deg <= 90.0, s.name
        assert s.yield_stress_pa >= 0.0 and s.consistency_pa_sn > 0.0, s.name
        assert 0.1 <= s.flow_index <= 1.0, s.name
        assert 0.0 <= s.thixotropy <= 1.0 and s.thixotropy_time_s > 0.0, s.name
        assert 0.0 < s.batch_cv <= 0.3, s.name


def test_newtonian_rows():
    for name in NEWTONIAN:
        s = sauce(name)
        assert s.yield_stress_pa == 0.0 and s.flow_index == 1.0, name
        assert s.thixotropy == 0.0, name


def test_shape_holding_split():
    # The six most watery train liquids hold no shape: no yield stress. Of the 14 others,
    # all but butter syrup (a 300 cP Newtonian syrup that spreads only slowly) have one.
    watery, stacking = TRAIN_SAUCES[:6], TRAIN_SAUCES[6:]
    assert all(s.yield_stress_pa == 0.0 for s in watery)
    assert all(s.yield_stress_pa > 0.0 for s in stacking if s.name != "butter_syrup")
    assert max(s.viscosity_cp_at_10_per_s for s in watery) < min(s.viscosity_cp_at_10_per_s for s in stacking)
    for name in YIELD_STRESS_TEST_SAUCES:
        assert sauce(name).yield_stress_pa > 0.0, name


def _arrested_bead_width_mm(s: SauceRheology, area_mm2: float) -> float:
    # PHYSICS_NOTES §3: w = 2·(3A/(4·sqrt(2·l_y)))^(2/3), l_y = tau_y/(rho·g).
    l_y_mm = s.yield_stress_pa / (s.density_g_ml * 1e3 * G_M_S2) * 1e3
    return 2.0 * (3.0 * area_mm2 / (4.0 * math.sqrt(2.0 * l_y_mm))) ** (2.0 / 3.0)


@pytest.mark.parametrize("name, ml_per_cm", [("sriracha", 0.5), ("horseradish_sauce", 0.62)])
def test_yield_stress_reproduces_papers_20mm_bead(name, ml_per_cm):
    width = _arrested_bead_width_mm(sauce(name), area_mm2=100.0 * ml_per_cm)
    assert width == pytest.approx(20.0, rel=PAPER_WIDTH_REL_TOL)


def test_maple_puddle_reproduces_papers_20mm_line():
    # PHYSICS_NOTES §3: puddle height 2·l_c·sin(theta/2), w = A/h, at 0.4 ml/cm.
    m = sauce("maple_syrup")
    l_c_mm = math.sqrt(m.surface_tension_n_m / (m.density_g_ml * 1e3 * G_M_S2)) * 1e3
    height_mm = 2.0 * l_c_mm * math.sin(math.radians(m.contact_angle_deg) / 2.0)
    assert 40.0 / height_mm == pytest.approx(20.0, rel=PAPER_WIDTH_REL_TOL)


def test_apparent_viscosity_equals_hand_computed_hb():
    k = sauce("ketchup")  # tau_y 20 Pa, K 15 Pa s^n, n 0.25
    # 1 1/s: 20/1 + 15·1^(-0.75) = 35 Pa s.
    assert k.apparent_viscosity_pa_s(1.0) == pytest.approx(35.0, rel=HB_REL_TOL)
    # 100 1/s: 20/100 + 15·100^(-0.75) = 0.2 + 15·0.0316227766 = 0.674341649 Pa s.
    assert k.apparent_viscosity_pa_s(100.0) == pytest.approx(0.6743416490252569, rel=HB_REL_TOL)
    rates = np.array([[1.0, 100.0], [100.0, 1.0]])
    eta = k.apparent_viscosity_pa_s(rates)
    assert eta.shape == rates.shape
    np.testing.assert_allclose(eta, [[35.0, 0.6743416490252569], [0.6743416490252569, 35.0]], rtol=HB_REL_TOL)
    # A Newtonian row is K at every rate, including rest.
    np.testing.assert_allclose(sauce("corn_oil").apparent_viscosity_pa_s([0.0, 3.0, 300.0]), 0.030, rtol=HB_REL_TOL)
    assert sauce("ketchup").viscosity_cp_at_10_per_s == pytest.approx(
        (20.0 / 10.0 + 15.0 * 10.0**-0.75) * 1e3, rel=HB_REL_TOL
    )


def test_apparent_viscosity_at_rest_and_bad_input():
    with np.errstate(all="raise"):  # the double where must not warn at zero rate
        assert np.isinf(sauce("ketchup").apparent_viscosity_pa_s(0.0))
        assert np.isinf(sauce("chocolate_syrup").apparent_viscosity_pa_s(0.0))
    with pytest.raises(ValueError, match="shear rate must be >= 0"):
        sauce("ketchup").apparent_viscosity_pa_s([1.0, -2.0])
    with pytest.raises(ValueError, match="shear rate must be >= 0"):
        sauce("ketchup").apparent_viscosity_pa_s(float("nan"))


def test_sauce_lookup_and_clear_error():
    assert sauce("soy_sauce") is SAUCES[1]
    with pytest.raises(KeyError) as info:
        sauce("mayonnaise")
    message = info.value.args[0]
    assert message.startswith("unknown sauce 'mayonnaise'; known sauces")
    for s in SAUCES:
        assert s.name in message


def test_rows_are_frozen_and_validated():
    with pytest.raises(dataclasses.FrozenInstanceError):
        sauce("water").yield_stress_pa = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="split must be one of"):
        dataclasses.replace(sauce("water"), split="validation")
    with pytest.raises(ValueError, match="consistency_pa_sn must be a finite positive number"):
        dataclasses.replace(sauce("water"), consistency_pa_sn=0.0)
    with pytest.raises(ValueError, match="name must be lowercase"):
        dataclasses.replace(sauce("water"), name="Soy Sauce")
