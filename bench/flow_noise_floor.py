"""How far the measured flow-rate curve is from the simulator's true outflow: the floor
that no model can beat when it is scored against measured curves.

    python bench/flow_noise_floor.py [--seed 0]

For each test sauce at the benchmark's test fills, one trial on the simulated cell: the
paper's metric between the measured curve (smoothed derivative of the 5 Hz scale ÷
density, ``ka.curves.measured_flow_curve``) and the true outflow, read at each second
(and averaged over ±0.5 s, what a 1 s curve can hold). Writes
``bench/results/flow_noise_floor.json`` (``bench/benchmeta.py``).
"""

from __future__ import annotations

import argparse

import benchmeta
import numpy as np

from ka.cell import Motion
from ka.curves import FLOW_T_S, curve_error, measured_flow_curve
from run.collect import NOZZLE_HEIGHT_MM, SCALE_XY_MM, TEST_FILLS_ML
from sim.cell import SimCell
from sim.liquids import TEST_SAUCES


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    header = benchmeta.start(
        "flow_noise_floor",
        "The measurement floor of the flow curve",
        "How far the measured flow-rate curve (smoothed derivative of the 5 Hz scale / density) is from "
        "the simulated cell's true outflow, in the paper's curve metric: no model scored against measured "
        "curves can be expected to beat it.",
    )
    rows = []
    for s in TEST_SAUCES:
        errs = []
        for fill in TEST_FILLS_ML:
            cell = SimCell(seed=args.seed)
            cell.load_bottle(s.name, float(fill))
            cell.explore()
            rec = cell.squeeze(Motion.hold(*SCALE_XY_MM, NOZZLE_HEIGHT_MM, cell.squeeze_profile.duration_s))
            t, q = cell.last_true_flow
            point = np.interp(FLOW_T_S, t, q)
            window = np.array([q[(t >= a - 0.5) & (t <= a + 0.5)].mean() for a in FLOW_T_S])
            measured = measured_flow_curve(rec.scale_t_s, rec.scale_mass_g, cell.density_g_ml(s.name))
            errs.append((float(curve_error(measured, point, FLOW_T_S)), float(curve_error(measured, window, FLOW_T_S))))
        rows.append(errs)
        e = np.mean(errs, axis=0)
        print(f"{s.name:18s} measured vs true: {e[0]:.3f} ml/s (point), {e[1]:.3f} ml/s (1 s window)")
    e = np.mean([x for r in rows for x in r], axis=0)
    print(f"{'all':18s} measured vs true: {e[0]:.3f} ml/s (point), {e[1]:.3f} ml/s (1 s window)")
    table_rows = [[s.name, *(round(float(v), 3) for v in np.mean(r, axis=0))] for s, r in zip(TEST_SAUCES, rows)]
    table_rows.append(["all test trials", round(float(e[0]), 3), round(float(e[1]), 3)])
    benchmeta.write(
        header,
        [
            benchmeta.table(
                f"Test sauces at fills {', '.join(f'{f:g}' for f in TEST_FILLS_ML)} ml, cell seed {args.seed}",
                ["sauce", "measured vs true outflow, ml/s", "measured vs 1 s window mean, ml/s"],
                table_rows,
            )
        ],
    )


if __name__ == "__main__":
    main()
