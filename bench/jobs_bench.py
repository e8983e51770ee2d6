"""Wall time of the small jobs a user runs most, each as its own process (start-up,
imports and compilation included): planning one line from a recorded exploration
(``run.draw --plan-only``) and the quick start's heart on the simulated cell
(``run.draw --sim``), and the first calibrated on the recorded trial's own squeeze
(``--calibrate-from``). Issue 14's targets on a warm machine: <= 3 s and <= 10 s; issue
15's calibration <= 5 s per sauce on top of the plan.

    python bench/jobs_bench.py [--data data/bench.h5] [--trial t00420] [--repeat 3]

Each job runs once cold (an empty JAX compilation cache in a temporary folder, given
to the job as ``KA_JAX_CACHE_DIR``), then ``--repeat`` times warm (the same cache; the
operating system's file cache warm too). Writes ``bench/results/jobs_bench.json``
(``bench/benchmeta.py``). ``--data`` comes from ``python -m run.collect --sim --out
data/bench.h5``.
"""

from __future__ import annotations

import argparse
import os
import shlex
import statistics
import sys
import tempfile
from pathlib import Path

import benchmeta

TARGET_S = {"plan-only": 3.0, "sim-heart": 10.0, "plan-only-calibrated": 8.0}


def job_commands(data: Path, trial: str, scratch: Path) -> dict[str, list[str]]:
    """The jobs' command lines (arguments after ``python``), writing under ``scratch``."""
    jobs = {
        "plan-only": [
            "-m",
            "run.draw",
            "--model",
            "data/models/greybox-sim",
            "--explore-from",
            f"{data}:{trial}",
            "--line-mm",
            "100",
            "--width-mm",
            "10",
            "--plan-only",
            "--overwrite",
            "--out",
            str(scratch / "plan.json"),
        ],
        "sim-heart": [
            "-m",
            "run.draw",
            "--sim",
            "--drawing",
            "data/drawings/heart.svg",
            "--yes",
            "--runs-dir",
            str(scratch / "runs"),
        ],
    }
    jobs["plan-only-calibrated"] = [*jobs["plan-only"], "--calibrate-from", f"{data}:{trial}"]
    return jobs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data/bench.h5"))
    p.add_argument("--trial", default="t00420", help="the recorded exploration --plan-only plans from")
    p.add_argument("--repeat", type=int, default=3, help="warm runs of each job")
    args = p.parse_args()
    if args.repeat < 1:
        sys.exit(f"error: --repeat must be at least 1, got {args.repeat}")
    if not (benchmeta.REPO / args.data).is_file():
        sys.exit(f"error: no dataset {args.data}; make it with python -m run.collect --sim --out {args.data}")
    header = benchmeta.start(
        "jobs_bench",
        "The small jobs, each as a fresh process",
        "Wall time of one process per job, start-up, imports and compilation included: cold with an empty "
        "JAX compilation cache, then warm with the cache the cold run filled.",
    )
    rows = []
    with tempfile.TemporaryDirectory(prefix="jobs_bench_") as tmp:
        scratch = Path(tmp)
        env = {**os.environ, "KA_JAX_CACHE_DIR": str(scratch / "jax-cache")}
        for name, argv in job_commands(args.data, args.trial, scratch).items():
            cold = benchmeta.timed_python(argv, env)[1]
            warm = [benchmeta.timed_python(argv, env)[1] for _ in range(args.repeat)]
            print(f"{name}: cold {cold:.1f} s, warm median {statistics.median(warm):.1f} s, best {min(warm):.1f} s")
            shown = shlex.join(a.replace(str(scratch), "TMP") for a in argv)
            rows.append(
                [
                    f"`python {shown}`",
                    round(cold, 1),
                    round(statistics.median(warm), 1),
                    round(min(warm), 1),
                    args.repeat,
                    TARGET_S[name],
                ]
            )
    benchmeta.write(
        header,
        [
            benchmeta.table(
                "Wall time per process, s (TMP: a temporary folder)",
                ["job", "cold, s", "warm median, s", "warm best, s", "warm runs", "target (warm), s"],
                rows,
            )
        ],
    )


if __name__ == "__main__":
    main()
