r"""Image-quality metrics of an eye: Strehl ratio, OTF / MTF, encircled energy, wavefront PV.

Conventions. A PSF is an ``[n, n]`` array summing to 1 on square pixels of ``pixel_arcmin`` with
its reference centre at pixel ``n // 2`` (what :func:`vrr_jax.psf.psf_stack` returns; rows grow
downward). Spatial frequency is in cycles/degree: DFT bin ``k`` of an ``n``-pixel grid is
``f_k = k / (n · pixel_deg)``.

* **Strehl ratio** (peak): ``S = max(PSF) / max(PSF_dl)``, ``PSF_dl`` the diffraction-limited PSF
  of the same pupil and wavelength on the same grid (same pixel integration) — the peak wherever
  it lies, not the centre pixel (an aberrated PSF peaks off centre). For a small RMS wavefront
  error σ, ``S ≈ exp(−(2πσ/λ)²)`` (Maréchal–Mahajan; tested).
* **OTF** ``(f) = Σ_x PSF(x) e^{−2πi f·x}``, 1 at ``f = 0``; with ``remove_pixel`` the pixel's own
  transfer ``sinc(f_x p) sinc(f_y p)`` is divided out (wave PSFs here are pixel-integrated), giving
  the eye's optical OTF. **MTF** = ``|OTF|``; :func:`radial_mtf` averages it over annuli one
  frequency bin wide. The diffraction-limited MTF of a circular pupil (tested against it):
  ``(2/π)(acos ν − ν √(1 − ν²))``, ``ν = f / f_c``, ``f_c = D/λ`` cycles per radian.
* **Encircled energy** ``EE(r)``: the fraction of the PSF within radius ``r`` (arcmin) of its
  centroid, each pixel split into 8 × 8 sub-pixels. Airy pattern (tested):
  ``EE = 1 − J0(v)² − J1(v)²``, ``v = π D r / λ``.
* **Visual Strehl ratios** (Thibos, Hong, Bradley & Applegate 2004, J. Vision 4(4):329): the
  light weighted by a neural contrast sensitivity ``N(f)`` (:class:`NeuralCSF`, radial, cycles/degree)
  before the ratio to the diffraction-limited eye is taken:
  ``VSOTF = Σ_f N(f) Re OTF(f) / Σ_f N(f) OTF_dl(f)``, ``VSMTF`` the same with ``|OTF|``, and
  ``VSX = max_x (PSF ⊛ n)(x) / max_x (PSF_dl ⊛ n)(x)`` with ``n`` the inverse transform of ``N`` (the
  neural weighting function), centred where the weighted PSF peaks — so, unlike VSOTF, a prism
  (tilt) does not change it (Iskander 2006, "Computational aspects of the visual Strehl ratio",
  Optom. Vis. Sci. 83(1), on VSOTF's sensitivity to prism; tested). For a centred symmetric PSF the two agree (Parseval). Sums run over the 2-D
  frequency grid up to its Nyquist frequency, on the eye's optical OTF (pixel removed).
  **The weighting** is, by default, the one Thibos et al. define: Campbell & Green's (1965, J. Physiol.
  181:576) neural contrast sensitivity for interference fringes (:meth:`NeuralCSF.campbell_green`),
  in the form the Indiana group's code carries it — ``log10 N(f)`` a fifth-order polynomial in ``f``
  (c/deg), tabulated 0–64 c/deg and 0 beyond (:data:`CAMPBELL_GREEN_LOG10_POLY`, from the Fourier Optics
  Calculator of Thibos (2004) as adapted in the Visual Optics simulator of Jaskulski, University of
  Murcia 2015, public MATLAB): band-pass, 73 at 0, a peak of 211 at 8.7 c/deg, 1 (100% threshold
  contrast, the fringe resolution limit) at 64 c/deg (tested). Only its shape matters: the ratios do
  not depend on its scale. :meth:`NeuralCSF.mannos_sakrison`, the closed-form CSF of Mannos &
  Sakrison (1974, IEEE Trans. Inf. Theory 20:525), ``2.6 (0.0192 + 0.114 f) exp(−(0.114 f)^1.1)``
  (an image-coding CSF, optics included), is an alternative; pass a measured curve — the subject's
  own — as a :class:`NeuralCSF` table.

:func:`image_quality` evaluates them for an eye. The Strehl ratio, the MTF and the visual Strehl
ratios come from the pupil function itself (:func:`pupil_metrics`): its autocorrelation is the OTF
at every frequency up to the cutoff, on a pupil grid with at most λ/8 of wavefront between samples,
so no PSF grid can be too small or too coarse for the blur (a coarsened grid once put keratoconus's
Strehl at 0.0166 for 0.0025); the sampling is reported with them and tested against an independent
fine FFT of every preset (Strehl within 2%, MTF within 0.01). The encircled energy and the predicted
high-contrast acuity (logMAR) of :mod:`vrr_jax.acuity` (its method, calibration and checks are stated
there) use a wave-optics PSF of at most 129 pixels (λ/4D, coarser only when the blur needs a wider
field), geometric — reported as such — when the wavefront is too steep for wave optics.

:func:`metric_refraction` is the sphere that maximises one of these metrics (the MTF area by
default) for a distant object, J0 / J45 kept from the second-order terms: a refraction that
accounts for spherical and other higher-order aberration (beside
:func:`vrr_jax.clinical.refraction` and :func:`vrr_jax.clinical.paraxial_refraction`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
from jaxtyping import ArrayLike

from .acuity import AcuitySettings, describe, predicted_acuity
from . import zernike as zk
from .acuity import normalised_psf as _psf
from .clinical import Refraction, defocus_um_from_diopters, paraxial_refraction, refraction, rms
from .eye import Eye
from .psf import max_ray_angle_mrad, psf_stack
from .units import ARCMIN_IN_MRAD

__all__ = ["strehl_ratio", "otf", "radial_mtf", "pupil_metrics", "PupilMetrics", "encircled_energy", "diffraction_limited_mtf",
           "airy_encircled_energy", "cutoff_cpd", "wavefront_map_um", "wavefront_peak_to_valley_um", "CAMPBELL_GREEN_LOG10_POLY",
           "NeuralCSF", "VisualStrehl",
           "visual_strehl", "ImageQuality", "image_quality", "metric_refraction", "mtf_profile", "otf_profile",
           "polychromatic_otf_profile"]

_DEG_PER_ARCMIN = 1.0 / 60.0

#: ``log10`` of Campbell & Green's neural CSF as a polynomial in spatial frequency (c/deg), highest
#: power first (``numpy.polyval`` order), valid 0–64 c/deg (module docstring).
CAMPBELL_GREEN_LOG10_POLY = (2.8876e-08, -5.2957e-06, 3.5818e-04, -1.1241e-02, 1.2704e-01, 1.8636e+00)
CAMPBELL_GREEN_MAX_CPD = 64.0


def strehl_ratio(psf: ArrayLike, diffraction_limited_psf: ArrayLike) -> float:
    """Peak of ``psf`` over the peak of the diffraction-limited PSF on the same grid (both normalised)."""
    p, ref = _psf(psf), _psf(diffraction_limited_psf)
    if p.shape != ref.shape:
        raise ValueError(f"the PSF {p.shape} and the diffraction-limited PSF {ref.shape} must share a grid")
    return float(p.max() / ref.max())


def otf(psf: ArrayLike, pixel_arcmin: float, *, remove_pixel: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(f_x, f_y, OTF)``: frequencies in cycles/degree (columns → x, rows → y, zero at the centre)
    and the complex 2-D OTF (``fftshift``-ed, 1 at zero frequency), relative to the grid centre."""
    p = _psf(psf)
    n = p.shape[0]
    pixel_deg = pixel_arcmin * _DEG_PER_ARCMIN
    spectrum = np.fft.fft2(np.fft.ifftshift(p))  # the centre pixel n//2 → index 0
    f = np.fft.fftfreq(n, d=pixel_deg)
    if remove_pixel:
        box = np.sinc(f * pixel_deg)  # the pixel's transfer along one axis (numpy's sinc is sin(πx)/(πx))
        spectrum = spectrum / (box[:, None] * box[None, :])
    return np.fft.fftshift(f), -np.fft.fftshift(f), np.fft.fftshift(spectrum)


