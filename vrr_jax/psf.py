r"""Object-space depth PSFs: ray histogram, differentiable soft splat and wave optics, one interface.

Conventions (pinned by ``tests/test_psf.py``)
---------------------------------------------
* **Angles.** PSF pixels are object-space visual angles, square, ``pixel_arcmin`` wide
  (1 arcmin = 0.290888 mrad). The PSF centre (zero angle) is pixel ``(size//2, size//2)``.
* **Arrays.** ``[row, col]`` with rows growing downward: +x = +col, +y = −row.
* **Defocus of a layer.** A layer at distance ``d`` seen by an eye focused at ``focus_m`` has
  dioptric error ``defocus_D = 1/focus_m − 1/d`` (accommodation 1/focus_m on top of the measured
  refraction). It adds ``c(2,0) = defocus_D R²/(4√3)`` µm to the eye's wavefront (R = pupil radius
  in mm), i.e. ``W_total = W_eye + defocus_D r²/2`` (+ piston), so ``∇W_total = ∇W_eye + defocus_D·u``
  mrad at pupil point u (mm). Positive defocus_D acts like extra myopia: a −2 D myope
  (c(2,0) > 0) focused at infinity sees 0.5 m sharp (defocus_D = −2 cancels it).
* **Rays.** The ray through pupil point u lands at angle ``+∇W_total(u)`` (µm/mm = mrad). This
  agrees with the wave-optics PSF ``|F[A exp(+2πi W/λ)]|²`` (prysm, HCIPy, dLux): a tilt
  ``W = a·x`` moves the PSF by ``+a`` mrad toward +x in both.
* **Frames.** ``frame="pupil"`` (default) draws the PSF in the ANSI pupil frame: +x is the
  *examiner's* right as they face the eye, +y up. The subject looks the other way, so in the
  subject's own visual field the examiner's right is the subject's *left*: ``frame="subject"``
  mirrors x (col → −x) and is what the renderer uses to show what the person sees. Vertical is
  the same in both. Example: positive vertical coma c(3,−1) > 0 puts the bright core below the
  centre and the flare upward (+y, toward row 0) in both frames; positive horizontal coma c(3,1)
  flares toward +col in the pupil frame and toward −col (the subject's left) in the subject frame.

Methods (``method=``)
---------------------
* ``"histogram"`` — ``n_rays`` (≥ 10⁶ by default) pupil rays per depth, jittered-stratified by
  default (:func:`vrr_jax.pupil.stratified_disc`; ``sampling="random"`` or ``"grid"`` for
  comparison), binned to the nearest pixel by an integer scatter-add (one depth at a time, so the
  histogram stays in cache), in chunks of ~2.6·10⁵ rays so memory stays bounded whatever ``n_rays``. The same rays serve every depth (only ``defocus_D·u``
  changes), so the eye's gradient is evaluated once per ray. Fast, not differentiable. Knob: ``n_rays``.
* ``"splat"`` — each ray spreads over its 4 nearest deposit cells with bilinear weights: a continuous
  function of the ray angles, so the PSF is differentiable in ``eye.zernike_um``. The deposit grid
  is ``splat_supersample``× finer than the pixels (default :func:`splat_supersample_for`: 16× for
  small grids down to 1× for the largest) and is summed into pixels: in expectation the histogram's
  pixel integral blurred by a box ``1/splat_supersample`` pixels wide (L1 against converged rays
  ≤ 0.01 at the default, ``tests/test_psf.py``). Knobs: ``n_rays``, ``splat_supersample``.
* ``"wave"`` — the pupil function ``P = A exp(2πi W_total/λ)`` sampled on ``pupil_samples²``
  points. Its intensity PSF is the trigonometric polynomial ``I(θ) = Σ_d R[d] e^{−2πi θ·d du/λ}``
  over the pupil's autocorrelation ``R`` (the OTF, by FFT), so the *pixel integral* is exact:
  each lag is multiplied by the pixel's sinc, ``sinc(d_x du p/λ) sinc(d_y du p/λ)``, and a matrix
  Fourier transform (Soummer et al. 2007) evaluates the result at the pixel centres. Since
  ``R = F⁻¹|F P|²`` (zero-padded to ``2n``, so no lag wraps), the sum is taken over the pupil's power
  spectrum ``|S|²`` instead, ``I = Re(g_y |S|² g_xᵀ)`` with ``g = F⁻¹`` of each axis' sinc-weighted
  transform kernel: the same sum reordered, one FFT per PSF, and one per tangent (BENCHMARKS). Includes
  diffraction; optional polychromatic sum with the eye's chromatic defocus. Knob:
  ``pupil_samples``. (``oversample=k`` instead point-samples ``k×k`` amplitudes per pixel and
  averages them — the midpoint rule, kept for the speed/accuracy study.)

Every slice sums to 1 over the grid. The fraction of energy that fell outside the grid is
measured (``PSFStack.lost_fraction``) and, above ``clip_tolerance``, warned about or raised
(``on_clip``) — never dropped silently. ``size=None`` picks a grid that holds ≥ 99.9% of the energy:
all rays for the ray methods; for wave optics the geometric extent plus ``WAVE_ENERGY_MARGIN_AIRY``
λ/D, so the diffraction tail outside stays below 0.09%. A sampled pupil's PSF is periodic (period
λ/du), so the tail beyond one period folds back onto the grid instead of being counted as lost;
the wave ``lost_fraction`` is therefore the larger of the measured loss and the analytic tail
outside the grid, ``0.1824 λ / (D (a − r_geo))`` (a the grid's half-width, r_geo the geometric
radius).
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from collections.abc import Callable
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .messages import warn
from . import zernike as zk
from .eye import Eye
from .settings import AUTO, PSFSettings
from .units import ARCMIN_IN_MRAD
from .pupil import STILES_CRAWFORD_RHO_PER_MM2, chromatic_defocus_D, stiles_crawford_intensity, stratified_disc

__all__ = [
    "PSFStack",
    "psf_stack",
    "dispatch_psf_stack",
    "ospsf",
    "psf_grid_size",
    "max_ray_angle_mrad",
    "grid_size_for_angle",
    "splat_supersample_for",
    "airy_radius_arcmin",
    "defocus_for_depth",
    "METHODS",
]

METHODS = ("histogram", "splat", "wave")
CHUNK_RAYS = 1 << 18
# Diffraction tails. Far from the core a pupil's PSF falls as I(θ) ≈ λ/(π³ D θ³) per steradian
# (the Airy asymptote, 1 − EE(θ) ≈ 2λ/(π² D θ) outside a circle of radius θ), so the energy
# outside a square of half-width a is ∫dφ λ/(π³ D r(φ)) = 4√2 λ / (π³ D a) = WAVE_TAIL_COEFFICIENT λ/(D a).
WAVE_TAIL_COEFFICIENT = 4.0 * math.sqrt(2.0) / math.pi**3  # 0.1824
WAVE_GRID_LOST_FRACTION = 9e-4  # size=None's wave grid leaves at most this outside (≤ 0.1% as promised)
WAVE_ENERGY_MARGIN_AIRY = WAVE_TAIL_COEFFICIENT / WAVE_GRID_LOST_FRACTION  # ≈ 203 λ/D beyond the geometric edge
MAX_PUPIL_SAMPLES = 2048


def defocus_for_depth(depth_m, focus_m=math.inf):
    """``defocus_D = 1/focus_m − 1/depth_m`` (infinities allowed; positive = acts like myopia)."""
    return 1.0 / np.asarray(focus_m, dtype=np.float64) - 1.0 / np.asarray(depth_m, dtype=np.float64)


def airy_radius_arcmin(pupil_diameter_mm: float, wavelength_nm: float) -> float:
    """First zero of the Airy pattern, 1.22 λ/p, in arcmin."""
    return 1.22 * (wavelength_nm * 1e-9) / (pupil_diameter_mm * 1e-3) * 1000.0 / ARCMIN_IN_MRAD


@dataclasses.dataclass(frozen=True)
class PSFStack:
    """PSFs ``[L, size, size]`` (each summing to 1) and what is known about their accuracy.

    ``lost_fraction[l]``: energy that fell outside the grid (before renormalization); for wave
    optics the larger of what the sampled pupil lost (plus its folded periodic tails) and the
    continuous pupil's analytic diffraction tail outside the grid.
    ``relative_noise[l]``: ray methods — i.i.d. estimate of the RMS histogram noise relative to the
    PSF's RMS (an upper bound for stratified rays); 0 for wave optics.
    ``rms_radius_arcmin[l]``: geometric RMS spot radius (ray methods) or NaN (wave).
    """

    psfs: Float[Array, "L size size"]
    defocus_D: np.ndarray
    pixel_arcmin: float
    method: str
    frame: str
    lost_fraction: Array
    relative_noise: Array
    rms_radius_arcmin: Array
    n_rays: int = 0
    pupil_samples: int = 0
    oversample: int = 0  # wave: 0 = exact pixel integration (sinc on the OTF), k = k×k midpoint samples
    grid_energy: Array | None = None  # wave: energy of the sampled pupil's PSF on the grid, before renormalization

    # --- an OSPSF: a stack on a uniform dioptric grid serves every depth and focus by re-indexing ----
    def index(self, defocus_D: ArrayLike) -> np.ndarray:
        """Nearest slice for each dioptric error (a stack on a uniform grid, e.g. :func:`ospsf`);
        outside the stack's range is an error."""
        grid = np.asarray(self.defocus_D, dtype=np.float64)
        step = float(grid[1] - grid[0]) if grid.size > 1 else 1.0
        if grid.size > 1 and not np.allclose(np.diff(grid), step, rtol=1e-6, atol=1e-9):
            raise ValueError("index/at/for_depths need a stack on a uniform dioptric grid (see ospsf)")
        d = np.asarray(defocus_D, dtype=np.float64)
        k = np.rint((d - grid[0]) / step).astype(int)
        bad = (k < 0) | (k >= grid.size) | ~np.isfinite(d)
        if np.any(bad):
            raise ValueError(f"defocus {np.unique(d[bad])[:5]} D is outside this OSPSF's range "
                             f"[{grid[0] - step / 2:+.3f}, {grid[-1] + step / 2:+.3f}] D")
        return k

    def at(self, defocus_D: ArrayLike) -> Float[Array, "... size size"]:
        """The slices nearest ``defocus_D`` (re-indexing, no recomputation)."""
        return self.psfs[jnp.asarray(self.index(defocus_D))]

    def for_depths(self, depth_m: ArrayLike, focus_m: float = math.inf) -> Float[Array, "... size size"]:
        """PSFs for layers at ``depth_m`` with the eye focused at ``focus_m`` (re-indexing only)."""
        return self.at(defocus_for_depth(depth_m, focus_m))


