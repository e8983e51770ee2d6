"""Persistent cache of JAX's compiled programs: the second ``fit.train`` or
``fit.predict`` on a machine loads the compiled physics from disk instead of compiling it
again (a grey-box fit on the benchmark, 2-core CPU: 31.9 s cold, 22.3 s warm; README).
The benchmarks (``fit.report``, ``bench/``) do not use it: their fit times are cold.

JAX keys every entry on the program, the JAX and XLA versions, the flags and the device,
so an entry from another version or machine is never used. Only programs that took at
least a second to compile are stored (JAX's default), a few MB per model.

Where: ``$KA_JAX_CACHE_DIR`` if set (``off`` turns the cache off), else
``~/.cache/kitchen-artist/jax``. JAX's own ``JAX_COMPILATION_CACHE_DIR``, if set, wins.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "KA_JAX_CACHE_DIR"
DEFAULT_DIR = Path("~/.cache/kitchen-artist/jax")


def cache_dir(environ: dict[str, str] | os._Environ = os.environ) -> Path | None:
    """The cache folder this environment asks for, or None when it is turned off."""
    value = environ.get(ENV, "").strip()
    if value.lower() in ("off", "0", "no", "false"):
        return None
    return Path(value).expanduser() if value else DEFAULT_DIR.expanduser()


def enable_compilation_cache(environ: dict[str, str] | os._Environ = os.environ) -> Path | None:
    """Point JAX's persistent compilation cache at :func:`cache_dir` (created if needed).
    Returns the folder in use, or None when the cache is off, JAX's own variable is set,
    or the folder cannot be created (the cache only saves time: nothing else changes)."""
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    folder = cache_dir(environ)
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    return folder
