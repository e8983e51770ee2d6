"""How the calibration's settings were chosen: on held-out *train* liquids of every world.

    python bench/calibration_selection.py [--worlds reference,springback,meniscus]
                                          [--steps 75,150,300] [--carry 0,0.5,1] [--out PATH]

For each world: fit the grey-box (shipped defaults) on its train liquids less the ones at
``bench/worlds.py``'s ``VALIDATION_POSITIONS``, calibrate every trial of those held-out
liquids on its own squeeze with each number of steps (``GreyBoxModel.calibrate``), and
predict each trial from the calibration of its ``fit.predict.calibration_partners`` trial, at
another fill — the honest test — with each share of the calibrated model's remaining miss
carried into the prediction (``fit.greybox_fit.CALIBRATE_FLOW_CARRY``). Scored against the
world's noise-free truth (``sim/oracle.py``): the flow, and the stacking curve both kept from
the encoder (what ``predict_calibrated`` does) and from the calibrated parameters, on every
held-out trial (the truth exists where the dataset has no stacking label, so the stacking
figures are over more trials than ``bench/worlds.py --validate``'s). The test sauces are
never used. The wall time is per calibrated trial, in one batch, compiled
beforehand. Writes ``bench/results/calibration_selection.json`` (rendered by
``python bench/make_docs.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import benchmeta
import numpy as np
from worlds import collect, validation_split, world_names

from fit.data import trial_arrays
from fit.evaluate import cell_seed, explored_cell
from fit.greybox_fit import CALIBRATE_FLOW_CARRY, CALIBRATE_STEPS
from fit.metrics import flow_curve_errors, stacking_curve_errors
from fit.model import EnsembleModel, GreyBoxModel, Prediction, SauceCalibration, mean_predictions
from fit.predict import calibration_partners
from fit.train import fit_model, greybox_config
from ka.dataset import load_dataset
from ka.features import features_of
from sim.oracle import true_flow_ml_s, true_stacking_ml_cm
from sim.world import WORLD_NAMES, world_by_name


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", default=",".join(WORLD_NAMES), help="comma-separated world names")
    p.add_argument("--steps", default="75,150,300", help="calibration steps to compare (comma-separated)")
    p.add_argument("--carry", default="0,0.5,1", help="shares of the remaining miss to carry (comma-separated)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-dir", type=Path, default=Path("data/worlds"))
    p.add_argument("--out", type=Path, default=None, help="default bench/results/calibration_selection.json")
    args = p.parse_args(argv)
    args.worlds = world_names(p, args.worlds)
    args.steps = [int(s) for s in _floats(args.steps)]
    args.carry = _floats(args.carry)
    if not args.steps or min(args.steps) < 1 or not args.carry:
        p.error("--steps: positive integers; --carry: one share or more")
    return args


def params_predictions(
    model: GreyBoxModel | EnsembleModel, features: np.ndarray, calibrations: list[SauceCalibration]
) -> list[Prediction]:
    """Predictions for features [n, 33] wholly from the calibrated sauce parameters, the
    stacking curve included (``predict_calibrated`` keeps the encoder's): each member of an
    ensemble with its own row of the calibrations' ``raw`` [k, 5], averaged."""
    if isinstance(model, GreyBoxModel):  # one fit: raw [5] per calibration
        return model._predict(features, np.stack([c.raw for c in calibrations]))
    per_member = [m._predict(features, np.stack([c.raw[j] for c in calibrations])) for j, m in enumerate(model.members)]
    return mean_predictions(per_member)


def world_rows(world: str, path: Path, args: argparse.Namespace) -> list[list]:
    """One row per (steps, carry) of one world's held-out liquids."""
    collect(world, path, args.seed, quick=False)
    ds = validation_split(load_dataset(path), [s.name for s in world_by_name(world).train_sauces])
    train, held = trial_arrays(ds, "train"), trial_arrays(ds, "test")
    print(f"[{world}] fitting the grey-box on {len(train.ids)} trials; {len(held.ids)} held out", flush=True)
    model, _ = fit_model("greybox", ds, train, seed=args.seed, greybox_cfg=greybox_config(False, args.seed))
    assert isinstance(model, (GreyBoxModel, EnsembleModel))  # the grey-box fit: one fit or an ensemble
    trials = [ds.trials[i] for i in held.ids]
    densities = [ds.liquids[t.liquid].density_g_ml for t in trials]
    cells = [explored_cell(ds, cell_seed(ds), t.id) for t in trials]
    flow_true = np.array([true_flow_ml_s(c) for c in cells])
    stack_true = np.array([true_stacking_ml_cm(c) for c in cells])
    partners = calibration_partners(trials)
    have = [i for i, j in enumerate(partners) if j is not None]
    feats = features_of(trials)[have]
    open_loop = model.predict_features(features_of(trials))
    rows = [
        [
            world,
            "open loop",
            None,
            round(float(flow_curve_errors(np.array([p.flow_ml_s for p in open_loop]), flow_true).mean()), 3),
            round(float(stacking_curve_errors(np.array([p.stacking_ml_cm for p in open_loop]), stack_true).mean()), 3),
            None,
            None,
            None,
        ]
    ]
    for steps in args.steps:
        model.calibrate(trials[:1], densities[:1], steps=steps)  # compiles
        t0 = time.perf_counter()
        cals = model.calibrate(trials, densities, steps=steps)
        per_trial_s = (time.perf_counter() - t0) / len(trials)
        chosen = [cals[j] for j in partners if j is not None]
        own_params = params_predictions(model, feats, chosen)
        stack_params = float(
            stacking_curve_errors(np.array([p.stacking_ml_cm for p in own_params]), stack_true[have]).mean()
        )
        for carry in args.carry:
            scaled = [
                dataclasses.replace(c, flow_offset_ml_s=c.flow_offset_ml_s * (carry / CALIBRATE_FLOW_CARRY))
                for c in chosen
            ]
            preds = model.predict_calibrated(feats, scaled)
            flow = float(flow_curve_errors(np.array([p.flow_ml_s for p in preds]), flow_true[have]).mean())
            stack = float(stacking_curve_errors(np.array([p.stacking_ml_cm for p in preds]), stack_true[have]).mean())
            rows.append(
                [
                    world,
                    "calibrated, other fill",
                    steps,
                    round(flow, 3),
                    round(stack, 3),
                    round(stack_params, 3),
                    carry,
                    round(per_trial_s, 2),
                ]
            )
            print(f"[{world}] steps {steps} carry {carry}: flow {flow:.3f} ml/s, {per_trial_s:.2f} s/trial", flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    header = benchmeta.start(
        "calibration_selection",
        "How the calibration's settings were chosen: held-out train liquids of every world",
        "Each world's train liquids at positions 2, 7, 12, 17 of its shelf held out; each of their trials "
        "predicted from the calibration of another fill's squeeze and scored against the world's noise-free "
        f"truth. Shipped: {CALIBRATE_STEPS} steps, carry {CALIBRATE_FLOW_CARRY}, the encoder's stacking curve.",
        argv=None if argv is None else ["bench/calibration_selection.py", *argv],
    )
    rows: list[list] = []
    for world in args.worlds:
        rows += world_rows(world, args.data_dir / f"{world}-seed{args.seed}.h5", args)
    columns = [
        "world",
        "prediction",
        "calibration steps",
        "flow vs truth, ml/s",
        "stacking vs truth (encoder's), ml/cm",
        "stacking vs truth (calibrated parameters'), ml/cm",
        "share of the miss carried",
        "calibration wall time, s per trial (batched, compiled)",
    ]
    table = benchmeta.table("Calibration at another fill, held-out train liquids", columns, rows)
    benchmeta.write(header, [table], {"steps": args.steps, "carry": args.carry}, out=args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
