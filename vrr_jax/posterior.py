r"""Posterior sampling of an :class:`~vrr_jax.inverse.ImageFit` with emcee.

``log p(θ | data) = −NLL(θ) + log prior(θ)`` over the fit's parameters (c_3 … c_{J−1}, shift, gain,
offset). The log-probability is jitted and vectorized over walkers (``jax.vmap``; emcee's
``vectorize=True``). Priors on the Zernike coefficients:

* ``GaussianPrior(mean_um, cov_um2)`` over c_3 … c_{J−1};
* :func:`population_prior` — the normal-population statistics of Thibos et al. (2002) (Indiana
  Aberration Study) read from a JSON file the user points to (keys ``mean``, ``cov``,
  ``pupil_diameter_mm``; OSA j from 0, µm — the format of ``shared/data/thibos2002/*.json``; the
  package ships no data);
* ``None`` — flat.

Shift, gain and offset always get flat priors. Walkers start in a small ball around the fit,
scaled by its (Fisher) standard errors. Burn-in is 2 τ_max and thinning τ_max/2, with τ the
integrated autocorrelation time per parameter; a chain shorter than 50 τ_max gets a warning.
The likelihood is the fit's white-noise one, so a fit flagged ``misfit`` (its residuals are not
white noise) is sampled with a warning: the chain's spread is then the Fisher covariance's, not
the fit's wider robust one (:func:`misfit_warning`); :func:`sandwich_adjusted` maps the samples to
the robust spread (the curvature adjustment of a misspecified likelihood), which widens the
intervals but cannot remove a model's bias.

Moves: ``moves="laplace"`` (default) proposes mostly from the fit's own Laplace approximation, an
independence Metropolis–Hastings move (80%), and mixes in emcee's differential-evolution move
(15%, Ter Braak 2006) and its snooker variant (5%, Ter Braak & Vrugt 2008). The proposal is a
mixture over the fit and its distinct alternatives (the twin minima) ``m`` of multivariate Student
t densities ``t_ν(θ; μ_m, Σ_m)``, ν = ``LAPLACE_DF`` (tails heavier than the Gaussian it
approximates, so the importance weights stay bounded): ``Σ_m = (F_m + P)⁻¹`` with ``F_m`` the
mode's Fisher information (the NLL's Gauss–Newton curvature, at the fit's σ) and ``P`` the prior's
precision on c_3 … c_{J−1}, ``μ_m = Σ_m (F_m θ_m + P μ_prior)`` (one Newton step from the mode to the
posterior's), and weights ``∝ p(μ_m | data) |Σ_m|^½`` (Laplace evidence). A proposal ``θ' ~ g`` is
accepted with probability ``min(1, p(θ') g(θ) / (p(θ) g(θ')))``, so the chain's target is the exact
posterior whatever the approximation's error; only its speed depends on it. A nonlinear model's
posterior mean sits off its mode (~1 σ on the README's 16-parameter fit), which halves the
acceptance, so the proposal is re-centred once, at step ``RECENTRE_AT_STEP`` = 100, on the mean of
the chain's steps 50–99 (each component on the samples nearest it; the covariances stay): an
adaptation that stops after a finite time keeps the chain ergodic for the exact posterior (Roberts &
Rosenthal 2007), and a resumed chain is re-centred from its saved steps, so it continues with the
kernel the unbroken run had. Measured: on a
16-dimensional Gaussian with 32 walkers, τ ≈ 3.5 steps against ≈ 58 for the DE mixture and ≈ 200
for the stretch move; with the Laplace covariance 1.5× too narrow or too wide, τ ≈ 7 and ≈ 18.
On the README's 16-parameter fit the chain reaches 50 τ in 300 steps (5 min; τ_max 5.7), where the DE
mixture had not in 2000 (33.6 min; τ_max 64) — BENCHMARKS, "Posterior sampling".
``moves="de"`` is the DE mixture alone (80% / 20%), ``moves="stretch"`` emcee's default; any emcee
move list is passed through.
``backend_path`` (HDF5, emcee's ``HDFBackend``) saves the chain and resumes it — the one posterior
format of the package (``vrr sample`` and ``vrr run`` both write it; read it back with
:func:`read_chain`). A fit loaded from its file (:meth:`~vrr_jax.inverse.ImageFit.load`) samples
like a fresh one: its fitter is rebuilt from the saved data and settings, nothing is refitted.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .messages import warn
from .inverse import ImageFit
from .io import read_population_statistics
from .settings import MAX_CHAIN_STEPS, MAX_WALKERS, POSTERIOR_MOVES, default_walkers

TARGET_TAU = 50.0  # a chain this many τ_max long is converged (the stopping rule and the result's flag)
LAPLACE_DF = 5.0  # Student-t degrees of freedom of the Laplace proposal (module docstring)
LAPLACE_MOVES = (("laplace", 0.8), ("de", 0.15), ("snooker", 0.05))  # the default moves="laplace" mixture
RECENTRE_AT_STEP = 100  # the Laplace proposal moves to the mean of the chain's steps 50 … 99 (module docstring)

__all__ = ["GaussianPrior", "population_prior", "PosteriorResult", "sample_posterior", "read_chain", "corner_plot",
           "laplace_modes", "LaplaceProposal", "laplace_move", "misfit_warning", "sandwich_adjusted",
           "claim_chain", "split_rhat_and_ess"]


@dataclasses.dataclass(frozen=True)
class GaussianPrior:
    """Gaussian prior on c_3 … c_{J−1} (µm)."""

    mean_um: np.ndarray
    cov_um2: np.ndarray

    def __post_init__(self):
        from .io import check_covariance

        check_covariance(np.asarray(self.mean_um, np.float64), np.asarray(self.cov_um2, np.float64))

    def for_modes(self, n_fit: int) -> "GaussianPrior":
        m = np.asarray(self.mean_um, dtype=np.float64)
        c = np.asarray(self.cov_um2, dtype=np.float64)
        if m.size < n_fit:
            raise ValueError(f"prior covers {m.size} modes, the fit has {n_fit} (j = 3 … {n_fit + 2})")
        return GaussianPrior(m[:n_fit], c[:n_fit, :n_fit])


def population_prior(path: str | Path, *, pupil_diameter_mm: float | None = None) -> GaussianPrior:
    """Population mean and covariance of c_3 … (OSA j from 0 in the file; piston and tilt dropped)."""
    mean, cov, _ = read_population_statistics(path, pupil_diameter_mm=pupil_diameter_mm)
    return GaussianPrior(mean[3:], cov[3:, 3:])


@dataclasses.dataclass(frozen=True)
class PosteriorResult:
    samples: np.ndarray  # [n, P] after burn-in and thinning
    parameter_names: tuple[str, ...]
    tau: np.ndarray  # [P] integrated autocorrelation time (steps)
    acceptance_fraction: float
    n_steps: int
    burn: int
    thin: int
    converged: bool  # chain ≥ 50 τ_max
    adjusted: str | None = None  # "sandwich": samples mapped by sandwich_adjusted
    rhat: np.ndarray | None = None  # [P] rank-normalised split R-hat over the walkers (after burn-in)
    ess: np.ndarray | None = None  # [P] bulk effective sample size (after burn-in)

    def interval(self, level: float = 0.68) -> np.ndarray:
        """Central credible intervals ``[P, 2]``."""
        lo, hi = 50 * (1 - level), 50 * (1 + level)
        return np.percentile(self.samples, [lo, hi], axis=0).T

    @property
    def mean(self) -> np.ndarray:
        return self.samples.mean(axis=0)

    def diagnostics(self) -> dict:
        """``tau_max``, ``rhat_max`` and ``ess_bulk_min`` over the parameters; None where the chain is too
        short to estimate them (JSON-ready)."""
        def extreme(values, pick):
            v = None if values is None else np.asarray(values, np.float64)
            return float(pick(v)) if v is not None and v.size and np.all(np.isfinite(v)) else None

        return {"tau_max": extreme(self.tau, np.max), "rhat_max": extreme(self.rhat, np.max),
                "ess_bulk_min": extreme(self.ess, np.min)}


def _log_prob_fn(fit: ImageFit, prior: GaussianPrior | None):
    n_fit = len(fit.zernike_um) - 3
    if hasattr(fit, "model"):
        fit.model()  # built (or rebuilt from a saved fit's data) before tracing
    nll = fit.neg_log_likelihood_at
    if prior is not None:
        p = prior.for_modes(n_fit)
        mean = jnp.asarray(p.mean_um)
        prec = jnp.asarray(np.linalg.inv(p.cov_um2))
    else:
        mean = prec = None

    def log_prob(theta):
        lp = -nll(theta)
        if mean is not None:
            d = theta[:n_fit] - mean.astype(theta.dtype)
            lp = lp - 0.5 * d @ prec.astype(theta.dtype) @ d
        return jnp.where(jnp.isfinite(lp), lp, -jnp.inf)

    return jax.jit(jax.vmap(log_prob))


WALKER_BATCH_DIVISOR = 4  # emcee asks for all walkers, halves (red-blue moves) or quarters (snooker)


def _batched(log_prob, batch: int):
    """``log_prob`` [B, P] → [B] as a NumPy function of any number of walkers, evaluated in batches
    of exactly ``batch`` (the last padded by repeating a walker): one compiled shape for every call
    emcee makes, instead of one compilation per batch size (3.3 s each for a 48×64 room)."""
    dtype = jnp.result_type(float)

    def lp(thetas):
        thetas = np.asarray(thetas, dtype)
        n = thetas.shape[0]
        padded = np.concatenate([thetas, np.repeat(thetas[:1], -n % batch, axis=0)])
        parts = [log_prob(jnp.asarray(padded[i:i + batch])) for i in range(0, padded.shape[0], batch)]
        return np.asarray(jnp.concatenate(parts), dtype=np.float64)[:n]

    return lp


def _prior_precision(prior: GaussianPrior | None, n_fit: int, n_par: int) -> tuple[np.ndarray, np.ndarray]:
    """The prior's precision ``P`` [P, P] over all parameters (zero outside c_3 … c_{J−1}) and ``P μ_prior``."""
    prec, pull = np.zeros((n_par, n_par)), np.zeros(n_par)
    if prior is not None:
        p = prior.for_modes(n_fit)
        prec[:n_fit, :n_fit] = np.linalg.inv(p.cov_um2)
        pull[:n_fit] = prec[:n_fit, :n_fit] @ p.mean_um
    return prec, pull


