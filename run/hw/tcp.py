"""The TCP plumbing the device clients share (WSG50 GCL, Nordbo stream): connect with a
clear error, a reader thread that hands every received chunk to the client and reports
why the stream ended, and an orderly close."""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable
from types import TracebackType
from typing import Self

from ka.cell import ConnectionLost


class Connection:
    """A device adapter used as a context manager: ``with Device(...) as d`` connects on
    entry and closes on exit, exception or not. Subclasses define ``connect`` and ``close``."""

    def connect(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def connect_tcp(host: str, port: int, timeout_s: float, what: str, fix: str) -> socket.socket:
    """A connected, blocking, no-delay socket; :class:`ConnectionLost` naming ``what`` and
    ``fix`` when the device does not answer within ``timeout_s`` seconds."""
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except OSError as exc:
        raise ConnectionLost(f"{what}: cannot connect to {host}:{port} ({exc}); {fix}") from None
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.settimeout(None)
    return sock


def start_reader(
    sock: socket.socket,
    name: str,
    on_data: Callable[[bytes], None],
    on_closed: Callable[[str], None],
    chunk_bytes: int = 65536,
) -> threading.Thread:
    """A daemon thread that passes every chunk read from ``sock`` to ``on_data`` and, when
    the stream ends, calls ``on_closed`` once with the reason (the device closed it, or a
    socket error)."""

    def loop() -> None:
        while True:
            try:
                chunk = sock.recv(chunk_bytes)
            except OSError as exc:
                chunk, reason = b"", f"socket error ({exc})"
            else:
                reason = "the device closed the connection"
            if not chunk:
                on_closed(reason)
                return
            on_data(chunk)

    reader = threading.Thread(target=loop, name=name, daemon=True)
    reader.start()
    return reader


def close_tcp(sock: socket.socket, reader: threading.Thread | None, join_s: float = 1.0) -> None:
    """Shut the socket down (which ends the reader), close it and wait for the reader."""
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    sock.close()
    if reader is not None:
        reader.join(timeout=join_s)
