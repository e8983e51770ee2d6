"""UR5e adapter: every ur_rtde call it makes exists in the installed ur_rtde with a
compatible argument count; the RTDE receive side against a fake controller on loopback
that speaks the RTDE protocol (ur_rtde's own C++ client connects to it); torque maths.

The control side cannot be faked on the wire: RTDEControlInterface uploads a URScript
over the primary/secondary interface (port 30002/30003), checks the dashboard server
(29999) for remote-control mode and then talks RTDE input registers to that script, so
a fake would have to run URScript. It is checked by signature instead.
"""

from __future__ import annotations

import multiprocessing
import re
import socket
import struct
import time

import numpy as np
import pytest

from ka.cell import ConnectionLost, ProtectiveStop
from run.hw.ur5e import RECEIVE_VARIABLES, UR5e, torque_about_axis_nm, wrench_in_tool_frame

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")


# -- signatures of the installed ur_rtde ------------------------------------------------


def _split_params(text: str) -> list[str]:
    """Split a pybind11 parameter list at top-level commas."""
    params, depth, cur = [], 0, ""
    for ch in text:
        depth += ch in "[(<"
        depth -= ch in "])>"
        if ch == "," and depth == 0:
            params.append(cur.strip())
            cur = ""
        else:
            cur += ch
    if cur.strip():
        params.append(cur.strip())
    return params


def signatures(cls: type, name: str) -> list[tuple[int, int]]:
    """(required, total) positional argument counts (without self) of every overload of
    ``cls.name``, parsed from its pybind11 docstring."""
    doc = getattr(cls, name).__doc__ or ""
    out = []
    for m in re.finditer(rf"^(?:\d+\. )?{name}\((.*)\) ->", doc, flags=re.M):
        params = [p for p in _split_params(m.group(1)) if not p.startswith("self")]
        if params in (["*args", "**kwargs"],):
            continue
        out.append((sum("=" not in p for p in params), len(params)))
    return out


def test_the_signature_parser_reads_overloads_and_defaults():
    C = rtde_control.RTDEControlInterface
    assert signatures(C, "servoJ") == [(6, 6)]
    assert (1, 4) in signatures(C, "moveJ") and (1, 2) in signatures(C, "moveJ")
    assert signatures(C, "getInverseKinematics") == [(1, 4)]


class Recorder:
    """Stands in for a ur_rtde interface: records every call, returns plausible values."""

    RETURNS = {
        "initPeriod": "token",
        "getInverseKinematics": [0.1] * 6,
        "getTimestamp": 1.0,
        "getActualQ": [0.0] * 6,
        "getActualTCPPose": [0.0] * 6,
        "getActualTCPForce": [0.0] * 6,
        "getSafetyMode": 1,
        "isProtectiveStopped": False,
        "isEmergencyStopped": False,
        "isConnected": True,
    }

    def __init__(self, *args) -> None:
        self.calls: list[tuple[str, tuple]] = [("__init__", args)]

    def __getattr__(self, name: str):
        def call(*args):
            self.calls.append((name, args))
            return self.RETURNS.get(name, True)

        return call


def test_every_call_the_adapter_makes_matches_the_installed_ur_rtde():
    made: dict[str, Recorder] = {}

    def factory(kind):
        def build(*args):
            made[kind] = Recorder(*args)
            return made[kind]

        return build

    arm = UR5e(
        "10.0.0.1",
        tcp_offset_m_rad=(0, 0, 0.21, 0, 0, 0),
        payload_kg=1.4,
        payload_cog_m=(0, 0, 0.09),
        control_factory=factory("control"),
        receive_factory=factory("receive"),
    )
    with arm:
        token = arm.cycle_start()
        arm.state()
        arm.servo_j(np.zeros(6), 0.002)
        arm.cycle_end(token)
        arm.move_j(np.zeros(6))
        arm.inverse_kinematics(np.array([0.4, 0, 0.3, 3.14, 0, 0]), np.zeros(6))
        arm.zero_ft()
        arm.servo_stop()
        arm.stop()
    checked = set()
    for kind, cls in (("control", rtde_control.RTDEControlInterface), ("receive", rtde_receive.RTDEReceiveInterface)):
        for name, args in made[kind].calls:
            assert hasattr(cls, name), f"{cls.__name__} has no method {name}"
            sigs = signatures(cls, name)
            assert sigs, f"no signature parsed for {cls.__name__}.{name}"
            assert any(lo <= len(args) <= hi for lo, hi in sigs), (
                f"{cls.__name__}.{name} called with {len(args)} arguments; accepts {sigs}"
            )
            checked.add(f"{kind}.{name}")
    # The safety-relevant calls were all made (and so all checked).
    for name in (
        "control.setWatchdog",
        "control.kickWatchdog",
        "control.setTcp",
        "control.setPayload",
        "control.initPeriod",
        "control.waitPeriod",
        "control.servoJ",
        "control.servoStop",
        "control.stopScript",
        "control.disconnect",
        "control.getInverseKinematics",
        "control.zeroFtSensor",
        "receive.isProtectiveStopped",
        "receive.isEmergencyStopped",
        "receive.getSafetyMode",
        "receive.getActualTCPForce",
        "receive.getTimestamp",
        "receive.disconnect",
    ):
        assert name in checked, name
    assert made["control"].calls[-3:] == [("servoStop", ()), ("stopScript", ()), ("disconnect", ())]
    assert ("setTcp", ([0.0, 0.0, 0.21, 0.0, 0.0, 0.0],)) in made["control"].calls
    assert ("setPayload", (1.4, [0.0, 0.0, 0.09])) in made["control"].calls


