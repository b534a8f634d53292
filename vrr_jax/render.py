r"""Layered vision-realistic rendering: image + depth + eye → what that eye sees.

Pipeline (Barsky et al. 2003/2005, with the occlusion fixes measured in
``experiments/render_accuracy.py`` against :mod:`vrr_jax.reference`):

1. **Layers.** Pixels go to layers at the scene's own depths when it has few (a stack of planes),
   else at constant dioptric spacing ``ΔD`` (default θ/p) over the scene's actual vergence range
   (:mod:`vrr_jax.layers`, ``exact_depths``); layers no pixel touches are skipped.
   ``soft_layers`` splits each pixel between its two nearest layers (tent weights) — no seams.
2. **PSFs.** One depth PSF per layer, ``defocus_D = 1/focus_m − v_k``, in the *subject's* frame
   (:mod:`vrr_jax.psf`: the image shows the world as this person sees it).
3. **Blur.** Each layer's premultiplied colour ``α_k L_k``, coverage ``α_k`` and cumulative
   coverage ``S_k = Σ_{j farther or equal} α_j`` are convolved with ``h_k`` by ``jnp.fft.rfft2``
   on a zero-padded grid (no wrap-around) — on the layer's own window, its support padded by the
   PSF's reach, in a few shared size classes (:mod:`vrr_jax.crops`; ``crop_layers=False``: the
   whole frame, the same numbers to float32 rounding).
4. **Composite far → near.** With ``normalize`` (Ikoma et al. 2021, after Hasinoff & Kutulakos):
   ``Ĩ_k = h_k*(α_k L_k) / h_k*S_k``, ``ᾱ_k = h_k*α_k / h_k*S_k``; else ``Ĩ_k = h_k*(α_k L_k)``,
   ``ᾱ_k = h_k*α_k``. Then ``acc ← Ĩ_k + (1 − ᾱ_k) acc`` (on the layer's window: outside it
   ``Ĩ_k = ᾱ_k = 0``). With ``fill_hidden``, before layer k is laid on, the part of ``acc`` not
   yet covered — exactly the pixels whose content is nearer, i.e. the background hidden behind
   layers ``≥ k`` — is filled by pull-push from what is covered, so a blurred near edge reveals a
   plausible background instead of black. After that fill ``acc`` covers every pixel (its alpha
   is 1) and ``ᾱ + (1 − ᾱ)·1 = 1`` keeps it so, so the fill has work only before the second
   layer and runs there once.

``image`` is linear light ``[H, W, C]``; ``depth_m`` is ``[H, W]`` metres (``inf`` allowed); the
horizontal field of view ``fov_deg`` fixes square pixels of ``pixel_arcmin = 60 fov_deg / W``.
Everything after step 1 is pure JAX and jit-compiled, and differentiable in ``eye.zernike_um``
with ``psf_method="splat"`` or ``"wave"`` (give ``psf_size`` when differentiating).
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .crops import LayerCrops, fast_fft_size, fft_shape, full_frame_crops, layer_bits, plan_crops, side_code, support_boxes
from .eye import Eye
from .layers import LayerPlan, default_spacing_D, plan_layers, pull_push_fill, vergence_D
from .psf import PSFStack, dispatch_psf_stack, psf_stack
from .pupil import chromatic_defocus_D
from .settings import AUTO, MAX_LAYERS, RenderSettings
from .io import check_linear_image
from .units import ARCMIN_IN_MRAD, pixel_arcmin

__all__ = ["render", "render_layers", "render_planned", "plan_render", "check_scene", "tilt_for_image_shift",
           "LayerSetup", "RenderInfo", "layer_crops", "fast_fft_size", "fft_shape", "layer_bytes", "default_layer_chunk",
           "MAX_LAYERS", "LAYER_MEMORY_BUDGET_BYTES"]

_EPS = 1e-6
# Working memory one compiled layer chunk may use by default (the chunk size is chosen to fit it).
LAYER_MEMORY_BUDGET_BYTES = 1 << 30


def layer_bytes(h: int, w: int, c: int, psf_size: int, itemsize: int = 4) -> int:
    """Peak working memory of blurring one layer: its ``c + 2`` channels (colour, coverage, cumulative
    coverage) on the FFT buffer as real input, complex spectrum, product and real output (≈ 4 copies)."""
    fh, fw = fft_shape(h, w, psf_size)
    return 4 * (c + 2) * fh * fw * itemsize + 2 * fh * fw * itemsize  # + the kernel spectrum


def default_layer_chunk(h: int, w: int, c: int, psf_size: int, n_layers: int,
                        budget_bytes: int = LAYER_MEMORY_BUDGET_BYTES) -> int:
    """Layers per compiled call so one call's working set stays within ``budget_bytes``: all layers
    of a 1280×720 frame with small PSFs, 1–2 at a time for 4K."""
    return int(max(1, min(n_layers, budget_bytes // max(1, layer_bytes(h, w, c, psf_size)))))


@dataclasses.dataclass(frozen=True)
class RenderInfo:
    """What ``render`` decided: the layer plan, the layers used, their defocus, the PSF stack."""

    plan: LayerPlan
    used_layers: np.ndarray
    defocus_D: np.ndarray
    pixel_arcmin: float
    psfs: PSFStack
    auto: object | None = None  # what auto mode chose (a vrr_jax.auto.AutoChoice), if it was asked for
    settings: RenderSettings | None = None  # the concrete settings the render used (AUTO resolved)


def _layer_masks(vergence, v_k, below, above, soft: bool):
    """Coverage α_k and cumulative coverage S_k (this layer and all farther) of the layer at v_k whose
    farther / nearer neighbours are ``below`` / ``above`` diopters away (inf past the ends, so a lone
    layer covers everything)."""
    if soft:
        alpha = jnp.where(vergence <= v_k, jnp.clip(1.0 - (v_k - vergence) / below, 0.0, 1.0),
                          jnp.clip(1.0 - (vergence - v_k) / above, 0.0, 1.0))
        cumulative = jnp.clip(1.0 - (vergence - v_k) / above, 0.0, 1.0)
        return alpha, cumulative
    cumulative = (vergence < v_k + 0.5 * above).astype(vergence.dtype)
    return cumulative * (vergence >= v_k - 0.5 * below).astype(vergence.dtype), cumulative


def _composite_step(acc_c, acc_a, layer, c: int, normalize: bool):
    """``acc ← Ĩ + (1 − ᾱ) acc`` for one blurred layer (colour-first ``[C, h, w]`` windows)."""
    color, a = layer[:c], layer[c]
    if normalize:
        s = layer[c + 1]
        inv = jnp.where(s > _EPS, 1.0 / jnp.where(s > _EPS, s, 1.0), 0.0)
        color, a = color * inv[None], a * inv
    a = jnp.clip(a, 0.0, 1.0)
    return jnp.maximum(color, 0.0) + (1.0 - a)[None] * acc_c, a + (1.0 - a) * acc_a


# A class of layer blurs pairs channels into complex FFTs up to this many buffer pixels (layers × fh × fw);
# beyond, a real FFT per channel was faster on 2 CPU cores (11 whole 720p frames: 0.62 against 0.80 s).
PACK_MAX_BATCH_PIXELS = 6_000_000


def _channel_pairs(channels: int, colours: int) -> tuple[tuple[tuple[int, int], ...], tuple[int, ...]]:
    """Which channels share a complex FFT in :func:`_fft_blur`: colours with colours and the coverage
    channels (α, S) with each other — a pair's rounding scales with its larger member, so a faint
    colour should not ride with a coverage of 1 — and what is left over, paired if two, else alone."""
    groups = [list(range(colours)), list(range(colours, channels))]
    pairs, left = [], []
    for g in groups:
        pairs += [(g[i], g[i + 1]) for i in range(0, len(g) - 1, 2)]
        if len(g) % 2:
            left.append(g[-1])
    if len(left) == 2:
        pairs.append((left[0], left[1]))
        left = []
    return tuple(pairs), tuple(left)


def _fft_blur(stack, psfs, shape, colours: int | None = None):
    """``stack`` [n, ch, fh, fw] (zero past the window ``shape``) convolved with ``psfs`` [n, s, s]
    (centred) by FFT on the ``fh × fw`` buffer: no wrap-around onto the window.

    Two real channels ride one complex FFT: the kernel is real, so ``F⁻¹(F(a + ib)·K) = a⊛k + i b⊛k``
    (:func:`_channel_pairs`: the first ``colours`` channels pair among themselves, the rest among
    themselves; a channel left over takes the real FFT); the kernel's spectrum is computed once per
    call, pruned to its non-zero rows (:func:`_kernel_spectrum`). On 2 CPU cores the 720p ramp
    (11 layers × 5 channels on crops) renders ~20% faster this way than with a real FFT per channel,
    while a batch of many whole frames is slower: past ``PACK_MAX_BATCH_PIXELS`` each channel takes
    its own real FFT (BENCHMARKS)."""
    n, ch, fh, fw = stack.shape
    if n * fh * fw > PACK_MAX_BATCH_PIXELS:  # a large batch: a real FFT per channel is faster (BENCHMARKS)
        k_half = _kernel_spectrum(psfs, fh, fw, half=True)
        return jnp.fft.irfft2(jnp.fft.rfft2(stack) * k_half[:, None], s=(fh, fw))[..., :shape[0], :shape[1]]
    pairs, singles = _channel_pairs(ch, ch if colours is None else colours)
    channel = {}  # channel index -> its blurred buffer [n, 1, fh, fw]
    spectrum = _kernel_spectrum(psfs, fh, fw, half=not pairs)  # the full one where channels pair
    k_half = spectrum[:, :, :fw // 2 + 1]
    if pairs:
        first, second = [p[0] for p in pairs], [p[1] for p in pairs]
        z = stack[:, np.array(first)] + 1j * stack[:, np.array(second)]
        blurred = jnp.fft.ifft2(jnp.fft.fft2(z) * spectrum[:, None])
        for i, (a, b) in enumerate(pairs):
            channel[a], channel[b] = blurred.real[:, i:i + 1], blurred.imag[:, i:i + 1]
    if singles:
        alone = jnp.fft.irfft2(jnp.fft.rfft2(stack[:, np.array(singles)]) * k_half[:, None], s=(fh, fw))
        for i, k in enumerate(singles):
            channel[k] = alone[:, i:i + 1]
    return jnp.concatenate([channel[k] for k in range(ch)], axis=1)[..., :shape[0], :shape[1]]


def _kernel_spectrum(psfs, fh: int, fw: int, *, half: bool):
    """The DFT on an ``fh × fw`` buffer of each centred ``[n, s, s]`` kernel, its centre moved to the
    origin (``roll`` by ``−s // 2``): ``[n, fh, fw // 2 + 1]`` (``half``, the real FFT's half) or the
    full ``[n, fh, fw]``. Pruned: the kernel has only ``s`` non-zero rows, so the transform along
    the rows runs on those ``s`` rows (wrapped into the width) before they are wrapped into the
    height for the column transform — the zero rows cost nothing, and the full spectrum is
    computed directly instead of from the half by Hermitian symmetry."""
    size, pad = psfs.shape[-1], psfs.shape[-1] // 2

    def wrap(x, length, axis):  # index i of the centred kernel → (i − pad) mod length, zeros between
        gap = [(0, 0)] * x.ndim
        gap[axis] = (0, length - size)
        front, back = jnp.split(x, [pad], axis=axis)
        return jnp.concatenate([jnp.pad(back, gap), front], axis=axis)

    if size > min(fh, fw):
        raise ValueError(f"a {size}-pixel PSF does not fit an {fh} x {fw} FFT buffer")
    rows = wrap(psfs, fw, axis=2)
    rows = jnp.fft.rfft(rows, axis=2) if half else jnp.fft.fft(rows, axis=2)  # [n, s, fw'] along the width
    return jnp.fft.fft(wrap(rows, fh, axis=1), axis=1)


@partial(jax.jit, static_argnames=("classes", "shapes", "ffts", "soft", "normalize", "fill_before",
                                   "fill_downsample", "fill_levels"))
def _composite(acc, image, vergence, layer_vergence, layer_gaps, psfs, starts, valid, *, classes, shapes, ffts, soft,
               normalize, fill_before, fill_downsample, fill_levels):
    """Blur and composite the given layers (far → near) over ``acc`` = (colour [H,W,C], alpha [H,W]).

    ``layer_gaps`` [L, 2]: each layer's gaps to its farther and nearer neighbour (D); ``starts`` [L, 2]
    and ``valid`` [L, 4]: each layer's window (:class:`vrr_jax.crops.LayerCrops`, whose ``classes``,
    ``shapes`` and ``ffts`` are static); ``fill_before``: the index of the layer the hidden-background fill
    runs before (None: no fill in this call)."""
    c = image.shape[-1]
    image_c = jnp.moveaxis(image, -1, 0)

    # 1. Blur each size class's layers at once on their windows (one batched FFT per class; the
    #    blurred layers do not depend on acc). A window of h × w pixels (inside the frame) is the
    #    corner of its FFT buffer, zero past h × w; the buffer (``ffts``) is long enough that the
    #    circular convolution cannot wrap onto the output window (vrr_jax.crops).
    blurred = []  # each class's blurred layers [n, ch, wh, ww], in its members' order
    for members, (wh, ww), (fh, fw) in zip(classes, shapes, ffts):
        idx = np.asarray(members)
        st = starts[idx]
        img_w = jax.vmap(lambda o: jax.lax.dynamic_slice(image_c, (jnp.zeros_like(o[0]), o[0], o[1]), (c, wh, ww)))(st)
        v_w = jax.vmap(lambda o: jax.lax.dynamic_slice(vergence, (o[0], o[1]), (wh, ww)))(st)
        alpha, cumulative = jax.vmap(lambda v, v_k, g: _layer_masks(v, v_k, g[0], g[1], soft))(
            v_w, layer_vergence[idx], layer_gaps[idx])
        channels = [alpha[:, None] * img_w, alpha[:, None]]
        if normalize:
            channels.append(cumulative[:, None])
        stack = jnp.concatenate(channels, axis=1)  # [n, ch, wh, ww], zero-padded to the buffer [n, ch, fh, fw]
        stack = jnp.pad(stack, ((0, 0), (0, 0), (0, fh - wh), (0, fw - ww)))
        blurred.append(_fft_blur(stack, psfs[idx], (wh, ww), colours=c))

    # 2. Composite far → near on each layer's window (elsewhere the layer leaves acc unchanged);
    #    outside its output window a layer's blur is 0 (and its S there is incomplete): masked.
    #    A run of consecutive layers of one class is one lax.scan (one copy of the step in the
    #    compiled program, not one per layer: a 24-layer fit's solve compiled in 18 s unrolled) over a
    #    slice of that class's blurred layers (consecutive members: no copy into a new stack).
    acc = (jnp.moveaxis(acc[0], -1, 0), acc[1])
    class_of, place = [None] * psfs.shape[0], [None] * psfs.shape[0]
    for ci, members in enumerate(classes):
        for i, k in enumerate(members):
            class_of[k], place[k] = ci, i
    for a, b in _runs_of_one_class(class_of, fill_before):
        if a == fill_before:
            acc = _fill(*acc, fill_downsample, fill_levels)
        ci, first = class_of[a], place[a]
        step = partial(_composite_window, shape=shapes[ci], c=c, normalize=normalize)
        acc, _ = jax.lax.scan(lambda carry, xs: (step(carry, *xs), None), acc,
                              (blurred[ci][first:first + b - a], starts[a:b], valid[a:b]))
    return jnp.moveaxis(acc[0], 0, -1), acc[1]


def _runs_of_one_class(class_of, split_at) -> list[tuple[int, int]]:
    """``[(a, b), …]``: the layers 0 … L−1 cut into runs of consecutive layers of one label
    (``class_of[k]``: layer k's size class), with a cut also before ``split_at`` (where the fill runs;
    None: nowhere)."""
    runs, a = [], 0
    for k in range(1, len(class_of) + 1):
        if k == len(class_of) or class_of[k] != class_of[a] or k == split_at:
            runs.append((a, k))
            a = k
    return runs


def _composite_window(acc, layer, start, box, *, shape, c: int, normalize: bool):
    """One blurred layer ``[ch, wh, ww]`` composited over ``acc`` on its window at ``start`` (row,
    column), the layer zeroed outside its valid ``box`` (row0, row1, col0, col1) within the window."""
    acc_c, acc_a = acc
    wh, ww = shape
    y0, x0 = start[0], start[1]
    zero = jnp.zeros_like(y0)
    rows, cols = jnp.arange(wh)[:, None], jnp.arange(ww)[None, :]
    inside = (rows >= box[0]) & (rows < box[1]) & (cols >= box[2]) & (cols < box[3])
    layer = jnp.where(inside[None], layer, 0.0)
    win_c = jax.lax.dynamic_slice(acc_c, (zero, y0, x0), (c, wh, ww))
    win_a = jax.lax.dynamic_slice(acc_a, (y0, x0), (wh, ww))
    win_c, win_a = _composite_step(win_c, win_a, layer, c, normalize)
    return (jax.lax.dynamic_update_slice(acc_c, win_c, (zero, y0, x0)),
            jax.lax.dynamic_update_slice(acc_a, win_a, (y0, x0)))


def _upsample_axis(x, f: int, axis: int):
    """Linear interpolation by an integer factor with half-pixel centres (edges clamped)."""
    x = jnp.moveaxis(x, axis, 0)
    prev = jnp.concatenate([x[:1], x[:-1]], axis=0)
    nxt = jnp.concatenate([x[1:], x[-1:]], axis=0)
    phases = []
    for p in range(f):
        o = (p + 0.5) / f - 0.5
        phases.append((1 + o) * x - o * prev if o < 0 else (1 - o) * x + o * nxt)
    out = jnp.stack(phases, axis=1).reshape((x.shape[0] * f,) + x.shape[1:])
    return jnp.moveaxis(out, 0, axis)


def upsample(x, f: int, axes=(0, 1)):
    """``f``-times bilinear upsampling (the inverse grid of an f×f block mean)."""
    for axis in axes:
        x = _upsample_axis(x, f, axis)
    return x


def _fill(acc_c, acc_a, downsample: int, levels: int):
    """Fill what ``acc`` (colour-first ``[C, H, W]``) does not cover yet — the background hidden
    behind nearer layers — by pull-push.

    The guess only shows through blurred edges, so it is computed on a ``downsample``-times coarser
    grid with ``levels`` pyramid levels (reach: 2^levels coarse pixels, about the blur radius).
    """
    c, h, w = acc_c.shape
    f = downsample
    hh, ww = -(-h // f) * f, -(-w // f) * f
    pc = jnp.pad(acc_c, ((0, 0), (0, hh - h), (0, ww - w)))
    pa = jnp.pad(acc_a, ((0, hh - h), (0, ww - w)))
    small_c = pc.reshape(c, hh // f, f, ww // f, f).mean(axis=(2, 4))
    small_a = pa.reshape(hh // f, f, ww // f, f).mean(axis=(1, 3))
    guess = jnp.moveaxis(pull_push_fill(jnp.moveaxis(small_c, 0, -1), small_a, levels), -1, 0)
    if f > 1:
        guess = upsample(guess, f, axes=(1, 2))
    hole = jnp.where(jnp.max(acc_a) > 0, 1.0 - acc_a, 0.0)
    return acc_c + hole[None] * guess[:, :h, :w], acc_a + hole


def check_scene(image, depth_m, fov_deg) -> np.ndarray:
    """The image as float [H, W, C] linear light, checked against its depth map and field of view."""
    img = np.asarray(image)
    if not np.issubdtype(img.dtype, np.floating):
        raise ValueError(f"image has dtype {img.dtype}: pass linear light as floats (an 8/16-bit image is sRGB-encoded "
                         f"counts; decode it with vrr_jax.io.read_image or srgb_to_linear(image / 255))")
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3:
        raise ValueError(f"image must be H x W x C (linear light), got shape {img.shape}")
    check_linear_image(img)
    d = np.asarray(depth_m)
    if d.shape != img.shape[:2]:
        raise ValueError(f"depth_m shape {d.shape} does not match the image's {img.shape[:2]}")
    if not (fov_deg > 0 and fov_deg < 180):
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    return img


@dataclasses.dataclass(frozen=True)
class LayerSetup:
    """The concrete (NumPy) part of a render: which layers exist and where they focus.

    Built once per scene by :func:`plan_render`; :func:`render_planned` then runs with the image
    and vergence as (possibly traced) arrays — inside ``jax.jit``, ``jax.grad`` or ``jax.vmap``
    over eyes, with nothing recompiled between calls of the same shapes (prepare once, apply many).
    The layers used and their support boxes (``support_px``, where each layer is blurred) come from
    the planning depth map: pass :func:`render_planned` that scene's vergence, not another's.
    """

    plan: LayerPlan
    used_layers: np.ndarray
    layer_vergence_D: np.ndarray
    defocus_D: np.ndarray
    pixel_arcmin: float
    soft_layers: bool
    support_px: np.ndarray  # [L, 4] each used layer's support box (row0, row1, col0, col1), vrr_jax.crops
    frame_hw: tuple[int, int]


def layer_crops(setup: LayerSetup, psf_size: int, settings: RenderSettings) -> LayerCrops:
    """The windows the layers of ``setup`` are blurred on (:mod:`vrr_jax.crops`): each layer's
    support padded by the PSF's reach in ``settings.size_classes`` shared shapes, or the whole frame
    for every layer without ``settings.crop_layers``."""
    if not settings.crop_layers:
        return full_frame_crops(len(setup.used_layers), setup.frame_hw, psf_size)
    return plan_crops(setup.support_px, setup.frame_hw, psf_size, settings.size_classes)


def plan_render(depth_m: ArrayLike, *, fov_deg: float, width_px: int, pupil_diameter_mm: float,
                focus_m: float = math.inf, settings: RenderSettings | None = None, **changes) -> LayerSetup:
    """Layers over the vergences present in ``depth_m`` (:func:`vrr_jax.layers.plan_layers`): at the
    scene's own depths when it has few (``settings.exact_depths``), else at constant dioptric spacing
    ``settings.layer_spacing_D`` (default θ/p) — at most ``settings.max_layers``."""
    s = RenderSettings.of(settings, **changes)
    return _plan_vergence(vergence_D(depth_m), fov_deg, width_px, pupil_diameter_mm, focus_m, s)  # checks the depth


def _plan_vergence(vergence: np.ndarray, fov_deg: float, width_px: int, pupil_diameter_mm: float, focus_m: float,
                   s: RenderSettings) -> LayerSetup:
    """:func:`plan_render` of a checked vergence map (D)."""
    return _setup_on_grid(_layer_grid(vergence, pupil_diameter_mm, focus_m, s), vergence, fov_deg, width_px, focus_m, s)


def _layer_grid(vergence: np.ndarray, pupil_diameter_mm: float, focus_m: float, s: RenderSettings) -> LayerPlan:
    """The layer grid of :func:`plan_render` (its arguments checked)."""
    if s.layer_spacing_D is AUTO:
        raise ValueError("plan_render needs a concrete layer_spacing_D; 'auto' is chosen by render / render_layers")
    if not (pupil_diameter_mm > 0 and math.isfinite(pupil_diameter_mm)):
        raise ValueError(f"pupil_diameter_mm must be a positive number, got {pupil_diameter_mm}")
    if not (focus_m > 0):  # inf (optical infinity) is allowed; 0, negative and NaN are not distances
        raise ValueError(f"focus_m must be a positive distance in metres (inf for optical infinity), got {focus_m}")
    spacing = default_spacing_D(pupil_diameter_mm) if s.layer_spacing_D is None else s.layer_spacing_D
    return plan_layers(vergence, spacing_D=spacing, max_layers=s.max_layers, exact_depths=s.exact_depths)


def _used_code(t: np.ndarray, soft: bool) -> np.ndarray:
    """Which of its two layers a pixel uses (:func:`vrr_jax.crops.side_code`), from the nearer one's
    weight ``t``: a weight above float32 rounding (soft layers), or the nearest layer (hard)."""
    return side_code(t < 1 - 1e-6, t > 1e-6) if soft else side_code(t < 0.5, t >= 0.5)


def _used_layers(plan: LayerPlan, vergence: np.ndarray, soft: bool) -> tuple[np.ndarray, tuple]:
    """The layers some pixel of ``vergence`` uses (:func:`_used_code`), and the pixels' weights."""
    lo, hi, t = plan.weights(vergence, True)
    return np.flatnonzero(layer_bits(lo, _used_code(t, soft), plan.n_layers)[0].any(axis=1)), (lo, hi, t)


