"""Weiss WSG50 gripper over its GCL text interface (TCP port 1000), written on ``socket``:
no maintained Python client for the WSG exists (the vendor ships none; the community
ROS drivers are unmaintained and tied to ROS 1), so this is our own.

Protocol (Weiss GCL, "WSG Command Interface (GCL)" manual; the same commands and
replies are used by the drag&bot and community WSG GCL drivers we checked): one ASCII
command per line, ``\\n``-terminated; replies are lines too.
- ``FSACK()`` acknowledges a fast stop -> ``ACK FSACK``.
- ``HOME()`` references the fingers -> ``ACK HOME`` then ``FIN HOME``.
- ``MOVE(<pos_mm>, <speed_mm_s>)`` positions the fingers -> ``ACK MOVE`` then ``FIN MOVE``.
- ``POS?`` -> ``POS=<mm>``; ``GRIPSTATE?`` -> ``GRIPSTATE=<int>`` (7 = error).
- ``BYE()`` announces the disconnect (without it the WSG raises a fast stop).
- A failed command answers ``ERR <command> <error code>`` (e.g. ``ERR MOVE E_RANGE_ERROR``).
ASSUMED, not confirmed in the sources available here: the grip force limit command is
``FORCELIMIT=<N>`` answered by an echo ``FORCELIMIT=<N>`` (key=value setters, like
``PWT=``, echo their value); check it against your firmware's GCL manual (the binary
protocol's equivalent is command 0x32, "set grasping force limit"). Also assumed: a new
``MOVE`` sent while one runs replaces it (the streaming drivers rely on this); the
profile streaming below keeps each step short enough to finish before the next.

Errors: a reply that does not come within the timeout, or a closed socket, raises
:class:`ka.cell.ConnectionLost`; an ``ERR`` reply raises :class:`ka.cell.GripperFault`
with the gripper's error code.

The squeeze is a position profile: :func:`profile_commands` turns a piecewise-linear
finger profile into ``MOVE`` commands at a fixed rate; where the profile is slower than
the gripper's minimum finger speed (the 15 s gradual phase: 51 -> 48 mm is 0.2 mm/s,
below a WSG50's few mm/s), each command is a small step of the target at the minimum
speed, so the fingers follow the profile as a fine staircase.
"""

from __future__ import annotations

import dataclasses
import logging
import socket
import threading
import time

import numpy as np

from ka.cell import ConnectionLost, GripperFault
from run.hw.tcp import Connection, close_tcp, connect_tcp, start_reader

LOG = logging.getLogger("ka.hw.wsg50")

GCL_PORT = 1000
REPLY_TIMEOUT_S = 2.0  # an ACK or a query reply takes a few ms on the LAN
MOTION_TIMEOUT_S = 10.0  # HOME and full-stroke moves take ~1-2 s at 100 mm/s
MAX_SPEED_MM_S = 420.0  # WSG50 maximum finger speed (datasheet)
COMMAND_RATE_HZ = 10.0  # MOVE commands while streaming a profile
POSITION_POLL_HZ = 50.0  # POS? queries while streaming (the finger log's rate)
SPEED_MARGIN = 1.25  # each step runs this much faster than needed, so it ends before the next


@dataclasses.dataclass(frozen=True)
class MoveCommand:
    """One streamed command: at ``t_s`` send ``MOVE(target_mm, speed_mm_s)``."""

    t_s: float
    target_mm: float
    speed_mm_s: float


