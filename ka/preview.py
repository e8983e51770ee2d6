"""The preview a person checks before a real run: the plate with every stroke drawn at its
predicted width (one colour per sauce), travel moves dashed, squeeze-cycle breaks marked
and the plan's warnings listed; and a speed/flow-against-time plot per stroke.

Built as bare ``matplotlib.figure.Figure`` objects (no pyplot, no display needed), written atomically by
``ka.plots.save_figure_atomic`` (a missing folder is created).
"""

from __future__ import annotations

import os
import textwrap
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle

from ka.cellconfig import CellConfig
from ka.plan import Plan
from ka.plots import save_figure_atomic  # the one atomic figure writer

# Figure geometry: a square plate panel of PLATE_IN inches, warnings below it.
PLATE_IN = 7.0
DPI = 120
SPEED_DPI = 100
# Warnings listed in the figure; the rest are counted (all are in the plan file). A 7 pt
# monospace character is ~4.2 pt wide: 110 of them fill the 7 in width.
MAX_WARNINGS = 8
WARNING_CHARS = 110
# Speed plots: panels per row, and the most strokes plotted (a note counts the rest).
SPEED_COLUMNS = 4
MAX_SPEED_PANELS = 48
POINTS_PER_INCH = 72.0


def sauce_colours(plan: Plan) -> dict[str, tuple]:
    """One colour per sauce, in order of first use (matplotlib's tab10 cycle)."""
    cmap = matplotlib.colormaps["tab10"]
    names = list(dict.fromkeys(s.sauce for s in plan.strokes))
    return {name: cmap(i % 10) for i, name in enumerate(names)}


def _plate_patch(cell: CellConfig):
    plate = cell.plate
    if plate.shape == "circle":
        r = plate.diameter_mm / 2.0
        return (
            Circle((0, 0), r, facecolor="#f4f1ea", edgecolor="#888", lw=1.5),
            Circle((0, 0), r - plate.margin_mm, fill=False, edgecolor="#bbb", lw=0.8, ls=":"),
            r,
            r,
        )
    hw, hh = plate.width_mm / 2.0, plate.height_mm / 2.0
    m = plate.margin_mm
    return (
        Rectangle((-hw, -hh), 2 * hw, 2 * hh, facecolor="#f4f1ea", edgecolor="#888", lw=1.5),
        Rectangle((-hw + m, -hh + m), 2 * (hw - m), 2 * (hh - m), fill=False, edgecolor="#bbb", lw=0.8, ls=":"),
        hw,
        hh,
    )


def _width_lines(x: np.ndarray, y: np.ndarray, width_mm: np.ndarray, points_per_mm: float, colour) -> LineCollection:
    """Segments between consecutive samples, each as wide as the predicted width there (mm)."""
    pts = np.stack([x, y], -1)
    moving = np.hypot(*np.diff(pts, axis=0).T) > 1e-9
    segs = np.stack([pts[:-1], pts[1:]], 1)[moving]
    w = 0.5 * (width_mm[:-1] + width_mm[1:])[moving]
    w = np.where(np.isfinite(w), w, 1.0)
    return LineCollection(segs, linewidths=w * points_per_mm, colors=[colour], capstyle="round", joinstyle="round")


