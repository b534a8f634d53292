"""Inverse fitting through the renderer: recovery, the single-depth twin, covariance, bad input."""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import vrr_jax as vrr
from vrr_jax.inverse import ImageFitter, fit_image, fourier_shift, meridian_flip_coefficients, twin_coefficients
from vrr_jax.photos import add_gaussian_noise
from vrr_jax.psf import psf_stack
from vrr_jax.render import render
from vrr_jax.scenes import room

KEY = jax.random.key(0)
FOCUS = 1.5
# These tests fit the model's own renders: self-consistency checks, so the model is trusted everywhere
# (no border or depth-edge exclusion). Fits of independent photos: tests/test_independent_photos.py.
SELF = dict(border="keep", depth_edges="keep", psf_method="splat", sharp_pixels="point", camera_blur="off",
            model_discrepancy="off", symmetry_starts=False)  # self-consistency: our own splat renders, no camera


def test_meridian_flip_has_the_same_geometric_psf():
    c = np.zeros(6)
    c[3:] = [0.16, 0.86, -0.46]
    d = 1.0 / 1.5 - 1.25  # D at the layer (focus 1.5 m, plane at 0.8 m)
    c20 = d * 9 / (4 * math.sqrt(3))
    flip = meridian_flip_coefficients(c, c20)
    assert np.abs(flip - c).max() > 0.2  # a genuinely different eye
    kw = dict(pixel_arcmin=1.0, size=61, method="histogram", n_rays=1_000_000, key=KEY, on_clip="ignore")
    a, b = psf_stack(vrr.Eye(jnp.asarray(c, jnp.float32)), [d], **kw).psfs, psf_stack(vrr.Eye(jnp.asarray(flip, jnp.float32)), [d], **kw).psfs
    assert 0.5 * np.abs(np.asarray(a) - np.asarray(b)).sum() < 0.02  # same ellipse, up to ray noise
    np.testing.assert_allclose(meridian_flip_coefficients(flip, c20), c, atol=1e-9)  # an involution


def test_twin_has_the_same_psf_and_fourier_shift_moves_images():
    c = np.zeros(10)
    c[3:] = [0.1, 0.3, -0.15, 0.05, -0.2, 0.1, 0.0]
    eye = vrr.Eye(jnp.asarray(c, jnp.float32))
    d = 0.8  # D at the layer: its c20 flips with the eye's
    c20 = d * 9 / (4 * math.sqrt(3))
    twin = vrr.Eye(jnp.asarray(twin_coefficients(c, c20), jnp.float32))
    kw = dict(pixel_arcmin=1.0, size=41, method="wave", on_clip="ignore")
    np.testing.assert_allclose(psf_stack(eye, [d], **kw).psfs, psf_stack(twin, [d], **kw).psfs, atol=1e-6)
    assert twin_coefficients(c)[7] == c[7] and twin_coefficients(c)[4] == -c[4]
    img = np.zeros((16, 16, 1))
    img[5, 7] = 1.0
    moved = np.asarray(fourier_shift(jnp.asarray(img), jnp.asarray([2.0, -1.0])))
    assert np.unravel_index(np.argmax(moved[..., 0]), (16, 16)) == (4, 9)


def test_fourier_shift_of_a_crop_does_not_ring_in_from_its_edges():
    """A sub-pixel shift of a crop should match the crop of the shifted wider image; the periodic
    shift drags the jump between opposite edges into the frame (the mirrored one does not)."""
    x = np.linspace(0, 1, 96)
    wide = (0.2 + 0.6 * x[None, :] * x[:, None] ** 2)[..., None]  # smooth, very different edges
    wide = wide + 0.05 * np.sin(40 * x)[None, :, None]
    truth = np.asarray(fourier_shift(jnp.asarray(wide), jnp.asarray([0.3, -0.2]), pad_px=48))[24:72, 24:72]
    crop = jnp.asarray(wide[24:72, 24:72])
    inner = (slice(8, -8), slice(8, -8))
    periodic = np.asarray(fourier_shift(crop, jnp.asarray([0.3, -0.2]), pad_px=0))
    mirrored = np.asarray(fourier_shift(crop, jnp.asarray([0.3, -0.2])))
    err_p = np.abs(periodic - truth)[inner].max()
    err_m = np.abs(mirrored - truth)[inner].max()
    assert err_m < 0.2 * err_p and err_m < 2e-3


