"""Suite-wide setting: JAX's persistent compilation cache, shared by the test processes.

Most of the suite's time is XLA compiling the fits' programs (~15 s each on a 2-core
machine), and the same programs are compiled again by every pytest-xdist worker, by every
test that builds its own fit (JAX's in-memory cache is per function object, the persistent
one is keyed on the program itself) and by the commands the tests run in subprocesses. With
one cache folder for all of them each program is compiled once per machine. The folder is
pytest's cache (``.pytest_cache/d/jax-compilation-cache``; ``pytest --cache-clear`` empties
it), so a rerun on a developer's machine starts warm and a fresh clone (CI) starts cold. The
entries are keyed on the program, the JAX and XLA versions, the flags and the device: a
stale entry is never used, and a test's results do not depend on whether its programs came
from the cache.
"""

from __future__ import annotations

import os

import pytest

from ka.jax_cache import ENV, enable_compilation_cache

# Bytes the suite's cache may hold (a cold run writes ~20 MB). A bound turns on JAX's file
# lock around reads and writes (the filelock package), so one worker never reads an entry
# another is half way through writing.
MAX_CACHE_BYTES = 2 * 1024**3


def pytest_configure(config: pytest.Config) -> None:
    cache = getattr(config, "cache", None)  # None under -p no:cacheprovider: no shared cache
    if cache is None or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    folder = cache.mkdir("jax-compilation-cache")
    import jax

    jax.config.update("jax_compilation_cache_max_size", MAX_CACHE_BYTES)
    # The commands the tests start in subprocesses (python -m fit.train, …) use it too.
    os.environ[ENV] = str(folder)
    enable_compilation_cache(os.environ)
