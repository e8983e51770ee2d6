"""Wall time of ``python -m fit.train`` (the grey-box fit), each run its own process: one
fit (``--ensemble 1``) and an ensemble of three (the default, ``--ensemble 3``), cold (an
empty JAX compilation cache) and warm (the cache the earlier runs filled), and a fit on
another dataset of the same cell once the cache is warm (``--other``: another world's
benchmark). Issue 13's target: a fit <= 60 s on this 2-core CPU.

    python bench/fit_bench.py [--data data/bench.h5] [--other data/worlds/meniscus-seed0.h5]

The fit's own time is the one the command reports (the members of an ensemble run at
once, a thread each); the command's time adds start-up, the dataset's loading and
writing MODEL_DIR. Writes ``bench/results/fit_train_cache.json``.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
from pathlib import Path

import benchmeta

TARGET_FIT_S = 60.0


def fit_seconds(stdout: str) -> float:
    """The fit's own time that ``fit.train`` reports ("... fitted on N trials of L liquids
    in X s"), s: an ensemble's members run at once, so theirs do not add up."""
    found = re.search(r"fitted on \d+ trials of \d+ liquids in ([0-9.]+) s", stdout)
    if found is None:
        sys.exit(f"error: fit.train did not report its fit time:\n{stdout.strip()[-2000:]}")
    return float(found.group(1))


def timed_fit(data: Path, out: Path, ensemble: int, env: dict[str, str]) -> tuple[float, float]:
    """(the fit's own time, the command's wall time), s, of one ``fit.train`` process;
    exits with its output when it fails."""
    argv = ["-m", "fit.train", "--data", str(data), "--out", str(out), "--overwrite", "--ensemble", str(ensemble)]
    stdout, wall = benchmeta.timed_python(argv, env)
    return fit_seconds(stdout), wall


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data/bench.h5"))
    p.add_argument(
        "--other",
        type=Path,
        default=Path("data/worlds/meniscus-seed0.h5"),
        help="another dataset of the same cell, fitted once the cache is warm (skipped when missing)",
    )
    args = p.parse_args()
    if not (benchmeta.REPO / args.data).is_file():
        sys.exit(f"error: no dataset {args.data}; make it with python -m run.collect --sim --out {args.data}")
    header = benchmeta.start(
        "fit_train_cache",
        "Grey-box fit with the compilation cache",
        "fit.train keeps JAX's compiled programs on disk (ka/jax_cache.py: ~/.cache/kitchen-artist/jax, or "
        "KA_JAX_CACHE_DIR; 'off' turns it off). The compiled fit does not depend on the data (the feature "
        "normaliser is data of the compiled step, not a constant of it), so an ensemble's members (fitting at "
        "once, a thread each) share one compilation, and a fit on another dataset of the same cell runs from the "
        "cache. Each row is one process.",
    )
    rows = []
    with tempfile.TemporaryDirectory(prefix="fit_bench_") as tmp:
        scratch = Path(tmp)
        env = {**os.environ, "KA_JAX_CACHE_DIR": str(scratch / "jax-cache"), "TQDM_DISABLE": "1"}
        runs = [
            ("one fit, cold cache", args.data, 1),
            ("one fit, warm", args.data, 1),
            ("ensemble of 3, warm", args.data, 3),
        ]
        if (benchmeta.REPO / args.other).is_file():
            runs.append((f"one fit on {args.other.name} (another dataset of the cell), warm", args.other, 1))
        else:
            print(f"no {args.other}: the other dataset's fit is skipped")
        for label, data, k in runs:
            fit_s, wall = timed_fit(data, scratch / "model", k, env)
            print(f"{label}: fit {fit_s:.1f} s, command {wall:.1f} s")
            rows.append([label, f"`{data}`", round(fit_s, 1), round(wall, 1), TARGET_FIT_S])
        # An ensemble with a cold cache: its first member compiles, the others reuse it.
        env["KA_JAX_CACHE_DIR"] = str(scratch / "jax-cache-2")
        fit_s, wall = timed_fit(args.data, scratch / "model", 3, env)
        print(f"ensemble of 3, cold cache: fit {fit_s:.1f} s, command {wall:.1f} s")
        rows.insert(2, ["ensemble of 3, cold cache", f"`{args.data}`", round(fit_s, 1), round(wall, 1), TARGET_FIT_S])
    benchmeta.write(
        header,
        [
            benchmeta.table(
                "fit.train per process (`python -m fit.train --data DATA --out M --ensemble K`)",
                ["run", "data", "fit, s", "whole command, s", "target (fit), s"],
                rows,
            )
        ],
    )


if __name__ == "__main__":
    main()
