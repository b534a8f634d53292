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

**Cost.** When both rays and layers are ``AUTO`` they share what the diffraction estimate leaves of
the budget (in quadrature) in the proportion that is cheapest to render: for each candidate
spacing (steps of 2^(1/4) down from the coarsest that leaves the rays room, until the rays need no
more than the minimum, plus four), the rays that fill the rest of the budget, and the
predicted time ``T_RAY·n_rays·n_layers`` (the PSF scatter) ``+ T_WINDOW_PX·(C+2)·Σ_k A_k`` (the
layer FFTs and compositing on each layer's window ``A_k``, :mod:`vrr_jax.crops`, estimated on a
depth map up to 8× coarser) ``+ T_LAYER·n_layers``; the cheapest candidate wins, and among those
within 10% of it (``COST_TIE``: the same cost, to the model's precision) the finest. With layer crops a layer
costs its content, not a frame, so a ramp's extra layers are nearly free while a scattered scene's
are not — the split follows the scene. The constants are the 2-core CPU's, measured by
``experiments/bench_render_speed.py`` (BENCHMARKS, issue 13); only their ratios matter.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import warnings

import jax
import numpy as np

from .eye import Eye
from .layers import default_spacing_D, plan_layers, vergence_D
from . import units
from .psf import psf_stack
from .settings import AUTO, DEFAULT_RAYS, RenderSettings
from .units import ARCMIN_IN_MRAD

__all__ = ["AutoChoice", "choose_settings", "K_RAYS", "K_LAYERS"]

log = logging.getLogger(__name__)

K_RAYS = 0.16  # RMS render error × n_rays^(3/4) / contrast (stratified histogram PSFs), experiments/pareto.py
K_LAYERS = 3.0e-4  # RMS render error / contrast per (blur-diameter step in pixels)^(3/2), soft layers
MIN_RAYS, MAX_RAYS = 10_000, 4_000_000
# Render cost model (seconds, 2-core CPU; experiments/bench_render_speed.py): the histogram scatter per
# ray and layer, the FFTs + compositing per window pixel and channel, and a fixed cost per layer.
T_RAY = 4.5e-9
T_WINDOW_PX = 1.2e-8
T_LAYER = 1e-3
COST_TIE = 0.1  # candidates within 10% of the cheapest cost the same: the finest of them is taken
SPACING_STEP = 2 ** 0.25


@dataclasses.dataclass(frozen=True)
class AutoChoice:
    """What ``auto`` chose, why, and the error it predicts (relative to the image contrast);
    ``settings`` is the concrete :class:`~vrr_jax.settings.RenderSettings` to render with."""

    psf_method: str
    n_rays: int | None
    layer_spacing_D: float
    n_layers: int
    tolerance: float
    predicted_error: dict
    reasons: tuple[str, ...]
    settings: RenderSettings = dataclasses.field(repr=False, default=None)
    predicted_seconds: float | None = None  # the cost model's render time (2-core CPU), when it chose the split

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "settings"}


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


@dataclasses.dataclass(frozen=True)
class _Stage:
    """What every choice needs: the scene's vergences and pixels, the contrast and the error budget."""

    eye: Eye
    vergence: np.ndarray
    pixel_arcmin: float
    contrast: float
    budget: float  # absolute RMS error allowed to each of the three sources

    @property
    def pixel_rad(self) -> float:
        return self.pixel_arcmin * ARCMIN_IN_MRAD * 1e-3

    @property
    def pupil_m(self) -> float:
        return self.eye.pupil_diameter_mm * 1e-3


