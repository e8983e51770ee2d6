"""``python -m fit.report --data data/bench.h5 --out report/ [--quick]``: run the evaluation
protocol (``fit.evaluate``) and write ``report.md`` with the paper's Tables II and III for
every method beside the paper's own (real-robot) numbers, the per-sauce breakdown, the
data-efficiency table, timings and the machine, and its figures (PNG)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fit.evaluate import LINE_LENGTH_MM, ORACLE, EvalConfig, EvaluationError, evaluate
from fit.metrics import LINE_END_TRIM, mean_scores
from fit.model import ModelError
from ka.dataset import load_dataset
from ka.dataset_records import DatasetError
from ka.files import atomic_write

LABELS = {
    "greybox": "Grey-box (this project)",
    "paper-mlp": "Paper MLP (Ours)",
    "pp": "PP",
    "simple": "Simple(+GT)",
    "wf": "WF(+GT)",
    ORACLE: "Oracle (true curves)",
}
# The paper's Tables II and III (paper.tex §IV-C, §IV-D), on the real UR5e cell.
PAPER: dict[str, dict[str, float | None]] = {
    "paper-mlp": {"flow": 0.096, "stack": 0.039, "err": 3.06, "std": 0.98, "err_pct": 28.8, "std_pct": 8.4},
    "simple": {"flow": 0.227, "stack": None, "err": 6.44, "std": 0.94, "err_pct": 50.2, "std_pct": 12.6},
    "pp": {"flow": 0.091, "stack": 0.045, "err": 3.16, "std": 1.11, "err_pct": 25.9, "std_pct": 13.3},
    "wf": {"flow": 0.124, "stack": None, "err": 3.28, "std": 3.19, "err_pct": 37.4, "std_pct": 36.1},
}
FIGURE_LIQUIDS = ("maple_syrup", "sriracha", "horseradish_sauce")
FIGURE_FILL_ML = 400.0
FIGURE_DPI = 80


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m fit.report", description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data/bench.h5"), help="dataset from python -m run.collect --sim")
    p.add_argument("--out", type=Path, default=Path("report"), help="folder for report.md and its figures")
    p.add_argument(
        "--quick", action="store_true", help="reduced fits and data-efficiency fractions 50/100 %% (tests, demos)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace an existing report.md")
    return p.parse_args(argv)


def _f(v, digits: int = 3, suffix: str = "") -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}{suffix}"


def machine() -> str:
    return (
        f"{platform.machine()}, {platform.processor() or 'cpu'}, {os.cpu_count()} cores, "
        f"{platform.system()} {platform.release()}, Python {platform.python_version()}"
    )


def _scores(rows, mask=None):
    return [r["result"].score for r in rows if r["result"].score is not None and (mask is None or mask(r))]


def table_ii(res: dict) -> list[str]:
    methods = [m for m in res["runs"]] + [ORACLE]
    lines = ["| | " + " | ".join(LABELS[m] for m in methods) + " |", "|---" * (len(methods) + 1) + "|"]
    c = res["curves"]
    lines.append(
        "| flow-curve error, ml/s | " + " | ".join(_f(np.mean(c[m]["flow_error_ml_s"])) for m in methods) + " |"
    )
    lines.append(
        "| stacking-curve error, ml/cm | "
        + " | ".join(
            _f(np.nanmean(c[m]["stacking_error_ml_cm"]) if np.isfinite(c[m]["stacking_error_ml_cm"]).any() else None)
            for m in methods
        )
        + " |"
    )
    lines.append(
        "| *paper, real robot:* flow / stacking | "
        + " | ".join((f"*{PAPER[m]['flow']} / {PAPER[m]['stack'] or '–'}*" if m in PAPER else "") for m in methods)
        + " |"
    )
    return lines


def table_iii(res: dict) -> list[str]:
    methods = [m for m in res["runs"]] + [ORACLE]
    lines = ["| | " + " | ".join(LABELS[m] for m in methods) + " |", "|---" * (len(methods) + 1) + "|"]
    means = {m: mean_scores(_scores(res["strokes"][m])) for m in methods}
    for key, name, unit in (
        ("error_mm", "width error", "mm"),
        ("std_mm", "width variance (std)", "mm"),
        ("error_pct", "width error", "%"),
        ("std_pct", "width variance (std)", "%"),
    ):
        lines.append(
            f"| {name}, {unit} | " + " | ".join(_f(means[m][key], 2 if unit == "mm" else 1) for m in methods) + " |"
        )
    lines.append(
        "| lines drawn / planned | "
        + " | ".join(f"{len(_scores(res['strokes'][m]))}/{len(res['strokes'][m])}" for m in methods)
        + " |"
    )
    pk = {"error_mm": "err", "std_mm": "std", "error_pct": "err_pct", "std_pct": "std_pct"}
    lines.append(
        "| *paper, real robot:* error mm / var mm / error % / var % | "
        + " | ".join(("*" + " / ".join(str(PAPER[m][pk[k]]) for k in pk) + "*" if m in PAPER else "") for m in methods)
        + " |"
    )
    return lines


def per_sauce(res: dict) -> list[str]:
    test = res["test"]
    methods = [m for m in res["runs"]] + [ORACLE]
    lines = ["| test sauce | " + " | ".join(LABELS[m] for m in methods) + " |", "|---" * (len(methods) + 1) + "|"]
    names = np.array(test.liquid_names)
    for liquid in test.liquids:
        m_l = names == liquid
        cells = []
        for m in methods:
            flow = np.mean(res["curves"][m]["flow_error_ml_s"][m_l])
            sc = mean_scores(_scores(res["strokes"][m], lambda r, liquid=liquid: r["liquid"] == liquid))
            cells.append(f"{_f(flow)} ml/s, {_f(sc['error_pct'], 1)} %")
        lines.append(f"| {liquid} | " + " | ".join(cells) + " |")
    return lines


def properties_table(res: dict) -> list[str]:
    lines = [
        "| method | viscosity: median \\|log10 error\\| | within ×2 | fill: mean \\|error\\| % |",
        "|---|---|---|---|",
    ]
    for m in res["runs"]:
        c = res["curves"][m]
        v = c["viscosity_log10_error"]
        if not np.isfinite(v).any() and not np.isfinite(c["fill_error_pct"]).any():
            lines.append(f"| {LABELS[m]} | – (no estimate) | – | – |")
            continue
        lines.append(
            f"| {LABELS[m]} | {_f(np.nanmedian(v), 2)} | {np.mean(v[np.isfinite(v)] <= np.log10(2)) * 100:.0f} % | "
            f"{_f(np.nanmean(c['fill_error_pct']), 1)} |"
        )
    return lines


def efficiency_table(res: dict) -> list[str]:
    lines = [
        "| method | train trials | flow-curve error, ml/s | width error, mm | width error, % | lines drawn | fit, s |",
        "|---|---|---|---|---|---|---|",
    ]
    for e in res["efficiency"]:
        lines.append(
            f"| {LABELS[e['method']]} ({e['fraction']:.0%}) | {e['train_trials']} | {_f(e['flow_error_ml_s'])} | "
            f"{_f(e['error_mm'], 2)} | {_f(e['error_pct'], 1)} | {e['drawn']}/{e['lines']} | {e['fit_s']:.1f} |"
        )
    return lines


def timing_table(res: dict) -> list[str]:
    lines = ["| method | fit, s | prediction, ms per trial |", "|---|---|---|"]
    for m, r in res["runs"].items():
        lines.append(f"| {LABELS[m]} | {r['fit_s']:.1f} | {r['predict_ms']:.2f} |")
    return lines


# -- figures ---------------------------------------------------------------------------


def _pick_trials(res: dict) -> list[int]:
    """One test trial per figure liquid (the fill nearest 400 ml); any liquids if absent."""
    test = res["test"]
    names = [n for n in FIGURE_LIQUIDS if n in test.liquids] or test.liquids[:3]
    out = []
    for n in names:
        idx = [i for i, l in enumerate(test.liquid_names) if l == n]
        out.append(min(idx, key=lambda i: abs(test.fill_ml[i] - FIGURE_FILL_ML)))
    return out


def figure_curves(res: dict, path: Path) -> None:
    """Paper Fig. 3, last two columns: predicted vs true flow and stacking curves."""
    from matplotlib.figure import Figure

    from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
    from ka.plots import save_figure_atomic

    test = res["test"]
    rows = _pick_trials(res)
    methods = [m for m in ("greybox", "paper-mlp", "pp") if m in res["runs"]]
    fig = Figure(figsize=(8, 2.4 * len(rows)))
    axes = fig.subplots(len(rows), 2, squeeze=False)
    for r, i in enumerate(rows):
        ax_q, ax_l = axes[r]
        ax_q.plot(FLOW_T_S, test.flow_ml_s[i], "k-", lw=2, label="measured")
        ax_l.plot(STACKING_WIDTHS_MM, test.stacking_ml_cm[i], "k-", lw=2, label="measured")
        for m in methods:
            ax_q.plot(FLOW_T_S, res["curves"][m]["flow_ml_s"][i], "--", label=LABELS[m])
            ax_l.plot(STACKING_WIDTHS_MM, res["curves"][m]["stacking_ml_cm"][i], "--", label=LABELS[m])
        ax_q.set_title(f"{test.liquid_names[i]}, {test.fill_ml[i]:.0f} ml: flow", fontsize=9)
        ax_l.set_title(f"{test.liquid_names[i]}: stacking", fontsize=9)
        ax_q.set_ylabel("ml/s")
        ax_l.set_ylabel("ml/cm")
    axes[-1][0].set_xlabel("t, s")
    axes[-1][1].set_xlabel("width, mm")
    axes[0][1].legend(fontsize=7)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=FIGURE_DPI)


def figure_width_errors(res: dict, path: Path) -> None:
    """Paper Fig. 6 style: width error % (bars) and along-line std % (error bars) per test
    sauce and fill, for every method and the oracle."""
    from matplotlib.figure import Figure

    from ka.plots import save_figure_atomic

    test = res["test"]
    methods = [m for m in res["runs"]] + [ORACLE]
    keys = sorted({(r["liquid"], r["fill_ml"]) for r in res["strokes"][ORACLE]})
    fig = Figure(figsize=(max(6.0, 0.55 * len(keys) + 2), 3.4))
    ax = fig.subplots()
    width = 0.8 / len(methods)
    for j, m in enumerate(methods):
        err, std = [], []
        for key in keys:
            sc = mean_scores(_scores(res["strokes"][m], lambda r, key=key: (r["liquid"], r["fill_ml"]) == key))
            err.append(sc["error_pct"])
            std.append(sc["std_pct"])
        ax.bar(
            np.arange(len(keys)) + (j - (len(methods) - 1) / 2) * width,
            err,
            width,
            yerr=std,
            label=LABELS[m],
            capsize=1.5,
            error_kw={"lw": 0.6},
        )
    ax.set_xticks(np.arange(len(keys)))
    ax.set_xticklabels([f"{l.replace('_', ' ')}\n{f:.0f} ml" for l, f in keys], fontsize=6, rotation=90)
    ax.set_ylabel("width error, % of target")
    ax.set_ylim(0, min(150, ax.get_ylim()[1]))
    ax.legend(fontsize=6, ncol=3)
    del test
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=FIGURE_DPI)


def figure_strokes(res: dict, path: Path) -> None:
    """Paper Fig. 5 style: the drawn lines (true deposit widths) of three test sauces at
    the fill nearest 400 ml, one panel per method; rows: targets 5–20 mm."""
    from matplotlib.figure import Figure

    from ka.plots import save_figure_atomic

    test = res["test"]
    picks = _pick_trials(res)
    methods = [ORACLE] + [m for m in res["runs"]]
    fig = Figure(figsize=(1.9 * len(methods), 2.0 * len(picks)))
    axes = fig.subplots(len(picks), len(methods), squeeze=False)
    for r, i in enumerate(picks):
        for c, m in enumerate(methods):
            ax = axes[r][c]
            rows = [x for x in res["strokes"][m] if x["trial"] == test.ids[i]]
            for k, row in enumerate(rows):
                y0 = -30.0 * k
                ax.fill_between([0, 100], y0 - row["width_mm"] / 2, y0 + row["width_mm"] / 2, color="0.88", lw=0)
                for x, _, w in row["result"].deposit:
                    # plan_line centres the line on the plate: x from -L/2 to L/2.
                    ax.fill_between(x + LINE_LENGTH_MM / 2, y0 - w / 2, y0 + w / 2, color="C3", lw=0)
            ax.set_xlim(-5, 105)
            ax.set_ylim(-30.0 * len(rows) + 10, 20)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(LABELS[m], fontsize=7)
            if c == 0:
                ax.set_ylabel(f"{test.liquid_names[i].replace('_', ' ')}\n{test.fill_ml[i]:.0f} ml", fontsize=7)
    fig.suptitle("grey: target 5 / 10 / 15 / 20 mm (top to bottom); red: the drawn line", fontsize=7)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=FIGURE_DPI)


def render(res: dict, data: Path, seconds: float, quick: bool) -> str:
    test = res["test"]
    n_lines = len(res["strokes"][ORACLE])
    out = [
        f"# Kitchen Artist: the paper's evaluation on the simulated cell{' (quick run)' if quick else ''}",
        "",
        f"Data: `{data}` ({res['source']}), {res['train_trials']} train trials of {len(res['train_liquids'])} "
        f"liquids; {len(test.ids)} test trials of {', '.join(test.liquids)} at fills "
        f"{', '.join(f'{f:.0f}' for f in sorted(set(test.fill_ml)))} ml.  ",
        f"Command: `python -m fit.report --data {data} --out <dir>{' --quick' if quick else ''}`; "
        f"ran in {seconds:.0f} s on {machine()}.",
        "",
        "The paper's numbers come from its real UR5e cell and its own sauces; ours from the simulated "
        "cell (`sim/`). They are a reference for magnitudes, not a like-for-like comparison.",
        "",
        "## Table II: curve errors on the test sauces",
        "",
        "Mean |pred − true| at five evenly spaced points of the x-axis (ml/s, ml/cm), averaged over the test "
        "trials, against the measured curves (scale flow, labelled stacking). Simple is scored against the "
        "flow measured under its own constant-speed squeeze. Simple and WF have no stacking model (their "
        "+GT variants copy the measured curve, so no error is given). The oracle is the simulated cell's "
        "true (noiseless) outflow and deposit law: its error is the measurement noise of the truth itself.",
        "",
        *table_ii(res),
        "",
        "## Table III: stroke width",
        "",
        f"Every test trial × target width {', '.join(f'{w:g}' for w in res['config']['widths_mm'])} mm: a 10 cm "
        f"straight line planned with the method's curves (`ka.planner.plan_line`, split into squeeze cycles "
        f"when one cycle cannot cover it), drawn on the simulated cell in the trial's own state (same bottle, "
        f"fill and exploration as recorded) and read along the line as an operator would "
        f"(`SimCell.measure_widths_mm`). Error = |mean width − target|, variance = std of the width along the "
        f"line (as the paper), both also as % of the target; the first and last {LINE_END_TRIM:.0%} of each "
        f"line are skipped. {n_lines} lines per method; means over the lines that could be planned and drawn "
        f"(a line the planner refuses, e.g. a predicted flow too small to move, is counted in the "
        f"'drawn / planned' row only). Predicted stacking curves that are not increasing are made "
        f"monotone (isotonic regression) before planning.",
        "",
        *table_iii(res),
        "",
        "## Per test sauce: flow-curve error and width error %",
        "",
        *per_sauce(res),
        "",
        "## Viscosity (at 10 1/s) and fill estimates",
        "",
        "Against the dataset's viscometer readings and true fills; only the grey-box model estimates them "
        "(PP is given both).",
        "",
        *properties_table(res),
        "",
        "## Data efficiency (grey-box vs paper MLP)",
        "",
        "Random fractions of the train trials (seeded); test sauces, metric and lines as above.",
        "",
        *efficiency_table(res),
        "",
        "## Timings (same run)",
        "",
        "Fit: wall time of the method's fit on all train trials (as `python -m fit.train`, without "
        "loading the file). Prediction: per trial, one at a time, after compilation.",
        "",
        *timing_table(res),
        "",
        "## Figures",
        "",
        "Predicted vs measured curves (paper Fig. 3, last two columns):",
        "",
        "![curves](curves.png)",
        "",
        "Width error per sauce and fill (bars: error %, whiskers: along-line std %; paper Fig. 6):",
        "",
        "![width errors](width_errors.png)",
        "",
        "The drawn lines, true deposit widths (paper Fig. 5):",
        "",
        "![strokes](strokes.png)",
        "",
    ]
    return "\n".join(out)


def main(args: argparse.Namespace) -> int:
    report = args.out / "report.md"
    if report.exists() and not args.overwrite:
        print(f"error: {report} exists; pass --overwrite to replace it or choose another --out", file=sys.stderr)
        return 2
    cfg = EvalConfig(seed=args.seed, quick=args.quick)
    if args.quick:  # the grey-box fit is mostly compilation: one fit only in a quick run
        cfg = dataclasses.replace(cfg, fractions=(0.5, 1.0), efficiency_refit=("paper-mlp",))
    t0 = time.perf_counter()
    try:
        ds = load_dataset(args.data)
        res = evaluate(ds, cfg, progress=lambda s: print(f"[{time.perf_counter() - t0:6.1f} s] {s}", flush=True))
    except (DatasetError, EvaluationError, ModelError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    figure_curves(res, args.out / "curves.png")
    figure_width_errors(res, args.out / "width_errors.png")
    figure_strokes(res, args.out / "strokes.png")
    text = render(res, args.data, time.perf_counter() - t0, args.quick)

    def write(tmp: str) -> None:
        Path(tmp).write_text(text)

    atomic_write(report, write)
    print(f"wrote {report} and its figures in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(parse_args()))
