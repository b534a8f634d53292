"""Wave-optics PSFs against independent computations: the analytic (Bessel) Airy pattern for the
grid's energy and the pixel integral, and a brute-force NumPy matrix DFT with dense sub-pixel
sampling for an aberrated pupil."""

import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from numpy.polynomial.legendre import leggauss
from scipy.special import j0, j1

import vrr_jax as vrr
from vrr_jax import zernike as zk
from vrr_jax.psf import psf_stack
from vrr_jax.units import ARCMIN_IN_MRAD

LAMBDA_NM = 550.0


def airy_pixel_integral(size, pixel_arcmin, diameter_mm, q=16):
    """The Airy pattern integrated over each pixel (q×q Gauss–Legendre per pixel), normalized to the grid."""
    g, w = leggauss(q)
    t = ((np.arange(size) - size // 2)[:, None] + 0.5 * g[None, :]).ravel() * pixel_arcmin * ARCMIN_IN_MRAD * 1e-3
    weight = np.tile(0.5 * w, size)
    v = np.pi * diameter_mm * 1e-3 * np.hypot(t[:, None], t[None, :]) / (LAMBDA_NM * 1e-9)
    v = np.where(v == 0, 1e-12, v)
    inten = weight[:, None] * weight[None, :] * (2 * j1(v) / v) ** 2
    out = inten.reshape(size, q, size, q).sum(axis=(1, 3))
    return out / out.sum()


def airy_lost_outside_square(size, pixel_arcmin, diameter_mm):
    """1 − (Airy energy inside the square grid), exact: (1/2π)∮ [J0² + J1²](v(r(φ))) dφ."""
    a = 0.5 * size * pixel_arcmin * ARCMIN_IN_MRAD * 1e-3
    phi = np.linspace(0.0, np.pi / 4, 40001)
    v = np.pi * diameter_mm * 1e-3 * (a / np.cos(phi)) / (LAMBDA_NM * 1e-9)
    return float(np.trapezoid(j0(v) ** 2 + j1(v) ** 2, phi) / (np.pi / 4))


@pytest.mark.parametrize("diameter_mm, pixel_arcmin", [(3.0, 1.0), (6.0, 1.0), (6.0, 0.25), (3.0, 0.25)])
def test_pixel_integration_matches_the_integrated_airy_pattern(diameter_mm, pixel_arcmin):
    size = 121
    eye = vrr.preset("aberration-free").with_pupil(diameter_mm)
    psf = np.asarray(psf_stack(eye, [0.0], pixel_arcmin=pixel_arcmin, size=size, method="wave",
                               on_clip="ignore").psfs[0], np.float64)
    ref = airy_pixel_integral(size, pixel_arcmin, diameter_mm)
    assert np.abs(psf - ref).sum() <= 0.01
    assert psf.max() / ref.max() == pytest.approx(1.0, abs=0.005)  # the pixel Strehl
    # The old midpoint rule (sub-samples 0.5 λ/D apart) was the documented default and was not converged.
    coarse = int(np.ceil(pixel_arcmin / (0.5 * LAMBDA_NM * 1e-6 / diameter_mm / ARCMIN_IN_MRAD * 1e3)))
    if pixel_arcmin == 0.25:
        old = np.asarray(psf_stack(eye, [0.0], pixel_arcmin=pixel_arcmin, size=size, method="wave",
                                   oversample=coarse, on_clip="ignore").psfs[0])
        assert np.abs(old - ref).sum() > 0.03


@pytest.mark.parametrize("diameter_mm, pixel_arcmin", [(3.0, 1.0), (6.0, 1.0), (6.0, 3.0)])
def test_size_none_holds_what_the_docs_promise(diameter_mm, pixel_arcmin):
    eye = vrr.preset("aberration-free").with_pupil(diameter_mm)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no clip warning either
        stack = psf_stack(eye, [0.0], pixel_arcmin=pixel_arcmin, method="wave")
    size = stack.psfs.shape[-1]
    exact = airy_lost_outside_square(size, pixel_arcmin, diameter_mm)
    assert exact <= 1e-3  # ≥ 99.9% of the energy on the grid
    assert float(stack.lost_fraction[0]) == pytest.approx(exact, rel=0.1)


def test_lost_energy_is_reported_honestly_and_the_advice_works():
    eye = vrr.preset("aberration-free")
    for size, pixel in ((41, 1.0), (61, 0.5)):
        stack = psf_stack(eye, [0.0], pixel_arcmin=pixel, size=size, method="wave", on_clip="ignore")
        exact = airy_lost_outside_square(size, pixel, 6.0)
        assert float(stack.lost_fraction[0]) == pytest.approx(exact, rel=0.1)  # was 8–10x too low
    with pytest.warns(UserWarning, match=r"pass size=(\d+)") as record:
        psf_stack(eye, [0.0], pixel_arcmin=1.0, size=41, method="wave")
    advised = int(__import__("re").search(r"pass size=(\d+)", str(record[0].message)).group(1))
    assert advised > 41
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        psf_stack(eye, [0.0], pixel_arcmin=1.0, size=advised, method="wave")


def _brute_force_pixel_psf(zernike_um, diameter_mm, pixel_arcmin, size, n_pupil=256, sub=12):
    """Independent NumPy computation: a continuous-edge pupil (supersampled disc), amplitudes by
    a direct matrix DFT at sub×sub points per pixel (sub-samples ≤ 0.1 λ/D apart here), averaged."""
    r = diameter_mm / 2
    du = diameter_mm / n_pupil
    u = (np.arange(n_pupil) + 0.5) * du - r
    xx, yy = np.meshgrid(u, -u)
    s = (np.arange(n_pupil * 4) + 0.5) / (n_pupil * 4) * 2 - 1
    amp = ((s[None, :] ** 2 + s[:, None] ** 2) <= 1).reshape(n_pupil, 4, n_pupil, 4).mean(axis=(1, 3))
    w = np.asarray(zk.basis(xx / r, yy / r, zk.n_max_for(len(zernike_um)))) @ np.asarray(zernike_um, np.float64)
    lam = LAMBDA_NM * 1e-6
    field = amp * np.exp(2j * np.pi * w * 1e-3 / lam)
    t = ((np.arange(size * sub) + 0.5) / sub - 0.5 - size // 2) * pixel_arcmin * ARCMIN_IN_MRAD * 1e-3
    ex = np.exp(-2j * np.pi * t[:, None] * u[None, :] / lam)
    ey = np.exp(-2j * np.pi * (-t)[:, None] * (-u)[None, :] / lam)
    a = ey @ field @ ex.T
    inten = (np.abs(a) ** 2).reshape(size, sub, size, sub).mean(axis=(1, 3))
    return inten / inten.sum()


def test_aberrated_wave_psf_matches_a_brute_force_pixel_integral():
    eye = vrr.Eye.from_coefficients({(3, 3): 0.15, (2, 0): 0.05}, pupil_diameter_mm=6.0)
    size, pixel = 61, 0.25
    ours = np.asarray(psf_stack(eye, [0.0], pixel_arcmin=pixel, size=size, method="wave", pupil_samples=256,
                                on_clip="ignore").psfs[0], np.float64)
    ref = _brute_force_pixel_psf(np.asarray(eye.zernike_um), 6.0, pixel, size)
    assert np.abs(ours - ref).sum() <= 0.01
    assert ours.max() / ref.max() == pytest.approx(1.0, abs=0.01)  # pixel Strehl (the old default: −4%)


def test_the_power_spectrum_contraction_equals_the_lag_sum_over_the_autocorrelation():
    """The exact wave PSF is ``I(θ) = Σ_d R[d] sinc sinc e^{2πi(θ_y d_y − θ_x d_x) du/λ}`` over the
    pupil autocorrelation ``R = F⁻¹|F P|²``; the code contracts the power spectrum ``|F P|²`` with
    the lag sum's kernels instead (R never formed). Against that sum taken literally in float64."""
    from vrr_jax.psf import _pupil_amplitude, _wave_psfs_exact

    n, size, pixel_rad, lam_mm, radius_mm = 48, 15, 0.6 * ARCMIN_IN_MRAD * 1e-3, 555e-6, 2.0
    c = np.zeros(10)
    c[[3, 4, 6, 7, 8]] = [0.04, 0.1, 0.08, -0.05, 0.06]  # no mirror symmetry in x or y
    amplitude = _pupil_amplitude(n)
    defocus = np.array([0.4, -0.8])
    ours = np.asarray(_wave_psfs_exact(jnp.asarray(c, jnp.float32), jnp.asarray(defocus, jnp.float32),
                                       jnp.asarray(amplitude, jnp.float32), pupil_radius_mm=radius_mm,
                                       pixel_rad=pixel_rad, size=size, n_pupil=n, wavelengths_mm=(lam_mm,),
                                       spectral_weights=(1.0,), lca_D=(0.0,), x_sign=1.0)[0], np.float64)
    du = 2 * radius_mm / n
    u = (np.arange(n) + 0.5) * du - radius_mm
    xx, yy = np.meshgrid(u, -u)
    lag = np.fft.fftfreq(2 * n) * 2 * n * du
    t = (np.arange(size) - size // 2) * pixel_rad
    box = np.sinc(lag * pixel_rad / lam_mm)
    for k, d in enumerate(defocus):
        w = zk.wavefront_um(c, xx, yy, radius_mm) + d * (xx**2 + yy**2) / 2
        field = amplitude * np.exp(2j * np.pi * w * 1e-3 / lam_mm)
        r = np.fft.ifft2(np.abs(np.fft.fft2(field, s=(2 * n, 2 * n))) ** 2) * np.outer(box, box)
        phase = np.exp(2j * np.pi * (-t[:, None, None, None] * lag[None, None, :, None]
                                     - t[None, :, None, None] * lag[None, None, None, :]) / lam_mm)
        ref = np.real((r[None, None] * phase).sum(axis=(2, 3)))
        ref /= ref.sum()
        np.testing.assert_allclose(ours[k] / ours[k].sum(), ref, atol=1e-6 * ref.max(), rtol=0)