@pytest.fixture(scope="module")
def scene():
    s = room(shape=(48, 64), fov_deg=64 * 3.0 / 60)
    return (*s.flatten(), s.fov_deg)


def observe(sharp, depth, coefficients, fov, noise, seed=0):
    eye = vrr.Eye(jnp.asarray(coefficients, jnp.float32))
    clean = np.asarray(render(sharp, depth, eye, fov_deg=fov, focus_m=FOCUS, psf_method="splat", n_rays=20_000,
                              key=KEY, psf_size=41))
    return add_gaussian_noise(clean, noise, seed=seed)


def test_recovers_coefficients_from_a_blurred_photo_with_depth(scene):
    sharp, depth, fov = scene
    truth = np.zeros(10)
    truth[3:] = [0.1, 0.3, -0.15, 0.05, -0.2, 0.1, 0.0]
    obs = observe(sharp, depth, truth, fov, noise=0.01)
    fit = fit_image(sharp, depth, obs, fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=3, key=KEY,
                    psf_size=41, **SELF)
    err = np.sqrt(np.mean((fit.zernike_um - truth)[3:] ** 2))
    assert fit.converged and err < 0.02
    assert not fit.ambiguous  # depth diversity resolves the twin
    assert fit.noise_sigma == pytest.approx(0.01, rel=0.1)
    # The Laplace errors are honest: the truth lies within ~4σ of every estimate.
    assert np.all(np.abs(fit.zernike_um - truth)[3:] < 4 * fit.standard_error_um + 1e-3)
    assert np.all(np.linalg.eigvalsh(0.5 * (fit.covariance + fit.covariance.T)) > 0)


def test_single_depth_twin_is_reported(scene):
    sharp, _, fov = scene
    flat = np.full(sharp.shape[:2], 0.8)  # one plane: defocus -0.58 D at focus 1.5 m
    truth = np.zeros(6)
    truth[3:] = [0.15, 0.25, -0.2]
    obs = observe(sharp, flat, truth, fov, noise=0.005)
    with pytest.warns(UserWarning, match="single depth"):
        fit = fit_image(sharp, flat, obs, fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=2, key=KEY,
                        psf_size=41, **SELF)
    assert fit.ambiguous and 1 <= len(fit.alternatives) <= 3
    solutions = [fit.zernike_um] + [a.zernike_um for a in fit.alternatives]
    assert min(np.abs(b - truth)[3:].max() for b in solutions) < 0.03  # one of them is the truth


