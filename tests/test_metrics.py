"""Image-quality metrics against analytic results (diffraction-limited MTF, Airy encircled energy,
Maréchal's Strehl) and an independent wave-optics library (HCIPy)."""

import math

import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax import metrics
from vrr_jax.psf import psf_stack
from vrr_jax.units import ARCMIN_IN_MRAD
from vrr_jax.zernike import nm_from_osa, osa_from_nm

LAM_NM = 550.0


def lambda_over_d_arcmin(pupil_mm):
    return LAM_NM * 1e-9 / (pupil_mm * 1e-3) * 1e3 / ARCMIN_IN_MRAD


def wave_psf(eye, pixel_arcmin, size):
    return np.asarray(psf_stack(eye, [0.0], method="wave", pixel_arcmin=pixel_arcmin, size=size,
                                on_clip="ignore").psfs[0], np.float64)


@pytest.fixture(scope="module")
def airy():
    """A 3 mm aberration-free eye at λ/4D pixels on a 161-pixel grid (±20 λ/D)."""
    pixel = lambda_over_d_arcmin(3.0) / 4
    return wave_psf(vrr.Eye(np.zeros(15), 3.0, LAM_NM), pixel, 161), pixel


def test_diffraction_limited_mtf(airy):
    psf, pixel = airy
    f, mtf = metrics.radial_mtf(psf, pixel)
    cutoff = metrics.cutoff_cpd(3.0, LAM_NM)
    assert cutoff == pytest.approx(95.2, abs=0.1)  # D/λ = 5455 cycles/rad
    inside = (f > 0) & (f < 0.95 * cutoff)
    np.testing.assert_allclose(mtf[inside], metrics.diffraction_limited_mtf(f[inside], 3.0, LAM_NM), atol=0.02)
    assert mtf[0] == pytest.approx(1.0) and np.all(mtf[f > 1.05 * cutoff] < 0.01)


def test_airy_encircled_energy(airy):
    psf, pixel = airy
    r = np.array([0.5, 1.0, 1.22, 2.0, 3.0]) * lambda_over_d_arcmin(3.0)
    ee = metrics.encircled_energy(psf, pixel, r)
    np.testing.assert_allclose(ee, metrics.airy_encircled_energy(r, 3.0, LAM_NM), atol=0.015)
    assert metrics.airy_encircled_energy(1.22 * lambda_over_d_arcmin(3.0), 3.0, LAM_NM) == pytest.approx(0.838, abs=0.002)
    assert metrics.encircled_energy(psf, pixel, [0.0, 1e3]).tolist() == pytest.approx([0.0, 1.0])


def test_strehl_follows_marechal_for_small_aberrations():
    """σ = 0.025 µm of coma and astigmatism at 550 nm: S ≈ exp(−(2πσ/λ)²) = 0.920."""
    z = np.zeros(15)
    z[osa_from_nm(3, 1)], z[osa_from_nm(2, 2)] = 0.02, 0.015
    eye = vrr.Eye(z, 5.0, LAM_NM)
    q = metrics.image_quality(eye)
    sigma = math.hypot(0.02, 0.015)
    assert q.rms_um == pytest.approx(sigma, rel=1e-6)
    assert q.psf_method == "wave"
    assert q.strehl == pytest.approx(math.exp(-(2 * math.pi * sigma / (LAM_NM * 1e-3)) ** 2), abs=0.015)
    free = metrics.image_quality(vrr.preset("aberration-free").with_pupil(5.0))
    assert free.strehl == pytest.approx(1.0) and free.mtf_area_ratio == pytest.approx(1.0)
    assert q.mtf_area_ratio < 1.0 and all(a < b + 1e-6 for a, b in zip(q.mtf, free.mtf))


def test_strehl_peak_not_centre_pixel():
    """Tilt moves the PSF off the centre pixel; the Strehl ratio is the peak, so tilt does not lower it."""
    z = np.zeros(15)
    z[1] = 0.3  # 0.3 µm of tilt over 5 mm: the PSF shifts by ~2 arcmin
    pixel = lambda_over_d_arcmin(5.0) / 4
    tilted, free = wave_psf(vrr.Eye(z, 5.0, LAM_NM), pixel, 161), wave_psf(vrr.Eye(np.zeros(15), 5.0, LAM_NM), pixel, 161)
    assert tilted[80, 80] < 0.05 * tilted.max()
    assert metrics.strehl_ratio(tilted, free) == pytest.approx(1.0, abs=0.02)


