"""Adapting between squeeze cycles (issue 15 §2): a multi-cycle drawing of each test sauce
drawn open loop and with ``--adapt``, its width per cycle scored against the simulated
cell's noise-free widths, and the fill estimate at the end against the true fill.

    python bench/adapt_bench.py [--drawing data/drawings/spiral.svg] [--width-mm 10]
                                [--fill-ml 400] [--seed 0] [--sauces a,b] [--out PATH]
                                [--calibrate [--test-line [--test-line-form middle]]]
                                [--read-widths] [--world W --model MODEL_DIR]

Each run is the runner's (``run.runner.execute``) on a fresh ``SimCell`` of the reference
world with the shipped model (``--world W --model MODEL_DIR``: another world, with a model
fitted on its train liquids): explore, plan, draw — with ``adapt`` the bottle is weighed at
rest around each cycle and the rest of the drawing re-planned (``run.adaptation``). Widths
are the deposit's true widths (``World.stroke_widths_mm``, read when an operator would label
them), one per mm, scored as the paper does (``fit.metrics.width_score``). The issue's
targets: the width error of cycles 3 and later at most half that of cycle 1 without
calibration; the fill estimate at the end within 3 % of the truth; the update ≤ 0.5 s.
``--calibrate`` (and ``--test-line``) runs both modes after a calibration squeeze over the scale
(and a test line on the plate, ``ka.testline``), scoring the drawing's cycles only.
``--read-widths`` adapts with the widths of each cycle read too (``--adapt --read-widths``:
the sauce's stacking scale from them, ``ka.adapt.width_update``).
Writes ``bench/results/adapt_bench.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import benchmeta
import numpy as np

import ka.adapt
from fit.metrics import width_score
from fit.model import load_model
from ka.cellconfig import SIM_CELL
from ka.drawing import Drawing, load_drawing, order_strokes, place_on_plate
from run import adaptation, runner
from run.draw import DEFAULT_MODEL
from run.record import RunRecord
from sim.cell import SimCell
from sim.world import REFERENCE, WORLD_NAMES, World, world_by_name

DRAWINGS = benchmeta.REPO / "data" / "drawings"


def cycle_errors_pct(cell: SimCell, target_mm: float) -> list[float]:
    """The width error of each drawn cycle against the deposit's true widths, %."""
    # A stub of a cycle (under 5 mm) has no interior to score.
    return [float("nan") if w.size < 5 else width_score(w, target_mm).error_pct for w in cell.true_widths_mm()]


def run_one(
    model,
    sauce: str,
    drawing,
    width_mm: float,
    fill_ml: float,
    seed: int,
    adapt: bool,
    runs: Path,
    calibrate: bool = False,
    test_line: bool = False,
    read_widths: bool = False,
    world: World = REFERENCE,
) -> dict:
    cell = SimCell(seed=seed, world=world)
    drawing = Drawing(tuple(dataclasses.replace(s, sauce=sauce) for s in drawing.strokes))
    request = runner.DrawRequest(
        sauces=(sauce,),
        drawing=drawing,
        width_mm=width_mm,
        fill_ml=fill_ml,
        adapt=adapt,
        read_widths=adapt and read_widths,
        calibrate=calibrate,
        test_line=test_line,
    )
    record = RunRecord.create(runs)
    hooks = runner.Hooks(confirm=lambda lines: True, true_density_g_ml=cell.density_g_ml)
    update_s: list[float] = []
    real = adaptation.Adapter.after_cycle

    def timed(self, i, plan):
        t0 = time.perf_counter()
        try:
            return real(self, i, plan)
        finally:
            update_s.append(time.perf_counter() - t0)

    adaptation.Adapter.after_cycle = timed  # type: ignore[method-assign]
    try:
        rc = runner.execute(cell, SIM_CELL, model, request, record, hooks, say=lambda line: None)
    finally:
        adaptation.Adapter.after_cycle = real  # type: ignore[method-assign]
    true_fill = float(cell._require_bottle().fill_ml)
    # A run refused before its plan (or, adapted, before its first cycle's weighing) has no fill estimate.
    est_fill = None
    if adapt and (record.path / "adaptation.json").exists():
        est_fill = json.loads((record.path / "adaptation.json").read_text())["cycles"][-1]["fill_ml"]
    elif not adapt and (record.path / "plan.json").exists():
        last = json.loads((record.path / "plan.json").read_text())["strokes"][-1]
        est_fill = last["fill_before_ml"] - last["dispensed_ml"] if last.get("fill_before_ml") is not None else None
    outcome = json.loads((record.path / "outcome.json").read_text())
    return {
        "rc": rc,
        # How the run ended (run.record's outcome.json): "refused" when a re-planned rest of the
        # drawing did not pass the planner (e.g. a flow too low to draw), with its reason.
        "status": outcome["status"],
        "reason": outcome["reason"],
        # The calibration squeeze and the test line come before the drawing's cycles.
        "cycle_error_pct": cycle_errors_pct(cell, width_mm)[request.calibration_cycles :],
        "true_fill_ml": true_fill,
        "estimated_fill_ml": est_fill,
        "update_s": update_s,
    }


