"""The stacking block against its limiting laws, its inverse, its gradients and jit."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ka.curves import STACKING_WIDTHS_MM
from physics.bead import (
    DEFAULT_SMOOTHNESS,
    DEFAULT_SPREAD_PREFACTOR,
    G_M_S2,
    SURFACE_TENSION_N_M,
    BeadCell,
    area_for_width_mm2,
    bead_cell_physical,
    init_bead_cell,
    volume_per_length_ml_cm,
    width_mm_for,
)
from physics.params import Liquid, bounds_of

# Rounding only: float64 sums and logs of a few terms.
EXACT = 1e-10
# Central differences in float64 with a step of 1e-5 of the value (of 1 for raw values):
# truncation ~(1e-5)² = 1e-10 relative, far below FD_RTOL. Rounding of the loss L is
# separate: ~FD_ROUNDING_ULPS ulps of L over the step, which matters where the step is
# tiny (tau_y = 1e-3 Pa: h = 1e-8 Pa) and is added as an absolute tolerance.
FD_RTOL = 1e-6
FD_STEP = 1e-5
FD_ROUNDING_ULPS = 100.0
# The inverse: 60 halvings of a log bracket of ln(400) leave ~5e-18; what remains is the
# float64 rounding of log A (the brief's requirement is 1e-4 mm).
ROUND_TRIP_MM = 1e-4
# float32: the smooth max rounds p log A (|p log A| up to ~100) to ~1e-5, so log A and, as
# the log-log slope is >= 1, log w are good to a few 1e-6 (worst seen over the 31400 random
# cases: 2.7e-6); relative, so ~4e-4 mm at 40 mm.
ROUND_TRIP_F32_RTOL = 1e-5


@pytest.fixture(autouse=True)
def _float64():
    with jax.enable_x64(True):
        yield


def _liquid(
    yield_stress_pa=0.0, consistency_pa_sn=1.0, flow_index=1.0, density_g_ml=1.1, wetting_height_mm=1.0, fill_ml=300.0
) -> Liquid:
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return Liquid(
        yield_stress_pa=f(yield_stress_pa),
        consistency_pa_sn=f(consistency_pa_sn),
        flow_index=f(flow_index),
        density_g_ml=f(density_g_ml),
        fill_ml=f(fill_ml),
        wetting_height_mm=f(wetting_height_mm),
    )


def _cell(**physical) -> BeadCell:
    """A float64 raw cell with the given physical values (defaults otherwise)."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.float64), init_bead_cell(**physical))


def _widths() -> jax.Array:
    return jnp.asarray(STACKING_WIDTHS_MM, dtype=jnp.float64)


def _balmforth_mm2(liquid: Liquid, width_mm) -> np.ndarray:
    """Arrested yield-stress bead, A_y = (4 sqrt(2 l_y) / 3) (w/2)^(3/2), mm²."""
    l_y_mm = float(liquid.yield_stress_pa) / (float(liquid.density_g_ml) * 1000.0 * G_M_S2) * 1e3
    return 4.0 * np.sqrt(2.0 * l_y_mm) / 3.0 * (np.asarray(width_mm) / 2.0) ** 1.5


def _huppert_width_mm(liquid: Liquid, area_mm2, read_time_s, c=DEFAULT_SPREAD_PREFACTOR):
    """Forward power-law gravity current, w = 2c (rho g/K)^(1/(2n+3)) (A/2)^((n+2)/(2n+3))
    t^(n/(2n+3)), in SI, returned in mm."""
    n = float(liquid.flow_index)
    rho_g = float(liquid.density_g_ml) * 1000.0 * G_M_S2
    k = float(liquid.consistency_pa_sn)
    a = np.asarray(area_mm2) * 1e-6
    w = (
        2.0
        * c
        * (rho_g / k) ** (1 / (2 * n + 3))
        * (a / 2.0) ** ((n + 2) / (2 * n + 3))
        * read_time_s ** (n / (2 * n + 3))
    )
    return w * 1e3


def _round_cap_factor(area_mm2, width_mm, p=DEFAULT_SMOOTHNESS):
    """The smooth min with the round thread, A -> A (1 + (A / (pi w²/4))^p)^(-1/p)."""
    ratio = np.asarray(area_mm2) / (math.pi * np.asarray(width_mm) ** 2 / 4.0)
    return (1.0 + ratio**p) ** (-1.0 / p)