def radial_mtf(psf: ArrayLike, pixel_arcmin: float, *, remove_pixel: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(f, MTF(f))``: the MTF averaged over annuli one frequency bin wide, up to the grid's Nyquist
    frequency (cycles/degree)."""
    fx, _, o = otf(psf, pixel_arcmin, remove_pixel=remove_pixel)
    n = o.shape[0]
    df = abs(fx[1] - fx[0])
    radius = np.hypot(fx[None, :], fx[:, None]) / df
    bins = np.rint(radius).astype(int)
    n_bins = n // 2 + 1
    mag = np.abs(o)
    keep = bins < n_bins
    sums = np.bincount(bins[keep], weights=mag[keep], minlength=n_bins)
    counts = np.bincount(bins[keep], minlength=n_bins)
    return np.arange(n_bins) * df, sums / np.maximum(counts, 1)


def encircled_energy(psf: ArrayLike, pixel_arcmin: float, radii_arcmin: ArrayLike, *, supersample: int = 8) -> np.ndarray:
    """Fraction of the PSF inside each radius (arcmin) around its centroid (module docstring)."""
    p = _psf(psf)
    n = p.shape[0]
    coords = (np.arange(n) - n // 2) * pixel_arcmin
    cy, cx = float(p.sum(axis=1) @ coords), float(p.sum(axis=0) @ coords)
    sub = ((np.arange(supersample) + 0.5) / supersample - 0.5) * pixel_arcmin
    fine = (coords[:, None] + sub[None, :]).ravel()
    dist = np.hypot((fine - cy)[:, None], (fine - cx)[None, :]).ravel()
    weight = (np.repeat(np.repeat(p, supersample, axis=0), supersample, axis=1) / supersample**2).ravel()
    order = np.argsort(dist)
    cumulative = np.concatenate([[0.0], np.cumsum(weight[order])])
    return cumulative[np.searchsorted(dist[order], np.asarray(radii_arcmin, np.float64), side="right")]


@dataclasses.dataclass(frozen=True)
class NeuralCSF:
    """A radial neural contrast sensitivity ``N(f)``: ``sensitivity`` at ``frequencies_cpd`` (cycles/degree,
    increasing from 0), linear in between, 0 beyond the last frequency. Only its shape matters to the
    visual Strehl ratios. ``source`` says where the curve comes from (it is reported with the metrics)."""

    frequencies_cpd: tuple[float, ...]
    sensitivity: tuple[float, ...]
    source: str = "user-supplied"

    def __post_init__(self):
        f, s = np.asarray(self.frequencies_cpd, np.float64), np.asarray(self.sensitivity, np.float64)
        if f.ndim != 1 or f.shape != s.shape or f.size < 2:
            raise ValueError("a NeuralCSF needs matching 1-D frequency and sensitivity tables of at least 2 points")
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(s)) and f[0] == 0.0 and np.all(np.diff(f) > 0)):
            raise ValueError("NeuralCSF frequencies must be finite, start at 0 c/deg and increase")
        if np.any(s < 0) or not np.any(s > 0):
            raise ValueError("NeuralCSF sensitivities must be non-negative and not all zero")

    @classmethod
    def campbell_green(cls, step_cpd: float = 0.1) -> "NeuralCSF":
        """Campbell & Green's (1965) neural CSF for interference fringes, ``10**polyval(``
        :data:`CAMPBELL_GREEN_LOG10_POLY` ``, f)`` tabulated every ``step_cpd`` from 0 to 64 c/deg, 0 beyond —
        the weighting of Thibos et al.'s (2004) visual Strehl ratios, and the default (module docstring)."""
        f = np.arange(0.0, CAMPBELL_GREEN_MAX_CPD + step_cpd / 2, step_cpd)
        s = 10.0 ** np.polyval(CAMPBELL_GREEN_LOG10_POLY, f)
        return cls(tuple(f.tolist()), tuple(s.tolist()), "Campbell & Green 1965 neural CSF (Thibos et al. 2004)")

    @classmethod
    def mannos_sakrison(cls, max_cpd: float = 120.0, step_cpd: float = 0.1) -> "NeuralCSF":
        """Mannos & Sakrison's (1974) CSF ``2.6 (0.0192 + 0.114 f) exp(−(0.114 f)^1.1)``, tabulated (an
        alternative to the default :meth:`campbell_green`; module docstring)."""
        f = np.arange(0.0, max_cpd + step_cpd / 2, step_cpd)
        s = 2.6 * (0.0192 + 0.114 * f) * np.exp(-((0.114 * f) ** 1.1))
        return cls(tuple(f.tolist()), tuple(s.tolist()), "Mannos & Sakrison 1974")

    @classmethod
    def or_default(cls, neural_csf: "NeuralCSF | None") -> "NeuralCSF":
        """``neural_csf``, or the default weighting (:meth:`campbell_green`) when it is None."""
        return cls.campbell_green() if neural_csf is None else neural_csf

    def __call__(self, f_cpd: ArrayLike) -> np.ndarray:
        return np.interp(np.abs(np.asarray(f_cpd, np.float64)), self.frequencies_cpd, self.sensitivity, right=0.0)


