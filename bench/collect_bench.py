"""Wall time of collecting the benchmark dataset on the simulated cell
(``python -m run.collect --sim``, the paper's protocol: 440 trials and the stacking
streams), as one process into a temporary folder.

    python bench/collect_bench.py [--jobs N] [--seed 0]

Writes ``bench/results/collect_bench.json`` (``bench/benchmeta.py``): the wall time, the
trial count and the file's size. The dataset itself is deleted afterwards; make the one
the other benchmarks read with ``python -m run.collect --sim --out data/bench.h5``.
"""

from __future__ import annotations

import argparse
import shlex
import tempfile
from pathlib import Path

import benchmeta

from ka.dataset import load_dataset


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: run.collect's)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    header = benchmeta.start(
        "collect_bench",
        "Collecting the benchmark dataset",
        "python -m run.collect --sim: 20 train liquids x 21 fills, 5 test liquids x 4 fills and the "
        "stacking streams, written as one ka.dataset/1 file; wall time of the whole process.",
    )
    with tempfile.TemporaryDirectory(prefix="collect_bench_") as tmp:
        out = Path(tmp) / "bench.h5"
        argv = ["-m", "run.collect", "--sim", "--out", str(out), "--seed", str(args.seed)]
        if args.jobs is not None:
            argv += ["--jobs", str(args.jobs)]
        _, wall = benchmeta.timed_python(argv)
        ds = load_dataset(out)
        size_mb = out.stat().st_size / 1e6
        n_stacking = sum(1 for liquid in ds.liquids.values() if liquid.stacking is not None)
        shown = shlex.join(a.replace(str(out), "TMP/bench.h5") for a in argv)
    print(f"{len(ds.trials)} trials in {wall:.1f} s, {size_mb:.0f} MB")
    benchmeta.write(
        header,
        [
            benchmeta.table(
                f"`python {shown}` (TMP: a temporary folder)",
                ["wall, s", "trials", "liquids", "liquids with stacking streams", "file, MB"],
                [[round(wall, 1), len(ds.trials), len(ds.liquids), n_stacking, round(size_mb)]],
            )
        ],
    )


if __name__ == "__main__":
    main()
