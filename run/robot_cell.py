"""The real cell: ``ka.cell.Cell`` over the UR5e, WSG50 and F/T adapters (``run/hw/``),
so the collection and drawing procedures drive it exactly as they drive ``sim.cell.SimCell``.

Every motion runs in one fixed-period loop on the arm's clock (``cfg.robot.frequency_hz``,
500 Hz): ``initPeriod``, read the RTDE state (safety checked), command ``servoJ``, step
the gripper stream, record, ``waitPeriod``. Records carry robot timestamps. Any
exception inside a motion stops the arm and opens the fingers before it propagates.

Decisions (the real cell differs from the simulated one here):
- **Tare.** ``load_bottle`` homes, lets the arm settle, zeroes the F/T sensor with the
  fingers empty, then the operator inserts the bottle; readings afterwards include the
  bottle and liquid (the weighing and the exploration torque need them) but not the
  gripper's own weight and moment, which the simulated cell does include.
- **Weight.** ``weigh_bottle_g`` = mean wrist force along gravity over 0.5 s / g, from
  that tare. Gravity is -z of the base frame and the force is taken as the load the
  tool puts on the flange (``GRAVITY_FORCE_SIGN``): verify once with a known mass.
- **Scale.** The robot cannot weigh what lands on the plate: ``read_scale_g`` and the
  squeeze record's scale trace need a ``scale`` object (:class:`Scale`, non-blocking
  ``read_g``); without one ``read_scale_g`` raises :class:`MissingDevice` and squeeze
  records carry empty scale traces (drawing needs no scale; collection does).
- **Widths.** ``measure_widths_mm`` asks an operator (:class:`ConsoleOperator`) to
  type widths read at evenly spaced points of the stroke; no operator -> MissingDevice.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator
from typing import Protocol

import numpy as np

from ka.cell import CellFault, GripperFault, Motion, SensorFault, Weighing
from ka.cellconfig import CellConfig
from ka.config import ConfigError
from ka.dataset_records import Exploration, Squeeze
from run import kinematics as kin
from run.hw.nordbo import check_wrench
from run.hw.ur5e import Arm, ArmState, torque_about_axis_nm

LOG = logging.getLogger("ka.robot_cell")

G_M_S2 = 9.81
GRAVITY_FORCE_SIGN = -1.0  # force along gravity = -Fz (base z up): a hanging load reads Fz < 0
SETTLE_S = 0.5  # still time before a tare or a weighing
RECORD_AFTER_S = 2.0  # keep recording the drip after the squeeze (as sim/squeeze.py)
RELEASE_S = 0.3  # fingers open this fast after the fixed profile (as sim/squeeze.py)
SCALE_HZ = 5.0  # the reference protocol's scale rate
MAX_JOINT_STEP_RAD = 0.2  # between neighbouring path samples: more is an IK branch jump
TRAVEL_SPEED_FRACTION = 0.5  # travel moves at half the drawing speed limit
IK_SAMPLE_HZ = 50.0  # path samples the joint targets are solved at (then interpolated)
FK_CHECK_MM = 5.0  # configured TCP vs the robot's TCP pose at connect


class MissingDevice(CellFault):
    """The real cell lacks what this call needs (a scale under the plate, an operator)."""


class Gripper(Protocol):
    """What RobotCell needs from a gripper (:class:`run.hw.wsg50.WSG50`, or a fake)."""

    open_mm: float
    open_speed_mm_s: float

    def move(self, pos_mm: float, speed_mm_s: float, *, wait: bool = True) -> None: ...
    def start_profile(self, t_s: np.ndarray, gripper_mm: np.ndarray) -> None: ...
    def update(self, t_s: float) -> float: ...
    def position_mm(self) -> float: ...
    def open(self) -> None: ...


class WrenchSource(Protocol):
    """An external F/T sensor (:class:`run.hw.nordbo.NordboFT`): tared wrench in the
    sensor frame (= flange frame), measured at the flange."""

    def wrench(self) -> np.ndarray: ...
    def tare(self, duration_s: float = 0.2) -> np.ndarray: ...


class Scale(Protocol):
    """A scale under the dispensing spot; ``read_g`` must not block (the driver keeps the
    latest reading in its own thread)."""

    def read_g(self) -> float: ...
    def tare(self) -> None: ...


class Operator(Protocol):
    """A person at the cell."""

    def confirm(self, message: str) -> None: ...
    def ask_widths_mm(self, length_mm: float) -> np.ndarray: ...


class ConsoleOperator:
    """Operator prompts on the terminal."""

    def __init__(self, ask: Callable[[str], str] = input) -> None:
        self.ask = ask

    def confirm(self, message: str) -> None:
        self.ask(f"{message} — press Enter when done: ")

    def ask_widths_mm(self, length_mm: float) -> np.ndarray:
        """Widths (mm) read at evenly spaced points from the stroke's start to its end."""
        while True:
            text = self.ask(
                f"Stroke of {length_mm:.0f} mm: type the widths (mm) read at evenly spaced points "
                f"from start to end, comma-separated (at least 2): "
            )
            try:
                values = np.array([float(v) for v in text.split(",") if v.strip()])
            except ValueError:
                print("not a list of numbers; try again, e.g. 8.5, 9, 9.2")
                continue
            if values.size >= 2 and np.all(np.isfinite(values)) and np.all(values >= 0):
                return values
            print("need at least 2 non-negative widths; try again")


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 on [0, 1]
    (clipped): zero speed and acceleration at both ends; peak speed 1.875, peak
    acceleration 5.77 (in units of the move's length and duration)."""
    t = np.clip(tau, 0.0, 1.0)
    return t**3 * (10.0 - 15.0 * t + 6.0 * t**2)


def travel_duration_s(length_mm: float, speed_mm_s: float, accel_mm_s2: float) -> float:
    """Shortest minimum-jerk move of ``length_mm`` within both limits, s."""
    if length_mm <= 0:
        return 0.0
    return max(1.875 * length_mm / speed_mm_s, np.sqrt(5.7735 * length_mm / accel_mm_s2))


class RobotCell:
    """The real cell behind the ``ka.cell.Cell`` protocol.

    Args:
      cfg: the cell config (plate pose, TCP, payload, home, exploration, gripper, limits).
      arm: the arm adapter (connected).
      gripper: the gripper adapter (connected).
      ft: an external F/T sensor, or None for the UR's built-in one.
      scale: the scale under the dispensing spot, or None.
      operator: who loads bottles, clears the plate and reads widths (None: those raise).
    """

    def __init__(
        self,
        cfg: CellConfig,
        arm: Arm,
        gripper: Gripper,
        ft: WrenchSource | None = None,
        *,
        scale: Scale | None = None,
        operator: Operator | None = None,
    ) -> None:
        self.cfg = cfg
        self.arm = arm
        self.gripper = gripper
        self.ft = ft
        self.scale = scale
        self.operator = operator
        self.bottle = cfg.bottle
        self.squeeze_profile = cfg.squeeze_profile
        self.dt_s = 1.0 / cfg.robot.frequency_hz
        self._tcp_offset = np.asarray(cfg.robot.tcp_offset_m_rad, dtype=float)
        self._loaded: tuple[str, float] | None = None
        self.log: list[dict] = []  # one entry per motion: name and sample count, for the run record

    # -- measurements ----------------------------------------------------------------------
    def _wrench_base(self, st: ArmState) -> tuple[np.ndarray, np.ndarray]:
        """(wrench [6] in the base frame, the point it is measured at [3], m)."""
        if self.ft is None:
            w = st.tcp_wrench
            point = st.tcp_pose[:3]
        else:
            flange = kin.forward_kinematics(st.q_rad)
            w_tool = np.asarray(self.ft.wrench(), dtype=float)
            R = flange[:3, :3]
            w = np.concatenate([R @ w_tool[:3], R @ w_tool[3:]])
            point = flange[:3, 3]
        check_wrench(w, self.cfg.ft.saturation_nm, "wrist F/T")
        return w, point

    def axis_torque_nm(self, st: ArmState) -> float:
        """Torque about the exploration joint's axis now, N·m."""
        w, point = self._wrench_base(st)
        axis, on_axis = kin.joint_axis_base(st.q_rad, self.cfg.robot.explore_joint)
        return float(torque_about_axis_nm(w, point, axis, on_axis))

    def gravity_force_n(self, st: ArmState) -> float:
        """Wrist force along gravity now, N."""
        w, _ = self._wrench_base(st)
        return float(GRAVITY_FORCE_SIGN * w[2])

    def _hold(self, duration_s: float) -> list[ArmState]:
        """Stand still for ``duration_s`` in the fixed-period loop; the states seen."""
        states = []
        for _ in range(max(1, int(round(duration_s / self.dt_s)))):
            token = self.arm.cycle_start()
            states.append(self.arm.state())
            self.arm.cycle_end(token)
        return states

    def _tare(self) -> None:
        if self.ft is None:
            self.arm.zero_ft()
        else:
            self.ft.tare()

    # -- the motion loop ---------------------------------------------------------------------
    @contextlib.contextmanager
    def _motion(self, name: str) -> Iterator[None]:
        """Stop the arm and open the fingers if a motion fails; servoStop after it."""
        try:
            yield
        except BaseException:
            LOG.error("%s aborted: stopping the arm and opening the fingers", name)
            self.stop()
            raise
        self.arm.servo_stop()

    def _joint_path(
        self, t_s: np.ndarray, x_mm: np.ndarray, y_mm: np.ndarray, z_mm: np.ndarray, q_near: np.ndarray
    ) -> np.ndarray:
        """Joint targets at times ``t_s`` for nozzle points (plate frame, mm), from the
        arm's own IK chained sample to sample (qnear = the previous solution); a jump over
        ``MAX_JOINT_STEP_RAD`` is refused before anything moves. Shape [P, 6]."""
        poses = kin.nozzle_poses(x_mm, y_mm, z_mm, self.cfg)
        q = np.empty((len(poses), 6))
        near = np.asarray(q_near, dtype=float)
        for i, pose in enumerate(poses):
            try:
                q[i] = self.arm.inverse_kinematics(pose, near)
            except ValueError as exc:
                raise CellFault(
                    f"path point {i} at ({x_mm[i]:.1f}, {y_mm[i]:.1f}, {z_mm[i]:.1f}) mm is not reachable ({exc})"
                ) from None
            if i and np.max(np.abs(q[i] - q[i - 1])) > MAX_JOINT_STEP_RAD:
                raise CellFault(
                    f"path point {i} at ({x_mm[i]:.1f}, {y_mm[i]:.1f}) mm needs a joint jump of "
                    f"{np.max(np.abs(q[i] - q[i - 1])):.2f} rad (an IK branch switch); "
                    f"the plan passes a singularity or the reach limit"
                )
            near = q[i]
        return q

    def _samples(self, t_end_s: float) -> np.ndarray:
        return np.arange(0.0, t_end_s + self.dt_s / 2, self.dt_s)

    def _resample_path(
        self, motion_t: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, ticks: np.ndarray, q_start: np.ndarray
    ) -> np.ndarray:
        """Joint targets at every loop tick [N, 6]: IK at ``IK_SAMPLE_HZ`` (and at every
        knot of a coarser motion), linear in joint space between."""
        t_ik = np.union1d(np.arange(0.0, motion_t[-1], 1.0 / IK_SAMPLE_HZ), motion_t)
        q_ik = self._joint_path(
            t_ik, np.interp(t_ik, motion_t, x), np.interp(t_ik, motion_t, y), np.interp(t_ik, motion_t, z), q_start
        )
        return np.stack([np.interp(ticks, t_ik, q_ik[:, j]) for j in range(6)], -1)

    def _go_to(self, q: np.ndarray) -> None:
        if np.max(np.abs(self.arm.state().q_rad - q)) > 1e-3:
            self.arm.move_j(q)

    # -- Cell protocol -----------------------------------------------------------------------
    def load_bottle(self, liquid: str, fill_ml: float | None) -> None:
        """The operator puts a bottle of ``liquid`` with ``fill_ml`` ml in the holder, or with
        ``fill_ml=None`` puts back the bottle of ``liquid`` used before (a multi-sauce drawing
        or a resumed run); the F/T is tared with the fingers empty first."""
        if fill_ml is not None and not 0.0 < fill_ml < self.bottle.capacity_ml:
            raise ValueError(f"fill {fill_ml} ml is outside 0..{self.bottle.capacity_ml} ml of the bottle")
        operator = self._need_operator("loading a bottle")
        self.home()
        self._hold(SETTLE_S)
        self._tare()
        operator.confirm(
            f"Put back the bottle of {liquid} used before in the holder"
            if fill_ml is None
            else f"Put the bottle of {liquid} filled with {fill_ml:.0f} ml in the holder"
        )
        profile = self.squeeze_profile
        self.gripper.move(profile.gripper_mm[0], self.gripper.open_speed_mm_s, wait=True)
        self._loaded = (liquid, float("nan") if fill_ml is None else float(fill_ml))

    def weigh_bottle_g(self) -> float:
        if self._loaded is None:
            raise RuntimeError("no bottle loaded: call load_bottle(liquid, fill_ml) first")
        states = self._hold(SETTLE_S)
        force = float(np.mean([self.gravity_force_n(st) for st in states]))
        mass_g = force / G_M_S2 * 1000.0
        lo, hi = 0.5 * self.bottle.mass_empty_g, self.bottle.mass_empty_g + 1.5 * self.bottle.capacity_ml
        if not lo <= mass_g <= hi:
            raise SensorFault(
                f"weighing: {mass_g:.0f} g is outside the plausible {lo:.0f}..{hi:.0f} g for this "
                f"bottle; check the F/T tare (fingers empty at load) and GRAVITY_FORCE_SIGN"
            )
        return float(np.round(mass_g, 1))

    def weigh_at_rest(self, hold_s: float = 1.0) -> Weighing:
        """The bottle weighed at rest between squeeze cycles (issue 15 §2): still for
        ``SETTLE_S``, then ``hold_s`` of force readings averaged. A reading that is not finite
        gives a NaN mass (the runner then keeps its estimate); the standard error is the
        readings' spread over the root of their number (the sensor's drift is not known
        here: untested on hardware, docs/hardware.md)."""
        if self._loaded is None:
            raise RuntimeError("no bottle loaded: call load_bottle(liquid, fill_ml) first")
        self._hold(SETTLE_S)
        grams = np.array([self.gravity_force_n(st) for st in self._hold(hold_s)]) / G_M_S2 * 1000.0
        if grams.size == 0 or not np.all(np.isfinite(grams)):
            return Weighing(float("nan"), float("nan"), int(grams.size))
        return Weighing(float(np.mean(grams)), float(np.std(grams) / np.sqrt(grams.size)), int(grams.size))

    def explore(self) -> Exploration:
        """Rotate the exploration joint by ``explore_angle_deg`` in ``explore_rotation_s``
        (minimum jerk, servoJ on the planned joint profile), hold ``explore_pause_s``,
        recording the joint angle and the torque about its axis each cycle with robot
        timestamps; then return to where it started."""
        r = self.cfg.robot
        j = r.explore_joint
        q0 = self.arm.state().q_rad.copy()
        ticks = self._samples(r.explore_rotation_s + r.explore_pause_s)
        angle_cmd = np.deg2rad(r.explore_angle_deg) * min_jerk(ticks / r.explore_rotation_s)
        ts, angle, torque = [], [], []
        with self._motion("exploration"):
            for k in range(ticks.size):
                token = self.arm.cycle_start()
                st = self.arm.state()
                q_cmd = q0.copy()
                q_cmd[j] += angle_cmd[k]
                self.arm.servo_j(q_cmd, self.dt_s)
                ts.append(st.timestamp_s)
                angle.append(st.q_rad[j] - q0[j])
                torque.append(self.axis_torque_nm(st))
                self.arm.cycle_end(token)
        self.arm.move_j(q0)
        t, keep = _strictly_increasing(np.asarray(ts))
        self.log.append({"motion": "explore", "samples": int(keep.sum())})
        return Exploration(t_s=t, angle_rad=np.asarray(angle)[keep], torque_nm=np.asarray(torque)[keep])

    def _grip_command(self, motion: Motion, dispense: bool) -> tuple[np.ndarray, np.ndarray]:
        if motion.gripper_mm is not None:
            t, d = np.asarray(motion.t_s, float), np.asarray(motion.gripper_mm, float)
        else:
            p = self.squeeze_profile
            t = np.append(p.t_s, p.duration_s + RELEASE_S)
            d = np.append(p.gripper_mm, self.gripper.open_mm)
        if not dispense:
            d = np.full_like(d, d[0])
        return t, d

    def squeeze(self, motion: Motion, *, dispense: bool = True) -> Squeeze:
        grip_t, grip_mm = self._grip_command(motion, dispense)
        ticks = self._samples(max(float(motion.t_s[-1]), float(grip_t[-1])) + RECORD_AFTER_S)
        x, y, z = (np.asarray(a, float) for a in (motion.x_mm, motion.y_mm, motion.z_mm))
        q_cmd = self._resample_path(np.asarray(motion.t_s, float), x, y, z, ticks, self.arm.state().q_rad)
        self._go_to(q_cmd[0])
        self.gripper.move(float(grip_mm[0]), self.gripper.open_speed_mm_s, wait=True)
        self.gripper.start_profile(grip_t, grip_mm)
        scale_every = max(1, int(round(1.0 / (SCALE_HZ * self.dt_s))))
        ts, fingers, force, scale_t, scale_g = [], [], [], [], []
        with self._motion("squeeze"):
            for k in range(ticks.size):
                token = self.arm.cycle_start()
                st = self.arm.state()
                self.arm.servo_j(q_cmd[k], self.dt_s)
                fingers.append(self.gripper.update(float(ticks[k])))
                ts.append(st.timestamp_s)
                force.append(self.gravity_force_n(st))
                if self.scale is not None and k % scale_every == 0:
                    scale_t.append(st.timestamp_s)
                    scale_g.append(float(self.scale.read_g()))
                self.arm.cycle_end(token)
        t, keep = _strictly_increasing(np.asarray(ts))
        finger = _fill_missing(np.asarray(fingers)[keep])
        t0 = float(np.asarray(ts)[0])
        self.log.append({"motion": "squeeze", "samples": int(keep.sum()), "dispense": dispense})
        return Squeeze(
            t_s=t,
            gripper_mm=finger,
            wrist_force_n=np.asarray(force)[keep],
            scale_t_s=np.asarray(scale_t) - t0,
            scale_mass_g=np.asarray(scale_g),
        )

    def travel(self, x_mm: np.ndarray, y_mm: np.ndarray, z_mm: np.ndarray) -> None:
        """Fingers released, the nozzle through the points on one minimum-jerk move along
        the polyline at half the speed limit (and within the acceleration limit)."""
        x, y, z = (np.atleast_1d(np.asarray(a, float)) for a in (x_mm, y_mm, z_mm))
        self.gripper.move(self.gripper.open_mm, self.gripper.open_speed_mm_s, wait=True)
        s = np.concatenate([[0.0], np.cumsum(np.sqrt(np.diff(x) ** 2 + np.diff(y) ** 2 + np.diff(z) ** 2))])
        lim = self.cfg.limits
        duration = travel_duration_s(float(s[-1]), TRAVEL_SPEED_FRACTION * lim.speed_mm_s, lim.accel_mm_s2)
        q_now = self.arm.state().q_rad
        if duration <= 0.0:
            self._go_to(self._joint_path(np.zeros(1), x[:1], y[:1], z[:1], q_now)[0])
            return
        ticks = self._samples(duration)
        path_t = np.append(np.arange(0.0, duration, 1.0 / IK_SAMPLE_HZ), duration)
        s_t = float(s[-1]) * min_jerk(path_t / duration)
        xs, ys, zs = np.interp(s_t, s, x), np.interp(s_t, s, y), np.interp(s_t, s, z)
        q_cmd = self._resample_path(path_t, xs, ys, zs, ticks, q_now)
        self._go_to(q_cmd[0])
        with self._motion("travel"):
            for k in range(ticks.size):
                token = self.arm.cycle_start()
                self.arm.state()
                self.arm.servo_j(q_cmd[k], self.dt_s)
                self.arm.cycle_end(token)
        self.log.append({"motion": "travel", "samples": int(ticks.size)})

    def read_scale_g(self) -> float:
        if self.scale is None:
            raise MissingDevice(
                "the real cell has no scale under the plate: pass a scale to RobotCell / "
                "connect_robot_cell, or use a procedure that needs none (drawing)"
            )
        return float(self.scale.read_g())

    def read_gripper_mm(self) -> float:
        return float(self.gripper.position_mm())

    def measure_widths_mm(self, motion: Motion) -> np.ndarray:
        """The operator's width readings along the stroke, interpolated to one value per mm
        of path (as the simulated cell returns)."""
        operator = self._need_operator("measuring stroke widths")
        length = float(np.sum(np.hypot(np.diff(motion.x_mm), np.diff(motion.y_mm))))
        readings = np.asarray(operator.ask_widths_mm(length), dtype=float)
        if readings.ndim != 1 or readings.size < 2:
            raise ValueError("measure_widths_mm: the operator must give at least 2 widths")
        s_read = np.linspace(0.0, length, readings.size)
        return np.interp(np.arange(0.0, np.floor(length) + 1.0), s_read, readings)

    def clear_plate(self) -> None:
        self._need_operator("clearing the plate").confirm("Put a clean plate in place")
        if self.scale is not None:
            self.scale.tare()

    def home(self) -> None:
        """Fingers open; if the nozzle is below the travel height over the plate, rise
        straight up first; then moveJ to the home joints."""
        self.gripper.move(self.gripper.open_mm, self.gripper.open_speed_mm_s, wait=True)
        q = self.arm.state().q_rad
        tcp = kin.forward_kinematics(q, self._tcp_offset)[:3, 3]
        x, y, z = kin.base_to_plate_mm(tcp, self.cfg.plate)
        if z < self.cfg.travel_height_mm and bool(self.cfg.limits.inside(x, y, z)):
            self.travel(np.array([x, x]), np.array([y, y]), np.array([z, self.cfg.travel_height_mm]))
        self.arm.move_j(np.asarray(self.cfg.robot.home_joints_rad, dtype=float))

    def stop(self) -> None:
        """Stop the arm, then open the fingers; each best effort, never raises."""
        try:
            self.arm.stop()
        except Exception as exc:
            LOG.error("stopping the arm failed: %s", exc)
        try:
            self.gripper.open()
        except Exception as exc:
            LOG.error("opening the fingers failed: %s", exc)

    def _need_operator(self, what: str) -> Operator:
        if self.operator is None:
            raise MissingDevice(
                f"{what} on the real cell needs an operator (or a camera); pass operator=ConsoleOperator()"
            )
        return self.operator

    def check_tcp(self) -> float:
        """Compare the configured TCP (our FK at the actual joints) with the robot's TCP
        pose; raise CellFault above ``FK_CHECK_MM``. Returns the difference, mm."""
        st = self.arm.state()
        ours = kin.forward_kinematics(st.q_rad, self._tcp_offset)[:3, 3]
        diff_mm = float(np.linalg.norm(ours - st.tcp_pose[:3]) * 1000.0)
        if diff_mm > FK_CHECK_MM:
            raise CellFault(
                f"arm: the robot's TCP differs from the configured one by {diff_mm:.1f} mm; check "
                f"[robot] tcp_offset_m_rad and the robot's base frame"
            )
        return diff_mm


def _strictly_increasing(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times from the first sample, keeping samples whose robot timestamp advanced (a loop
    cycle can see the same RTDE sample twice). (t_s [n], keep mask [N])."""
    keep = np.ones(t.size, dtype=bool)
    last = -np.inf
    for i, v in enumerate(t):
        keep[i] = v > last
        last = max(last, v)
    return t[keep] - t[0], keep


def _fill_missing(values: np.ndarray) -> np.ndarray:
    """Finger positions with the samples before the first reply filled by it."""
    ok = np.isfinite(values)
    if not ok.any():
        raise GripperFault("gripper: no finger position was received during the squeeze")
    return np.interp(np.arange(values.size), np.flatnonzero(ok), values[ok])


@contextlib.contextmanager
def connect_robot_cell(
    cfg: CellConfig,
    *,
    operator: Operator | None = None,
    scale: Scale | None = None,
    arm_factory: Callable[[CellConfig], contextlib.AbstractContextManager[Arm]] | None = None,
    gripper_factory: Callable[[CellConfig], contextlib.AbstractContextManager[Gripper]] | None = None,
    ft_factory: Callable[[CellConfig], contextlib.AbstractContextManager[WrenchSource]] | None = None,
) -> Iterator[RobotCell]:
    """Open the arm, the gripper and (for ``ft.source = "nordbo"``) the F/T sensor, check
    the TCP, and yield a :class:`RobotCell`; whatever happens, the arm is stopped and the
    fingers opened, then every device closed (gripper: fingers open + BYE; arm:
    servoStop, stopScript, disconnect). Each factory returns a context manager that
    connects its device (``with`` yields it) and closes it; they default to the real adapters."""
    from run.hw.nordbo import NordboFT
    from run.hw.ur5e import UR5e
    from run.hw.wsg50 import WSG50

    if not cfg.robot.host or not cfg.gripper.host or (cfg.ft.source == "nordbo" and not cfg.ft.host):
        raise ConfigError(
            f"cell config '{cfg.name}': the real cell needs [robot] host, [gripper] host"
            f"{' and [ft] host' if cfg.ft.source == 'nordbo' else ''}; set them in the TOML file"
        )
    r, g = cfg.robot, cfg.gripper
    arm_factory = arm_factory or (
        lambda c: UR5e(
            r.host,
            frequency_hz=r.frequency_hz,
            tcp_offset_m_rad=r.tcp_offset_m_rad,
            payload_kg=r.payload_kg,
            payload_cog_m=r.payload_cog_m,
        )
    )
    gripper_factory = gripper_factory or (
        lambda c: WSG50(
            g.host,
            g.port,
            force_limit_n=c.limits.gripper_force_n,
            open_mm=g.open_mm,
            open_speed_mm_s=g.speed_mm_s,
            min_speed_mm_s=g.min_speed_mm_s,
        )
    )
    ft_factory = ft_factory or (lambda c: NordboFT(c.ft.host, c.ft.port, saturation_nm=c.ft.saturation_nm))
    with contextlib.ExitStack() as stack:
        arm = stack.enter_context(arm_factory(cfg))
        gripper = stack.enter_context(gripper_factory(cfg))
        ft = stack.enter_context(ft_factory(cfg)) if cfg.ft.source == "nordbo" else None
        cell = RobotCell(cfg, arm, gripper, ft, scale=scale, operator=operator)
        try:
            cell.check_tcp()
            yield cell
        finally:
            cell.stop()