def _laplace_mode(theta, fisher_cov, prec: np.ndarray, pull: np.ndarray):
    """One mode's Laplace posterior: ``(μ, Σ, L)`` with ``Σ = (F + P)⁻¹ = (L Lᵀ)⁻¹`` and
    ``μ = Σ (F θ + P μ_prior)`` (module docstring); raises ``LinAlgError`` where ``F + P`` is not
    positive definite."""
    cov = np.asarray(fisher_cov, np.float64)
    info = np.linalg.pinv(0.5 * (cov + cov.T))
    post_info = 0.5 * (info + info.T) + prec
    chol = np.linalg.cholesky(post_info)
    post_cov = np.linalg.inv(post_info)
    return np.linalg.solve(post_info, info @ np.asarray(theta, np.float64) + pull), 0.5 * (post_cov + post_cov.T), chol


def laplace_modes(fit, prior: GaussianPrior | None, log_prob) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Laplace approximation of the posterior around ``fit`` and its alternatives (module
    docstring): ``(weights [M], means [M, P], covariances [M, P, P])``. ``log_prob`` maps ``[B, P]``
    parameter vectors to log posterior densities (NumPy); a mode whose information is not positive
    definite, or where the posterior is not finite, is left out."""
    n_par = fit.theta.size
    prec, pull = _prior_precision(prior, len(fit.zernike_um) - 3, n_par)
    means, covs, log_dets = [], [], []
    for mode in (fit, *getattr(fit, "alternatives", ())):
        theta = getattr(mode, "theta", None)
        cov = getattr(mode, "fisher_covariance", None)
        cov = mode.covariance if cov is None else cov
        if theta is None or np.shape(theta) != (n_par,) or np.shape(cov) != (n_par, n_par):
            continue
        try:
            mean, post_cov, chol = _laplace_mode(theta, cov, prec, pull)
        except np.linalg.LinAlgError:
            continue
        means.append(mean)
        covs.append(post_cov)
        log_dets.append(-2.0 * np.sum(np.log(np.diag(chol))))  # log |Σ_m|
    if not means:
        raise ValueError("the fit has no positive-definite Fisher information to build the Laplace proposal from")
    log_w = np.asarray(log_prob(np.stack(means)), np.float64) + 0.5 * np.asarray(log_dets)
    keep = np.isfinite(log_w)
    if not keep.any():
        raise ValueError("the posterior is not finite at the fit's modes; no Laplace proposal")
    w = np.where(keep, np.exp(np.where(keep, log_w, -np.inf) - np.max(log_w[keep])), 0.0)
    keep &= w > 1e-9 * w.max()  # a mode this improbable would only waste proposals
    w = w[keep]
    return w / w.sum(), np.stack(means)[keep], np.stack(covs)[keep]


class LaplaceProposal:
    """The independence proposal ``g = Σ_m w_m t_ν(μ_m, Σ_m)`` (module docstring) as emcee's
    ``MHMove`` proposal function: ``(coords, random) → (θ', ln g(θ) − ln g(θ'))``."""

    def __init__(self, weights: np.ndarray, means: np.ndarray, covs: np.ndarray, df: float = LAPLACE_DF):
        self.weights = np.asarray(weights, np.float64)
        self.means = np.array(means, np.float64)
        self.chols = np.linalg.cholesky(np.asarray(covs, np.float64))  # [M, P, P]
        self.inv_chols = np.linalg.inv(self.chols)
        self.df = float(df)
        self.log_norm = np.log(self.weights) - np.sum(np.log(np.diagonal(self.chols, axis1=1, axis2=2)), axis=1)

    def _whitened(self, x: np.ndarray) -> np.ndarray:  # [n, M, P]
        return np.einsum("mij,nmj->nmi", self.inv_chols, x[:, None, :] - self.means[None])

    def log_density(self, x: np.ndarray) -> np.ndarray:
        """``ln g(x)`` up to a constant shared by the components, ``x`` [n, P]."""
        z = self._whitened(x)
        n_par = self.means.shape[1]
        terms = self.log_norm - 0.5 * (self.df + n_par) * np.log1p(np.sum(z * z, axis=-1) / self.df)  # [n, M]
        top = terms.max(axis=1)
        return top + np.log(np.exp(terms - top[:, None]).sum(axis=1))

    def __call__(self, coords: np.ndarray, random) -> tuple[np.ndarray, np.ndarray]:
        n, n_par = coords.shape
        m = random.choice(len(self.weights), size=n, p=self.weights)
        z = random.randn(n, n_par) * np.sqrt(self.df / random.chisquare(self.df, size=n))[:, None]
        q = self.means[m] + np.einsum("nij,nj->ni", self.chols[m], z)
        return q, self.log_density(coords) - self.log_density(q)

    def recentre(self, samples: np.ndarray) -> None:
        """Move each component's centre to the mean of the ``samples`` [n, P] nearest to it (whitened
        distance), where it has at least 4 P of them; the shapes and weights stay."""
        nearest = np.argmin(np.sum(self._whitened(samples) ** 2, axis=-1), axis=1)
        for m in range(len(self.weights)):
            mine = samples[nearest == m]
            if len(mine) >= 4 * samples.shape[1]:
                self.means[m] = mine.mean(axis=0)


def laplace_move(weights: np.ndarray, means: np.ndarray, covs: np.ndarray, df: float = LAPLACE_DF):
    """emcee's Metropolis–Hastings move proposing from :class:`LaplaceProposal` (independently of the
    walker's position); the proposal is the move's ``get_proposal``."""
    import emcee

    return emcee.moves.MHMove(LaplaceProposal(weights, means, covs, df), ndim=np.shape(means)[1])


def _named_moves(name: str, fit, prior: GaussianPrior | None, log_prob):
    """emcee's moves for one of ``POSTERIOR_MOVES`` (module docstring), and the Laplace proposal they
    re-centre (None without one). A fit with no Laplace approximation gets the DE moves, with a warning."""
    import emcee

    if name not in POSTERIOR_MOVES:
        raise ValueError(f"moves must be one of {POSTERIOR_MOVES} or a list of emcee moves, got {name!r}")
    if name == "laplace":
        try:
            modes = laplace_modes(fit, prior, log_prob)
        except ValueError as err:
            warn(f"{err}: sampling with the DE moves alone")
            name = "de"
        else:
            laplace = laplace_move(*modes)
            make = {"laplace": lambda: laplace, "de": emcee.moves.DEMove, "snooker": emcee.moves.DESnookerMove}
            return [(make[n](), weight) for n, weight in LAPLACE_MOVES], laplace.get_proposal
    if name == "de":
        return [(emcee.moves.DEMove(), 0.8), (emcee.moves.DESnookerMove(), 0.2)], None
    return emcee.moves.StretchMove(), None


def sample_posterior(
    fit: ImageFit,
    *,
    n_walkers: int | None = None,
    n_steps: int = 2000,
    prior: GaussianPrior | None = None,
    key: jax.Array,
    backend_path: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    init_scale: float = 0.5,
    moves=POSTERIOR_MOVES[0],
    target_tau: float | None = TARGET_TAU,
    check_every: int = 100,
) -> PosteriorResult:
    """Sample ``p(θ | data)`` around ``fit`` with emcee (see the module docstring).

    ``n_steps`` is the step budget: every ``check_every`` steps the integrated autocorrelation
    time is estimated and sampling stops once the chain is ``target_tau`` τ_max long (default 50,
    the convergence rule of the result; ``None`` runs the whole budget). Stopping early changes
    nothing else: the chain is the first part of the one the full budget would give.

    ``n_walkers=None`` takes ``settings.default_walkers`` (32, or 2 per parameter where that is
    more). Reproducible from ``key``: the walkers' start and emcee's own generator are both seeded from
    it. ``backend_path`` (HDF5) keeps the chain: an existing file is continued with
    ``resume=True``, replaced with ``overwrite=True`` (the old chain stays until the new one is
    complete), and otherwise refused — a chain is never silently reset.
    """
    import emcee

    n_par = fit.theta.size
    if n_walkers is None:
        n_walkers = default_walkers(n_par)
    if n_walkers < 2 * n_par:
        raise ValueError(f"emcee needs at least 2 x {n_par} walkers for {n_par} parameters, got {n_walkers}")
    if int(n_steps) != n_steps or not 1 <= n_steps <= MAX_CHAIN_STEPS:
        raise ValueError(f"n_steps must be an integer in [1, {MAX_CHAIN_STEPS:,}], got {n_steps}")
    if n_walkers > MAX_WALKERS:
        raise ValueError(f"n_walkers must be at most {MAX_WALKERS:,}, got {n_walkers}")
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other")
    if getattr(fit, "misfit", False):
        warn(misfit_warning(fit))
    lp = _batched(_log_prob_fn(fit, prior), -(-n_walkers // WALKER_BATCH_DIVISOR))
    recentred = None  # the Laplace proposal, re-centred once at step RECENTRE_AT_STEP (moves="laplace")

    scale = np.sqrt(np.clip(np.diag(fit.covariance), 1e-12, None))
    seed = np.asarray(jax.random.key_data(key), dtype=np.uint32).ravel()
    rng = np.random.default_rng(seed)
    backend = None
    start = fit.theta + init_scale * scale * rng.normal(size=(n_walkers, n_par))
    final_path = tmp_path = claim = None
    if backend_path is not None:
        final_path = Path(backend_path)
        claim = claim_chain(final_path)
    try:
        if backend_path is not None:
            backend, start, tmp_path = _open_backend(final_path, start, n_walkers, n_par, int(n_steps),
                                                     resume=resume, overwrite=overwrite)
        if isinstance(moves, str):
            moves, recentred = _named_moves(moves, fit, prior, lp)
        sampler = emcee.EnsembleSampler(n_walkers, n_par, lp, vectorize=True, backend=backend, moves=moves)
        if start is not None:  # a fresh chain: emcee's moves draw from a RandomState seeded by the key (emcee
            sampler.random_state = np.random.RandomState(seed).get_state()  # silently ignores other states)
        try:
            _run_until_converged(sampler, start, int(n_steps), progress=progress, target_tau=target_tau,
                                 check_every=int(check_every), recentre=recentred)
            if final_path is not None:  # the names travel with the chain
                import h5py

                with h5py.File(tmp_path or final_path, "a") as f:
                    f[backend.name].attrs["parameter_names"] = list(fit.parameter_names)
        except BaseException:
            if tmp_path is not None:
                tmp_path.unlink(missing_ok=True)
            raise
        if tmp_path is not None:
            os.replace(tmp_path, final_path)  # a new chain lands (or replaces the old one) only when complete
            backend.filename = str(final_path)
    finally:
        if claim is not None:
            claim.release()
    return _summarise(sampler, fit.parameter_names)


def misfit_warning(fit) -> str:
    """What a posterior of a fit flagged ``misfit`` does not know: its likelihood takes the residuals for
    white noise, so its spread is the Fisher covariance's, narrower than the fit's robust one."""
    n_fit = len(fit.zernike_um) - 3
    fisher = getattr(fit, "fisher_covariance", None)
    wider = ""
    if fisher is not None:
        ratio = np.sqrt(np.diag(fit.covariance)[:n_fit] / np.clip(np.diag(fisher)[:n_fit], 1e-300, None))
        wider = f" (the fit's robust standard errors are up to {float(np.max(ratio)):.1f}× the Fisher ones)"
    return (f"the fit is flagged misfit (reduced χ² {fit.reduced_chi2:.2f}, residual correlation "
            f"{fit.residual_correlation:.2f}): the posterior's likelihood takes the residuals for white noise, so "
            f"its intervals understate the uncertainty{wider}; sandwich_adjusted (vrr sample --adjust sandwich) "
            f"widens them to the robust spread, or fix the model")


def _run_until_converged(sampler, start, n_steps: int, *, progress: bool, target_tau, check_every: int,
                         recentre: LaplaceProposal | None = None) -> None:
    """Run up to ``n_steps`` more steps (one progress bar, over the budget until τ is first estimated,
    then over the steps the stop rule predicts, so its ETA is the expected one), stopping after a multiple
    of ``check_every`` once the whole chain is ``target_tau`` τ_max long: the chain it stops with is
    the first part of the one the whole budget gives (one generator, one random stream).
    ``recentre`` is re-centred on the chain's steps ``RECENTRE_AT_STEP // 2 … RECENTRE_AT_STEP − 1``
    once the chain has them (a resumed chain at once: the kernel is the one the unbroken run had)."""
    from tqdm.auto import tqdm

    if check_every < 1:
        raise ValueError(f"check_every must be a positive integer, got {check_every}")

    def recentre_now():
        recentre.recentre(sampler.get_chain()[RECENTRE_AT_STEP // 2:RECENTRE_AT_STEP].reshape(-1, sampler.ndim))

    state = sampler.get_last_sample() if start is None else start  # None: resume the saved chain
    if recentre is not None and sampler.iteration >= RECENTRE_AT_STEP:  # resumed at or past it
        recentre_now()
    with tqdm(total=n_steps, desc="sampling", unit="step", disable=not progress) as bar:
        for done, _ in enumerate(sampler.sample(state, iterations=n_steps), start=1):
            bar.update(1)
            if recentre is not None and sampler.iteration == RECENTRE_AT_STEP:
                recentre_now()
            if target_tau and done % check_every == 0 and done < n_steps:
                tau = np.asarray(sampler.get_autocorr_time(tol=0), dtype=np.float64)
                bar.set_postfix(tau_max=f"{np.max(tau):.1f}", refresh=False)
                if np.all(np.isfinite(tau)):  # the bar's end (and so its ETA): the check at which the stop
                    # rule predicts the chain will be target_tau τ long
                    needed = max(1, int(math.ceil(target_tau * float(np.max(tau)))) - (sampler.iteration - done))
                    bar.total = max(done, min(n_steps, -(-needed // check_every) * check_every))
                    bar.refresh()
                if np.all(np.isfinite(tau)) and sampler.iteration >= target_tau * float(np.max(tau)):
                    return


def _summarise(chain, names) -> PosteriorResult:
    """Burn-in 2 τ_max, thinning τ_max/2 and the 50 τ convergence rule, from an emcee sampler or backend."""
    chain_len = int(chain.iteration)
    if chain_len < 1:
        raise ValueError("the chain has no steps; nothing to summarise")
    with warnings.catch_warnings():  # emcee warns on chains too short for its estimate; said below instead
        warnings.simplefilter("ignore")
        tau = np.asarray(chain.get_autocorr_time(tol=0), dtype=np.float64)
    finite = tau[np.isfinite(tau)]
    if finite.size < tau.size:  # a chain of a few steps (or a stuck walker) has no autocorrelation estimate
        tau_max = math.nan
        converged = False
        warn(f"chain of {chain_len} steps is too short to estimate its autocorrelation time τ; "
             f"summarised with half of it as burn-in and no thinning — run longer (50 τ)")
        burn, thin = chain_len // 2, 1
    else:
        tau_max = float(np.max(finite))
        converged = chain_len >= TARGET_TAU * tau_max
        if not converged:
            warn(f"chain of {chain_len} steps is shorter than 50 τ = {50 * tau_max:.0f} steps "
                 f"(τ_max = {tau_max:.1f}); intervals may be unreliable — run longer")
        burn = int(min(2 * tau_max, chain_len // 2))
        thin = max(1, int(tau_max / 2))
    samples = chain.get_chain(discard=burn, thin=thin, flat=True)
    rhat, ess = split_rhat_and_ess(chain.get_chain(discard=burn))
    acceptance = float(np.mean(chain.acceptance_fraction)) if hasattr(chain, "acceptance_fraction") else \
        float(np.mean(chain.accepted / max(chain_len, 1)))
    return PosteriorResult(samples, tuple(names), tau, acceptance, chain_len, burn, thin, bool(converged),
                           rhat=rhat, ess=ess)


def split_rhat_and_ess(chain: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rank-normalised split R-hat and bulk effective sample size of ``chain`` ``[steps, walkers, P]``
    (Vehtari, Gelman, Simpson, Carpenter & Bürkner 2021, Bayesian Analysis 16:667), each walker a
    chain. Every walker is split in halves; the pooled draws are replaced by their normal scores
    ``Φ⁻¹((rank − 3/8) / (S + 1/4))``; ``R̂ = √(var⁺ / W)`` with ``var⁺ = (n−1)/n W + B/n``; the ESS is
    ``M n / τ``, ``τ = −1 + 2 Σ ρ̂`` summed over Geyer's initial positive, monotone pairs of the
    multi-chain autocorrelation ``ρ̂_t = 1 − (W − mean autocovariance_t) / var⁺``. Independent draws
    give R̂ ≈ 1 and an ESS near the number of draws; R̂ > 1.01 says the walkers have not mixed."""
    from scipy.special import ndtri

    x = np.asarray(chain, np.float64)
    n_steps, n_chains, n_par = x.shape
    half = n_steps // 2
    if half < 2:
        nan = np.full(n_par, np.nan)
        return nan, nan
    x = np.concatenate([x[:half], x[-half:]], axis=1)  # [n, 2M, P]
    n, m = x.shape[:2]
    ranks = np.argsort(np.argsort(x.reshape(-1, n_par), axis=0), axis=0).reshape(x.shape) + 1.0
    z = ndtri((ranks - 0.375) / (n * m + 0.25))
    means = z.mean(axis=0)
    w = z.var(axis=0, ddof=1).mean(axis=0)
    b = n * means.var(axis=0, ddof=1)
    var_plus = (n - 1) / n * w + b / n
    rhat = np.sqrt(var_plus / w)
    centred = z - means
    spectrum = np.fft.rfft(centred, n=2 * n, axis=0)
    acov = np.fft.irfft(np.abs(spectrum) ** 2, axis=0)[:n] / n  # [n, 2M, P] each chain's autocovariance
    rho = 1.0 - (w - acov.mean(axis=1)) / var_plus  # [n, P]; rho[0] = 1 up to (n−1)/n
    rho[0] = 1.0
    ess = np.empty(n_par)
    for p in range(n_par):
        pairs = rho[:-1:2, p] + rho[1::2, p]  # Geyer: sums of adjacent pairs, kept while positive ...
        k = int(np.argmax(pairs <= 0)) if np.any(pairs <= 0) else len(pairs)
        pairs = np.minimum.accumulate(pairs[:k])  # ... and made monotone
        tau = -1.0 + 2.0 * float(np.sum(pairs))
        ess[p] = n * m / max(tau, 1.0 / np.log10(n * m))  # the bound Stan's implementation uses
    return rhat, ess


