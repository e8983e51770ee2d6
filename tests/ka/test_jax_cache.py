"""``ka.jax_cache``: the persistent compilation cache the user commands turn on."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from ka.jax_cache import DEFAULT_DIR, MIN_COMPILE_S, cache_dir, enable_compilation_cache


def test_cache_dir_follows_the_environment(tmp_path):
    assert cache_dir({}) == DEFAULT_DIR.expanduser()
    assert cache_dir({"KA_JAX_CACHE_DIR": str(tmp_path / "c")}) == tmp_path / "c"
    for off in ("off", "OFF", "0", "no"):
        assert cache_dir({"KA_JAX_CACHE_DIR": off}) is None


@pytest.fixture
def restore_jax_cache_dir():
    before = jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs
    yield
    jax.config.update("jax_compilation_cache_dir", before[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])


def test_enable_points_jax_at_the_folder_and_creates_it(tmp_path, restore_jax_cache_dir):
    folder = tmp_path / "deep" / "cache"
    assert enable_compilation_cache({"KA_JAX_CACHE_DIR": str(folder)}) == folder
    assert folder.is_dir()
    assert jax.config.jax_compilation_cache_dir == str(folder)
    # A plan's one-trial prediction compiles in under JAX's default threshold of 1 s on a
    # fast machine; it must still be stored.
    assert jax.config.jax_persistent_cache_min_compile_time_secs == MIN_COMPILE_S < 1.0


def test_enable_leaves_jax_alone_when_off_overridden_or_unwritable(tmp_path, restore_jax_cache_dir):
    before = jax.config.jax_compilation_cache_dir
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert enable_compilation_cache({"KA_JAX_CACHE_DIR": "off"}) is None
    assert (
        enable_compilation_cache(
            {"KA_JAX_CACHE_DIR": str(tmp_path / "x"), "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax")}
        )
        is None
    )
    assert enable_compilation_cache({"KA_JAX_CACHE_DIR": str(blocker / "cache")}) is None
    assert jax.config.jax_compilation_cache_dir == before
    assert not (tmp_path / "x").exists()


def test_a_compiled_program_lands_in_the_folder(tmp_path):
    """In a fresh process (the cache is set up before the first compilation there):
    compiling a program writes an entry. The threshold is lowered further after the
    cache is enabled so that a tiny program counts."""
    folder = tmp_path / "cache"
    code = (
        "import jax; from ka.jax_cache import enable_compilation_cache; enable_compilation_cache();"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0);"
        "print(jax.jit(lambda x: x * 2.0)(1.5))"
    )
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["KA_JAX_CACHE_DIR"] = str(folder)
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("3.0")
    assert any(folder.iterdir())