def choose_settings(eye: Eye, depth_m, *, fov_deg: float, width_px: int, focus_m: float = math.inf,
                    settings: RenderSettings | None = None, contrast: float = 1.0, differentiable: bool = False,
                    key=None, image=None, **changes) -> AutoChoice:
    """Pick the ``AUTO`` fields of ``settings`` (others are kept as given) so the predicted error stays
    ≤ ``settings.tolerance``. Default settings: psf_method, n_rays and layer_spacing_D all ``AUTO``;
    flat keywords (``tolerance=``, ``max_layers=`` …) change a copy.

    ``tolerance`` is the RMS render error relative to ``contrast`` (the image's max − min; taken from
    ``image`` [H, W, C] linear when given, which also makes the diffraction estimate a direct
    convolution instead of a bound); the three error sources share the budget in quadrature. Returns
    :class:`AutoChoice` (``.settings``: the concrete settings) and logs the choice (logger ``vrr_jax.auto``).
    """
    all_auto = RenderSettings().replace_flat(psf_method=AUTO, n_rays=AUTO, layer_spacing_D=AUTO)
    settings = RenderSettings.of(settings or all_auto, **changes)
    if not (settings.tolerance > 0):
        raise ValueError(f"tolerance must be positive, got {settings.tolerance}")
    luminance = None
    if image is not None:
        img = np.asarray(image, np.float64)
        if settings.psf.method is AUTO:  # the diffraction estimate convolves the luminance
            luminance = img.mean(axis=-1) if img.ndim == 3 else img
        contrast = float(img.max() - img.min())
    c = max(float(contrast), 1e-12)
    stage = _Stage(eye, vergence_D(depth_m), units.pixel_arcmin(fov_deg, width_px), c,
                   c * settings.tolerance / math.sqrt(3.0))
    reasons, predicted = [], {}
    method = _choose_psf_method(stage, settings.psf.method, focus_m, differentiable,
                                jax.random.key(0) if key is None else key, luminance, reasons, predicted)
    n_channels = int(np.asarray(image).shape[-1]) if image is not None and np.ndim(image) == 3 else 3
    spacing_wanted, seconds = _cheapest_split(stage, settings, method, focus_m, n_channels, predicted, reasons)
    spacing, n_layers = _choose_layers(stage, settings, reasons, predicted, spacing_wanted)
    rays_budget = None
    if spacing_wanted is not None:  # the rays take what diffraction and the actual layers leave
        spent = [v for k, v in predicted.items() if k in ("diffraction", "layers") and np.isfinite(v)]
        rays_budget = math.sqrt(max((c * settings.tolerance) ** 2 - sum(v * v for v in spent), 1e-30))
    chosen_rays = _choose_rays(stage, method, settings.psf.n_rays, reasons, predicted, rays_budget)
    known = [v for v in predicted.values() if np.isfinite(v)]
    predicted["total"] = float(math.sqrt(sum(v * v for v in known)))
    chosen = settings.replace_flat(psf_method=method, n_rays=chosen_rays, layer_spacing_D=float(spacing))
    choice = AutoChoice(method, chosen_rays, float(spacing), int(n_layers), float(settings.tolerance),
                        {k: float(v) / c for k, v in predicted.items()}, tuple(reasons), chosen,  # relative, as tolerance
                        seconds)
    log.info("auto settings: %s; predicted error %.4g", "; ".join(reasons), predicted["total"])
    return choice


def _layer_error(stage: _Stage, spacing_D: float) -> float:
    """Predicted RMS layering error (absolute) of uniform soft layers at ``spacing_D``."""
    return stage.contrast * K_LAYERS * (spacing_D * stage.pupil_m / stage.pixel_rad) ** 1.5


def _rays_for(stage: _Stage, budget: float) -> int | None:
    """The fewest rays whose sampling error fits ``budget`` (None: not even MAX_RAYS do)."""
    if budget <= 0:
        return None
    n = int(min(MAX_RAYS, max(MIN_RAYS, math.ceil((stage.contrast * K_RAYS / budget) ** (4 / 3)))))
    return n if stage.contrast * K_RAYS * n ** -0.75 <= budget * (1 + 1e-9) else None