def _every_layer_used(plan: LayerPlan, vergence: np.ndarray, soft: bool, samples: int = 1 << 15) -> bool:
    """True when a strided sample of about ``samples`` pixels already uses every layer of ``plan`` — so
    the whole map does (the rule is per pixel) and the PSFs can be queued before the full plan."""
    step = max(1, int(math.sqrt(vergence.size / samples)))
    return len(_used_layers(plan, vergence[::step, ::step], soft)[0]) == plan.n_layers


def _setup_on_grid(plan: LayerPlan, vergence: np.ndarray, fov_deg: float, width_px: int, focus_m: float,
                   s: RenderSettings) -> LayerSetup:
    """The :class:`LayerSetup` of a layer grid: which layers any pixel uses, and where (their boxes)."""
    used, (lo, hi, t) = _used_layers(plan, vergence, s.soft_layers)
    layer_v = plan.vergence_D[used]
    boxes = support_boxes(lo, hi, t, plan.n_layers, s.soft_layers)[used]
    return LayerSetup(plan, used, layer_v, 1.0 / focus_m - layer_v, pixel_arcmin(fov_deg, width_px), s.soft_layers,
                      boxes, tuple(int(n) for n in vergence.shape))


def render_planned(image: Float[Array, "H W C"], vergence_D: Float[Array, "H W"], eye: Eye, setup: LayerSetup, *,
                   settings: RenderSettings | None = None, key: PRNGKeyArray | None = None,
                   pupil_diameter_mm: float | None = None, progress: bool = False, check_inputs: bool = True,
                   **changes) -> tuple[Float[Array, "H W C"], PSFStack]:
    """Steps 2–4 of the pipeline for a planned scene; traceable (give ``psf_size`` under jit).

    With ``settings.channel_wavelengths_nm`` each channel is rendered on its own with its own PSFs
    (the eye's longitudinal chromatic aberration added to every layer's defocus; wave optics also
    diffracts at the channel's wavelength); the PSF stack returned is then the channel nearest the
    eye's measurement wavelength.

    ``check_inputs`` (default on) checks the inputs as :func:`render` does — an H×W×C image of the
    planned shape, finite and non-negative, a finite vergence map of that shape and finite Zernike
    coefficients — on the host for concrete arrays, and under ``jax.jit`` / ``grad`` / ``vmap``
    through ``eqx.error_if`` (the call raises instead of returning NaN). A solver that handles its
    own trial points (the fitter) switches it off."""
    s = RenderSettings.of(settings, **changes)
    if check_inputs:
        image, vergence_D, eye = _checked_planned_inputs(image, vergence_D, eye, setup)
    return _render_planned(image, vergence_D, eye, setup, s, jax.random.key(0) if key is None else key,
                           pupil_diameter_mm, progress)