def test_fisher_information_agrees_with_the_hessian_of_the_log_likelihood(scene):
    """Default covariance (Fisher JᵀJ/σ²) vs ``covariance="hessian"`` (jax.hessian of the NLL)."""
    sharp, depth, fov = scene
    truth = np.zeros(6)
    truth[3:] = [0.1, 0.3, -0.15]
    obs = observe(sharp, depth, truth, fov, noise=0.01, seed=4)
    fitter = ImageFitter(sharp, depth, fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=2, key=KEY,
                         psf_size=41, noise_sigma=0.01, covariance="hessian", **SELF)
    fit = fitter.fit(obs)
    obs_j = jnp.asarray(obs, jnp.float32)
    theta_s, _, _, at_solution = fitter._solve(jnp.asarray(fit.theta, jnp.float32), obs_j, fitter._scene, fitter._w)
    jac = np.asarray(jax.jacfwd(lambda t: fitter.predict(t).ravel())(theta_s))
    # the Jacobian the solve returns (of the residuals (pred - obs)/sigma: tangents through the render
    # for the coefficients only, the camera's columns from the rendered frame) is the plain
    # forward-mode one at the solution
    own = np.asarray(at_solution[1]) * 0.01
    np.testing.assert_allclose(own, jac, rtol=1e-5, atol=1e-6 * np.abs(jac).max())
    # a twin solve that ends beside this minimum (and above it) is recognised as returning to it —
    # fit() then skips its covariance; one that ends at the sign-flipped eye is not
    near, far = fit.theta.copy(), fit.theta.copy()
    near[0] += 0.01
    far[:fitter.n_fit] *= -1
    assert fitter._returns_to(fit, jnp.asarray(near, jnp.float32), None, obs_j)
    assert not fitter._returns_to(fit, jnp.asarray(far, jnp.float32), None, obs_j)
    # The default (Fisher) covariance is summarised from the solve's own residuals and Jacobian at its
    # solution: the same RSS as a render there, and the information J^T J of the Jacobian above
    rss, nll, info, meat, resid = (np.asarray(v, np.float64) for v in fitter._summary_at_solution(*at_solution, fitter._w))
    rss_render, _ = fitter._losses(theta_s, obs_j, jnp.asarray(1.0, jnp.float32), fitter._scene, fitter._w)
    assert rss == pytest.approx(float(rss_render), rel=1e-4) and nll == pytest.approx(rss / 2)
    np.testing.assert_allclose(resid, np.asarray(fitter.predict(theta_s)) - obs, atol=1e-5)
    assert np.abs(np.asarray(theta_s) - fit.theta).max() < 1e-3  # a converged start stays put
    np.testing.assert_allclose(info, jac.T @ jac, rtol=2e-3, atol=1e-4 * np.abs(jac.T @ jac).max())
    assert np.all(np.linalg.eigvalsh(meat) >= -1e-6 * np.abs(meat).max())
    fisher_cov = np.linalg.inv(jac.T @ jac / 0.01**2)
    np.testing.assert_allclose(np.sqrt(np.diag(fit.covariance)), np.sqrt(np.diag(fisher_cov)), rtol=0.1)
    with pytest.raises(ValueError, match="covariance"):
        ImageFitter(sharp, depth, fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=2, key=KEY,
                    covariance="bootstrap")


def test_fit_inputs_are_checked(scene):
    sharp, depth, fov = scene
    with pytest.raises(ValueError, match="differ in size"):
        fit_image(sharp, depth, sharp[:-1], fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=3, key=KEY)
    with pytest.raises(ValueError, match="NaN"):
        fit_image(sharp, depth, np.full_like(sharp, np.nan), fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0,
                  n_max=3, key=KEY)
    with pytest.raises(ValueError, match="noise_model"):
        fit_image(sharp, depth, sharp, fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=3, key=KEY,
                  noise_model="laplace")


def test_poisson_noise_model_recovers_from_photon_counts(scene):
    sharp, depth, fov = scene
    truth = np.zeros(6)
    truth[3:] = [0.05, 0.25, -0.1]
    clean = observe(sharp, depth, truth, fov, noise=0.0)
    counts = np.random.default_rng(3).poisson(2000.0 * np.clip(clean, 0, None)).astype(np.float64)
    fit = fit_image(sharp, depth, counts, fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=2, key=KEY,
                    psf_size=41, noise_model="poisson", max_steps=200, **SELF)
    assert fit.gain == pytest.approx(2000.0, rel=0.05)
    assert np.abs(fit.zernike_um - truth)[3:].max() < 0.03


