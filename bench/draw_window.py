"""Where a line's width error comes from: the flow while the line is laid (issue 13).

    python bench/draw_window.py [--data data/bench.h5] [--model data/models/greybox-sim]
                                [--widths 5,10,20] [--out PATH]

A 10 cm line is laid in the squeeze's first seconds, where the flow rises fastest and the
1 s flow curve has one or two knots. For each test trial of the dataset (a simulated cell's
benchmark: its bottles are re-created from the dataset's seed) and each width, this plans
the line with the model's curves as the cross-world benchmark does (``fit.evaluate``: the
planner's fine flow grid), and compares the volume the model expects to dispense in the
line's window with the volume the cell's noise-free flow (``sim.oracle``) dispenses in the
same window, and the model's stacking curve with the true one: a ratio below 1 is a line
drawn wider than planned. Writes ``bench/results/draw_window.json`` (``--out`` for
another dataset or model; ``draw_window-meniscus.json`` is the meniscus world's benchmark
with the model ``python -m fit.train --data data/worlds/meniscus-seed0.h5 --out
models/meniscus`` fits).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import benchmeta
import numpy as np

from fit.data import trial_arrays
from fit.evaluate import LINE_LENGTH_MM, cell_seed, explored_cell, planning_flows
from fit.model import load_model
from fit.predict import predict_trials
from ka.cellconfig import SIM_CELL
from ka.curves import STACKING_WIDTHS_MM
from ka.dataset import load_dataset
from ka.planner import SauceCurves, plan_line
from sim.oracle import true_flow_ml_s, true_stacking_ml_cm


def window_volume_ml(t_s: np.ndarray, q_ml_s: np.ndarray, start_s: float, stop_s: float) -> float:
    """Volume of the flow ``q_ml_s`` [T] on the times ``t_s`` [T] (s) between ``start_s``
    and ``stop_s``, ml (trapezoids on the grid, the window's ends interpolated)."""
    inside = (t_s > start_s) & (t_s < stop_s)
    t = np.concatenate([[start_s], t_s[inside], [stop_s]])
    q = np.interp(t, t_s, q_ml_s)
    return float(np.sum(0.5 * (q[1:] + q[:-1]) * np.diff(t)))


def window_rows(ds, model, widths_mm: list[float]) -> list[list]:
    """One row per test trial and width: sauce, fill, width, the window (s), the volume in
    it predicted and true (ml), their ratio, and the stacking curve's ratio at that width."""
    test = trial_arrays(ds, "test")
    seed = cell_seed(ds)
    planner_cell = dataclasses.replace(SIM_CELL, bottle=ds.bottle, squeeze_profile=ds.squeeze_profile)
    trials = [ds.trials[i] for i in test.ids]
    preds = predict_trials(model, ds, trials)
    flows = planning_flows(model, preds, trials)["plan_flows"]
    rows = []
    for i, tid in enumerate(test.ids):
        cell = explored_cell(ds, seed, tid)
        t_s, q = (np.asarray(a, float) for a in flows[i])
        q_true = true_flow_ml_s(cell, t_s=t_s)
        lam, lam_true = np.asarray(preds[i].stacking_ml_cm), true_stacking_ml_cm(cell)
        curves = SauceCurves(t_s, q, STACKING_WIDTHS_MM, lam)
        for w in widths_mm:
            first = plan_line(curves, planner_cell, length_mm=LINE_LENGTH_MM, width_mm=w, sauce=tid).strokes[0]
            start, stop = float(first.t_start_s), float(first.t_stop_s)
            predicted = window_volume_ml(t_s, q, start, stop)
            true = window_volume_ml(t_s, q_true, start, stop)
            lam_ratio = float(np.interp(w, STACKING_WIDTHS_MM, lam) / np.interp(w, STACKING_WIDTHS_MM, lam_true))
            rows.append(
                [
                    test.liquid_names[i],
                    float(test.fill_ml[i]),
                    w,
                    round(start, 2),
                    round(stop, 2),
                    round(predicted, 2),
                    round(true, 2),
                    round(predicted / true, 2) if true > 0 else None,
                    round(lam_ratio, 2),
                ]
            )
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data/bench.h5"))
    p.add_argument("--model", type=Path, default=Path("data/models/greybox-sim"))
    p.add_argument("--widths", default="5,10,20", help="line widths, mm, comma-separated")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    widths = [float(w) for w in args.widths.split(",")]
    header = benchmeta.start(
        "draw_window",
        "The flow while a line is laid: predicted against true volume in each line's window",
        f"Test trials of `{args.data}` with `{args.model}`: each 10 cm line planned as the cross-world "
        "benchmark plans it, the volume the model expects in the line's window against the cell's noise-free "
        "flow in the same window (below 1: the line comes out wider than planned), and the stacking curve's "
        "ratio to the truth at that width (above 1: the line comes out narrower).",
        argv,
    )
    rows = window_rows(load_dataset(args.data), load_model(args.model), widths)
    ratios = np.array([r[7] for r in rows if r[7] is not None], float)
    by_sauce = {}
    for r in rows:
        if r[7] is not None:
            by_sauce.setdefault(r[0], []).append(r[7])
    summary = [
        [s, round(float(np.median(v)), 2), round(float(np.min(v)), 2), round(float(np.max(v)), 2)]
        for s, v in by_sauce.items()
    ]
    summary.append(
        ["all", round(float(np.median(ratios)), 2), round(float(ratios.min()), 2), round(float(ratios.max()), 2)]
    )
    benchmeta.write(
        header,
        [
            benchmeta.table(
                "Volume in the line's window, predicted / true, per test sauce",
                ["sauce", "median", "lowest", "highest"],
                summary,
            ),
            benchmeta.table(
                "Per test trial and width",
                [
                    "sauce",
                    "fill, ml",
                    "width, mm",
                    "window start, s",
                    "window stop, s",
                    "volume predicted, ml",
                    "volume true, ml",
                    "predicted / true",
                    "stacking, predicted / true",
                ],
                rows,
            ),
        ],
        {"data": str(args.data), "model": str(args.model)},
        args.out,
    )


if __name__ == "__main__":
    main()
