"""A fit of a photo that shares no code with the model: experiments/independent_camera.py renders a
scene 4× finer than the sensor per pupil ray with exact occlusion, adds the Airy core, integrates
over pixels, blurs by a camera (σ = 0.3 px and the pixels' crosstalk, unknown to the fit) and adds noise. The fit's camera
model (the blur as a nuisance) and its error bars must hold."""

import math
import sys
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import independent_camera as ic  # noqa: E402

from vrr_jax.inverse import ImageFitter  # noqa: E402

N, MARGIN, PUPIL, PIXEL_ARCMIN = 48, 12, 5.0, 3.75


def test_a_small_supersampled_camera_photo_is_recovered_within_3_sigma(tmp_path):
    scene, focus = ic.make_scene("frame", N, MARGIN, seed=1)
    truth = np.zeros(15)
    truth[4], truth[5], truth[7], truth[12] = 0.12, -0.09, 0.05, 0.07
    fine = ic.render_eye_image(scene, truth, focus_m=focus, pupil_diameter_mm=PUPIL, pixel_arcmin=PIXEL_ARCMIN,
                               n_rays=400)
    photo = ic.take_photo(fine, scene, N, pupil_diameter_mm=PUPIL, camera_sigma_px=0.3, crosstalk_var_px2=0.3, seed=0)
    assert photo.observed.shape == (N, N, 3) and photo.sharp_wide.shape == (N + 2 * MARGIN, N + 2 * MARGIN, 3)
    fitter = ImageFitter(photo.sharp_wide, photo.depth_wide_m, fov_deg=(N + 2 * MARGIN) * PIXEL_ARCMIN / 60,
                         focus_m=focus, pupil_diameter_mm=PUPIL, n_max=4, key=jax.random.key(0), observed_shape=(N, N),
                         camera_crosstalk="fit")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fitter.fit(photo.observed)
    err = fit.zernike_um[3:] - truth[3:]
    assert np.all(np.abs(err) < 3 * fit.standard_error_um), (err, fit.standard_error_um)  # measured: max 2.6 σ
    assert np.sqrt(np.mean(err**2)) < 0.04  # measured: 0.019–0.023 µm over three noise seeds
    # The camera's blur is found: the crosstalk planted (0.3 px²) within its error, and with the Gaussian
    # the total variance (measured 0.40 px²: the fit's pixel convention adds up to a pixel box, 1/12 px²;
    # at the photo's pitch the two shapes are nearly one parameter, measured ±0.16 px² each).
    xt, xt_err = fit.camera_crosstalk_var_px2, fit.camera_crosstalk_var_error_px2
    assert abs(xt - 0.3) < 3 * xt_err and 0.05 < xt_err < 0.3, (xt, xt_err)
    assert 0.3 < fit.camera_blur_var_px2 + xt < 0.3 + 0.25 and "model discrepancy" in fit.uncertainty
    assert "sensor's crosstalk" in fit.uncertainty and "camera_crosstalk_var_px2" in fit.parameter_names
    # Heavy-tailed intervals (vrr_jax.error_model): the 95% one is inside the truth's reach, the 68% one
    # narrower than ±1 σ; the fit file carries them and their family, and they read back.
    lo, hi = fit.interval(0.95).T
    assert fit.tail_dof == fitter.settings.uncertainty_tail_dof and "Student-t" in fit.uncertainty
    assert np.all((hi - lo) / 2 < 2.5 * fit.standard_error_um) and np.all((hi - lo) / 2 > 1.9 * fit.standard_error_um)
    assert np.all(np.diff(fit.interval(0.68), axis=1)[:, 0] < 2 * fit.standard_error_um)
    import json

    from vrr_jax.inverse import ImageFit

    path = fit.save(tmp_path / "fit.json")
    saved = json.loads(path.read_text())
    assert saved["error_distribution"] == {"family": "student-t", "dof": fit.tail_dof}
    np.testing.assert_allclose(saved["interval_95_um"], fit.interval(0.95))
    back = ImageFit.load(path)
    assert back.tail_dof == fit.tail_dof and np.allclose(back.interval(0.68), fit.interval(0.68))
    assert saved["camera"]["crosstalk_var_px2"] == xt and back.camera_crosstalk_var_px2 == xt


