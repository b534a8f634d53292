r"""The exact reference: a stack of fronto-parallel RGBA planes seen through a sampled pupil.

This is the yardstick for every accuracy number about rendering (Haeberli & Akeley 1990's
accumulation buffer, applied to the eye). For each pupil sample ``u`` (jittered-stratified, the
same rays :mod:`vrr_jax.psf` uses for the same ``key`` and ``n_rays``), every plane at depth
``d_k`` is shifted by its ray angle ``∇W_eye(u) + (1/focus_m − 1/d_k) u`` (mrad; in the subject's
frame, x mirrored — see :mod:`vrr_jax.psf`), rounded to whole pixels; the shifted planes are
composited *front to back with exact occlusion* (``over``), and the images are averaged over
``u`` (each distinct tuple of whole-pixel shifts is composited once, weighted by its ray count). Without occlusion this equals convolving each plane with its histogram PSF; with occlusion
it shows what each pupil point really sees past an edge, including background that an
image + depth map does not contain.

A :class:`~vrr_jax.scenes.LayeredScene` also produces the all-in-focus image and depth map that
:func:`vrr_jax.render` takes, so ``render(scene.flatten())`` can be scored against
``render_reference(scene)``. Score interior pixels (planes are not defined beyond the frame).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from . import zernike as zk
from .eye import Eye
from .psf import max_ray_angle_mrad
from .pupil import stratified_disc
from .scenes import LayeredScene
from .units import ARCMIN_IN_MRAD

__all__ = ["LayeredScene", "render_reference", "reference_rays"]


def reference_rays(eye: Eye, key: PRNGKeyArray, n_side: int):
    """The stratified pupil samples (mm) and the eye's ray angles there (mrad)."""
    x, y = stratified_disc(key, n_side)
    x, y = x * eye.pupil_radius_mm, y * eye.pupil_radius_mm
    gx, gy = zk.wavefront_gradient_fn(eye.zernike_um, eye.pupil_radius_mm)(x, y)
    return x, y, gx, gy


@partial(jax.jit, static_argnames=("pad", "batch"))
def _accumulate(planes, shifts, weights, *, pad, batch):
    """Weighted average over samples of the front-to-back composite of integer-shifted planes.

    planes: [P, H, W, 4] premultiplied; shifts: [N, P, 2] (d_row, d_col) integers, |shift| <= pad;
    weights: [N] (rays per distinct shift tuple; 0 for padding).
    """
    p, h, w, _ = planes.shape
    padded = jnp.pad(planes, ((0, 0), (pad, pad), (pad, pad), (0, 0)))

    def one(shift, weight):
        out = jnp.zeros((h, w, 4), planes.dtype)
        for k in range(p):  # nearest first: out = out + (1 - a_out) * plane
            # content moves by +shift: output pixel q shows plane pixel q - shift
            tile = jax.lax.dynamic_slice(padded[k], (pad - shift[k, 0], pad - shift[k, 1], 0), (h, w, 4))
            out = out + (1.0 - out[..., 3:4]) * tile
        return weight * out

    def body(total, chunk):
        return total + jnp.sum(jax.vmap(one)(*chunk), axis=0), None

    chunks = (shifts.reshape(-1, batch, p, 2), weights.reshape(-1, batch))
    total, _ = jax.lax.scan(body, jnp.zeros((h, w, 4), planes.dtype), chunks)
    return total / jnp.sum(weights)


def render_reference(
    scene: LayeredScene,
    eye: Eye,
    *,
    focus_m: float = math.inf,
    key: PRNGKeyArray | None = None,
    n_rays: int | None = None,
    max_step_px: float = 0.5,
) -> Float[Array, "H W 3"]:
    """Exact layered render of ``scene`` through ``eye`` (see the module docstring).

    ``n_rays`` pupil samples (default: enough that neighbouring samples move any plane by at most
    ``max_step_px``; rounded to a square). Pass the same ``key``/``n_rays`` to
    :func:`vrr_jax.render` (histogram PSFs) to share the rays and isolate compositing error.
    """
    key = jax.random.key(0) if key is None else key
    pixel_mrad = scene.pixel_arcmin * ARCMIN_IN_MRAD
    defocus = 1.0 / focus_m - 1.0 / np.asarray(scene.depth_m, dtype=np.float64)
    max_angle = max_ray_angle_mrad(eye, defocus)
    if n_rays is None:
        # Neighbouring samples are 2R/n apart; the shift changes by at most max|∂angle/∂u| times that.
        slope = max_angle / eye.pupil_radius_mm  # mrad per mm, a bound for defocus-dominated blur
        n_side = max(32, int(math.ceil(2 * eye.pupil_radius_mm * slope / (max_step_px * pixel_mrad))))
    else:
        n_side = max(4, int(round(math.sqrt(n_rays))))
    x, y, gx, gy = (np.asarray(v, dtype=np.float64) for v in reference_rays(eye, key, n_side))
    ax = -(gx[:, None] + defocus[None, :] * x[:, None])  # subject frame: x mirrored; [N, P]
    ay = gy[:, None] + defocus[None, :] * y[:, None]
    cols = np.floor(ax / pixel_mrad + 0.5).astype(np.int32)
    rows = np.floor(-ay / pixel_mrad + 0.5).astype(np.int32)
    shifts = np.stack([rows, cols], axis=-1)
    pad = int(np.max(np.abs(shifts))) + 1
    # Rays whose planes all move by the same whole pixels give the same composite: render each
    # distinct shift tuple once, weighted by its ray count (exact; ~10-100x fewer composites).
    distinct, counts = np.unique(shifts.reshape(shifts.shape[0], -1), axis=0, return_counts=True)
    batch = 16
    n_pad = (-distinct.shape[0]) % batch
    shifts = np.concatenate([distinct, np.zeros((n_pad, distinct.shape[1]), distinct.dtype)]).reshape(-1, *shifts.shape[1:])
    weights = np.concatenate([counts, np.zeros(n_pad)])
    rgba = np.asarray(scene.rgba, dtype=np.float64)
    premult = np.concatenate([rgba[..., :3] * rgba[..., 3:4], rgba[..., 3:4]], axis=-1)
    dtype = jnp.result_type(float)
    out = _accumulate(jnp.asarray(premult, dtype), jnp.asarray(shifts), jnp.asarray(weights, dtype), pad=pad,
                      batch=batch)
    return out[..., :3]
