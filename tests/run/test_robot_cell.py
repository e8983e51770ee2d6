"""RobotCell driven by in-process fakes of the arm, gripper, scale and operator: a full
collect_trial, a squeeze along a path, and the fault paths."""

from __future__ import annotations

import numpy as np
import pytest

from ka.cell import ConnectionLost, Motion, ProtectiveStop, SensorFault
from ka.cellconfig import SIM_CELL
from ka.config import ConfigError
from run import kinematics as kin
from run.collect import TrialTask, collect_trial
from run.hw.ur5e import ArmState
from run.robot_cell import MissingDevice, RobotCell, connect_robot_cell

BOTTLE_G = 450.0  # what the fake wrist feels after the bottle goes in
LEVER_M = 0.02  # the fake liquid's lever about the explore axis at 90 deg


class FakeArm:
    """A kinematic arm: joints jump to each servo/move target; one RTDE sample per cycle
    (2 ms of robot time); the wrist reads the loaded bottle's weight (base -z) and a torque
    about the tool z axis of m g LEVER sin(angle turned)."""

    frequency_hz = 500.0

    def __init__(self, cfg=SIM_CELL) -> None:
        self.cfg = cfg
        self.q = np.asarray(cfg.robot.home_joints_rad, dtype=float).copy()
        self.t = 1000.0
        self.loaded_g = 0.0
        self.zeroed = False
        self.servo_targets: list[np.ndarray] = []
        self.stopped = False
        self.fail_at_cycle: int | None = None
        self.fail_with: Exception | None = None
        self.nan_after_cycle: int | None = None
        self.cycles = 0
        self.q_explore0 = self.q[5]

    def cycle_start(self):
        self.cycles += 1
        self.t += 0.002
        if self.fail_at_cycle is not None and self.cycles >= self.fail_at_cycle:
            raise self.fail_with
        return self.cycles

    def cycle_end(self, token) -> None:
        pass

    def state(self) -> ArmState:
        tcp = kin.forward_kinematics(self.q, np.asarray(self.cfg.robot.tcp_offset_m_rad))
        weight = self.loaded_g / 1000.0 * 9.81
        torque = weight * LEVER_M * np.sin(self.q[5] - self.q_explore0)
        axis = tcp[:3, 2]
        wrench = np.concatenate([[0.0, 0.0, -weight], torque * axis])
        if self.nan_after_cycle is not None and self.cycles > self.nan_after_cycle:
            wrench[5] = np.nan
        return ArmState(self.t, self.q.copy(), kin.matrix_to_pose(tcp), wrench, 1)

    def servo_j(self, q, dt_s) -> None:
        self.servo_targets.append(np.asarray(q, dtype=float).copy())
        self.q = np.asarray(q, dtype=float).copy()

    def move_j(self, q, speed_rad_s=0.5, accel_rad_s2=0.8) -> None:
        self.q = np.asarray(q, dtype=float).copy()
        self.q_explore0 = self.q[5]

    def servo_stop(self) -> None:
        pass

    def inverse_kinematics(self, pose, q_near):
        q, found = kin.inverse_kinematics(kin.pose_to_matrix(pose), q_near, np.asarray(self.cfg.robot.tcp_offset_m_rad))
        if not found:
            raise ValueError("no solution")
        return q

    def zero_ft(self) -> None:
        self.zeroed = True
        self.loaded_g = 0.0

    def stop(self) -> None:
        self.stopped = True

    # context manager for connect_robot_cell
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.closed = True


class FakeGripper:
    open_mm = 68.0
    open_speed_mm_s = 60.0

    def __init__(self) -> None:
        self.pos = 68.0
        self.profile = None
        self.opened = 0
        self.lose_at_s: float | None = None
        self.moves: list[float] = []

    def move(self, pos_mm, speed_mm_s, *, wait=True) -> None:
        self.pos = pos_mm
        self.moves.append(pos_mm)

    def start_profile(self, t_s, gripper_mm) -> None:
        self.profile = (np.asarray(t_s), np.asarray(gripper_mm))

    def update(self, t_s) -> float:
        if self.lose_at_s is not None and t_s >= self.lose_at_s:
            raise ConnectionLost("gripper: connection to WSG50 lost (test)")
        self.pos = float(np.interp(t_s, *self.profile))
        return self.pos

    def position_mm(self) -> float:
        return self.pos

    def open(self) -> None:
        self.opened += 1
        self.pos = self.open_mm

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.closed = True


class FakeScale:
    def __init__(self, arm: FakeArm) -> None:
        self.arm = arm
        self.tared_at = arm.t

    def read_g(self) -> float:
        return 0.5 * (self.arm.t - self.tared_at)  # 0.5 g/s landing

    def tare(self) -> None:
        self.tared_at = self.arm.t


