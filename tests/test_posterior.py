"""emcee posterior around an image fit: agrees with the Laplace covariance; priors; diagnostics."""

import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax.inverse import fit_image
from vrr_jax.photos import add_gaussian_noise
from vrr_jax.posterior import GaussianPrior, corner_plot, population_prior, sample_posterior
from vrr_jax.render import render
from vrr_jax.scenes import room

KEY = jax.random.key(0)


@pytest.fixture(scope="module")
def fit():
    s = room(shape=(48, 64), fov_deg=64 * 3.0 / 60)
    sharp, depth = s.flatten()
    truth = np.array([0, 0, 0, 0.1, 0.3, -0.15])
    clean = render(sharp, depth, vrr.Eye(jnp.asarray(truth, jnp.float32)), fov_deg=s.fov_deg, focus_m=1.5,
                   psf_method="splat", n_rays=20_000, key=KEY, psf_size=41)
    obs = add_gaussian_noise(clean, 0.01, seed=1)
    return fit_image(sharp, depth, obs, fov_deg=s.fov_deg, focus_m=1.5, pupil_diameter_mm=6.0, n_max=2, key=KEY,
                     psf_size=41, border="keep", depth_edges="keep", psf_method="splat",  # self-consistency: our own render
                     symmetry_starts=False)  # the twin start only: the sampler takes whatever modes a fit found


