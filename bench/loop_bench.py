"""The simulated cell's 500 Hz loop in real time: period p50/p99/max and overruns over a
whole explore-then-draw run (``python -m run.draw --sim --realtime``, paced like the
real cell).

    python bench/loop_bench.py [--drawing data/drawings/heart.svg] [--runs-dir /tmp/loop_runs]

Prints the loop statistics from the run's outcome.json and the wall time, and writes them
to ``bench/results/loop_bench.json`` (``bench/benchmeta.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import benchmeta

from run.draw import main, parse_args


def run(drawing: str | None, runs_dir: Path) -> dict:
    what = ["--drawing", drawing] if drawing else ["--line-mm", "100", "--width-mm", "10"]
    t0 = time.perf_counter()
    rc = main(parse_args(["--sim", "--realtime", "--yes", *what, "--runs-dir", str(runs_dir)]))
    wall = time.perf_counter() - t0
    if rc != 0:
        sys.exit(f"error: run.draw exited {rc} (its message above); no result written")
    (run_dir,) = sorted(runs_dir.iterdir())[-1:]
    outcome = json.loads((run_dir / "outcome.json").read_text())
    return {"exit": rc, "wall_s": round(wall, 1), **outcome.get("loop", {})}


def result_table(result: dict, what: str) -> dict:
    """The loop statistics of one run as a ``benchmeta`` table."""
    return benchmeta.table(
        f"{what}, paced in real time",
        ["wall, s", "ticks", "period p50, ms", "p99, ms", "max, ms", "overruns"],
        [
            [
                result["wall_s"],
                result.get("ticks"),
                round(result.get("period_p50_ms", float("nan")), 3),
                round(result.get("period_p99_ms", float("nan")), 3),
                round(result.get("period_max_ms", float("nan")), 1),
                result.get("overruns"),
            ]
        ],
    )


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drawing")
    p.add_argument("--runs-dir", type=Path, default=None)
    a = p.parse_args()
    header = benchmeta.start(
        "loop_bench",
        "The simulated cell's 500 Hz loop in real time",
        "A whole explore-then-draw run with the loop paced like the robot's (run.draw --sim --realtime). "
        "An overrun is a tick that started more than one period late; Python's sleep + busy-wait pacing "
        "is not a real-time guarantee (the real cell gets that from the UR controller).",
    )
    runs = a.runs_dir or Path(tempfile.mkdtemp(prefix="loop_bench_"))
    result = run(a.drawing, runs)
    print(json.dumps(result, indent=1))
    what = f"run.draw --sim --drawing {a.drawing}" if a.drawing else "run.draw --sim, one 100 mm line of 10 mm"
    benchmeta.write(header, [result_table(result, what)], details=result)
