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
    assert Faults.parse("ft-nan").motion == 0  # a bare sensor fault hits the exploration
    assert Faults.parse("interrupt").motion == 1  # any other the first squeeze cycle
    assert (Faults.parse("slip@2:3").motion, Faults.parse("ft-nan@1:2").motion) == (2, 1)  # the cycle given


@pytest.mark.parametrize(
    "text, message",
    [
        ("melt", "unknown fault kind 'melt'; choose one of protective-stop, arm-lost"),
        ("meteor@1:2", "unknown fault kind 'meteor'"),  # the kind is named, not the syntax
        ("arm-lost@x:y", "write KIND or KIND@CYCLE:SECONDS"),
        ("arm-lost@1:", None),  # the default time
        ("arm-lost@-1:2", "the cycle must be 0 or more"),
        ("slip@1:nan", "the time a finite number of seconds"),
        ("slip@1:-2", "the time a finite number of seconds"),
    ],
)
def test_fault_parse_refuses_what_cannot_fire(text, message):
    if message is None:
        assert Faults.parse(text).at_s == 3.0
        return
    with pytest.raises(ValueError, match=message):
        Faults.parse(text)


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
        cell = SimCell(seed=1, faults=Faults(kind, motion=0, at_s=4.0))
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
    for kind, error in (
        ("ft-dropout", SensorFault),
        ("protective-stop", ProtectiveStop),
        ("interrupt", KeyboardInterrupt),
    ):
        cell = SimCell(seed=1, faults=Faults(kind, motion=0, at_s=4.0))
        cell.load_bottle("ketchup", 300.0)
        with pytest.raises(error):  # raised in the exploration, not silently dropped
            cell.explore()
        assert cell.faults.fired


def _squeeze_line(cell):
    t = np.linspace(0.0, 17.0, 1701)
    return cell.squeeze(Motion(t, np.linspace(-50.0, 50.0, t.size), np.zeros_like(t), np.full_like(t, 15.0)))


@pytest.mark.parametrize(
    "kind, message",
    [("ft-dropout", "no data"), ("ft-nan", "non-finite reading"), ("ft-saturation", "saturation limit")],
)
def test_sensor_faults_given_for_a_squeeze_fire_in_it(kind, message):
    cell = SimCell(seed=3, faults=Faults(kind, motion=1, at_s=6.0))
    cell.load_bottle("ketchup", 400.0)
    clean = cell.explore()  # the exploration is not touched
    assert np.isfinite(clean.torque_nm).all() and not cell.faults.fired
    with pytest.raises(SensorFault, match=message):
        _squeeze_line(cell)
    assert cell.fill_ml < 400.0  # cut short at 6 s, after some sauce left


def test_slip_given_for_a_squeeze_jolts_its_wrist_force():
    cell = SimCell(seed=3, faults=Faults("slip", motion=1, at_s=6.0))
    clean = SimCell(seed=3)
    for c in (cell, clean):
        c.load_bottle("ketchup", 400.0)
    record, reference = _squeeze_line(cell), _squeeze_line(clean)
    jolt = record.wrist_force_n - reference.wrist_force_n
    caught = (record.t_s >= 6.0) & (record.t_s < 6.02)
    # 0.49 kg (bottle and 400 ml of ketchup) stopped from √(2 g · 1 cm) in 20 ms: 11 N during the
    # catch, nothing else.
    assert caught.any() and np.all((jolt[caught] > 5.0) & (jolt[caught] < 30.0))
    np.testing.assert_allclose(jolt[~caught], 0.0, atol=1e-9)
    assert cell.faults.fired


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
