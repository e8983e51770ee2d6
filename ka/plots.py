"""Figures of datasets (and later of predictions and plans), built as bare
``matplotlib.figure.Figure`` objects (no pyplot: no GUI backend, no global figure state,
and a faster import) so they work on a machine without a screen."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM, measured_flow_curve, measured_stacking_curve
from ka.dataset_records import Dataset
from ka.files import atomic_write

PAPER_FIGURE_LIQUIDS = ("maple_syrup", "sriracha", "horseradish_sauce")


def save_figure_atomic(fig: Figure, path: Path, dpi: int = 110) -> None:
    """Write ``fig`` to ``path`` (format from its suffix) atomically, so a failure leaves
    no partial image."""
    path = Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt))


def overview_figure(ds: Dataset, path: Path, liquids: Sequence[str] | None = None, max_fills: int = 4) -> None:
    """The paper's Figure 3, first three columns, for a few liquids: exploration torque,
    measured flow-rate curves and measured stacking curve, one row per liquid, one colour
    per fill. Default liquids: the three test sauces whose magnitudes the paper reports
    (maple syrup, sriracha, horseradish) when present, else the first three test liquids
    (or train ones if there are none)."""
    if liquids is None:
        tests = [n for n, liq in ds.liquids.items() if liq.split == "test"]
        paper = [n for n in PAPER_FIGURE_LIQUIDS if n in tests]
        liquids = paper if len(paper) == len(PAPER_FIGURE_LIQUIDS) else (tests or list(ds.liquids))[:3]
    fig = Figure(figsize=(13, 3.2 * len(liquids)))
    axes = fig.subplots(len(liquids), 3, squeeze=False)
    for row, name in zip(axes, liquids):
        liquid = ds.liquids[name]
        trials = sorted((t for t in ds.trials.values() if t.liquid == name), key=lambda t: t.fill_ml)
        if len(trials) > max_fills:
            trials = [trials[i] for i in np.linspace(0, len(trials) - 1, max_fills).round().astype(int)]
        colours = matplotlib.colormaps["viridis"](np.linspace(0.0, 0.9, max(len(trials), 1)))
        for trial, colour in zip(trials, colours):
            label = f"{trial.fill_ml:.0f} ml"
            row[0].plot(trial.explore.t_s, trial.explore.torque_nm, color=colour, lw=0.5, label=label)
            flow = measured_flow_curve(trial.squeeze.scale_t_s, trial.squeeze.scale_mass_g, liquid.density_g_ml)
            row[1].plot(FLOW_T_S, flow, "o-", color=colour, ms=3, label=label)
        row[0].set(title=f"{name}: exploration torque", xlabel="time (s)", ylabel="torque (N·m)")
        row[1].set(title="measured flow-rate curve", xlabel="time (s)", ylabel="flow (ml/s)")
        row[0].legend(fontsize=7)
        if liquid.stacking is not None and liquid.stacking.thickness_mm.size >= 3:
            st = liquid.stacking
            row[2].plot(st.thickness_mm, st.volume_per_length_ml_cm, "k.", label="labelled streams")
            row[2].plot(
                STACKING_WIDTHS_MM,
                measured_stacking_curve(st.volume_per_length_ml_cm, st.thickness_mm),
                "r-",
                label="curve",
            )
            row[2].legend(fontsize=7)
        else:
            row[2].text(0.5, 0.5, "no stacking data", ha="center", va="center", transform=row[2].transAxes)
        row[2].set(title="stacking-pattern curve", xlabel="width (mm)", ylabel="volume per length (ml/cm)")
    fig.suptitle(f"{ds.source}: {len(ds.trials)} trials, {len(ds.liquids)} liquids")
    fig.tight_layout()
    save_figure_atomic(fig, path)
