"""Shared fixtures. Float32 is the package default; tests that need float64 ask for ``x64``."""

import os

import jax
import pytest

# The CLI keeps compiled programs in ~/.cache by default; the suite must not write there (nor read a
# cache another version wrote): tests that call vrr_jax.cli.main run without it.
os.environ.setdefault("VRR_JAX_COMPILE_CACHE", "off")


_SUITE_CACHE_ENV = "VRR_JAX_SUITE_XLA_CACHE"
_SUITE_CACHE_MIN_COMPILE_S = 0.2  # programs compiled faster than this are not worth a file


def pytest_configure(config):
    """One persistent XLA compilation cache for this run of the suite, shared by its xdist workers and
    the CLI and notebook subprocesses: a program that several tests compile alike (the same fitter at the
    same shapes) is compiled once. A fresh temporary folder per run, removed at the end, so no test
    reads what another version wrote; a cache hit returns the same executable, so no number changes."""
    import tempfile

    if _SUITE_CACHE_ENV not in os.environ:  # the controller (or a serial run): workers inherit the folder
        os.environ[_SUITE_CACHE_ENV] = tempfile.mkdtemp(prefix="vrr-jax-suite-xla-")
        config._vrr_suite_cache = os.environ[_SUITE_CACHE_ENV]
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_SUITE_CACHE_ENV]  # for subprocesses
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(_SUITE_CACHE_MIN_COMPILE_S)
    jax.config.update("jax_compilation_cache_dir", os.environ[_SUITE_CACHE_ENV])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", _SUITE_CACHE_MIN_COMPILE_S)


def pytest_unconfigure(config):
    import shutil

    folder = getattr(config, "_vrr_suite_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture
def x64():
    """Run the test body with 64-bit JAX types (``jax_enable_x64`` for this test only)."""
    with jax.enable_x64(True):
        yield
