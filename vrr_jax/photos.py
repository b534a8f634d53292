r"""Honest test photos for inverse fitting: made by a model other than the one that fits them.

A fit's accuracy or coverage is only worth claiming on data that the fitting model did not make
(no "inverse crime"). :func:`simulate_photo` makes such a photo of a
:class:`~vrr_jax.reference.LayeredScene`:

1. **Optics with true hidden surfaces** (:func:`render_truth`) — with diffraction
   (``optics="wave"``, the default): each true plane, the background behind an occluder included,
   blurred by its wave-optics PSF and composited with its blurred coverage; or geometric with exact
   occlusion (``optics="rays"``): :func:`vrr_jax.reference.render_reference`, every pupil ray sees
   the planes front to back. Either way what lies behind an occluder is the plane's real content,
   not a guess from an image + depth map.
2. **A scene larger than the frame** — the scene is rendered with ``margin_px`` of extra scene on
   every side and the photo is the centre crop, so light from beyond the frame enters it as in a
   real photo. The sharp image the fit is given is either the same crop (``sharp`` / ``depth_m``)
   or the whole larger scene (``sharp_wide`` / ``depth_wide``: a known target bigger than the
   photo).
3. **Registration, exposure** — a sub-pixel shift (``shift_px``, Fourier), ``gain`` and ``offset``.
4. **Sensor noise** — Poisson photon noise at ``photons`` per unit linear intensity plus Gaussian
   read noise ``read_noise`` (in the same photon units), returned in linear units; or Gaussian
   ``noise_sigma`` (linear) alone when ``photons`` is None.
5. **Encoding** — ``bits`` = 8 or 16: sRGB-encoded, rounded and decoded, as a PNG/TIFF would be
   (``None`` keeps floats).

The fitting model differs from this one in every respect the issue list names: compositing of
layers (vs exact occlusion), what lies behind occluders, the frame border, the noise law and the
quantisation, and (``optics="wave"``) diffraction.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from .eye import Eye
from .io import linear_to_srgb, srgb_to_linear
from .reference import render_reference
from .scenes import LayeredScene

__all__ = ["TestPhoto", "simulate_photo", "render_truth", "add_gaussian_noise", "PHOTO_RAYS"]

# Pupil rays of the truth. The reference's own default (enough that neighbouring rays move a plane
# by ≤ ½ pixel, ~10³ rays) blurs smoothly but samples the aberrations coarsely; a fit then finds
# the sampled PSF, not the eye's. Measured (noise-free photo, 128², 5 mm, n_max 4): fit error
# 0.019 µm RMS with 1024 rays, 0.0019 with 16 384, 0.0018 with 65 536.
PHOTO_RAYS = 128 * 128


@dataclasses.dataclass(frozen=True)
class TestPhoto:
    """A simulated photo and what the fit may know about the scene (all linear light)."""

    observed: np.ndarray  # [H, W, 3] the photo (noise, encoding)
    clean: np.ndarray  # [H, W, 3] the exact render before shift, exposure, noise and encoding
    sharp: np.ndarray  # [H, W, 3] the all-in-focus scene, cropped like the photo
    depth_m: np.ndarray  # [H, W]
    sharp_wide: np.ndarray  # [H + 2m, W + 2m, 3] the whole scene (the photo is its centre crop)
    depth_wide: np.ndarray
    fov_deg: float  # of ``sharp`` (the photo's frame)
    fov_wide_deg: float  # of ``sharp_wide``
    margin_px: int
    noise_sigma: float  # RMS of the noise added (linear units), for reference


def add_gaussian_noise(clean, sigma: float, *, seed: int) -> np.ndarray:
    """``clean + sigma · N(0, 1)`` per pixel (float64, NumPy generator seeded by ``seed``): the
    self-consistency "photo" of a model's own render (not an independent test photo — see
    :func:`simulate_photo` for that)."""
    clean = np.asarray(clean, np.float64)
    return clean + sigma * np.random.default_rng(seed).normal(size=clean.shape)


def render_truth(scene: LayeredScene, eye: Eye, *, focus_m: float, key: PRNGKeyArray, optics: str = "wave",
                 n_rays: int = PHOTO_RAYS) -> np.ndarray:
    """The noise-free image of the whole ``scene`` (linear, float64), before crop and exposure.

    ``optics="rays"``: :func:`vrr_jax.reference.render_reference` (exact occlusion, geometric).
    ``optics="wave"`` (default: a real photo has diffraction): diffraction truth — each plane, with its true hidden surface, is blurred by the
    wave-optics PSF of its own defocus (``psf_stack(method="wave")``, exact pixel integration,
    monochromatic at ``eye.wavelength_nm``) and the planes are composited front to back with their
    blurred coverage, ``Σ_k T_k h_k∗(α_k L_k)``, ``T_k = Π_{j nearer} (1 − h_j∗α_j)``: exact on
    every plane's interior, an approximation within the blur of an occluding edge (which fits leave
    out).
    """
    if optics == "rays":
        return np.asarray(render_reference(scene, eye, focus_m=focus_m, key=key, n_rays=n_rays), np.float64)
    if optics != "wave":
        raise ValueError(f"optics must be 'rays' or 'wave', got {optics!r}")
    from scipy.signal import fftconvolve

    from .psf import psf_stack

    defocus = 1.0 / focus_m - 1.0 / np.asarray(scene.depth_m, np.float64)
    psfs = np.asarray(psf_stack(eye, defocus, pixel_arcmin=scene.pixel_arcmin, method="wave", frame="subject",
                                on_clip="raise").psfs, np.float64)
    out = np.zeros(scene.shape + (3,))
    transmit = np.ones(scene.shape)
    for plane, h in zip(np.asarray(scene.rgba, np.float64), psfs):  # nearest first
        a = plane[..., 3]
        blurred = [fftconvolve(a * plane[..., ch], h, mode="same") for ch in range(3)]
        out += transmit[..., None] * np.stack(blurred, axis=-1)
        transmit *= np.clip(1.0 - fftconvolve(a, h, mode="same"), 0.0, 1.0)
    return np.clip(out, 0.0, None)


def simulate_photo(scene: LayeredScene, eye: Eye, *, focus_m: float, key: PRNGKeyArray, margin_px: int = 16,
                   optics: str = "wave", n_rays: int = PHOTO_RAYS, truth: np.ndarray | None = None,
                   shift_px=(0.0, 0.0), gain: float = 1.0, offset: float = 0.0, noise_sigma: float = 0.01,
                   photons: float | None = None, read_noise: float = 0.0, bits: int | None = 8) -> TestPhoto:
    """A photo of ``scene`` as ``eye`` focused at ``focus_m`` sees it (see the module docstring).

    ``scene`` is the *whole* scene; its centre crop, ``margin_px`` smaller on every side, is the
    photo. ``key`` seeds the pupil rays and the noise; ``optics`` and ``n_rays`` as in
    :func:`render_truth`. ``truth`` (the whole scene's :func:`render_truth`, computed once) lets many
    photos of one eye share the expensive optics.
    """
    m = int(margin_px)
    h, w = scene.shape
    if m < 0 or 2 * m >= min(h, w):
        raise ValueError(f"margin_px must be >= 0 and leave a photo inside the {h}x{w} scene, got {margin_px}")
    if bits not in (None, 8, 16):
        raise ValueError(f"bits must be 8, 16 or None, got {bits}")
    if photons is not None and not (photons > 0):
        raise ValueError(f"photons must be positive, got {photons}")
    ray_key, noise_key = jax.random.split(key)
    if truth is None:
        full = render_truth(scene, eye, focus_m=focus_m, key=ray_key, optics=optics, n_rays=n_rays)
    else:
        full = np.asarray(truth, np.float64)
        if full.shape != scene.shape + (3,):
            raise ValueError(f"truth {full.shape} is not a render of this {h}x{w} scene")
    crop = (slice(m, h - m), slice(m, w - m))
    image = full
    if any(s != 0 for s in shift_px):
        from .camera import fourier_shift

        dtype = jnp.result_type(float)
        image = np.asarray(fourier_shift(jnp.asarray(full, dtype), jnp.asarray(shift_px, dtype)), np.float64)
    image = gain * image[crop] + offset
    rng = np.random.default_rng(np.asarray(jax.random.key_data(noise_key), dtype=np.uint32).ravel())
    if photons is not None:
        counts = rng.poisson(np.clip(image, 0, None) * photons) + read_noise * rng.normal(size=image.shape)
        noisy = counts / photons
    else:
        noisy = image + noise_sigma * rng.normal(size=image.shape)
    if bits is not None:
        top = 2**bits - 1
        noisy = srgb_to_linear(np.round(linear_to_srgb(noisy) * top) / top)
    sharp_wide, depth_wide = scene.flatten()
    fov_wide = scene.fov_deg
    return TestPhoto(observed=np.asarray(noisy, np.float64), clean=full[crop], sharp=sharp_wide[crop],
                     depth_m=depth_wide[crop], sharp_wide=sharp_wide, depth_wide=depth_wide,
                     fov_deg=fov_wide * (w - 2 * m) / w, fov_wide_deg=fov_wide, margin_px=m,
                     noise_sigma=float(np.std(noisy - image)))