def _mean(v) -> float:
    a = np.asarray([x for x in v if x is not None and np.isfinite(x)], float)
    return float(a.mean()) if a.size else float("nan")


def ended(run: dict) -> str:
    """How a run (:func:`run_one`'s) ended, for the table: "drawn" for a whole drawing, else
    its status and the cycles it drew before."""
    n = len(run["cycle_error_pct"])
    return "drawn" if run["rc"] == 0 else f"{run['status']} after {n} cycle{'' if n == 1 else 's'}"


def fill_error_pct(run: dict) -> float | None:
    """How far a run's fill estimate at the end lies from the true fill, %; None without one."""
    est = run["estimated_fill_ml"]
    return None if est is None else 100.0 * abs(est - run["true_fill_ml"]) / run["true_fill_ml"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drawing", type=Path, default=DRAWINGS / "spiral.svg")
    p.add_argument("--width-mm", type=float, default=10.0)
    p.add_argument("--fill-ml", type=float, default=400.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sauces", default=None, help="comma-separated (default: the world's test sauces)")
    p.add_argument("--world", choices=WORLD_NAMES, default="reference", help="the simulated cell's world")
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help="model directory (default: the shipped model; for another --world, one fitted on its train liquids)",
    )
    p.add_argument("--out", type=Path, default=None)
    p.add_argument(
        "--drift-log-sd",
        type=float,
        default=None,
        help="the filter's drift per cycle (default ka.adapt.DRIFT_LOG_SD_PER_CYCLE; for choosing it on train sauces)",
    )
    p.add_argument(
        "--calibrate", action="store_true", help="both modes calibrate each sauce on a squeeze over the scale first"
    )
    p.add_argument("--test-line", action="store_true", help="with --calibrate: and on one test line (ka.testline)")
    p.add_argument(
        "--test-line-form",
        default=None,
        help="with --test-line: read the line's volume per length so (landed or middle; default the runner's, "
        "ka.testline.TEST_LINE_FORM), for comparing the forms in a drawing",
    )
    p.add_argument(
        "--read-widths", action="store_true", help="adapt with each cycle's widths read too (run.draw --read-widths)"
    )
    p.add_argument(
        "--width-form",
        choices=ka.adapt.WIDTH_FORMS,
        default=None,
        help="with --read-widths: set the widths read against so (ka.adapt.WIDTH_FORMS; default ka.adapt.WIDTH_FORM)",
    )
    p.add_argument(
        "--flow-filter",
        choices=ka.adapt.FLOW_FILTERS,
        default=None,
        help="the flow scale's filter (ka.adapt.FLOW_FILTERS; default ka.adapt.FLOW_FILTER), for choosing it on train sauces",
    )
    args = p.parse_args(argv)
    if args.world != "reference" and args.model is None:
        p.error(f"--world {args.world}: give --model, one fitted on that world's train liquids (python -m fit.train)")
    if args.test_line and not args.calibrate:
        p.error("--test-line: with --calibrate")
    if args.test_line_form is not None:
        if not args.test_line or args.test_line_form not in ("landed", "middle"):
            p.error("--test-line-form: landed or middle, with --test-line (the runner reads no flow delay)")
        runner.TEST_LINE_FORM = args.test_line_form
    if args.width_form is not None:
        ka.adapt.WIDTH_FORM = args.width_form
    if args.drift_log_sd is not None:
        ka.adapt.DRIFT_LOG_SD_PER_CYCLE = args.drift_log_sd
    if args.flow_filter is not None:
        ka.adapt.FLOW_FILTER = args.flow_filter
    calibrated = (
        " after a calibration squeeze" + (f" and a test line ({runner.TEST_LINE_FORM})" if args.test_line else "")
        if args.calibrate
        else ""
    )
    header = benchmeta.start(
        args.out.stem if args.out is not None else "adapt_bench",
        "Adapting between squeeze cycles (issue 15 §2): width per cycle, open loop vs --adapt"
        + (" --read-widths" if args.read_widths else "")
        + (f" ({ka.adapt.WIDTH_FORM} form)" if args.read_widths and args.width_form is not None else "")
        + (f", {ka.adapt.FLOW_FILTER} flow filter" if args.flow_filter is not None else "")
        + calibrated
        + (f", {args.world} world" if args.world != "reference" else "")
        + (f", sauces {args.sauces.replace(',', ', ')}" if args.sauces else ""),
        f"{args.drawing.name} at {args.width_mm:g} mm from {args.fill_ml:g} ml bottles of each "
        + ("given" if args.sauces else "test")
        + " sauce of the "
        f"{args.world} world, drawn by the runner on the simulated cell (seed {args.seed} + the sauce's index) with "
        + ("the shipped model" if args.model is None else f"the model {args.model.name} fitted on its train liquids")
        + ", "
        "open loop and with the bottle weighed at rest around each cycle (1 s of F/T)"
        + (" and the widths each cycle drew read as an operator reads them" if args.read_widths else "")
        + " and the rest re-planned; "
        "widths scored against the deposit's noise-free widths.",
        argv=None if argv is None else ["bench/adapt_bench.py", *argv],
    )
    world = world_by_name(args.world)
    sauces = args.sauces.split(",") if args.sauces else [s.name for s in world.test_sauces]
    model = load_model(DEFAULT_MODEL if args.model is None else args.model)
    drawing = order_strokes(place_on_plate(load_drawing(args.drawing), SIM_CELL.plate))
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for k, sauce in enumerate(sauces):
            for adapt in (False, True):
                # A cell seed per sauce (the same for both modes): one seed for all would give every
                # sauce the same F/T noise draws, and so the same weighing errors at the same cycles.
                r = run_one(
                    model,
                    sauce,
                    drawing,
                    args.width_mm,
                    args.fill_ml,
                    args.seed + k,
                    adapt,
                    Path(tmp),
                    args.calibrate,
                    args.test_line,
                    args.read_widths,
                    world,
                )
                results.setdefault(sauce, {})["adapt" if adapt else "open"] = r
                print(
                    f"{sauce} {'adapt' if adapt else 'open '}: rc {r['rc']}, cycles "
                    + " ".join(f"{e:.0f}" for e in r["cycle_error_pct"])
                    + f" %; fill {r['estimated_fill_ml']} vs {r['true_fill_ml']:.1f} ml",
                    flush=True,
                )
    rows, first, later_open, later_adapt, fill_err, updates = [], [], [], [], [], []
    for sauce, r in results.items():
        o, a = r["open"]["cycle_error_pct"], r["adapt"]["cycle_error_pct"]
        fe, fo_err = fill_error_pct(r["adapt"]), fill_error_pct(r["open"])
        first.append(o[0] if o else float("nan"))
        later_open.append(_mean(o[2:]))
        later_adapt.append(_mean(a[2:]))
        fill_err.append(fe)
        updates += r["adapt"]["update_s"]
        rows.append(
            [
                sauce,
                len(o),
                len(a),
                round(o[0], 1) if o else None,
                round(_mean(o[2:]), 1),
                round(_mean(a[2:]), 1),
                None if fo_err is None else round(fo_err, 2),
                None if fe is None else round(fe, 2),
                ended(r["open"]),
                ended(r["adapt"]),
            ]
        )
    rows.append(
        [
            "all test sauces" if args.sauces is None else "all these sauces",
            None,
            None,
            round(_mean(first), 1),
            round(_mean(later_open), 1),
            round(_mean(later_adapt), 1),
            None,
            round(_mean(fill_err), 2),
            f"{sum(r['open']['rc'] == 0 for r in results.values())} of {len(results)} drawn",
            f"{sum(r['adapt']['rc'] == 0 for r in results.values())} of {len(results)} drawn",
        ]
    )
    tables = [
        benchmeta.table(
            "Width error per cycle, % of the target (against the true deposit), and the fill estimate at the end; "
            "the means over the sauces skip a run that ended before its third cycle (the last columns say how "
            "each ended)",
            [
                "sauce",
                "cycles, open loop",
                "cycles, adapted",
                "cycle 1",
                "cycles 3+, open loop",
                "cycles 3+, adapted",
                "fill error at the end, open loop, %",
                "fill error at the end, adapted, %",
                "open loop run",
                "adapted run",
            ],
            rows,
        ),
        benchmeta.table(
            "The between-cycle update (weighing's filter update, re-planning the rest, its safety checks), s",
            ["updates", "median", "worst"],
            [[len(updates), round(float(np.median(updates)), 3), round(float(np.max(updates)), 3)]] if updates else [],
        ),
    ]
    benchmeta.write(header, tables, {"results": results}, out=args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