def test_the_fit_reports_its_psf_grid_and_clipping():
    """The fitter's PSF grid follows the renderer's sizing rule for the scene's largest blur, and the
    energy its grid loses at the solution is measured and warned about (not dropped under jit)."""
    from vrr_jax.psf import grid_size_for_angle
    from vrr_jax.units import pixel_arcmin

    s = room(shape=(40, 48), fov_deg=48 * 3.0 / 60)
    sharp, depth = s.flatten()
    fitter = ImageFitter(sharp, depth, fov_deg=s.fov_deg, focus_m=1.5, pupil_diameter_mm=6.0, key=KEY,
                         psf_method="splat", n_max=2, border="keep", depth_edges="keep")
    reach = np.abs(1 / 1.5 - 1 / np.array([depth.min(), depth.max()])).max() * 3.0 + 3.0  # defocus·R + allowance
    assert fitter.psf_size == grid_size_for_angle(reach, pixel_arcmin(s.fov_deg, 48))
    assert fitter.settings.render.psf.method == "splat" and fitter.settings.render.psf.size == fitter.psf_size
    tiny = ImageFitter(sharp, depth, fov_deg=s.fov_deg, focus_m=1.5, pupil_diameter_mm=6.0, key=KEY,
                       psf_method="splat", psf_size=5, n_max=2, border="keep", depth_edges="keep")
    with pytest.warns(UserWarning, match="PSF larger than the grid"):
        lost = tiny.psf_diagnostics([0, 0, 0, 0.2, 0.5, 0.0]).lost_fraction
    assert float(np.max(np.asarray(lost))) > 0.1
    # what fit() reports: the same loss, warned in the fit's terms with a grid that holds the eye
    with pytest.warns(UserWarning, match=r"the fit's 5-pixel PSF grid loses .*psf_size=(\d+) \(vrr fit-image --psf-size") as rec:
        assert tiny._grid_loss([0, 0, 0, 0.2, 0.5, 0.0]) == pytest.approx(float(np.max(np.asarray(lost))), rel=1e-6)
    import re

    needed = int(re.search(r"psf_size=(\d+)", str(rec[0].message)).group(1))
    roomy = ImageFitter(sharp, depth, fov_deg=s.fov_deg, focus_m=1.5, pupil_diameter_mm=6.0, key=KEY,
                        psf_method="splat", psf_size=needed, n_max=2, border="keep", depth_edges="keep")
    assert roomy._grid_loss([0, 0, 0, 0.2, 0.5, 0.0]) <= roomy.settings.render.psf.clip_tolerance  # and it does


def test_a_misfit_fit_restarts_from_a_typical_eye():
    """Self-consistency (the fitting model's own wave-optics render, 8-bit): a strongly aberrated eye
    (lasik-post, 0.56 µm RMS at 6 mm) over the room's three depths. From zero aberration the solver
    settles in a wrong basin (flagged misfit); the restart from the typical eye finds the truth."""
    from vrr_jax import io
    from vrr_jax.population import BUILTIN_POPULATION, builtin_statistics, typical_eye_um
    from vrr_jax.zernike import rescale_pupil

    mean, _, _ = builtin_statistics(BUILTIN_POPULATION)
    np.testing.assert_allclose(typical_eye_um(15, 4.0)[3:], np.asarray(rescale_pupil(mean, 6.0, 4.0))[3:15], atol=1e-6)
    assert np.all(typical_eye_um(6, 7.0) == np.r_[0, 0, 0, mean[3:6]])  # a larger pupil keeps the 6 mm eye

    image, depth = room((90, 120)).flatten()
    eye = vrr.preset("lasik-post")
    clean = np.asarray(render(image, depth, eye, fov_deg=12.0, focus_m=2.0, psf_method="wave", on_clip="ignore"))
    photo = io.srgb_to_linear(np.round(np.clip(io.linear_to_srgb(clean), 0, 1) * 255) / 255)
    truth = np.pad(np.asarray(eye.zernike_um), (0, 15))[:15]
    # The model of our own render (no camera, the integrated pixel convention, no symmetry starts)
    # reproduces the wrong basin of the zero start.
    own = dict(sharp_pixels="point", camera_blur="off", model_discrepancy="off", symmetry_starts=False)
    fitter = ImageFitter(image, depth, fov_deg=12.0, focus_m=2.0, pupil_diameter_mm=6.0, key=jax.random.key(0), **own)
    with pytest.warns(UserWarning):
        fit = fitter.fit(photo)
    assert not fit.misfit and np.max(np.abs(fit.zernike_um[3:] - truth[3:])) < 0.01  # measured: 0.003 µm
    assert fit.start == "typical eye"
    # The zero start's minimum is kept as a distinct alternative: flagged, far off, less likely.
    stuck = [f for f in fit.alternatives if f.misfit]
    assert stuck and np.max(np.abs(stuck[0].zernike_um[3:] - truth[3:])) > 0.1  # measured: 0.33 µm
    assert stuck[0].neg_log_likelihood > fit.neg_log_likelihood + 100
    # With the default pixel convention and camera blur (fitted) the zero start finds the truth itself
    # (measured: 0.006 µm, blur σ 0.3 px: the pixel box that the integrated convention divides out, put
    # back). The discrepancy term and the symmetry starts, which do not move this answer, are left off.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        default = ImageFitter(image, depth, fov_deg=12.0, focus_m=2.0, pupil_diameter_mm=6.0, key=jax.random.key(0),
                              model_discrepancy="off", symmetry_starts=False).fit(photo)
    assert not default.misfit and default.start == "zero"
    assert np.max(np.abs(default.zernike_um[3:] - truth[3:])) < 0.01


