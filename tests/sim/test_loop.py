"""The simulated cell's 500 Hz loop and fault injection."""

from __future__ import annotations

import numpy as np
import pytest

from ka.cell import ConnectionLost, GripperFault, Motion, ProtectiveStop, SensorFault
from sim.cell import SimCell
from sim.loop import Faults, PeriodicLoop


def test_realtime_loop_keeps_its_period():
    loop = PeriodicLoop(500.0, realtime=True)
    loop.start()
    for _ in range(250):  # 0.5 s
        loop.tick()
    stats = loop.stats()
    # A shared 2-core CI machine: the median must be the period within 0.2 ms.
    assert abs(stats["period_p50_ms"] - 2.0) < 0.2
    assert stats["ticks"] == 250


def test_fault_parse_and_timing():
    f = Faults.parse("protective-stop@2:4.5")
    assert (f.kind, f.motion, f.at_s) == ("protective-stop", 2, 4.5)
    assert not f.due(1, 10.0) and not f.due(2, 4.0) and f.due(2, 4.5)
    assert Faults.parse("ft-nan").motion == 0  # sensor faults hit the exploration
    with pytest.raises(ValueError, match="unknown fault 'melt'"):
        Faults.parse("melt")
    with pytest.raises(ValueError, match="write KIND or KIND@MOTION:SECONDS"):
        Faults.parse("arm-lost@x:y")


@pytest.mark.parametrize(
    "kind, error",
    [
        ("protective-stop", ProtectiveStop),
        ("arm-lost", ConnectionLost),
        ("gripper-lost", ConnectionLost),
        ("gripper-error", GripperFault),
        ("interrupt", KeyboardInterrupt),
    ],
)
def test_squeeze_fault_is_raised_after_the_partial_stroke_lands(kind, error):
    cell = SimCell(seed=3, faults=Faults(kind, motion=1, at_s=6.0))
    cell.load_bottle("ketchup", 400.0)
    t = np.linspace(0.0, 17.0, 1701)
    motion = Motion(t, np.linspace(-50.0, 50.0, t.size), np.zeros_like(t), np.full_like(t, 15.0))
    with pytest.raises(error):
        cell.squeeze(motion)
    stroke, end_s, _ = cell.strokes[-1]
    # The nozzle stopped at the fault: nothing lies beyond where it was at 6 s.
    assert stroke.x_mm[stroke.volume_per_length_ml_cm > 1e-3].max() <= np.interp(6.0, t, motion.x_mm) + 3.0
    assert cell.fill_ml < 400.0  # what flowed before the fault is gone


def test_exploration_faults_corrupt_the_signal_as_a_sensor_would():
    for kind in ("ft-nan", "ft-saturation", "slip"):
        cell = SimCell(seed=1, faults=Faults(kind, at_s=4.0))
        cell.load_bottle("ketchup", 300.0)
        rec = cell.explore()
        after = rec.t_s >= 4.0
        if kind == "ft-nan":
            assert np.isnan(rec.torque_nm[after]).all() and np.isfinite(rec.torque_nm[~after]).all()
        elif kind == "ft-saturation":
            assert (rec.torque_nm[after] == 10.0).all()
        else:
            clean = SimCell(seed=1)
            clean.load_bottle("ketchup", 300.0)
            np.testing.assert_allclose(
                rec.torque_nm - clean.explore().torque_nm, np.where(after, 0.15, 0.0), atol=1e-12
            )
    cell = SimCell(seed=1, faults=Faults("ft-dropout", at_s=4.0))
    cell.load_bottle("ketchup", 300.0)
    with pytest.raises(SensorFault, match="no data"):
        cell.explore()


def test_rack_puts_back_the_same_bottle():
    cell = SimCell(seed=2)
    cell.load_bottle("ketchup", 300.0)
    cell.squeeze(Motion.hold(0.0, 0.0, 15.0, 17.0))
    left = cell.fill_ml
    cell.load_bottle("maple_syrup", 200.0)
    cell.load_bottle("ketchup", None)
    assert cell.fill_ml == left
    with pytest.raises(ValueError, match="no bottle of honey_mustard was loaded before"):
        cell.load_bottle("honey_mustard", None)