def test_pure_yield_limit_is_balmforth():
    # Fully wetting (h_c -> 0) and nearly inviscid (K = 1e-9: A_v ~ 3e-3 mm² at 20 mm,
    # 1e-4 of A_y): only the arrest law and the round-thread cap are left.
    liquid = _liquid(yield_stress_pa=10.0, consistency_pa_sn=1e-9, flow_index=0.5, wetting_height_mm=1e-9)
    w = _widths()
    area = np.asarray(area_for_width_mm2(_cell(), liquid, w))
    a_y = _balmforth_mm2(liquid, w)
    # The other regimes' smooth-max excess is (1 + (A_v/A_y)^4)^(1/4) - 1 < 1e-16; what is
    # left is the cap, exactly.
    np.testing.assert_allclose(area, a_y * _round_cap_factor(a_y, w), rtol=EXACT)
    # Against Balmforth alone: l_y = 0.93 mm, so A_y / A_round = 0.849 sqrt(l_y / w) is 0.37
    # at 5 mm and the cap takes (1 + 0.37^4)^(-1/4) - 1 = -0.44 % there (-0.03 % at 20 mm).
    round_cap_deficit = 0.005
    np.testing.assert_allclose(area, a_y, rtol=round_cap_deficit)
    assert np.all(area < a_y)


def test_yield_exponent_one_is_a_flat_topped_plateau():
    # s = 1: A_y = C l_y (w/2), a bead of mean height A/w = C l_y / 2 whatever its width; the
    # regimes as in the Balmforth limit above, widths where the round-thread cap is far
    # (A_y / A_round = 2 C l_y / (pi w) < 0.08 from 10 mm on).
    liquid = _liquid(yield_stress_pa=5.0, consistency_pa_sn=1e-9, flow_index=0.5, wetting_height_mm=1e-9)
    w = jnp.asarray([10.0, 15.0, 20.0, 30.0], dtype=jnp.float64)
    area = np.asarray(area_for_width_mm2(_cell(yield_exponent=1.0, yield_prefactor=2.0), liquid, w))
    l_y_mm = 5.0 / (1.1 * 1000.0 * G_M_S2) * 1e3
    np.testing.assert_allclose(area / np.asarray(w), 2.0 * l_y_mm / 2.0, rtol=1e-4)
    # ... and the defaults are Liu & Mei's (the Balmforth limit): 3/2 and 4 sqrt(2) / 3.
    default = bead_cell_physical(init_bead_cell())
    assert float(default.yield_exponent) == pytest.approx(1.5, rel=1e-6)
    assert float(default.yield_prefactor) == pytest.approx(4.0 * math.sqrt(2.0) / 3.0, rel=1e-6)


def test_the_yield_shape_is_recovered_from_stacking_curves():
    """Stacking curves of five yield-stress sauces made with s = 1.2, C = 3: fitting the
    two shared constants from Liu & Mei's gives them back (the rest of the cell fixed)."""
    sauces = [
        _liquid(yield_stress_pa=t, consistency_pa_sn=k, flow_index=n, wetting_height_mm=1.0)
        for t, k, n in ((5.0, 2.0, 0.5), (15.0, 5.0, 0.4), (30.0, 20.0, 0.3), (60.0, 10.0, 0.5), (120.0, 30.0, 0.35))
    ]
    liquids = jax.tree.map(lambda *xs: jnp.stack(xs)[:, None], *sauces)
    truth = volume_per_length_ml_cm(_cell(yield_exponent=1.2, yield_prefactor=3.0), liquids, _widths())

    def loss(shape, rest):
        cell = rest.replace(yield_exponent=shape[0], yield_prefactor=shape[1])
        return jnp.mean((jnp.log(volume_per_length_ml_cm(cell, liquids, _widths())) - jnp.log(truth)) ** 2)

    rest = _cell()
    shape = jnp.stack([rest.yield_exponent, rest.yield_prefactor])
    grad = jax.jit(jax.grad(loss))
    for _ in range(400):  # plain gradient descent on the two raw values
        shape = shape - 2.0 * grad(shape, rest)
    got = bead_cell_physical(rest.replace(yield_exponent=shape[0], yield_prefactor=shape[1]))
    assert float(got.yield_exponent) == pytest.approx(1.2, abs=0.01)
    assert float(got.yield_prefactor) == pytest.approx(3.0, rel=0.03)


