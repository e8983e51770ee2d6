"""UR5e arm through ur_rtde: a typed adapter around ``rtde_control.RTDEControlInterface``
and ``rtde_receive.RTDEReceiveInterface`` (ur_rtde 1.6, signatures checked against the
installed package by ``tests/run/hw/test_ur5e.py``).

What the adapter guarantees:
- on connect: the receive interface subscribes only to the variables it reads
  (``RECEIVE_VARIABLES``) at the control rate; the control interface's watchdog is set
  (``setWatchdog``) so a stalled control loop stops the arm; TCP offset and payload
  come from the cell config (``setTcp``, ``setPayload``);
- every cycle of a motion loop: ``initPeriod`` ... ``waitPeriod`` bracket a fixed
  period; :meth:`UR5e.state` reads time, joints, TCP pose and wrench and raises
  :class:`ka.cell.ProtectiveStop` when ``isProtectiveStopped``/``isEmergencyStopped``
  or ``getSafetyMode`` says the arm is not in normal (or reduced) mode, and
  :class:`ka.cell.ConnectionLost` when the RTDE data stops (the robot timestamp does
  not advance) or the interface disconnects;
- on exit, whatever happened: ``servoStop``, ``stopScript``, disconnect both.

``getActualTCPForce`` is the wrench at the TCP expressed in the base frame (UR's
``actual_TCP_force``); :func:`torque_about_axis_nm` turns it into the torque about a
joint's rotation axis, and :func:`wrench_in_tool_frame` rotates it into the tool frame.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from ka.cell import ConnectionLost, ProtectiveStop
from run.hw.tcp import Connection

LOG = logging.getLogger("ka.hw.ur5e")

# Output variables of RTDE (UR "Real-Time Data Exchange (RTDE) Guide"); the receive side
# subscribes to exactly these.
RECEIVE_VARIABLES = (
    "timestamp",
    "actual_q",
    "actual_TCP_pose",
    "actual_TCP_force",
    "safety_mode",
    "safety_status_bits",
    "robot_mode",
    "runtime_state",
)
# safety_mode values (RTDE guide): 1 normal, 2 reduced; everything else stops us
# (3 protective stop, 4 recovery, 5 safeguard stop, 6/7 system/robot emergency stop,
# 8 violation, 9 fault, ...).
SAFETY_MODES_OK = (1, 2)
SAFETY_MODE_NAMES = {
    1: "normal",
    2: "reduced",
    3: "protective stop",
    4: "recovery",
    5: "safeguard stop",
    6: "system emergency stop",
    7: "robot emergency stop",
    8: "violation",
    9: "fault",
    10: "validate joint id",
    11: "undefined",
    12: "automatic mode safeguard stop",
    13: "three-position enabling stop",
}
SERVO_LOOKAHEAD_S = 0.1  # servoJ lookahead, s (ur_rtde range 0.03..0.2): smooth, ~0.1 s lag
SERVO_GAIN = 300.0  # servoJ proportional gain (range 100..2000); the ur_rtde examples' value
STALE_CYCLES = 25  # robot timestamp unchanged this many cycles (50 ms at 500 Hz): data lost
MOVE_SPEED_RAD_S = 0.5  # moveJ to a start or home pose
MOVE_ACCEL_RAD_S2 = 0.8


@dataclasses.dataclass(frozen=True)
class ArmState:
    """One RTDE sample.

    Attributes:
      timestamp_s: controller time, s (``getTimestamp``).
      q_rad: actual joint angles, rad. Shape [6].
      tcp_pose: actual TCP pose [x, y, z, rx, ry, rz], m and rad, base frame. Shape [6].
      tcp_wrench: [Fx, Fy, Fz, Tx, Ty, Tz] at the TCP, N and N·m, base frame. Shape [6].
      safety_mode: RTDE safety mode (1 normal).
    """

    timestamp_s: float
    q_rad: np.ndarray
    tcp_pose: np.ndarray
    tcp_wrench: np.ndarray
    safety_mode: int


class Arm(Protocol):
    """What :class:`run.robot_cell.RobotCell` needs from an arm (the UR5e adapter, or a
    fake in tests)."""

    frequency_hz: float

    def state(self) -> ArmState: ...
    def cycle_start(self) -> Any: ...
    def cycle_end(self, token: Any) -> None: ...
    def servo_j(self, q_rad: np.ndarray, dt_s: float) -> None: ...
    def move_j(
        self, q_rad: np.ndarray, speed_rad_s: float = MOVE_SPEED_RAD_S, accel_rad_s2: float = MOVE_ACCEL_RAD_S2
    ) -> None: ...
    def servo_stop(self) -> None: ...
    def inverse_kinematics(self, pose: np.ndarray, q_near_rad: np.ndarray) -> np.ndarray: ...
    def zero_ft(self) -> None: ...
    def stop(self) -> None: ...


def torque_about_axis_nm(
    wrench_base: np.ndarray, tcp_base_m: np.ndarray, axis_base: np.ndarray, axis_point_base_m: np.ndarray
) -> np.ndarray:
    """Torque about a rotation axis from a wrench measured at the TCP (base frame).

    The moment about a point J is M_J = M_TCP + (p_TCP - J) x F, and its component along
    the axis direction u is the torque about the axis line: tau = u . M_J.

    Args:
      wrench_base: [..., 6] force (N) and moment (N·m) at the TCP, base frame.
      tcp_base_m: TCP position, m, [..., 3].
      axis_base: unit axis direction, [..., 3]; axis_point_base_m: a point on it, m, [..., 3].
    Returns:
      torque about the axis, N·m, shape [...].
    """
    w = np.asarray(wrench_base, dtype=float)
    moment = w[..., 3:] + np.cross(np.asarray(tcp_base_m) - np.asarray(axis_point_base_m), w[..., :3])
    return np.sum(moment * np.asarray(axis_base), axis=-1)


def wrench_in_tool_frame(wrench_base: np.ndarray, R_tool_base: np.ndarray) -> np.ndarray:
    """A base-frame wrench [..., 6] expressed in the tool frame (R: tool axes in the base
    frame as columns, [..., 3, 3]): F_tool = R^T F_base, M_tool = R^T M_base."""
    w = np.asarray(wrench_base, dtype=float)
    Rt = np.swapaxes(np.asarray(R_tool_base, dtype=float), -1, -2)
    return np.concatenate([(Rt @ w[..., :3, None])[..., 0], (Rt @ w[..., 3:, None])[..., 0]], -1)


class UR5e(Connection):
    """A UR5e through ur_rtde. Use as a context manager.

    Args:
      host: controller address.
      frequency_hz: RTDE and control-loop rate, Hz (500 on e-series).
      tcp_offset_m_rad: TCP in the flange frame, [6] (m, rad).
      payload_kg, payload_cog_m: payload mass and centre of gravity (flange frame, m).
      watchdog_hz: the slowest input rate the controller tolerates before it stops the
        arm (``setWatchdog``); 0 disables it (never on a real cell).
      control_factory, receive_factory: build the ur_rtde interfaces (default: the
        installed ``rtde_control.RTDEControlInterface`` / ``rtde_receive.RTDEReceiveInterface``);
        tests pass fakes.
    """

    def __init__(
        self,
        host: str,
        *,
        frequency_hz: float = 500.0,
        tcp_offset_m_rad: tuple[float, ...] = (0.0,) * 6,
        payload_kg: float = 0.0,
        payload_cog_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        watchdog_hz: float = 50.0,
        control_factory: Callable[..., Any] | None = None,
        receive_factory: Callable[..., Any] | None = None,
    ) -> None:
        self.host = host
        self.frequency_hz = frequency_hz
        self.tcp_offset_m_rad = tuple(float(v) for v in tcp_offset_m_rad)
        self.payload_kg = payload_kg
        self.payload_cog_m = tuple(float(v) for v in payload_cog_m)
        self.watchdog_hz = watchdog_hz
        self._control_factory = control_factory
        self._receive_factory = receive_factory
        self.control: Any = None
        self.receive: Any = None
        self._last_timestamp = float("nan")
        self._stale = 0

    # -- connection ----------------------------------------------------------------------
    def connect(self) -> None:
        """Open receive then control, set the watchdog, TCP and payload."""
        control_factory, receive_factory = self._control_factory, self._receive_factory
        if control_factory is None or receive_factory is None:
            import rtde_control
            import rtde_receive

            control_factory = control_factory or rtde_control.RTDEControlInterface
            receive_factory = receive_factory or rtde_receive.RTDEReceiveInterface
        try:
            self.receive = receive_factory(self.host, self.frequency_hz, list(RECEIVE_VARIABLES))
            self.control = control_factory(self.host, self.frequency_hz)
        except RuntimeError as exc:
            self.close()
            raise ConnectionLost(
                f"arm: cannot connect to the UR5e at {self.host} ({exc}); check that the "
                f"robot is on, in remote control mode, and reachable"
            ) from None
        try:
            if self.watchdog_hz > 0:
                self._call("setWatchdog", self.watchdog_hz)
            self._call("setTcp", list(self.tcp_offset_m_rad))
            self._call("setPayload", float(self.payload_kg), list(self.payload_cog_m))
        except BaseException:
            self.close()
            raise
        LOG.info("connected to UR5e at %s (%.0f Hz)", self.host, self.frequency_hz)

    def close(self) -> None:
        """servoStop, stopScript and disconnect, each best effort."""
        if self.control is not None:
            for name in ("servoStop", "stopScript", "disconnect"):
                try:
                    getattr(self.control, name)()
                except Exception as exc:  # keep closing the rest
                    LOG.error("UR5e %s on close failed: %s", name, exc)
            self.control = None
        if self.receive is not None:
            try:
                self.receive.disconnect()
            except Exception as exc:
                LOG.error("UR5e receive disconnect failed: %s", exc)
            self.receive = None

    def _call(self, name: str, *args: Any) -> Any:
        """Call a control-interface method; a ur_rtde RuntimeError means the connection
        (or the control script) is gone."""
        if self.control is None:
            raise ConnectionLost(f"arm: not connected (calling {name})")
        try:
            return getattr(self.control, name)(*args)
        except RuntimeError as exc:
            raise ConnectionLost(f"arm: {name} failed ({exc}); the connection to the UR5e is lost") from None

    def _read(self, name: str) -> Any:
        if self.receive is None:
            raise ConnectionLost(f"arm: not connected (reading {name})")
        try:
            return getattr(self.receive, name)()
        except RuntimeError as exc:
            raise ConnectionLost(f"arm: {name} failed ({exc}); the RTDE connection to the UR5e is lost") from None

    # -- state and safety ----------------------------------------------------------------
    def check_safety(self) -> int:
        """Raise ProtectiveStop unless the arm is in normal or reduced mode; returns the
        safety mode."""
        if self._read("isProtectiveStopped"):
            raise ProtectiveStop("arm: protective stop; clear it on the teach pendant and check for a collision")
        if self._read("isEmergencyStopped"):
            raise ProtectiveStop("arm: emergency stop pressed; release it and re-enable the arm")
        mode = int(self._read("getSafetyMode"))
        if mode not in SAFETY_MODES_OK:
            raise ProtectiveStop(
                f"arm: safety mode {mode} ({SAFETY_MODE_NAMES.get(mode, 'unknown')}); clear it on the teach pendant"
            )
        return mode

    def state(self) -> ArmState:
        """One sample, after the safety checks; raises ConnectionLost on stale data."""
        if not self._read("isConnected"):
            raise ConnectionLost("arm: the RTDE receive interface is disconnected")
        mode = self.check_safety()
        ts = float(self._read("getTimestamp"))
        if ts == self._last_timestamp:
            self._stale += 1
            if self._stale >= STALE_CYCLES:
                raise ConnectionLost(
                    f"arm: no new RTDE data for {self._stale} cycles ({self._stale / self.frequency_hz * 1000:.0f} ms)"
                )
        else:
            self._stale = 0
        self._last_timestamp = ts
        return ArmState(
            timestamp_s=ts,
            q_rad=np.asarray(self._read("getActualQ"), dtype=float),
            tcp_pose=np.asarray(self._read("getActualTCPPose"), dtype=float),
            tcp_wrench=np.asarray(self._read("getActualTCPForce"), dtype=float),
            safety_mode=mode,
        )

    # -- the fixed-period loop -------------------------------------------------------------
    def cycle_start(self) -> Any:
        """Start one control period (``initPeriod``); pass the token to :meth:`cycle_end`."""
        return self._call("initPeriod")

    def cycle_end(self, token: Any) -> None:
        """Kick the watchdog and sleep out the period (``waitPeriod``)."""
        if self.watchdog_hz > 0:
            self._call("kickWatchdog")
        self._call("waitPeriod", token)

    # -- motion ----------------------------------------------------------------------------
    def servo_j(self, q_rad: np.ndarray, dt_s: float) -> None:
        """Servo to joint target ``q_rad`` [6] over ``dt_s`` (``servoJ``; speed and
        acceleration are unused by ur_rtde's servoJ)."""
        if not self._call("servoJ", [float(v) for v in q_rad], 0.0, 0.0, float(dt_s), SERVO_LOOKAHEAD_S, SERVO_GAIN):
            self.check_safety()
            raise ConnectionLost("arm: servoJ was refused by the controller (control script not running)")

    def move_j(
        self, q_rad: np.ndarray, speed_rad_s: float = MOVE_SPEED_RAD_S, accel_rad_s2: float = MOVE_ACCEL_RAD_S2
    ) -> None:
        """Blocking ``moveJ`` to ``q_rad`` [6]; a refused or interrupted move raises."""
        ok = self._call("moveJ", [float(v) for v in q_rad], float(speed_rad_s), float(accel_rad_s2), False)
        self.check_safety()
        if not ok:
            raise ConnectionLost("arm: moveJ did not complete (control script stopped)")

    def servo_stop(self) -> None:
        self._call("servoStop")

    def inverse_kinematics(self, pose: np.ndarray, q_near_rad: np.ndarray) -> np.ndarray:
        """The controller's IK for a TCP pose [6] (active TCP), nearest ``q_near_rad``;
        raises ValueError when it has no solution."""
        pose_list = [float(v) for v in pose]
        near = [float(v) for v in q_near_rad]
        if not self._call("getInverseKinematicsHasSolution", pose_list, near):
            raise ValueError(f"arm: no inverse kinematics solution for TCP pose {np.round(pose, 4).tolist()}")
        return np.asarray(self._call("getInverseKinematics", pose_list, near), dtype=float)

    def zero_ft(self) -> None:
        """Zero the built-in F/T sensor (``zeroFtSensor``)."""
        if not self._call("zeroFtSensor"):
            raise ConnectionLost("arm: zeroFtSensor was refused by the controller")

    def stop(self) -> None:
        """Stop any motion now (servoStop, then stopJ), best effort; safe at any time."""
        for name, args in (("servoStop", ()), ("stopJ", (2.0, False))):
            try:
                self._call(name, *args)
            except Exception as exc:
                LOG.error("UR5e %s failed: %s", name, exc)