def test_a_sharp_image_twice_as_fine_cuts_the_model_error_on_an_independent_photo():
    """sharp_supersample: the model at the true eye against a noise-free photo made by exact wave
    optics (an FFT of the pupil, not our PSF code) of one textured plane, 4× finer than the sensor
    and pixel-integrated. From a sharp image at the photo's pitch the model misses by the scene's
    aliasing; from one 2× finer, rendered there and integrated over each photo pixel, by several
    times less (measured: 0.00073 → 0.00014 here; 0.0034 → 0.0006 and 0.0051 → 0.0011 at 96²,
    model_error_diagnosis.py). The trust mask is the same photo-pixel mask."""
    import dataclasses

    import model_error_diagnosis as md

    n, margin = 32, 12
    full, focus = ic.make_scene("frame", n, margin, seed=0)
    scene = dataclasses.replace(full, textures=full.textures[:1], outlines=[lambda x, y: np.ones_like(x, bool)],
                                depths_m=full.depths_m[:1])
    truth = np.zeros(15)
    truth[4], truth[5], truth[7], truth[12] = 0.10, -0.08, 0.05, 0.04
    photo = ic.take_photo(md.exact_wave_image(scene, truth, focus), scene, n, diffraction=False, noise_sigma=0.0)
    theta = np.concatenate([truth[3:], [0.0, 0.0, 1.0, 0.0]])
    miss, masks = {}, {}
    for k in (1, 2):
        sharp, depth = ic.sharp_and_depth(scene, k)
        fitter = ImageFitter(sharp, depth, fov_deg=scene.wide_px * PIXEL_ARCMIN / 60, focus_m=focus,
                             pupil_diameter_mm=6.0, n_max=4, key=jax.random.key(0), observed_shape=(n, n),
                             camera_blur="off", sharp_supersample=k)
        used = np.asarray(fitter.weights) > 0
        masks[k] = used
        pred = np.asarray(fitter.predict(theta))
        assert pred.shape == photo.observed.shape
        miss[k] = float(np.sqrt(np.mean((pred - photo.observed)[used] ** 2)))
    np.testing.assert_array_equal(masks[1], masks[2])
    assert miss[2] < 0.35 * miss[1], miss
    # With occlusion, the depth-edge bands are found on the fine depth map and kept in photo pixels.
    masks = [np.asarray(ImageFitter(*ic.sharp_and_depth(full, k), fov_deg=full.wide_px * PIXEL_ARCMIN / 60,
                                    focus_m=focus, pupil_diameter_mm=6.0, n_max=4, key=jax.random.key(0),
                                    observed_shape=(n, n), sharp_supersample=k).weights) > 0 for k in (1, 2)]
    assert masks[0].shape == masks[1].shape == (n, n) and 0.1 < masks[1].mean() < 0.9
    assert np.mean(masks[0] == masks[1]) > 0.93, np.mean(masks[0] == masks[1])
    with np.testing.assert_raises_regex(ValueError, "multiples of 3"):
        ImageFitter(sharp, depth, fov_deg=1.0, focus_m=focus, pupil_diameter_mm=6.0, key=jax.random.key(0),
                    observed_shape=(n, n), sharp_supersample=3)


