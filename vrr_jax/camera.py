r"""The camera between the eye's image and a photo: registration, the pixel convention, the camera's
own blur, exposure. One module for the fit's forward model (:mod:`vrr_jax.inverse`) and the photo
simulator (:mod:`vrr_jax.photos`).

Which PSF maps the sharp image to the photo. Both are images of pixels. A sensor pixel integrates
light over its area ``A``: the photo is ``sample(A ∗ camera ∗ PSF ∗ scene)`` and a sharp image taken
by a camera (or rendered with pixel integration) is ``sample(A ∗ scene)``. Convolution commutes, so
``photo = sample(camera ∗ PSF ∗ (A ∗ scene))``: the kernel from sharp to photo is the eye's PSF
**sampled** (band-limited to the pixel grid), *not* integrated over the pixel again. Every PSF of
:mod:`vrr_jax.psf` is pixel-integrated (the histogram's bins; the wave PSF's exact pixel sinc on
its OTF), so its transfer function is ``OTF(f) · sinc(f_x) sinc(f_y)`` (f in cycles per pixel)
and convolving the sharp image with it blurs by one pixel twice: a 2 % loss of contrast at a
quarter of the sampling frequency, 36 % at Nyquist (``tests/test_camera.py`` shows it on a 4×
supersampled truth). ``sharp_pixels="integrated"`` (default) therefore divides that sinc out here;
``"point"`` keeps it — the right map when ``sharp`` holds point samples of the scene at the pixel
centres (a target rendered without pixel integration).

The camera's own blur (lens, anti-alias filter, demosaicing) is the same at every depth and acts
after the eye: a transfer function ``M(f)`` multiplying the image's spectrum. Fitted as a
Gaussian of variance ``v`` (px²), ``M = exp(−2π² v |f|²)`` — a nuisance parameter; its variance,
not its σ, is the parameter, so the model is smooth at ``v = 0`` and a slightly negative ``v`` (a
model a little blurrier than the photo) is representable — or given as a measured PSF or radial MTF
(:func:`measured_transfer`).

A sensor blurs once more after it samples: light and charge leak into the neighbouring pixels
(crosstalk), and demosaicing mixes them. That blur lives on the pixel grid: per axis the kernel
``[c/2, 1 − c, c/2]`` of variance ``c`` (px²), transfer ``1 − c (1 − cos 2π f)``, periodic in f with the
pixel pitch (:func:`crosstalk_transfer`). It shares the Gaussian's f² term and differs from f⁴ on,
so at the photo's pitch the two are nearly one parameter; with a sharp image finer than the photo
the fit tells them apart (``FitSettings.camera_crosstalk="fit"``, a second nuisance parameter, applied
on the photo's grid after the pixels integrate).

All of it is one Fourier filter on a mirrored-padded frame (:func:`apply_camera`): the shift's phase
ramp, the pixel correction, the blur, the measured transfer; then the photo's crop, gain, offset.
Frequencies are those of the padded frame, in cycles per sensor pixel; ``shift_px = (cols, rows)``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["SHIFT_PAD_PX", "SHARP_PIXELS", "fourier_shift", "apply_camera", "padded_shape", "measured_transfer",
           "pixel_transfer", "gaussian_transfer", "crosstalk_transfer", "integrate_pixels"]

SHIFT_PAD_PX = 16  # mirrored padding of the Fourier filter (its ringing then falls as 1/d², not 1/d)
SHARP_PIXELS = ("integrated", "point")


def padded_shape(shape, pad_px: int = SHIFT_PAD_PX) -> tuple[int, int]:
    """The frame's (rows, cols) after the mirrored padding of :func:`apply_camera`."""
    h, w = shape[:2]
    return h + 2 * min(int(pad_px), h), w + 2 * min(int(pad_px), w)


def _frequencies(hp: int, wp: int):
    """Row and column frequencies (cycles per pixel) of the rfft2 grid of an ``hp × wp`` frame."""
    return jnp.fft.fftfreq(hp)[:, None], jnp.fft.rfftfreq(wp)[None, :]


def pixel_transfer(fy, fx):
    """Transfer function of one pixel's box: ``sinc(f_x) sinc(f_y)`` (≥ 2/π up to Nyquist)."""
    return jnp.sinc(fx) * jnp.sinc(fy)


def gaussian_transfer(fy, fx, variance_px2):
    """Transfer function of a Gaussian blur of variance ``variance_px2`` (px²) per axis."""
    return jnp.exp(-2.0 * jnp.pi**2 * variance_px2 * (fx**2 + fy**2))


def crosstalk_transfer(fy, fx, variance_px2):
    """Transfer function of the sensor's nearest-neighbour crosstalk of variance ``variance_px2`` (px²)
    per axis: the kernel ``[c/2, 1 − c, c/2]`` on the pixel grid in each axis (c = the variance),
    ``(1 − c (1 − cos 2π f_x)) (1 − c (1 − cos 2π f_y))`` — periodic in f with the pixel pitch."""
    return (1.0 - variance_px2 * (1.0 - jnp.cos(2 * jnp.pi * fx))) * (1.0 - variance_px2 * (1.0 - jnp.cos(2 * jnp.pi * fy)))


