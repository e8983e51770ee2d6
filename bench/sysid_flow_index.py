"""How well system identification reads the flow index n of the train liquids (issue 13).

    python bench/sysid_flow_index.py [--data data/bench.h5] [--grids "0.6;0.3,0.6,1.0"]

Runs stage 1 of the grey-box fit alone (``fit.greybox_fit.system_identification``: every
train liquid's physical parameters and the cell's constants, through the physics) on the
dataset's train trials, once per start grid of flow indices
(``FitConfig.start_flow_indices``), and compares each liquid's identified yield stress,
consistency and flow index with the simulated cell's true ones (``sim.liquids``: only for a
dataset of this project's simulated cell, whose train shelf it is). Writes
``bench/results/sysid_flow_index.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import benchmeta
import jax
import jax.numpy as jnp
import numpy as np

import fit.greybox_fit as gf
from fit.data import Normaliser, trial_arrays
from ka.dataset import load_dataset
from physics import greybox
from physics.params import geometry_of
from sim.liquids import SAUCES


def identified_rows(names: list[str], identified: dict[str, np.ndarray], truth: dict) -> list[list]:
    """One row per liquid: name, identified and true yield stress (Pa), consistency
    (Pa·s^n) and flow index; ``identified`` holds arrays [L] of ``yield_stress_pa``,
    ``consistency_pa_sn``, ``flow_index``; a liquid without a true row gets None there."""
    rows = []
    for i, name in enumerate(names):
        t = truth.get(name)
        rows.append(
            [
                name,
                round(float(identified["yield_stress_pa"][i]), 3),
                None if t is None else t.yield_stress_pa,
                round(float(identified["consistency_pa_sn"][i]), 4),
                None if t is None else t.consistency_pa_sn,
                round(float(identified["flow_index"][i]), 2),
                None if t is None else t.flow_index,
            ]
        )
    return rows


def mean_flow_index_error(rows: list[list]) -> float:
    """Mean |identified - true| flow index over the rows with a true value."""
    return float(np.mean([abs(r[5] - r[6]) for r in rows if r[6] is not None]))


def identify(ds, flow_indices: tuple[float, ...]) -> tuple[list[str], dict[str, np.ndarray], float]:
    """Stage 1 on the train trials from the start grid ``flow_indices``: the liquids, their
    identified parameters ([L] each) and the stage's wall time, s."""
    arrays = trial_arrays(ds, "train")
    geom = geometry_of(ds.bottle, ds.squeeze_profile)
    cfg = dataclasses.replace(gf.FitConfig(), start_flow_indices=flow_indices)
    norm = Normaliser.fit(arrays.feature)
    physics = gf.Physics(geom, norm)
    params = greybox.init_params(jax.random.PRNGKey(cfg.seed), arrays.feature.shape[1], bounds=cfg.bounds)
    full = gf.Batch.of(arrays, norm, cfg.stacking_extrapolated_weight, cfg.early_flow_weight)
    t0 = time.perf_counter()
    table, _, _ = gf.system_identification(physics, full, len(arrays.liquids), params, cfg)
    raw, _ = gf.split_table(table)
    seconds = time.perf_counter() - t0
    liquid = jax.vmap(greybox.raw_to_liquid, (0, None, None))(raw, jnp.float32(300.0), geom)
    fields = ("yield_stress_pa", "consistency_pa_sn", "flow_index")
    return arrays.liquids, {f: np.asarray(getattr(liquid, f)) for f in fields}, seconds


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data/bench.h5"))
    p.add_argument("--grids", default="0.6;0.3,0.6,1.0", help="start grids of flow indices, ';' between grids")
    args = p.parse_args(argv)
    grids = [tuple(float(v) for v in g.split(",")) for g in args.grids.split(";")]
    header = benchmeta.start(
        "sysid_flow_index",
        "System identification of the train liquids' flow index, against the simulated truth",
        f"Stage 1 of the grey-box fit alone on the train trials of `{args.data}`, once per start grid of "
        "flow indices (FitConfig.start_flow_indices), fit seed 0; each liquid's identified parameters against "
        "the simulated cell's true ones.",
        argv,
    )
    ds = load_dataset(args.data)
    truth = {s.name: s for s in SAUCES}
    tables, summary = [], []
    for grid in grids:
        names, identified, seconds = identify(ds, grid)
        rows = identified_rows(names, identified, truth)
        summary.append([", ".join(f"{v:g}" for v in grid), round(mean_flow_index_error(rows), 3), round(seconds, 1)])
        tables.append(
            benchmeta.table(
                f"Start flow indices {summary[-1][0]}: identified against true, per train liquid",
                ["liquid", "τ_y, Pa", "τ_y true", "K, Pa·sⁿ", "K true", "n", "n true"],
                rows,
            )
        )
    tables.insert(
        0, benchmeta.table("Per start grid", ["start flow indices", "mean |n − n true|", "stage 1, s"], summary)
    )
    benchmeta.write(header, tables, {"data": str(args.data)})


if __name__ == "__main__":
    main()
