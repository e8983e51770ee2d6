"""Nordbo NRS-6050 client against a fake sensor streaming six big-endian doubles."""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
import pytest

from ka.cell import SensorFault
from run.hw.nordbo import FRAME, NordboFT, NordboProtocol, decode_frames

WRENCH = np.array([1.5, -2.0, -9.81, 0.12, -0.05, 0.31])


class FakeNordbo:
    """Streams ``frame()`` at ~1 kHz between the start and stop commands; ``pause`` stops
    sending without closing."""

    def __init__(self, protocol: NordboProtocol = NordboProtocol()) -> None:
        self.protocol = protocol
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.received = b""
        self.streaming = False
        self.pause = threading.Event()
        self.done = threading.Event()
        self.frame = lambda k: WRENCH
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        conn, _ = self.server.accept()
        conn.settimeout(0.001)
        k = 0
        while not self.done.is_set():
            try:
                chunk = conn.recv(1024)
                if not chunk:
                    break
                self.received += chunk
                self.streaming = self.received.rfind(self.protocol.start) > self.received.rfind(self.protocol.stop)
            except TimeoutError:
                pass
            except OSError:
                break
            if self.streaming and not self.pause.is_set():
                try:
                    # Split a frame across two sends now and then: the client must reassemble.
                    data = FRAME.pack(*self.frame(k))
                    conn.sendall(data[:20]) if k % 7 == 0 else None
                    conn.sendall(data[20:] if k % 7 == 0 else data)
                except OSError:
                    break
                k += 1
        conn.close()
        self.server.close()


@pytest.fixture
def fake():
    f = FakeNordbo()
    yield f
    f.done.set()


def test_frames_decode_as_big_endian_doubles_and_keep_the_remainder():
    data = struct.pack(">6d", *WRENCH) + struct.pack(">6d", *(2 * WRENCH))[:10]
    frames, rest = decode_frames(data)
    np.testing.assert_array_equal(frames, WRENCH[None, :])
    assert len(rest) == 10


def test_streams_the_served_wrench_and_stops_on_close(fake):
    with NordboFT("127.0.0.1", fake.port, rate_hz=1000) as ft:
        ft.wait_for_data(timeout_s=5.0)  # the fake's thread may start late on a loaded machine
        np.testing.assert_array_equal(ft.raw_wrench(), WRENCH)
        offset = ft.tare(duration_s=0.05)
        np.testing.assert_allclose(offset, WRENCH, rtol=1e-12)  # the mean of identical frames
        np.testing.assert_allclose(ft.wrench(), 0.0, atol=1e-12)
        # A loaded CI machine may be slow to serve: poll (up to 2 s) rather than sleep.
        deadline = time.monotonic() + 2.0
        while ft.frames_received <= 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ft.frames_received > 20
    deadline = time.monotonic() + 2.0
    while not fake.received.endswith(b"STOP\n") and time.monotonic() < deadline:
        time.sleep(0.01)
    assert fake.received.startswith(b"RATE 1000\n" + b"START\n")
    assert fake.received.endswith(b"STOP\n")


def test_a_stream_that_stops_is_a_sensor_fault(fake):
    with NordboFT("127.0.0.1", fake.port, dropout_s=0.03) as ft:
        ft.wait_for_data(timeout_s=5.0)
        fake.pause.set()
        time.sleep(0.1)
        with pytest.raises(SensorFault, match="no data"):
            ft.wrench()


def test_nan_and_saturated_readings_are_sensor_faults(fake):
    fake.frame = lambda k: np.array([0, 0, 0, np.nan, 0, 0]) if k > 50 else WRENCH
    with NordboFT("127.0.0.1", fake.port) as ft:
        ft.wait_for_data(timeout_s=5.0)
        time.sleep(0.2)
        with pytest.raises(SensorFault, match="non-finite"):
            ft.wrench()
    f2 = FakeNordbo()
    f2.frame = lambda k: np.array([0, 0, 0, 0, 0, 12.0])
    try:
        with NordboFT("127.0.0.1", f2.port, saturation_nm=10.0) as ft:
            ft.wait_for_data(timeout_s=5.0)
            with pytest.raises(SensorFault, match="saturation"):
                ft.wrench()
    finally:
        f2.done.set()


def test_tare_takes_a_sample_even_when_descheduled_past_its_end(monkeypatch):
    # A loaded machine may not run the taring thread again until after the tare window:
    # the offset is still the mean of at least one reading, never the NaN mean of none.
    from run.hw import nordbo

    class LateClock:  # every reading of the clock is a second after the previous one
        now = 0.0

        @classmethod
        def monotonic(cls) -> float:
            cls.now += 1.0
            return cls.now

        @staticmethod
        def sleep(_s: float) -> None:
            pass

    ft = NordboFT("127.0.0.1", 1)  # not connected: the readings are replaced below
    monkeypatch.setattr(nordbo, "time", LateClock)
    monkeypatch.setattr(ft, "raw_wrench", lambda: WRENCH)
    np.testing.assert_array_equal(ft.tare(duration_s=0.05), WRENCH)