def test_a_protective_stop_reported_by_the_controller_raises():
    class Stopped(Recorder):
        RETURNS = {**Recorder.RETURNS, "isProtectiveStopped": True}

    with UR5e("10.0.0.1", control_factory=Recorder, receive_factory=Stopped) as arm:
        with pytest.raises(ProtectiveStop, match="protective stop"):
            arm.state()


# -- the RTDE receive side on the wire ---------------------------------------------------

RTDE_PORT = 30004  # fixed in ur_rtde's RTDEReceiveInterface
TYPES = {
    "timestamp": "DOUBLE",
    "actual_q": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_force": "VECTOR6D",
    "safety_mode": "INT32",
    "robot_mode": "INT32",
    "safety_status_bits": "UINT32",
    "runtime_state": "UINT32",
}
PACK = {"DOUBLE": ">d", "VECTOR6D": ">6d", "INT32": ">i", "UINT32": ">I"}


INITIAL = {
    "timestamp": 100.0,
    "actual_q": [0.1, -1.2, 1.3, -1.6, -1.5, 0.2],
    "actual_TCP_pose": [0.45, 0.0, 0.2, 3.14, 0.0, 0.0],
    "actual_TCP_force": [0.5, -0.25, -13.0, 0.01, 0.02, -0.31],
    "safety_mode": 1,
    "robot_mode": 7,
    "safety_status_bits": 1,
    "runtime_state": 2,
}


def _send(conn, kind: str, payload: bytes) -> None:
    conn.sendall(struct.pack(">HB", 3 + len(payload), ord(kind)) + payload)


def serve_rtde(commands, reports, ready) -> None:
    """The RTDE server side, one connection after another: protocol version (V),
    controller version (v, 5.x = e-series), output setup (O), start (S), then data
    packages (U) at ~500 Hz. ``commands`` takes ("set", name, value) and ("freeze",);
    ``reports`` gets (requested names, frequency) per setup.

    It runs in its own process: ur_rtde's constructor blocks in C++ holding the GIL
    while it waits for the replies, so a server thread in the test's process would
    deadlock."""
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        server.bind(("127.0.0.1", RTDE_PORT))
    except OSError as exc:
        ready.put(str(exc))
        return
    server.listen(1)
    ready.put("ok")
    while True:
        conn, _ = server.accept()
        conn.settimeout(0.002)
        values, frozen, started, buf, requested = dict(INITIAL), False, False, b"", []
        while True:
            while not commands.empty():
                cmd = commands.get()
                if cmd[0] == "set":
                    values[cmd[1]] = cmd[2]
                elif cmd[0] == "freeze":
                    frozen = True
            try:
                chunk = conn.recv(4096)
                if not chunk:
                    break
                buf += chunk
            except TimeoutError:
                pass
            except OSError:
                break
            while len(buf) >= 3 and len(buf) >= struct.unpack(">H", buf[:2])[0]:
                size, kind = struct.unpack(">HB", buf[:3])
                body, buf = buf[3:size], buf[size:]
                kind = chr(kind)
                if kind == "V":
                    _send(conn, "V", b"\x01")
                elif kind == "v":
                    _send(conn, "v", struct.pack(">IIII", 5, 11, 0, 0))
                elif kind == "O":
                    requested = [n for n in body[8:].decode().split(",") if n]
                    reports.put((requested, struct.unpack(">d", body[:8])[0]))
                    _send(conn, "O", b"\x01" + ",".join(TYPES.get(n, "NOT_FOUND") for n in requested).encode())
                elif kind == "S":
                    _send(conn, "S", b"\x01")
                    started = True
            if started:
                if not frozen:
                    values["timestamp"] += 0.002
                payload = b"\x01" + b"".join(struct.pack(PACK[TYPES[n]], *np.atleast_1d(values[n])) for n in requested)
                try:
                    _send(conn, "U", payload)
                except OSError:
                    break
        conn.close()


