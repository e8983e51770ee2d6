"""Rheology and wetting table of the paper's 25 liquids, for the simulated cell.

Each liquid is one frozen :class:`SauceRheology` row: Herschel–Bulkley (HB) parameters
``tau = tau_y + K * gamma_dot**n`` at about 20–25 °C, density, surface tension, contact
angle on a glazed ceramic / glass plate, a one-number thixotropy model and the
batch-to-batch spread of tau_y and K.

``SAUCES`` lists the rows in the order of the paper's Table (Huang, Xiang & Yuan,
"Kitchen Artist"): the 20 training liquids from least to most viscous, then the 5 test
liquids from least to most viscous. The order is a fact of the paper; the numbers are
ours. Each row's ``source`` says which values come from a named source and which are
estimates; estimates were chosen inside literature ranges (``docs/physics-notes.md``)
so that ``viscosity_cp_at_10_per_s`` is non-decreasing in the paper's order within each
split, and so that the test sauces reproduce magnitudes read off the paper's figures.

Checks against the paper's stacking magnitudes (volume per length at 20 mm width: maple
0.4, sriracha 0.5, horseradish 0.62 ml/cm; 1 ml/cm = 100 mm² cross-section A):

* yield-stress bead arrested at w = 2·(3A/(4·sqrt(2·l_y)))^(2/3), l_y = tau_y/(rho·g)
  (Balmforth; Liu & Mei; PHYSICS_NOTES §3): tau_y = 8 Pa (sriracha, rho 1.10) gives
  w ≈ 19.7 mm at A = 50 mm²; tau_y = 12 Pa (horseradish, rho 1.02) gives w ≈ 19.3 mm
  at A = 62 mm².
* Newtonian puddle h = 2·l_c·sin(theta/2), l_c = sqrt(sigma/(rho·g)) (PHYSICS_NOTES §3):
  maple (sigma 0.068 N/m, rho 1.33, theta 50°) gives w = A/h ≈ 20.7 mm at A = 40 mm².

Nothing here was measured by this project. Citations name only what the cited page
itself states; everything else is marked "estimated".
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

_NAME_PATTERN = re.compile(r"^[a-z]+(_[a-z]+)*$")
_SPLITS = ("train", "test")


@dataclasses.dataclass(frozen=True)
class SauceRheology:
    """One liquid of the paper, as Herschel–Bulkley parameters plus wetting data.

    Attributes:
      name: lowercase, ``_`` for spaces, e.g. ``"soy_sauce"``.
      split: ``"train"`` or ``"test"`` (the paper's split).
      yield_stress_pa: HB yield stress tau_y, Pa (0 for Newtonian liquids).
      consistency_pa_sn: HB consistency K, Pa·s^n (the viscosity in Pa·s when n = 1).
      flow_index: HB flow index n, dimensionless (1 = Newtonian, < 1 shear-thinning).
      density_g_ml: density, g/ml.
      surface_tension_n_m: liquid–air surface tension, N/m.
      contact_angle_deg: static contact angle on a glazed ceramic / glass plate, degrees.
      thixotropy: fractional rise of tau_y and K when fully structured after rest
        (0 = none; structured values are (1 + thixotropy) times the table values).
      thixotropy_time_s: structure rebuild time at rest, s (unused when thixotropy = 0,
        kept positive so that a rate 1/time is always finite).
      batch_cv: coefficient of variation of tau_y and K from batch to batch / bottle to
        bottle, dimensionless.
      source: citations for the values, or ``"estimated: <reasoning>"``.
    """

    name: str
    split: str
    yield_stress_pa: float
    consistency_pa_sn: float
    flow_index: float
    density_g_ml: float
    surface_tension_n_m: float
    contact_angle_deg: float
    thixotropy: float
    thixotropy_time_s: float
    batch_cv: float
    source: str

    def __post_init__(self) -> None:
        where = f"SauceRheology {self.name!r}"
        if not _NAME_PATTERN.match(self.name):
            raise ValueError(f"{where}: name must be lowercase words joined by '_' (e.g. 'soy_sauce')")
        if self.split not in _SPLITS:
            raise ValueError(f"{where}: split must be one of {_SPLITS}, got {self.split!r}")
        if not self.yield_stress_pa >= 0.0:
            raise ValueError(f"{where}: yield_stress_pa must be >= 0, got {self.yield_stress_pa}")
        for field in ("consistency_pa_sn", "flow_index", "density_g_ml", "surface_tension_n_m", "thixotropy_time_s"):
            value = getattr(self, field)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"{where}: {field} must be a finite positive number, got {value}")
        if not 0.0 < self.contact_angle_deg < 180.0:
            raise ValueError(f"{where}: contact_angle_deg must lie in (0, 180), got {self.contact_angle_deg}")
        if not self.thixotropy >= 0.0:
            raise ValueError(f"{where}: thixotropy must be >= 0, got {self.thixotropy}")
        if not self.batch_cv >= 0.0:
            raise ValueError(f"{where}: batch_cv must be >= 0, got {self.batch_cv}")
        if not self.source.strip():
            raise ValueError(f"{where}: source must say where the values come from")

    def apparent_viscosity_pa_s(self, shear_rate_1_s):
        """Herschel–Bulkley apparent viscosity eta = tau_y/gamma_dot + K·gamma_dot^(n−1).

        Args:
          shear_rate_1_s: shear rate(s) gamma_dot >= 0, 1/s; scalar or array of any shape.

        Returns:
          Apparent viscosity, Pa·s, with the shape of ``shear_rate_1_s`` (a numpy scalar
          for scalar input). At gamma_dot = 0 it is ``inf`` for a yield-stress or
          shear-thinning liquid and K for a Newtonian one.

        Raises:
          ValueError: if any shear rate is negative or NaN (pass |gamma_dot|).
        """
        rate = np.asarray(shear_rate_1_s, dtype=float)
        bad = ~(rate >= 0.0)  # catches NaN as well as negative rates
        if np.any(bad):
            raise ValueError(
                f"{self.name}: shear rate must be >= 0 1/s, got {rate[bad].ravel()[0]}; pass the magnitude |gamma_dot|"
            )
        flowing = rate > 0.0
        # Double where: evaluate the power law only on a safe rate so that no divide or
        # 0**negative warning is raised, then substitute the exact limit at rest.
        safe = np.where(flowing, rate, 1.0)
        n = self.flow_index
        if self.yield_stress_pa > 0.0 or n < 1.0:
            at_rest = np.inf
        elif n == 1.0:
            at_rest = self.consistency_pa_sn
        else:  # shear-thickening power law: eta -> 0 at rest
            at_rest = 0.0
        eta = self.yield_stress_pa / safe + self.consistency_pa_sn * safe ** (n - 1.0)
        return np.where(flowing, eta, at_rest)[()]

    @property
    def viscosity_cp_at_10_per_s(self) -> float:
        """Apparent viscosity at 10 1/s, cP (mPa·s): the dataset's "viscometer reading"."""
        return float(self.apparent_viscosity_pa_s(10.0)) * 1.0e3


def sauce_row(name, split, tau_y, k, n, rho, sigma, theta, thixo, thixo_t, cv, source) -> SauceRheology:
    """One sauce of a shelf from its table columns (the order of the comment above
    :data:`SAUCES`): a world module's test sauces are written with it too."""
    return SauceRheology(
        name=name,
        split=split,
        yield_stress_pa=tau_y,
        consistency_pa_sn=k,
        flow_index=n,
        density_g_ml=rho,
        surface_tension_n_m=sigma,
        contact_angle_deg=theta,
        thixotropy=thixo,
        thixotropy_time_s=thixo_t,
        batch_cv=cv,
        source=source,
    )


# Shared wording for repeated estimates.
_ORDER = "adjusted within the range to keep the paper's viscosity order"
_NEWT_THIXO = "thixotropy 0 (Newtonian; time 1 s is a placeholder)"

# Columns: name, split, tau_y [Pa], K [Pa s^n], n, rho [g/ml], sigma [N/m],
# theta [deg], thixotropy, thixotropy_time [s], batch_cv, source.
SAUCES: tuple[SauceRheology, ...] = (
    # ---------------- train, least to most viscous (paper's Table) ----------------
    sauce_row(
        "water",
        "train",
        0.0,
        1.0e-3,
        1.0,
        0.998,
        0.072,
        25.0,
        0.0,
        1.0,
        0.02,
        "eta 1 cP: viscosity tables (foodtechsource.com 'Viscosity Values'; dollbase.org "
        "glossary 'Viscosity'); rho 998 kg/m3 and sigma 72 mN/m: PHYSICS_NOTES.md §1 "
        "(standard 20-25 C values). estimated: contact angle 25 deg (clean glass ~0 deg "
        "per astarmathsandphysics.com 'angle of contact'; a used glazed plate is less "
        "clean); batch_cv 0.02 stands for temperature drift only; " + _NEWT_THIXO + ".",
    ),
    sauce_row(
        "soy_sauce",
        "train",
        0.0,
        5.0e-3,
        1.0,
        1.17,
        0.045,
        25.0,
        0.0,
        1.0,
        0.03,
        "Kikkoman-type salty soy sauce is a low-viscosity Newtonian liquid with ~16 % salt "
        "(Schuller & Rukke 2018, Annual Transactions of the Nordic Rheology Society 26); "
        "density 1.18-1.22 g/ml (cookvio.com, non-peer-reviewed). estimated: K 5 mPa s "
        "(PHYSICS_NOTES [G] 3-6 mPa s); rho 1.17 inside PHYSICS_NOTES 1.15-1.20; sigma "
        "45 mN/m (fermented, surface-active peptides lower water's 72); theta 25 deg like "
        "water; " + _NEWT_THIXO + ".",
    ),
    sauce_row(
        "blueberry_syrup",
        "train",
        0.0,
        0.020,
        1.0,
        1.25,
        0.068,
        45.0,
        0.0,
        1.0,
        0.05,
        "estimated: a thin fruit (coffee/pancake-type) syrup of ~55 Brix, 20 cP; must lie "
        "between soy sauce and corn oil in the paper's order, so far below "
        "PHYSICS_NOTES' 0.5-10 Pa s [G] for thick syrups; rho 1.25 for ~55 Brix; sigma "
        "68 mN/m (sugar solutions are near or above water's value, flavourings lower it); "
        "theta 45 deg (sugar syrups bead more than water); " + _NEWT_THIXO + ".",
    ),
    sauce_row(
        "corn_oil",
        "train",
        0.0,
        0.030,
        1.0,
        0.92,
        0.033,
        20.0,
        0.0,
        1.0,
        0.03,
        "eta 30 cP, specific gravity 0.92 (Pro Midwest 'Fluid Viscosity Table', "
        "promidwest.com); 65 cP in the dollbase.org viscosity list; vegetable oil sigma "
        "~34 mN/m (unattributed web page, weak; PHYSICS_NOTES 32 mN/m [L]). estimated: "
        "30 cP (low end) chosen so corn oil stays below heavy cream as in the paper; "
        "theta 20 deg (oils wet glass/glaze well); " + _NEWT_THIXO + ".",
    ),
    sauce_row(
        "heavy_cream",
        "train",
        0.0,
        0.036,
        1.0,
        1.00,
        0.045,
        35.0,
        0.0,
        1.0,
        0.08,
        "cream 20 cP at 40 F, SG 1.02 (Pro Midwest 'Fluid Viscosity Table'); 35 % fat "
        "cream 36 cP at 5 C and 23 cP at 20 C ('Cream Viscosity' spreadsheet, "
        "vdocuments.net, 2014); cream 16.5 cP (foodtechsource.com table). estimated: "
        "36 cP for a refrigerated 36 % cream, treated as Newtonian (n = 1, no yield); "
        "rho 1.00 (fat lowers PHYSICS_NOTES' 1.00-1.02); sigma 45 mN/m like milk "
        "products; theta 35 deg; batch_cv 0.08 for fat % and temperature; " + _NEWT_THIXO + ".",
    ),
    sauce_row(
        "strawberry_syrup",
        "train",
        0.0,
        0.10,
        1.0,
        1.28,
        0.068,
        45.0,
        0.0,
        1.0,
        0.05,
        "estimated: 100 cP Newtonian fruit syrup, the most viscous of the six 'watery' "
        "liquids and below butter syrup in the paper's order; rho 1.28 for ~60 Brix; "
        "sigma and theta as blueberry syrup; " + _NEWT_THIXO + ".",
    ),
    sauce_row(
        "butter_syrup",
        "train",
        0.0,
        0.30,
        1.0,
        1.33,
        0.065,
        50.0,
        0.0,
        1.0,
        0.05,
        "table (pancake) syrup is corn-syrup based and typically more viscous than maple "
        "syrup (Wikipedia, 'Table syrup'). estimated: 300 cP Newtonian (twice maple's "
        "150 cP, below kefir as the paper orders it); rho 1.33 like a 66-68 Brix syrup; "
        "sigma 65 mN/m (butter flavour/emulsifier lowers it slightly); theta 50 deg; " + _NEWT_THIXO + ".",
    ),
    sauce_row(
        "kefir",
        "train",
        1.0,
        1.0,
        0.55,
        1.03,
        0.045,
        40.0,
        0.4,
        60.0,
        0.20,
        "kefir is shear-thinning, its consistency coefficient depends on milk type and "
        "incubation (Saygili, Doner, Icier & Karagozlu 2022, Food Science and Technology "
        "42); stirred yogurt, a firmer relative, has a vane yield stress 10-34 Pa (Yoon "
        "2009, Food Engineering Progress 13(1):70); yogurt yield stress varied within "
        "250 Pa over 12 batches of one brand (Ares, Paroli & Harte 2006, Journal of Food "
        "Quality 29:628). estimated: drinkable, so tau_y 1 Pa, K 1.0 Pa s^n, n 0.55 "
        "inside PHYSICS_NOTES [G] (0-3 Pa, 0.3-2, 0.4-0.7); rho 1.03 (PHYSICS_NOTES); "
        "sigma 45 mN/m (dairy); thixotropy 0.4 with 60 s rebuild (acid milk gels rebuild "
        "slowly); batch_cv 0.2 after Ares et al.",
    ),
    sauce_row(
        "orange_sauce",
        "train",
        2.0,
        2.0,
        0.60,
        1.20,
        0.060,
        55.0,
        0.2,
        20.0,
        0.12,
        "estimated: sweet Asian orange glaze = sugar syrup thickened with starch; weakly "
        "shear-thinning, small yield stress; about 1,000 cP at 10 1/s, between kefir and "
        "katsu sauce as in the paper; rho 1.20 (sugar-rich); sigma 60 mN/m; theta 55 deg; "
        "thixotropy 0.2 / 20 s (starch pastes recover fast).",
    ),
    sauce_row(
        "katsu_sauce",
        "train",
        4.0,
        3.0,
        0.50,
        1.15,
        0.050,
        50.0,
        0.2,
        20.0,
        0.12,
        "estimated: tonkatsu sauce = fruit/vegetable puree with starch and sugar, a "
        "pourable shear-thinning suspension; tau_y 4 Pa, K 3 Pa s^n, n 0.5 (~1,350 cP at "
        "10 1/s) " + _ORDER + " (between orange sauce and French dressing); rho 1.15; "
        "sigma 50 mN/m; theta 50 deg; thixotropy 0.2 / 20 s.",
    ),
    sauce_row(
        "french_sauce",
        "train",
        5.0,
        4.0,
        0.45,
        1.05,
        0.035,
        45.0,
        0.4,
        30.0,
        0.12,
        "pourable xanthan-stabilised dressings form a depletion-flocculated droplet "
        "network with a time-dependent yield stress (Parker et al. 1995, Food "
        "Hydrocolloids 9(4):333). estimated: French dressing (oil-in-water, tomato, sugar) "
        "tau_y 5 Pa, K 4 Pa s^n, n 0.45 (~1,630 cP at 10 1/s) " + _ORDER + "; rho 1.05; "
        "sigma 35 mN/m (emulsion, PHYSICS_NOTES 30-50 [G]); theta 45 deg; thixotropy "
        "0.4 / 30 s after Parker et al.",
    ),
    sauce_row(
        "fry_sauce",
        "train",
        15.0,
        5.0,
        0.40,
        1.01,
        0.035,
        55.0,
        0.5,
        30.0,
        0.15,
        "mayonnaise follows Herschel-Bulkley with K, n and tau_y set by oil and xanthan "
        "content (Ma & Barbosa-Canovas 1995, Journal of Food Engineering 25:409); "
        "mayonnaise is thixotropic (Singla, Verma, Ghoshal & Basu 2013, International "
        "Food Research Journal 20(4):2009). estimated: fry sauce (mayonnaise + ketchup) "
        "tau_y 15 Pa, between ketchup (20) and a thinned dressing, K 5 Pa s^n, n 0.4 "
        "(~2,760 cP) " + _ORDER + " (below oyster sauce, ranch and ketchup); rho 1.01 "
        "(mayonnaise 0.91-0.95 + ketchup 1.10-1.15); sigma 35 mN/m; theta 55 deg; "
        "thixotropy 0.5 / 30 s.",
    ),
    sauce_row(
        "oyster_sauce",
        "train",
        3.0,
        8.0,
        0.55,
        1.25,
        0.055,
        55.0,
        0.2,
        20.0,
        0.12,
        "oyster sauce is Herschel-Bulkley and shear-thinning; more corn flour raises K "
        "and lowers tau_y and n ('Effect of Ingredients and High Pressure Processing "
        "Technology on Oyster Sauce Qualities', Thai Science and Technology Journal, "
        "li01.tci-thaijo.org/index.php/tstj/article/view/251540). estimated: tau_y 3 Pa, "
        "K 8 Pa s^n, n 0.55 (~3,140 cP) inside PHYSICS_NOTES [G] (1-10 Pa, 1-40, "
        "0.3-0.8), " + _ORDER + "; rho 1.25 (PHYSICS_NOTES 1.2-1.3 [G]); sigma 55 mN/m; "
        "theta 55 deg; thixotropy 0.2 / 20 s (starch).",
    ),
    sauce_row(
        "ranch",
        "train",
        15.0,
        8.0,
        0.40,
        0.98,
        0.035,
        50.0,
        0.5,
        30.0,
        0.15,
        "creamy dressings such as ranch carry 0.1-0.25 % xanthan (huazi.com application "
        "note, vendor). estimated: emulsion with buttermilk, tau_y 15 Pa, K 8 Pa s^n, "
        "n 0.4 (~3,510 cP) inside PHYSICS_NOTES [G] (5-80 Pa, 2-20, 0.3-0.6), "
        + _ORDER
        + "; rho 0.98 (oil-rich emulsion); sigma 35 mN/m; theta 50 deg; "
        "thixotropy 0.5 / 30 s like other xanthan dressings (Parker et al. 1995).",
    ),
    sauce_row(
        "ketchup",
        "train",
        20.0,
        15.0,
        0.25,
        1.12,
        0.055,
        65.0,
        0.3,
        15.0,
        0.12,
        "Herschel-Bulkley fits of ketchups with and without added gums at 25-55 C: "
        "n 0.216-0.263, K 6.56-20.10 Pa s^n "
        "(Koocheki, Ghandi, Razavi, Mortazavi & Vasiljevic 2009, International Journal of "
        "Food Science and Technology 44:596); commercial ketchup 0.4 Pa s at 236 1/s "
        "(NETZSCH application note 'From the Bottle to the Plate: Flow Process of "
        "Ketchup'); ketchup is pseudoplastic (Kumbar, Ondrusikova & Nedomova 2019, "
        "Potravinarstvo 13(1), doi:10.5219/1161); structure regenerates after squeezing "
        "(Anton Paar "
        "report 'Measuring the Flow and Recovery of Ketchup with the MCR 72'). "
        "estimated: tau_y 20 Pa (PHYSICS_NOTES l_y ~ 1.8 mm; 10-35 Pa [L]), giving "
        "0.33 Pa s at 236 1/s against NETZSCH's 0.4; rho 1.12 (PHYSICS_NOTES "
        "1.10-1.15); sigma 55 mN/m; theta 65 deg; thixotropy 0.3 / 15 s.",
    ),
    sauce_row(
        "honey_bbq",
        "train",
        10.0,
        18.0,
        0.35,
        1.22,
        0.055,
        60.0,
        0.3,
        20.0,
        0.15,
        "commercial barbecue sauce is a shear-thinning fine-particle suspension described "
        "by a power law (Martinez-Padilla & Rivera-Vargas 2006, Journal of Food "
        "Engineering 72:189). estimated: tau_y 10 Pa (PHYSICS_NOTES, l_y ~ 0.9 mm [D]), "
        "K 18 Pa s^n, n 0.35 (~5,030 cP) inside PHYSICS_NOTES [G] (5-30 Pa, 3-20, "
        "0.3-0.5), " + _ORDER + " (just above ketchup); rho 1.22 (honey/sugar rich); "
        "sigma 55 mN/m; theta 60 deg; thixotropy 0.3 / 20 s.",
    ),
    sauce_row(
        "hoisin_sauce",
        "train",
        40.0,
        15.0,
        0.45,
        1.28,
        0.055,
        65.0,
        0.3,
        30.0,
        0.15,
        "estimated: hoisin = soybean paste, sugar and starch; tau_y 40 Pa inside "
        "PHYSICS_NOTES [G] 20-80 Pa, K 15 Pa s^n, n 0.45 (~8,230 cP) " + _ORDER + "; "
        "rho 1.28 (PHYSICS_NOTES 1.2-1.3 [G]); sigma 55 mN/m; theta 65 deg; thixotropy "
        "0.3 / 30 s.",
    ),
    sauce_row(
        "sour_cream",
        "train",
        30.0,
        40.0,
        0.30,
        1.01,
        0.040,
        70.0,
        0.6,
        60.0,
        0.20,
        "sour cream 15,200 cP (foodtechsource.com 'Viscosity Values'; "
        "scienceteacher.org.uk viscosity list); sour cream has a yield point (Anton Paar "
        "report 'Yield Point Determination of Dairy Products'); dairy-gel batch spread: "
        "Ares, Paroli & Harte 2006 (Journal of Food Quality 29:628). estimated: tau_y "
        "30 Pa, below PHYSICS_NOTES 50-150 [L], so that it still flows from the simulated "
        "bottle (the paper squeezed it at every fill), K 40 Pa s^n, n 0.3: eta(10 1/s) = "
        "11,000 cP and eta(1 1/s) = 70,000 cP bracket the 15,200 cP reading; rho 1.01 (PHYSICS_NOTES "
        "1.00-1.03); sigma 40 mN/m; theta 70 deg (apparent, for a paste); thixotropy "
        "0.6 / 60 s; batch_cv 0.2.",
    ),
    sauce_row(
        "char_shiu_sauce",
        "train",
        35.0,
        60.0,
        0.28,
        1.30,
        0.055,
        65.0,
        0.3,
        30.0,
        0.15,
        "estimated: char siu sauce = thick sugar/soy/fermented-bean-curd glaze, thicker "
        "than hoisin; tau_y 35 Pa, K 60 Pa s^n, n 0.28 (15,000 cP at 10 1/s, 95,000 cP at "
        "1 1/s; yield kept low enough to squeeze, as the paper did) " + _ORDER + " (between "
        "sour cream and sweet-bean sauce); rho 1.30; sigma 55 mN/m; theta 65 deg; "
        "thixotropy 0.3 / 30 s.",
    ),
    sauce_row(
        "sweet_bean_sauce",
        "train",
        40.0,
        80.0,
        0.25,
        1.30,
        0.055,
        75.0,
        0.3,
        45.0,
        0.15,
        "tianmianjiang is a thick, smooth paste of fermented wheat flour with some "
        "soybean (Wikipedia, 'Sweet bean sauce'). estimated: the thickest train sauce, "
        "tau_y 40 Pa, K 80 Pa s^n, n 0.25 (pastes are strongly shear-thinning): 18,000 cP "
        "at 10 1/s and 120,000 cP at 1 1/s, the top of the paper's 1-70,000 cP range on "
        "a low-speed viscometer; a higher yield stress or consistency would not flow "
        "from the simulated bottle at all, while the paper squeezed it; rho 1.30; sigma 55 mN/m; theta 75 deg "
        "(apparent, for a paste); thixotropy 0.3 / 45 s.",
    ),
    # ---------------- test, least to most viscous (paper's Table) ----------------
    sauce_row(
        "maple_syrup",
        "test",
        0.0,
        0.15,
        1.0,
        1.33,
        0.068,
        50.0,
        0.0,
        1.0,
        0.08,
        "maple syrup 150 cP (dollbase.org glossary 'Viscosity'; PHYSICS_NOTES [M]); "
        "legal minimum density 66 Brix, best near 67 Brix, > 68 Brix crystallises "
        "(onmaplesyrup.ca, 2013) -> rho 1.33 (PHYSICS_NOTES ~1.326 at 66 Brix [L]). "
        "estimated: Newtonian; sigma 68 mN/m; theta 50 deg derived from the paper's "
        "0.4 ml/cm at 20 mm with puddle height 2 l_c sin(theta/2) (w = 20.7 mm); "
        "batch_cv 0.08 for the 66-68 Brix spread; " + _NEWT_THIXO + ".",
    ),
    sauce_row(
        "chocolate_syrup",
        "test",
        0.0,
        3.1,
        0.90,
        1.35,
        0.060,
        55.0,
        0.05,
        10.0,
        0.08,
        "chocolate syrup 10,000 cP in a popular viscosity list (dollbase.org glossary "
        "'Viscosity'; PHYSICS_NOTES [M, weak]). estimated: cocoa-in-sugar-syrup "
        "suspension, slightly shear-thinning (n 0.9), no yield stress, K 3.1 Pa s^n "
        "(~2,460 cP at 10 1/s) kept below sriracha as the paper orders the test liquids; "
        "rho 1.35 (PHYSICS_NOTES 1.30-1.37 [G]); sigma 60 mN/m; theta 55 deg; "
        "thixotropy 0.05 / 10 s.",
    ),
    sauce_row(
        "sriracha",
        "test",
        8.0,
        12.0,
        0.32,
        1.10,
        0.050,
        60.0,
        0.3,
        15.0,
        0.15,
        "commercial chili sauces are weak gels, strongly shear-thinning, fitted by "
        "Herschel-Bulkley; the lowest-solids, starch-only sauce (weakest network) had an "
        "undetectable yield stress (Gamonpilas et al. 2011, Journal of Food Engineering "
        "105:233); hot-sauce densities 1.04-1.11 g/ml (Chavez Ugalde, UDLAP thesis ch. 7, "
        "Mexican hot sauces). estimated: tau_y 8 Pa from the paper's 0.5 ml/cm at 20 mm "
        "(arrested bead: w = 19.7 mm); K 12 Pa s^n, n 0.32 (~3,310 cP) above chocolate "
        "syrup; rho 1.10; sigma 50 mN/m; theta 60 deg; thixotropy 0.3 / 15 s (xanthan).",
    ),
    sauce_row(
        "honey_mustard",
        "test",
        10.0,
        15.0,
        0.38,
        1.15,
        0.040,
        60.0,
        0.4,
        30.0,
        0.15,
        "commercial mustards are pseudoplastic with a yield stress, thixotropy and "
        "dominant elasticity (Juszczak, Witczak, Fortuna & Banys 2004, Journal of Food "
        "Engineering 63:209); squeezing-flow tests of mustards reproduce to ~10 % "
        "(Suwonsichon & Peleg 1999, Journal of Food Engineering 39:217). estimated: honey "
        "(and often mayonnaise) dilutes the mustard paste, so tau_y 10 Pa, below mustard's "
        "20-60 Pa [L]; K 15 Pa s^n, n 0.38 (~4,600 cP) between sriracha and horseradish "
        "as in the paper; rho 1.15; sigma 40 mN/m; theta 60 deg; thixotropy 0.4 / 30 s.",
    ),
    sauce_row(
        "horseradish_sauce",
        "test",
        12.0,
        25.0,
        0.35,
        1.02,
        0.035,
        65.0,
        0.5,
        30.0,
        0.15,
        "estimated: creamy horseradish sauce = grated root in a mayonnaise / sour-cream "
        "base; tau_y 12 Pa from the paper's 0.62 ml/cm at 20 mm (arrested bead: "
        "w = 19.3 mm), lower than mayonnaise's 30-100 Pa [L] because the sauce is "
        "thinned; K 25 Pa s^n, n 0.35 (~6,800 cP), the most viscous test liquid as in the "
        "paper (slowest flow, ~0.5 ml/s peak); rho 1.02 (emulsion); sigma 35 mN/m; "
        "theta 65 deg; thixotropy 0.5 / 30 s (emulsion).",
    ),
)

TRAIN_SAUCES: tuple[SauceRheology, ...] = tuple(s for s in SAUCES if s.split == "train")
TEST_SAUCES: tuple[SauceRheology, ...] = tuple(s for s in SAUCES if s.split == "test")
# The six most watery train liquids, which do not hold a shape: no stacking data
# (paper §IV-A.3).
WATERY_SAUCES: tuple[str, ...] = tuple(s.name for s in TRAIN_SAUCES[:6])

_BY_NAME: dict[str, SauceRheology] = {s.name: s for s in SAUCES}


def sauce(name: str) -> SauceRheology:
    """The table row of the liquid called ``name`` (lowercase, ``_`` for spaces).

    Raises:
      KeyError: if ``name`` is not one of the 25 liquids; the message lists them.
    """
    try:
        return _BY_NAME[name]
    except KeyError:
        known = ", ".join(_BY_NAME)
        raise KeyError(f"unknown sauce {name!r}; known sauces (lowercase, '_' for spaces): {known}") from None
