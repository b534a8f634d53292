r"""Cohorts: one scene as many eyes see it, batched with ``jax.vmap`` and sharded with ``jax.sharding``.

A cohort is a batched :class:`~vrr_jax.eye.Eye` — ``zernike_um`` of shape ``[N, J]`` (the only
pytree leaf; pupil and wavelength are shared) — typically virtual eyes drawn from population
statistics (:func:`draw_population`). :func:`render_cohort` plans the scene's layers once
(:func:`~vrr_jax.render.plan_render`), vmaps :func:`~vrr_jax.render.render_planned` over the
eyes and, when several devices exist, splits the eye axis across them with a
``NamedSharding(Mesh(devices, ("eyes",)), P("eyes"))``: XLA's SPMD partitioner does the
distribution, there is no scheduler of ours. The scene is replicated. Multi-host runs work the
same way once every process has called ``jax.distributed.initialize()`` (``jax.devices()`` then
spans the hosts). Every eye uses the same ray key, so a sharded run reproduces the unsharded one
(tested with ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` on the CPU).
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .eye import Eye
from .io import read_population_statistics
from .layers import vergence_D
from .render import _check_inputs, layer_bytes, plan_render, render_planned

__all__ = ["draw_population", "render_cohort", "COHORT_MEMORY_BUDGET_BYTES"]

COHORT_MEMORY_BUDGET_BYTES = 2 << 30  # default working set of one batched call (sets batch_size)


def draw_population(path: str | Path, n: int, *, key: PRNGKeyArray, pupil_diameter_mm: float | None = None,
                    n_modes: int | None = None, wavelength_nm: float = 550.0) -> Eye:
    """``n`` virtual eyes ~ N(mean, cov) from a population file (the Thibos-2002 JSON format, README).

    Piston and tilt are zeroed (invisible / a pure image shift). ``pupil_diameter_mm`` must be the
    file's pupil when the file names one (statistics do not rescale linearly); ``n_modes``
    truncates (e.g. ``n_modes(4)`` = 15). Returns one batched :class:`Eye` (``zernike_um`` [n, J]).
    """
    mean, cov, file_pupil = read_population_statistics(path, pupil_diameter_mm=pupil_diameter_mm)
    if pupil_diameter_mm is None:
        if file_pupil is None:
            raise ValueError(f"{path} names no pupil_diameter_mm; pass pupil_diameter_mm=")
        pupil_diameter_mm = file_pupil
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    j = mean.size if n_modes is None else int(n_modes)
    mean, cov = mean[:j], cov[:j, :j]
    # Cholesky of the (possibly semi-definite) covariance, jittered at the µm² level of rounding.
    chol = np.linalg.cholesky(cov + 1e-12 * np.eye(j) * max(np.trace(cov) / j, 1e-12))
    z = np.asarray(jax.random.normal(key, (n, j), jnp.result_type(float)))
    draws = mean + z @ chol.T
    draws[:, :3] = 0.0
    return Eye(jnp.asarray(draws, jnp.result_type(float)), float(pupil_diameter_mm), float(wavelength_nm))


def render_cohort(image: ArrayLike, depth_m: ArrayLike, eyes: Eye, *, fov_deg: float, psf_size: int,
                  focus_m: float = math.inf, psf_method: str = "histogram", key: PRNGKeyArray | None = None,
                  devices=None, batch_size: int | None = None, layer_spacing_D: float | None = None,
                  max_layers: int = 24, soft_layers: bool = True, exact_depths: bool = True,
                  **options) -> Float[Array, "N H W C"]:
    """Render ``image`` for every eye of the batched ``eyes`` (``zernike_um`` [N, J]).

    ``psf_size`` is required (one PSF grid for the whole cohort: take the largest eye's blur).
    ``devices`` (default ``jax.devices()``) are the mesh the eye axis is split over;
    ``batch_size`` eyes per compiled call bounds memory (default: as many as fit
    ``COHORT_MEMORY_BUDGET_BYTES`` by :func:`~vrr_jax.render.layer_bytes`, rounded up to a multiple
    of the device count). Other options as :func:`~vrr_jax.render.render`. Returns ``[N, H, W, C]``.
    """
    img = _check_inputs(image, depth_m, fov_deg)
    zern = jnp.asarray(eyes.zernike_um)
    if zern.ndim != 2:
        raise ValueError(f"eyes.zernike_um must be [N, J] (a batched Eye), got shape {zern.shape}")
    setup = plan_render(depth_m, fov_deg=fov_deg, width_px=img.shape[1], pupil_diameter_mm=eyes.pupil_diameter_mm,
                        focus_m=focus_m, layer_spacing_D=layer_spacing_D, max_layers=max_layers,
                        soft_layers=soft_layers, exact_depths=exact_depths)
    key = jax.random.key(0) if key is None else key
    devices = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.asarray(devices), ("eyes",))
    split = NamedSharding(mesh, PartitionSpec("eyes"))
    replicated = NamedSharding(mesh, PartitionSpec())
    dtype = jnp.result_type(float)
    scene = jax.device_put((jnp.asarray(img, dtype), jnp.asarray(vergence_D(depth_m), dtype)), replicated)

    def one(z, scene):
        out, _ = render_planned(scene[0], scene[1], eyes.with_zernike(z), setup, psf_method=psf_method, key=key,
                                psf_size=psf_size, **{"on_clip": "ignore", **options})
        return out

    batched = jax.jit(jax.vmap(one, in_axes=(0, None)), in_shardings=(split, replicated), out_shardings=split)
    n = zern.shape[0]
    n_dev = len(devices)
    if batch_size is None:  # eyes per call: every eye blurs all its layers at once inside the vmap
        h, w, c = img.shape
        per_eye = len(setup.used_layers) * layer_bytes(h, w, c, int(psf_size))
        batch_size = max(1, min(n, COHORT_MEMORY_BUDGET_BYTES // max(1, per_eye)))
    elif int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size}")
    step = int(batch_size)
    step = -(-step // n_dev) * n_dev  # a multiple of the device count
    outputs = []
    for a in range(0, n, step):
        chunk = zern[a:a + step]
        pad = step - chunk.shape[0]
        if pad:  # the last chunk: repeat its last eye (same shapes, no recompilation), drop the copies
            chunk = jnp.concatenate([chunk, jnp.repeat(chunk[-1:], pad, axis=0)])
        outputs.append(np.asarray(batched(jax.device_put(chunk, split), scene))[: step - pad])
    return jnp.asarray(np.concatenate(outputs))