def test_the_unmodelled_orders_step_is_the_joint_linear_fit_of_them_under_the_population_prior(tmp_path):
    """unmodelled_orders: at the answer θ̂ of an n_max = 4 fit, the answer's move is the linearised
    joint least-squares fit of θ and the 5th–6th-order coefficients h = L u under their population
    prior u ~ N(0, I) (L the Cholesky factor of unmodelled_orders_covariance), less the plain
    Gauss–Newton step of θ alone; the covariance it adds is the joint posterior's θ block less the
    plain one. Brute force: the whitened Jacobian of an n_max = 6 fitter's public predict (jacfwd, the
    same render settings), the augmented system [[J, D L], [0, I]] solved by lstsq. A photo of an eye
    with 5th–6th orders from the independent generator."""
    import jax.numpy as jnp

    from vrr_jax.inverse import ImageFit
    from vrr_jax.population import unmodelled_orders_covariance

    n, margin, pupil = 32, 12, 5.0
    scene, focus = ic.make_scene("frame", n, margin, seed=2)
    truth = np.zeros(28)
    truth[4], truth[5], truth[7], truth[12], truth[17], truth[24] = 0.12, -0.09, 0.05, 0.07, 0.03, 0.02
    fine = ic.render_eye_image(scene, truth, focus_m=focus, pupil_diameter_mm=pupil, pixel_arcmin=PIXEL_ARCMIN,
                               n_rays=400)
    photo = ic.take_photo(fine, scene, n, pupil_diameter_mm=pupil, seed=0)
    common = dict(fov_deg=scene.wide_px * PIXEL_ARCMIN / 60, focus_m=focus, pupil_diameter_mm=pupil,
                  key=jax.random.key(0), observed_shape=(n, n), camera_blur="off", symmetry_starts=False)
    fitter = ImageFitter(photo.sharp_wide, photo.depth_wide_m, n_max=4, unmodelled_orders=2, uncertainty_scale=1.0,
                         uncertainty_tail_dof=None, **common)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fitter.fit(photo.observed)
    assert fit.unmodelled_orders_correction_um is not None and "unmodelled radial orders 5–6" in fit.uncertainty
    np.testing.assert_allclose(fit.zernike_um[3:], fit.theta[:12] + fit.unmodelled_orders_correction_um)
    big = ImageFitter(photo.sharp_wide, photo.depth_wide_m, n_max=6, model_discrepancy="off", **common)
    assert big.settings.render == fitter.settings.render
    theta6 = np.concatenate([fit.theta[:12], np.zeros(13), fit.theta[12:]])
    pred = np.asarray(big.predict(theta6), np.float64)
    jac = np.asarray(jax.jacfwd(big.predict)(jnp.asarray(theta6, jnp.float32)), np.float64)
    root = (np.sqrt(np.asarray(fitter.weights))[..., None] / fit.noise_sigma)
    r = ((pred - photo.observed) * root).ravel()
    jac = (jac * root[..., None]).reshape(r.size, -1)
    low = np.r_[0:12, 25:jac.shape[1]]
    j, d = jac[:, low], jac[:, 12:25] @ np.linalg.cholesky(unmodelled_orders_covariance(4, 2, pupil))
    x = np.block([[j, d], [np.zeros((13, low.size)), np.eye(13)]])
    joint = np.linalg.lstsq(x, -np.concatenate([r, np.zeros(13)]), rcond=None)[0][:low.size]
    plain = np.linalg.lstsq(j, -r, rcond=None)[0]
    expected = (joint - plain)[:12]
    assert np.abs(expected).max() > 1e-3  # the photo says something about its 5th–6th orders
    # measured: agree to 1e-5 of the largest
    np.testing.assert_allclose(fit.unmodelled_orders_correction_um, expected, atol=0.01 * np.abs(expected).max())
    added = (np.linalg.inv(x.T @ x) - np.pad(np.linalg.inv(j.T @ j), ((0, 13), (0, 13))))[:12, :12]
    assert np.all(np.diag(added) > 0)
    # The fit's discrepancy covariance is this term plus the alternative models' spread, each model's
    # shift of the answer reported by name (each shift itself: test_inverse's refit check of the term).
    shifts = fit.discrepancy_shifts_um
    assert set(shifts) == set(fitter.alternative_names) and "sharp pixels point" in shifts
    spread = sum(np.outer(v, v) for v in shifts.values())
    assert np.abs(spread).max() > 0.1 * np.diag(added).max()  # a spread worth checking
    np.testing.assert_allclose(fit.discrepancy_covariance[:12, :12], added + spread,
                               atol=1e-4 * np.diag(added).max())  # measured: 4.5e-6
    # The score test of the orders' prior, brute force: b = DᵀP⊥r, G = DᵀP⊥D, s = bᵀ(G + G²)⁻¹b.
    perp = lambda v: v - j @ np.linalg.lstsq(j, v, rcond=None)[0]  # noqa: E731
    gram, proj = d.T @ perp(d), d.T @ perp(r)
    assert fit.unmodelled_orders_dof == 13
    np.testing.assert_allclose(fit.unmodelled_orders_score, proj @ np.linalg.solve(gram + gram @ gram, proj), rtol=0.02)
    assert fit.unmodelled_orders_p_value > 0.01 and not fit.misfit  # a typical eye's orders are not flagged
    assert not fit.unmodelled_orders_flagged
    back = ImageFit.load(fit.save(tmp_path / "fit.json"))
    np.testing.assert_allclose(back.unmodelled_orders_correction_um, fit.unmodelled_orders_correction_um)
    np.testing.assert_allclose(back.zernike_um, fit.zernike_um)
    assert (back.unmodelled_orders_score, back.unmodelled_orders_dof) == (fit.unmodelled_orders_score, 13)
    assert set(back.discrepancy_shifts_um) == set(shifts)
    np.testing.assert_allclose(back.discrepancy_shifts_um["sharp pixels point"], shifts["sharp pixels point"])