# ---------------------------------------------------------------------------------------------
# Ray methods
# ---------------------------------------------------------------------------------------------
@jax.custom_jvp
def _not_differentiable(zernike_um):
    """Identity whose derivative is an error: nearest-pixel binning has zero gradient almost
    everywhere, so ``jax.grad`` through a histogram PSF would return exact zeros, silently."""
    return zernike_um


@_not_differentiable.defjvp
def _not_differentiable_jvp(primals, tangents):
    raise ValueError("method='histogram' PSFs are not differentiable (nearest-pixel binning has zero gradient "
                     "almost everywhere, so jax.grad would return zeros): use psf_method='splat' or 'wave' to "
                     "differentiate in the Zernike coefficients")


@partial(jax.jit, static_argnames=("pupil_radius_mm", "pixel_mrad", "size", "n_side", "rows_per_chunk", "splat",
                                   "sc_rho", "x_sign", "sampling", "sub"))
def _ray_psfs(zernike_um, defocus_D, key, *, pupil_radius_mm, pixel_mrad, size, n_side, rows_per_chunk, splat,
              sc_rho, x_sign, sampling, sub=1):
    grad = zk.wavefront_gradient_fn(zernike_um, pupil_radius_mm)
    n_depths = defocus_D.shape[0]
    fine = size * sub  # splat: deposit on a sub× finer grid, then sum sub×sub blocks into pixels
    plane = fine * fine
    centre = size // 2
    dtype = zernike_um.dtype
    counting = not splat and not sc_rho  # unit weights: integer counts scatter ~3x faster on CPU
    acc_dtype = jnp.int32 if counting else dtype

    def deposit(hist, col, row, weight):
        inside = (col >= 0) & (col < fine) & (row >= 0) & (row < fine)
        idx = jnp.where(inside, row * fine + col, plane)  # slot `plane` collects the rays off the grid
        return hist.at[idx].add(1 if counting else weight)

    def body(carry, chunk):
        acc, sums = carry
        x, y = stratified_disc(key, n_side, rows=(chunk * rows_per_chunk, rows_per_chunk), dtype=dtype,
                               jitter=sampling != "grid", stratify=sampling != "random")
        x, y = x * pupil_radius_mm, y * pupil_radius_mm
        w = stiles_crawford_intensity(jnp.hypot(x, y), sc_rho) if sc_rho else jnp.ones_like(x)
        gx, gy = grad(x, y)
        gx, x_ = x_sign * gx, x_sign * x
        # Pixel coordinates col = col0 + D·dcol, row = row0 + D·drow (per ray, shared by every depth).
        col0, dcol = gx / pixel_mrad + centre, x_ / pixel_mrad
        row0, drow = centre - gy / pixel_mrad, -y / pixel_mrad

        def one_depth(d):  # one depth at a time: its histogram stays in cache (4x faster than one big scatter)
            # Two independent scatters into two histograms, summed: XLA runs them side by side on two cores
            # (the 720p ramp's 11 PSFs: 58 -> 49 ms); integer counts are unchanged, float weights round.
            zero = jnp.zeros(plane + 1, acc_dtype)
            col, row = col0 + d * dcol, row0 + d * drow
            if splat:
                col, row = (col + 0.5) * sub - 0.5, (row + 0.5) * sub - 0.5  # fine-grid coordinates
                c0, r0 = jnp.floor(col), jnp.floor(row)
                fc, fr = col - c0, row - r0
                c0i, r0i = c0.astype(jnp.int32), r0.astype(jnp.int32)
                upper = deposit(deposit(zero, c0i, r0i, w * (1 - fc) * (1 - fr)), c0i + 1, r0i, w * fc * (1 - fr))
                lower = deposit(deposit(zero, c0i, r0i + 1, w * (1 - fc) * fr), c0i + 1, r0i + 1, w * fc * fr)
                return upper + lower
            ci, ri = jnp.floor(col + 0.5).astype(jnp.int32), jnp.floor(row + 0.5).astype(jnp.int32)
            half = ci.shape[0] // 2
            return deposit(zero, ci[:half], ri[:half], w[:half]) + deposit(zero, ci[half:], ri[half:], w[half:])

        acc = acc + jax.lax.map(one_depth, defocus_D)
        sums = sums + (jnp.stack([jnp.sum(w), jnp.sum(w * w)]) if sc_rho else 0.0)
        return (acc, sums), None

    acc0 = jnp.zeros((n_depths, plane + 1), acc_dtype)
    n_total = n_side * n_side
    (acc, sums), _ = jax.lax.scan(body, (acc0, jnp.zeros(2, dtype)), jnp.arange(n_side // rows_per_chunk))
    total, sum_w2 = (sums[0], sums[1]) if sc_rho else (jnp.asarray(n_total, dtype), jnp.asarray(n_total, dtype))
    psf = acc[:, :plane].reshape(n_depths, size, sub, size, sub).sum(axis=(2, 4)).astype(dtype)
    captured = psf.sum(axis=(1, 2))
    psf = psf / jnp.where(captured > 0, captured, 1.0)[:, None, None]
    lost = jnp.clip(1.0 - captured / total, 0.0, 1.0)  # float32 rounding must not report negative loss
    n_eff = total**2 / sum_w2
    # Multinomial counts: E[sum p̂²] = sum p² + (1 - sum p²)/N, so de-bias before using it.
    p2_hat = jnp.sum(psf * psf, axis=(1, 2))
    p2 = jnp.maximum((p2_hat - 1.0 / n_eff) / (1.0 - 1.0 / n_eff), 1.0 / (size * size))
    rel_noise = jnp.sqrt(jnp.clip(1.0 - p2, 0.0) / n_eff / p2)
    # Geometric RMS radius of the captured rays (grid moments, the pixel's own variance removed).
    offsets = (jnp.arange(size, dtype=dtype) - centre) * pixel_mrad / ARCMIN_IN_MRAD
    px = psf.sum(axis=1) @ offsets, psf.sum(axis=2) @ offsets
    pxx = psf.sum(axis=1) @ offsets**2 + psf.sum(axis=2) @ offsets**2
    # The pixel's own variance (1/12 px² per axis), plus for the splat its deposit's box of 1/sub px.
    pixel_var = (2.0 / 12.0) * (1.0 + (1.0 / sub**2 if splat else 0.0)) * (pixel_mrad / ARCMIN_IN_MRAD) ** 2
    rms = jnp.sqrt(jnp.clip(pxx - px[0] ** 2 - px[1] ** 2 - pixel_var, 0.0))
    return psf, lost, rel_noise, rms


# ---------------------------------------------------------------------------------------------
# Wave optics
# ---------------------------------------------------------------------------------------------
def _pupil_amplitude(n: int, supersample: int = 4) -> np.ndarray:
    """Anti-aliased unit-disc amplitude on an n×n grid of cell centres spanning [−1, 1]²."""
    s = (np.arange(n * supersample) + 0.5) / (n * supersample) * 2 - 1
    inside = (s[None, :] ** 2 + s[:, None] ** 2) <= 1.0
    return inside.reshape(n, supersample, n, supersample).mean(axis=(1, 3))


def _pupil_grid(zernike_um, pupil_radius_mm: float, n_pupil: int):
    """``(du, u, W_eye, r²/2)`` on the n×n pupil grid of cell centres (x of columns; y of row a is −u[a])."""
    r = pupil_radius_mm
    du = 2.0 * r / n_pupil
    u = (jnp.arange(n_pupil, dtype=zernike_um.dtype) + 0.5) * du - r
    xx, yy = jnp.meshgrid(u, -u, indexing="xy")
    return du, u, zk.wavefront_um(zernike_um, xx, yy, r), (xx * xx + yy * yy) * 0.5  # defocus_D · r²/2 µm


def _spectral_sum(mono, defocus_D, wavelengths_mm, spectral_weights, lca_D):
    """Σ_λ weight · PSF(defocus + LCA(λ), λ) per depth, renormalized; and the energy off the grid."""
    psf = 0.0
    for lam, weight, lca in zip(wavelengths_mm, spectral_weights, lca_D):
        psf = psf + weight * jax.lax.map(lambda d: mono(d + lca, lam), defocus_D)
    captured = psf.sum(axis=(1, 2))
    return psf / captured[:, None, None], 1.0 - captured


@partial(jax.jit, static_argnames=("pupil_radius_mm", "pixel_rad", "size", "oversample", "n_pupil", "wavelengths_mm",
                                   "spectral_weights", "lca_D", "x_sign"))
def _wave_psfs(zernike_um, defocus_D, amplitude, *, pupil_radius_mm, pixel_rad, size, oversample, n_pupil,
               wavelengths_mm, spectral_weights, lca_D, x_sign):
    dtype = zernike_um.dtype
    du, u, w_eye, r2 = _pupil_grid(zernike_um, pupil_radius_mm, n_pupil)
    centre = size // 2
    t = ((jnp.arange(size * oversample, dtype=dtype) + 0.5) / oversample - 0.5 - centre) * pixel_rad
    theta_x, theta_y = x_sign * t, -t  # columns → ±x, rows → −y

    def mono(defocus, lam_mm):
        w = w_eye + defocus * r2
        field = amplitude * jnp.exp(2j * jnp.pi * (w * 1e-3) / lam_mm)
        ex = jnp.exp(-2j * jnp.pi * theta_x[:, None] * u[None, :] / lam_mm)
        ey = jnp.exp(-2j * jnp.pi * theta_y[:, None] * (-u)[None, :] / lam_mm)
        amp = (ey @ field @ ex.T) * (du * du)
        inten = (amp.real**2 + amp.imag**2).reshape(size, oversample, size, oversample).mean(axis=(1, 3))
        total = lam_mm**2 * jnp.sum(jnp.abs(field) ** 2) * du * du  # Parseval: energy in the whole plane
        return inten * pixel_rad**2 / total

    return _spectral_sum(mono, defocus_D, wavelengths_mm, spectral_weights, lca_D)


@partial(jax.jit, static_argnames=("pupil_radius_mm", "pixel_rad", "size", "n_pupil", "wavelengths_mm",
                                   "spectral_weights", "lca_D", "x_sign"))
def _wave_psfs_exact(zernike_um, defocus_D, amplitude, *, pupil_radius_mm, pixel_rad, size, n_pupil, wavelengths_mm,
                     spectral_weights, lca_D, x_sign):
    """Pixel-integrated wave PSFs: the OTF (pupil autocorrelation) times the pixel sinc, evaluated
    at the pixel centres by a matrix Fourier transform (see the module docstring)."""
    dtype = zernike_um.dtype
    du, _, w_eye, r2 = _pupil_grid(zernike_um, pupil_radius_mm, n_pupil)
    n_fft = 2 * n_pupil  # ≥ 2n − 1: the autocorrelation's lags −(n−1)…n−1 do not wrap
    lag = jnp.asarray(np.fft.fftfreq(n_fft) * n_fft, dtype) * du  # mm, in FFT order
    t = (jnp.arange(size, dtype=dtype) - size // 2) * pixel_rad
    theta_x, theta_y = x_sign * t, -t  # columns → ±x, rows → −y

    def mono(defocus, lam_mm):
        field = amplitude * jnp.exp(2j * jnp.pi * ((w_eye + defocus * r2) * 1e-3) / lam_mm)
        spectrum = jnp.fft.fft2(field, s=(n_fft, n_fft))
        power = spectrum.real**2 + spectrum.imag**2  # |S|²; R = F⁻¹|S|², R[da, db] = Σ P[a+da, b+db] P*[a, b]
        box = jnp.sinc(lag * pixel_rad / lam_mm)  # the pixel's average of each lag's fringe
        # I(θ) = Σ R[da, db] box box exp(2πi (θ_y da − θ_x db) du / λ) (rows of the pupil run along −y)
        # = Re(g_y |S|² g_xᵀ), g = F⁻¹ along the lags of (box · the transform kernel): R is never formed.
        g_y = jnp.fft.ifft(box * jnp.exp(2j * jnp.pi * theta_y[:, None] * lag[None, :] / lam_mm), axis=1)
        g_x = jnp.fft.ifft(box * jnp.exp(-2j * jnp.pi * theta_x[:, None] * lag[None, :] / lam_mm), axis=1)
        inten = (g_y.real @ power @ g_x.real.T - g_y.imag @ power @ g_x.imag.T) * du**4
        total = lam_mm**2 * jnp.sum(jnp.abs(field) ** 2) * du * du  # Parseval: energy in the whole plane
        return inten * pixel_rad**2 / total

    return _spectral_sum(mono, defocus_D, wavelengths_mm, spectral_weights, lca_D)


def _folded_tail(half_width_rad: float, period_rad: float, geometric_radius_rad: float, wavelength_nm: float,
                 pupil_diameter_mm: float) -> float:
    """Energy of the sampled pupil's periodic PSF copies (period ``P = λ/du``) that lands on a grid of
    half-width ``a``: ``∫_grid Σ_{k≠0} I(θ + kP)`` with the tail asymptote ``I = λ/(π³ D r³)``, r
    counted from the geometric edge ``r_geo`` (a lattice sum over |k| ≤ 12 on 24² quadrature points)."""
    a, period = half_width_rad, period_rad
    if period - a - geometric_radius_rad <= 0:
        return 1.0
    lam_over_d = wavelength_nm * 1e-9 / (pupil_diameter_mm * 1e-3)
    t = (np.arange(24) + 0.5) / 24 * 2 * a - a
    k = np.arange(-12, 13) * period
    x = (t[:, None] + k[None, :]).ravel()
    r = np.hypot(x[:, None], x[None, :]) - geometric_radius_rad
    main = np.hypot(t[:, None], t[None, :])  # the k = 0 terms: remove them
    r = r.reshape(24, 25, 24, 25)
    r[:, 12, :, 12] = np.inf
    del main
    density = lam_over_d / math.pi**3 / np.maximum(r, 1e-12) ** 3
    return float(min(1.0, density.sum() * (2 * a / 24) ** 2))


def wave_tail_lost_fraction(size: int, pixel_arcmin: float, pupil_diameter_mm: float, wavelength_nm: float,
                            geometric_radius_mrad: float = 0.0) -> float:
    """Analytic diffraction tail outside a ``size``-pixel square grid: ``0.1824 λ / (D (a − r_geo))``
    with ``a`` the grid's half-width (the Airy asymptote; exact for large a, conservative for
    aberrated PSFs whose core reaches ``r_geo``)."""
    half_rad = 0.5 * size * pixel_arcmin * ARCMIN_IN_MRAD * 1e-3 - geometric_radius_mrad * 1e-3
    lam_over_d = wavelength_nm * 1e-9 / (pupil_diameter_mm * 1e-3)
    if half_rad <= 0:
        return 1.0
    return float(min(1.0, WAVE_TAIL_COEFFICIENT * lam_over_d / half_rad))


# ---------------------------------------------------------------------------------------------
# The interface
# ---------------------------------------------------------------------------------------------
def wave_samples_needed(pupil_diameter_mm: float, max_angle_mrad: float, grid_mrad: float,
                        wavelength_nm: float) -> int:
    """Pupil samples a wave PSF needs: the phase may step < π between samples for ray angles up to
    ``max_angle_mrad`` (|∇W| du < λ/2), and the PSF grid (``grid_mrad`` wide) must fit inside the
    sampled pupil's alias-free angular period λ/du; 10% margin."""
    return int(math.ceil(1.1 * pupil_diameter_mm * max(2.0 * max_angle_mrad, grid_mrad) * 1e-3
                         / (wavelength_nm * 1e-6)))


def default_pupil_samples(needed: int) -> int:
    """The pupil grid chosen for ``needed`` samples: at least 128, rounded up to a multiple of 32."""
    return int(math.ceil(max(128, needed) / 32) * 32)


def _is_traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs)


PUPIL_SCAN_RADII = 48  # radii of the pupil scan for the largest ray angle (× 4 as many azimuths)


def max_ray_angle_mrad(eye: Eye, defocus_D: np.ndarray, n: int = PUPIL_SCAN_RADII) -> float:
    """The largest ray angle, max |∇W_total| (mrad), over the pupil and the depths ``defocus_D`` (a dense
    grid including the rim, ``n`` radii × ``4n`` azimuths): the geometric reach of the PSFs. At
    ``n = 48`` it is within 0.02% of a 400 × 1600 scan for every preset eye at −3…+3 D (measured;
    ``tests/test_psf.py`` holds it to 0.1% of a 384-radius scan), far inside the 3% margin
    :func:`grid_size_for_angle` adds."""
    return float(np.max(_ray_angles_mrad(eye, defocus_D, n), initial=0.0))


def _pupil_scan(pupil_radius_mm: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The points (mm) the ray-angle scans visit: ``n`` radii of equal area plus the rim, ``4n`` azimuths."""
    r = pupil_radius_mm
    rad = np.concatenate([np.sqrt((np.arange(n) + 0.5) / n) * r, [r]])
    th = np.linspace(0, 2 * np.pi, 4 * n, endpoint=False)
    return (rad[:, None] * np.cos(th)).ravel(), (rad[:, None] * np.sin(th)).ravel()


def _ray_angles_mrad(eye: Eye, defocus_D: np.ndarray, n: int = PUPIL_SCAN_RADII) -> np.ndarray:
    """Per depth: max |∇W_total| over the pupil (mrad)."""
    r = eye.pupil_radius_mm
    x, y = _pupil_scan(r, n)
    c = np.asarray(eye.zernike_um, dtype=np.float64)  # float64 NumPy recurrences: stable at any order
    n_max = zk.n_max_for(c.size)
    c = np.pad(c, (0, zk.n_modes(n_max) - c.size))
    bx, by = zk._evaluate(x / r, y / r, n_max, with_grad=True, xp=np)
    gx, gy = bx @ c / r, by @ c / r
    return np.array([float(np.max(np.hypot(gx + d * x, gy + d * y))) for d in np.atleast_1d(defocus_D)])


SPLAT_FINE_GRID_MAX = 520  # fine cells per side of the splat's deposit grid (≤ 2.7·10⁵ cells)
SPLAT_SUPERSAMPLE_MAX = 16


def splat_supersample_for(size: int) -> int:
    """Default sub-pixels per side of the splat's deposit grid: the largest power of two up to
    ``SPLAT_SUPERSAMPLE_MAX`` whose fine grid stays within ``SPLAT_FINE_GRID_MAX`` cells per side
    (16× up to 32-pixel PSFs, 8× up to 65, 4× up to 130, 2× up to 260, then 1×).

    In expectation the splat is the histogram's pixel integral blurred by a box ``1/sub`` pixels
    wide; near focus, where a PSF has sub-pixel caustics, that moves energy across pixel edges at
    first order (L1 against 4·10⁶ converged rays, an in-focus aberrated PSF at 1′: 0.18 at 1×,
    0.020 at 4×, 0.006 at 8×), which biased image fits by up to 2 σ at 4×. The cost is memory per
    depth, not time per ray (each ray still makes four deposits). The finer grid makes the loss
    surface rougher at few rays, so fits start on the 1× model and refine on this one
    (:class:`vrr_jax.inverse.ImageFitter`)."""
    sub = 1
    while sub < SPLAT_SUPERSAMPLE_MAX and size * sub * 2 <= SPLAT_FINE_GRID_MAX:
        sub *= 2
    return sub


def _odd_size(radius_px: float, cap: int = 2049) -> int:
    return int(min(2 * math.ceil(radius_px) + 1, cap))


def grid_size_for_angle(max_angle_mrad: float, pixel_arcmin: float, margin_mrad: float = 0.0) -> int:
    """The odd PSF grid (pixels) that holds ray angles up to ``max_angle_mrad`` plus 3%, and
    ``margin_mrad`` beyond (the one sizing rule of :func:`psf_grid_size` and the fitter)."""
    return _odd_size((1.03 * max_angle_mrad + margin_mrad) / (pixel_arcmin * ARCMIN_IN_MRAD) + 1.5)


def psf_grid_size(eye: Eye, defocus_D: ArrayLike, *, pixel_arcmin: float, method: str = "histogram",
                  lost_fraction: float = WAVE_GRID_LOST_FRACTION, wavelength_nm: float | None = None) -> int:
    """The odd grid (pixels) that ``size=None`` gives: the largest ray angle over the pupil and the
    depths plus 3% (wave optics: plus the diffraction margin that leaves at most ``lost_fraction``
    of the energy outside, ``0.1824 λ/(D lost_fraction)``; λ the longest wavelength)."""
    g_max = max_ray_angle_mrad(eye, np.atleast_1d(np.asarray(defocus_D, dtype=np.float64)))
    margin = 0.0
    if method == "wave":
        lam_nm = eye.wavelength_nm if wavelength_nm is None else wavelength_nm
        margin = _wave_tail_margin_mrad(lam_nm, eye.pupil_diameter_mm, lost_fraction)
    return grid_size_for_angle(g_max, pixel_arcmin, margin)


def _wave_tail_margin_mrad(wavelength_nm: float, pupil_diameter_mm: float,
                           lost_fraction: float = WAVE_GRID_LOST_FRACTION) -> float:
    """The angle beyond the rays that leaves ``lost_fraction`` of a wave PSF's energy outside the grid:
    the Airy tail's ``0.1824 λ/(D · lost_fraction)`` (mrad)."""
    return WAVE_TAIL_COEFFICIENT / lost_fraction * wavelength_nm * 1e-6 / pupil_diameter_mm * 1e3


def _sizing_depths(eye: Eye, d_np: np.ndarray, s: PSFSettings) -> tuple[np.ndarray, tuple[float, ...]]:
    """The defocus values a grid must hold and the wavelengths (nm) it is computed at: with wave
    optics over several wavelengths, each wavelength's chromatic defocus widens the PSF."""
    if s.method == "wave" and s.wavelengths_nm is not None:
        lca_all = np.atleast_1d(chromatic_defocus_D(np.asarray(s.wavelengths_nm), float(eye.wavelength_nm)))
        return np.concatenate([d_np + v for v in lca_all]), tuple(s.wavelengths_nm)
    return d_np, (float(eye.wavelength_nm),)


def psf_stack(eye: Eye, defocus_D: ArrayLike, *, pixel_arcmin: float, key: PRNGKeyArray | None = None,
              pupil_diameter_mm: float | None = None, frame: Literal["pupil", "subject"] = "pupil",
              settings: PSFSettings | None = None, **changes) -> PSFStack:
    """Depth PSFs of ``eye`` for each ``defocus_D`` with diagnostics (see the module docstring).

    ``settings`` (:class:`~vrr_jax.settings.PSFSettings`, default its defaults) holds the method and
    its knobs; keywords named after its fields (``method=``, ``n_rays=``, ``size=`` …) change a copy.
    ``pupil_diameter_mm`` (default: the eye's) may be smaller than measured (the coefficients are
    rescaled exactly); larger is refused. ``frame``: ``"pupil"`` or ``"subject"`` (module docstring).
    Works under ``jax.jit``/``jax.grad``: with ``size=None`` the grid (and the wave pupil grid) holds
    the depths' defocus plus ``trace_allowance_mrad`` of ray angle for the eye, checked inside the
    program (an eye beyond it raises); or give ``size`` (and for ``wave`` ``pupil_samples``). The
    warnings that need concrete values are skipped there (the diagnostics are returned).
    """
    result, report = dispatch_psf_stack(eye, defocus_D, pixel_arcmin=pixel_arcmin, key=key,
                                        pupil_diameter_mm=pupil_diameter_mm, frame=frame, settings=settings, **changes)
    report()
    return result


def dispatch_psf_stack(eye: Eye, defocus_D: ArrayLike, *, pixel_arcmin: float, key: PRNGKeyArray | None = None,
                       pupil_diameter_mm: float | None = None, frame: Literal["pupil", "subject"] = "pupil",
                       settings: PSFSettings | None = None, **changes) -> tuple[PSFStack, Callable[[], None]]:
    """:func:`psf_stack` without waiting for it: the stack (its arrays still being computed — JAX
    dispatches asynchronously) and the call that checks its diagnostics (the warnings, or the error
    of ``on_clip="raise"``), to be made once the caller has queued the work that uses the PSFs."""
    s = PSFSettings.of(settings, **changes)
    if s.method is AUTO or s.n_rays is AUTO:
        raise ValueError("psf_stack needs a concrete method and n_rays; 'auto' is chosen by vrr_jax.auto "
                         "(render / render_layers)")
    if frame not in ("pupil", "subject"):
        raise ValueError(f"frame must be 'pupil' or 'subject', got {frame!r}")
    if not (pixel_arcmin > 0 and math.isfinite(pixel_arcmin)):
        raise ValueError(f"pixel_arcmin must be a positive number, got {pixel_arcmin}")
    if pupil_diameter_mm is not None and pupil_diameter_mm != eye.pupil_diameter_mm:
        eye = eye.with_pupil(pupil_diameter_mm)
    traced = _is_traced(eye.zernike_um, defocus_D)
    d_np = None
    if not _is_traced(defocus_D):
        d_np = np.atleast_1d(np.asarray(defocus_D, dtype=np.float64))
        if d_np.ndim != 1 or not np.all(np.isfinite(d_np)):
            raise ValueError(f"defocus_D must be finite diopters (1-D), got {d_np}")
    size_chosen = s.size is None
    if size_chosen:
        if traced:
            s, eye = _traced_grid(eye, d_np, pixel_arcmin, s)
        else:
            s = s.replace(size=_grid_for(eye, d_np, pixel_arcmin, s))
    defocus = jnp.atleast_1d(jnp.asarray(defocus_D, jnp.result_type(float)))
    x_sign = -1.0 if frame == "subject" else 1.0
    if s.method == "wave":
        result = _wave_stack(eye, defocus, d_np, pixel_arcmin, s, x_sign, traced)
    else:
        result = _ray_stack(eye, defocus, d_np, pixel_arcmin, s, key, x_sign)
    if traced:  # the diagnostics are returned, not checked
        return result, lambda: None
    return result, partial(_report, result, eye, on_clip=s.on_clip, clip_tolerance=s.clip_tolerance,
                           noise_tolerance=s.noise_tolerance, size_chosen=size_chosen)


def _traced_grid(eye: Eye, d_np, pixel_arcmin: float, s: PSFSettings) -> tuple[PSFSettings, Eye]:
    """``size=None`` (and the wave pupil grid) under ``jax.jit`` / ``grad``, where the coefficients are not
    known: the grid holds the depths' own defocus (``|d| R`` mrad at the pupil rim, ``d_np`` concrete:
    the scene's) plus ``s.trace_allowance_mrad`` for the eye, by the sizing rule of ``size=None``. The
    eye is checked inside the program: an eye whose rays leave that reach raises (``eqx.error_if``)
    instead of losing light silently. Returns the settings with ``size`` (and ``pupil_samples``) set,
    and the checked eye."""
    if d_np is None:
        raise ValueError("size=None under jit/grad needs concrete defocus_D (the scene's depths, known when the "
                         "program is traced); pass size= (psf_size=) for traced depths")
    sizing, lams = _sizing_depths(eye, d_np, s)
    reach = float(np.max(np.abs(sizing))) * eye.pupil_radius_mm + s.trace_allowance_mrad
    margin = _wave_tail_margin_mrad(max(lams), eye.pupil_diameter_mm) if s.method == "wave" else 0.0
    size = grid_size_for_angle(reach, pixel_arcmin, margin)
    s = s.replace(size=size)
    if s.method == "wave" and s.pupil_samples is None:
        needed = wave_samples_needed(eye.pupil_diameter_mm, reach, size * pixel_arcmin * ARCMIN_IN_MRAD, min(lams))
        s = s.replace(pupil_samples=default_pupil_samples(needed))
    angle = _traced_max_ray_angle_mrad(eye, sizing)
    z = eqx.error_if(eye.zernike_um, angle > reach,
                     f"psf_stack under jit/grad: the eye's rays reach beyond the {reach:.2f} mrad the {size}-pixel grid "
                     f"was sized for (the depths' defocus plus trace_allowance_mrad={s.trace_allowance_mrad:g}); "
                     f"raise trace_allowance_mrad or pass psf_size= (and pupil_samples= for wave)")
    return s, eye.with_zernike(z)


def _traced_max_ray_angle_mrad(eye: Eye, defocus_D: np.ndarray, n: int = 24):
    """max |∇W_total| (mrad) over the pupil and ``defocus_D`` for traced coefficients: ``n`` radii (the
    rim included) × ``4n`` azimuths, like :func:`max_ray_angle_mrad` on a coarser scan."""
    x, y = _pupil_scan(eye.pupil_radius_mm, n)
    gx, gy = zk.slopes_mrad(eye.zernike_um, x, y, eye.pupil_radius_mm)
    d = jnp.asarray(np.atleast_1d(defocus_D), gx.dtype)[:, None]
    return jnp.max(jnp.hypot(gx[None, :] + d * x[None, :], gy[None, :] + d * y[None, :]))


def _grid_for(eye: Eye, d_np: np.ndarray, pixel_arcmin: float, s: PSFSettings) -> int:
    """``size=None``: :func:`psf_grid_size`, over every wavelength's chromatic defocus for wave optics."""
    sizing_defocus, lams = _sizing_depths(eye, d_np, s)
    return psf_grid_size(eye, sizing_defocus, pixel_arcmin=pixel_arcmin, method=s.method, wavelength_nm=max(lams))


def _ray_stack(eye: Eye, defocus, d_np, pixel_arcmin: float, s: PSFSettings, key, x_sign: float) -> PSFStack:
    """Histogram / splat PSFs: ``n_rays`` stratified pupil rays per depth (module docstring)."""
    if key is None:
        raise ValueError(f"method={s.method!r} samples rays: pass key=jax.random.key(seed)")
    if s.wavelengths_nm is not None:
        raise ValueError("wavelengths_nm (polychromatic PSFs) needs method='wave'")
    n_side = max(4, int(round(math.sqrt(s.rays))))
    rows_per_chunk = max(1, min(n_side, CHUNK_RAYS // n_side))
    n_side = int(math.ceil(n_side / rows_per_chunk) * rows_per_chunk)
    splat = s.method == "splat"
    sub = (splat_supersample_for(s.size) if s.splat_supersample is None else s.splat_supersample) if splat else 1
    zern = jnp.asarray(eye.zernike_um, defocus.dtype)
    psf, lost, noise, rms = _ray_psfs(
        zern if splat else _not_differentiable(zern), defocus, key, pupil_radius_mm=float(eye.pupil_radius_mm),
        pixel_mrad=float(pixel_arcmin * ARCMIN_IN_MRAD), size=int(s.size), n_side=n_side,
        rows_per_chunk=rows_per_chunk, splat=splat, sub=sub,
        sc_rho=STILES_CRAWFORD_RHO_PER_MM2 if s.stiles_crawford else 0.0, x_sign=x_sign, sampling=s.sampling)
    return PSFStack(psf, d_np, pixel_arcmin, s.method, "subject" if x_sign < 0 else "pupil", lost, noise, rms,
                    n_rays=n_side * n_side)


def _wave_pupil_samples(eye: Eye, d_np, lca, lams, size: int, pixel_rad: float, given: int | None) -> int:
    """The pupil grid: the phase may step < π between pupil samples (|∇W| du < λ/2), and the PSF grid
    must fit inside the alias-free angular period λ/du of the sampled pupil (only the far diffraction
    tails of the periodic copies then reach the grid; counted in lost_fraction)."""
    diameter = eye.pupil_diameter_mm
    g_max = max_ray_angle_mrad(eye, np.concatenate([d_np + v for v in lca]))
    needed = wave_samples_needed(diameter, g_max, size * pixel_rad * 1e3, min(lams))
    if given is None:
        samples = default_pupil_samples(needed)
        if samples > MAX_PUPIL_SAMPLES:
            raise ValueError(f"wavefront too steep for wave optics: needs {samples} pupil samples (max |∇W| = "
                             f"{g_max:.2f} mrad over a {diameter} mm pupil); use method='histogram', or pass "
                             f"pupil_samples explicitly")
        return samples
    if given < needed:
        raise ValueError(f"wavefront too steep for pupil_samples={given}: max |∇W| = {g_max:.2f} mrad and a "
                         f"{size}-pixel grid need at least {needed} samples across the {diameter} mm pupil")
    return given


def _wave_stack(eye: Eye, defocus, d_np, pixel_arcmin: float, s: PSFSettings, x_sign: float, traced: bool) -> PSFStack:
    """Wave-optics PSFs (module docstring), with the energy the grid and the sampled pupil miss."""
    lam_nm = float(eye.wavelength_nm)
    lams = (lam_nm,) if s.wavelengths_nm is None else s.wavelengths_nm
    weights = np.ones(len(lams)) if s.spectral_weights is None else np.asarray(s.spectral_weights, np.float64)
    if weights.shape != (len(lams),):
        raise ValueError(f"spectral_weights must be one per wavelength, got {weights.tolist()}")
    weights = weights / weights.sum()
    lca = tuple(float(v) for v in np.atleast_1d(chromatic_defocus_D(np.asarray(lams), lam_nm)))
    pixel_rad = pixel_arcmin * ARCMIN_IN_MRAD * 1e-3
    size, dtype = int(s.size), defocus.dtype
    if traced and s.pupil_samples is None:
        raise ValueError("method='wave' under jit/grad with psf_size= given needs pupil_samples= too (or give "
                         "neither: both are then sized from the depths and trace_allowance_mrad)")
    samples = s.pupil_samples if traced else _wave_pupil_samples(eye, d_np, lca, lams, size, pixel_rad,
                                                                 s.pupil_samples)
    amplitude = _pupil_amplitude(samples)
    if s.stiles_crawford:
        r = ((np.arange(samples) + 0.5) / samples * 2 - 1) * eye.pupil_radius_mm
        amplitude = amplitude * np.sqrt(stiles_crawford_intensity(np.hypot(r[None, :], r[:, None])))
    common = dict(pupil_radius_mm=float(eye.pupil_radius_mm), pixel_rad=float(pixel_rad), size=size,
                  n_pupil=int(samples), wavelengths_mm=tuple(v * 1e-6 for v in lams),
                  spectral_weights=tuple(float(w) for w in weights), lca_D=lca, x_sign=x_sign)
    zern = jnp.asarray(eye.zernike_um, dtype)
    if s.oversample is None:  # exact pixel integration
        psf, lost = _wave_psfs_exact(zern, defocus, jnp.asarray(amplitude, dtype), **common)
    else:
        psf, lost = _wave_psfs(zern, defocus, jnp.asarray(amplitude, dtype), oversample=int(s.oversample), **common)
    grid_energy = 1.0 - lost
    if not traced:  # what the sampled pupil cannot show: its periodic copies' tails on the grid, and the
        diameter = eye.pupil_diameter_mm  # continuous pupil's Airy tail beyond the grid
        reach = _ray_angles_mrad(eye, np.concatenate([d_np + v for v in lca])).reshape(len(lca), -1).max(axis=0)
        du_mm = diameter / samples
        folded = np.array([max(_folded_tail(size * pixel_rad / 2, lam * 1e-6 / du_mm, g * 1e-3, lam, diameter)
                               for lam in lams) for g in reach])
        tail = np.array([max(wave_tail_lost_fraction(size, pixel_arcmin, diameter, lam, g)
                             if g < 0.5 * size * pixel_rad * 1e3 else 0.0 for lam in lams) for g in reach])
        lost = jnp.maximum(lost + jnp.asarray(folded, dtype), jnp.asarray(tail, dtype))
    nan = jnp.full(defocus.shape, jnp.nan, dtype)
    return PSFStack(psf, d_np, pixel_arcmin, "wave", "subject" if x_sign < 0 else "pupil", lost, jnp.zeros_like(nan),
                    nan, pupil_samples=int(samples), oversample=int(s.oversample or 0), grid_energy=grid_energy)


def _report(result: PSFStack, eye: Eye, *, on_clip: str, clip_tolerance: float, noise_tolerance: float,
            size_chosen: bool = False) -> None:
    lost = np.asarray(result.lost_fraction, dtype=np.float64)
    worst = int(np.argmax(lost))
    if lost[worst] > clip_tolerance and on_clip != "ignore":
        size = result.psfs.shape[-1]
        if result.method == "wave":  # the grid whose analytic tail meets the tolerance
            needed = psf_grid_size(eye, result.defocus_D, pixel_arcmin=result.pixel_arcmin, method="wave",
                                   lost_fraction=0.9 * clip_tolerance)
            advice = f"pass size={max(needed, size + 2)} (or raise clip_tolerance)"
        else:
            advice = "pass size=None (it holds every ray)" if not size_chosen else "pass a larger size"
        msg = (f"PSF larger than the grid: {lost[worst]:.2%} of the energy fell outside the "
               f"{size}-pixel grid at defocus {result.defocus_D[worst]:+.3f} D "
               f"(tolerance {clip_tolerance:.2%}); {advice}")
        if on_clip == "raise":
            raise ValueError(msg)
        warn(msg)
    if result.method == "wave":
        return
    noise = np.asarray(result.relative_noise, dtype=np.float64)
    if np.max(noise) > noise_tolerance:
        warn(f"too few rays: estimated relative noise {np.max(noise):.0%} of the PSF's RMS with "
             f"{result.n_rays} rays (tolerance {noise_tolerance:.0%}); raise n_rays")
    airy = airy_radius_arcmin(eye.pupil_diameter_mm, eye.wavelength_nm)
    rms = np.asarray(result.rms_radius_arcmin, dtype=np.float64)
    sharp = rms < airy
    if np.any(sharp) and airy > 0.5 * result.pixel_arcmin:
        d = result.defocus_D[np.flatnonzero(sharp)]
        warn(
            f"geometric PSF narrower than diffraction at defocus {np.round(d, 3).tolist()} D (RMS radius "
            f"{rms[sharp].min():.3f} arcmin < Airy radius {airy:.3f} arcmin at {result.pixel_arcmin} arcmin "
            f"pixels): the ray PSF misses the diffraction core there; use method='wave'")


def ospsf(eye: Eye, *, pixel_arcmin: float, defocus_range_D: tuple[float, float], spacing_D: float | None = None,
          key: PRNGKeyArray | None = None, pupil_diameter_mm: float | None = None, settings: PSFSettings | None = None,
          **changes) -> PSFStack:
    """The object-space PSF (OSPSF): depth PSFs of ``eye`` on a uniform dioptric grid
    ``D_k = k ΔD`` (anchored at 0 D, so in-focus is a slice) covering ``defocus_range_D = (lo, hi)``.

    Depth enters a PSF only through ``defocus_D``, so one such stack serves every depth and every
    focus: refocusing is :meth:`PSFStack.for_depths`, a re-indexing. ``spacing_D`` defaults to θ/p
    (:func:`vrr_jax.layers.default_spacing_D`); the rest as :func:`psf_stack`.
    """
    from .layers import default_spacing_D

    lo, hi = sorted(float(v) for v in defocus_range_D)
    step = default_spacing_D(pupil_diameter_mm or eye.pupil_diameter_mm) if spacing_D is None else float(spacing_D)
    if not step > 0:
        raise ValueError(f"spacing_D must be positive, got {spacing_D}")
    k_lo, k_hi = math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9)
    if k_hi - k_lo + 1 > 4096:
        raise ValueError(f"{k_hi - k_lo + 1} depth slices for {lo}..{hi} D at {step:.4f} D: widen spacing_D")
    return psf_stack(eye, step * np.arange(k_lo, k_hi + 1), pixel_arcmin=pixel_arcmin, key=key,
                     pupil_diameter_mm=pupil_diameter_mm, settings=settings, **changes)
