"""XLA compile options for programs that take longer to compile than to run (the fitter's).

A fit compiles one large program (its Levenberg–Marquardt solve: renders and their Jacobian
through every layer) and runs it for a few seconds; a user's first fit pays for the compilation.
XLA:CPU's default ("fusion emitter") code generation of that program took 3.8 s; its
classic elemental emitters took 2.6 s, with the same run time (256² room fit, 2 CPU cores,
BENCHMARKS "The 256² first fit under 10 s"). Renders are not compiled this
way: there the default code ran up to 1.5× faster (whole 720p frames without crops: 0.65 against
0.97 s).

The options go to :func:`jax.jit` per program (``compiler_options``), never into the process-wide
``XLA_FLAGS``: a user's own JAX code is not touched. JAX takes them only on a top-level program
(not on a jit nested in another's trace), so they suit the solver's programs, not a model that a
user may call under a ``jax.jit`` of their own. A jaxlib that no longer knows an option gets
none (:func:`fast_compile_options` probes once per backend); the option only changes the CPU
backend's code generation.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["FAST_COMPILE_OPTIONS", "fast_compile_options", "jit_fast_compile"]

FAST_COMPILE_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


@functools.cache
def _accepted(backend: str) -> bool:
    """Whether ``backend`` (the default one, named for the cache) compiles with the options."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=FAST_COMPILE_OPTIONS)(jnp.zeros(()))
    except Exception:  # an unknown option (a newer jaxlib) or a jax without compiler_options
        return False
    return True


def fast_compile_options() -> dict:
    """:data:`FAST_COMPILE_OPTIONS` where the default backend's compiler takes them, else ``{}``."""
    return dict(FAST_COMPILE_OPTIONS) if _accepted(jax.default_backend()) else {}


def jit_fast_compile(fn=None, **jit_kwargs):
    """:func:`jax.jit` with :func:`fast_compile_options` (usable as ``@jit_fast_compile`` or with
    ``jit_fast_compile(static_argnames=...)``). The options are looked up at the first call, not at
    import: importing vrr_jax starts no JAX backend."""
    if fn is None:
        return functools.partial(jit_fast_compile, **jit_kwargs)

    @functools.cache
    def jitted():
        return jax.jit(fn, compiler_options=fast_compile_options(), **jit_kwargs)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        return jitted()(*args, **kwargs)

    return call