class FakeOperator:
    """Inserts the bottle when asked (the wrist then feels it) and reads widths."""

    def __init__(self, arm: FakeArm) -> None:
        self.arm = arm
        self.prompts: list[str] = []

    def confirm(self, message: str) -> None:
        self.prompts.append(message)
        if "bottle" in message:
            self.arm.loaded_g = BOTTLE_G

    def ask_widths_mm(self, length_mm: float) -> np.ndarray:
        return np.array([8.0, 10.0, 12.0])


def _cell(**kw):
    arm, gripper = FakeArm(), FakeGripper()
    cell = RobotCell(
        SIM_CELL, arm, gripper, scale=kw.pop("scale", None) or FakeScale(arm), operator=FakeOperator(arm), **kw
    )
    return cell, arm, gripper


def test_a_full_trial_of_the_collection_protocol():
    cell, arm, gripper = _cell()
    trial = collect_trial(cell, TrialTask("t00000", "ketchup", "train", 300.0))
    assert arm.zeroed  # tared with the fingers empty
    assert trial.total_mass_g == pytest.approx(BOTTLE_G, abs=0.05)
    ex = trial.explore
    # 1 s turn + 10 s hold at 500 Hz on robot time from 0.
    assert ex.t_s[0] == 0.0 and ex.t_s[-1] == pytest.approx(11.0, abs=0.003)
    assert np.all(np.diff(ex.t_s) > 0) and ex.t_s.size == 5501
    assert ex.angle_rad[-1] == pytest.approx(np.pi / 2, abs=1e-9)
    # min-jerk: half way at 0.5 s, at rest from 1 s.
    assert np.interp(0.5, ex.t_s, ex.angle_rad) == pytest.approx(np.pi / 4, abs=0.01)
    # Torque about the explore axis = the fake's m g LEVER sin(angle).
    expected = BOTTLE_G / 1000 * 9.81 * LEVER_M * np.sin(ex.angle_rad)
    np.testing.assert_allclose(ex.torque_nm, expected, atol=1e-9)
    sq = trial.squeeze
    # The fixed profile (17 s), the release (0.3 s) and 2 s of drip.
    assert sq.t_s[-1] == pytest.approx(19.3, abs=0.003)
    np.testing.assert_allclose(sq.gripper_mm, np.interp(sq.t_s, [0, 2, 17, 17.3], [64, 51, 48, 68]), atol=0.01)
    np.testing.assert_allclose(sq.wrist_force_n, BOTTLE_G / 1000 * 9.81, rtol=1e-12)
    # The scale at 5 Hz on the squeeze clock.
    np.testing.assert_allclose(np.diff(sq.scale_t_s), 0.2, atol=1e-6)
    assert sq.scale_mass_g[-1] > sq.scale_mass_g[0]
    # The nozzle held still over the scale at the nozzle height.
    tcp = kin.forward_kinematics(np.array(arm.servo_targets[-100:]), np.asarray(SIM_CELL.robot.tcp_offset_m_rad))
    np.testing.assert_allclose(
        kin.base_to_plate_mm(tcp[:, :3, 3], SIM_CELL.plate), [[-150.0, 0.0, 15.0]] * 100, atol=1e-6
    )


def test_a_squeeze_follows_the_motion_and_the_commanded_fingers():
    cell, arm, gripper = _cell()
    t = np.linspace(0.0, 2.0, 201)
    motion = Motion(
        t,
        -50.0 + 40.0 * t,
        10.0 * np.sin(t),
        np.full(t.size, 15.0),
        gripper_mm=np.interp(t, [0, 1.5, 2.0], [64.0, 60.0, 68.0]),
    )
    rec = cell.squeeze(motion)
    assert rec.t_s[-1] == pytest.approx(4.0, abs=0.003)
    q = np.array(arm.servo_targets)
    tcp = kin.forward_kinematics(q, np.asarray(SIM_CELL.robot.tcp_offset_m_rad))
    p = kin.base_to_plate_mm(tcp[:, :3, 3], SIM_CELL.plate)
    ticks = np.arange(q.shape[0]) * 0.002
    x, y, z = motion.position_at(ticks)
    # Joint-space interpolation between the 50 Hz IK samples deviates from the straight
    # plate-frame path by well under 0.05 mm at these speeds.
    assert np.max(np.abs(p - np.stack([x, y, z], -1))) < 0.05
    np.testing.assert_allclose(rec.gripper_mm, np.interp(rec.t_s, t, motion.gripper_mm), atol=1e-9)
    # A dry run keeps the fingers at the first command.
    dry = cell.squeeze(motion, dispense=False)
    np.testing.assert_allclose(dry.gripper_mm, 64.0)