class Controller:
    def __init__(self, commands, reports) -> None:
        self.commands, self.reports = commands, reports

    def set(self, name: str, value) -> None:
        self.commands.put(("set", name, value))

    def freeze(self) -> None:
        self.commands.put(("freeze",))


@pytest.fixture(scope="module")
def controller():
    ctx = multiprocessing.get_context("spawn")
    commands, reports, ready = ctx.Queue(), ctx.Queue(), ctx.Queue()
    proc = ctx.Process(target=serve_rtde, args=(commands, reports, ready), daemon=True)
    proc.start()
    status = ready.get(timeout=30)
    if status != "ok":
        proc.join()
        pytest.skip(f"RTDE port {RTDE_PORT} is busy on this machine ({status})")
    yield Controller(commands, reports)
    proc.terminate()
    proc.join()


def _arm_on_loopback() -> UR5e:
    return UR5e("127.0.0.1", frequency_hz=500.0, control_factory=Recorder)


def _poll(arm: UR5e, n: int = 10):
    for _ in range(n):
        st = arm.state()
        time.sleep(0.003)
    return st


def test_ur_rtde_receives_the_fake_controllers_data_through_the_adapter(controller):
    with _arm_on_loopback() as arm:
        time.sleep(0.05)
        st = _poll(arm)
        requested, frequency_hz = controller.reports.get(timeout=5)
        assert requested == list(RECEIVE_VARIABLES)
        assert frequency_hz == 500.0
        np.testing.assert_allclose(st.q_rad, INITIAL["actual_q"])
        np.testing.assert_allclose(st.tcp_wrench, INITIAL["actual_TCP_force"])
        np.testing.assert_allclose(st.tcp_pose, INITIAL["actual_TCP_pose"])
        assert st.safety_mode == 1
        t1 = arm.state().timestamp_s
        time.sleep(0.02)
        assert arm.state().timestamp_s > t1  # robot time advances


@pytest.mark.parametrize(
    "bits,mode,match", [(1 << 2, 3, "protective stop"), (1 << 7, 7, "emergency stop"), (1, 5, "safeguard stop")]
)
def test_safety_states_from_the_controller_raise_protective_stop(controller, bits, mode, match):
    with _arm_on_loopback() as arm:
        time.sleep(0.05)
        _poll(arm, 3)
        controller.set("safety_status_bits", bits)
        controller.set("safety_mode", mode)
        time.sleep(0.05)
        with pytest.raises(ProtectiveStop, match=match):
            _poll(arm, 5)


def test_rtde_data_that_stops_advancing_is_a_lost_connection(controller):
    with _arm_on_loopback() as arm:
        time.sleep(0.05)
        _poll(arm, 3)
        controller.freeze()
        time.sleep(0.02)
        with pytest.raises(ConnectionLost, match="no new RTDE data"):
            for _ in range(100):
                arm.state()


# -- torque maths -------------------------------------------------------------------------


def test_torque_about_an_axis_moves_the_moment_to_the_axis():
    # A pure 10 N force along y at a TCP 0.2 m out along x from a z axis: tau_z = 2 N·m.
    w = np.array([0.0, 10.0, 0.0, 0.0, 0.0, 0.0])
    tau = torque_about_axis_nm(w, np.array([0.2, 0.0, 0.5]), np.array([0.0, 0.0, 1.0]), np.zeros(3))
    assert tau == pytest.approx(2.0)
    # On the axis only the measured moment's axial part counts.
    w = np.array([3.0, 4.0, 5.0, 0.1, 0.2, -0.3])
    assert torque_about_axis_nm(w, np.zeros(3), np.array([0.0, 0.0, 1.0]), np.zeros(3)) == pytest.approx(-0.3)


def test_a_wrench_rotated_into_the_tool_frame():
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # tool x = base y
    w = wrench_in_tool_frame(np.array([0.0, 5.0, 0.0, 0.0, 0.0, 1.0]), R)
    np.testing.assert_allclose(w, [5.0, 0.0, 0.0, 0.0, 0.0, 1.0], atol=1e-12)