def test_strehl_agrees_with_hcipy():
    """An independent Fraunhofer propagation (HCIPy, 8× sampled focal plane) of the same wavefront:
    spherical aberration, astigmatism and coma (cosine terms: HCIPy's axes may be mirrored, which
    leaves every Strehl ratio unchanged)."""
    hcipy = pytest.importorskip("hcipy")
    d_m, lam_m = 6e-3, LAM_NM * 1e-9
    coefficients = {(4, 0): 0.04, (2, 2): 0.05, (3, 1): 0.04}  # µm, σ = 0.075 µm: S ≈ 0.5, beyond Maréchal
    z = np.zeros(15)
    for nm, c in coefficients.items():
        z[osa_from_nm(*nm)] = c
    pixel = lambda_over_d_arcmin(6.0) / 8
    ours = metrics.strehl_ratio(wave_psf(vrr.Eye(z, 6.0, LAM_NM), pixel, 161),
                                wave_psf(vrr.Eye(np.zeros(15), 6.0, LAM_NM), pixel, 161))

    grid = hcipy.make_pupil_grid(384, d_m)
    circular = getattr(hcipy, "make_circular_aperture", None) or hcipy.circular_aperture
    aperture = hcipy.evaluate_supersampled(circular(d_m), grid, 4)
    inside = aperture > 0.5
    w_m = np.zeros(grid.size)
    for (n, m), c in coefficients.items():
        mode = np.asarray(hcipy.zernike(n, m, D=d_m, grid=grid))
        mode = mode / np.sqrt(np.mean(mode[inside] ** 2))  # unit RMS over the pupil, as OSA
        w_m += c * 1e-6 * mode
    focal = hcipy.make_focal_grid(q=8, num_airy=8, spatial_resolution=lam_m / d_m)
    propagate = hcipy.FraunhoferPropagator(grid, focal)

    def peak(wavefront_m):
        field = hcipy.Field(aperture * np.exp(2j * np.pi * wavefront_m / lam_m), grid)
        return float(np.max(propagate(hcipy.Wavefront(field, lam_m)).power))

    theirs = peak(w_m) / peak(np.zeros(grid.size))
    assert 0.3 < theirs < 0.7
    assert ours == pytest.approx(theirs, rel=0.01)  # measured: 0.512 vs 0.510
    assert nm_from_osa(osa_from_nm(3, 1)) == (3, 1)


def test_metric_refraction_finds_the_best_sphere():
    """A pure sphero-cylinder is refracted as its second-order terms say; with 0.40 µm of spherical
    aberration (lasik-post) the best sphere for the MTF area lies between the second-order (+0.25)
    and the paraxial (+1.44 D) values, and it beats the second-order sphere on that metric."""
    astig = metrics.metric_refraction(vrr.preset("astigmatism"))
    assert astig.M == pytest.approx(-0.75, abs=0.03) and astig.cylinder == pytest.approx(-1.5, abs=1e-6)
    eye = vrr.preset("lasik-post")
    best = metrics.metric_refraction(eye)
    second, paraxial = eye.refraction(), vrr.clinical.paraxial_refraction(eye.zernike_um, eye.pupil_diameter_mm)
    assert second.M + 0.3 < best.M < paraxial.M - 0.2
    at_best, at_second = (metrics.image_quality(eye, defocus_D=m).mtf_area_ratio for m in (best.M, second.M))
    assert at_best > 1.2 * at_second
    by_vsx = metrics.metric_refraction(eye, metric="vsx")  # Thibos et al. 2004's visual Strehl
    assert second.M + 0.3 < by_vsx.M < paraxial.M - 0.2 and abs(by_vsx.M - best.M) < 0.25
    with pytest.raises(ValueError, match="metric"):
        metrics.metric_refraction(eye, metric="sharpness")


def pixel_gaussian(sigma_px, n=129, shift_px=(0, 0)):
    """A pixel-integrated Gaussian PSF (so the OTF with the pixel removed is the continuous one)."""
    from scipy.special import erf

    def axis(shift):
        edges = np.arange(n + 1) - n // 2 - 0.5 - shift
        return np.diff(0.5 * (1 + erf(edges / (sigma_px * math.sqrt(2)))))

    return np.outer(axis(shift_px[0]), axis(shift_px[1]))


