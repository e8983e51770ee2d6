"""Hand-written linearly implicit scan vs diffrax for the squeeze ODE (issue 3 asks which).

    pip install diffrax   # not a project dependency: only this comparison needs it
    python bench/ode_compare.py

The same right-hand side (``physics.nozzle``'s laws: stadium squeeze, polytropic air and
wall compliance, Herschel–Bulkley tube flow) integrated three ways: the model's
Rosenbrock–Euler ``lax.scan`` at 20 ms, diffrax Kvaerno5 (implicit, adaptive) at
rtol 1e-4, and a tight diffrax reference (rtol 1e-8). Reports the largest flow error at
0..17 s against the reference and the time of a jitted forward and gradient call, and
writes them to ``bench/results/ode_compare.json`` (``bench/benchmeta.py``).
"""

from __future__ import annotations

import time

import benchmeta
import jax
import jax.numpy as jnp
import numpy as np

from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE
from physics import nozzle
from physics.params import Liquid, geometry_of

jax.config.update("jax_enable_x64", True)
GEOM = geometry_of(DEFAULT_BOTTLE, DEFAULT_SQUEEZE)
CELL = nozzle.init_nozzle_cell()
T_OUT = np.arange(18.0)


def liquid(tau, k, n, rho, fill=300.0) -> Liquid:
    f = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    return Liquid(f(tau), f(k), f(n), f(rho), f(fill), f(2.0))


def rhs_factory(liq: Liquid):
    c = nozzle.nozzle_cell_physical(CELL)
    radius, r_noz = GEOM.radius_m, GEOM.nozzle_radius_m
    rho, v_fill = liq.density_g_ml * 1000.0, liq.fill_ml * 1e-6
    knots_t, knots_d = jnp.asarray(GEOM.profile_t_s), jnp.asarray(GEOM.profile_mm)
    squeezed = lambda d: nozzle.squeezed_volume_m3(d, radius, c.squeezed_length_m, c.spread_m_m, c.wall_mm)  # noqa: E731
    column = lambda v: (v_fill - v) / (jnp.pi * radius**2) + c.neck_m  # noqa: E731
    d0 = knots_d[0]
    head0 = rho * nozzle.G_M_S2 * column(0.0)
    p0 = -head0 + nozzle.ORIENTATION_ALPHA * jnp.minimum(head0, 2 * liq.yield_stress_pa * c.nozzle_length_m / r_noz)
    v_air0 = GEOM.capacity_m3 - squeezed(d0) - v_fill + c.compliance_m3_pa * p0

    def q_of(p, v):
        return nozzle.hb_tube_flow_m3_s(
            p + rho * nozzle.G_M_S2 * column(v),
            r_noz,
            c.nozzle_length_m,
            liq.yield_stress_pa,
            liq.consistency_pa_sn,
            liq.flow_index,
        )

    def rhs(t, y, args):
        p, v, d = y
        d_dot = (jnp.interp(t, knots_t, knots_d) - d) / c.gripper_lag_s
        s_dot = jax.grad(squeezed)(d) * d_dot
        v_air = v_air0 - (squeezed(d) - squeezed(d0)) + v + c.compliance_m3_pa * (p - p0)
        comp = v_air / (c.polytropic * (nozzle.P_ATM_PA + p)) + c.compliance_m3_pa
        q = q_of(p, v)
        return jnp.stack([(s_dot - q) / comp, q, d_dot])

    return rhs, jnp.stack([p0, 0.0, d0]), q_of


def diffrax_flow(liq: Liquid, rtol: float) -> jax.Array:
    import diffrax

    rhs, y0, q_of = rhs_factory(liq)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        diffrax.Kvaerno5(),
        0.0,
        GEOM.duration_s,
        1e-3,
        y0,
        saveat=diffrax.SaveAt(ts=jnp.asarray(T_OUT)),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol * 1e-3),
        max_steps=200_000,
    )
    return jax.vmap(q_of)(sol.ys[:, 0], sol.ys[:, 1]) * 1e6


def scan_flow(liq: Liquid) -> jax.Array:
    out = nozzle.simulate_flow(CELL, liq, GEOM, jnp.asarray(nozzle.command_on_grid(GEOM)))
    return out["flow_ml_s"][np.round(T_OUT / nozzle.DT_S).astype(int)]


def timed(fn, *args, reps: int = 20) -> float:
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(fn(*args))
    return (time.perf_counter() - t0) / reps * 1000


def main() -> None:
    header = benchmeta.start(
        "ode_compare",
        "Squeeze ODE: hand-written scan vs diffrax",
        "The squeeze ODE (physics.nozzle) integrated by the model's linearly implicit lax.scan at 20 ms "
        "and by diffrax Kvaerno5 at rtol 1e-4, against a diffrax reference at rtol 1e-8 (float64): largest "
        "flow error over 0..17 s and the time of one jitted forward and gradient call.",
    )
    cases = {
        "water": liquid(1e-3, 1e-3, 1.0, 1.0),
        "maple syrup": liquid(1e-3, 0.15, 1.0, 1.33),
        "horseradish-like": liquid(12.0, 25.0, 0.35, 1.02, 450.0),
    }
    print(
        f"{'liquid':>18} | {'scan 20 ms err':>14} | {'diffrax 1e-4 err':>16} | scan fwd/grad ms | diffrax fwd/grad ms"
    )
    rows = []
    for name, liq in cases.items():
        ref = np.asarray(diffrax_flow(liq, 1e-8))
        scan_f = jax.jit(scan_flow)
        dfx_f = jax.jit(lambda l: diffrax_flow(l, 1e-4))
        err_scan = np.max(np.abs(np.asarray(scan_f(liq)) - ref))
        err_dfx = np.max(np.abs(np.asarray(dfx_f(liq)) - ref))
        scan_g = jax.jit(jax.grad(lambda l: jnp.sum(scan_flow(l) ** 2)))
        dfx_g = jax.jit(jax.grad(lambda l: jnp.sum(diffrax_flow(l, 1e-4) ** 2)))
        ms = [timed(scan_f, liq), timed(scan_g, liq), timed(dfx_f, liq), timed(dfx_g, liq)]
        print(
            f"{name:>18} | {err_scan:14.4f} | {err_dfx:16.4f} | {ms[0]:6.2f} / {ms[1]:6.2f} | {ms[2]:7.2f} / {ms[3]:7.2f}"
        )
        rows.append([name, round(float(err_scan), 4), round(float(err_dfx), 4), *(round(m, 2) for m in ms)])
    benchmeta.write(
        header,
        [
            benchmeta.table(
                "Largest flow error against the reference, ml/s, and time per jitted call, ms",
                [
                    "liquid",
                    "scan (20 ms) error",
                    "diffrax (1e-4) error",
                    "scan forward",
                    "scan gradient",
                    "diffrax forward",
                    "diffrax gradient",
                ],
                rows,
            )
        ],
    )


if __name__ == "__main__":
    main()
