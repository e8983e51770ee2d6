"""Nordbo NRS-6050-D80 six-axis F/T sensor over TCP, written on ``socket``.

What is from the documentation and what is assumed. We could not find Nordbo's
interface manual or a public client in the sources searched (docs, code, issues), so:
- FROM THE PROJECT'S SPECIFICATION (issue 6, after the paper's cell): the sensor listens
  on TCP port 2001; it takes commands to start and stop streaming and to set the
  stream rate; a streamed frame is six big-endian IEEE-754 doubles
  (Fx, Fy, Fz in N, Tx, Ty, Tz in N·m, sensor frame), 48 bytes, no header; the paper
  records it at 1000 Hz.
- ASSUMED (check against the NRS manual and change :class:`NordboProtocol`, nothing
  else): the command bytes — start ``b"START\\n"``, stop ``b"STOP\\n"``, rate
  ``b"RATE <hz>\\n"`` — and that the sensor sends nothing but frames while streaming
  (no acknowledgement), that the sensor frame's z axis is the flange z axis (a coaxial
  mount), and that readings are not tared by the sensor (we tare in software:
  :meth:`NordboFT.tare`).

Faults: no frame for ``dropout_s`` or a closed socket -> :class:`ka.cell.ConnectionLost`
for the socket, :class:`ka.cell.SensorFault` for a silent stream; NaN/inf or a torque
beyond the saturation limit -> :class:`ka.cell.SensorFault`.
"""

from __future__ import annotations

import dataclasses
import logging
import socket
import struct
import threading
import time

import numpy as np

from ka.cell import ConnectionLost, SensorFault
from run.hw.tcp import Connection, close_tcp, connect_tcp, start_reader

LOG = logging.getLogger("ka.hw.nordbo")

NORDBO_PORT = 2001
FRAME = struct.Struct(">6d")  # Fx Fy Fz Tx Ty Tz, big-endian doubles (48 bytes)
DEFAULT_RATE_HZ = 1000
DROPOUT_S = 0.05  # 50 frames missing at 1000 Hz
CONNECT_TIMEOUT_S = 2.0


@dataclasses.dataclass(frozen=True)
class NordboProtocol:
    """The command bytes (ASSUMED, see the module docstring)."""

    start: bytes = b"START\n"
    stop: bytes = b"STOP\n"
    rate_format: str = "RATE {hz}\n"

    def rate(self, hz: int) -> bytes:
        return self.rate_format.format(hz=int(hz)).encode("ascii")


def decode_frames(buffer: bytes) -> tuple[np.ndarray, bytes]:
    """Split a byte stream into whole frames: (wrenches [n, 6], the remaining bytes)."""
    n = len(buffer) // FRAME.size
    if n == 0:
        return np.zeros((0, 6)), buffer
    values = np.frombuffer(buffer[: n * FRAME.size], dtype=">f8").astype(float).reshape(n, 6)
    return values, buffer[n * FRAME.size :]


def check_wrench(wrench: np.ndarray, saturation_nm: float, source: str = "F/T sensor") -> None:
    """Raise SensorFault for a NaN/inf component or a torque beyond ``saturation_nm``."""
    w = np.asarray(wrench, dtype=float)
    if not np.all(np.isfinite(w)):
        raise SensorFault(
            f"{source}: non-finite reading {np.array2string(w, precision=3)}; "
            f"check the sensor cable and restart the sensor"
        )
    if np.max(np.abs(w[3:])) >= saturation_nm:
        raise SensorFault(
            f"{source}: torque {np.max(np.abs(w[3:])):.2f} N·m at or beyond the "
            f"saturation limit {saturation_nm} N·m; the reading is not trustworthy"
        )