def _circular_cap_mm2(width_mm, theta_rad):
    """A circular segment standing on a chord ``width_mm`` with contact angle theta:
    radius R = w / (2 sin theta), area R² (theta - sin theta cos theta), mm²."""
    r = np.asarray(width_mm) / (2.0 * np.sin(theta_rad))
    return r**2 * (theta_rad - np.sin(theta_rad) * np.cos(theta_rad))


def _smooth_min(*areas, p=DEFAULT_SMOOTHNESS):
    return sum(np.asarray(a) ** -p for a in areas) ** (-1.0 / p)


def test_pure_capillary_limit_is_cap_then_puddle():
    # tau_y = 1e-6 Pa (A_y ~ 0.02 mm² at 20 mm) and K = 1e-9 (A_v ~ 3e-3 mm²): capillarity.
    h_c_mm, rho = 1.0, 1.1
    liquid = _liquid(yield_stress_pa=1e-6, consistency_pa_sn=1e-9, density_g_ml=rho, wetting_height_mm=h_c_mm)
    # The contact angle behind the puddle height: h_c = 2 l_c sin(theta/2).
    l_c_mm = math.sqrt(SURFACE_TENSION_N_M / (rho * 1000.0 * G_M_S2)) * 1e3
    theta = 2.0 * math.asin(h_c_mm / (2.0 * l_c_mm))
    w = jnp.asarray(np.geomspace(0.5, 150.0, 25))
    area = np.asarray(area_for_width_mm2(_cell(), liquid, w))
    # The other regimes' smooth-max excess is < 1e-12 relative: the capillary shapes and
    # the round-thread cap, exactly.
    expected = _smooth_min(h_c_mm * np.asarray(w), _circular_cap_mm2(w, theta), math.pi * np.asarray(w) ** 2 / 4.0)
    np.testing.assert_allclose(area, expected, rtol=1e-9)
    # Narrow: the circular cap (A ~ w², 2 % of the smooth min left at 0.5 mm, where the
    # puddle needs 12x the cap's area and the round thread 9.6x); wide: the puddle, linear
    # through zero (the cap needs 12x the puddle's area at 150 mm).
    np.testing.assert_allclose(area[0], _circular_cap_mm2(0.5, theta), rtol=0.02)
    np.testing.assert_allclose(area[-1], h_c_mm * 150.0, rtol=1e-3)
    slope = np.diff(np.log(area)) / np.diff(np.log(np.asarray(w)))
    assert 1.0 <= slope.min() and slope.max() <= 2.0 and slope[0] > 1.95 and slope[-1] < 1.01
    # Exactly no yield stress and no viscosity (outside the raw ranges; the double where):
    # the same capillary area.
    bare = _liquid(yield_stress_pa=0.0, consistency_pa_sn=0.0, density_g_ml=rho, wetting_height_mm=h_c_mm)
    np.testing.assert_allclose(area_for_width_mm2(_cell(), bare, w), expected, rtol=1e-9)


@pytest.mark.parametrize("flow_index", [0.35, 0.6, 1.0])
def test_viscous_limit_is_huppert(flow_index):
    # No yield stress (exactly 0: the double where), fully wetting: gravity spreading only.
    liquid = _liquid(
        yield_stress_pa=0.0, consistency_pa_sn=2.0, flow_index=flow_index, density_g_ml=1.2, wetting_height_mm=1e-9
    )
    area_mm2 = jnp.asarray([2.0, 5.0, 10.0])
    # The round-thread cap: A_v / A_round <= 0.13 here (widths 4.5-22 mm), so the area is
    # off by (1 + 0.13^4)^(-1/4) - 1 > -6e-5 and the width by ~0.6 of that (w ~ A^0.6).
    round_cap_deficit = 1e-4
    for read_time_s in (10.0, 30.0, 120.0):
        width = np.asarray(width_mm_for(_cell(read_time_s=read_time_s), liquid, area_mm2 / 100.0))
        np.testing.assert_allclose(width, _huppert_width_mm(liquid, area_mm2, read_time_s), rtol=round_cap_deficit)
    # Doubling the read time widens the bead by 2^(n/(2n+3)).
    w1, w2 = (np.asarray(width_mm_for(_cell(read_time_s=t), liquid, area_mm2 / 100.0)) for t in (20.0, 40.0))
    np.testing.assert_allclose(w2 / w1, 2.0 ** (flow_index / (2 * flow_index + 3)), rtol=round_cap_deficit)


