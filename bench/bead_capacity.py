"""How well the grey-box bead law can represent each world's true stacking curves.

    python bench/bead_capacity.py [--worlds reference,springback,meniscus] [--steps 3000]

For every sauce on a world's shelf (train and test), its true stacking curve (the world's
deposit law read as the oracle reads it, ``sim/oracle.py``, at the shelf's own rheology:
no batch or temperature spread) is fitted by ``physics.bead`` with the sauce's *true*
tau_y, K, n and density: only each sauce's wetting height and the cell's constants are
free, so what is left is the law's own error, not an encoder's. Two laws: the yield arrest
at Liu & Mei's shape (s = 3/2, C = 4 sqrt(2)/3, held there) and with its shape learned (the
default since commit 195d6ea). Errors are ``fit.metrics.stacking_curve_errors`` (ml/cm).
Writes ``bench/results/bead_capacity.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import benchmeta
import jax
import jax.numpy as jnp
import numpy as np
import optax

from fit.metrics import stacking_curve_errors
from ka.cellconfig import SIM_CELL
from ka.curves import STACKING_WIDTHS_MM
from physics import bead
from physics.params import Liquid, bounds_of
from sim.deposit import BeadLiquid
from sim.oracle import age_when_read_s, stacking_ml_cm
from sim.world import WORLD_NAMES, world_by_name

# The shape's fields of physics.bead.BeadCell (held at the defaults for "Liu & Mei").
_SHAPE = ("yield_exponent", "yield_prefactor")


def true_stacking_ml_cm(world, sauce, age_s: float) -> np.ndarray:
    """The world's stacking curve of a shelf row at the reading age, ml/cm [10]
    (``sim.oracle.stacking_ml_cm`` of the row's nominal bead)."""
    liquid = BeadLiquid.of_row(sauce)
    return stacking_ml_cm(world, liquid, age_s, STACKING_WIDTHS_MM)


def shelf_liquids(sauces) -> Liquid:
    """The shelf's rheology as a batch of :class:`physics.params.Liquid` (wetting height 2 mm,
    a start; the fill is not used by the bead law), each inside the model's raw ranges."""
    b = bounds_of(Liquid)

    def within(name: str, values: list[float]) -> jax.Array:
        lo, hi = b[name].lo, b[name].hi
        return jnp.clip(jnp.asarray(values, jnp.float64), lo * 1.001 if lo > 0 else lo + 1e-3, hi * 0.999)

    return Liquid(
        yield_stress_pa=within("yield_stress_pa", [max(s.yield_stress_pa, 2e-3) for s in sauces]),
        consistency_pa_sn=within("consistency_pa_sn", [s.consistency_pa_sn for s in sauces]),
        flow_index=within("flow_index", [s.flow_index for s in sauces]),
        density_g_ml=jnp.asarray([s.density_g_ml for s in sauces], jnp.float64),
        fill_ml=jnp.full(len(sauces), 300.0),
        wetting_height_mm=jnp.full(len(sauces), 2.0),
    )


def fit_law(liquids: Liquid, truth: np.ndarray, learn_shape: bool, steps: int) -> tuple[np.ndarray, dict]:
    """Fit the wetting heights and the cell (its shape only if ``learn_shape``) to ``truth``
    [B, 10] in log volume per length (Adam); the fitted curves [B, 10] and cell constants."""
    b = bounds_of(Liquid)["wetting_height_mm"]
    params = {"h": jnp.asarray(b.to_raw(liquids.wetting_height_mm)), "cell": bead.init_bead_cell()}
    log_truth = jnp.log(jnp.asarray(truth))

    def curves(p):
        cell = p["cell"]
        if not learn_shape:
            cell = cell.replace(**{k: jax.lax.stop_gradient(getattr(cell, k)) for k in _SHAPE})
        liquid = liquids.replace(wetting_height_mm=b.to_physical(p["h"]))
        widths = jnp.asarray(STACKING_WIDTHS_MM, jnp.float64)
        return jax.vmap(lambda one: bead.volume_per_length_ml_cm(cell, one, widths))(liquid)

    def loss(p):
        return jnp.mean((jnp.log(curves(p)) - log_truth) ** 2)

    opt = optax.adam(0.03)
    state = opt.init(params)
    step = jax.jit(jax.value_and_grad(loss))
    for _ in range(steps):
        _, grads = step(params)
        updates, state = opt.update(grads, state)
        params = optax.apply_updates(params, updates)
    const = bead.bead_cell_physical(params["cell"])
    return np.asarray(curves(params)), {f.name: float(getattr(const, f.name)) for f in dataclasses.fields(const)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", default=",".join(WORLD_NAMES), help="comma-separated world names")
    p.add_argument("--steps", type=int, default=3000, help="Adam steps per fit")
    args = p.parse_args(argv)
    header = benchmeta.start(
        "bead_capacity",
        "How well the bead law can represent each world's true stacking curves",
        "Every shelf sauce's true stacking curve fitted by physics.bead with the sauce's true tau_y, K, n "
        "and density (only its wetting height and the cell constants free): the law's own error, per "
        "world, with the yield arrest held at Liu & Mei's shape and with its shape learned.",
        argv=None if argv is None else ["bench/bead_capacity.py", *argv],
    )
    rows, details = [], {}
    with jax.enable_x64(True):
        for name in [w.strip() for w in args.worlds.split(",") if w.strip()]:
            world = world_by_name(name)
            age_s = age_when_read_s(SIM_CELL.squeeze_profile, world)
            sauces = [*world.train_sauces, *world.test_sauces]
            truth = np.array([true_stacking_ml_cm(world, s, age_s) for s in sauces])
            train = np.array([s.split == "train" for s in sauces])
            for learn_shape, law in ((False, "Liu & Mei's shape"), (True, "shape learned")):
                fitted, const = fit_law(shelf_liquids(sauces), truth, learn_shape, args.steps)
                err = stacking_curve_errors(fitted, truth)
                rows.append(
                    [
                        name,
                        law,
                        round(float(err[train].mean()), 3),
                        round(float(err[~train].mean()), 3),
                        round(const["yield_exponent"], 2),
                        round(const["yield_prefactor"], 2),
                    ]
                )
                details[f"{name}: {law}"] = {
                    "cell": const,
                    "per_sauce_ml_cm": {s.name: round(float(e), 4) for s, e in zip(sauces, err)},
                }
                print(f"[{name}] {law}: train {rows[-1][2]:.3f}, test {rows[-1][3]:.3f} ml/cm", flush=True)
    columns = [
        "world",
        "yield arrest",
        "error, train sauces, ml/cm",
        "error, test sauces, ml/cm",
        "exponent s",
        "prefactor C",
    ]
    table = benchmeta.table("The bead law fitted to the true stacking curves at the true rheology", columns, rows)
    benchmeta.write(header, [table], details)
    return 0


if __name__ == "__main__":
    sys.exit(main())