def test_the_lm_trial_step_without_linearisation_takes_optimistix_iterates():
    """The fit's Levenberg–Marquardt evaluates a trial point by one plain residual call and predicts
    its reduction from the Jacobian materialised at the last accepted point; optimistix's own step
    linearises the residuals at every trial point instead. Same iterates to rounding (an exponential
    fit from far away, with rejected steps)."""
    from vrr_jax import inverse
    from vrr_jax.inverse import _LevenbergMarquardt

    assert inverse._GaussNewtonState is not None  # the installed optimistix has the 0.1 layout
    x = jnp.linspace(0.0, 2.0, 40)
    data = 1.5 * jnp.exp(-1.2 * x) + 0.3 + 0.01 * jnp.sin(37.0 * x)

    def residual(t, _):
        return t[0] * jnp.exp(t[1] * x) + t[2] - data

    def solve(jacobian):
        solver = _LevenbergMarquardt(rtol=1e-7, atol=1e-9, norm=optx.rms_norm, jacobian=jacobian)
        sol = optx.least_squares(residual, solver, jnp.array([0.2, 0.5, 0.0]), max_steps=200, throw=False)
        return np.asarray(sol.value), int(sol.stats["num_steps"]), sol.result == optx.RESULTS.successful

    own, steps_own, ok_own = solve(jax.jacfwd(lambda t: residual(t, None)))  # the plain trial step
    ref, steps_ref, ok_ref = solve(None)  # optimistix's step (its linearisation's Jacobian)
    assert ok_own and ok_ref and steps_own == steps_ref and steps_own > 5
    np.testing.assert_allclose(own, ref, rtol=1e-5)
    np.testing.assert_allclose(own[:3], [1.5, -1.2, 0.3], atol=0.05)


