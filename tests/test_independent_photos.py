"""Inverse fits of photos that the fitting model did not make (vrr_jax.photos: exact occlusion with
the true hidden surfaces, the scene wider than the photo, 1% noise, 8-bit sRGB): recovery within
the reported errors, masked pixels that cannot matter, and the misfit flag."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax.inverse import ImageFitter, fit_image
from vrr_jax.photos import add_gaussian_noise, simulate_photo
from vrr_jax.scenes import room

KEY = jax.random.key(0)
MARGIN, H, W = 12, 64, 80
PIXEL_ARCMIN = 3.75
FOCUS = 1.0


def truth_eye(extra=None):
    c = np.zeros(15)
    c[4], c[5], c[12] = 0.12, -0.09, 0.07  # the reliability issue's eye, 5 mm pupil
    for j, v in (extra or {}).items():
        c[j] = v
    return vrr.Eye(jnp.asarray(c, jnp.float32), pupil_diameter_mm=5.0)


@pytest.fixture(scope="module")
def photo():
    scene = room(shape=(H + 2 * MARGIN, W + 2 * MARGIN), fov_deg=(W + 2 * MARGIN) * PIXEL_ARCMIN / 60)
    return simulate_photo(scene, truth_eye(), focus_m=FOCUS, key=KEY, margin_px=MARGIN, noise_sigma=0.01, bits=8,
                          optics="wave")


def test_the_generator_is_a_different_model(photo):
    assert photo.observed.shape == (H, W, 3) and photo.sharp_wide.shape == (H + 2 * MARGIN, W + 2 * MARGIN, 3)
    assert photo.noise_sigma == pytest.approx(0.01, rel=0.15)
    levels = np.unique(np.round(vrr.io.linear_to_srgb(photo.observed) * 255, 6))
    assert np.allclose(levels, np.round(levels))  # 8-bit sRGB codes


def test_recovery_from_an_independent_photo_is_within_its_error_bars(photo):
    fit = fit_image(photo.sharp_wide, photo.depth_wide, photo.observed, fov_deg=photo.fov_wide_deg, focus_m=FOCUS,
                    pupil_diameter_mm=5.0, n_max=4, key=KEY)
    truth = np.asarray(truth_eye().zernike_um, np.float64)
    err = fit.zernike_um[3:] - truth[3:]
    assert fit.psf_method == "wave"  # "auto": the photo has diffraction
    assert np.sqrt(np.mean(err**2)) <= 0.01  # j = 3..14 (measured: 0.0028 µm)
    assert np.all(np.abs(err) <= 3 * fit.standard_error_um)  # measured max |z| 2.4
    assert not fit.misfit and 0.9 < fit.reduced_chi2 < 1.25


def test_pixels_in_the_excluded_bands_cannot_change_the_fit(photo):
    fitter = ImageFitter(photo.sharp, photo.depth_m, fov_deg=photo.fov_deg, focus_m=FOCUS, pupil_diameter_mm=5.0,
                         n_max=2, key=KEY, observed_shape=photo.observed.shape, psf_method="splat",
                         symmetry_starts=False)  # the default weights; the extra starts would only repeat them
    w = fitter.weights
    assert 0.2 < (w > 0).mean() < 0.9
    assert np.all(w[:3] == 0) and np.all(w[:, -3:] == 0)  # the border band
    tampered = photo.observed.copy()
    tampered[w == 0] = np.random.default_rng(5).uniform(0, 1, size=tampered[w == 0].shape)
    a, b = fitter.fit(photo.observed), fitter.fit(tampered)
    np.testing.assert_allclose(a.zernike_um, b.zernike_um, atol=1e-6)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-4, atol=1e-12)  # the error bars too
    # A user mask works the same way (checked on the lighter model: no camera blur, no discrepancy term).
    masked = ImageFitter(photo.sharp, photo.depth_m, fov_deg=photo.fov_deg, focus_m=FOCUS, pupil_diameter_mm=5.0,
                         n_max=2, key=KEY, observed_shape=photo.observed.shape, border="keep", depth_edges="keep",
                         weights=(np.arange(W)[None, :] < W // 2) * np.ones((H, 1)), psf_method="splat",
                         camera_blur="off", model_discrepancy="off", symmetry_starts=False)  # only the mask matters
    tampered = photo.observed.copy()
    tampered[:, W // 2:] = 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # n_max = 2 misfits this eye (tested below); here only the mask matters
        np.testing.assert_allclose(masked.fit(photo.observed).zernike_um, masked.fit(tampered).zernike_um,
                                   atol=1e-6)


def test_misfit_is_flagged_on_a_mismatched_photo_and_silent_on_a_self_consistent_one(photo):
    # The photo's eye has spherical aberration (n = 4) that an n_max = 2 fit cannot represent.
    with pytest.warns(UserWarning, match="does not fit this photo"):
        under = fit_image(photo.sharp, photo.depth_m, photo.observed, fov_deg=photo.fov_deg, focus_m=FOCUS,
                          pupil_diameter_mm=5.0, n_max=2, key=KEY, border="keep", depth_edges="keep")
    assert under.misfit
    # The model's own render of the best n_max = 2 eye, with white noise: silent.
    clean = np.asarray(vrr.render(photo.sharp, photo.depth_m, under.eye, fov_deg=photo.fov_deg, focus_m=FOCUS,
                                  psf_method="splat", n_rays=20_000, key=KEY))
    own = add_gaussian_noise(clean, 0.01, seed=2)
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*does not fit this photo.*")
        fit = fit_image(photo.sharp, photo.depth_m, own, fov_deg=photo.fov_deg, focus_m=FOCUS, pupil_diameter_mm=5.0,
                        n_max=2, key=KEY, border="keep", depth_edges="keep", psf_method="splat")
    assert not fit.misfit and fit.reduced_chi2 < 1.1


def test_wave_and_ray_truths_agree_where_geometry_dominates():
    """Two independent generators (per-ray exact occlusion; per-plane wave PSFs): on one opaque plane
    1.5 D out of focus, with coma, they must agree up to diffraction — a flipped axis or coma sign
    in either would not."""
    from vrr_jax.photos import render_truth
    from vrr_jax.scenes import LayeredScene

    scene = room(shape=(64, 64), fov_deg=64 * 2.0 / 60)
    plane = LayeredScene(scene.rgba[-1:], np.array([0.4]), scene.fov_deg)
    eye = truth_eye({7: 0.25, 8: -0.15})  # coma both ways
    rays = render_truth(plane, eye, focus_m=1.0, key=KEY)
    wave = render_truth(plane, eye, focus_m=1.0, key=KEY, optics="wave")
    mirrored = render_truth(plane, eye.mirrored(), focus_m=1.0, key=KEY, optics="wave")
    inner = (slice(12, -12), slice(12, -12))
    diff = np.sqrt(np.mean((rays - wave)[inner] ** 2))
    assert diff < 0.2 * np.sqrt(np.mean((rays - mirrored)[inner] ** 2))
    assert diff < 0.01