@dataclasses.dataclass(frozen=True)
class VisualStrehl:
    """The neurally weighted Strehl ratios of Thibos et al. 2004 (module docstring)."""

    vsx: float
    vsotf: float
    vsmtf: float


def visual_strehl(psf: ArrayLike, diffraction_limited_psf: ArrayLike, pixel_arcmin: float,
                  neural_csf: NeuralCSF | None = None) -> VisualStrehl:
    """VSX, VSOTF and VSMTF of ``psf`` against the diffraction-limited PSF on the same grid, weighted by
    ``neural_csf`` (default :meth:`NeuralCSF.campbell_green`)."""
    csf = NeuralCSF.or_default(neural_csf)
    fx, fy, o = otf(psf, pixel_arcmin)
    _, _, o_dl = otf(diffraction_limited_psf, pixel_arcmin)
    if o.shape != o_dl.shape:
        raise ValueError(f"the PSF {o.shape} and the diffraction-limited PSF {o_dl.shape} must share a grid")
    weight = csf(np.hypot(fx[None, :], fy[:, None]))
    reference = float(np.sum(weight * o_dl.real))
    if not reference > 0:
        raise ValueError("the neural CSF has no weight below this grid's Nyquist frequency")

    def weighted_peak(spectrum):  # max over x of (PSF ⊛ n)(x)
        return float(np.max(np.fft.ifft2(np.fft.ifftshift(spectrum * weight)).real))

    return VisualStrehl(vsx=weighted_peak(o) / weighted_peak(o_dl), vsotf=float(np.sum(weight * o.real)) / reference,
                        vsmtf=float(np.sum(weight * np.abs(o))) / float(np.sum(weight * np.abs(o_dl))))


def cutoff_cpd(pupil_diameter_mm: float, wavelength_nm: float) -> float:
    """The incoherent cutoff frequency D/λ of a circular pupil, cycles/degree."""
    return (pupil_diameter_mm * 1e-3) / (wavelength_nm * 1e-9) * math.pi / 180.0


def diffraction_limited_mtf(f_cpd: ArrayLike, pupil_diameter_mm: float, wavelength_nm: float) -> np.ndarray:
    """``(2/π)(acos ν − ν√(1 − ν²))`` at ``ν = f / f_c`` (0 beyond the cutoff)."""
    nu = np.clip(np.abs(np.asarray(f_cpd, np.float64)) / cutoff_cpd(pupil_diameter_mm, wavelength_nm), 0.0, 1.0)
    return 2.0 / math.pi * (np.arccos(nu) - nu * np.sqrt(1.0 - nu**2))


def airy_encircled_energy(r_arcmin: ArrayLike, pupil_diameter_mm: float, wavelength_nm: float) -> np.ndarray:
    """Rayleigh's ``1 − J0(v)² − J1(v)²``, ``v = π D r / λ``."""
    from scipy.special import j0, j1

    v = math.pi * (pupil_diameter_mm * 1e-3) * (np.asarray(r_arcmin, np.float64) * ARCMIN_IN_MRAD * 1e-3) / (
        wavelength_nm * 1e-9)
    return 1.0 - j0(v) ** 2 - j1(v) ** 2


_WAVEFRONT_CHUNK = 1 << 18  # pupil points per evaluation of wavefront_map_um's basis
_wavefront_chunk = jax.jit(zk.wavefront_um)  # one compiled program per coefficient count


def wavefront_map_um(eye: Eye, defocus_D: float = 0.0, samples: int = 256) -> np.ndarray:
    """The wavefront ``W`` (µm) of ``eye`` plus the defocus ``defocus_D`` (its c(2,0), as the PSFs add it)
    on a ``samples``² cell-centred grid over the pupil, NaN outside it. ANSI frame: columns run to +x,
    rows grow downward (row → −y, README), so the top row is +y."""
    r = eye.pupil_radius_mm
    c = np.array(eye.zernike_um, np.float64)
    c = np.pad(c, (0, max(0, 5 - c.size)))
    c[4] += float(defocus_um_from_diopters(defocus_D, eye.pupil_diameter_mm))
    u = ((np.arange(samples) + 0.5) / samples * 2 - 1) * r
    x = np.tile(u, samples)
    y = np.repeat(-u, samples)
    # The basis is evaluated _WAVEFRONT_CHUNK points at a time (bounded memory), the last chunk padded,
    # so one compiled program serves every grid size (eager evaluation compiled each op per shape).
    pad = -x.size % _WAVEFRONT_CHUNK
    x, y = np.pad(x, (0, pad)), np.pad(y, (0, pad))
    w = np.concatenate([np.asarray(_wavefront_chunk(c, x[a:a + _WAVEFRONT_CHUNK], y[a:a + _WAVEFRONT_CHUNK], r),
                                   np.float64) for a in range(0, x.size, _WAVEFRONT_CHUNK)])
    w = w[:samples * samples].reshape(samples, samples)
    w[u[None, :] ** 2 + u[:, None] ** 2 > r * r] = np.nan
    return w