def _checked_planned_inputs(image, vergence_D, eye: Eye, setup: LayerSetup):
    """:func:`render_planned`'s inputs, checked: shapes always; values on the host when concrete, else
    by ``eqx.error_if`` inside the traced program."""
    shape = tuple(int(n) for n in setup.frame_hw)
    if jnp.ndim(image) != 3 or tuple(jnp.shape(image)[:2]) != shape:
        raise ValueError(f"image must be H x W x C of the planned {shape[0]} x {shape[1]}, got shape "
                         f"{jnp.shape(image)}")
    if tuple(jnp.shape(vergence_D)) != shape:
        raise ValueError(f"vergence_D must be the planned {shape}, got shape {jnp.shape(vergence_D)}")
    traced = any(isinstance(x, jax.core.Tracer) for x in (image, vergence_D, eye.zernike_um))
    if not traced:
        check_linear_image(np.asarray(image))
        if not np.all(np.isfinite(np.asarray(vergence_D))):
            raise ValueError("vergence_D has NaN/inf pixels (a depth of 0 m?)")
        return image, vergence_D, eye  # the Eye checks its own coefficients when built
    image = eqx.error_if(image, ~jnp.all(jnp.isfinite(image)), "render_planned: the image has NaN/inf pixels")
    image = eqx.error_if(image, jnp.any(image < 0), "render_planned: the image has negative values (linear light)")
    vergence_D = eqx.error_if(vergence_D, ~jnp.all(jnp.isfinite(vergence_D)), "render_planned: vergence_D has NaN/inf")
    z = eqx.error_if(eye.zernike_um, ~jnp.all(jnp.isfinite(eye.zernike_um)),
                     "render_planned: the eye's Zernike coefficients hold NaN/inf")
    return image, vergence_D, eye.with_zernike(z)


