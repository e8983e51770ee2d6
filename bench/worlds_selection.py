"""The record of how the grey-box's fit settings were chosen: on held-out *train* liquids of
every world, never on the test sauces (issue 13's rule).

    python bench/worlds_selection.py VALIDATION.json [VALIDATION.json ...] [--out PATH] [--append]

Each input is a ``python bench/worlds.py --validate --greybox KEY=VALUE ... --out FILE`` result
(the train liquids at ``bench/worlds.py``'s ``VALIDATION_POSITIONS`` play the test sauces, the
test sauces are dropped). This merges them into one table — setting, world, the errors
against the noise-free truth, viscosity, band coverage and the band widening each world would
need — and writes ``bench/results/worlds_selection.json`` (rendered by
``python bench/make_docs.py``), keeping each run's command, machine and commit in its details.
``--append`` adds the runs' rows to the table already written, whose inputs (scratch files of
earlier sessions) need not be here any more; its command then lists every input.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import benchmeta
import numpy as np

from fit.evaluate import ORACLE, TRUE_FLOW, TRUE_STACKING


def _fmt(x: object, digits: int = 3) -> float | None:
    return None if not isinstance(x, (int, float)) or not np.isfinite(x) else round(float(x), digits)


def setting_label(doc: dict, method: str = "greybox") -> str:
    """The grey-box overrides of a validation run, as ``KEY=VALUE`` pairs with the commit it
    ran at (the defaults under them change), after the run's own label (``bench/worlds.py
    --label``, e.g. an experiment's branch) with that commit, or else the defaults of that
    commit; a calibrated method's label names it and the calibration's steps where the run
    set them."""
    config = doc.get("details", {}).get("config", {})
    overrides = config.get("greybox") or {}
    commit = (doc.get("run") or {}).get("commit")
    named = [f"{config['label']} (commit {commit})"] if config.get("label") else []
    label = ", ".join(named + [f"{k}={v}" for k, v in overrides.items()]) or f"defaults of commit {commit}"
    if overrides and not named and commit:  # a setting measured again at another commit is another row
        label = f"{label} (commit {commit})"
    if config.get("fold"):  # another set of held-out liquids (bench/worlds.py --fold)
        label = f"{label} [fold {config['fold']}]"
    if method == "greybox":
        return label
    steps = config.get("calibrate_steps")
    return f"{label}; {method}" + ("" if steps is None else f", {steps} steps")


def rows_of(doc: dict) -> list[list]:
    """One row per world and method of one validation run."""
    rows = []
    for world, w in doc["details"]["worlds"].items():
        for method, s in w["scores"].items():
            # The oracle and the attribution line sets (bench/worlds.py --attribute) are not settings.
            if method == ORACLE or method.endswith((TRUE_STACKING, TRUE_FLOW)):
                continue
            label = "(paper MLP)" if method == "paper-mlp" else setting_label(doc, method)
            rows.append(
                [
                    label,
                    world,
                    _fmt(s.get("flow_truth_ml_s")),
                    _fmt(s.get("stacking_truth_ml_cm")),
                    _fmt(s.get("width_error_pct"), 1),
                    _fmt(s.get("viscosity_log10_median"), 2),
                    _fmt(s.get("sysid_viscosity_log10_median"), 2),
                    _fmt(s.get("band_coverage_flow"), 2),
                    _fmt(s.get("band_coverage_stacking"), 2),
                    _fmt(s.get("band_scale_for_level_flow"), 2),
                    _fmt(s.get("band_scale_for_level_stacking"), 2),
                    _fmt(s.get("width_band_coverage_extremes"), 2),
                    _fmt(s.get("width_band_coverage_quadrature"), 2),
                ]
            )
    return rows


_FOLD_TAG = re.compile(r"^(.*?) \[fold (\d+)\](.*)$")
FOLDS = 3  # bench/worlds.py's VALIDATION_FOLDS
MEAN_COLUMNS = (2, 3, 4, 5)  # flow, stacking, width, viscosity: the columns averaged over the folds
WIDTH_COLUMN = 4


def setting_and_fold(label: str) -> tuple[str, int]:
    """A row's setting without its fold tag, and the fold (0 when the label names none):
    ``"x=1 [fold 2]; greybox-calibrated"`` is ``("x=1; greybox-calibrated", 2)``."""
    m = _FOLD_TAG.match(label)
    return (m.group(1) + m.group(3), int(m.group(2))) if m else (label, 0)


def fold_means(rows: list[list]) -> list[list]:
    """Per setting and world measured on every fold (the latest row of each: a setting
    measured again replaces its earlier row), the mean of the flow, stacking, width and
    viscosity errors over the folds, and the folds' widths: one fold's four liquids move the
    width error by 10-20 points from fold to fold, so settings are compared on these.
    Settings whose rows are the same numbers (the defaults of commits that did not change
    them) are one row, labelled with all their names."""
    latest: dict[tuple[str, str, int], list] = {}
    for row in rows:
        setting, fold = setting_and_fold(str(row[0]))
        if not setting.startswith("(paper MLP)"):
            latest[(setting, str(row[1]), fold)] = row
    measured: dict[str, list[list]] = {}
    for setting, world in dict.fromkeys((s, w) for s, w, _ in latest):
        folds = [latest[(setting, world, k)] for k in range(FOLDS) if (setting, world, k) in latest]
        if len(folds) < FOLDS:
            continue
        means = []
        for col in MEAN_COLUMNS:
            values = [r[col] for r in folds]
            ok = all(isinstance(v, (int, float)) for v in values)
            means.append(_fmt(float(np.mean(values)), 1 if col == WIDTH_COLUMN else 3) if ok else None)
        widths = " / ".join("–" if r[WIDTH_COLUMN] is None else f"{r[WIDTH_COLUMN]:.1f}" for r in folds)
        measured.setdefault(setting, []).append([world, *means, widths])
    names: dict[str, list[str]] = {}  # the settings' numbers, as text -> their names
    for setting, world_rows in measured.items():
        names.setdefault(json.dumps(world_rows), []).append(setting)
    return [[" = ".join(group), *r] for key, group in names.items() for r in json.loads(key)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path, nargs="+", help="bench/worlds.py --validate result files")
    p.add_argument("--out", type=Path, default=None, help="default bench/results/worlds_selection.json")
    p.add_argument("--append", action="store_true", help="add the runs' rows to the table already in --out")
    args = p.parse_args(argv)
    docs = [json.loads(path.read_text()) for path in args.runs]
    not_validation = [str(path) for path, d in zip(args.runs, docs) if "--validate" not in d.get("command", "")]
    if not_validation:
        print(f"error: not bench/worlds.py --validate results: {', '.join(not_validation)}", file=sys.stderr)
        return 2
    header = benchmeta.start(
        "worlds_selection",
        "How the grey-box settings were chosen: held-out train liquids of every world",
        "Each world's train liquids at positions 2, 7, 12, 17 of its shelf (least to most viscous; [fold 1]: "
        "4, 9, 14, 19; [fold 2]: 0, 5, 10, 15) held out "
        "and scored against the world's noise-free truth; the test sauces were not used. 'band widening "
        "needed': by how much the 80 % bands' half-widths would have to grow to hold 80 % of the held-out "
        "truth (> 1: too narrow).",
        argv=None if argv is None else ["bench/worlds_selection.py", *argv],
    )
    out = args.out or benchmeta.RESULTS_DIR / "worlds_selection.json"
    rows: list[list] = []
    earlier_runs: list[dict] = []
    if args.append:
        if not out.exists():
            print(f"error: --append: {out} does not exist; run without --append to write it", file=sys.stderr)
            return 2
        earlier = json.loads(out.read_text())
        rows = [list(r) for r in earlier["tables"][0]["rows"]]
        earlier_runs = earlier["details"]["runs"]
        header["command"] = " ".join([earlier["command"], *(str(path) for path in args.runs)])
    seen_mlp = {row[1] for row in rows if row[0] == "(paper MLP)"}
    for doc in docs:
        for row in rows_of(doc):
            if row[0] == "(paper MLP)":
                if row[1] in seen_mlp:
                    continue
                seen_mlp.add(row[1])
            rows.append(row)
    columns = [
        "setting",
        "world",
        "flow vs truth, ml/s",
        "stacking vs truth, ml/cm",
        "width error, % (lines at the held-out trials nearest the test fills; empty: not drawn)",
        "viscosity |log10| (median)",
        "system id. |log10| (median)",
        "band coverage, flow",
        "band coverage, stacking",
        "band widening needed, flow",
        "band widening needed, stacking",
        "width band holds the drawn width (extremes rule; empty: not scored)",
        "width band holds the drawn width (quadrature rule)",
    ]
    details = {"runs": earlier_runs + [{k: d[k] for k in ("command", "machine", "run") if k in d} for d in docs]}
    table = benchmeta.table("Validation (held-out train liquids) per setting and world", columns, rows)
    means = benchmeta.table(
        f"The settings measured on all {FOLDS} folds: means over the folds",
        [
            "setting",
            "world",
            "flow vs truth, ml/s",
            "stacking vs truth, ml/cm",
            "width error, %",
            "viscosity |log10| (median)",
            "width error per fold 0 / 1 / 2, %",
        ],
        fold_means(rows),
    )
    benchmeta.write(header, [table, means], details, out=out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
