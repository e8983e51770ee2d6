"""The preview: plate PNG with predicted widths, and the speed/flow plot."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from ka.cellconfig import CellConfig
from ka.planner import plan_line
from ka.preview import sauce_colours, write_preview
from tests.ka.test_planner import curves

CELL = CellConfig()


def _band_px(png: np.ndarray, colour) -> int:
    """Height, px, of the sauce-coloured band in the image's middle column."""
    col = png[:, png.shape[1] // 2, :3]
    match = np.all(np.abs(col - np.asarray(colour[:3])) < 0.02, axis=1)
    return int(match.sum())


def test_preview_draws_strokes_at_their_predicted_width(tmp_path):
    thin = plan_line(curves(), CELL, length_mm=100.0, width_mm=6.0, sauce="ketchup")
    wide = plan_line(curves(), CELL, length_mm=100.0, width_mm=18.0, sauce="ketchup")
    bands = []
    for plan, name in ((thin, "thin.png"), (wide, "wide.png")):
        write_preview(plan, CELL, tmp_path / name)
        png = imread(tmp_path / name)
        bands.append(_band_px(png, sauce_colours(plan)["ketchup"]))
    # Both lines cross the image centre; the band heights scale with the widths, 6 : 18,
    # within a pixel of antialiasing at each edge.
    assert bands[0] > 3
    assert bands[1] == pytest.approx(3.0 * bands[0], abs=4)


def test_preview_lists_warnings_and_writes_the_speed_plot(tmp_path):
    plan = plan_line(curves(peak_ml_s=0.25), CELL, length_mm=200.0, width_mm=12.0, sauce="s")
    assert len(plan.strokes) > 1
    write_preview(plan, CELL, tmp_path / "p.png", speed_plot_path=tmp_path / "speed.png")
    for name in ("p.png", "speed.png"):
        png = imread(tmp_path / name)
        assert png.ndim == 3 and png.shape[0] > 200
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png", "speed.png"]  # no temporary left


def test_failed_preview_writes_nothing(tmp_path):
    plan = plan_line(curves(), CELL, length_mm=50.0, width_mm=10.0, sauce="s")
    (tmp_path / "p.png").mkdir()  # the target cannot be replaced
    with pytest.raises(OSError):
        write_preview(plan, CELL, tmp_path / "p.png")
    assert [p.name for p in tmp_path.iterdir()] == ["p.png"] and not any((tmp_path / "p.png").iterdir())