def _render_planned(image, vergence_D, eye: Eye, setup: LayerSetup, s: RenderSettings, key: PRNGKeyArray,
                    pupil_diameter_mm: float | None, progress: bool, queued=None):
    """:func:`render_planned` with its settings resolved; ``queued``: the ``(stack, report)`` of
    :func:`vrr_jax.psf.dispatch_psf_stack` for ``setup.defocus_D``, already queued (or None)."""
    dtype = jnp.result_type(float)
    psf_args = dict(pixel_arcmin=setup.pixel_arcmin, key=key, pupil_diameter_mm=pupil_diameter_mm, frame="subject")
    lams = s.channel_wavelengths_nm
    if lams is None:
        # The PSFs are queued first and checked last: the host converts the image and plans the windows
        # while they are computed.
        stack, report = queued or dispatch_psf_stack(eye, setup.defocus_D, settings=s.psf, **psf_args)
        out = _composite_layers(jnp.asarray(image, dtype), jnp.asarray(vergence_D, dtype), stack.psfs, setup, s,
                                progress)
        report()
        return out, stack
    image_j = jnp.asarray(image, dtype)
    vergence_j = jnp.asarray(vergence_D, dtype)
    if len(lams) != image.shape[-1]:
        raise ValueError(f"channel_wavelengths_nm has {len(lams)} wavelengths for an image of {image.shape[-1]} "
                         f"channels: give one per channel")
    channels, stacks = [], []
    tca = s.channel_tca_arcmin
    for ch, lam in enumerate(lams):
        eye_ch = eye if tca is None else eye.with_zernike(
            tilt_for_image_shift(eye.zernike_um, tca[2 * ch], tca[2 * ch + 1], eye.pupil_diameter_mm))
        if s.psf.method == "wave":  # diffraction at λ, and its chromatic defocus (psf_stack adds it)
            stack = psf_stack(eye_ch, setup.defocus_D, settings=s.psf.replace(wavelengths_nm=(lam,)), **psf_args)
        else:
            lca = float(chromatic_defocus_D(lam, float(eye.wavelength_nm)))
            stack = psf_stack(eye_ch, np.asarray(setup.defocus_D) + lca, settings=s.psf, **psf_args)
        channels.append(_composite_layers(image_j[..., ch:ch + 1], vergence_j, stack.psfs, setup, s, progress))
        stacks.append(stack)
    nearest = int(np.argmin([abs(lam - float(eye.wavelength_nm)) for lam in lams]))
    return jnp.concatenate(channels, axis=-1), stacks[nearest]


