r"""Predicted high-contrast visual acuity (logMAR) from an eye's PSF: an observer reading a tumbling-E chart.

The method, stated once (:func:`predicted_acuity`):

1. **Optotype.** The tumbling E: 5 × 5 strokes of width ``s`` arcmin (the minimum angle of resolution,
   MAR = ``s``; logMAR = log10 ``s``), opening right, up, left or down, black on a white field.
2. **Retinal image.** The letter convolved with the eye's PSF and with a Gaussian *neural blur* of
   ``σ_n`` arcmin (the visual system's own spread: cone apertures, retinal pooling), i.e. filtered by
   ``OTF(f) · exp(−2π² σ_n² |f|²)``.
3. **Discriminability.** For each pair ``(i, j)`` of orientations the RMS contrast of the difference of
   their retinal images, taken over the letter's ``5s × 5s`` box:
   ``C_ij(s) = sqrt(∫ |ΔE_ij(f)|² |OTF(f)|² e^{−4π² σ_n² |f|²} df) / (5 s)`` — by Parseval the
   ``d′`` of an ideal observer whose templates are the blurred letters themselves (a template-matching
   observer in the spirit of Watson & Ahumada 2008, "Predicting visual acuity from wavefront
   aberrations", J. Vision 8(4):17), with the noise scaled to the letter's area so that the
   criterion is a contrast: a letter and a blur scaled together read the same. ``|OTF|`` only: a
   prism changes nothing.
4. **Threshold.** Reading down the chart from logMAR 1.5 in 0.1 steps (then 0.01 steps in the failed
   row), the acuity is the size at which ``min_ij C_ij`` first falls below ``C*``, interpolated
   linearly in logMAR. Sizes beyond the first failure do not count, so spurious resolution below
   the first zero of a defocused MTF does not rescue the reading.

It is computed in the frequency domain: the E is four rectangles, so its spectrum is a sum of sinc
products; in cycles per stroke ``g`` it does not depend on ``s``, and the OTF is needed only at
``f = g / s`` on a fixed ``g`` grid (±4 cycles per stroke, 128², period 16 strokes), which the PSF's
matrix Fourier transform gives directly (the pixel's transfer divided out as in
:func:`vrr_jax.metrics.otf`; zero beyond the PSF grid's Nyquist frequency, so a PSF must be sampled
finely enough for the eye's MTF — :func:`vrr_jax.metrics.image_quality`'s are; a warning says when
the grid drops more than 1% of the letters' neurally weighted content at the predicted size).

**Two constants, calibrated, then checked.** ``σ_n = 1.2`` arcmin and ``C* = 0.0558`` (in
:class:`AcuitySettings`) were chosen so that

* the built-in population's mean eye (:data:`vrr_jax.population.BUILTIN_POPULATION`, Thibos et al.
  2002, second-order terms corrected) at a 3 mm pupil and 555 nm reads logMAR −0.10 (the best-corrected
  acuity of young adults is better than 6/6: Elliott, Yang & Whitaker 1995, "Visual acuity changes
  throughout adulthood in normal, healthy eyes: seeing beyond 6/6", Optom. Vis. Sci. 72(3):186), and
* myopic spherical defocus of that eye follows the published regression of unaided vision in myopes,
  ``MAR = 2.91 B + 0.51 p − 3.14`` (arcmin; ``B`` the blur in dioptres, ``p`` the pupil in mm;
  "The influence on unaided vision of age, pupil diameter and sphero-cylindrical refractive error",
  Clin. Exp. Optom., doi:10.1111/cxo.12344; 663 eyes, 81% of the variance in myopes): RMS 0.10 and
  at most 0.18 logMAR over 1–4 D and 3–6 mm (tested; the regression's blur slope does not depend on
  the pupil, this model's grows with it — Smith 1991's linear relation of MAR to pupil × error —
  so the largest misses are at 3 mm and 4 D).

The Gaussian-blur law of equivalent intrinsic blur, ``MAR = MAR0 √(1 + (σ/σ_int)²)`` (Levi & Klein
1990, Vision Res. 30:1971; as used by McAnany et al. 2011, Optom. Vis. Sci. 88:716), holds exactly
in this model with ``σ_int = σ_n`` (tested: the criterion is scale-invariant).

**Limits.** High-contrast acuity only (the criterion is a contrast, and does not vary with letter size
as the contrast sensitivity function does; a 10% chart is not modelled). Foveal, photopic, one
letter type, one observer. The ideal observer is phase-blind: letters blurred with a phase-rectified
defocus MTF read the same as normally blurred ones, whereas Akutsu, Bedell & Patel (2000, Optom. Vis.
Sci. 77(10), "Recognition thresholds for letters with simulated dioptric blur") found them read
better. A prediction with ±0.1–0.2 logMAR error, not a clinical measurement.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
from jaxtyping import ArrayLike

from .messages import warn

__all__ = ["AcuitySettings", "Acuity", "predicted_acuity", "describe", "equivalent_blur_mar_arcmin"]

_G_MAX = 4.0  # cycles per stroke: the E's spectrum is kept to ±4 (its strokes' sinc tails beyond)
_N_G = 128  # points per axis: spacing 1/16 cycle per stroke, so a period of 16 strokes (3.2 letters)
_LETTER_STROKES = 5.0


@dataclasses.dataclass(frozen=True)
class AcuitySettings:
    """The predicted-acuity model's constants (module docstring): ``neural_blur_arcmin`` σ_n and
    ``threshold_contrast`` C*, calibrated together; change one and the other's calibration no longer
    holds. ``max_logmar`` is the top of the chart, ``min_logmar`` its bottom."""

    neural_blur_arcmin: float = 1.2
    threshold_contrast: float = 0.0558
    max_logmar: float = 1.5
    min_logmar: float = -0.4

    def __post_init__(self):
        if not (self.neural_blur_arcmin >= 0 and math.isfinite(self.neural_blur_arcmin)):
            raise ValueError(f"neural_blur_arcmin must be a finite number >= 0, got {self.neural_blur_arcmin}")
        if not (0 < self.threshold_contrast < 1):
            raise ValueError(f"threshold_contrast must lie in (0, 1), got {self.threshold_contrast}")
        if not (math.isfinite(self.min_logmar) and math.isfinite(self.max_logmar)
                and self.min_logmar < self.max_logmar):
            raise ValueError(f"min_logmar must be below max_logmar, got {self.min_logmar}, {self.max_logmar}")


@dataclasses.dataclass(frozen=True)
class Acuity:
    """A predicted acuity: ``logmar`` (``inf`` when even the chart's top row is not read, ``min_logmar``
    when its bottom row is), the MAR in arcmin and the Snellen denominator at 20 ft."""

    logmar: float
    mar_arcmin: float
    snellen_20: float
    method: str = "tumbling-E ideal observer, vrr_jax.acuity"

    def summary(self) -> str:
        return describe(self.logmar)


def describe(logmar: float) -> str:
    """``"predicted acuity logMAR +0.30 (20/40)"``, or what an unread chart means."""
    if not math.isfinite(logmar):
        return "predicted acuity worse than the chart's top row"
    return f"predicted acuity logMAR {logmar:+.2f} (20/{20 * 10**logmar:.0f})"


def normalised_psf(psf: ArrayLike) -> np.ndarray:
    """``psf`` as float64 summing to 1, refused unless square, 2-D, finite and of positive sum (the
    check every metric of a PSF array makes; :mod:`vrr_jax.metrics` uses it too)."""
    p = np.asarray(psf, np.float64)
    if p.ndim != 2 or p.shape[0] != p.shape[1]:
        raise ValueError(f"a PSF must be a square 2-D array, got shape {p.shape}")
    total = p.sum()
    if not (np.all(np.isfinite(p)) and total > 0):
        raise ValueError("a PSF must be finite with a positive sum")
    return p / total


def _letter_rectangles(orientation: int) -> list[tuple[float, float, float, float]]:
    """The E opening right, rotated ``orientation`` quarter turns counter-clockwise: rectangles
    ``(x0, x1, y0, y1)`` in strokes, centred on the letter."""
    rects = [(-2.5, -1.5, -2.5, 2.5), (-1.5, 2.5, 1.5, 2.5), (-1.5, 2.5, -0.5, 0.5), (-1.5, 2.5, -2.5, -1.5)]
    out = []
    for x0, x1, y0, y1 in rects:
        corners = np.array([[x0, y0], [x1, y1]])
        for _ in range(orientation):
            corners = np.stack([-corners[:, 1], corners[:, 0]], axis=1)
        out.append((corners[:, 0].min(), corners[:, 0].max(), corners[:, 1].min(), corners[:, 1].max()))
    return out


def _stroke_frequencies() -> np.ndarray:
    return (np.arange(_N_G) - _N_G // 2) * (2 * _G_MAX / _N_G)


@functools.cache
def _difference_power() -> np.ndarray:
    """``|ΔE_ij(g)|²`` for the six orientation pairs on the ``g`` grid (cycles per stroke): ``[6, n, n]``
    with rows ``g_y`` and columns ``g_x`` (a constant, computed once; read-only)."""
    g = _stroke_frequencies()
    gx, gy = np.meshgrid(g, g)

    def spectrum(orientation):
        total = np.zeros(gx.shape, np.complex128)
        for x0, x1, y0, y1 in _letter_rectangles(orientation):
            wx, wy = x1 - x0, y1 - y0
            total += (wx * np.sinc(gx * wx) * np.exp(-1j * np.pi * gx * (x0 + x1))
                      * wy * np.sinc(gy * wy) * np.exp(-1j * np.pi * gy * (y0 + y1)))
        return total

    spectra = [spectrum(k) for k in range(4)]
    power = np.stack([np.abs(spectra[i] - spectra[j]) ** 2 for i in range(4) for j in range(i + 1, 4)])
    power.flags.writeable = False
    return power


def _otf_on(psf: np.ndarray, pixel_arcmin: float):
    """``f ↦ OTF(f_x, f_y)`` of a pixel-integrated PSF (cycles/arcmin, rows ``f_y``) by matrix Fourier
    transform, the pixel's sinc divided out, zero beyond the grid's Nyquist frequency."""
    n = psf.shape[0]
    x = (np.arange(n) - n // 2) * pixel_arcmin
    nyquist = 0.5 / pixel_arcmin

    def transfer(f):
        e = np.exp(-2j * np.pi * np.outer(f, x))
        h = e @ psf @ e.T  # rows f_y (the PSF's rows), columns f_x
        h = h / np.outer(np.sinc(f * pixel_arcmin), np.sinc(f * pixel_arcmin))
        keep = np.abs(f) <= nyquist
        return h * np.outer(keep, keep)

    return transfer


def _min_contrast(transfer, stroke_arcmin: float, settings: AcuitySettings, power: np.ndarray) -> float:
    """``min_ij C_ij`` (module docstring) for letters of stroke ``stroke_arcmin``; ``transfer(f)`` gives
    the optical transfer function on the separable grid ``f`` (cycles/arcmin)."""
    g = _stroke_frequencies()
    f = g / stroke_arcmin
    neural = np.exp(-4 * math.pi**2 * settings.neural_blur_arcmin**2 * (f[:, None] ** 2 + f[None, :] ** 2))
    weight = np.abs(transfer(f)) ** 2 * neural
    dg2 = (2 * _G_MAX / _N_G) ** 2
    energy = np.tensordot(power, weight, axes=([1, 2], [0, 1])) * dg2  # per pair, in stroke² units
    return float(np.sqrt(energy.min()) / _LETTER_STROKES)


def _read_chart(transfer, settings: AcuitySettings) -> float:
    """The logMAR at which ``min_ij C_ij`` first falls below ``C*`` reading down the chart."""
    power = _difference_power()
    criterion = settings.threshold_contrast

    def contrast(logmar):
        return _min_contrast(transfer, 10.0**logmar, settings, power)

    coarse = np.arange(settings.max_logmar, settings.min_logmar - 1e-9, -0.1)
    above, c_above = None, None
    for logmar in coarse:
        c = contrast(logmar)
        if c < criterion:
            break
        above, c_above = logmar, c
    else:
        return float(coarse[-1])
    if above is None:
        return math.inf
    fine = np.arange(above - 0.01, logmar - 1e-9, -0.01)  # the failed row, 0.01 steps
    for lm in fine:
        c = contrast(lm)
        if c < criterion:
            t = (c_above - criterion) / (c_above - c)
            return float(above + t * (lm - above))
        above, c_above = lm, c
    return float(above)


def _acuity(logmar: float) -> Acuity:
    mar = 10.0**logmar if math.isfinite(logmar) else math.inf
    return Acuity(logmar=logmar, mar_arcmin=mar, snellen_20=20.0 * mar)


def predicted_acuity(psf: ArrayLike, pixel_arcmin: float, settings: AcuitySettings | None = None) -> Acuity:
    """The high-contrast logMAR acuity of an eye whose PSF (pixel-integrated, ``[n, n]``, square pixels of
    ``pixel_arcmin``, centre pixel ``n // 2``) is ``psf``, by the tumbling-E observer of the module
    docstring. The PSF must include the refractive error the acuity is wanted for (unaided: as
    measured; best-corrected: second-order terms removed)."""
    if not (pixel_arcmin > 0 and math.isfinite(pixel_arcmin)):
        raise ValueError(f"pixel_arcmin must be a positive number, got {pixel_arcmin}")
    s = AcuitySettings() if settings is None else settings
    logmar = _read_chart(_otf_on(normalised_psf(psf), float(pixel_arcmin)), s)
    if math.isfinite(logmar):
        cut = _content_beyond_nyquist(10.0**logmar, float(pixel_arcmin), s)
        if cut > 0.01:
            warn(f"the PSF's {pixel_arcmin:g} arcmin pixels (Nyquist {30 / pixel_arcmin:.0f} c/deg) drop "
                 f"{cut:.0%} of the neurally weighted letter content at the predicted acuity (logMAR "
                 f"{logmar:+.2f}): the eye's OTF there is unknown, so the prediction is unreliable; sample "
                 f"the PSF more finely")
    return _acuity(logmar)


def _content_beyond_nyquist(stroke_arcmin: float, pixel_arcmin: float, settings: AcuitySettings) -> float:
    """The largest fraction, over orientation pairs, of the neurally weighted difference energy of
    unblurred letters of ``stroke_arcmin`` lying beyond the PSF grid's Nyquist frequency (where
    :func:`_otf_on` is zero): the part of the reading a too-coarse PSF grid cannot see."""
    f = _stroke_frequencies() / stroke_arcmin
    neural = np.exp(-4 * math.pi**2 * settings.neural_blur_arcmin**2 * (f[:, None] ** 2 + f[None, :] ** 2))
    inside = np.abs(f) <= 0.5 / pixel_arcmin
    power = _difference_power() * neural
    total = power.sum(axis=(1, 2))
    kept = (power * np.outer(inside, inside)).sum(axis=(1, 2))
    return float(np.max(1.0 - kept / np.maximum(total, 1e-300)))


def equivalent_blur_mar_arcmin(sigma_arcmin: ArrayLike, mar0_arcmin: float, sigma_int_arcmin: float) -> np.ndarray:
    """The equivalent-intrinsic-blur law ``MAR0 √(1 + (σ/σ_int)²)`` (module docstring), arcmin."""
    return mar0_arcmin * np.sqrt(1.0 + (np.asarray(sigma_arcmin, np.float64) / sigma_int_arcmin) ** 2)
