"""Cell config: the shipped TOML files load, and each kind of mistake gives an error that
names the file, the key and the fix."""

from __future__ import annotations

import numpy as np
import pytest

from ka.cellconfig import CELLS_DIR, SIM_CELL, Plate, load_cell_config
from ka.config import ConfigError

SIM_TOML = (CELLS_DIR / "sim.toml").read_text()


def test_sim_toml_is_the_simulated_cell_defaults():
    assert load_cell_config("sim") == SIM_CELL


def test_example_robot_cell_loads_with_its_addresses():
    cfg = load_cell_config(CELLS_DIR / "ur5e_example.toml")
    assert cfg.robot.host == "192.168.1.10" and cfg.gripper.host == "192.168.1.20" and cfg.gripper.port == 1000
    assert cfg.bottle == SIM_CELL.bottle and cfg.squeeze_profile == SIM_CELL.squeeze_profile


@pytest.mark.parametrize(
    "edit, message",
    [
        (("speed_mm_s = 250.0", "speed_mm_s = -1.0"), "[limits]: 'speed_mm_s' must be positive"),
        (('shape = "circle"', 'shape = "oval"'), "'shape' must be one of circle, rectangle"),
        (("yaw_deg = 0.0", "yaw_deg = 0.0\ncolour = 1"), "unknown key(s) colour"),
        (("travel_height_mm = 40.0", "travel_height_mm = 10.0"), "'travel_height_mm' (10.0) must be above"),
        (
            ("workspace_min_mm = [-200.0, -200.0, 2.0]", "workspace_min_mm = [-200.0, -200.0, 20.0]"),
            "'nozzle_height_mm' = 15.0 mm is outside the workspace z range",
        ),
        (("open_mm = 68.0", "open_mm = 60.0"), "'open_mm' must be wider than the squeeze profile"),
        (("frequency_hz = 500.0", 'frequency_hz = "fast"'), "'frequency_hz' must be a finite number"),
        (("nozzle_diameter_mm = 3.2", ""), "missing key 'nozzle_diameter_mm'"),
        (("margin_mm = 15.0", "margin_mm = 200.0"), "the margin leaves no drawable area"),
    ],
)
def test_bad_values_are_named(tmp_path, edit, message):
    path = tmp_path / "cell.toml"
    path.write_text(SIM_TOML.replace(*edit, 1))
    with pytest.raises(ConfigError) as err:
        load_cell_config(path)
    assert message in str(err.value) and str(path) in str(err.value)


def test_unreadable_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\nhost = 1")
    with pytest.raises(ConfigError, match="not readable TOML"):
        load_cell_config(bad)
    with pytest.raises(ConfigError, match="no such cell config; pass a TOML file or one of sim, ur5e_example"):
        load_cell_config("no_such_cell")


def test_plate_contains_respects_margin_and_shape():
    circle = Plate(shape="circle", diameter_mm=200.0, margin_mm=10.0)
    assert circle.contains(np.array([89.9, 0.0, 64.0]), np.array([0.0, 90.1, 64.0])).tolist() == [True, False, False]
    rect = Plate(shape="rectangle", width_mm=300.0, height_mm=100.0, margin_mm=10.0)
    assert rect.contains(np.array([139.0, 139.0]), np.array([39.0, 41.0])).tolist() == [True, False]
