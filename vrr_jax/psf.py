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
* ``"splat"`` — each ray spreads over its 4 nearest pixels with bilinear weights: a continuous
  function of the ray angles, so the PSF is differentiable in ``eye.zernike_um``. Knob: ``n_rays``.
* ``"wave"`` — the pupil function ``A exp(2πi W_total/λ)`` sampled on ``pupil_samples²`` points,
  taken to the PSF plane by a matrix Fourier transform (Soummer et al. 2007) evaluated exactly
  on this grid's angles, oversampled ``oversample×`` per pixel and integrated into pixels. Includes
  diffraction; optional polychromatic sum with the eye's chromatic defocus. Knobs:
  ``pupil_samples``, ``oversample``.

Every slice sums to 1 over the grid. The fraction of energy that fell outside the grid is
measured (``PSFStack.lost_fraction``) and, above ``clip_tolerance``, warned about or raised
(``on_clip``) — never dropped silently. ``size=None`` picks a grid that holds ≥ 99.9% of the energy.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from functools import partial
from typing import Literal, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from . import zernike as zk
from .eye import Eye
from .pupil import STILES_CRAWFORD_RHO_PER_MM2, chromatic_defocus_D, stiles_crawford_intensity, stratified_disc

__all__ = [
    "ARCMIN_IN_MRAD",
    "PSFStack",
    "psf_stack",
    "psf_grid_size",
    "depth_psfs",
    "airy_radius_arcmin",
    "defocus_for_depth",
    "METHODS",
]

ARCMIN_IN_MRAD = math.pi / (180.0 * 60.0) * 1000.0  # 0.290888 mrad
METHODS = ("histogram", "splat", "wave")
DEFAULT_RAYS = {"histogram": 1_000_000, "splat": 100_000}
CHUNK_RAYS = 1 << 18
WAVE_ENERGY_MARGIN_AIRY = 65.0  # Airy tails: 1 − EE(θ) ≈ 2λ/(π³ D θ) < 1e-3 beyond ~65 λ/D
MAX_PUPIL_SAMPLES = 1024


def defocus_for_depth(depth_m, focus_m=math.inf):
    """``defocus_D = 1/focus_m − 1/depth_m`` (infinities allowed; positive = acts like myopia)."""
    return 1.0 / np.asarray(focus_m, dtype=np.float64) - 1.0 / np.asarray(depth_m, dtype=np.float64)


def airy_radius_arcmin(pupil_diameter_mm: float, wavelength_nm: float) -> float:
    """First zero of the Airy pattern, 1.22 λ/p, in arcmin."""
    return 1.22 * (wavelength_nm * 1e-9) / (pupil_diameter_mm * 1e-3) * 1000.0 / ARCMIN_IN_MRAD