def _random_liquids(rng: np.random.Generator, count: int) -> Liquid:
    """Liquids drawn over the model's ranges (log-uniform where the range is), shape [count, 1]."""

    def draw(b):
        if b.log:
            return np.exp(rng.uniform(np.log(b.lo), np.log(b.hi), (count, 1)))
        return rng.uniform(b.lo, b.hi, (count, 1))

    return _liquid(
        **{name: draw(b) for name, b in bounds_of(Liquid).items()}, fill_ml=rng.uniform(10.0, 500.0, (count, 1))
    )


def _random_cells(rng: np.random.Generator, count: int) -> BeadCell:
    """Raw cells over the whole range of each constant, shape [count, 1]."""
    return BeadCell(*(jnp.asarray(rng.uniform(-6.0, 6.0, (count, 1))) for _ in dataclasses.fields(BeadCell)))


def _random_draw() -> tuple[BeadCell, Liquid, jax.Array]:
    """200 random sauces, each with a random cell, and widths 1..40 mm every 0.25 mm."""
    rng = np.random.default_rng(0)
    return _random_cells(rng, 200), _random_liquids(rng, 200), jnp.linspace(1.0, 40.0, 157)


def test_monotone_in_width_and_yield_stress():
    cells, liquids, w = _random_draw()
    lam = np.asarray(volume_per_length_ml_cm(cells, liquids, w))
    assert lam.shape == (200, 157) and np.all(np.isfinite(lam))
    assert np.all(np.diff(lam, axis=1) > 0.0)
    # A larger yield stress needs at least as much volume; strictly more wherever the arrest
    # regime carries weight: A_y >= 10 % of the need (a smooth-max weight >= 1e-8 at p <= 8)
    # and the need well below the round-thread cap pi w²/4 (which would otherwise hold it).
    stiffer = liquids.replace(yield_stress_pa=2.0 * liquids.yield_stress_pa)
    lam2 = np.asarray(volume_per_length_ml_cm(cells, stiffer, w))
    assert np.all(lam2 >= lam)
    l_y_mm = np.asarray(liquids.yield_stress_pa / (liquids.density_g_ml * 1000.0 * G_M_S2)) * 1e3
    const = bead_cell_physical(cells)
    s, c = np.asarray(const.yield_exponent), np.asarray(const.yield_prefactor)
    a_y = c * l_y_mm ** (2.0 - s) * (np.asarray(w) / 2.0) ** s
    area = 100.0 * lam
    matters = (a_y >= 0.1 * area) & (area <= 0.5 * math.pi * np.asarray(w) ** 2 / 4.0)
    assert matters.mean() > 0.2  # the draw does exercise the yield regime
    assert np.all(lam2[matters] > lam[matters])


def test_inverse_round_trip():
    cells, liquids, w = _random_draw()
    back = width_mm_for(cells, liquids, volume_per_length_ml_cm(cells, liquids, w))
    np.testing.assert_allclose(back, np.broadcast_to(w, back.shape), atol=ROUND_TRIP_MM)
    with jax.enable_x64(False):
        liquids32 = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.float32), liquids)
        cells32 = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.float32), cells)
        w32 = jnp.asarray(w, dtype=jnp.float32)
        back32 = width_mm_for(cells32, liquids32, volume_per_length_ml_cm(cells32, liquids32, w32))
        assert back32.dtype == jnp.float32
        np.testing.assert_allclose(back32, np.broadcast_to(w, back32.shape), rtol=ROUND_TRIP_F32_RTOL)


def test_inverse_saturates_at_the_bracket():
    cell, liquid = _cell(), _liquid(yield_stress_pa=10.0, consistency_pa_sn=5.0, flow_index=0.4)
    lam_lo, lam_hi = volume_per_length_ml_cm(cell, liquid, jnp.asarray([2.0, 50.0]))
    w = width_mm_for(cell, liquid, jnp.stack([0.5 * lam_lo, 2.0 * lam_hi]), lo_mm=2.0, hi_mm=50.0)
    np.testing.assert_allclose(w, [2.0, 50.0], rtol=EXACT)
    # Saturated, the width does not move with the volume.
    grad = jax.grad(lambda v: width_mm_for(cell, liquid, v, lo_mm=2.0, hi_mm=50.0))(2.0 * lam_hi)
    assert float(grad) == 0.0