def tilt_for_image_shift(zernike_um, right_arcmin: float, up_arcmin: float, pupil_diameter_mm: float):
    """``zernike_um`` with the tilt (OSA j = 1, 2) that moves the rendered image ``right_arcmin`` to the
    right and ``up_arcmin`` up (rows grow downward). A tilt ``c`` µm of ``Z(1,1) = 2ρ cos θ`` (or
    ``Z(1,−1) = 2ρ sin θ``) has the slope ``2c / r`` mrad over a pupil of radius ``r`` mm, and moves the
    PSF that far toward the pupil's +x (+y) (:mod:`vrr_jax.psf`, "Rays"). The renderer draws the
    subject's frame, where the pupil's +x (the examiner's right) is the image's *left*, and +y is up:
    so a shift to the right is a negative c(1,1), a shift up a positive c(1,−1) (tested)."""
    z = jnp.asarray(zernike_um)
    if z.shape[-1] < 3:
        z = jnp.pad(z, (0, 3 - z.shape[-1]))
    per_arcmin = ARCMIN_IN_MRAD * (pupil_diameter_mm / 2) / 2  # µm of tilt per arcmin of image shift
    return z.at[2].add(-right_arcmin * per_arcmin).at[1].add(up_arcmin * per_arcmin)


def _composite_layers(image_j, vergence_j, psfs, setup: LayerSetup, s: RenderSettings, progress: bool):
    """Steps 3–4 for every layer of ``setup`` with ``psfs`` [L, size, size]: blur on the layers' windows,
    composite far → near in compiled chunks; returns the colour [H, W, C]."""
    h, w, c = image_j.shape
    dtype = image_j.dtype
    acc = (jnp.zeros((h, w, c), dtype), jnp.zeros((h, w), dtype))
    n_used = len(setup.used_layers)
    size = int(psfs.shape[-1])
    crops = layer_crops(setup, size, s)
    wh, ww = max(crops.shapes, key=lambda hw: hw[0] * hw[1], default=(h, w))
    chunk = s.layer_chunk or default_layer_chunk(wh, ww, c, size, n_used)  # layers per compiled call
    runs = [(a, min(a + chunk, n_used)) for a in range(0, n_used, chunk)]
    if progress:
        from tqdm.auto import tqdm

        runs = tqdm(runs, desc="layers", unit="chunk")
    fill_levels = max(1, int(math.ceil(math.log2(max(2.0, size / s.fill_downsample)))) + 1)
    below, above = setup.plan.gaps_D()
    gaps = np.stack([below, above], axis=-1)[setup.used_layers]
    # The fill runs once, before the second layer: it covers every pixel the farthest layer left
    # uncovered (acc's alpha becomes 1), and each layer then keeps alpha at 1 — a fill before any
    # later layer would add nothing (module docstring).
    fill_at = 1 if s.fill_hidden and n_used > 1 else None
    for a, b in runs:
        part = crops.restricted(a, b)
        acc = _composite(acc, image_j, vergence_j, jnp.asarray(setup.layer_vergence_D[a:b], dtype),
                         jnp.asarray(gaps[a:b], dtype), psfs[a:b], jnp.asarray(part.starts, jnp.int32),
                         jnp.asarray(part.valid, jnp.int32), classes=part.classes, shapes=part.shapes, ffts=part.ffts,
                         soft=setup.soft_layers, normalize=s.normalize,
                         fill_before=fill_at - a if fill_at is not None and a <= fill_at < b else None,
                         fill_downsample=s.fill_downsample, fill_levels=fill_levels)
    return acc[0]