def profile_commands(
    t_s: np.ndarray,
    gripper_mm: np.ndarray,
    min_speed_mm_s: float,
    rate_hz: float = COMMAND_RATE_HZ,
    max_speed_mm_s: float = MAX_SPEED_MM_S,
) -> list[MoveCommand]:
    """``MOVE`` commands that make the fingers follow a piecewise-linear profile.

    At every tick ``t_k = k / rate_hz`` the target is the profile one tick ahead,
    ``d(t_k + dt)``, at the speed that gets there within the tick (with
    ``SPEED_MARGIN``); below ``min_speed_mm_s`` the step runs at the minimum speed and
    the fingers wait for the next tick: a staircase whose steps are ``|d'| dt`` long
    (0.02 mm at 0.2 mm/s and 10 Hz). Ticks whose target equals the last one sent are
    skipped, so a hold sends nothing.

    Args:
      t_s: profile knot times, s, increasing from 0. Shape [K].
      gripper_mm: finger separation at each knot, mm. Shape [K].
      min_speed_mm_s, max_speed_mm_s: the gripper's finger speed range, mm/s.
      rate_hz: command rate, Hz.
    Returns:
      the commands in time order; the first one is at t = 0.
    """
    t = np.asarray(t_s, dtype=float)
    d = np.asarray(gripper_mm, dtype=float)
    if t.ndim != 1 or t.shape != d.shape or t.size < 1 or np.any(np.diff(t) <= 0):
        raise ValueError("profile_commands: t_s and gripper_mm must be 1-D, of one length, t_s increasing")
    if not 0 < min_speed_mm_s <= max_speed_mm_s:
        raise ValueError("profile_commands: need 0 < min_speed_mm_s <= max_speed_mm_s")
    dt = 1.0 / rate_hz
    ticks = np.arange(0.0, t[-1] + dt / 2, dt)
    commands: list[MoveCommand] = []
    last_target = None
    for tk in ticks:
        now_mm = float(np.interp(tk, t, d))
        target = round(float(np.interp(tk + dt, t, d)), 3)  # the WSG resolves ~0.1 mm; 1 um is plenty
        if last_target is not None and abs(target - last_target) < 1e-9:
            continue
        needed = abs(target - (now_mm if last_target is None else last_target)) / dt * SPEED_MARGIN
        speed = float(np.clip(needed, min_speed_mm_s, max_speed_mm_s))
        commands.append(MoveCommand(float(tk), target, round(speed, 3)))
        last_target = target
    return commands