def sandwich_adjusted(result: PosteriorResult, fit, prior: GaussianPrior | None = None) -> PosteriorResult:
    """The posterior's samples with the curvature adjustment of a misspecified likelihood (Ribatet,
    Cooley & Davison 2012; Shaby 2014, the "open-faced sandwich"): ``θ' = μ + Ω (θ − μ)`` with ``μ``
    the Laplace mode of the fit (:func:`laplace_modes`), ``Ω = L_t L_c⁻¹`` from the Cholesky factors
    of the chain's Laplace covariance ``Σ_c = (F + P)⁻¹`` and the target ``Σ_t = (S⁻¹ + P)⁻¹`` (``F``
    the fit's Fisher information, ``S`` its robust sandwich covariance, ``P`` the prior's precision
    on c_3 … c_{J−1}). The adjusted samples have the robust spread where the white-noise likelihood
    is wrong (a fit flagged misfit) and are unchanged where ``S = F⁻¹``. Where the fit moved its
    answer for the orders it leaves out (``unmodelled_orders_correction_um``: its coefficients are
    θ's plus that), the samples move with it. A local, one-mode map: a multi-modal chain (the
    single-depth twins) is mapped about the fit's mode only."""
    prec, pull = _prior_precision(prior, len(fit.zernike_um) - 3, fit.theta.size)
    mode, current, _ = _laplace_mode(fit.theta, fit.fisher_covariance, prec, pull)
    _, target, _ = _laplace_mode(fit.theta, fit.covariance, prec, pull)
    omega = np.linalg.cholesky(target) @ np.linalg.inv(np.linalg.cholesky(current))
    moved = np.zeros(fit.theta.size)
    correction = getattr(fit, "unmodelled_orders_correction_um", None)
    if correction is not None:
        moved[:len(correction)] = correction
    samples = mode + moved + (np.asarray(result.samples, np.float64) - mode) @ omega.T
    return dataclasses.replace(result, samples=samples, adjusted="sandwich")