def wavefront_peak_to_valley_um(eye: Eye, samples: int = 256) -> float:
    """Peak-to-valley of the eye's wavefront over its pupil (µm), on a ``samples``² grid."""
    w = wavefront_map_um(eye, samples=samples)
    return float(np.nanmax(w) - np.nanmin(w))


@dataclasses.dataclass(frozen=True)
class ImageQuality:
    """:func:`image_quality`'s result (every value at the eye's pupil and wavelength)."""

    strehl: float
    mtf_cpd: tuple[float, ...]  # the frequencies mtf is reported at (cycles/degree)
    mtf: tuple[float, ...]  # radial MTF there (the eye's optics, the pixel removed)
    mtf_area_ratio: float  # area under the radial MTF / the diffraction-limited one, up to min(cutoff, 60 cpd)
    ee50_radius_arcmin: float  # radius around the centroid holding half the light
    vsx: float  # visual Strehl ratios (Thibos et al. 2004), weighted by the neural CSF named below
    vsotf: float
    vsmtf: float
    neural_csf: str  # the source of the neural weighting
    logmar: float  # predicted high-contrast acuity (vrr_jax.acuity; inf: not even the chart's top row)
    logmar_corrected: float  # the same through the best spectacles (metric_refraction(metric="acuity"))
    rms_um: float
    peak_to_valley_um: float
    defocus_D: float
    pixel_arcmin: float  # the PSF grid of the encircled energy and the acuity
    psf_method: str  # that PSF's: "wave", or "histogram" when the wavefront is too steep for wave optics
    metric_pupil_samples: int = 0  # Strehl, MTF and visual Strehl: the pupil grid (pupil_metrics) ...
    metric_frequency_step_cpd: float = float("nan")  # ... its OTF's frequency bin ...
    cutoff_cpd: float = float("nan")  # ... which runs to the optical cutoff D/λ ...
    metric_waves_per_sample: float = float("nan")  # ... with at most this much wavefront between samples
    curves: dict = dataclasses.field(default_factory=dict, repr=False)  # mtf_cpd, mtf, mtf_dl; ee_arcmin, ee

    def as_dict(self, curves: bool = False) -> dict:
        """The metrics (and, with ``curves``, the radial MTF and encircled-energy curves) as JSON-ready values."""
        out = dataclasses.asdict(self)
        for name in ("logmar", "logmar_corrected"):
            if not math.isfinite(out[name]):
                out[name] = None  # not even the chart's top row read (JSON has no infinity)
        if not curves:
            out.pop("curves")
        return out

    def summary(self) -> str:
        mtf = ", ".join(f"{m:.3f} at {f:g}" for f, m in zip(self.mtf_cpd, self.mtf))
        geometric = "" if self.psf_method == "wave" else (" (encircled energy and acuity from geometric PSFs: the "
                                                          "wavefront is too steep for wave optics)")
        coarse = (f" — coarse: {self.metric_waves_per_sample:.2f} waves between pupil samples"
                  if self.metric_waves_per_sample > METRIC_WAVES_PER_SAMPLE * 1.01 else "")
        sampling = (f" (Strehl, MTF, visual Strehl from the pupil function on {self.metric_pupil_samples} samples "
                    f"across, MTF bins {self.metric_frequency_step_cpd:.2f} c/deg up to the {self.cutoff_cpd:.0f} c/deg "
                    f"cutoff{coarse})")
        return (f"image quality at {self.defocus_D:+g} D{geometric}: Strehl {self.strehl:.4g}; MTF {mtf} c/deg; "
                f"MTF area / diffraction-limited {self.mtf_area_ratio:.3f}; visual Strehl VSX {self.vsx:.3f}, "
                f"VSOTF {self.vsotf:.3f}, VSMTF {self.vsmtf:.3f}; 50% encircled-energy radius "
                f"{self.ee50_radius_arcmin:.3f} arcmin; wavefront RMS {self.rms_um:.4f} µm, PV {self.peak_to_valley_um:.4f} µm; "
                f"{self.acuity_text()}{sampling}")

    def acuity_text(self) -> str:
        """``"predicted acuity logMAR +0.28 (20/38), best-corrected logMAR +0.26 (20/36)"``."""
        corrected = describe(self.logmar_corrected).removeprefix("predicted acuity ")
        return f"{describe(self.logmar)}, best-corrected {corrected}"