def render_layers(image: ArrayLike, depth_m: ArrayLike, eye: Eye, *, fov_deg: float, focus_m: float = math.inf,
                  settings: RenderSettings | None = None, key: PRNGKeyArray | None = None,
                  pupil_diameter_mm: float | None = None, progress: bool = False,
                  **changes) -> tuple[Float[Array, "H W C"], RenderInfo]:
    """:func:`render` that also returns the :class:`RenderInfo` it used (the concrete settings included)."""
    s = RenderSettings.of(settings, **changes)
    img = check_scene(image, depth_m, fov_deg)
    pupil = eye.pupil_diameter_mm if pupil_diameter_mm is None else pupil_diameter_mm
    auto = None
    if s.uses_auto:
        from .auto import choose_settings

        auto = choose_settings(eye if pupil == eye.pupil_diameter_mm else eye.with_pupil(pupil), depth_m,
                               fov_deg=fov_deg, width_px=img.shape[1], focus_m=focus_m, settings=s, image=img,
                               key=key)
        s = auto.settings
    vergence = vergence_D(depth_m)
    key = jax.random.key(0) if key is None else key
    plan = _layer_grid(vergence, pupil, focus_m, s)
    queued = None
    if s.channel_wavelengths_nm is None and _every_layer_used(plan, vergence, s.soft_layers):
        # Every layer is used: their PSFs are queued now, and computed while the host plans the windows.
        queued = dispatch_psf_stack(eye, 1.0 / focus_m - plan.vergence_D, settings=s.psf, key=key, frame="subject",
                                    pixel_arcmin=pixel_arcmin(fov_deg, img.shape[1]),
                                    pupil_diameter_mm=pupil_diameter_mm)
    setup = _setup_on_grid(plan, vergence, fov_deg, img.shape[1], focus_m, s)
    if isinstance(eye.zernike_um, jax.core.Tracer):  # under jit / grad: a NaN coefficient raises, not NaN pixels
        eye = eye.with_zernike(eqx.error_if(eye.zernike_um, ~jnp.all(jnp.isfinite(eye.zernike_um)),
                                            "render: the eye's Zernike coefficients hold NaN/inf"))
    out, stack = _render_planned(img, vergence, eye, setup, s, key, pupil_diameter_mm, progress, queued)
    return out, RenderInfo(setup.plan, setup.used_layers, setup.defocus_D, setup.pixel_arcmin, stack, auto, s)