def read_chain(path: str | Path) -> PosteriorResult:
    """A saved posterior (the HDF5 chain of :func:`sample_posterior` / ``vrr sample`` / ``vrr run``),
    summarised as :func:`sample_posterior` does."""
    import emcee
    import h5py

    path = Path(path)
    if not path.is_file() or not h5py.is_hdf5(path):
        raise ValueError(f"{path}: not an HDF5 chain file")
    backend = emcee.backends.HDFBackend(str(path), read_only=True)
    with h5py.File(path, "r") as f:
        names = f[backend.name].attrs.get("parameter_names")
    names = [str(n) for n in names] if names is not None else [f"p{i}" for i in range(backend.shape[1])]
    return _summarise(backend, names)


CHAIN_BYTES_PER_VALUE = 8  # emcee's HDF5 backend stores float64 samples and log-probabilities


def claim_chain(path: Path):
    """The exclusive claim on a chain file (:class:`vrr_jax.safe_files.Claim`), held while sampling: a
    second process sampling into, resuming or replacing the same chain is refused before it writes."""
    from .safe_files import Claim

    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: folder {str(path.parent)!r} does not exist")
    claim = Claim(path.with_name(f".{path.name}.lock"), what=f"another sampler of {path.name}",
                  subject=f"the chain {path}").acquire()
    for stale in path.parent.glob(f".{path.name}.partial-*"):  # left by a killed sampler (ours is not made yet)
        stale.unlink(missing_ok=True)
    return claim