def test_inverse_rejects_an_empty_bracket():
    with pytest.raises(ValueError, match=r"bracket \[20.0, 5.0\] mm is empty; pass 0 < lo_mm < hi_mm"):
        width_mm_for(_cell(), _liquid(), 0.3, lo_mm=20.0, hi_mm=5.0)


# Sauces of the gradient checks: yield at the model's floor, a sriracha-like HB sauce, a
# Newtonian syrup (n = 1 and tau_y = 0 exactly), and a liquid with neither yield stress nor
# consistency (0 exactly, outside the raw ranges: the double where keeps the gradient
# finite, 0 by convention).
GRAD_LIQUIDS = {
    "tau_y_1e-3": dict(
        yield_stress_pa=1e-3, consistency_pa_sn=0.5, flow_index=0.7, density_g_ml=1.05, wetting_height_mm=0.8
    ),
    "sriracha": dict(
        yield_stress_pa=8.0, consistency_pa_sn=5.0, flow_index=0.4, density_g_ml=1.1, wetting_height_mm=1.5
    ),
    "maple": dict(
        yield_stress_pa=0.0, consistency_pa_sn=0.15, flow_index=1.0, density_g_ml=1.33, wetting_height_mm=2.0
    ),
    "bare": dict(yield_stress_pa=0.0, consistency_pa_sn=0.0, flow_index=0.8, density_g_ml=1.0, wetting_height_mm=1.0),
}


def _grad_liquids() -> Liquid:
    """The sauces of :data:`GRAD_LIQUIDS` as one batch, fields shape [4, 1]."""
    sauces = [_liquid(**v) for v in GRAD_LIQUIDS.values()]
    return jax.tree.map(lambda *xs: jnp.stack(xs)[:, None], *sauces)


def _check_gradients(losses, args: tuple, raw: tuple[bool, ...]):
    """``jax.grad`` of ``sum(losses(*args))`` against central differences, leaf by leaf.

    ``losses`` returns one loss per sauce, shape [B]. An element in row j of a leaf with a
    leading batch axis only moves loss j, and is checked on it (so that the rounding
    tolerance is that of its own loss); scalar leaves (the shared cell) on the total.
    Steps are relative to the value (physical leaves) or to 1 (``raw`` arguments).
    """
    f = jax.jit(losses)
    grads = jax.grad(lambda *a: jnp.sum(f(*a)), argnums=tuple(range(len(args))))(*args)
    flat, treedef = jax.tree.flatten(args)
    is_raw = [r for arg, r in zip(args, raw) for _ in jax.tree.leaves(arg)]
    base = np.abs(np.asarray(f(*args)))
    for i, (leaf, g, r) in enumerate(zip(flat, jax.tree.leaves(grads), is_raw)):
        leaf, g = np.asarray(leaf), np.asarray(g)
        assert np.all(np.isfinite(g)), f"leaf {i}: gradient {g}"
        for idx in np.ndindex(leaf.shape):
            x = float(leaf[idx])
            if x == 0.0 and not r:
                # tau_y = 0 or K = 0 (or the unused fill): the edge of the domain, where a
                # central difference would step below 0; the derivative is 0 by convention.
                assert float(g[idx]) == 0.0, f"leaf {i} {idx}"
                continue
            h = FD_STEP * (max(abs(x), 1.0) if r else max(abs(x), 1e-3))

            def at(v, i=i, leaf=leaf, idx=idx):
                new = list(flat)
                new[i] = jnp.asarray(leaf.copy()).at[idx].set(v)
                return np.asarray(f(*jax.tree.unflatten(treedef, new)))

            row = idx[0] if leaf.ndim else slice(None)
            fd = float(np.sum((at(x + h) - at(x - h))[row]) / (2.0 * h))
            rounding = FD_ROUNDING_ULPS * np.finfo(np.float64).eps * float(np.sum(base[row])) / h
            np.testing.assert_allclose(float(g[idx]), fd, rtol=FD_RTOL, atol=rounding, err_msg=f"leaf {i} {idx}")
    return grads


def _curve_losses(cell, liquids):
    """A fitting loss on the 10-width stacking curve per sauce, against a made-up measured
    curve, shape [B]."""
    measured = 0.03 * _widths() ** 0.9
    lam = volume_per_length_ml_cm(cell, liquids, _widths())
    return jnp.sum((jnp.log(lam) - jnp.log(measured)) ** 2, axis=-1)