def test_a_solve_returning_to_a_known_minimum_stops_there_and_not_below_it():
    """``options={"returning_to": (target, rss, radius)}`` (the fit's twin start): the solve stops at
    its first accepted point within ``radius`` of ``target`` whose Σr² is not below ``rss`` — fewer
    steps, the same minimum to the radius. A target it can get below does not stop it, nor does a
    target it never comes near."""
    from vrr_jax.inverse import _LevenbergMarquardt

    x = jnp.linspace(0.0, 2.0, 40)
    data = 1.5 * jnp.exp(-1.2 * x) + 0.3 + 0.01 * jnp.sin(37.0 * x)

    def residual(t, _):
        return t[0] * jnp.exp(t[1] * x) + t[2] - data

    solver = _LevenbergMarquardt(rtol=1e-7, atol=1e-9, norm=optx.rms_norm, jacobian=jax.jacfwd(lambda t: residual(t, None)))

    def solve(start, returning_to=None):
        options = None if returning_to is None else {"returning_to": tuple(jnp.asarray(v) for v in returning_to)}
        sol = optx.least_squares(residual, solver, jnp.asarray(start), max_steps=200, throw=False, options=options)
        value = np.asarray(sol.value)
        return value, int(sol.stats["num_steps"]), float(np.sum(np.asarray(residual(sol.value, None)) ** 2))

    minimum, _, rss = solve([0.2, 0.5, 0.0])
    plain, steps_plain, _ = solve([3.0, -3.0, 0.5])
    np.testing.assert_allclose(plain, minimum, atol=1e-4)  # the same minimum from the other start
    radius = 0.05
    back, steps_back, rss_back = solve([3.0, -3.0, 0.5], (minimum[:2], rss, radius))
    assert steps_back < steps_plain
    assert np.linalg.norm(back[:2] - minimum[:2]) <= radius and rss_back >= rss
    lower, steps_lower, _ = solve([3.0, -3.0, 0.5], (minimum[:2], 1e6, radius))  # always below that "minimum"
    far, steps_far, _ = solve([3.0, -3.0, 0.5], (minimum[:2] + 10.0, rss, radius))  # never near
    assert steps_lower == steps_far == steps_plain
    np.testing.assert_allclose(lower, plain, rtol=1e-6)


def test_camera_blur_is_fitted_and_a_fit_without_it_says_so(scene):
    """Self-consistency (our own splat render), then a camera blur the model does not share: a
    Gaussian of σ = 0.6 px by scipy. Fitted as a nuisance, it comes back with its error and the
    coefficients within 3σ; switched off, the fit is flagged misfit or misses by more than 3σ."""
    from scipy import ndimage

    sharp, depth, fov = scene
    truth = np.zeros(6)
    truth[3:] = [0.1, 0.3, -0.15]
    clean = np.asarray(render(sharp, depth, vrr.Eye(jnp.asarray(truth, jnp.float32)), fov_deg=fov, focus_m=FOCUS,
                              psf_method="splat", n_rays=20_000, key=KEY, psf_size=41))
    blurred = np.stack([ndimage.gaussian_filter(clean[..., c], 0.6, mode="reflect") for c in range(3)], axis=-1)
    obs = add_gaussian_noise(blurred, 0.005, seed=3)
    common = dict(fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=2, key=KEY, psf_size=41,
                  **{**SELF, "border": "auto"})
    fit = fit_image(sharp, depth, obs, **{**common, "camera_blur": "fit"})
    assert fit.camera_blur_px == pytest.approx(0.6, abs=0.1) and fit.camera_blur_var_error_px2 > 0
    assert "camera_blur_var_px2" in fit.parameter_names and "camera blur" in fit.uncertainty
    assert np.all(np.abs(fit.zernike_um - truth)[3:] < 3 * fit.standard_error_um)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        off = fit_image(sharp, depth, obs, **common)
    assert np.isnan(off.camera_blur_px)
    assert off.misfit or np.any(np.abs(off.zernike_um - truth)[3:] > 3 * off.standard_error_um)


def test_symmetry_starts_and_their_labels(scene):
    """The starts after a first answer: its twin and, with symmetry_starts, W(−u) and the x / y
    mirrors; a start equal to the answer (an eye without the flipped terms) is left out."""
    sharp, depth, fov = scene
    fitter = ImageFitter(sharp, depth, fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=3, key=KEY,
                         psf_size=41, **{**SELF, "symmetry_starts": True})
    z = np.zeros(10)
    z[3:] = [0.1, 0.3, -0.15, 0.05, -0.2, 0.1, 0.08]
    first = type("First", (), {"zernike_um": z})()
    labels = [label for label, _ in fitter._symmetry_starts(first)]
    assert labels == ["twin", "point reflection", "x mirror", "y mirror"]
    even = z.copy()
    even[6:] = 0.0  # no odd orders: W(−u) = W
    even[3] = 0.0  # no sine terms of order 2: the y mirror flips nothing
    first.zernike_um = even
    assert [label for label, _ in fitter._symmetry_starts(first)] == ["twin"]  # only the twin differs


