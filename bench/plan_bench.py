"""Planning time of a 20-stroke drawing (issue 5 target: <= 1 s after the model is loaded),
and of a long one, whole and a few cycles ahead (what an adapted run's update plans).

Builds a drawing of 20 strokes (the two-sauce example's four, plus 16 wavy lines and
arcs), places and orders it, and plans it with synthetic sauce curves of the shape the
grey-box model predicts (a flow rising over ~2 s then easing, a convex stacking curve).
Then the spiral example at 15 mm with a thin flow (0.04 ml/s at its peak, with the 80 %
bands a model gives): some 180 squeeze cycles, planned whole and written as ``plan.json``,
and its first ``run.adaptation.REPLAN_CYCLES`` cycles planned alone
(``ka.planner.plan_drawing_ahead``). Prints the median and the worst of repeated runs of
each stage and writes them to ``bench/results/plan_bench.json`` (``bench/benchmeta.py``).

    python bench/plan_bench.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import benchmeta
import numpy as np

from ka.cellconfig import CellConfig
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.drawing import Drawing, DrawingStroke, load_drawing, order_strokes, place_on_plate
from ka.planner import SauceCurves, plan_drawing

DRAWINGS = Path(__file__).resolve().parent.parent / "data" / "drawings"


def bench_curves(peak_ml_s: float, fill_ml: float) -> SauceCurves:
    """Squeeze-like flow and a convex stacking curve (0.09–0.8 ml/cm over 5–20 mm)."""
    q = peak_ml_s * (1.0 - np.exp(-FLOW_T_S / 0.8)) * np.exp(-FLOW_T_S / 30.0)
    w = STACKING_WIDTHS_MM
    return SauceCurves(FLOW_T_S, q, w, 0.0015 * w**2 + 0.01 * w, fill_ml=fill_ml)


def twenty_strokes() -> Drawing:
    base = load_drawing(
        DRAWINGS / "two_sauce.svg", colour_to_sauce={"#d62828": "ketchup", "#5c3317": "chocolate_syrup"}
    )
    rng = np.random.default_rng(0)
    extra = []
    for i in range(16):  # wavy lines inside the ring (centre (100, -100) mm, radius 85)
        x = np.linspace(-55, 55, 111)
        y = 3 * np.sin(x / 110 * 2 * np.pi * rng.uniform(0.5, 2)) + 7.5 * (i - 7.5)
        extra.append(DrawingStroke(np.stack([x + 100, y - 100], -1), sauce=("ketchup", "chocolate_syrup")[i % 2]))
    return Drawing(base.strokes + tuple(extra))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args()
    header = benchmeta.start(
        "plan_bench",
        "Planning a 20-stroke drawing",
        "Place, order and plan a 20-stroke, two-sauce drawing with fill tracking, from synthetic sauce "
        "curves (the planner alone: no model, no start-up). Issue 5's target: plan <= 1 s.",
    )
    cell = CellConfig()
    curves = {"ketchup": bench_curves(0.5, 450.0), "chocolate_syrup": bench_curves(0.3, 450.0)}
    fff = {name: (lambda fill, c=c: c.flow_ml_s * fill / 450.0) for name, c in curves.items()}
    raw = twenty_strokes()
    times = {"place+order": [], "plan": []}
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        drawing = order_strokes(place_on_plate(raw, cell.plate))
        t1 = time.perf_counter()
        plan = plan_drawing(drawing, curves, cell, width_mm=10.0, flow_for_fill=fff)
        t2 = time.perf_counter()
        times["place+order"].append(t1 - t0)
        times["plan"].append(t2 - t1)
    print(
        f"{len(raw.strokes)} drawing strokes ({sum(s.length_mm for s in drawing.strokes):.0f} mm) -> "
        f"{len(plan.strokes)} squeeze cycles, {len(plan.warnings)} warnings"
    )
    for name, t in times.items():
        print(f"{name}: median {statistics.median(t):.3f} s, worst {max(t):.3f} s over {args.repeat} runs")
    length_mm = sum(s.length_mm for s in drawing.strokes)
    rows = [[name, round(statistics.median(t), 3), round(max(t), 3), args.repeat] for name, t in times.items()]
    long_caption, long_rows = long_drawing(cell, args.repeat)
    benchmeta.write(
        header,
        [
            benchmeta.table(
                f"{len(raw.strokes)} strokes, {length_mm:.0f} mm, {len(plan.strokes)} squeeze cycles, "
                f"{len(plan.warnings)} warnings",
                ["stage", "median, s", "worst, s", "runs"],
                rows,
            ),
            benchmeta.table(long_caption, ["stage", "median, s", "worst, s", "runs"], long_rows),
        ],
    )


def long_drawing(cell: CellConfig, repeat: int) -> tuple[str, list[list]]:
    """The spiral at 15 mm with a thin flow: planned whole, written, and planned a few cycles
    ahead; (caption, rows of stage, median s, worst s, runs)."""
    import dataclasses
    import tempfile

    from ka.plan import write_plan
    from ka.planner import plan_drawing_ahead
    from run.adaptation import REPLAN_CYCLES

    c = bench_curves(0.04, 400.0)
    c = dataclasses.replace(
        c,
        flow_band_ml_s=np.stack([0.8 * c.flow_ml_s, 1.25 * c.flow_ml_s]),
        stacking_band_ml_cm=np.stack([0.9 * c.stacking_ml_cm, 1.1 * c.stacking_ml_cm]),
    )
    fff = {"syrup": lambda fill: c.flow_ml_s * (0.5 + fill / 800.0)}
    spiral = order_strokes(place_on_plate(load_drawing(DRAWINGS / "spiral.svg"), cell.plate))
    spiral = Drawing(tuple(dataclasses.replace(s, sauce="syrup") for s in spiral.strokes))
    times: dict[str, list[float]] = {"plan whole": [], "write plan.json": [], f"plan {REPLAN_CYCLES} cycles ahead": []}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeat):
            t0 = time.perf_counter()
            plan = plan_drawing(spiral, {"syrup": c}, cell, width_mm=15.0, flow_for_fill=fff)
            t1 = time.perf_counter()
            write_plan(plan, Path(tmp) / "plan.json", overwrite=True)
            t2 = time.perf_counter()
            plan_drawing_ahead(spiral, {"syrup": c}, cell, max_cycles=REPLAN_CYCLES, width_mm=15.0, flow_for_fill=fff)
            t3 = time.perf_counter()
            for name, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2)):
                times[name].append(dt)
    for name, t in times.items():
        print(f"spiral, {name}: median {statistics.median(t):.3f} s, worst {max(t):.3f} s over {repeat} runs")
    length_mm = sum(s.length_mm for s in spiral.strokes)
    caption = f"the spiral at 15 mm, {length_mm:.0f} mm, 0.04 ml/s peak flow: {len(plan.strokes)} squeeze cycles"
    return caption, [[name, round(statistics.median(t), 3), round(max(t), 3), repeat] for name, t in times.items()]


if __name__ == "__main__":
    main()