def test_gradients_match_finite_differences():
    cell = jax.tree.map(lambda x: x + 0.3, _cell())  # away from the defaults' round numbers
    _, g_liquid = _check_gradients(_curve_losses, (cell, _grad_liquids()), raw=(True, False))
    assert np.all(np.asarray(g_liquid.fill_ml) == 0.0)  # the bead does not know the fill


def test_inverse_gradients_match_finite_differences():
    def losses(cell, liquids, lam):
        return jnp.sum(width_mm_for(cell, liquids, lam) ** 2, axis=-1)

    lam = jnp.tile(jnp.asarray([0.1, 0.3, 0.6]), (len(GRAD_LIQUIDS), 1))
    _check_gradients(losses, (_cell(), _grad_liquids(), lam), raw=(True, False, False))


def test_jit_compiles_once():
    traces = []

    @jax.jit
    def curve_and_inverse(cell, liquid, widths):
        traces.append(1)
        lam = volume_per_length_ml_cm(cell, liquid, widths)
        return lam, width_mm_for(cell, liquid, lam)

    for k in range(3):
        liquid = _liquid(yield_stress_pa=5.0 + k, consistency_pa_sn=2.0 + k, flow_index=0.5)
        cell = jax.tree.map(lambda x, k=k: x + 0.1 * k, _cell())
        lam, w = curve_and_inverse(cell, liquid, _widths() + k)
        np.testing.assert_allclose(w, _widths() + k, atol=ROUND_TRIP_MM)
    assert len(traces) == 1


def test_vmap_over_liquids_equals_single_calls():
    names = list(GRAD_LIQUIDS)
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *[_liquid(**GRAD_LIQUIDS[n]) for n in names])
    cell, w = _cell(), _widths()
    curves = jax.vmap(volume_per_length_ml_cm, in_axes=(None, 0, None))(cell, batch, w)
    widths = jax.vmap(width_mm_for, in_axes=(None, 0, 0))(cell, batch, curves)
    assert curves.shape == (len(names), 10) and widths.shape == (len(names), 10)
    for i, n in enumerate(names):
        liquid = _liquid(**GRAD_LIQUIDS[n])
        single = volume_per_length_ml_cm(cell, liquid, w)
        np.testing.assert_allclose(curves[i], single, rtol=EXACT)
        np.testing.assert_allclose(widths[i], width_mm_for(cell, liquid, single), rtol=EXACT)
    # Plain broadcasting ([B, 1] liquids against [10] widths) gives the same curves.
    column = jax.tree.map(lambda x: x[:, None], batch)
    np.testing.assert_allclose(volume_per_length_ml_cm(cell, column, w), curves, rtol=EXACT)


@pytest.mark.parametrize(
    ("liquid", "paper_ml_cm"),
    # The paper's stacking curves at 20 mm. The rheology is a guess inside PHYSICS_NOTES §1
    # (maple: K 0.15 Pa·s, rho 1.33; sriracha: tau_y 8 Pa; horseradish: tau_y 12 Pa,
    # rho 1.02) with puddle heights of 2 / 1.5 / 1.5 mm [G].
    [
        (
            dict(yield_stress_pa=0.0, consistency_pa_sn=0.15, flow_index=1.0, density_g_ml=1.33, wetting_height_mm=2.0),
            0.4,
        ),
        (
            dict(yield_stress_pa=8.0, consistency_pa_sn=5.0, flow_index=0.4, density_g_ml=1.1, wetting_height_mm=1.5),
            0.5,
        ),
        (
            dict(yield_stress_pa=12.0, consistency_pa_sn=8.0, flow_index=0.4, density_g_ml=1.02, wetting_height_mm=1.5),
            0.62,
        ),
    ],
)
def test_magnitudes_at_20_mm(liquid, paper_ml_cm):
    # Untrained defaults against a guessed rheology: agreement to 15 % is what the law can
    # promise before fitting (the arrest law alone gives 0.51 / 0.65 for the yield sauces).
    assert STACKING_WIDTHS_MM[-1] == 20.0
    lam = float(volume_per_length_ml_cm(_cell(), _liquid(**liquid), _widths())[-1])
    assert lam == pytest.approx(paper_ml_cm, rel=0.15)