def test_a_solve_that_needs_a_finer_wave_pupil_grid_gets_it(scene):
    """The wave model's pupil grid is fixed before the eye is known. A grid too coarse for the
    answer (here 128 samples where a 15-pixel grid at 3′ needs ≥ 157) is refitted with a finer one,
    with a warning, instead of the old ValueError ("wavefront too steep for pupil_samples=…")."""
    sharp, depth, fov = scene
    truth = np.zeros(6)
    truth[3:] = [0.05, 0.2, -0.1]
    obs = observe(sharp, depth, truth, fov, noise=0.01, seed=5)
    fitter = ImageFitter(sharp, depth, fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=2, key=KEY,
                         psf_method="wave", psf_size=15, pupil_samples=128, border="keep", depth_edges="keep",
                         model_discrepancy="off", symmetry_starts=False)
    with pytest.warns(UserWarning, match="more than the 128 compiled: refitting"):
        fit = fitter.fit(obs)
    assert fit.settings.render.psf.pupil_samples >= 157 and fit.psf_method == "wave"
    assert np.all(np.isfinite(fit.zernike_um)) and fit.converged


def test_the_discrepancy_term_is_the_refit_shift_under_the_alternative_model(scene):
    """model_discrepancy="spread": Δθ_k = (J_rᵀJ_r)⁻¹ J_rᵀ √w (μ_k − μ)/σ is the linear response of
    the answer to the alternative model k. Checked against an actual refit: the photo is the other
    pixel convention's image (a second fitter's prediction) at θ0, solved by the first model."""
    sharp, depth, fov = scene
    common = dict(fov_deg=fov, focus_m=FOCUS, pupil_diameter_mm=6.0, n_max=2, key=KEY, psf_size=41,
                  border="keep", depth_edges="keep", psf_method="splat", camera_blur="off", noise_sigma=0.01,
                  symmetry_starts=False)
    fitter = ImageFitter(sharp, depth, sharp_pixels="integrated", model_discrepancy="spread", **common)
    other = ImageFitter(sharp, depth, sharp_pixels="point", model_discrepancy="off", **common)
    assert fitter.alternative_names[0] == "sharp pixels point"
    theta0 = jnp.asarray([0.1, 0.3, -0.15, 0.0, 0.0, 1.0, 0.0], jnp.float32)
    own = fitter.predict(theta0)
    _, _, _, at = fitter._solve(theta0, own, fitter._scene, fitter._w)
    shift = np.asarray(fitter._discrepancy_shifts(theta0, own, fitter._scene, fitter._w, *at)[0])[0]
    eps = 0.25  # a quarter of the way to the other model: inside the linear regime
    refit, _, _, _ = fitter._solve(theta0, own + eps * (other.predict(theta0) - own), fitter._scene, fitter._w)
    actual = (np.asarray(refit) - np.asarray(theta0)) / eps
    jac_r = np.asarray(at[1], np.float64)
    sigma = np.sqrt(np.diag(np.linalg.inv(jac_r.T @ jac_r)))[:3]  # the noise-only errors (σ = 0.01)
    assert np.max(np.abs(actual[:3]) / sigma) > 1.0  # the conventions differ by more than the noise
    # Defocus and astigmatism: within 10% (measured 3%). The oblique astigmatism c3 of this eye is not
    # linear over eps (measured: refit −0.006 per unit at eps = 0.25, +0.025 at eps = 1; linear
    # response +0.007): the linear term is a first-order estimate, no more.
    assert np.all(np.abs(shift[1:3] - actual[1:3]) < 0.1 * np.abs(actual[1:3])), (shift, actual, sigma)