def _window_area_px(stage: _Stage, spacing_D: float, settings: RenderSettings, psf_size: int) -> tuple[int, float]:
    """(layers, Σ window areas in pixels) of the render's plan at ``spacing_D``, estimated on a vergence
    map up to 8× coarser (support boxes scaled back, padded by 2 PSF radii, clipped to the frame)."""
    from .crops import support_boxes

    h, w = stage.vergence.shape
    f = max(1, min(8, min(h, w) // 32))
    v = stage.vergence[::f, ::f]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = plan_layers(v, spacing_D=spacing_D, max_layers=settings.max_layers, exact_depths=settings.exact_depths)
    lo, hi, t = plan.weights(v, True)
    boxes = support_boxes(lo, hi, t, plan.n_layers, settings.soft_layers)
    boxes = boxes[boxes[:, 1] > boxes[:, 0]]
    pad = psf_size // 2
    if not settings.crop_layers:
        return len(boxes), float(len(boxes) * h * w)
    rows = np.minimum(boxes[:, 1] * f + 2 * pad, h) - np.maximum(boxes[:, 0] * f - 2 * pad, 0)
    cols = np.minimum(boxes[:, 3] * f + 2 * pad, w) - np.maximum(boxes[:, 2] * f - 2 * pad, 0)
    return len(boxes), float(np.sum(rows * cols))


def _cheapest_split(stage: _Stage, settings: RenderSettings, method: str, focus_m: float, n_channels: int,
                    predicted: dict, reasons: list) -> tuple[float | None, float | None]:
    """With rays and layers both ``AUTO``: the layer spacing of the cheapest (rays, layers) pair whose
    predicted errors, with the diffraction estimate, fit the tolerance (module docstring: Cost), and
    its predicted seconds. ``(None, None)`` when the split is not the auto mode's to make (the equal
    thirds of the budget then apply)."""
    if settings.layer_spacing_D is not AUTO or (method != "wave" and settings.psf.n_rays is not AUTO):
        return None, None
    total = stage.contrast * settings.tolerance
    diffraction = predicted.get("diffraction", 0.0)
    left = total**2 - (diffraction if np.isfinite(diffraction) else 0.0) ** 2
    theta_over_p = default_spacing_D(stage.eye.pupil_diameter_mm)
    v_range = float(np.ptp(stage.vergence))
    # the PSF grid the windows are padded by: the largest defocus blur (radius |D|·p/2 mrad), estimated
    defocus = np.abs(1.0 / focus_m - np.array([stage.vergence.min(), stage.vergence.max()])).max()
    psf_size = 2 * int(math.ceil(defocus * stage.eye.pupil_diameter_mm / 2 / (stage.pixel_rad * 1e3))) + 3
    # Candidates from the coarsest spacing whose layering error leaves room for rays, finer by 2^(1/4)
    # each, until the rays have reached MIN_RAYS and four more steps (finer layers can still be cheaper
    # when their windows shrink or land on a stack of planes).
    spacing = 0.25 * theta_over_p
    while spacing * SPACING_STEP <= max(v_range, spacing) and _layer_error(stage, spacing * SPACING_STEP) ** 2 < left:
        spacing *= SPACING_STEP
    found, extra = [], 4
    while spacing >= 0.25 * theta_over_p * (1 - 1e-9) and extra > 0:
        rest = left - _layer_error(stage, spacing) ** 2
        rays = 0 if method == "wave" else _rays_for(stage, math.sqrt(rest) if rest > 0 else 0.0)
        if rest > 0 and rays is not None:
            n_layers, area = _window_area_px(stage, spacing, settings, psf_size)
            cost = T_RAY * rays * n_layers + T_WINDOW_PX * (n_channels + 2) * area + T_LAYER * n_layers
            found.append((cost, spacing, rays, n_layers))
            if method == "wave" or rays <= MIN_RAYS:
                extra -= 1
        spacing /= SPACING_STEP
    cheapest = min((f[0] for f in found), default=None)
    # what costs the same (within COST_TIE) buys accuracy: the finest such spacing
    best = None if cheapest is None else min((f for f in found if f[0] <= cheapest * (1 + COST_TIE)), key=lambda f: f[1])
    if best is None:
        return None, None
    cost, spacing, rays, n_layers = best
    reasons.append(f"split: {n_layers} layers at {spacing:.3f} D" + ("" if method == "wave" else f", {rays} rays")
                   + f" is the cheapest meeting the tolerance (predicted {cost * 1e3:.0f} ms on 2 CPU cores)")
    return spacing, cost


def _choose_layers(stage: _Stage, settings: RenderSettings, reasons: list, predicted: dict,
                   wanted: float | None = None) -> tuple[float, int]:
    """Layers: the render's own plan (plan_layers) at the spacing whose predicted error fits the budget
    (``wanted``: the cost model's spacing, :func:`_cheapest_split`)."""
    c, given = stage.contrast, settings.layer_spacing_D
    theta_over_p = default_spacing_D(stage.eye.pupil_diameter_mm)
    if wanted is None and given is AUTO:
        wanted = stage.pixel_rad / stage.pupil_m * (stage.budget / (c * K_LAYERS)) ** (2 / 3)
        wanted = max(wanted, 0.25 * theta_over_p)  # no finer than a quarter of θ/p
    elif wanted is None:
        wanted = float(given) if given is not None else theta_over_p
    with warnings.catch_warnings():  # the render itself warns about a widened spacing it is given
        warnings.simplefilter("ignore")
        plan = plan_layers(stage.vergence, spacing_D=wanted, max_layers=settings.max_layers,
                           exact_depths=settings.exact_depths)
    spacing, n_layers = plan.spacing_D, plan.n_layers
    step_px = spacing * stage.pupil_m / stage.pixel_rad
    if plan.exact and n_layers > 1:
        reasons.append(f"layers: {n_layers}, one at each of the scene's depths (no layering error)")
    elif given is AUTO:
        if spacing > wanted * (1 + 1e-9) and n_layers > 1:
            reasons.append(f"layers: capped at max_layers={settings.max_layers}")
        reasons.append(f"layers: {n_layers} at {spacing:.3f} D (blur-diameter step {step_px:.2f} px)")
    predicted["layers"] = 0.0 if plan.exact else c * K_LAYERS * step_px**1.5
    return spacing, n_layers


def _choose_psf_method(stage: _Stage, given, focus_m: float, differentiable: bool, key, luminance, reasons: list,
                       predicted: dict) -> str:
    """PSF method: rays unless they would miss diffraction by more than the budget at the layer nearest focus."""
    method = given
    if given is AUTO:
        v_min, v_max = float(stage.vergence.min()), float(stage.vergence.max())
        defocus = 1.0 / focus_m - np.clip(1.0 / focus_m, v_min, v_max)  # 0 if focus lies inside the scene
        found = _diffraction_error(stage.eye, float(defocus), stage.pixel_arcmin, key, luminance)
        rays = "splat" if differentiable else "histogram"
        if found is None:
            method = rays
            reasons.append("psf: wavefront too steep for wave optics; rays (diffraction not modelled)")
        else:
            rms, tv = found
            error = rms if np.isfinite(rms) else stage.contrast * tv
            method = rays if error <= stage.budget else "wave"
            predicted["diffraction"] = 0.0 if method == "wave" else error
            reasons.append(f"psf: {method} (rays would miss diffraction by {error / stage.contrast:.4f} of the "
                           f"contrast at {defocus:+.2f} D, TV {tv:.4f}; budget {stage.budget / stage.contrast:.4f})")
    predicted.setdefault("diffraction", 0.0 if method == "wave" else float("nan"))
    return method


def _choose_rays(stage: _Stage, method: str, given, reasons: list, predicted: dict,
                 budget: float | None = None) -> int | None:
    """Rays: the fewest whose stratified-sampling noise ``C k_rays n^(−3/4)`` fits ``budget`` (default
    a third of the tolerance, in quadrature)."""
    c = stage.contrast
    if method == "wave":
        predicted["rays"] = 0.0
        return None
    if given is AUTO:
        budget = stage.budget if budget is None else budget
        chosen = int(min(MAX_RAYS, max(MIN_RAYS, math.ceil((c * K_RAYS / budget) ** (4 / 3)))))
        reasons.append(f"rays: {chosen}")
        predicted["rays"] = c * K_RAYS * chosen ** -0.75
        return chosen
    predicted["rays"] = c * K_RAYS * (given or DEFAULT_RAYS["histogram"]) ** -0.75
    return given
