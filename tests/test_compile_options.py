"""The fitter's compile options: taken where the compiler knows them, dropped where it does not."""

import jax
import jax.numpy as jnp
import numpy as np

from vrr_jax import compile_options
from vrr_jax.compile_options import FAST_COMPILE_OPTIONS, fast_compile_options, jit_fast_compile


def _model(x, scale):
    return jnp.fft.irfft(jnp.fft.rfft(jnp.sin(x) * scale) * 0.5, n=x.size)


def test_the_installed_jaxlib_takes_the_options_and_the_result_is_unchanged():
    assert fast_compile_options() == FAST_COMPILE_OPTIONS  # else the fit's first-call figures do not hold
    x = jnp.linspace(0.0, 3.0, 64)
    np.testing.assert_allclose(np.asarray(jit_fast_compile(_model)(x, 2.0)), np.asarray(jax.jit(_model)(x, 2.0)),
                               rtol=1e-6, atol=1e-7)
    static = jit_fast_compile(static_argnames=("scale",))(_model)
    np.testing.assert_allclose(np.asarray(static(x, scale=2.0)), np.asarray(_model(x, 2.0)), rtol=1e-6, atol=1e-7)


def test_an_option_the_compiler_does_not_know_is_dropped_not_raised(monkeypatch):
    monkeypatch.setattr(compile_options, "FAST_COMPILE_OPTIONS", {"xla_no_such_option_in_any_jaxlib": True})
    compile_options._accepted.cache_clear()
    try:
        assert fast_compile_options() == {}
        x = jnp.linspace(0.0, 3.0, 64)
        np.testing.assert_allclose(np.asarray(jit_fast_compile(_model)(x, 2.0)), np.asarray(_model(x, 2.0)),
                                   rtol=1e-6, atol=1e-7)
    finally:
        compile_options._accepted.cache_clear()
