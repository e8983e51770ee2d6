"""Atomic file writing: the one place where the project writes a file so that a failure
leaves no partial file and an existing one untouched."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable


def _fsync_path(path: str, directory: bool = False) -> None:
    """Flush ``path`` to disk (a file, or a folder's entries on POSIX)."""
    if directory and os.name != "posix":
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], write: Callable[[str], None]) -> None:
    """Call ``write(tmp)`` for a temporary file beside ``path``, then rename it to ``path``.

    On any exception the temporary file is deleted and an existing ``path`` is left as it
    was. The temporary name ``.<name>.tmp-<pid>`` starts with a dot so that folder scans
    (the journal) skip it.
    """
    folder, name = os.path.split(os.path.abspath(os.fspath(path)))
    tmp = os.path.join(folder, f".{name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        _fsync_path(tmp)
        os.replace(tmp, os.path.join(folder, name))
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    _fsync_path(folder, directory=True)


def atomic_write_json(path: str | os.PathLike[str], doc: object, *, indent: int | None = None) -> None:
    """Write ``doc`` as JSON to ``path`` atomically (see :func:`atomic_write`)."""

    # json.dumps, not json.dump: dump streams through the pure-Python encoder (chunk by
    # chunk), dumps runs the C one. (Plans, the largest documents, are written by
    # ka.plan.write_plan with orjson.)
    text = json.dumps(doc, indent=indent) + "\n"

    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            fh.write(text)

    atomic_write(path, write)