class WSG50(Connection):
    """A WSG50 on GCL. Use as a context manager: it connects, acknowledges a pending fast
    stop and sets the grip force limit; on exit (whatever happened) it opens the fingers
    and says ``BYE()``.

    Args:
      host, port: the gripper's TCP endpoint.
      force_limit_n: grip force limit, N (the cell config's ``limits.gripper_force_n``).
      open_mm, open_speed_mm_s: where and how fast the fingers release.
      min_speed_mm_s: the slowest finger speed the gripper accepts, mm/s.
      home: reference the fingers (``HOME()``) on connect.
      timeout_s: how long a reply may take before the connection counts as lost, s.
    """

    def __init__(
        self,
        host: str,
        port: int = GCL_PORT,
        *,
        force_limit_n: float,
        open_mm: float,
        open_speed_mm_s: float = 60.0,
        min_speed_mm_s: float = 5.0,
        home: bool = False,
        timeout_s: float = REPLY_TIMEOUT_S,
    ) -> None:
        self.host, self.port = host, port
        self.force_limit_n = force_limit_n
        self.open_mm = open_mm
        self.open_speed_mm_s = open_speed_mm_s
        self.min_speed_mm_s = min_speed_mm_s
        self.home_on_connect = home
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._reader: threading.Thread | None = None
        self._cond = threading.Condition()
        self._lines: list[str] = []  # replies not yet claimed by a waiter
        self._errors: list[str] = []  # ERR lines seen while streaming
        self._closed_reason: str | None = None
        self._position_mm = float("nan")
        self._position_host_s = float("nan")
        self._stream: list[MoveCommand] = []
        self._stream_next = 0
        self._next_poll_s = 0.0
        self._poll_pending_since: float | None = None

    # -- connection ----------------------------------------------------------------------
    def connect(self) -> None:
        """Open the socket, start the reader, FSACK, set the force limit (and HOME)."""
        self._sock = connect_tcp(
            self.host, self.port, self.timeout_s, "gripper (WSG50)", "check the gripper's power, cable and IP address"
        )
        self._closed_reason = None
        self._buffer = b""
        self._reader = start_reader(self._sock, "wsg50-reader", self._on_data, self._on_closed, 4096)
        LOG.info("connected to WSG50 at %s:%d", self.host, self.port)
        self.command("FSACK()", done="ACK")
        self.set_force_limit(self.force_limit_n)
        if self.home_on_connect:
            self.command("HOME()", done="FIN", timeout_s=MOTION_TIMEOUT_S)

    def close(self) -> None:
        """Open the fingers and say BYE, each best effort, then close the socket."""
        if self._sock is None:
            return
        try:
            if self._closed_reason is None:
                # Wait no longer than a full-stroke opening plus a reply: a gripper that
                # stopped answering must not hold up the shutdown for MOTION_TIMEOUT_S.
                self.command(
                    f"MOVE({self.open_mm:.3f}, {self.open_speed_mm_s:.3f})",
                    done="FIN",
                    timeout_s=self.timeout_s + self.open_mm / self.open_speed_mm_s,
                )
        except Exception as exc:  # still say BYE and close
            LOG.error("could not open the fingers on close: %s", exc)
        try:
            if self._closed_reason is None:
                self._send("BYE()")
        except Exception as exc:
            LOG.error("could not say BYE: %s", exc)
        sock, self._sock = self._sock, None
        close_tcp(sock, self._reader)

    # -- wire ----------------------------------------------------------------------------
    def _on_closed(self, reason: str) -> None:
        with self._cond:
            self._closed_reason = self._closed_reason or reason
            self._cond.notify_all()

    def _on_data(self, chunk: bytes) -> None:
        self._buffer += chunk
        while b"\n" in self._buffer:
            raw, self._buffer = self._buffer.split(b"\n", 1)
            line = raw.decode("ascii", errors="replace").strip()
            if line:
                self._on_line(line)

    def _on_line(self, line: str) -> None:
        with self._cond:
            if line.startswith("POS="):
                try:
                    self._position_mm = float(line[4:])
                    self._position_host_s = time.monotonic()
                    self._poll_pending_since = None
                except ValueError:
                    LOG.warning("unparsable position reply %r", line)
            if line.startswith("ERR"):
                self._errors.append(line)
            self._lines.append(line)
            del self._lines[:-200]  # unclaimed ACK/FIN of streamed MOVEs
            self._cond.notify_all()

    def _send(self, text: str) -> None:
        if self._sock is None or self._closed_reason is not None:
            raise ConnectionLost(f"gripper: connection to WSG50 lost ({self._closed_reason or 'not connected'})")
        try:
            self._sock.sendall((text + "\n").encode("ascii"))
        except OSError as exc:
            raise ConnectionLost(f"gripper: sending {text!r} failed ({exc})") from None

    def _wait_for(self, match, what: str, timeout_s: float) -> str:
        """Wait for (and claim) the first reply line for which ``match(line)`` holds; an
        ``ERR`` line for the same command raises GripperFault."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for i, line in enumerate(self._lines):
                    if match(line):
                        del self._lines[i]
                        if line.startswith("ERR"):
                            self._errors.remove(line)
                            raise GripperFault(f"gripper: {what} failed: {line}")
                        return line
                if self._closed_reason is not None:
                    raise ConnectionLost(
                        f"gripper: connection to WSG50 lost while waiting for {what} ({self._closed_reason})"
                    )
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ConnectionLost(
                        f"gripper: no reply to {what} within {timeout_s:.1f} s; check the gripper's network connection"
                    )
                self._cond.wait(left)

    def _request(self, text: str, match, what: str, timeout_s: float) -> str:
        """Send ``text`` and wait for its reply. Stale lines that would match (the ACK/FIN
        and POS= replies of streamed commands) are dropped first, so the reply claimed is
        this request's."""
        with self._cond:
            self._lines = [ln for ln in self._lines if not match(ln)]
        self._send(text)
        return self._wait_for(match, what, timeout_s)

    def command(self, text: str, *, done: str = "FIN", timeout_s: float | None = None) -> str:
        """Send an action command (``NAME(args)``) and wait for its ``ACK NAME`` or
        ``FIN NAME`` (``done``); returns that line."""
        name = text.split("(", 1)[0].strip().upper()
        return self._request(
            text,
            lambda ln: ln.upper() == f"{done} {name}" or ln.upper().startswith(f"ERR {name}"),
            name,
            self.timeout_s if timeout_s is None else timeout_s,
        )

    def query(self, key: str) -> str:
        """``KEY?`` -> the value of ``KEY=value``."""
        line = self._request(
            f"{key}?",
            lambda ln: ln.upper().startswith(f"{key}=") or ln.upper().startswith(f"ERR {key}"),
            f"{key}?",
            self.timeout_s,
        )
        return line.split("=", 1)[1]

    # -- gripper API ---------------------------------------------------------------------
    def set_force_limit(self, force_n: float) -> None:
        """Grip force limit, N (``FORCELIMIT=``, see the module docstring)."""
        self._request(
            f"FORCELIMIT={force_n:.1f}",
            lambda ln: ln.upper().startswith("FORCELIMIT") or ln.upper().startswith("ERR FORCELIMIT"),
            "FORCELIMIT",
            self.timeout_s,
        )

    def move(self, pos_mm: float, speed_mm_s: float, *, wait: bool = True) -> None:
        """``MOVE(pos, speed)``; with ``wait`` until ``FIN MOVE``."""
        speed = float(np.clip(speed_mm_s, self.min_speed_mm_s, MAX_SPEED_MM_S))
        if wait:
            self.command(f"MOVE({pos_mm:.3f}, {speed:.3f})", done="FIN", timeout_s=MOTION_TIMEOUT_S)
        else:
            self._send(f"MOVE({pos_mm:.3f}, {speed:.3f})")

    def position_mm(self) -> float:
        """The finger separation now, mm (``POS?``)."""
        value = self.query("POS")
        try:
            return float(value)
        except ValueError:
            raise GripperFault(f"gripper: unparsable position {value!r}") from None

    def grip_state(self) -> int:
        """``GRIPSTATE?`` (0 idle, 1 grasping, 2 no part, 3 part lost, 4 holding,
        5 releasing, 6 positioning, 7 error)."""
        return int(self.query("GRIPSTATE"))

    def open(self) -> None:
        """Release the fingers to ``open_mm`` and wait."""
        self.move(self.open_mm, self.open_speed_mm_s, wait=True)

    # -- streaming a profile from the control loop ----------------------------------------
    def start_profile(self, t_s: np.ndarray, gripper_mm: np.ndarray) -> None:
        """Prepare to follow a finger profile (t = 0 at the next :meth:`update`)."""
        self._stream = profile_commands(t_s, gripper_mm, self.min_speed_mm_s)
        self._stream_next = 0
        self._next_poll_s = 0.0
        self._poll_pending_since = None

    def update(self, t_s: float) -> float:
        """One control-loop step at profile time ``t_s``: send the commands now due and a
        position query at ``POSITION_POLL_HZ``, without waiting for replies. Returns the
        latest finger position received, mm (NaN before the first). Raises GripperFault
        on an ERR reply, ConnectionLost on a closed socket or a query unanswered for
        ``timeout_s``."""
        with self._cond:
            if self._errors:
                raise GripperFault(f"gripper: error reply while following the profile: {self._errors.pop(0)}")
            if self._closed_reason is not None:
                raise ConnectionLost(f"gripper: connection to WSG50 lost ({self._closed_reason})")
            pending = self._poll_pending_since
        now = time.monotonic()
        if pending is not None and now - pending > self.timeout_s:
            raise ConnectionLost(
                f"gripper: no position reply for {now - pending:.1f} s; check the gripper's network connection"
            )
        while self._stream_next < len(self._stream) and self._stream[self._stream_next].t_s <= t_s:
            c = self._stream[self._stream_next]
            self._send(f"MOVE({c.target_mm:.3f}, {c.speed_mm_s:.3f})")
            self._stream_next += 1
        if t_s >= self._next_poll_s:
            self._send("POS?")
            self._next_poll_s = t_s + 1.0 / POSITION_POLL_HZ
            with self._cond:
                if self._poll_pending_since is None:
                    self._poll_pending_since = now
        return self.latest_position_mm()

    def latest_position_mm(self) -> float:
        """The last finger position received, mm (NaN before any)."""
        with self._cond:
            return self._position_mm