def test_mcmc_agrees_with_the_laplace_covariance(fit, tmp_path):
    """Self-consistency (our own render): the default moves reach 50 τ well inside a 400-step budget,
    and the chain's spread is the Fisher covariance's."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # converged: no "shorter than 50 τ" warning
        res = sample_posterior(fit, n_walkers=16, n_steps=400, key=KEY, progress=False,
                               backend_path=tmp_path / "chain.h5")
    assert res.converged and res.n_steps < 400 and res.n_steps >= 50 * res.tau.max()
    assert 0.3 < res.acceptance_fraction < 0.9
    assert np.all(np.isfinite(res.tau)) and res.tau.max() < 5  # the DE mixture alone: τ ≈ 25-35 here
    sd = res.samples[:, :3].std(axis=0)
    np.testing.assert_allclose(sd, np.sqrt(np.diag(fit.fisher_covariance))[:3], rtol=0.2)
    np.testing.assert_allclose(res.mean[:3], fit.zernike_um[3:], atol=3 * fit.standard_error_um.max())
    lo, hi = res.interval(0.95)[:3].T
    assert np.all(lo < fit.zernike_um[3:]) and np.all(fit.zernike_um[3:] < hi)
    assert corner_plot(res, tmp_path / "corner.png").exists()
    # The chain was saved to HDF5: resuming continues it.
    more = sample_posterior(fit, n_walkers=16, n_steps=100, key=KEY, progress=False,
                            backend_path=tmp_path / "chain.h5", resume=True)
    assert more.n_steps == res.n_steps + 100


def _run_move(log_prob, move, n_par: int, n_steps: int = 3000, seed: int = 1):
    import emcee

    sampler = emcee.EnsembleSampler(32, n_par, log_prob, vectorize=True, moves=move)
    sampler.random_state = np.random.RandomState(seed).get_state()
    sampler.run_mcmc(np.random.default_rng(seed).normal(size=(32, n_par)) * 0.1, n_steps, progress=False)
    return sampler.get_chain(discard=200, flat=True), sampler.get_autocorr_time(tol=0, discard=200)


def test_the_laplace_move_samples_the_exact_posterior_when_its_approximation_is_off():
    """Metropolis–Hastings with the proposal ratio: the target is sampled exactly whatever the
    approximation's error (here a mean 0.5 σ off and a covariance 1.5² too wide, or too narrow),
    and a two-mode mixture proposal with the wrong weights still gives each mode its true mass."""
    from vrr_jax.posterior import laplace_move

    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4))
    cov = a @ a.T / 4 + 0.2 * np.eye(4)
    prec = np.linalg.inv(cov)
    mean = np.array([1.0, -2.0, 0.5, 0.0])

    def gaussian(x):
        d = x - mean
        return -0.5 * np.einsum("ni,ij,nj->n", d, prec, d)

    sd = np.sqrt(np.diag(cov))
    for factor in (1.5, 1 / 1.5):
        move = laplace_move(np.ones(1), (mean + 0.5 * sd)[None], (factor**2 * cov)[None])
        chain, tau = _run_move(gaussian, move, 4)
        assert tau.max() < 25
        np.testing.assert_allclose(chain.mean(axis=0), mean, atol=0.08 * sd.max())
        np.testing.assert_allclose(chain.std(axis=0), sd, rtol=0.06)
    # Two modes, 30% / 70% of the mass at x0 = -3 / +3; the proposal weights them 50 / 50.
    def two_modes(x):
        near = -0.5 * np.sum((x - [3.0, 0.0]) ** 2, axis=1)
        far = -0.5 * np.sum((x + [3.0, 0.0]) ** 2, axis=1)
        return np.logaddexp(np.log(0.7) + near, np.log(0.3) + far)

    move = laplace_move(np.array([0.5, 0.5]), np.array([[3.0, 0.0], [-3.0, 0.0]]), np.stack([np.eye(2)] * 2))
    chain, _ = _run_move(two_modes, move, 2)
    assert np.mean(chain[:, 0] < 0) == pytest.approx(0.3, abs=0.02)


def test_the_laplace_proposal_is_the_likelihood_times_the_prior():
    """With a Gaussian prior the proposal's mode is the product of the fit's Gaussian (θ, Fisher
    covariance) and the prior: checked against the Kalman form μ_p + C_p (C_p + C_L)⁻¹ (θ − μ_p)."""
    import types

    from vrr_jax.posterior import laplace_modes

    rng = np.random.default_rng(2)
    a = rng.normal(size=(5, 5))
    cov_l = a @ a.T / 5 + 0.1 * np.eye(5)  # c3, c4, c5 + two nuisance parameters
    theta = rng.normal(size=5)
    fit = types.SimpleNamespace(theta=theta, fisher_covariance=cov_l, covariance=cov_l, zernike_um=np.zeros(6),
                                alternatives=())
    prior = GaussianPrior(np.array([0.1, -0.2, 0.3]), np.diag([0.5, 0.2, 0.1]))
    weights, means, covs = laplace_modes(fit, prior, lambda t: np.zeros(len(t)))
    # The prior as a Gaussian over all five parameters, nuisances unconstrained (variance → ∞).
    cov_p = np.diag([0.5, 0.2, 0.1, 1e6, 1e6])
    mu_p = np.array([0.1, -0.2, 0.3, 0.0, 0.0])
    gain = cov_p @ np.linalg.inv(cov_p + cov_l)
    np.testing.assert_allclose(weights, [1.0])
    np.testing.assert_allclose(means[0], mu_p + gain @ (theta - mu_p), atol=1e-5)
    np.testing.assert_allclose(covs[0], cov_p - gain @ cov_p, atol=1e-5)


def test_population_prior_file_and_pupil_check(tmp_path):
    c = np.eye(15) * 0.01
    path = tmp_path / "pop.json"
    path.write_text(json.dumps({"mean": list(np.arange(15) * 0.01), "cov": c.tolist(), "pupil_diameter_mm": 6.0}))
    prior = population_prior(path, pupil_diameter_mm=6.0)
    assert prior.mean_um[0] == pytest.approx(0.03) and prior.cov_um2.shape == (12, 12)
    with pytest.raises(ValueError, match="5.0 mm"):
        population_prior(path, pupil_diameter_mm=5.0)
    with pytest.raises(ValueError, match="modes"):
        GaussianPrior(np.zeros(2), np.eye(2)).for_modes(3)


def test_log_probability_is_finite_with_finite_gradients_at_zero_aberration(fit):
    from vrr_jax.posterior import _log_prob_fn

    lp = _log_prob_fn(fit, GaussianPrior(np.zeros(3), np.eye(3) * 0.04))
    theta = jnp.asarray(np.concatenate([np.zeros(3), [0.0, 0.0, 1.0, 0.0]]), jnp.float32)[None]
    value = lp(theta)
    grad = jax.grad(lambda t: lp(t)[0])(theta)
    assert bool(jnp.all(jnp.isfinite(value))) and bool(jnp.all(jnp.isfinite(grad)))


def test_a_fit_flagged_misfit_is_sampled_with_a_warning_that_its_intervals_are_too_narrow(fit):
    import dataclasses

    flagged = dataclasses.replace(fit, misfit=True, covariance=fit.fisher_covariance * 9.0)
    with pytest.warns(UserWarning, match=r"flagged misfit .* understate the uncertainty .* up to 3\.0×"):
        sample_posterior(flagged, n_walkers=16, n_steps=5, key=KEY, progress=False)


def test_a_fit_without_a_positive_definite_information_is_sampled_with_de_moves_and_a_warning(fit):
    import dataclasses

    singular = np.zeros_like(fit.fisher_covariance)
    flat = dataclasses.replace(fit, fisher_covariance=singular, covariance=singular, alternatives=())
    with pytest.warns(UserWarning, match="no positive-definite Fisher information .*: sampling with the DE moves"):
        sample_posterior(flat, n_walkers=16, n_steps=5, key=KEY, progress=False)


def test_the_sandwich_adjustment_maps_the_white_noise_spread_to_the_robust_one():
    """Samples of N(μ, (F + P)⁻¹) become samples of N(μ, (S⁻¹ + P)⁻¹): checked by their covariance
    against the target, without and with a prior; where S = F⁻¹ the samples are unchanged."""
    import types

    from vrr_jax.posterior import PosteriorResult, sandwich_adjusted

    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(2, 5, 5))
    fisher_cov = a @ a.T / 5 + 0.1 * np.eye(5)
    robust = fisher_cov + b @ b.T / 5  # wider, and otherwise correlated
    theta = rng.normal(size=5)
    fit = types.SimpleNamespace(theta=theta, fisher_covariance=fisher_cov, covariance=robust, zernike_um=np.zeros(6),
                                alternatives=())
    for prior in (None, GaussianPrior(np.array([0.1, -0.2, 0.3]), np.diag([0.5, 0.2, 0.1]))):
        prec = np.zeros((5, 5))
        if prior is not None:
            prec[:3, :3] = np.linalg.inv(prior.cov_um2)
        chain_cov = np.linalg.inv(np.linalg.inv(fisher_cov) + prec)
        target = np.linalg.inv(np.linalg.inv(robust) + prec)
        mode = chain_cov @ (np.linalg.inv(fisher_cov) @ theta + np.concatenate([prec[:3, :3] @ [0.1, -0.2, 0.3] if
                                                                                 prior else np.zeros(3), np.zeros(2)]))
        draws = rng.multivariate_normal(mode, chain_cov, size=40_000)
        result = PosteriorResult(draws, tuple("abcde"), np.ones(5), 0.5, 1000, 0, 1, True)
        adjusted = sandwich_adjusted(result, fit, prior)
        assert adjusted.adjusted == "sandwich"
        np.testing.assert_allclose(np.cov(adjusted.samples.T), target, atol=0.03 * np.abs(target).max())
        np.testing.assert_allclose(adjusted.samples.mean(axis=0), mode, atol=0.02)
    same = types.SimpleNamespace(**{**vars(fit), "covariance": fisher_cov})
    np.testing.assert_allclose(sandwich_adjusted(result, same, prior).samples, draws, atol=1e-9)
    # A fit whose answer was moved for its unmodelled orders (coefficients = θ's + the correction):
    # the samples move with it, the nuisance parameters do not.
    moved = types.SimpleNamespace(**{**vars(same), "unmodelled_orders_correction_um": np.array([0.01, -0.02, 0.03])})
    np.testing.assert_allclose(sandwich_adjusted(result, moved, prior).samples - draws,
                               np.broadcast_to([0.01, -0.02, 0.03, 0, 0], draws.shape), atol=1e-9)


def test_too_few_walkers_is_refused(fit):
    with pytest.raises(ValueError, match="walkers"):
        sample_posterior(fit, n_walkers=4, n_steps=10, key=KEY, progress=False)


def test_the_default_ensemble_has_two_walkers_per_parameter_where_32_are_too_few(tmp_path):
    """A camera-blur fit of n_max = 4 has 17 parameters: 32 walkers (emcee's minimum is 34) would be
    refused, so n_walkers=None takes 2 per parameter there, and 32 for fewer parameters."""
    import h5py
    import jax.numpy as jnp

    from vrr_jax.settings import default_walkers

    assert default_walkers(7) == 32 and default_walkers(16) == 32 and default_walkers(17) == 34
    n_par = 17
    stand_in = types.SimpleNamespace(zernike_um=np.zeros(n_par - 2), theta=np.zeros(n_par),
                                     covariance=np.eye(n_par) * 0.01,
                                     parameter_names=tuple(f"p{i}" for i in range(n_par)),
                                     neg_log_likelihood_at=lambda t: 0.5 * jnp.sum(t * t) / 0.01)
    with pytest.warns(UserWarning):  # a 5-step chain is too short for τ
        sample_posterior(stand_in, n_steps=5, key=KEY, moves="stretch", progress=False,
                         backend_path=tmp_path / "chain.h5")
    with h5py.File(tmp_path / "chain.h5") as f:
        assert f["mcmc"]["chain"].shape == (5, 34, n_par)


def test_a_saved_fit_round_trips_and_samples_without_refitting(fit, tmp_path, monkeypatch):
    """ImageFit.save / load: one versioned format with its settings and data; the loaded fit rebuilds
    its model (same likelihood to float32 rounding) and samples the same chain without a refit."""
    import shutil

    from vrr_jax.inverse import ImageFit, ImageFitter
    from vrr_jax.posterior import read_chain

    fit.save(tmp_path / "fit.json")
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    for name in ("fit.json", "fit.data.npz"):  # self-contained: the pair can move
        shutil.move(tmp_path / name, moved / name)
    loaded = ImageFit.load(moved / "fit.json")
    assert loaded.fitter is None and loaded.settings == fit.settings and loaded.psf_method == "splat"
    assert loaded.settings.render.psf.size == 41 and loaded.psf_size == 41
    np.testing.assert_allclose(loaded.covariance, fit.covariance)
    np.testing.assert_array_equal(loaded.zernike_um, fit.zernike_um)
    assert loaded.parameter_names == fit.parameter_names and np.isfinite(loaded.psf_lost_fraction)

    def no_refit(*args, **kwargs):
        raise AssertionError("sampling a saved fit must not refit")

    monkeypatch.setattr(ImageFitter, "fit", no_refit)
    theta = jnp.asarray(fit.theta, jnp.float32)
    assert float(loaded.neg_log_likelihood_at(theta)) == pytest.approx(float(fit.neg_log_likelihood_at(theta)),
                                                                       rel=1e-5)
    with pytest.warns(UserWarning, match="shorter than 50"):
        a = sample_posterior(fit, n_walkers=16, n_steps=30, key=KEY, progress=False, backend_path=tmp_path / "a.h5")
    with pytest.warns(UserWarning, match="shorter than 50"):
        b = sample_posterior(loaded, n_walkers=16, n_steps=30, key=KEY, progress=False,
                             backend_path=tmp_path / "b.h5")
    np.testing.assert_allclose(a.samples, b.samples, atol=1e-5)
    with pytest.warns(UserWarning, match="shorter than 50"):
        assert read_chain(tmp_path / "b.h5").parameter_names == fit.parameter_names
    # Damaged or foreign files are refused with the reason
    (moved / "fit.data.npz").unlink()
    with pytest.raises(FileNotFoundError, match="data file"):
        ImageFit.load(moved / "fit.json")
    (moved / "old.json").write_text(json.dumps({"format": "vrr_jax.image_fit/1", "zernike_um": [0] * 6}))
    with pytest.raises(ValueError, match="re-run the fit"):
        ImageFit.load(moved / "old.json")


def test_walkers_are_evaluated_in_one_batch_shape():
    """emcee asks for all walkers, halves and quarters; each call is answered in batches of one shape
    (one compilation), padded by a repeated walker and cut back, with the values of one big call."""
    from vrr_jax.posterior import _batched

    shapes = []

    def log_prob(thetas):  # a stand-in that records the shapes it is called with
        shapes.append(thetas.shape)
        return -jnp.sum(thetas**2, axis=1)

    lp = _batched(log_prob, batch=3)
    rng = np.random.default_rng(0)
    for n in (10, 5, 3, 1):
        thetas = rng.normal(size=(n, 4))
        np.testing.assert_allclose(lp(thetas), -np.sum(thetas.astype(np.float32) ** 2, axis=1), rtol=1e-6)
    assert set(shapes) == {(3, 4)}