def render_plate(plan: Plan, cell: CellConfig):
    """The plate figure (a matplotlib Figure) of :func:`write_preview`."""
    warnings = plan.warnings
    shown = [line for w in warnings[:MAX_WARNINGS] for line in textwrap.wrap(w, WARNING_CHARS, subsequent_indent="  ")]
    if len(warnings) > MAX_WARNINGS:
        shown.append(f"… and {len(warnings) - MAX_WARNINGS} more (see the plan's 'warnings')")
    text_in = 0.35 + 0.18 * max(len(shown), 1)
    fig = Figure(figsize=(PLATE_IN, PLATE_IN + text_in), dpi=DPI)
    ax = fig.add_axes((0.0, text_in / (PLATE_IN + text_in), 1.0, PLATE_IN / (PLATE_IN + text_in)))
    patch, drawable, hx, hy = _plate_patch(cell)
    half = 1.04 * max(hx, hy)
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.add_patch(patch)
    ax.add_patch(drawable)
    # Line widths are in points: the axes span PLATE_IN inches for 2·half mm.
    points_per_mm = PLATE_IN * POINTS_PER_INCH / (2.0 * half)
    colours = sauce_colours(plan)
    for stroke in plan.strokes:
        ax.add_collection(
            _width_lines(stroke.x_mm, stroke.y_mm, stroke.predicted_width_mm, points_per_mm, colours[stroke.sauce])
        )
    for move in plan.travel:
        ax.plot(move.x_mm, move.y_mm, ls="--", lw=0.8, color="#555", zorder=3)
    for stroke in plan.strokes:
        if stroke.part > 0:  # a squeeze-cycle break inside one drawing stroke
            ax.plot(stroke.x_mm[0], stroke.y_mm[0], marker="|", ms=14, mew=2.0, color="black", zorder=4)
        if stroke.part == 0:
            ax.annotate(
                str(stroke.source_stroke),
                (stroke.x_mm[0], stroke.y_mm[0]),
                fontsize=7,
                xytext=(3, 3),
                textcoords="offset points",
                color="#333",
                zorder=5,
            )
    handles = [Line2D([], [], color=c, lw=6, label=name) for name, c in colours.items()]
    handles += [
        Line2D([], [], color="#555", ls="--", lw=0.8, label="travel"),
        Line2D([], [], color="black", marker="|", ms=10, mew=2, ls="", label="squeeze-cycle break"),
    ]
    ax.legend(handles=handles, loc="upper right", fontsize=8, frameon=False)
    n_cycles, n_drawing = len(plan.strokes), len({s.source_stroke for s in plan.strokes})
    ax.set_title(
        f"{n_drawing} strokes in {n_cycles} squeeze cycles, {plan.duration_s:.0f} s of squeezing — widths as predicted",
        fontsize=10,
    )
    lines = shown or ["no warnings: every target width is predicted to be reached"]
    fig.text(
        0.02,
        (text_in - 0.15) / (PLATE_IN + text_in),
        "\n".join(lines),
        fontsize=7,
        va="top",
        family="monospace",
        color="#a00" if warnings else "#060",
    )
    return fig


def render_speed(plan: Plan):
    """Speed and flow against time, one panel per planned stroke (a matplotlib Figure)."""
    strokes = plan.strokes[:MAX_SPEED_PANELS]
    cols = min(SPEED_COLUMNS, len(strokes))
    rows = -(-len(strokes) // cols)
    fig = Figure(figsize=(3.2 * cols, 2.3 * rows), dpi=SPEED_DPI)
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, (i, s) in zip(axes.ravel(), enumerate(strokes)):
        ax.plot(s.t_s, s.speed_mm_s, color="tab:blue", lw=1.2)
        ax.set_ylabel("speed, mm/s", color="tab:blue", fontsize=7)
        ax.tick_params(labelsize=6)
        if s.flow_ml_s is not None:
            twin = ax.twinx()
            twin.plot(s.t_s, s.flow_ml_s, color="tab:orange", lw=1.0)
            twin.set_ylabel("flow, ml/s", color="tab:orange", fontsize=7)
            twin.tick_params(labelsize=6)
        for t, style in ((s.t_start_s, ":"), (s.t_stop_s, "--")):
            if t is not None:
                ax.axvline(t, color="#666", ls=style, lw=0.8)
        flag = " ⚠" if s.warnings else ""
        ax.set_title(
            f"{i}: {s.sauce}, {s.target_width_mm:.1f} mm (drawing stroke {s.source_stroke}, cycle {s.part}){flag}",
            fontsize=7,
        )
        ax.set_xlabel("t, s", fontsize=7)
    for ax in axes.ravel()[len(strokes) :]:
        ax.axis("off")
    if len(plan.strokes) > MAX_SPEED_PANELS:
        fig.suptitle(f"first {MAX_SPEED_PANELS} of {len(plan.strokes)} strokes", fontsize=9)
    fig.tight_layout()
    return fig


def write_preview(
    plan: Plan, cell: CellConfig, path: str | os.PathLike[str], *, speed_plot_path: str | os.PathLike[str] | None = None
) -> None:
    """Write the plate preview PNG to ``path`` (and the speed/flow plot to ``speed_plot_path``),
    atomically: a failure leaves no partial file."""
    save_figure_atomic(render_plate(plan, cell), Path(path), dpi=DPI)
    if speed_plot_path is not None:
        save_figure_atomic(render_speed(plan), Path(speed_plot_path), dpi=SPEED_DPI)