class NordboFT(Connection):
    """Streaming reader for a Nordbo NRS-6050. A context manager: connects, sets the rate,
    starts streaming; on exit stops the stream and closes the socket.

    Args:
      host, port: the sensor's TCP endpoint.
      rate_hz: stream rate to request, Hz.
      saturation_nm: torque treated as saturated, N·m.
      dropout_s: longest gap between frames before the stream counts as lost, s.
      protocol: the command bytes.
    """

    def __init__(
        self,
        host: str,
        port: int = NORDBO_PORT,
        *,
        rate_hz: int = DEFAULT_RATE_HZ,
        saturation_nm: float = 10.0,
        dropout_s: float = DROPOUT_S,
        protocol: NordboProtocol = NordboProtocol(),
    ) -> None:
        self.host, self.port = host, port
        self.rate_hz = rate_hz
        self.saturation_nm = saturation_nm
        self.dropout_s = dropout_s
        self.protocol = protocol
        self._sock: socket.socket | None = None
        self._reader: threading.Thread | None = None
        self._lock = threading.Lock()
        self._latest = np.full(6, np.nan)
        self._latest_host_s = float("nan")
        self._frames = 0
        self._offset = np.zeros(6)
        self._closed_reason: str | None = None
        self._stopping = False

    def connect(self) -> None:
        self._sock = connect_tcp(
            self.host, self.port, CONNECT_TIMEOUT_S, "F/T sensor (Nordbo)", "check its power, cable and IP address"
        )
        self._stopping = False
        self._buffer = b""
        self._reader = start_reader(self._sock, "nordbo-reader", self._on_data, self._on_closed)
        self._send(self.protocol.rate(self.rate_hz))
        self._send(self.protocol.start)
        LOG.info("streaming from the Nordbo sensor at %s:%d, %d Hz", self.host, self.port, self.rate_hz)

    def close(self) -> None:
        """Stop streaming (best effort) and close the socket."""
        if self._sock is None:
            return
        self._stopping = True
        try:
            if self._closed_reason is None:
                self._send(self.protocol.stop)
        except ConnectionLost as exc:
            LOG.error("could not stop the stream: %s", exc)
        sock, self._sock = self._sock, None
        close_tcp(sock, self._reader)

    def _send(self, data: bytes) -> None:
        if self._sock is None or self._closed_reason is not None:
            raise ConnectionLost(f"F/T sensor: connection lost ({self._closed_reason or 'not connected'})")
        try:
            self._sock.sendall(data)
        except OSError as exc:
            raise ConnectionLost(f"F/T sensor: send failed ({exc})") from None

    def _on_closed(self, reason: str) -> None:
        if not self._stopping:
            self._closed_reason = reason

    def _on_data(self, chunk: bytes) -> None:
        frames, self._buffer = decode_frames(self._buffer + chunk)
        if len(frames):
            with self._lock:
                self._latest = frames[-1]
                self._latest_host_s = time.monotonic()
                self._frames += len(frames)

    @property
    def frames_received(self) -> int:
        """Frames received since connecting."""
        with self._lock:
            return self._frames

    def raw_wrench(self) -> np.ndarray:
        """The latest untared wrench [Fx, Fy, Fz, Tx, Ty, Tz] (N, N·m, sensor frame);
        raises on a lost stream or a bad reading."""
        if self._closed_reason is not None:
            raise ConnectionLost(f"F/T sensor: connection lost ({self._closed_reason})")
        with self._lock:
            latest, at = self._latest.copy(), self._latest_host_s
        age = time.monotonic() - at if np.isfinite(at) else float("inf")
        if age > self.dropout_s:
            raise SensorFault(
                f"F/T sensor: no data for {age:.3f} s (dropout limit {self.dropout_s} s); check the sensor's stream"
            )
        check_wrench(latest, self.saturation_nm, "F/T sensor")
        return latest

    def wrench(self) -> np.ndarray:
        """The latest tared wrench, sensor frame. Shape [6]."""
        return self.raw_wrench() - self._offset

    def tare(self, duration_s: float = 0.2) -> np.ndarray:
        """Average the raw wrench over ``duration_s`` (at least one sample, even when this
        thread is descheduled past the end) and subtract it from now on; the offset [6]
        is returned."""
        samples = []
        end = time.monotonic() + duration_s
        while True:
            samples.append(self.raw_wrench())
            if time.monotonic() >= end:
                break
            time.sleep(1.0 / self.rate_hz)
        self._offset = np.mean(samples, axis=0)
        return self._offset

    def wait_for_data(self, timeout_s: float = 1.0) -> None:
        """Block until the first frame arrives (or raise SensorFault)."""
        end = time.monotonic() + timeout_s
        while self.frames_received == 0:
            if self._closed_reason is not None:
                raise ConnectionLost(f"F/T sensor: connection lost ({self._closed_reason})")
            if time.monotonic() > end:
                raise SensorFault(
                    f"F/T sensor: no frame within {timeout_s} s of starting the stream; "
                    f"check the start command (run/hw/nordbo.py NordboProtocol)"
                )
            time.sleep(0.001)