def test_a_travel_move_releases_the_fingers_and_ends_on_the_last_point():
    cell, arm, gripper = _cell()
    cell.travel(np.array([-50.0, 0.0, 50.0]), np.array([0.0, 40.0, 0.0]), np.array([40.0, 40.0, 40.0]))
    assert gripper.moves[-1] == 68.0
    tcp = kin.forward_kinematics(arm.q, np.asarray(SIM_CELL.robot.tcp_offset_m_rad))
    np.testing.assert_allclose(kin.base_to_plate_mm(tcp[:3, 3], SIM_CELL.plate), [50.0, 0.0, 40.0], atol=1e-6)


def test_a_protective_stop_mid_motion_stops_the_arm_and_opens_the_fingers():
    cell, arm, gripper = _cell()
    t = np.linspace(0.0, 2.0, 21)
    arm.fail_at_cycle, arm.fail_with = 300, ProtectiveStop("arm: protective stop (test)")
    with pytest.raises(ProtectiveStop):
        cell.squeeze(Motion(t, 40 * t, 0 * t, 15 + 0 * t))
    assert arm.stopped and gripper.opened == 1


def test_a_lost_gripper_connection_stops_the_arm():
    cell, arm, gripper = _cell()
    gripper.lose_at_s = 0.5
    t = np.linspace(0.0, 2.0, 21)
    with pytest.raises(ConnectionLost, match="WSG50"):
        cell.squeeze(Motion(t, 40 * t, 0 * t, 15 + 0 * t))
    assert arm.stopped and gripper.opened == 1


def test_nan_torque_during_exploration_is_a_sensor_fault_and_stops_the_arm():
    cell, arm, gripper = _cell()
    cell.load_bottle("ketchup", 300.0)
    arm.nan_after_cycle = arm.cycles + 100
    with pytest.raises(SensorFault, match="non-finite"):
        cell.explore()
    assert arm.stopped and gripper.opened == 1


def test_an_implausible_weight_is_a_sensor_fault():
    cell, arm, gripper = _cell()
    cell.load_bottle("ketchup", 300.0)
    arm.loaded_g = -450.0  # e.g. the force sign convention is wrong
    with pytest.raises(SensorFault, match="plausible"):
        cell.weigh_bottle_g()


def test_widths_come_from_the_operator_one_per_mm():
    cell, _, _ = _cell()
    t = np.linspace(0.0, 1.0, 11)
    widths = cell.measure_widths_mm(Motion(t, 100.0 * t, 0 * t, 15 + 0 * t))
    assert widths.size == 101
    assert widths[0] == 8.0 and widths[50] == 10.0 and widths[-1] == 12.0


def test_without_a_scale_or_an_operator_the_cell_says_what_is_missing():
    arm, gripper = FakeArm(), FakeGripper()
    cell = RobotCell(SIM_CELL, arm, gripper)
    with pytest.raises(MissingDevice, match="no scale"):
        cell.read_scale_g()
    with pytest.raises(MissingDevice, match="operator"):
        cell.load_bottle("ketchup", 300.0)


def test_connect_robot_cell_stops_and_closes_everything_whatever_happens():
    import dataclasses

    cfg = dataclasses.replace(
        SIM_CELL,
        robot=dataclasses.replace(SIM_CELL.robot, host="10.0.0.1"),
        gripper=dataclasses.replace(SIM_CELL.gripper, host="10.0.0.2"),
    )
    arm, gripper = FakeArm(cfg), FakeGripper()
    with pytest.raises(RuntimeError, match="boom"):
        with connect_robot_cell(cfg, arm_factory=lambda c: arm, gripper_factory=lambda c: gripper) as cell:
            assert cell.check_tcp() < 1e-6
            raise RuntimeError("boom")
    assert arm.stopped and gripper.opened == 1 and arm.closed and gripper.closed
    with pytest.raises(ConfigError, match="host"):
        with connect_robot_cell(SIM_CELL):
            pass


def test_putting_a_bottle_back_asks_for_that_bottle():
    # Multi-sauce drawings and resumed runs call load_bottle(liquid, None).
    cell, arm, gripper = _cell()
    cell.load_bottle("ketchup", 300.0)
    cell.load_bottle("mayo", 200.0)
    cell.load_bottle("ketchup", None)
    assert cell.operator.prompts[-1] == "Put back the bottle of ketchup used before in the holder"
    assert cell.weigh_bottle_g() > 0.0
