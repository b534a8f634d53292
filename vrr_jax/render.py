r"""Layered vision-realistic rendering: image + depth + eye → what that eye sees.

Pipeline (Barsky et al. 2003/2005, with the occlusion fixes measured in
``experiments/render_accuracy.py`` against :mod:`vrr_jax.reference`):

1. **Layers.** Pixels go to layers at constant dioptric spacing ``ΔD`` (default θ/p) over the
   scene's actual vergence range (:mod:`vrr_jax.layers`); layers no pixel touches are skipped.
   ``soft_layers`` splits each pixel between its two nearest layers (tent weights) — no seams.
2. **PSFs.** One depth PSF per layer, ``defocus_D = 1/focus_m − v_k``, in the *subject's* frame
   (:mod:`vrr_jax.psf`: the image shows the world as this person sees it).
3. **Blur.** Each layer's premultiplied colour ``α_k L_k``, coverage ``α_k`` and cumulative
   coverage ``S_k = Σ_{j farther or equal} α_j`` are convolved with ``h_k`` by ``jnp.fft.rfft2``
   on a zero-padded grid (no wrap-around).
4. **Composite far → near.** With ``normalize`` (Ikoma et al. 2021, after Hasinoff & Kutulakos):
   ``Ĩ_k = h_k*(α_k L_k) / h_k*S_k``, ``ᾱ_k = h_k*α_k / h_k*S_k``; else ``Ĩ_k = h_k*(α_k L_k)``,
   ``ᾱ_k = h_k*α_k``. Then ``acc ← Ĩ_k + (1 − ᾱ_k) acc``. With ``fill_hidden``, before layer k
   is laid on, the part of ``acc`` not yet covered — exactly the pixels whose content is nearer,
   i.e. the background hidden behind layers ``≥ k`` — is filled by pull-push from what is
   covered, so a blurred near edge reveals a plausible background instead of black.

``image`` is linear light ``[H, W, C]``; ``depth_m`` is ``[H, W]`` metres (``inf`` allowed); the
horizontal field of view ``fov_deg`` fixes square pixels of ``pixel_arcmin = 60 fov_deg / W``.
Everything after step 1 is pure JAX and jit-compiled, and differentiable in ``eye.zernike_um``
with ``psf_method="splat"`` or ``"wave"`` (give ``psf_size`` when differentiating).
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .eye import Eye
from .layers import LayerPlan, plan_layers, pull_push_fill, vergence_D
from .ospsf import default_spacing_D
from .psf import PSFStack, psf_stack

__all__ = ["render", "render_layers", "RenderInfo", "fast_fft_size", "MAX_LAYERS"]

MAX_LAYERS = 24
_EPS = 1e-6


def fast_fft_size(n: int) -> int:
    """Smallest 2·3·5-smooth integer ≥ n (FFT-friendly)."""
    best = None
    p2 = 1
    while p2 < 2 * n:
        p3 = p2
        while p3 < 2 * n:
            p5 = p3
            while p5 < n:
                p5 *= 5
            best = p5 if best is None or p5 < best else best
            p3 *= 3
        p2 *= 2
    return best


@dataclasses.dataclass(frozen=True)
class RenderInfo:
    """What ``render`` decided: the layer plan, the layers used, their defocus, the PSF stack."""

    plan: LayerPlan
    used_layers: np.ndarray
    defocus_D: np.ndarray
    pixel_arcmin: float
    psfs: PSFStack


def _layer_masks(vergence, v_k, spacing, soft: bool, first: float, n_layers: int):
    """Coverage α_k and cumulative coverage S_k (this layer and all farther) of layer centre v_k."""
    if n_layers == 1:
        one = jnp.ones_like(vergence)
        return one, one
    if soft:
        alpha = jnp.clip(1.0 - jnp.abs(vergence - v_k) / spacing, 0.0, 1.0)
        cumulative = jnp.clip(1.0 - (vergence - v_k) / spacing, 0.0, 1.0)
        return alpha, cumulative
    nearest = jnp.clip(jnp.rint((vergence - first) / spacing), 0, n_layers - 1)
    k = jnp.rint((v_k - first) / spacing)
    return (nearest == k).astype(vergence.dtype), (nearest <= k).astype(vergence.dtype)


@partial(jax.jit, static_argnames=("spacing", "soft", "first", "n_layers", "normalize", "fill_hidden", "fft_shape"))
def _composite(acc, image, vergence, layer_vergence, psfs, *, spacing, soft, first, n_layers, normalize,
               fill_hidden, fft_shape):
    """Blur and composite the given layers (far → near) over ``acc`` = (colour [H,W,C], alpha [H,W])."""
    h, w, c = image.shape
    size = psfs.shape[-1]
    pad = size // 2
    fh, fw = fft_shape

    def padded(x):  # [..., H, W] -> [..., fh, fw] with the image at offset (pad, pad)
        return jnp.pad(x, [(0, 0)] * (x.ndim - 2) + [(pad, fh - h - pad), (pad, fw - w - pad)])

    def kernel_fft(psf):
        k = jnp.zeros((fh, fw), psf.dtype).at[:size, :size].set(psf)
        return jnp.fft.rfft2(jnp.roll(k, (-pad, -pad), axis=(0, 1)))

    def step(carry, layer):
        acc_c, acc_a = carry
        v_k, psf = layer
        alpha, cumulative = _layer_masks(vergence, v_k, spacing, soft, first, n_layers)
        if fill_hidden:
            guess = pull_push_fill(acc_c, acc_a)
            covered_somewhere = jnp.max(acc_a) > 0
            hole = jnp.where(covered_somewhere, 1.0 - acc_a, 0.0)
            acc_c = acc_c + hole[..., None] * guess
            acc_a = acc_a + hole
        channels = [alpha[None] * jnp.moveaxis(image, -1, 0), alpha[None]]
        if normalize:
            channels.append(cumulative[None])
        stack = padded(jnp.concatenate(channels, axis=0))
        blurred = jnp.fft.irfft2(jnp.fft.rfft2(stack) * kernel_fft(psf)[None], s=(fh, fw))
        blurred = blurred[:, pad:pad + h, pad:pad + w]
        color, a = jnp.moveaxis(blurred[:c], 0, -1), blurred[c]
        if normalize:
            s = blurred[c + 1]
            inv = jnp.where(s > _EPS, 1.0 / jnp.where(s > _EPS, s, 1.0), 0.0)
            color, a = color * inv[..., None], a * inv
        color = jnp.maximum(color, 0.0)
        a = jnp.clip(a, 0.0, 1.0)
        return (color + (1.0 - a)[..., None] * acc_c, a + (1.0 - a) * acc_a), None

    (acc_c, acc_a), _ = jax.lax.scan(step, acc, (layer_vergence, psfs))
    return acc_c, acc_a


def _check_inputs(image, depth_m, fov_deg):
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3:
        raise ValueError(f"image must be H x W x C (linear light), got shape {img.shape}")
    if not np.all(np.isfinite(img)):
        raise ValueError("image has NaN/inf pixels")
    if np.any(img < 0):
        raise ValueError("image has negative values: pass linear light (decode sRGB with vrr_jax.io.srgb_to_linear)")
    d = np.asarray(depth_m)
    if d.shape != img.shape[:2]:
        raise ValueError(f"depth_m shape {d.shape} does not match the image's {img.shape[:2]}")
    if not (fov_deg > 0 and fov_deg < 180):
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    return img


def render_layers(
    image: ArrayLike,
    depth_m: ArrayLike,
    eye: Eye,
    *,
    fov_deg: float,
    focus_m: float = math.inf,
    psf_method: str = "histogram",
    layer_spacing_D: float | None = None,
    max_layers: int = MAX_LAYERS,
    soft_layers: bool = True,
    fill_hidden: bool = True,
    normalize: bool = True,
    n_rays: int | None = None,
    key: PRNGKeyArray | None = None,
    psf_size: int | None = None,
    pupil_diameter_mm: float | None = None,
    layer_chunk: int | None = None,
    progress: bool = False,
    **psf_options,
) -> tuple[Float[Array, "H W C"], RenderInfo]:
    """:func:`render` that also returns the :class:`RenderInfo` it used."""
    img = _check_inputs(image, depth_m, fov_deg)
    h, w, c = img.shape
    vergence = vergence_D(depth_m)  # checks NaN / non-positive depth
    pupil = eye.pupil_diameter_mm if pupil_diameter_mm is None else pupil_diameter_mm
    spacing = default_spacing_D(pupil) if layer_spacing_D is None else float(layer_spacing_D)
    plan = plan_layers(vergence, spacing_D=spacing, max_layers=max_layers)
    # Which layers does any pixel touch?
    idx = (vergence - plan.vergence_D[0]) / plan.spacing_D
    if soft_layers:
        touched = np.unique(np.concatenate([np.floor(idx).ravel(), np.ceil(idx).ravel()]))
    else:
        touched = np.unique(np.rint(idx).ravel())
    used = touched[(touched >= 0) & (touched < plan.n_layers)].astype(int)
    layer_v = plan.vergence_D[used]
    defocus = 1.0 / focus_m - layer_v
    pixel_arcmin = 60.0 * fov_deg / w
    key = jax.random.key(0) if key is None else key
    stack = psf_stack(eye, defocus, pixel_arcmin=pixel_arcmin, size=psf_size, method=psf_method, n_rays=n_rays,
                      key=key, pupil_diameter_mm=pupil_diameter_mm, frame="subject", **psf_options)
    size = stack.psfs.shape[-1]
    fft_shape = (fast_fft_size(h + size - 1), fast_fft_size(w + size - 1))
    dtype = jnp.result_type(float)
    image_j = jnp.asarray(img, dtype)
    vergence_j = jnp.asarray(vergence, dtype)
    acc = (jnp.zeros((h, w, c), dtype), jnp.zeros((h, w), dtype))
    chunk = len(used) if layer_chunk is None else max(1, int(layer_chunk))
    starts = range(0, len(used), chunk)
    if progress:
        from tqdm.auto import tqdm

        starts = tqdm(starts, desc="layers", unit="chunk")
    for s in starts:
        acc = _composite(acc, image_j, vergence_j, jnp.asarray(layer_v[s:s + chunk], dtype), stack.psfs[s:s + chunk],
                         spacing=float(plan.spacing_D), soft=bool(soft_layers), first=float(plan.vergence_D[0]),
                         n_layers=plan.n_layers, normalize=bool(normalize), fill_hidden=bool(fill_hidden),
                         fft_shape=fft_shape)
    return acc[0], RenderInfo(plan, used, defocus, pixel_arcmin, stack)


def render(image: ArrayLike, depth_m: ArrayLike, eye: Eye, *, fov_deg: float, focus_m: float = math.inf,
           psf_method: str = "histogram", layer_spacing_D: float | None = None, **options) -> Float[Array, "H W C"]:
    """Render ``image`` (linear, H×W×C) with depth ``depth_m`` (H×W, m) as seen by ``eye``.

    ``focus_m`` is where the eye is focused (accommodation 1/focus_m on top of its refraction);
    ``psf_method`` is ``"histogram"`` (fast), ``"splat"`` or ``"wave"`` (differentiable; wave adds
    diffraction). Options: ``layer_spacing_D`` (default θ/p), ``max_layers``, ``soft_layers``,
    ``fill_hidden``, ``normalize`` (the occlusion switches), ``n_rays``, ``key`` (default
    ``jax.random.key(0)``), ``psf_size``, ``pupil_diameter_mm``, ``layer_chunk`` (layers per
    compiled call: bounds memory for 4K frames), ``progress`` and any :func:`vrr_jax.psf.psf_stack`
    option. Returns the rendered linear image ``[H, W, C]``.
    """
    out, _ = render_layers(image, depth_m, eye, fov_deg=fov_deg, focus_m=focus_m, psf_method=psf_method,
                           layer_spacing_D=layer_spacing_D, **options)
    return out