@dataclasses.dataclass(frozen=True)
class PSFStack:
    """PSFs ``[L, size, size]`` (each summing to 1) and what is known about their accuracy.

    ``lost_fraction[l]``: energy that fell outside the grid (before renormalization).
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
    oversample: int = 0


# ---------------------------------------------------------------------------------------------
# Ray methods
# ---------------------------------------------------------------------------------------------
@partial(jax.jit, static_argnames=("pupil_radius_mm", "pixel_mrad", "size", "n_side", "rows_per_chunk", "splat",
                                   "sc_rho", "x_sign", "sampling"))
def _ray_psfs(zernike_um, defocus_D, key, *, pupil_radius_mm, pixel_mrad, size, n_side, rows_per_chunk, splat,
              sc_rho, x_sign, sampling):
    grad = zk.wavefront_gradient_fn(zernike_um, pupil_radius_mm)
    n_depths = defocus_D.shape[0]
    plane = size * size
    centre = size // 2
    dtype = zernike_um.dtype
    counting = not splat and not sc_rho  # unit weights: integer counts scatter ~3x faster on CPU
    acc_dtype = jnp.int32 if counting else dtype

    def deposit(hist, col, row, weight):
        inside = (col >= 0) & (col < size) & (row >= 0) & (row < size)
        idx = jnp.where(inside, row * size + col, plane)  # slot `plane` collects the rays off the grid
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
            hist = jnp.zeros(plane + 1, acc_dtype)
            col, row = col0 + d * dcol, row0 + d * drow
            if splat:
                c0, r0 = jnp.floor(col), jnp.floor(row)
                fc, fr = col - c0, row - r0
                c0i, r0i = c0.astype(jnp.int32), r0.astype(jnp.int32)
                for dc, dr, wt in ((0, 0, (1 - fc) * (1 - fr)), (1, 0, fc * (1 - fr)), (0, 1, (1 - fc) * fr),
                                   (1, 1, fc * fr)):
                    hist = deposit(hist, c0i + dc, r0i + dr, w * wt)
                return hist
            return deposit(hist, jnp.floor(col + 0.5).astype(jnp.int32), jnp.floor(row + 0.5).astype(jnp.int32), w)

        acc = acc + jax.lax.map(one_depth, defocus_D)
        sums = sums + (jnp.stack([jnp.sum(w), jnp.sum(w * w)]) if sc_rho else 0.0)
        return (acc, sums), None

    acc0 = jnp.zeros((n_depths, plane + 1), acc_dtype)
    n_total = n_side * n_side
    (acc, sums), _ = jax.lax.scan(body, (acc0, jnp.zeros(2, dtype)), jnp.arange(n_side // rows_per_chunk))
    total, sum_w2 = (sums[0], sums[1]) if sc_rho else (jnp.asarray(n_total, dtype), jnp.asarray(n_total, dtype))
    psf = acc[:, :plane].reshape(n_depths, size, size).astype(dtype)
    captured = psf.sum(axis=(1, 2))
    psf = psf / jnp.where(captured > 0, captured, 1.0)[:, None, None]
    lost = 1.0 - captured / total
    n_eff = total**2 / sum_w2
    # Multinomial counts: E[sum p̂²] = sum p² + (1 - sum p²)/N, so de-bias before using it.
    p2_hat = jnp.sum(psf * psf, axis=(1, 2))
    p2 = jnp.maximum((p2_hat - 1.0 / n_eff) / (1.0 - 1.0 / n_eff), 1.0 / plane)
    rel_noise = jnp.sqrt(jnp.clip(1.0 - p2, 0.0) / n_eff / p2)
    # Geometric RMS radius of the captured rays (grid moments, the pixel's own variance removed).
    offsets = (jnp.arange(size, dtype=dtype) - centre) * pixel_mrad / ARCMIN_IN_MRAD
    px = psf.sum(axis=1) @ offsets, psf.sum(axis=2) @ offsets
    pxx = psf.sum(axis=1) @ offsets**2 + psf.sum(axis=2) @ offsets**2
    pixel_var = (2.0 / 6.0 if splat else 2.0 / 12.0) * (pixel_mrad / ARCMIN_IN_MRAD) ** 2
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


@partial(jax.jit, static_argnames=("pupil_radius_mm", "pixel_rad", "size", "oversample", "n_pupil", "wavelengths_mm",
                                   "spectral_weights", "lca_D", "x_sign"))
def _wave_psfs(zernike_um, defocus_D, amplitude, *, pupil_radius_mm, pixel_rad, size, oversample, n_pupil,
               wavelengths_mm, spectral_weights, lca_D, x_sign):
    dtype = zernike_um.dtype
    r = pupil_radius_mm
    du = 2.0 * r / n_pupil
    u = (jnp.arange(n_pupil, dtype=dtype) + 0.5) * du - r  # x of columns; y of row a is -u[a]
    xx, yy = jnp.meshgrid(u, -u, indexing="xy")
    w_eye = zk.wavefront_um(zernike_um, xx, yy, r)
    r2 = (xx * xx + yy * yy) * 0.5  # defocus_D · r²/2 µm (D · mm² = µm·1e-3·1e3)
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

    psf = 0.0
    for lam, weight, lca in zip(wavelengths_mm, spectral_weights, lca_D):
        psf = psf + weight * jax.lax.map(lambda d: mono(d + lca, lam), defocus_D)
    captured = psf.sum(axis=(1, 2))
    psf = psf / captured[:, None, None]
    return psf, 1.0 - captured


# ---------------------------------------------------------------------------------------------
# The interface
# ---------------------------------------------------------------------------------------------
def _is_traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs)


def _max_ray_angle_mrad(eye: Eye, defocus_D: np.ndarray, n: int = 96) -> float:
    """max |∇W_total| over the pupil and the depths (a dense grid including the rim)."""
    r = eye.pupil_radius_mm
    rad = np.sqrt((np.arange(n) + 0.5) / n) * r
    rad = np.concatenate([rad, [r]])
    th = np.linspace(0, 2 * np.pi, 4 * n, endpoint=False)
    x = (rad[:, None] * np.cos(th)).ravel()
    y = (rad[:, None] * np.sin(th)).ravel()
    gx, gy = (np.asarray(g, dtype=np.float64) for g in zk.wavefront_gradient_fn(eye.zernike_um, r)(jnp.asarray(x), jnp.asarray(y)))
    best = 0.0
    for d in np.atleast_1d(defocus_D):
        best = max(best, float(np.max(np.hypot(gx + d * x, gy + d * y))))
    return best


def _odd_size(radius_px: float, cap: int = 2049) -> int:
    return int(min(2 * math.ceil(radius_px) + 1, cap))


def psf_grid_size(eye: Eye, defocus_D: ArrayLike, *, pixel_arcmin: float, method: str = "histogram") -> int:
    """The odd grid (pixels) that ``size=None`` gives: the largest ray angle over the pupil and the
    depths plus 3% (wave optics: plus a diffraction margin of ``WAVE_ENERGY_MARGIN_AIRY`` λ/p)."""
    g_max = _max_ray_angle_mrad(eye, np.atleast_1d(np.asarray(defocus_D, dtype=np.float64)))
    margin = WAVE_ENERGY_MARGIN_AIRY * eye.wavelength_nm * 1e-6 / eye.pupil_diameter_mm * 1e3 if method == "wave" else 0.0
    return _odd_size((1.03 * g_max + margin) / (pixel_arcmin * ARCMIN_IN_MRAD) + 1.5)


def psf_stack(
    eye: Eye,
    defocus_D: ArrayLike,
    *,
    pixel_arcmin: float,
    size: int | None = None,
    method: Literal["histogram", "splat", "wave"] = "histogram",
    n_rays: int | None = None,
    key: PRNGKeyArray | None = None,
    pupil_diameter_mm: float | None = None,
    stiles_crawford: bool = False,
    wavelengths_nm: Sequence[float] | None = None,
    spectral_weights: Sequence[float] | None = None,
    pupil_samples: int | None = None,
    oversample: int | None = None,
    frame: Literal["pupil", "subject"] = "pupil",
    on_clip: Literal["warn", "raise", "ignore"] = "warn",
    clip_tolerance: float = 1e-3,
    noise_tolerance: float = 0.25,
    sampling: Literal["stratified", "random", "grid"] = "stratified",
) -> PSFStack:
    """Depth PSFs of ``eye`` for each ``defocus_D`` with diagnostics (see the module docstring).

    ``pupil_diameter_mm`` (default: the eye's) may be smaller than measured (the coefficients are
    rescaled exactly); larger is refused. ``wavelengths_nm`` (wave only) adds each wavelength's
    chromatic defocus relative to ``eye.wavelength_nm`` and sums with ``spectral_weights``.
    Works under ``jax.jit``/``jax.grad`` when ``size`` (and for ``wave`` ``pupil_samples``) are
    given; the warnings that need concrete values are skipped there (the diagnostics are returned).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if sampling not in ("stratified", "random", "grid"):
        raise ValueError(f"sampling must be 'stratified', 'random' or 'grid', got {sampling!r}")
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
    dtype = jnp.result_type(float)
    defocus = jnp.atleast_1d(jnp.asarray(defocus_D, dtype))
    zern = jnp.asarray(eye.zernike_um, dtype)
    pixel_mrad = pixel_arcmin * ARCMIN_IN_MRAD
    x_sign = -1.0 if frame == "subject" else 1.0
    lam_nm = float(eye.wavelength_nm)

    if size is None:
        if traced:
            raise ValueError("size=None needs concrete inputs; pass size= when calling under jit/grad")
        size = psf_grid_size(eye, d_np, pixel_arcmin=pixel_arcmin, method=method)
    if size < 3:
        raise ValueError(f"size must be at least 3 pixels, got {size}")

    if method in ("histogram", "splat"):
        if key is None:
            raise ValueError(f"method={method!r} samples rays: pass key=jax.random.key(seed)")
        if wavelengths_nm is not None:
            raise ValueError("wavelengths_nm (polychromatic PSFs) needs method='wave'")
        n_rays = DEFAULT_RAYS[method] if n_rays is None else int(n_rays)
        if n_rays < 16:
            raise ValueError(f"n_rays must be at least 16, got {n_rays}")
        n_side = max(4, int(round(math.sqrt(n_rays))))
        rows_per_chunk = max(1, min(n_side, CHUNK_RAYS // n_side))
        n_side = int(math.ceil(n_side / rows_per_chunk) * rows_per_chunk)
        psf, lost, noise, rms = _ray_psfs(
            zern, defocus, key, pupil_radius_mm=float(eye.pupil_radius_mm), pixel_mrad=float(pixel_mrad), size=int(size),
            n_side=n_side, rows_per_chunk=rows_per_chunk, splat=(method == "splat"),
            sc_rho=STILES_CRAWFORD_RHO_PER_MM2 if stiles_crawford else 0.0, x_sign=x_sign, sampling=sampling)
        result = PSFStack(psf, d_np, pixel_arcmin, method, frame, lost, noise, rms, n_rays=n_side * n_side)
    else:
        lams = (lam_nm,) if wavelengths_nm is None else tuple(float(v) for v in wavelengths_nm)
        weights = np.ones(len(lams)) if spectral_weights is None else np.asarray(spectral_weights, dtype=np.float64)
        if weights.shape != (len(lams),) or np.any(weights < 0) or weights.sum() <= 0:
            raise ValueError("spectral_weights must be non-negative, one per wavelength, not all zero")
        weights = weights / weights.sum()
        lca = tuple(float(v) for v in np.atleast_1d(chromatic_defocus_D(np.asarray(lams), lam_nm)))
        pixel_rad = pixel_mrad * 1e-3
        lam_min_mm = min(lams) * 1e-6
        diameter = eye.pupil_diameter_mm
        # Sampling: the phase may step < π between pupil samples (|∇W| du < λ/2), and the PSF grid
        # must fit inside the MFT's alias-free angular period λ/du.
        if not traced:
            g_max = _max_ray_angle_mrad(eye, np.concatenate([d_np + v for v in lca]))
            needed = int(math.ceil(1.1 * diameter * max(2.0 * g_max * 1e-3, size * pixel_rad) / lam_min_mm))
            if pupil_samples is None:
                pupil_samples = int(math.ceil(max(128, needed) / 32) * 32)
                if pupil_samples > MAX_PUPIL_SAMPLES:
                    raise ValueError(
                        f"wavefront too steep for wave optics: needs {pupil_samples} pupil samples "
                        f"(max |∇W| = {g_max:.2f} mrad over a {diameter} mm pupil); use method='histogram', "
                        f"or pass pupil_samples explicitly")
            elif pupil_samples < needed:
                raise ValueError(
                    f"wavefront too steep for pupil_samples={pupil_samples}: max |∇W| = {g_max:.2f} mrad and a "
                    f"{size}-pixel grid need at least {needed} samples across the {diameter} mm pupil")
        elif pupil_samples is None:
            raise ValueError("method='wave' under jit/grad needs pupil_samples= (it cannot be chosen from traced values)")
        if oversample is None:
            lam_over_d = lam_min_mm / diameter
            oversample = int(min(8, max(1, math.ceil(pixel_rad / (0.5 * lam_over_d)))))
        amplitude = _pupil_amplitude(pupil_samples)
        if stiles_crawford:
            s = ((np.arange(pupil_samples) + 0.5) / pupil_samples * 2 - 1) * eye.pupil_radius_mm
            amplitude = amplitude * np.sqrt(stiles_crawford_intensity(np.hypot(s[None, :], s[:, None])))
        psf, lost = _wave_psfs(
            zern, defocus, jnp.asarray(amplitude, dtype), pupil_radius_mm=float(eye.pupil_radius_mm),
            pixel_rad=float(pixel_rad), size=int(size), oversample=int(oversample), n_pupil=int(pupil_samples),
            wavelengths_mm=tuple(v * 1e-6 for v in lams), spectral_weights=tuple(float(w) for w in weights),
            lca_D=lca, x_sign=x_sign)
        nan = jnp.full(defocus.shape, jnp.nan, dtype)
        result = PSFStack(psf, d_np, pixel_arcmin, method, frame, lost, jnp.zeros_like(nan), nan,
                          pupil_samples=int(pupil_samples), oversample=int(oversample))

    if not traced:
        _report(result, eye, on_clip=on_clip, clip_tolerance=clip_tolerance, noise_tolerance=noise_tolerance)
    return result


def _report(result: PSFStack, eye: Eye, *, on_clip: str, clip_tolerance: float, noise_tolerance: float) -> None:
    lost = np.asarray(result.lost_fraction, dtype=np.float64)
    worst = int(np.argmax(lost))
    if lost[worst] > clip_tolerance and on_clip != "ignore":
        msg = (f"PSF larger than the grid: {lost[worst]:.2%} of the energy fell outside the "
               f"{result.psfs.shape[-1]}-pixel grid at defocus {result.defocus_D[worst]:+.3f} D "
               f"(tolerance {clip_tolerance:.2%}); pass a larger size, or size=None")
        if on_clip == "raise":
            raise ValueError(msg)
        warnings.warn(msg, stacklevel=3)
    if result.method == "wave":
        return
    noise = np.asarray(result.relative_noise, dtype=np.float64)
    if np.max(noise) > noise_tolerance:
        warnings.warn(f"too few rays: estimated relative noise {np.max(noise):.0%} of the PSF's RMS with "
                      f"{result.n_rays} rays (tolerance {noise_tolerance:.0%}); raise n_rays", stacklevel=3)
    airy = airy_radius_arcmin(eye.pupil_diameter_mm, eye.wavelength_nm)
    rms = np.asarray(result.rms_radius_arcmin, dtype=np.float64)
    sharp = rms < airy
    if np.any(sharp) and airy > 0.5 * result.pixel_arcmin:
        d = result.defocus_D[np.flatnonzero(sharp)]
        warnings.warn(
            f"geometric PSF narrower than diffraction at defocus {np.round(d, 3).tolist()} D (RMS radius "
            f"{rms[sharp].min():.3f} arcmin < Airy radius {airy:.3f} arcmin at {result.pixel_arcmin} arcmin "
            f"pixels): the ray PSF misses the diffraction core there; use method='wave'", stacklevel=3)


def depth_psfs(eye: Eye, defocus_D: ArrayLike, *, pixel_arcmin: float, size: int | None = None,
               method: Literal["histogram", "splat", "wave"] = "histogram", n_rays: int | None = None,
               key: PRNGKeyArray | None = None, **options) -> Float[Array, "L size size"]:
    """``[L, size, size]`` PSFs, one per ``defocus_D`` (each summing to 1). See :func:`psf_stack`."""
    return psf_stack(eye, defocus_D, pixel_arcmin=pixel_arcmin, size=size, method=method, n_rays=n_rays, key=key,
                     **options).psfs
