"""WSG50 GCL client against a fake gripper on loopback that speaks GCL."""

from __future__ import annotations

import re
import socket
import threading
import time

import numpy as np
import pytest

from ka.cell import ConnectionLost, GripperFault
from run.hw import wsg50
from run.hw.wsg50 import WSG50, profile_commands

MIN_SPEED = 5.0


class FakeWSG:
    """A GCL server: fingers move toward the last MOVE target at its speed; replies ACK/FIN,
    POS=, FORCELIMIT=, ERR for targets outside 0..110 mm; ``silent`` stops all replies,
    ``drop`` closes the connection."""

    def __init__(self, start_mm: float = 68.0) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.received: list[str] = []
        self.pos_mm = start_mm
        self.target_mm, self.speed, self.moved_at = start_mm, 0.0, time.monotonic()
        self.silent = False
        self.drop = threading.Event()
        self.move_done_sent = True
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def position(self) -> float:
        now = time.monotonic()
        step = self.speed * (now - self.moved_at)
        self.pos_mm += np.clip(self.target_mm - self.pos_mm, -step, step)
        self.moved_at = now
        return self.pos_mm

    def _serve(self) -> None:
        conn, _ = self.server.accept()
        conn.settimeout(0.005)
        buf = b""
        while not self.drop.is_set():
            if not self.move_done_sent and abs(self.position() - self.target_mm) < 1e-9 and not self.silent:
                conn.sendall(b"FIN MOVE\n")
                self.move_done_sent = True
            try:
                chunk = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                break
            if not chunk:
                break
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                self._handle(conn, line.decode().strip())
        conn.close()
        self.server.close()

    def _handle(self, conn: socket.socket, line: str) -> None:
        self.received.append(line)
        if self.silent:
            return
        reply = []
        if line == "FSACK()":
            reply = ["ACK FSACK"]
        elif line.startswith("FORCELIMIT="):
            reply = [f"FORCELIMIT={float(line.split('=')[1]):.1f}"]
        elif line == "POS?":
            reply = [f"POS={self.position():.3f}"]
        elif line == "HOME()":
            reply = ["ACK HOME", "FIN HOME"]
        elif m := re.fullmatch(r"MOVE\(([-\d.]+), ([-\d.]+)\)", line):
            target, speed = float(m.group(1)), float(m.group(2))
            if not 0.0 <= target <= 110.0:
                reply = ["ERR MOVE E_RANGE_ERROR"]
            else:
                self.position()
                self.target_mm, self.speed = target, speed
                self.move_done_sent = False
                reply = ["ACK MOVE"]
        elif line == "BYE()":
            reply = ["ACK BYE"]
        for r in reply:
            conn.sendall((r + "\n").encode())


@pytest.fixture
def fake():
    f = FakeWSG()
    yield f
    f.drop.set()


def _client(fake: FakeWSG, **kw) -> WSG50:
    return WSG50(
        "127.0.0.1", fake.port, force_limit_n=60.0, open_mm=68.0, open_speed_mm_s=200.0, min_speed_mm_s=MIN_SPEED, **kw
    )


def _follow(commands, t_end_s, dt_s=1e-3, start_mm=64.0):
    """Finger position of an ideal WSG (constant-speed moves toward the last target)."""
    t = np.arange(0.0, t_end_s, dt_s)
    pos, target, speed, i = start_mm, start_mm, 0.0, 0
    out = np.empty(t.size)
    for k, tk in enumerate(t):
        while i < len(commands) and commands[i].t_s <= tk:
            target, speed = commands[i].target_mm, commands[i].speed_mm_s
            i += 1
        pos += np.clip(target - pos, -speed * dt_s, speed * dt_s)
        out[k] = pos
    return t, out


def test_the_fixed_profile_becomes_min_speed_steps_in_the_gradual_phase():
    t_s, mm = [0.0, 2.0, 17.0], [64.0, 51.0, 48.0]
    commands = profile_commands(t_s, mm, MIN_SPEED)
    gradual = [c for c in commands if 2.0 <= c.t_s < 16.95]
    # 0.2 mm/s is below the 5 mm/s minimum: every step runs at the minimum speed ...
    assert all(c.speed_mm_s == MIN_SPEED for c in gradual)
    # ... and is 0.2 mm/s x 0.1 s = 0.02 mm long, at 10 Hz.
    steps = np.diff([c.target_mm for c in gradual])
    np.testing.assert_allclose(steps, -0.02, atol=1e-3)
    np.testing.assert_allclose(np.diff([c.t_s for c in gradual]), 1.0 / wsg50.COMMAND_RATE_HZ, atol=1e-9)
    assert commands[-1].target_mm == 48.0
    # The rapid phase (6.5 mm/s) runs at the needed speed with the margin.
    assert commands[0].speed_mm_s == pytest.approx(6.5 * wsg50.SPEED_MARGIN)