def image_quality(eye: Eye, *, defocus_D: float = 0.0, mtf_cpd=(5.0, 10.0, 20.0, 30.0), key=None,
                  neural_csf: NeuralCSF | None = None, acuity: AcuitySettings | None = None) -> ImageQuality:
    """The metrics of the module docstring for ``eye`` viewing a point ``defocus_D`` from its focus
    (0: its far point is not modelled; the eye as measured, at optical infinity); the visual Strehl
    ratios weighted by ``neural_csf`` (default :meth:`NeuralCSF.campbell_green`); the predicted
    acuity by :func:`vrr_jax.acuity.predicted_acuity` with ``acuity`` settings, of the eye as given
    (unaided when its refractive error is in its coefficients) and best-corrected: through the
    sphero-cylinder of :func:`metric_refraction` with ``metric="acuity"`` in 0.25 D steps (the
    second-order refraction under-corrects an eye with spherical aberration), on its own PSF grid, or
    without a lens where that reads better."""
    csf = NeuralCSF.or_default(neural_csf)
    # The PSF of the encircled energy and the acuity: λ/4D pixels unless the blur plus 16 λ/D of
    # diffraction rings needs more than 129 of them (the acuity model is calibrated on this grid).
    pixel, size = _sampling(eye, np.array([defocus_D]))
    psf, method = _quality_psf(eye, defocus_D, pixel, size, key)
    logmar = predicted_acuity(psf, pixel, acuity).logmar
    # Best-corrected: the cylinder removed, the sphere that reads best in 0.25 D steps, as a subjective
    # refraction finds it (metric_refraction's convention: the PSF at defocus d adds d diopters of
    # myopic error, so the corrected eye sees defocus_D + M).
    corrected = _cylinder_corrected(eye)
    sphere = metric_refraction(eye, metric="acuity", search_D=0.5, step_D=0.25, acuity=acuity).M
    c_pixel, c_size = _sampling(corrected, np.array([defocus_D + sphere]))
    through_lens = predicted_acuity(_quality_psf(corrected, defocus_D + sphere, c_pixel, c_size, key)[0], c_pixel,
                                    acuity).logmar
    logmar_corrected = min(through_lens, logmar)  # no lens is one of the corrections
    # Strehl, MTF and the visual Strehl ratios from the pupil function on a grid fine enough for this
    # wavefront (pupil_metrics): no PSF grid to be too small or too coarse for the blur.
    pm = pupil_metrics(eye, defocus_D, csf, at_cpd=mtf_cpd)
    f, m, m_dl = pm.mtf_cpd, pm.mtf, pm.mtf_dl
    area_ratio = _mtf_area_ratio(f, m, m_dl, eye)
    radii = np.linspace(0.0, psf.shape[0] // 2 * pixel, 400)
    ee = encircled_energy(psf, pixel, radii)
    ee50 = float(np.interp(0.5, ee, radii))
    visual = pm.visual
    thin = max(1, len(f) // 256)  # the curves kept for charts and files: about 256 points
    return ImageQuality(strehl=pm.strehl, mtf_cpd=pm.at_cpd, mtf=pm.mtf_at,
                        mtf_area_ratio=area_ratio, ee50_radius_arcmin=ee50, vsx=visual.vsx, vsotf=visual.vsotf,
                        vsmtf=visual.vsmtf, neural_csf=csf.source, logmar=logmar,
                        logmar_corrected=logmar_corrected,
                        rms_um=float(rms(np.asarray(eye.zernike_um)).total_um),
                        peak_to_valley_um=wavefront_peak_to_valley_um(eye), defocus_D=float(defocus_D),
                        pixel_arcmin=float(pixel), psf_method=method, metric_pupil_samples=pm.pupil_samples,
                        metric_frequency_step_cpd=pm.frequency_step_cpd, cutoff_cpd=pm.cutoff_cpd,
                        metric_waves_per_sample=pm.waves_per_sample,
                        curves={"mtf_cpd": f[::thin].tolist(), "mtf": m[::thin].tolist(), "mtf_dl": m_dl[::thin].tolist(),
                                "ee_arcmin": radii[::4].tolist(), "ee": ee[::4].tolist()})


METRIC_WAVES_PER_SAMPLE = 1 / 8  # the pupil grid of the metrics: at most λ/8 of wavefront between samples
METRIC_MIN_PUPIL_SAMPLES, METRIC_MAX_PUPIL_SAMPLES = 512, 2048


@dataclasses.dataclass(frozen=True)
class PupilMetrics:
    """Strehl ratio, radial MTF and visual Strehl ratios from the pupil function itself (see
    :func:`pupil_metrics`), with the sampling they were computed on."""

    strehl: float
    mtf_cpd: np.ndarray  # the radial MTF's frequencies (cycles/degree, one bin apart, 0 … cutoff)
    mtf: np.ndarray
    mtf_dl: np.ndarray
    at_cpd: tuple[float, ...]  # the frequencies of mtf_at (those up to the cutoff)
    mtf_at: tuple[float, ...]  # the MTF there, averaged around the ring
    visual: VisualStrehl
    pupil_samples: int
    frequency_step_cpd: float
    cutoff_cpd: float
    waves_per_sample: float  # the steepest wavefront step between pupil samples (waves)


def _pupil_field(eye: Eye, defocus_D: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The pupil's amplitude (1 inside the disk) and phase (radians) on an ``n``² cell-centred grid
    (:func:`wavefront_map_um`'s)."""
    w = wavefront_map_um(eye, defocus_D, n)
    inside = np.isfinite(w)
    return inside.astype(np.float64), np.where(inside, 2 * np.pi * w / (eye.wavelength_nm * 1e-3), 0.0)


def _refined_peak(field: np.ndarray, coarse: np.ndarray, m: int, zoom: int = 8, candidates: int = 5) -> float:
    """The PSF's highest value: ``|Σ_u P(u) e^{−2πi u·x}|²`` evaluated ``zoom`` times finer than the FFT
    grid (``m`` points per period) around its ``candidates`` highest samples (a matrix Fourier
    transform of the pupil on a small patch)."""
    n = field.shape[0]
    idx = np.argpartition(coarse.ravel(), -candidates)[-candidates:]  # the highest few, in no order: O(N)
    k = np.arange(n)
    best = float(coarse.max())
    offsets = np.arange(-zoom, zoom + 1) / zoom
    for flat in idx:
        i, j = divmod(int(flat), coarse.shape[1])
        ey = np.exp(-2j * np.pi * np.outer(i + offsets, k) / m)
        ex = np.exp(-2j * np.pi * np.outer(j + offsets, k) / m)
        best = max(best, float(np.max(np.abs(ey @ field @ ex.T) ** 2)))
    return best


def pupil_metrics(eye: Eye, defocus_D: float = 0.0, neural_csf: NeuralCSF | None = None,
                  at_cpd=(5.0, 10.0, 20.0, 30.0)) -> PupilMetrics:
    """Strehl ratio, radial MTF and the visual Strehl ratios of ``eye`` at ``defocus_D``, from its pupil
    function ``P = A exp(2πi W / λ)`` on a grid fine enough for its wavefront: at most λ/8 between
    samples (``METRIC_WAVES_PER_SAMPLE``; 512 … 2048 samples across, the error then stated by
    ``waves_per_sample``).

    * OTF = the pupil's autocorrelation, ``IFFT |FFT P|²`` with P zero-padded to twice its size (exact:
      the circular correlation of the padded pupil is the linear one), every frequency up to the
      cutoff D/λ one bin ``D / (N λ)`` apart — no PSF grid, so nothing is lost to a grid too small
      or too coarse for the blur.
    * Strehl = the PSF's highest value over the diffraction-limited peak ``(Σ A)²``: the PSF's samples
      at λ/2D (``|FFT P|²``), the highest refined 8× finer by a matrix Fourier transform.
    * The MTF at each of ``at_cpd``: the mean of ``|OTF|`` around the circle of that radius (cubic
      interpolation between bins; an astigmatic MTF varies around the ring); the radial curve: the
      mean over annuli one bin wide.
    * VSOTF / VSMTF / VSX (Thibos et al. 2004): the module docstring's sums, over this OTF.
    """
    import scipy.fft as sfft

    csf = NeuralCSF.or_default(neural_csf)
    d = eye.pupil_diameter_mm
    p = _pupil_psf(eye, defocus_D)
    n, amplitude, field, psf = p.samples, p.amplitude, p.field, p.psf
    m = 2 * n
    cutoff = cutoff_cpd(d, eye.wavelength_nm)
    step = cutoff / n  # the OTF's frequency bin (dx / λ cycles per radian, in c/deg)
    peak_dl = float(amplitude.sum()) ** 2
    strehl = _refined_peak(field.astype(np.complex128), psf, m) / peak_dl
    def half_plane_otf(intensity):  # the OTF's half plane (the PSF is real: o(−f) = o(f)*), 1 at f = 0
        spectrum = sfft.rfft2(intensity, workers=-1)
        return spectrum / spectrum[0, 0].real

    o = half_plane_otf(psf)
    # The diffraction-limited OTF by the same route (an aberration-free eye scores exactly 1; the
    # analytic (2/π)(acos ν − ν√(1 − ν²)) differs from this discretised pupil's by < 1e-5).
    o_dl = half_plane_otf(np.abs(sfft.fft2(amplitude.astype(np.complex64), s=(m, m), workers=-1)) ** 2).real
    ky = np.fft.fftfreq(m, d=1.0 / m)[:, None]
    kx = np.arange(m // 2 + 1)[None, :]
    radius = np.hypot(kx, ky)  # in bins
    half = np.broadcast_to(np.where((kx == 0) | (kx == m // 2), 1.0, 2.0), radius.shape)  # each column's weight in full-plane sums
    bins = np.rint(radius).astype(int)
    n_bins = n + 1
    keep = bins < n_bins
    counts = np.maximum(np.bincount(bins[keep], weights=half[keep], minlength=n_bins), 1e-300)

    def radial(x):
        return np.bincount(bins[keep], weights=(half * np.abs(x))[keep], minlength=n_bins) / counts

    w = csf(radius * step) * half
    vsx = float(np.max(sfft.irfft2(o * csf(radius * step), s=(m, m), workers=-1))) / (float(np.sum(w * o_dl)) / m**2)
    visual = VisualStrehl(vsx=vsx, vsotf=float(np.sum(w * o.real) / np.sum(w * o_dl)),
                          vsmtf=float(np.sum(w * np.abs(o)) / np.sum(w * o_dl)))
    at = tuple(float(f) for f in at_cpd if f <= cutoff)
    from scipy.ndimage import map_coordinates, spline_filter

    mag = np.fft.fftshift(np.abs(o), axes=0)  # rows: ky from −n to n − 1; columns: kx from 0 to n
    # The cubic spline's coefficients once for every circle: what map_coordinates(mag, …, order=3,
    # mode="nearest") computes on each call (the input edge-padded by 12, then filtered), so the same numbers.
    pad = 12
    coefficients = spline_filter(np.pad(mag, pad, mode="edge"), 3, output=np.float64, mode="nearest")
    mtf_at = []
    for f in at:  # |OTF| interpolated (cubic) on the circle of radius f, averaged over its half
        t = np.linspace(-np.pi / 2, np.pi / 2, 721)
        r = f / step
        ring = map_coordinates(coefficients, [r * np.sin(t) + n + pad, r * np.cos(t) + pad], order=3, mode="nearest",
                               prefilter=False, output=mag.dtype)
        mtf_at.append(float(np.mean(ring)))
    return PupilMetrics(strehl=float(strehl), mtf_cpd=np.arange(n_bins) * step, mtf=radial(o), mtf_dl=radial(o_dl),
                        at_cpd=at, mtf_at=tuple(mtf_at), visual=visual, pupil_samples=n, frequency_step_cpd=float(step), cutoff_cpd=float(cutoff),
                        waves_per_sample=p.waves_per_sample)


@dataclasses.dataclass(frozen=True)
class _PupilPSF:
    """An eye's pupil function on the metrics' grid and its PSF (:func:`_pupil_psf`)."""

    samples: int  # pupil samples across
    amplitude: np.ndarray  # [n, n], 1 inside the disk
    field: np.ndarray  # [n, n] complex64, A exp(2πi W/λ)
    psf: np.ndarray  # [2n, 2n] |FFT P|² at λ/2D, peak (Σ A)² when unaberrated, its reference point at index 0
    waves_per_sample: float  # the steepest wavefront step between pupil samples (waves)


def _pupil_psf(eye: Eye, defocus_D: float) -> _PupilPSF:
    """The pupil function on a grid with at most λ/8 of wavefront between samples (within the metrics'
    bounds, an even count) and its PSF zero-padded to twice its size — what :func:`pupil_metrics` and
    :func:`otf_profile` both start from."""
    import scipy.fft as sfft

    g = float(max_ray_angle_mrad(eye, np.array([defocus_D])))  # max |∇W| (µm/mm)
    waves_across = eye.pupil_diameter_mm * g / (eye.wavelength_nm * 1e-3)
    n = int(np.clip(int(math.ceil(waves_across / METRIC_WAVES_PER_SAMPLE)), METRIC_MIN_PUPIL_SAMPLES,
                    METRIC_MAX_PUPIL_SAMPLES))
    n += n % 2
    amplitude, phase = _pupil_field(eye, defocus_D, n)
    field = (amplitude * np.exp(1j * phase)).astype(np.complex64)
    psf = np.abs(sfft.fft2(field, s=(2 * n, 2 * n), workers=-1)) ** 2
    return _PupilPSF(n, amplitude, field, psf, float(waves_across / n))


def otf_profile(eye: Eye, f_cpd: ArrayLike, angle_deg: float, defocus_D: float = 0.0) -> np.ndarray:
    """The OTF (complex) along one direction of the frequency plane, ``OTF(f cos a, f sin a)`` at ``f_cpd``
    (cycles/degree) for a grating whose bars vary along ``angle_deg`` from +x (0: along x, the sagittal
    direction of an on-axis point in a lens designer's terms; 90: along y, the tangential one); 0 beyond
    the cutoff. The PSF is :func:`pupil_metrics`'s (``|FFT P|²`` at λ/2D on twice the pupil grid, its
    reference point at the origin, so the OTFs of one eye at several wavelengths or defocus values add as
    their PSFs do), and the OTF is its Fourier sum evaluated at each frequency directly,
    ``Σ_x PSF(x) e^{−2πi f·x}``: exact at the FFT's bins and the trigonometric interpolation between them."""
    p = _pupil_psf(eye, defocus_D)
    n, m = p.samples, 2 * p.samples
    psf = p.psf.astype(np.float64) / p.psf.sum()
    step = cutoff_cpd(eye.pupil_diameter_mm, eye.wavelength_nm) / n  # c/deg per OTF bin
    f = np.asarray(f_cpd, np.float64).ravel()
    a = math.radians(angle_deg)
    k = np.fft.fftfreq(m, d=1.0 / m)  # PSF sample index, centred on the origin
    # rows of the pupil grid run toward −y, so the OTF's row frequency is −f_y
    e_row = np.exp(-2j * np.pi * np.outer(-f * math.sin(a) / step, k) / m)
    e_col = np.exp(-2j * np.pi * np.outer(f * math.cos(a) / step, k) / m)
    out = np.einsum("fr,rc,fc->f", e_row, psf, e_col, optimize=True)
    return np.where(f <= n * step, out, 0.0).reshape(np.shape(f_cpd))


def polychromatic_otf_profile(eye: Eye, f_cpd: ArrayLike, angle_deg: float, wavelengths_nm: ArrayLike,
                              weights: ArrayLike, *, focus_nm: float | None = None,
                              defocus_D: float = 0.0) -> np.ndarray:
    """The OTF along one direction (:func:`otf_profile`) of light of several wavelengths, weighted:
    ``Σ_λ w_λ OTF_λ(f) / Σ_λ w_λ`` — the OTF of the PSF ``Σ w_λ PSF_λ / Σ w_λ`` (each PSF of unit volume).

    ``weights`` (one per wavelength, ≥ 0): the light's spectrum times the detector's sensitivity (for a
    cone class and an equal-energy light: the cone fundamental in energy units). Each wavelength sees the
    eye's wavefront (taken as achromatic) plus its longitudinal chromatic defocus relative to ``focus_nm``
    (default: the eye's measurement wavelength, the one in focus), Thibos et al.'s chromatic eye
    (:func:`vrr_jax.pupil.chromatic_defocus_D`), and diffraction at its own wavelength."""
    from .pupil import chromatic_defocus_D

    lam = np.asarray(wavelengths_nm, np.float64).ravel()
    w = np.asarray(weights, np.float64).ravel()
    if lam.size == 0 or w.shape != lam.shape:
        raise ValueError(f"need one weight per wavelength, got {w.size} weights for {lam.size} wavelengths")
    if not (np.all(np.isfinite(w)) and np.all(w >= 0) and w.sum() > 0):
        raise ValueError("weights must be finite, non-negative and not all zero")
    if not np.all((lam > 0) & np.isfinite(lam)):
        raise ValueError("wavelengths_nm must be positive")
    focus = eye.wavelength_nm if focus_nm is None else float(focus_nm)
    total = np.zeros(np.shape(f_cpd), np.complex128)
    for wavelength, weight in zip(lam, w):
        if weight > 0:
            at = dataclasses.replace(eye, wavelength_nm=float(wavelength))
            total = total + weight * otf_profile(at, f_cpd, angle_deg,
                                                 defocus_D + float(chromatic_defocus_D(wavelength, focus)))
    return total / w.sum()


def mtf_profile(eye: Eye, f_cpd: ArrayLike, angle_deg: float, defocus_D: float = 0.0) -> np.ndarray:
    """The MTF along one direction: ``|OTF|`` of :func:`otf_profile`."""
    return np.abs(otf_profile(eye, f_cpd, angle_deg, defocus_D))


def _quality_psf(eye: Eye, defocus_D: float, pixel: float, size: int, key) -> tuple[np.ndarray, str]:
    """The eye's PSF at ``defocus_D`` on the given grid: wave optics, or geometric (histogram, 4·10⁶ rays)
    when the wavefront is too steep to sample the pupil — as the renderer would."""
    common = dict(pixel_arcmin=pixel, size=size, on_clip="ignore")
    try:
        return np.asarray(psf_stack(eye, [defocus_D], method="wave", **common).psfs[0], np.float64), "wave"
    except ValueError:
        k = jax.random.key(0) if key is None else key
        stack = psf_stack(eye, [defocus_D], method="histogram", n_rays=4_000_000, key=k, noise_tolerance=1.0, **common)
        return np.asarray(stack.psfs[0], np.float64), "histogram"


def _cylinder_corrected(eye: Eye) -> Eye:
    """The eye with its second-order astigmatism (j = 3, 5) removed; its defocus (j = 4) kept."""
    z = np.array(eye.zernike_um, dtype=np.float64)
    z[[j for j in (3, 5) if j < z.size]] = 0.0
    return eye.with_zernike(z)


def _diffraction_limited(eye: Eye) -> Eye:
    """The aberration-free eye of the same pupil and wavelength (the Strehl and MTF reference)."""
    return Eye(np.zeros_like(np.asarray(eye.zernike_um)), eye.pupil_diameter_mm, eye.wavelength_nm)


def _sampling(eye: Eye, defocus_D: np.ndarray) -> tuple[float, int]:
    """(pixel_arcmin, size) for wave PSFs of ``eye`` at ``defocus_D``: λ/4D pixels unless the blur plus
    16 λ/D of diffraction rings needs more than 129 of them."""
    lam, d = float(eye.wavelength_nm), float(eye.pupil_diameter_mm)
    quarter = lam * 1e-9 / (d * 1e-3) / 4 * 1e3 / ARCMIN_IN_MRAD  # λ/4D in arcmin
    reach = float(max_ray_angle_mrad(eye, np.atleast_1d(defocus_D))) / ARCMIN_IN_MRAD + 16 * 4 * quarter
    pixel = max(quarter, reach / 64.0)
    return pixel, 2 * int(math.ceil(reach / pixel)) + 1


def _mtf_area_ratio(f: np.ndarray, mtf: np.ndarray, mtf_dl: np.ndarray, eye: Eye) -> float:
    """Area under the radial MTF over the diffraction-limited one's, up to min(cutoff, 60 c/deg)."""
    inside = f <= min(cutoff_cpd(eye.pupil_diameter_mm, eye.wavelength_nm), 60.0, f[-1])
    return float(np.trapezoid(mtf[inside], f[inside]) / np.trapezoid(mtf_dl[inside], f[inside]))


def metric_refraction(eye: Eye, *, metric: str = "mtf_area", search_D: float = 1.5, step_D: float = 0.05,
                      acuity: AcuitySettings | None = None):
    """The refraction whose sphere maximises ``metric`` (``"mtf_area"``, ``"strehl"``, ``"vsx"``, the
    visual Strehl ratio with the default neural weighting, or ``"acuity"``, the predicted logMAR of
    :mod:`vrr_jax.acuity` — slower, use coarser ``step_D``, as a subjective refraction would; the best
    step is returned, unrefined; ``acuity`` its settings) for a distant
    object with the eye's second-order cylinder corrected, searched over ``M ± search_D`` of the
    second-order and paraxial refractions in ``step_D`` steps (one batch of wave PSFs) and refined by
    a parabola through the best three; J0 and J45 from the second-order terms (higher-order m = ±2
    terms are left where they are). Returns a :class:`vrr_jax.clinical.Refraction`."""
    if metric not in ("mtf_area", "strehl", "vsx", "acuity"):
        raise ValueError(f"metric must be 'mtf_area', 'strehl', 'vsx' or 'acuity', got {metric!r}")
    second = refraction(eye.zernike_um, eye.pupil_diameter_mm)
    centre = paraxial_refraction(eye.zernike_um, eye.pupil_diameter_mm)
    lo, hi = min(second.M, centre.M) - search_D, max(second.M, centre.M) + search_D
    # The PSF at defocus d adds d diopters of myopic error; the correction that best cancels the eye's
    # own is d = M (a −2 D myope sees a 0.5 m object, d = −2, sharply).
    # The sphere is chosen with the cylinder corrected (its second-order value): uncorrected, the
    # metric could prefer a focal line to the circle of least confusion.
    corrected = _cylinder_corrected(eye)
    trial = np.arange(lo, hi + 1e-9, step_D)
    pixel, size = _sampling(corrected, trial)
    common = dict(pixel_arcmin=pixel, size=size, method="wave", on_clip="ignore")
    psfs = np.asarray(psf_stack(corrected, trial, **common).psfs, np.float64)
    free = np.asarray(psf_stack(_diffraction_limited(eye), [0.0], **common).psfs[0], np.float64)
    if metric == "strehl":
        score = np.array([strehl_ratio(p, free) for p in psfs])
    elif metric == "vsx":
        csf = NeuralCSF.or_default(None)
        score = np.array([visual_strehl(p, free, pixel, csf).vsx for p in psfs])
    elif metric == "acuity":  # the predicted logMAR, lower is better (a chart not read at all: 3)
        score = np.array([-min(predicted_acuity(p, pixel, acuity).logmar, 3.0) for p in psfs])
    else:
        f, m_dl = radial_mtf(free, pixel)
        score = np.array([_mtf_area_ratio(f, radial_mtf(p, pixel)[1], m_dl, eye) for p in psfs])
    if metric == "acuity":  # a step function of the sphere: the best step, the most plus among equals (as a
        # subjective refraction ends), no parabola
        best = float(trial[np.flatnonzero(score >= score.max() - 1e-9)[-1]])
        return Refraction.from_power_vector(best, second.J0, second.J45)
    i = int(np.clip(np.argmax(score), 1, len(trial) - 2))
    y0, y1, y2 = score[i - 1:i + 2]
    curvature = y0 - 2 * y1 + y2
    best = trial[i] + (0.5 * step_D * (y0 - y2) / curvature if curvature < 0 else 0.0)
    return Refraction.from_power_vector(float(best), second.J0, second.J45)
