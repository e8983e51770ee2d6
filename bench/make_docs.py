"""Generate ``docs/benchmarks.md`` from the benchmark results (``bench/results/*.json``,
written by the ``bench/*.py`` scripts through ``bench/benchmeta.py``), so that a new run
changes data, not prose.

    python bench/make_docs.py            # write docs/benchmarks.md
    python bench/make_docs.py --check    # exit 1 if docs/benchmarks.md is not up to date

Exit status: 0 done (or up to date), 1 out of date (``--check``), 2 a result file that
does not follow ``ka.bench/1`` (the message names the file and the fix).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import benchmeta

DOC = benchmeta.REPO / "docs" / "benchmarks.md"
# Where each result goes on the page; results not listed follow in name order.
ORDER = (
    "report",
    "worlds",
    "worlds-test-line",
    "draw_window",
    "draw_window-meniscus",
    "sysid_flow_index",
    "bead_capacity",
    "stream_labels",
    "adapt_bench",
    "adapt_bench-read-widths",
    "adapt_bench-read-widths-seed10",
    "adapt_bench-springback",
    "adapt_bench-read-widths-springback",
    "adapt_bench-meniscus",
    "adapt_bench-read-widths-meniscus",
    "adapt_bench-train",
    "adapt_bench-read-widths-train-line",
    "adapt_bench-train-trend",
    "adapt_bench-read-widths-train-line-trend",
    "adapt_bench-read-widths-train-speed",
    "adapt_bench-read-widths-train-volume",
    "adapt_bench-read-widths-train-springback-line",
    "adapt_bench-read-widths-train-springback-volume",
    "adapt_bench-read-widths-train-springback-speed",
    "adapt_bench-read-widths-train-meniscus-line",
    "adapt_bench-read-widths-train-meniscus-volume",
    "adapt_bench-read-widths-train-meniscus-speed",
    "adapt_bench-test-line",
    "adapt_bench-test-line-read-widths",
    "adapt_bench-test-line-read-widths-seed10",
    "worlds_selection",
    "calibration_selection",
    "band_selection",
    "jobs_bench",
    "quickstart_install",
    "plan_bench",
    "loop_bench",
    "collect_bench",
    "greybox_bench",
    "greybox_bench_seeds",
    "fit_train_cache",
    "step_bench",
    "refine_bench",
    "predict_refine",
    "flow_noise_floor",
    "ode_compare",
)
# The evaluation report's figures, when python -m fit.report writes them in this format
# (named "report"); until it does, the page links to report/report.md only.
REPORT_RESULT = benchmeta.REPO / "report" / "report.json"


class ResultError(ValueError):
    """A result file that does not follow ``ka.bench/1``."""


def _check(doc: object, path: Path) -> dict:
    """``doc`` if it is a valid result read from ``path``; else :class:`ResultError`."""
    fix = "re-run its benchmark script or fix the file by hand (bench/benchmeta.py describes the format)"
    if not isinstance(doc, dict) or doc.get("format") != benchmeta.FORMAT:
        raise ResultError(f"{path}: not a {benchmeta.FORMAT} result (no 'format': '{benchmeta.FORMAT}'); {fix}")
    missing = [k for k in ("name", "title", "summary", "command", "machine", "tables") if k not in doc]
    if "run" not in doc and "measured" not in doc:
        missing.append("run or measured")
    if missing:
        raise ResultError(f"{path}: missing {', '.join(missing)}; {fix}")
    for t in doc["tables"]:
        if not isinstance(t, dict) or any(len(r) != len(t.get("columns", ())) for r in t.get("rows", ())):
            raise ResultError(f"{path}: a table whose rows do not match its columns; {fix}")
    return doc


def load_results(results_dir: Path, report_result: Path | None = REPORT_RESULT) -> list[dict]:
    """Every result in ``results_dir`` (and the report's, when it exists), in page order."""
    paths = sorted(results_dir.glob("*.json"))
    if report_result is not None and report_result.is_file():
        paths.append(report_result)
    docs = []
    for path in paths:
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ResultError(f"{path}: not readable as JSON ({exc}); re-run its benchmark script") from exc
        docs.append(_check(doc, path))
    rank = {name: i for i, name in enumerate(ORDER)}
    return sorted(docs, key=lambda d: (rank.get(d["name"], len(ORDER)), d["name"]))


def cell(value: object) -> str:
    """One table cell: None as a dash, numbers as written, '|' escaped."""
    if value is None:
        return "–"
    if isinstance(value, float):
        return format(value, "g")
    return str(value).replace("|", "\\|")


def machine_line(doc: dict) -> str:
    """Where and when ``doc`` was measured, in one sentence."""
    m = doc["machine"]
    if "measured" in doc:
        return (
            f"Measured in an earlier session ({doc['measured']}) and not re-run since: the figures are carried "
            f"over from the README of that commit. Machine as described then: {m.get('description', 'not recorded')}."
        )
    r = doc["run"]
    memory = f"{m['memory_gib']} GiB" if m.get("memory_gib") is not None else "memory not recorded"
    tree = " with uncommitted changes" if r.get("dirty") else ""
    end = f", {r['load_avg_1min_end']} at the end" if r.get("load_avg_1min_end") is not None else ""
    return (
        f"Machine: {m.get('cpu')}, {m.get('cores')} cores, {memory}, {m.get('os')}, Python {m.get('python')}, "
        f"JAX {m.get('jax')}. Run {r.get('date')} at commit {r.get('commit')}{tree}; 1-minute load average "
        f"{r.get('load_avg_1min')} at the start{end}."
    )


def render_result(doc: dict) -> list[str]:
    out = [f"## {doc['title']}", "", doc["summary"], "", f"Command: `{doc['command']}`  ", machine_line(doc), ""]
    for t in doc["tables"]:
        out += [f"*{t['caption']}*", ""]
        out.append("| " + " | ".join(cell(c) for c in t["columns"]) + " |")
        out.append("|" + "---|" * len(t["columns"]))
        out += ["| " + " | ".join(cell(v) for v in row) + " |" for row in t["rows"]]
        out.append("")
    return out


def render(results: list[dict]) -> str:
    """The whole page."""
    out = [
        "# Benchmarks",
        "",
        "<!-- Generated by `python bench/make_docs.py` from bench/results/*.json: edit the benchmark "
        "scripts or re-run them, not this file. -->",
        "",
        "Every figure here was measured on this project's own simulated cell (`sim/`, see "
        "[simulated-cell.md](simulated-cell.md)), not on a real robot, by the command shown with it, on the "
        "machine shown with it. The machines are shared: the load average at the start of each run is part "
        "of its timing. To update a figure, re-run its command (each `bench/*.py` script writes "
        "`bench/results/<name>.json`), then `python bench/make_docs.py`.",
        "",
        "## The paper's evaluation: every method side by side",
        "",
        "`python -m fit.report --data data/bench.h5 --out report/` fits every method (grey-box, paper MLP, "
        "PP, Simple, WF), scores their curves on the test sauces, draws 80 lines per method on the "
        "simulated cell and writes [report/report.md](../report/report.md) (committed) with its own command, "
        "machine and run time: curve errors, stroke-width errors, per-sauce errors, viscosity and fill "
        "estimates, data efficiency and timings.",
        "",
    ]
    for doc in results:
        out += render_result(doc)
    return "\n".join(out).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=benchmeta.RESULTS_DIR, help="folder of result JSON files")
    p.add_argument("--out", type=Path, default=DOC, help="the page to write or check")
    p.add_argument("--check", action="store_true", help="only check that --out is up to date")
    args = p.parse_args(argv)
    try:
        text = render(load_results(args.results))
    except ResultError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.check:
        current = args.out.read_text() if args.out.is_file() else None
        if current != text:
            print(
                f"error: {args.out} is not up to date with {args.results}; run python bench/make_docs.py",
                file=sys.stderr,
            )
            return 1
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    benchmeta.atomic_write_text(args.out, text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