def apply_camera(image, shift_px, *, blur_var_px2=0.0, crosstalk_var_px2=0.0, sharp_pixels: str = "point",
                 transfer=None, pad_px: int = SHIFT_PAD_PX):
    """The camera's image of ``image`` [H, W, C]: shifted by ``shift_px = (cols, rows)`` pixels, the
    pixel convention corrected (``sharp_pixels="integrated"`` divides one pixel sinc out; module
    docstring), blurred by a Gaussian of variance ``blur_var_px2``, by the pixel grid's crosstalk of
    variance ``crosstalk_var_px2`` (:func:`crosstalk_transfer`; the frame's pixels must be the
    sensor's) and by ``transfer`` (the rfft2
    grid of the padded frame, :func:`measured_transfer`), one Fourier filter, differentiable.

    A Fourier filter is periodic: the jump between opposite edges rings into the frame (~jump ·
    sin(π s) / (π d) at d pixels from the edge — 1% contrast 10 px inside at s = 0.3 px). The image
    is mirrored by ``pad_px`` on each side first (no jump, only a kink, whose ringing falls as
    1/d²), filtered, and cropped back; ``pad_px=0`` is the plain periodic filter.
    """
    if sharp_pixels not in SHARP_PIXELS:
        raise ValueError(f"sharp_pixels: expected one of {SHARP_PIXELS}, got {sharp_pixels!r}")
    h, w = image.shape[:2]
    pr, pc = min(int(pad_px), h), min(int(pad_px), w)
    if pr or pc:
        image = jnp.pad(image, ((pr, pr), (pc, pc)) + ((0, 0),) * (image.ndim - 2), mode="symmetric")
    hp, wp = image.shape[:2]
    fy, fx = _frequencies(hp, wp)
    h_f = jnp.exp(-2j * jnp.pi * (fx * shift_px[0] + fy * shift_px[1]))
    if sharp_pixels == "integrated":
        h_f = h_f / pixel_transfer(fy, fx)
    if not (isinstance(blur_var_px2, (int, float)) and blur_var_px2 == 0.0):
        h_f = h_f * gaussian_transfer(fy, fx, blur_var_px2)
    if not (isinstance(crosstalk_var_px2, (int, float)) and crosstalk_var_px2 == 0.0):
        h_f = h_f * crosstalk_transfer(fy, fx, crosstalk_var_px2)
    if transfer is not None:
        h_f = h_f * transfer
    spectrum = jnp.fft.rfft2(image, axes=(0, 1)) * (h_f[..., None] if image.ndim == 3 else h_f)
    out = jnp.fft.irfft2(spectrum, s=(hp, wp), axes=(0, 1))
    return out[pr:pr + h, pc:pc + w]


def fourier_shift(image, shift_px, pad_px: int = SHIFT_PAD_PX):
    """Shift ``image`` [H, W, C] by ``shift_px = (cols, rows)`` pixels (sub-pixel, differentiable;
    mirrored padding, see :func:`apply_camera`)."""
    return apply_camera(image, shift_px, pad_px=pad_px)


def integrate_pixels(image, k: int):
    """The photo of a frame ``image`` [kH, kW, …] sampled k× finer than the sensor: each sensor pixel
    integrates (averages) its k × k block → [H, W, …] (NumPy or JAX arrays; k = 1: unchanged)."""
    if k == 1:
        return image
    h, w = image.shape[0] // k, image.shape[1] // k
    if h * k != image.shape[0] or w * k != image.shape[1]:
        raise ValueError(f"a {image.shape[0]}x{image.shape[1]} frame does not hold whole {k}x{k} pixel blocks")
    return image.reshape((h, k, w, k) + image.shape[2:]).mean(axis=(1, 3))


def measured_transfer(frame_shape, *, psf=None, mtf=None, pad_px: int = SHIFT_PAD_PX) -> np.ndarray:
    """A measured camera blur as the transfer function on :func:`apply_camera`'s rfft2 grid of a frame
    of ``frame_shape`` (the rendered frame, before the crop).

    ``psf``: [k, k] (odd k, centre pixel = zero shift, non-negative, summed to 1 here), in sensor
    pixels; ``mtf``: [n, 2] rows of (frequency in cycles per pixel, MTF), radial, from 0 upwards, the
    first value 1 (linearly interpolated; beyond the last frequency its last value). Exactly one.
    """
    if (psf is None) == (mtf is None):
        raise ValueError("give a measured camera psf or an mtf (exactly one)")
    hp, wp = padded_shape(frame_shape, pad_px)
    fy, fx = (np.asarray(a) for a in _frequencies(hp, wp))
    if mtf is not None:
        table = np.asarray(mtf, np.float64)
        if table.ndim != 2 or table.shape[1] != 2 or table.shape[0] < 2 or not np.all(np.isfinite(table)):
            raise ValueError(f"camera MTF: expected rows of (cycles/pixel, MTF), got shape {table.shape}")
        f, m = table[:, 0], table[:, 1]
        if f[0] != 0 or np.any(np.diff(f) <= 0) or abs(m[0] - 1) > 1e-3 or np.any(m < 0) or np.any(m > 1 + 1e-3):
            raise ValueError("camera MTF: frequencies must start at 0 and increase, values lie in [0, 1] and start "
                             f"at 1 (got f = {f[:3].tolist()}…, MTF = {m[:3].tolist()}…)")
        return np.interp(np.hypot(fx, fy), f, m).astype(np.float64)
    k = np.asarray(psf, np.float64)
    if k.ndim != 2 or k.shape[0] != k.shape[1] or k.shape[0] % 2 == 0:
        raise ValueError(f"camera PSF: expected an odd square [k, k] array, got shape {k.shape}")
    if not np.all(np.isfinite(k)) or np.any(k < 0) or k.sum() <= 0:
        raise ValueError("camera PSF: values must be finite, non-negative and not all zero")
    if k.shape[0] > min(hp, wp):
        raise ValueError(f"camera PSF of {k.shape[0]} px is larger than the padded frame {hp}x{wp}")
    k = k / k.sum()
    grid = np.zeros((hp, wp))
    r = k.shape[0] // 2
    grid[:k.shape[0], :k.shape[0]] = k
    grid = np.roll(grid, (-r, -r), axis=(0, 1))  # the centre pixel at the origin
    return np.fft.rfft2(grid)