def test_an_ideal_gripper_following_the_commands_tracks_the_profile():
    t_s, mm = np.array([0.0, 2.0, 17.0, 17.3]), np.array([64.0, 51.0, 48.0, 68.0])
    commands = profile_commands(t_s, mm, MIN_SPEED)
    t, pos = _follow(commands, 17.3)
    err = np.abs(pos - np.interp(t, t_s, mm))
    # Each command targets the profile one tick (0.1 s) ahead, so the fingers lead it by at
    # most one tick's travel: 0.65 mm in the rapid phase, 0.02 mm in the gradual one.
    rapid, gradual = t < 2.0, (t > 2.1) & (t < 16.9)
    assert err[rapid].max() <= 6.5 * 0.1 + 1e-6
    assert err[gradual].max() <= 0.2 * 0.1 + 1e-6
    # The release (66.7 mm/s) needs the fast steps: at 17.3 s the fingers are open.
    _, end = _follow(commands, 17.35)
    assert end[-1] == pytest.approx(68.0, abs=1e-6)


def test_holds_send_nothing_and_bad_profiles_are_refused():
    commands = profile_commands([0.0, 1.0, 3.0], [60.0, 60.0, 58.0], MIN_SPEED)
    # One command at t = 0 (to the hold's value), then nothing until the ramp starts.
    assert [(c.t_s, c.target_mm) for c in commands if c.t_s < 0.9] == [(0.0, 60.0)]
    with pytest.raises(ValueError, match="increasing"):
        profile_commands([0.0, 0.0], [60.0, 58.0], MIN_SPEED)


def test_connect_acknowledges_fast_stop_sets_the_force_limit_and_closes_safely(fake):
    with _client(fake) as g:
        g.move(50.0, 100.0)
        assert g.position_mm() == pytest.approx(50.0, abs=0.01)
    fake.thread.join(timeout=2.0)  # the fake has read everything once the socket closed
    assert fake.received[:2] == ["FSACK()", "FORCELIMIT=60.0"]
    # finally: the fingers open, then BYE.
    assert fake.received[-2:] == ["MOVE(68.000, 200.000)", "BYE()"]


def test_an_error_reply_raises_gripper_fault_with_the_code(fake):
    with _client(fake) as g:
        with pytest.raises(GripperFault, match="E_RANGE_ERROR"):
            g.move(150.0, 50.0)
        g.move(60.0, 100.0)  # still usable afterwards


def test_a_silent_gripper_is_a_lost_connection(fake):
    with _client(fake, timeout_s=0.2) as g:
        fake.silent = True
        start = time.monotonic()
        with pytest.raises(ConnectionLost, match="no reply to POS"):
            g.position_mm()
        assert time.monotonic() - start < 1.0


def test_streaming_a_profile_sends_the_planned_commands_and_logs_the_fingers(fake):
    t_s, mm = np.array([0.0, 0.3, 0.8]), np.array([64.0, 60.0, 59.0])
    with _client(fake) as g:
        g.move(64.0, 200.0)
        g.start_profile(t_s, mm)
        start, log = time.monotonic(), []
        while (t := time.monotonic() - start) < 1.0:
            log.append((t, g.update(t)))
            time.sleep(0.002)
        streamed = [ln for ln in fake.received if ln.startswith("MOVE")][1:]  # without the pre-position
        final_mm = g.position_mm()
    expected = [f"MOVE({c.target_mm:.3f}, {c.speed_mm_s:.3f})" for c in profile_commands(t_s, mm, MIN_SPEED)]
    assert streamed == expected
    t_log, pos_log = np.array(log).T
    assert np.isfinite(pos_log[t_log > 0.5]).all()
    assert final_mm == pytest.approx(59.0, abs=0.05)
    # Positions arrived at ~POSITION_POLL_HZ: many distinct readings along the way.
    assert len(np.unique(pos_log[np.isfinite(pos_log)])) >= 10


def test_a_dropped_connection_during_streaming_raises_connection_lost(fake):
    g = _client(fake)
    g.connect()
    g.start_profile(np.array([0.0, 1.0]), np.array([64.0, 60.0]))
    g.update(0.0)
    fake.drop.set()
    with pytest.raises(ConnectionLost):
        for k in range(500):
            g.update(0.01 * k)
            time.sleep(0.002)
    g.close()  # best effort, must not raise


def test_a_gripper_that_is_not_there_is_a_lost_connection():
    free = socket.create_server(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()
    with pytest.raises(ConnectionLost, match="cannot connect"):
        WSG50("127.0.0.1", port, force_limit_n=60.0, open_mm=68.0).connect()
