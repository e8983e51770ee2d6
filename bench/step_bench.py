"""Time of one training step: loss, gradient and Adam update of the squeeze, stacking
and torque models on a minibatch of trials (the step system identification and the
end-to-end stage repeat, 300 times each).

    python bench/step_bench.py --data data/bench.h5 [--batch 64] [--repeats 30]

Prints the compilation (with the first call) and the min / median step time over
``repeats`` random minibatches of the dataset's train trials, and writes them to
``bench/results/step_bench.json`` (``bench/benchmeta.py``).
"""

from __future__ import annotations

import argparse
import time

import benchmeta
import jax
import jax.numpy as jnp
import numpy as np

from fit.data import Normaliser, trial_arrays
from fit.greybox_fit import Batch, FitConfig, Physics, Stage, _initial_raw, stage_loss, train_step
from ka.dataset import load_dataset
from physics import greybox
from physics.params import geometry_of


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--batch", type=int, default=FitConfig.batch_size)
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    header = benchmeta.start(
        "step_bench",
        "One training step of the grey-box fit",
        "Loss, gradient and Adam update of the squeeze, stacking and torque models on a minibatch of "
        "train trials: the step that system identification and the end-to-end stage repeat.",
    )

    ds = load_dataset(args.data)
    arrays = trial_arrays(ds, "train")
    norm = Normaliser.fit(arrays.feature)
    physics = Physics(geometry_of(ds.bottle, ds.squeeze_profile), norm)
    params = greybox.init_params(jax.random.PRNGKey(0), arrays.feature.shape[1])
    full = Batch.of(arrays, norm)
    rng = np.random.default_rng(0)
    # Liquids spread around the middling start, so the batch mixes flowing and held sauces.
    raw = jnp.asarray(_initial_raw() + 0.5 * rng.normal(size=(len(arrays.liquids), 5)), jnp.float32)

    opt, step = train_step(stage_loss(physics, FitConfig.feature_weight))
    state = opt.init((raw, params))
    stage = Stage.for_system_identification()
    lr = np.float32(FitConfig.sysid_lr)

    def run(idx):
        return jax.block_until_ready(step((raw, params), state, full, idx, lr, stage))

    size = min(args.batch, full.size)
    t0 = time.perf_counter()
    run(jnp.arange(size))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
        idx = jnp.asarray(rng.choice(full.size, size, replace=False))
        t0 = time.perf_counter()
        run(idx)
        times.append(time.perf_counter() - t0)
    print(
        f"batch {size}: compile + first call {compile_s:.2f} s; step min {min(times) * 1e3:.1f} ms, "
        f"median {np.median(times) * 1e3:.1f} ms over {args.repeats}"
    )
    benchmeta.write(
        header,
        [
            benchmeta.table(
                f"{args.data}, batch of {size} trials, {args.repeats} steps",
                ["compile + first call, s", "step min, ms", "step median, ms"],
                [[round(compile_s, 2), round(min(times) * 1e3, 1), round(float(np.median(times)) * 1e3, 1)]],
            )
        ],
    )


if __name__ == "__main__":
    main()