def test_visual_strehl_of_gaussians_is_analytic():
    """Gaussian PSFs (σ arcmin) weighted by a Gaussian CSF exp(−f²/2s²): every visual Strehl ratio is
    a₀/a₁ with a = 2π²σ_deg² + 1/(2s²); a decentred PSF keeps VSX (the weighted peak moves with it)
    while VSOTF loses exp(−π²|d|²/a₁) (Iskander 2006's prism trap)."""
    pixel, s = 0.5, 10.0
    f = np.linspace(0.0, 200.0, 4001)
    csf = metrics.NeuralCSF(tuple(f), tuple(np.exp(-f**2 / (2 * s * s))), "gaussian")
    dl, psf = pixel_gaussian(1.0), pixel_gaussian(4.0)
    a0, a1 = (2 * math.pi**2 * (sig * pixel / 60) ** 2 + 1 / (2 * s * s) for sig in (1.0, 4.0))
    centred = metrics.visual_strehl(psf, dl, pixel, csf)
    for value in (centred.vsx, centred.vsotf, centred.vsmtf):
        assert value == pytest.approx(a0 / a1, rel=1e-4)  # measured: 3e-6
    shifted = metrics.visual_strehl(pixel_gaussian(4.0, shift_px=(3, -2)), dl, pixel, csf)
    d_deg2 = (3**2 + 2**2) * (pixel / 60) ** 2
    assert shifted.vsx == pytest.approx(centred.vsx, rel=1e-6)
    assert shifted.vsmtf == pytest.approx(centred.vsmtf, rel=1e-6)
    assert shifted.vsotf == pytest.approx(a0 / a1 * math.exp(-math.pi**2 * d_deg2 / a1), rel=1e-4)
    assert metrics.visual_strehl(dl, dl, pixel).vsx == pytest.approx(1.0)


def test_visual_strehl_of_eyes():
    """The default weighting is Thibos et al.'s: Campbell & Green's neural CSF for interference
    fringes — band-pass (a third of its peak at 0), peaking near 8 c/deg at a threshold contrast of
    about 0.5%, threshold contrast 100% (the fringe resolution limit) at 64 c/deg, nothing beyond;
    the aberration-free eye scores 1; defocus lowers VSX monotonically; keratoconus' coma leaves VSX
    well above its VSOTF (its OTF's phase cancels in VSOTF's real part)."""
    csf = metrics.NeuralCSF.or_default(None)
    peak_at = csf.frequencies_cpd[int(np.argmax(csf.sensitivity))]
    assert csf.source.startswith("Campbell & Green") and 8.0 < peak_at < 9.0
    assert 190 < max(csf.sensitivity) < 230 and 0.3 < csf(0.0) / max(csf.sensitivity) < 0.4
    assert csf(63.9) == pytest.approx(1.0, abs=0.05) and csf(64.2) == 0.0
    ms = metrics.NeuralCSF.mannos_sakrison()
    assert ms(0.0) == pytest.approx(2.6 * 0.0192) and 7.0 < ms.frequencies_cpd[int(np.argmax(ms.sensitivity))] < 9.0
    free = vrr.preset("aberration-free").with_pupil(4.0)
    assert metrics.image_quality(free).vsx == pytest.approx(1.0)
    z = np.zeros(15)
    z[osa_from_nm(2, 0)] = 0.05
    vsx = [metrics.image_quality(vrr.Eye(z, 4.0, LAM_NM), defocus_D=d).vsx for d in (0.0, 0.1, 0.25)]
    assert 1.0 > vsx[0] > vsx[1] > vsx[2]
    kc = metrics.image_quality(vrr.preset("keratoconus"))
    assert kc.neural_csf.startswith("Campbell") and kc.vsx > 5 * abs(kc.vsotf)
    with pytest.raises(ValueError, match="start at 0"):
        metrics.NeuralCSF((1.0, 2.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="non-negative"):
        metrics.NeuralCSF((0.0, 2.0), (1.0, -1.0))


def test_mtf_profile_against_the_analytic_and_the_ring_average():
    """The MTF along one direction: the analytic diffraction-limited curve at any angle; for an astigmatic eye
    (c(2,2) only) the x profile of +c is the y profile of −c; the mean over directions is pupil_metrics's
    ring average."""
    f = np.linspace(0.0, 90.0, 31)
    flat = vrr.Eye(np.zeros(15), 3.0, LAM_NM)
    for angle in (0.0, 37.0, 90.0):
        np.testing.assert_allclose(metrics.mtf_profile(flat, f, angle),
                                   metrics.diffraction_limited_mtf(f, 3.0, LAM_NM), atol=2e-3)
    c = np.zeros(15)
    c[osa_from_nm(2, 2)] = 0.15
    plus, minus = vrr.Eye(c, 3.0, LAM_NM), vrr.Eye(-c, 3.0, LAM_NM)
    np.testing.assert_allclose(metrics.mtf_profile(plus, f, 0.0), metrics.mtf_profile(minus, f, 90.0), atol=1e-6)
    assert np.max(np.abs(metrics.mtf_profile(plus, f, 0.0) - metrics.mtf_profile(plus, f, 45.0))) > 0.05
    ring = metrics.pupil_metrics(plus, at_cpd=(10.0, 20.0))
    angles = np.linspace(0.0, 180.0, 181)[:-1]
    for at, expected in zip(ring.at_cpd, ring.mtf_at):
        profile_mean = np.mean([metrics.mtf_profile(plus, np.array([at]), a)[0] for a in angles[::6]])
        assert profile_mean == pytest.approx(expected, abs=0.01)
