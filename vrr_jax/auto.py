r"""``auto`` mode: the cheapest render settings that meet an error tolerance for this scene and eye.

The tolerance is an RMS error of the rendered linear image, relative to the image's contrast
(``max − min``), against a converged render. Three knobs, three error models:

* **PSF method.** Geometric PSFs ignore diffraction. A pilot computes, at the layer nearest focus
  (where diffraction is least hidden by defocus), a geometric (histogram) and a wave-optics PSF
  and convolves their difference with the scene's luminance: the RMS of ``(h_geo − h_wave) * I``
  is the error rays would make there (without an image: the bound ``C t``, ``t = ½ Σ|h_geo −
  h_wave|``, since both PSFs sum to one). Within the budget, rays (histogram, or splat when
  ``differentiable``) are enough; otherwise wave optics, or — when the wavefront is too steep to
  sample — rays, with the reason logged.
* **Rays.** The RMS render error of stratified (jittered) histogram PSFs falls as
  ``e = C k_rays n^(−3/4)`` — faster than the i.i.d. ``n^(−1/2)``, measured over 10⁴–10⁶ rays;
  ``n_rays = (C k_rays / tol)^(4/3)`` clipped to [1e4, 4e6].
* **Layers.** Soft layers interpolate the blur between layer centres; the error grows with the
  step of the blur diameter between neighbouring layers measured in pixels,
  ``s = ΔD · p / pixel`` (p the pupil diameter in m, pixel in rad), as ``e = C k_layers s^(3/2)``
  (measured over s = 0.5–4); ``ΔD = (pixel / p) (tol / (C k_layers))^(2/3)``, and never more layers
  than the dioptric range of the scene needs (one layer for a flat scene).

``k_rays`` and ``k_layers`` are the largest ratios measured by ``experiments/pareto.py`` (render
stage: the room's textures on a 0.4–6 m depth ramp, 2′ pixels, lasik-post eye); the chart shows
where the auto choices land against that stage's Pareto front.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import warnings

import jax
import numpy as np

from .eye import Eye
from .layers import plan_layers, vergence_D
from .ospsf import ACUITY_20_20_RAD
from .psf import ARCMIN_IN_MRAD, psf_stack

__all__ = ["AutoSettings", "choose_settings", "K_RAYS", "K_LAYERS"]

log = logging.getLogger(__name__)

K_RAYS = 0.16  # RMS render error × n_rays^(3/4) / contrast (stratified histogram PSFs), experiments/pareto.py
K_LAYERS = 3.0e-4  # RMS render error / contrast per (blur-diameter step in pixels)^(3/2), soft layers
MIN_RAYS, MAX_RAYS = 10_000, 4_000_000


@dataclasses.dataclass(frozen=True)
class AutoSettings:
    """What ``auto`` chose, why, and the error it predicts (relative to the image contrast)."""

    psf_method: str
    n_rays: int | None
    layer_spacing_D: float
    n_layers: int
    tolerance: float
    predicted_error: dict
    reasons: tuple[str, ...]

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _diffraction_error(eye: Eye, defocus_D: float, pixel_arcmin: float, key, luminance) -> tuple[float, float] | None:
    """(RMS error of (h_geo − h_wave) * luminance, TV distance) at one defocus; None if unsampleable."""
    common = dict(pixel_arcmin=pixel_arcmin, frame="subject", on_clip="ignore")
    try:
        wave = psf_stack(eye, [defocus_D], method="wave", **common)
    except ValueError:  # too steep for wave optics within MAX_PUPIL_SAMPLES
        return None
    size = int(wave.psfs.shape[-1])
    geo = psf_stack(eye, [defocus_D], method="histogram", size=size, n_rays=250_000, key=key, noise_tolerance=1.0,
                    **common)
    diff = np.asarray(geo.psfs[0], np.float64) - np.asarray(wave.psfs[0], np.float64)
    tv = float(0.5 * np.abs(diff).sum())
    if luminance is None:
        return float("nan"), tv
    h, w = luminance.shape
    fh, fw = h + size, w + size
    blurred = np.fft.irfft2(np.fft.rfft2(luminance, (fh, fw)) * np.fft.rfft2(diff, (fh, fw)), (fh, fw))
    pad = size // 2
    inner = blurred[pad:pad + h, pad:pad + w]
    if h > 4 * size and w > 4 * size:  # away from the frame's zero padding
        inner = inner[size:-size, size:-size]
    return float(np.sqrt(np.mean(inner**2))), tv


def choose_settings(eye: Eye, depth_m, *, fov_deg: float, width_px: int, focus_m: float = math.inf,
                    tolerance: float = 0.005, contrast: float = 1.0, psf_method: str = "auto",
                    n_rays: int | str | None = "auto", layer_spacing_D: float | str | None = "auto",
                    differentiable: bool = False, max_layers: int = 24, key=None, image=None,
                    exact_depths: bool = True) -> AutoSettings:
    """Pick the ``"auto"`` knobs (others are kept as given) so the predicted error stays ≤ ``tolerance``.

    ``tolerance`` is the RMS render error relative to ``contrast`` (the image's max − min; taken from
    ``image`` [H, W, C] linear when given, which also makes the diffraction estimate a direct
    convolution instead of a bound); the three error sources share the budget in quadrature. Returns :class:`AutoSettings` and
    logs the choice (logger ``vrr_jax.auto``).
    """
    if not (tolerance > 0):
        raise ValueError(f"tolerance must be positive, got {tolerance}")
    key = jax.random.key(0) if key is None else key
    luminance = None
    if image is not None:
        img = np.asarray(image, np.float64)
        luminance = img.mean(axis=-1) if img.ndim == 3 else img
        contrast = float(img.max() - img.min())
    c = max(float(contrast), 1e-12)
    budget = c * tolerance / math.sqrt(3.0)  # absolute RMS error allowed to each of the three sources
    vergence = vergence_D(depth_m)
    v_min, v_max = float(vergence.min()), float(vergence.max())
    pixel_arcmin = 60.0 * fov_deg / width_px
    pixel_rad = pixel_arcmin * ARCMIN_IN_MRAD * 1e-3
    pupil_m = eye.pupil_diameter_mm * 1e-3
    reasons, predicted = [], {}

    # Layers: the render's own plan (plan_layers) at the chosen spacing.
    if layer_spacing_D == "auto":
        wanted = pixel_rad / pupil_m * (budget / (c * K_LAYERS)) ** (2 / 3)
        wanted = max(wanted, 0.25 * ACUITY_20_20_RAD / pupil_m)  # no finer than a quarter of the θ/p default
    else:
        wanted = float(layer_spacing_D) if layer_spacing_D is not None else ACUITY_20_20_RAD / pupil_m
    with warnings.catch_warnings():  # the render itself warns about a widened spacing it is given
        warnings.simplefilter("ignore")
        plan = plan_layers(vergence, spacing_D=wanted, max_layers=max_layers, exact_depths=exact_depths)
    spacing, n_layers = plan.spacing_D, plan.n_layers
    if plan.exact and n_layers > 1:
        reasons.append(f"layers: {n_layers}, one at each of the scene's depths (no layering error)")
    elif layer_spacing_D == "auto":
        if spacing > wanted * (1 + 1e-9) and n_layers > 1:
            reasons.append(f"layers: capped at max_layers={max_layers}")
        reasons.append(f"layers: {n_layers} at {spacing:.3f} D (blur-diameter step "
                       f"{spacing * pupil_m / pixel_rad:.2f} px)")
    predicted["layers"] = 0.0 if plan.exact else c * K_LAYERS * (spacing * pupil_m / pixel_rad) ** 1.5

    # PSF method: diffraction at the layer nearest focus.
    method = psf_method
    if psf_method == "auto":
        defocus = 1.0 / focus_m - np.clip(1.0 / focus_m, v_min, v_max)  # 0 if focus lies inside the scene
        found = _diffraction_error(eye, float(defocus), pixel_arcmin, key, luminance)
        rays = "splat" if differentiable else "histogram"
        if found is None:
            method = rays
            reasons.append("psf: wavefront too steep for wave optics; rays (diffraction not modelled)")
        else:
            rms, tv = found
            error = rms if np.isfinite(rms) else c * tv
            method = rays if error <= budget else "wave"
            predicted["diffraction"] = 0.0 if method == "wave" else error
            reasons.append(f"psf: {method} (rays would miss diffraction by {error / c:.4f} of the contrast at "
                           f"{defocus:+.2f} D, TV {tv:.4f}; budget {budget / c:.4f})")
    predicted.setdefault("diffraction", 0.0 if method == "wave" else float("nan"))

    # Rays.
    chosen_rays = n_rays
    if method == "wave":
        chosen_rays = None
        predicted["rays"] = 0.0
    elif n_rays == "auto":
        chosen_rays = int(min(MAX_RAYS, max(MIN_RAYS, math.ceil((c * K_RAYS / budget) ** (4 / 3)))))
        reasons.append(f"rays: {chosen_rays}")
        predicted["rays"] = c * K_RAYS * chosen_rays ** -0.75
    else:
        predicted["rays"] = c * K_RAYS * (chosen_rays or 1_000_000) ** -0.75
    known = [v for v in predicted.values() if np.isfinite(v)]
    predicted["total"] = float(math.sqrt(sum(v * v for v in known)))
    settings = AutoSettings(method, chosen_rays, float(spacing), int(n_layers), float(tolerance),
                            {k: float(v) / c for k, v in predicted.items()}, tuple(reasons))  # relative, as tolerance
    log.info("auto settings: %s; predicted error %.4g", "; ".join(reasons), predicted["total"])
    return settings
