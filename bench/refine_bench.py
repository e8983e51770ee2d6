"""Test-time refinement settings, scored on each model's held-out train liquids and on
the test liquids (the way ``fit.greybox_fit.REFINE_STEPS`` / ``REFINE_PRIOR_WEIGHT``
were chosen).

    python bench/refine_bench.py --data data/bench.h5 MODEL_DIR [MODEL_DIR ...]

For each grey-box MODEL_DIR trained on ``--data`` (``python -m fit.train``, any seed or
``--fraction``): the encoder alone (steps 0) and refinement at each (steps, prior
weight), as flow error ml/s / stacking error ml/cm / viscosity median |log10 error| /
fill error %, on the liquids the fit held out for early stopping (the selection set)
and on the test liquids (the report). Prints the table and writes it to
``bench/results/refine_bench.json`` (``bench/benchmeta.py``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import benchmeta
import jax
import jax.numpy as jnp
import numpy as np

from fit.data import trial_arrays
from fit.greybox_fit import Physics, refine_liquids
from fit.model import load_model
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, curve_error
from ka.dataset import load_dataset
from physics import greybox

SETTINGS = ((0, 0.0), (100, 1.0), (100, 0.1), (300, 0.1), (300, 0.03), (300, 0.0))  # (steps, prior weight)


def scores(model, physics: Physics, arrays, steps: int, prior_weight: float) -> str:
    """The four errors of ``model`` on ``arrays`` after ``steps`` of refinement (0: none)."""
    x = jnp.asarray(model.normaliser(arrays.feature), jnp.float32)
    mass = jnp.asarray(arrays.feature[:, -1] - model.bottle.mass_empty_g, jnp.float32)
    if steps == 0:
        raw = jax.vmap(lambda xi: greybox.encode(model.params, xi))(x)
    else:
        raw = refine_liquids(
            model.params,
            physics,
            x,
            mass,
            jnp.asarray(arrays.angle_rad, jnp.float32),
            jnp.asarray(arrays.feature, jnp.float32),
            jnp.asarray(model.normaliser.std, jnp.float32),
            steps=steps,
            prior_weight=prior_weight,
        )
    q, lam, liquid = jax.vmap(
        lambda xi, ri, mi: greybox.predict_from_raw(
            model.params, xi, ri, mi, model.geom, physics.command, FLOW_T_S, STACKING_WIDTHS_MM
        )
    )(x, raw, mass)
    q, lam, has = np.asarray(q), np.asarray(lam), arrays.has_stacking
    flow = curve_error(q, arrays.flow_ml_s, FLOW_T_S).mean()
    stack = curve_error(lam[has], arrays.stacking_ml_cm[has], STACKING_WIDTHS_MM).mean() if has.any() else np.nan
    visc = np.median(
        np.abs(np.log10(np.asarray(liquid.apparent_viscosity_pa_s(10.0)) * 1000) - np.log10(arrays.viscosity_cp))
    )
    fill = np.mean(np.abs(np.asarray(liquid.fill_ml) - arrays.fill_ml) / arrays.fill_ml) * 100
    return f"{flow:.3f} / {stack:.3f} / {visc:.2f} / {fill:.1f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data/bench.h5"))
    p.add_argument("models", type=Path, nargs="+")
    args = p.parse_args()
    header = benchmeta.start(
        "refine_bench",
        "Test-time refinement settings",
        "For each grey-box model: the encoder alone and refinement (fit the sauce's parameters to its own "
        "exploration through the torque model, held near the encoder's estimate) at each (steps, prior "
        "weight), on the liquids the fit held out for early stopping (how the settings were chosen) and "
        "on the test liquids. Each cell: flow error ml/s / stacking error ml/cm / viscosity median "
        "|log10 error| / fill error %.",
    )
    ds = load_dataset(args.data)
    train, test = trial_arrays(ds, "train"), trial_arrays(ds, "test")
    columns = ["model", "liquids", *(f"steps {s}, prior {w:g}" if s else "encoder only" for s, w in SETTINGS)]
    print("| " + " | ".join(columns) + " |")
    print("|---|---|" + "---|" * len(SETTINGS))
    rows = []
    for path in args.models:
        model = load_model(path)
        held = json.loads((path / "config.json").read_text())["holdout_liquids"]
        physics = Physics(model.geom, model.normaliser)
        for label, arrays in (
            (f"held out: {', '.join(held)}", train.subset(np.isin(train.liquid_names, held))),
            ("test", test),
        ):
            row = [scores(model, physics, arrays, s, w) for s, w in SETTINGS]
            print(f"| {path} | {label} | " + " | ".join(row) + " |", flush=True)
            rows.append([str(path), label, *row])
    benchmeta.write(header, [benchmeta.table(f"Models fitted on {args.data}", columns, rows)])


if __name__ == "__main__":
    main()