def test_the_unmodelled_orders_score_is_chi_square_for_an_eye_of_the_prior_and_flags_larger_ones():
    """unmodelled_orders_score on the linear-Gaussian model it assumes, by Monte Carlo: photos
    r = J θ + D u + ε with u ~ N(0, I) and unit white noise ε give χ² scores with rank(D) degrees of
    freedom (mean, the 1% tail, Kolmogorov–Smirnov), a column the photo cannot see is left out of
    the rank, and orders 4× the prior's are flagged at p < 1% in most photos. chi2_survival against
    SciPy's."""
    from scipy import stats

    from vrr_jax.inverse import UNMODELLED_ORDERS_MISFIT_P, chi2_survival, unmodelled_orders_score

    rng = np.random.default_rng(0)
    n, p = 300, 6
    jac = rng.standard_normal((n, p))
    d = rng.standard_normal((n, 6)) * np.array([0.05, 0.2, 0.5, 1.0, 3.0, 0.0])  # the last: unseen
    perp = lambda v: v - jac @ np.linalg.lstsq(jac, v, rcond=None)[0]  # noqa: E731
    gram = d.T @ perp(d)
    typical, large = [], []
    for _ in range(3000):
        u, noise = rng.standard_normal(6), rng.standard_normal(n)
        photo = jac @ rng.standard_normal(p) + noise
        score, dof = unmodelled_orders_score(gram, d.T @ perp(photo + d @ u))
        typical.append(score)
        large.append(unmodelled_orders_score(gram, d.T @ perp(photo + d @ (4 * u)))[0])
    assert dof == 5
    typical, large = np.array(typical), np.array(large)
    assert abs(typical.mean() - 5) < 0.25  # measured 4.95
    threshold = stats.chi2.isf(UNMODELLED_ORDERS_MISFIT_P, 5)
    assert abs(np.mean(typical > threshold) - 0.01) < 0.006
    assert stats.kstest(typical, stats.chi2(5).cdf).pvalue > 0.01
    assert np.mean(large > threshold) > 0.8  # measured 0.95
    for x, k in ((15.09, 5), (0.3, 1), (40.0, 13), (4.0, 2), (27.7, 13), (1e-9, 3), (300.0, 12)):
        assert chi2_survival(x, k) == pytest.approx(stats.chi2.sf(x, k), rel=1e-9, abs=1e-300)
    assert math.isnan(chi2_survival(float("nan"), 5)) and math.isnan(chi2_survival(3.0, 0))