def _open_backend(path: Path, start, n_walkers: int, n_par: int, n_steps: int, *, resume: bool, overwrite: bool):
    """``(backend, start or None, temporary path or None)`` for the HDF5 chain file ``path``: a fresh
    or replacing chain is written to a temporary name and renamed over ``path`` when complete (a
    killed or failed run leaves nothing under the final name); a resumed one grows in place. The
    disk must hold the chain (a full disk can crash the HDF5 library instead of raising)."""
    import emcee
    import h5py

    from .safe_files import check_free_space

    exists = path.exists()
    if exists and not (resume or overwrite):
        raise FileExistsError(f"{path} exists (a saved chain?): pass resume=True (--resume) to continue it or "
                              f"overwrite=True (--overwrite) to replace it")
    check_free_space(path.parent, n_steps * n_walkers * (n_par + 2) * CHAIN_BYTES_PER_VALUE,
                     f"a chain of {n_steps} steps x {n_walkers} walkers")
    if exists and resume:
        if not h5py.is_hdf5(path):
            raise ValueError(f"{path}: not an HDF5 chain file; cannot resume from it")
        try:
            backend = emcee.backends.HDFBackend(str(path))
            shape = backend.shape
            iteration = backend.iteration
        except (KeyError, OSError, AttributeError) as err:
            raise ValueError(f"{path}: not an emcee chain ({err}); cannot resume from it") from None
        if tuple(shape) != (n_walkers, n_par):
            raise ValueError(f"{path}: the saved chain has {shape[0]} walkers x {shape[1]} parameters, this fit "
                             f"needs {n_walkers} x {n_par}")
        if iteration > 0:
            return backend, None, None
        backend.reset(n_walkers, n_par)
        return backend, start, None
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}{path.suffix}")
    backend = emcee.backends.HDFBackend(str(tmp))
    backend.reset(n_walkers, n_par)
    return backend, start, tmp


CORNER_MIN_SAMPLES_FOR_CONTOURS = 200  # fewer: points only (corner's contours need a density to draw)


def corner_plot(result: PosteriorResult, path: str | Path, *, truths=None, n_modes: int | None = None) -> Path:
    """Corner plot (the ``corner`` package) of the coefficients (first ``n_modes`` parameters)."""
    import corner

    from .charts import new_figure, save_figure

    n = n_modes or sum(name[:1] == "c" and name[1:].isdigit() for name in result.parameter_names)
    fig = corner.corner(result.samples[:, :n], labels=list(result.parameter_names[:n]),
                        truths=None if truths is None else list(truths)[:n], quantiles=[0.16, 0.5, 0.84],
                        plot_contours=len(result.samples) >= CORNER_MIN_SAMPLES_FOR_CONTOURS,
                        plot_density=len(result.samples) >= CORNER_MIN_SAMPLES_FOR_CONTOURS,
                        show_titles=True, title_fmt=".3g", fig=new_figure(n, n, figsize=(2.0 * n, 2.0 * n))[0])
    return save_figure(fig, path, dpi=90)
