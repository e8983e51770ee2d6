"""Benchmark results as JSON files (``ka.bench/1``), the one source of every measured figure.

Each benchmark script calls :func:`start` before it measures (the machine, the command, the
git commit and the 1-minute load average at that moment: the machine may be shared, so the
load is part of an honest timing) and :func:`write` after, which writes
``bench/results/<name>.json`` atomically. ``python bench/make_docs.py`` renders every such
file into ``docs/benchmarks.md``, so a new run changes data, not prose.

A result file::

    {"format": "ka.bench/1", "name": "plan_bench", "title": "...", "summary": "...",
     "command": "python bench/plan_bench.py --repeat 5",
     "machine": {"cpu": "...", "cores": 2, "memory_gib": 23.5, "os": "...",
                 "python": "3.11.7", "jax": "0.10.2"},
     "run": {"date": "2026-12-17T09:40:00+00:00", "commit": "6eca434", "dirty": true,
             "load_avg_1min": 1.6, "load_avg_1min_end": 2.1},
     "tables": [{"caption": "...", "columns": ["...", ...], "rows": [[...], ...]}],
     "details": {...}}

A figure carried over from an earlier session instead of re-measured has no ``run`` but
``"measured": "<date>, commit <hash>"`` and a ``machine`` of ``{"description": "..."}``
as it was described then; the generated page says so.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

from ka.files import atomic_write, atomic_write_json

FORMAT = "ka.bench/1"
REPO = Path(__file__).resolve().parent.parent
RESULTS_DIR = REPO / "bench" / "results"


def _first_field(path: str, key: str) -> str | None:
    """The value of the first ``key: value`` line of a /proc file, or None (not Linux)."""
    try:
        for line in Path(path).read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip() == key:
                return value.strip()
    except OSError:
        return None
    return None


def machine() -> dict:
    """What the figures were measured on: CPU model, cores, memory (GiB), OS, Python and
    JAX versions (read from the installed package, without importing JAX)."""
    mem_kb = _first_field("/proc/meminfo", "MemTotal")
    try:
        jax_version = importlib.metadata.version("jax")
    except importlib.metadata.PackageNotFoundError:
        jax_version = None
    return {
        "cpu": _first_field("/proc/cpuinfo", "model name") or platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "memory_gib": round(int(mem_kb.split()[0]) / 2**20, 1) if mem_kb else None,
        "os": f"{platform.system()} {platform.release()} {platform.machine()}",
        "python": platform.python_version(),
        "jax": jax_version,
    }


# What the benchmarks write (results, the report, the generated docs): not code.
OUTPUT_PATHS = ("bench/results", "report", "docs/benchmarks.md")


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def run_context() -> dict:
    """When and on what code a run starts: UTC date, git commit (short), whether the
    working tree had uncommitted changes, and the 1-minute load average now. The
    benchmarks' own outputs (:data:`OUTPUT_PATHS`) do not count as changes: a run
    regenerating results after another is still a run of the committed code."""
    status = _git("status", "--porcelain", "--untracked-files=no", "--", ".", *(f":!{p}" for p in OUTPUT_PATHS))
    return {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "commit": _git("rev-parse", "--short", "HEAD"),
        "dirty": None if status is None else bool(status),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }


def command_line(argv: list[str] | None = None) -> str:
    """The command that ran this script, as a user would type it from the repository
    root: ``python bench/<script>.py <args>``."""
    argv = sys.argv if argv is None else argv
    script = Path(argv[0]).resolve()
    try:
        shown = script.relative_to(REPO).as_posix()
    except ValueError:
        shown = argv[0]
    return shlex.join(["python", shown, *argv[1:]])


def timed_python(argv: list[str], env: dict[str, str] | None = None) -> tuple[str, float]:
    """Run ``python argv`` from the repository root (``env``: its environment, default this
    one's): (its standard output, its wall time, s). Exits with the command's error output
    when it fails: a failed run has no time."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, *argv], cwd=REPO, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        sys.exit(f"error: `python {shlex.join(argv)}` exited {done.returncode}:\n{done.stderr.strip()[-2000:]}")
    return done.stdout, wall


def start(name: str, title: str, summary: str, argv: list[str] | None = None) -> dict:
    """The header of a result, taken before measuring (the load average belongs to the
    start of the run). ``name`` is the result file's stem."""
    return {
        "format": FORMAT,
        "name": name,
        "title": title,
        "summary": summary,
        "command": command_line(argv),
        "machine": machine(),
        "run": run_context(),
    }


def table(caption: str, columns: list[str], rows: list[list]) -> dict:
    """One table of a result: ``rows`` of plain values (str, int, float or None), one per
    column."""
    if any(len(r) != len(columns) for r in rows):
        raise ValueError(f"table {caption!r}: every row needs {len(columns)} values")
    return {"caption": caption, "columns": columns, "rows": rows}


def write(header: dict, tables: list[dict], details: dict | None = None, out: Path | None = None) -> Path:
    """Write the result (``header`` from :func:`start`, its tables, any raw details) to
    ``out`` (default ``bench/results/<name>.json``) atomically; returns the path."""
    path = out or RESULTS_DIR / f"{header['name']}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    # The load at the end too: a run that other work overlapped shows it here.
    doc = {**header, "run": {**header["run"], "load_avg_1min_end": round(os.getloadavg()[0], 2)}, "tables": tables}
    if details is not None:
        doc["details"] = details
    atomic_write_json(path, doc, indent=1)
    print(f"wrote {path}")
    return path


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (``ka.files.atomic_write``)."""

    def write_to(tmp: str) -> None:
        Path(tmp).write_text(text)

    atomic_write(path, write_to)
