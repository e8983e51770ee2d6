"""The squeeze → flow block against analytic limits, conservation and its gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE, SqueezeProfile
from physics import nozzle
from physics.params import Liquid, geometry_of

R, L = 1.6e-3, 0.02
GEOM = geometry_of(DEFAULT_BOTTLE, DEFAULT_SQUEEZE)
CELL = nozzle.init_nozzle_cell()


def liquid(tau=1e-3, k=0.15, n=1.0, rho=1.33, fill=400.0) -> Liquid:
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return Liquid(f(tau), f(k), f(n), f(rho), f(fill), f(2.0))


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def test_newtonian_limit_is_hagen_poiseuille():
    dp, mu = 5000.0, 0.15
    q = nozzle.hb_tube_flow_m3_s(dp, R, L, 0.0, mu, 1.0)
    assert float(q) == pytest.approx(np.pi * R**4 * dp / (8 * mu * L), rel=1e-12)


def test_bingham_limit_is_buckingham_reiner():
    dp, mu, tau = 5000.0, 0.5, 20.0
    tau_w = dp * R / (2 * L)
    phi = tau / tau_w
    expected = np.pi * R**4 * dp / (8 * mu * L) * (1 - 4 / 3 * phi + phi**4 / 3)
    assert float(nozzle.hb_tube_flow_m3_s(dp, R, L, tau, mu, 1.0)) == pytest.approx(expected, rel=1e-12)


def test_power_law_limit():
    dp, k, n = 8000.0, 10.0, 0.4
    tau_w = dp * R / (2 * L)
    expected = n * np.pi * R**3 / (3 * n + 1) * (tau_w / k) ** (1 / n)
    assert float(nozzle.hb_tube_flow_m3_s(dp, R, L, 0.0, k, n)) == pytest.approx(expected, rel=1e-10)


def test_no_flow_below_the_yield_pressure():
    tau = 15.0
    threshold = 2 * tau * L / R
    assert float(nozzle.hb_tube_flow_m3_s(0.999 * threshold, R, L, tau, 10.0, 0.4)) == 0.0
    assert float(nozzle.hb_tube_flow_m3_s(1.01 * threshold, R, L, tau, 10.0, 0.4)) > 0.0
    # In the squeeze: a gentle profile never reaches it, so nothing flows.
    gentle = geometry_of(DEFAULT_BOTTLE, SqueezeProfile((0.0, 2.0, 17.0), (64.0, 62.0, 61.5)))
    out = nozzle.simulate_flow(
        CELL, liquid(tau=100.0, k=20.0, n=0.4), gentle, jnp.asarray(nozzle.command_on_grid(gentle))
    )
    assert float(out["dispensed_ml"][-1]) == 0.0


def test_a_thin_strongly_shear_thinning_estimate_stays_finite_in_float32():
    # One fit's encoder read held-out water as K 1.4e-3 Pa·s^n, n 0.20, tau_y 0.013 Pa.
    # Multiplied out in float32, the law's factors (K^(1/n), tau_w³, x^(1+1/n)) under- and
    # overflowed, its gradient was -inf or NaN just above the yield pressure, and the
    # squeeze's implicit step turned the whole curve NaN.
    with jax.enable_x64(False):
        tau, k, n, length = np.float32(0.0129), np.float32(1.45e-3), np.float32(0.202), np.float32(0.0232)
        onset_pa = 2.0 * tau * length / np.float32(R)
        dp = jnp.asarray(onset_pa * np.array([1.00001, 1.001, 1.1, 2.0, 10.0, 1e3, 1e4]), jnp.float32)
        law = jax.vmap(jax.value_and_grad(lambda p: nozzle.hb_tube_flow_m3_s(p, np.float32(R), length, tau, k, n)))
        q, dq_dp = (np.asarray(a) for a in law(dp))
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(dq_dp))
        assert np.all(np.diff(q) > 0) and np.all(dq_dp >= 0)
        f32 = lambda v: jnp.asarray(v, dtype=jnp.float32)  # noqa: E731
        thin = Liquid(f32(tau), f32(k), f32(n), f32(0.88), f32(170.0), f32(2.0))
        cell = nozzle.init_nozzle_cell(nozzle_length_m=float(length), gripper_lag_s=0.0065)
        out = nozzle.simulate_flow(cell, thin, GEOM, jnp.asarray(nozzle.command_on_grid(GEOM), jnp.float32))
        assert out["flow_ml_s"].dtype == jnp.float32
        assert all(np.all(np.isfinite(np.asarray(v))) for v in out.values())


def squeeze_supply_ml(cell: nozzle.NozzleCell, cmd: jnp.ndarray) -> float:
    """The volume the fingers take from the bottle over the profile ``cmd``, ml: from its
    first separation to its narrowest."""
    c = nozzle.nozzle_cell_physical(cell)
    squeezed = lambda d: nozzle.squeezed_volume_m3(d, GEOM.radius_m, c.squeezed_length_m, c.spread_m_m, c.wall_mm)  # noqa: E731
    return float(squeezed(float(np.min(cmd))) - squeezed(float(cmd[0]))) * 1e6


def test_a_steep_law_just_past_a_stop_dispenses_no_more_than_the_squeeze_in_float32():
    """One ensemble member read a held-out thin syrup as K 3.7e-3 Pa·s^n, n 0.19: a few Pa of
    drive past a stop make the law's flow ~1e5 m³/s for one step, and the implicit step's
    q + dq/dp·dp cancelled in float32 to a 12,000 ml/s spike that dispensed 240 ml in 20 ms
    (the bottle squeezes ~20 ml in all). The step's outflow is now bounded by what the squeeze
    supplies plus what the air pocket holds above the stop (mass balance). Earlier tries: the
    weighted mean of q and the squeeze's supply (commit 9a9436f) kept the outflow within the
    squeeze but its gradient overflowed in fits; a kinetic (Bernoulli) loss in series bounded
    the flow (commit 84635e3) but drew the held-out lines further off (docs/model.md)."""
    with jax.enable_x64(False):
        f32 = lambda v: jnp.asarray(v, dtype=jnp.float32)  # noqa: E731
        syrup = Liquid(f32(0.00275), f32(0.00368), f32(0.191), f32(1.47), f32(410.9), f32(2.0))
        cell = nozzle.init_nozzle_cell(nozzle_length_m=0.012, gripper_lag_s=0.03)
        cmd = jnp.asarray(nozzle.command_on_grid(GEOM), jnp.float32)
        out = {k: np.asarray(v) for k, v in nozzle.simulate_flow(cell, syrup, GEOM, cmd).items()}
        supply_ml = squeeze_supply_ml(cell, cmd)
        assert 0.0 < out["dispensed_ml"][-1] <= 1.05 * supply_ml
        assert np.max(out["flow_ml_s"]) < 30.0
        assert np.all(np.abs(np.diff(out["air_ml"])) < 5.0)  # no step empties the bottle into the air


def test_no_estimate_in_the_parameter_box_dispenses_more_than_the_bottle_gives_in_float32():
    """Thin, strongly shear-thinning estimates (the corner of the parameter box a fit's starts
    and its encoder can visit) with nozzles from short to long: before the step's outflow was
    bounded, about one in twenty-five of these dispensed thousands of ml/s (up to 7e11)."""
    rng = np.random.default_rng(0)
    count = 48
    draw = lambda lo, hi: 10 ** rng.uniform(np.log10(lo), np.log10(hi), count)  # noqa: E731
    tau, k, length = draw(1e-3, 10.0), draw(2e-4, 2e-2), draw(1e-3, 2e-2)
    n, rho, fill = rng.uniform(0.15, 0.35, count), rng.uniform(0.85, 1.5, count), rng.uniform(130.0, 500.0, count)
    raw_length = np.array([float(nozzle.init_nozzle_cell(nozzle_length_m=float(v)).nozzle_length) for v in length])
    with jax.enable_x64(False):
        cmd = jnp.asarray(nozzle.command_on_grid(GEOM), jnp.float32)

        def squeeze(t, kk, nn, r, f, raw):
            cell = nozzle.init_nozzle_cell().replace(nozzle_length=raw)
            out = nozzle.simulate_flow(cell, Liquid(t, kk, nn, r, f, jnp.float32(2.0)), GEOM, cmd)
            return out["dispensed_ml"][-1], jnp.max(out["flow_ml_s"])

        f32 = [jnp.asarray(a, jnp.float32) for a in (tau, k, n, rho, fill, raw_length)]
        dispensed_ml, peak_ml_s = (np.asarray(a) for a in jax.jit(jax.vmap(squeeze))(*f32))
    supply_ml = squeeze_supply_ml(CELL, cmd)
    assert np.all(np.isfinite(dispensed_ml)) and np.all(np.isfinite(peak_ml_s))
    # the air pocket's expansion back to the atmosphere adds a little to the fingers' supply
    assert np.max(dispensed_ml) <= 1.15 * supply_ml
    assert np.max(peak_ml_s) < 30.0


def test_a_squeeze_whose_sensitivity_overflows_float32_gives_a_zero_gradient_not_nan():
    """An estimate at the edge of the box (K 1.1e-3 Pa·s^n, n 0.26, a short nozzle): the
    rollout's gradient overflows float32 through the 850 steps (it is finite in float64),
    and a NaN would make a fit skip the whole minibatch; the guard gives this trial none.
    An ordinary sauce's gradient is the rollout's own."""

    def loss(rollout, cell, liq, cmd):
        return 1e-3 * jnp.sum(rollout(cell, liq, cmd)["flow_ml_s"] ** 2)

    guarded = lambda c, l, cmd: nozzle.simulate_flow(c, l, GEOM, cmd)  # noqa: E731
    bare = lambda c, l, cmd: nozzle._rollout(c, l, GEOM, cmd, nozzle.DT_S)  # noqa: E731
    with jax.enable_x64(False):
        f32 = lambda v: jnp.asarray(v, dtype=jnp.float32)  # noqa: E731
        cmd = jnp.asarray(nozzle.command_on_grid(GEOM), jnp.float32)
        steep = Liquid(f32(1.34), f32(1.06e-3), f32(0.258), f32(0.857), f32(319.0), f32(2.0))
        cell = nozzle.init_nozzle_cell(nozzle_length_m=0.00183)
        bare_grad = jax.grad(lambda l: loss(bare, cell, l, cmd))(steep)
        assert not all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(bare_grad))
        grad = jax.grad(lambda l: loss(guarded, cell, l, cmd))(steep)
        assert all(np.all(np.asarray(g) == 0.0) for g in jax.tree_util.tree_leaves(grad))
        ketchup = Liquid(f32(15.0), f32(6.0), f32(0.3), f32(1.15), f32(400.0), f32(2.0))
        want = jax.grad(lambda l: loss(bare, CELL, l, cmd))(ketchup)
        got = jax.grad(lambda l: loss(guarded, CELL, l, cmd))(ketchup)
        assert float(want.consistency_pa_sn) != 0.0 and float(want.flow_index) != 0.0
        for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
            assert np.isfinite(np.asarray(w)).all()
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-4)


def test_volume_balance_of_a_runny_liquid():
    # Water: the outflow is what the fingers squeezed, less what the air pocket and the
    # wall stored as pressure rose: V_out = dS - (C_air + C_w) dp (linearised gas law).
    cmd = jnp.asarray(nozzle.command_on_grid(GEOM))
    out = nozzle.simulate_flow(CELL, liquid(k=1e-3, rho=1.0), GEOM, cmd)
    c = nozzle.nozzle_cell_physical(CELL)
    squeezed = lambda d: nozzle.squeezed_volume_m3(d, GEOM.radius_m, c.squeezed_length_m, c.spread_m_m, c.wall_mm)  # noqa: E731
    d_end = float(cmd[-1]) + (float(cmd[0]) - float(cmd[-1])) * 0.0  # the fingers have settled by 17 s
    ds = float(squeezed(d_end) - squeezed(float(cmd[0]))) * 1e6
    dp = float(out["pressure_pa"][-1] - out["pressure_pa"][0])
    air = float(out["air_ml"][-1]) * 1e-6
    stored = (
        (air / (float(c.polytropic) * (nozzle.P_ATM_PA + float(out["pressure_pa"][-1]))) + float(c.compliance_m3_pa))
        * dp
        * 1e6
    )
    # 1 % of the squeezed volume: the Euler step's and the linearisation's error.
    assert float(out["dispensed_ml"][-1]) == pytest.approx(ds - stored, rel=0.01, abs=0.01 * ds)


def test_air_follows_the_gas_law_when_the_nozzle_is_blocked():
    # A paste that cannot flow: all the squeeze compresses air (and bulges the wall).
    cell = nozzle.init_nozzle_cell(compliance_m3_pa=1e-12)
    out = nozzle.simulate_flow(
        cell, liquid(tau=250.0, k=400.0, n=0.3, fill=300.0), GEOM, jnp.asarray(nozzle.command_on_grid(GEOM))
    )
    assert float(out["dispensed_ml"][-1]) < 1e-3  # a trace: 1e-3 ml of ~250 ml of air
    kappa = float(nozzle.nozzle_cell_physical(cell).polytropic)
    p_abs = nozzle.P_ATM_PA + np.asarray(out["pressure_pa"])
    air = np.asarray(out["air_ml"])
    invariant = p_abs * air**kappa
    # Rosenbrock–Euler at 20 ms: the invariant drifts by < 0.2 % over the squeeze.
    assert np.ptp(invariant[1:]) / invariant[1] < 2e-3


def test_more_viscous_and_emptier_flow_less():
    cmd = jnp.asarray(nozzle.command_on_grid(GEOM))
    v = lambda liq: float(nozzle.simulate_flow(CELL, liq, GEOM, cmd)["dispensed_ml"][-1])  # noqa: E731
    assert v(liquid(k=0.01)) > v(liquid(k=1.0)) > v(liquid(k=10.0))
    assert v(liquid(k=5.0, fill=500.0)) > v(liquid(k=5.0, fill=150.0))


def test_step_size_converged():
    liq = liquid(tau=5.0, k=5.0, n=0.5)
    coarse = nozzle.flow_curve_ml_s(CELL, liq, GEOM, jnp.asarray(nozzle.command_on_grid(GEOM)), np.arange(18.0))
    fine_dt = 0.005
    fine = nozzle.flow_curve_ml_s(
        CELL, liq, GEOM, jnp.asarray(nozzle.command_on_grid(GEOM, fine_dt)), np.arange(18.0), dt_s=fine_dt
    )
    # The 20 ms grid the model trains on is within 0.03 ml/s (3 % of the peak) of a 5 ms grid;
    # the largest difference sits at the kink of the profile at 2 s.
    assert np.max(np.abs(np.asarray(coarse) - np.asarray(fine))) < 0.03


def _loss(raw_cell, liq):
    cmd = jnp.asarray(nozzle.command_on_grid(GEOM))
    q = nozzle.flow_curve_ml_s(raw_cell, liq, GEOM, cmd, np.arange(18.0))
    return jnp.sum(q**2)


def test_gradients_match_finite_differences():
    liq = liquid(tau=5.0, k=5.0, n=0.5)
    cell = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), CELL)
    grads = jax.grad(_loss, argnums=(0, 1))(cell, liq)
    eps = 1e-6
    for which, tree, g in (("cell", cell, grads[0]), ("liquid", liq, grads[1])):
        for name in (
            ("nozzle_length", "compliance", "squeezed_length")
            if which == "cell"
            else ("yield_stress_pa", "consistency_pa_sn", "flow_index", "fill_ml")
        ):
            base = getattr(tree, name)
            step = eps * max(1.0, abs(float(base)))
            up = tree.replace(**{name: base + step})
            down = tree.replace(**{name: base - step})
            args_up = (up, liq) if which == "cell" else (cell, up)
            args_down = (down, liq) if which == "cell" else (cell, down)
            fd = (float(_loss(*args_up)) - float(_loss(*args_down))) / (2 * step)
            ad = float(getattr(g, name))
            # Central differences in float64: 1e-4 relative covers the O(step²) error.
            assert ad == pytest.approx(fd, rel=1e-4, abs=1e-8), (which, name)


def test_gradients_finite_at_zero_flow():
    # A yield stress the squeeze never overcomes: no flow anywhere; gradients exist and are finite.
    liq = liquid(tau=250.0, k=200.0, n=0.3, fill=200.0)
    grads = jax.grad(_loss, argnums=(0, 1))(CELL, liq)
    leaves = jax.tree_util.tree_leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)


def test_compiles_once():
    traces = {"n": 0}

    def f(liq):
        traces["n"] += 1
        return nozzle.flow_curve_ml_s(CELL, liq, GEOM, jnp.asarray(nozzle.command_on_grid(GEOM)), np.arange(18.0))

    jf = jax.jit(f)
    jf(liquid(k=0.1))
    jf(liquid(k=2.0, tau=3.0))
    assert traces["n"] == 1
