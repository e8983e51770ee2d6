"""Persistent cache of JAX's compiled programs: the second ``fit.train``, ``fit.predict``
or ``run.draw`` on a machine loads the compiled physics from disk instead of compiling it
again. The benchmarks (``fit.report``, ``bench/``) do not use it: their fit times are cold.

JAX keys every entry on the program, the JAX and XLA versions, the flags and the device,
so an entry from another version or machine is never used. Programs that took at least
:data:`MIN_COMPILE_S` to compile are stored (JAX's default, 1 s, would leave out the
one-trial prediction of a plan on a fast machine, and a plan is a short job), a few MB per
model.

Where: ``$KA_JAX_CACHE_DIR`` if set (``off`` turns the cache off), else
``~/.cache/kitchen-artist/jax``. JAX's own ``JAX_COMPILATION_CACHE_DIR``, if set, wins.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "KA_JAX_CACHE_DIR"
DEFAULT_DIR = Path("~/.cache/kitchen-artist/jax")
# Shortest compilation worth storing, s: reading an entry back is cheap next to compiling,
# and below this the entries would be the many tiny programs of eager JAX operations.
MIN_COMPILE_S = 0.2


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
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return folder