def render(image: ArrayLike, depth_m: ArrayLike, eye: Eye, *, fov_deg: float, focus_m: float = math.inf,
           settings: RenderSettings | None = None, key: PRNGKeyArray | None = None,
           pupil_diameter_mm: float | None = None, progress: bool = False, **changes) -> Float[Array, "H W C"]:
    """Render ``image`` (linear, H×W×C) with depth ``depth_m`` (H×W, m) as seen by ``eye``.

    ``focus_m`` is where the eye is focused (accommodation 1/focus_m on top of its refraction;
    :func:`vrr_jax.accommodation.focus_for` gives it for a target distance, within the eye's far
    point, amplitude and lag);
    ``pupil_diameter_mm`` (default the eye's) may be smaller than measured. How: ``settings``, a
    :class:`~vrr_jax.settings.RenderSettings` (every knob and its default, documented there), or its
    flat names as keywords — ``psf_method`` (``"histogram"`` fast, ``"splat"`` / ``"wave"``
    differentiable, wave with diffraction), ``n_rays``, ``layer_spacing_D`` (default θ/p),
    ``max_layers``, ``soft_layers``, ``exact_depths``, ``fill_hidden``, ``normalize``, ``psf_size``,
    ``layer_chunk`` (layers per compiled call; default :func:`default_layer_chunk`, within
    ``LAYER_MEMORY_BUDGET_BYTES``), ``tolerance`` … A misspelt name fails here, with a suggestion.
    ``psf_method``, ``n_rays`` and ``layer_spacing_D`` may be ``AUTO`` (or ``"auto"``):
    :mod:`vrr_jax.auto` then picks the cheapest values meeting ``tolerance`` (RMS error relative to
    the image contrast) and :func:`render_layers` reports them in ``info.auto``. ``key`` (default
    ``jax.random.key(0)``) seeds the PSF rays. Returns the rendered linear image ``[H, W, C]``.
    """
    out, _ = render_layers(image, depth_m, eye, fov_deg=fov_deg, focus_m=focus_m, settings=settings, key=key,
                           pupil_diameter_mm=pupil_diameter_mm, progress=progress, **changes)
    return out
