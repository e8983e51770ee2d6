"""The simulated cell's 500 Hz loop in real time: period p50/p99/max and overruns over a
whole explore-then-draw run (``python -m run.draw --sim --realtime``, paced like the
real cell).

    python bench/loop_bench.py [--drawing data/drawings/heart.svg] [--runs-dir /tmp/loop_runs]

Prints the loop statistics from the run's outcome.json and the wall time.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from run.draw import main, parse_args


def run(drawing: str | None, runs_dir: Path) -> dict:
    what = ["--drawing", drawing] if drawing else ["--line-mm", "100", "--width-mm", "10"]
    t0 = time.perf_counter()
    rc = main(parse_args(["--sim", "--realtime", "--yes", *what, "--runs-dir", str(runs_dir)]))
    wall = time.perf_counter() - t0
    (run_dir,) = sorted(runs_dir.iterdir())[-1:]
    outcome = json.loads((run_dir / "outcome.json").read_text())
    return {"exit": rc, "wall_s": round(wall, 1), **outcome.get("loop", {})}


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drawing")
    p.add_argument("--runs-dir", type=Path, default=None)
    a = p.parse_args()
    runs = a.runs_dir or Path(tempfile.mkdtemp(prefix="loop_bench_"))
    result = run(a.drawing, runs)
    print(json.dumps(result, indent=1))
    sys.exit(result["exit"])
