"""How late the scale reads the rapid close, and which of the model's flows the planner should read.

    python bench/scale_lag.py [--data data/bench.h5] [--model data/models/greybox-sim]
                              [--trials 30] [--seed 0] [--out PATH]

The contract's flow curve is what the scale reads (a smoothed derivative of its mass), and
the grey-box model learns it through its scale lag; a line is laid by what leaves the nozzle.
For a seeded sample of the dataset's *train* trials (a simulated cell's benchmark: their
bottles are re-created from the dataset's seed; no test sauce is looked at), this compares
the volume dispensed by 1, 2, 3 and 4 s by the cell's noise-free outflow (``sim.oracle``)
with three readings of it: the model's measured flow, the model's outflow (both the mean of
an ensemble's members, the physics alone) and the scale record itself. Writes
``bench/results/scale_lag.json`` (``--out`` for another dataset or model). This is the
evidence behind ``FitConfig.plan_outflow``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import benchmeta
import numpy as np

from fit.data import measured_volume_ml
from fit.evaluate import cell_seed, explored_cell
from fit.model import feature_rows, load_model, trial_feature
from ka.dataset import load_dataset
from ka.timing import trapezoid_cumulative
from physics import greybox, nozzle
from sim.oracle import true_flow_ml_s

BY_S = (1.0, 2.0, 3.0, 4.0)
GRID_S = np.round(np.arange(0.0, 4.0 + 1e-9, nozzle.DT_S), 6)


def volume_by_ml(t_s: np.ndarray, q_ml_s: np.ndarray, by_s: tuple[float, ...] = BY_S) -> np.ndarray:
    """Volume of the flow ``q_ml_s`` [T] on the evenly spaced times ``t_s`` [T] (s, from 0)
    dispensed by each of ``by_s`` (s), ml (trapezoids, as the planner sums its flow).
    Shape [len(by_s)]."""
    return np.interp(by_s, t_s, trapezoid_cumulative(q_ml_s, float(t_s[1] - t_s[0])))


def model_flows(model, trial) -> tuple[np.ndarray, np.ndarray]:
    """The physics' measured flow and outflow at :data:`GRID_S` for ``trial``, ml/s, each the
    mean over the model's members (an ensemble) of the members' rollouts at their encoder's
    estimate. ([T], [T])"""
    measured, outflow = [], []
    for member in getattr(model, "members", [model]):
        x = feature_rows(member.normaliser, trial_feature(trial)[None])
        z = member.normaliser(x).astype(np.float32)[0]
        mass = np.float32(x[0, -1] - member.bottle.mass_empty_g)
        liquid = greybox.raw_to_liquid(greybox.encode(member.params, z), mass, member.geom)
        command = np.asarray(nozzle.command_on_grid(member.geom), np.float32)
        rollout = nozzle.simulate_flow(member.params.nozzle, liquid, member.geom, command)
        at = nozzle.grid_index(GRID_S, np.shape(rollout["flow_ml_s"])[0])
        measured.append(np.asarray(rollout["measured_flow_ml_s"])[at])
        outflow.append(np.asarray(rollout["flow_ml_s"])[at])
    return np.mean(measured, axis=0), np.mean(outflow, axis=0)


def lag_rows(ds, model, n_trials: int, seed: int) -> list[list]:
    """One row per sampled train trial: liquid, fill (ml), then for each of :data:`BY_S` the
    true volume (ml) and the ratios model-measured / true, model-outflow / true and
    scale / true (None where the true volume is below 0.05 ml)."""
    train = sorted(tid for tid, t in ds.trials.items() if ds.liquids[t.liquid].split == "train")
    picked = np.random.default_rng(seed).choice(train, min(n_trials, len(train)), replace=False)
    cell_seed_ = cell_seed(ds)
    rows = []
    for tid in picked:
        trial = ds.trials[tid]
        cell = explored_cell(ds, cell_seed_, tid)
        true = volume_by_ml(GRID_S, true_flow_ml_s(cell, t_s=GRID_S))
        measured, outflow = (volume_by_ml(GRID_S, q) for q in model_flows(model, trial))
        scale = measured_volume_ml(
            trial.squeeze.scale_t_s, trial.squeeze.scale_mass_g, ds.liquids[trial.liquid].density_g_ml, np.array(BY_S)
        )
        row: list = [trial.liquid, float(trial.fill_ml)]
        for k in range(len(BY_S)):
            ok = true[k] >= 0.05
            row += [round(float(true[k]), 2)] + [
                round(float(v[k] / true[k]), 2) if ok else None for v in (measured, outflow, scale)
            ]
        rows.append(row)
    return rows


def median_ratios(rows: list[list]) -> list[list]:
    """Per time of :data:`BY_S`: the median ratio of each reading to the truth over the rows
    that have one. [[by_s, measured, outflow, scale, rows]]"""
    out = []
    for k, by in enumerate(BY_S):
        cols = [[r[2 + 4 * k + j] for r in rows if r[2 + 4 * k + j] is not None] for j in (1, 2, 3)]
        out.append([by] + [round(float(np.median(c)), 2) if c else None for c in cols] + [len(cols[0])])
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data/bench.h5"))
    p.add_argument("--model", type=Path, default=Path("data/models/greybox-sim"))
    p.add_argument("--trials", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    header = benchmeta.start(
        "scale_lag",
        "How late the scale reads the rapid close: volume by 1-4 s, the model's two flows and the scale against the truth",
        f"{args.trials} train trials of `{args.data}` (seed {args.seed}) with `{args.model}`: the volume dispensed by "
        "each time by the model's measured flow, its outflow and the scale record, over the cell's noise-free "
        "outflow (1: right; below 1: read late). Trials with under 0.05 ml out by then are left out of that time.",
        argv,
    )
    rows = lag_rows(load_dataset(args.data), load_model(args.model), args.trials, args.seed)
    columns = ["liquid", "fill, ml"]
    for by in BY_S:
        columns += [f"true by {by:g} s, ml", "measured / true", "outflow / true", "scale / true"]
    benchmeta.write(
        header,
        [
            benchmeta.table(
                "Volume dispensed by each time, reading / truth (median over the trials)",
                ["by, s", "model's measured flow", "model's outflow", "scale record", "trials"],
                median_ratios(rows),
            ),
            benchmeta.table("Per train trial", columns, rows),
        ],
        {"data": str(args.data), "model": str(args.model), "trials": args.trials, "seed": args.seed},
        args.out,
    )


if __name__ == "__main__":
    main()
