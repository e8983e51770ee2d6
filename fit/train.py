"""``python -m fit.train --data TRAIN.h5 --out MODEL_DIR [--method METHOD]``: fit a model on
the liquids with ``split = "train"`` of any ``ka.dataset/1`` file and write a
self-contained MODEL_DIR (``fit/model.py``). METHOD: ``greybox`` (default), the paper's
``paper-mlp``, or its baselines ``pp``, ``simple``, ``wf`` (DATA_FORMAT.md §5)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fit.data import FitDataError, TrialArrays, trial_arrays, with_flow_operators
from fit.model import METHODS, Model, ModelError, base_config, greybox_files, write_model_dir
from ka.dataset import load_dataset
from ka.dataset_records import Dataset, DatasetError

# Fewer optimisation steps / epochs for --fast (tests, demos); the defaults are the real fits.
FAST_MLP_EPOCHS = 60


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m fit.train", description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="training dataset (ka.dataset/1)")
    p.add_argument("--out", type=Path, required=True, help="model directory to write")
    p.add_argument("--method", default="greybox", choices=METHODS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--fraction",
        type=float,
        default=1.0,
        help="use this fraction of the training trials, spread evenly over the liquids (data-efficiency studies)",
    )
    p.add_argument("--fast", action="store_true", help="fewer optimisation steps (tests, demos)")
    p.add_argument(
        "--ensemble",
        type=int,
        default=None,
        metavar="K",
        help=(
            "greybox: average K fits with seeds SEED … SEED+K-1 (fitted at once, a thread each; "
            "default 3, 1 with --fast)"
        ),
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = p.parse_args(argv)
    if args.ensemble is not None and (args.ensemble < 1 or args.method != "greybox"):
        p.error("--ensemble K: a whole number 1 or more, with --method greybox")
    return args


def subsample(arrays, fraction: float, seed: int):
    """A random ``fraction`` of the trials, spread evenly over the liquids: each liquid
    keeps ``floor(fraction · n / n_liquids)`` trials (all of them if it has fewer), and
    the rest of the quota goes to randomly chosen liquids, one more trial each. Uniform
    sampling would drop whole liquids (10 % of the benchmark's 420 lost 1–3 of its 20),
    and a liquid with no trial is one the encoder never sees."""
    if not 0.0 < fraction <= 1.0:
        raise FitDataError(f"--fraction {fraction} must be in (0, 1]")
    if fraction == 1.0:
        return arrays
    rng = np.random.default_rng(seed)
    names = np.asarray(arrays.liquid_names)
    # Each liquid's trials in a random order; take from the front.
    order = {name: rng.permutation(np.flatnonzero(names == name)) for name in arrays.liquids}
    quota = max(1, int(round(fraction * len(names))))
    share = quota // len(order)
    taken = {name: min(share, len(idx)) for name, idx in order.items()}
    while sum(taken.values()) < quota:
        open_ = [name for name, idx in order.items() if taken[name] < len(idx)]
        for name in rng.permutation(open_)[: quota - sum(taken.values())]:
            taken[name] += 1
    keep = np.zeros(len(names), dtype=bool)
    for name, idx in order.items():
        keep[idx[: taken[name]]] = True
    return arrays.subset(keep)


def greybox_config(fast: bool, seed: int):
    """The grey-box fit configuration (``--fast``: the reduced one of the tests and demos, a
    single fit instead of the default ensemble)."""
    from fit.greybox_fit import FitConfig

    cfg = FitConfig(seed=seed)
    if fast:
        cfg = dataclasses.replace(
            cfg, sysid_steps=80, encoder_steps=300, finetune_steps=60, eval_every=10, ensemble_members=1
        )
    return cfg


def fit_model(
    method: str,
    ds: Dataset,
    arrays: TrialArrays,
    *,
    seed: int = 0,
    fast: bool = False,
    greybox_cfg=None,
    mlp_epochs: int | None = None,
    **extra,
) -> tuple[Model, dict[str, bytes | str]]:
    """Fit ``method`` on the train trials ``arrays`` of ``ds``: the model (ready to predict)
    and its MODEL_DIR files. ``extra`` goes into config.json."""
    if method not in METHODS:
        raise ModelError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    bottle, profile = ds.bottle, ds.squeeze_profile
    if method == "greybox":
        from fit.greybox_fit import fit_greybox
        from fit.model import EnsembleModel, GreyBoxModel, side_by_side
        from physics.params import geometry_of

        cfg = greybox_cfg or greybox_config(fast, seed)
        k = cfg.ensemble_members
        if not (isinstance(k, int) and k >= 1):
            raise ModelError(f"ensemble_members {k!r}: give a whole number of fits, 1 or more")
        geom = geometry_of(bottle, profile)
        if cfg.spline_observation and arrays.flow_operator is None:
            from physics.nozzle import time_grid

            arrays = with_flow_operators(arrays, ds, time_grid(geom))
        # Member m is the fit with seed + m: its own held-out liquids, start and minibatches.
        member_cfgs = [dataclasses.replace(cfg, seed=cfg.seed + m) for m in range(k)]

        def fit_member(m: int, shared=None):
            return fit_greybox(arrays, geom, member_cfgs[m], shared)

        # Each member is the same computation as alone, bit for bit, in its own thread.
        if cfg.ensemble_shared_sysid:  # the others start from the first's identification
            first = fit_member(0)
            results = [first, *side_by_side(lambda m: fit_member(m, first.identified), list(range(1, k)))]
        else:
            # All at once, a thread each even past the cores (a member often waits on the GIL
            # or on a compilation): the first to reach a program compiles it and the others
            # wait for it (fit.greybox_fit.shared_program). Three warm on a 2-core CPU: 39 s
            # (bench/fit_bench.py at fe40378; 44 s at 9e657a6, the first alone and then the
            # others, on another day of the same machine).
            results = side_by_side(fit_member, list(range(k)), workers=k)
        members: list[GreyBoxModel] = []
        files: dict[str, bytes | str] = {}
        for m, (result, member_cfg) in enumerate(zip(results, member_cfgs)):
            config = base_config(
                bottle,
                profile,
                result.normaliser,
                seed + m,
                fit=dataclasses.asdict(member_cfg),
                holdout_liquids=result.holdout,
                fit_seconds=round(result.fit_seconds, 2),  # this member's own fit (they overlap)
                **({"uncertainty": result.bands.to_json()} if result.bands is not None else {}),
                **(
                    {"encoder_error_raw": [[round(float(v), 8) for v in row] for row in result.encoder_error]}
                    if result.encoder_error is not None
                    else {}
                ),
                **({"ensemble_members": [f"members/{j}" for j in range(1, k)]} if m == 0 and k > 1 else {}),
                **extra,
            )
            members.append(GreyBoxModel(result.params, config))
            prefix = "" if m == 0 else f"members/{m}/"
            files.update(
                {prefix + n: c for n, c in greybox_files(result.params, config, result.log, result.sysid).items()}
            )
        return (members[0] if k == 1 else EnsembleModel(members)), files
    if method in ("paper-mlp", "pp"):
        from fit.baselines.paper_mlp import EPOCHS, fit_mlp_method

        epochs = mlp_epochs or (FAST_MLP_EPOCHS if fast else EPOCHS)
        return fit_mlp_method(method, arrays, bottle, profile, seed, epochs, **extra)
    if method == "simple":
        from fit.baselines.simple import fit_simple

        return fit_simple(arrays, bottle, profile, seed, **extra)
    from fit.baselines.wf import fit_wf

    return fit_wf(ds, arrays.ids, arrays.flow_ml_s, seed, **extra)


def greybox_skipped_steps(files: dict[str, bytes | str]) -> int:
    """Optimiser steps a grey-box fit (every member, every stage) skipped on a non-finite loss
    or gradient, read from the model files' training logs."""
    from fit.greybox_fit import skipped_steps

    logs = [json.loads(text) for name, text in files.items() if name.endswith("training_log.json")]
    return sum(sum(skipped_steps(log).values()) for log in logs)


def main(args: argparse.Namespace) -> int:
    if args.out.exists() and not args.overwrite:
        print(f"error: {args.out} exists; pass --overwrite to replace it or choose another --out", file=sys.stderr)
        return 2
    try:
        ds = load_dataset(args.data)
        arrays = subsample(trial_arrays(ds, "train"), args.fraction, args.seed)
        t0 = time.perf_counter()
        greybox_cfg = None
        if args.ensemble is not None:
            greybox_cfg = dataclasses.replace(greybox_config(args.fast, args.seed), ensemble_members=args.ensemble)
        model, files = fit_model(
            args.method,
            ds,
            arrays,
            seed=args.seed,
            fast=args.fast,
            greybox_cfg=greybox_cfg,
            train_data={
                "path": str(args.data),
                "source": ds.source,
                "trials": len(arrays.ids),
                "liquids": arrays.liquids,
            },
        )
        seconds = time.perf_counter() - t0
        write_model_dir(args.out, files, overwrite=args.overwrite)
    except (DatasetError, FitDataError, ModelError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    extra = ""
    if args.method == "greybox":
        members = getattr(model, "members", (model,))
        holdouts = ["/".join(m.config.document.get("holdout_liquids") or []) or "none" for m in members]
        extra = f" (hold-out for early stopping: {'; '.join(holdouts)})"
        if len(members) > 1:
            extra = f", an ensemble of {len(members)} fits{extra}"
    print(
        f"wrote {args.out}: {args.method} model fitted on {len(arrays.ids)} trials of "
        f"{len(arrays.liquids)} liquids in {seconds:.1f} s{extra}"
    )
    skipped = greybox_skipped_steps(files) if args.method == "greybox" else 0
    if skipped:
        print(
            f"note: {skipped} optimiser step(s) skipped on a non-finite loss or gradient "
            "(training_log.json, 'skipped'); a fit that skips many may be worse than it should be"
        )
    return 0


if __name__ == "__main__":
    from ka.jax_cache import enable_compilation_cache

    enable_compilation_cache()  # the second run on this machine skips compilation
    sys.exit(main(parse_args()))
