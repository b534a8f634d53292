"""Shared fixtures. Float32 is the package default; tests that need float64 ask for ``x64``."""

import jax
import pytest


@pytest.fixture
def x64():
    """Run the test body with 64-bit JAX types (``jax_enable_x64`` for this test only)."""
    with jax.enable_x64(True):
        yield
