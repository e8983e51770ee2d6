"""A picture of the simulated plate after drawing: every stream as laid by the deposit
physics, at the width it has when the operator reads it (``SimCell.measure_widths_mm``)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon, Rectangle

from ka.cellconfig import CellConfig
from ka.plots import save_figure_atomic
from sim.cell import LABEL_DELAY_S, SimCell

# Sauce-like colours, assigned to liquids in the order they appear on the plate.
SAUCE_COLOURS = ("#5a2d0c", "#b3261e", "#c98b2b", "#3d5a1e", "#7a4f9a", "#1f5f8b")


def ribbon_xy(x_mm: np.ndarray, y_mm: np.ndarray, width_mm: np.ndarray) -> np.ndarray:
    """Outline of a ribbon of ``width_mm`` [B] around the centre line (x, y) [B], as a closed
    polygon [2B, 2] (left edge forward, right edge back)."""
    dx, dy = np.gradient(x_mm), np.gradient(y_mm)
    norm = np.maximum(np.hypot(dx, dy), 1e-9)
    nx, ny = -dy / norm, dx / norm
    half = width_mm / 2.0
    left = np.stack([x_mm + nx * half, y_mm + ny * half], axis=1)
    right = np.stack([x_mm - nx * half, y_mm - ny * half], axis=1)
    return np.concatenate([left, right[::-1]])


def plate_figure(cell: SimCell, cfg: CellConfig, title: str = "", colours: dict[str, str] | None = None) -> Figure:
    """The plate (plate frame, mm) with every stroke the cell has laid since the last
    ``clear_plate``; ``colours`` (liquid → colour, e.g. the drawing's stroke colours) for the
    liquids it names, the palette for the others."""
    fig = Figure(figsize=(6, 6), dpi=110)
    ax = fig.add_subplot()
    plate = cfg.plate
    if plate.shape == "circle":
        ax.add_patch(Circle((0, 0), plate.diameter_mm / 2, fc="#f4f1ea", ec="#999"))
        half = (plate.diameter_mm / 2,) * 2
    else:
        ax.add_patch(
            Rectangle(
                (-plate.width_mm / 2, -plate.height_mm / 2), plate.width_mm, plate.height_mm, fc="#f4f1ea", ec="#999"
            )
        )
        half = (plate.width_mm / 2, plate.height_mm / 2)
    colours = dict(colours or {})
    palette = [c for c in SAUCE_COLOURS if c not in colours.values()]
    for (stroke, end_s, bead), liquid in zip(cell.strokes, cell.stroke_liquids):
        colour = colours.setdefault(liquid, palette[len(colours) % len(palette)])
        width = cell.world.stroke_widths_mm(stroke, end_s + LABEL_DELAY_S, bead)
        wet = width > 0
        if wet.sum() < 2:
            continue
        ax.add_patch(
            Polygon(
                ribbon_xy(stroke.x_mm[wet], stroke.y_mm[wet], width[wet]), closed=True, fc=colour, ec="none", alpha=0.9
            )
        )
    drawn = {liquid: colour for liquid, colour in colours.items() if liquid in cell.stroke_liquids}
    for liquid, colour in drawn.items():
        ax.plot([], [], color=colour, lw=6, label=liquid.replace("_", " "))
    if drawn:  # an empty plate (a run refused after exploring) has no legend
        ax.legend(loc="upper right", fontsize=8, frameon=False)
    ax.set_xlim(-half[0] - 5, half[0] + 5)
    ax.set_ylim(-half[1] - 5, half[1] + 5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(title or "simulated plate after drawing", fontsize=10)
    return fig


def write_plate_image(
    cell: SimCell, cfg: CellConfig, path, title: str = "", colours: dict[str, str] | None = None
) -> None:
    """Render :func:`plate_figure` to a PNG at ``path``, atomically."""
    save_figure_atomic(plate_figure(cell, cfg, title, colours), path)
