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

Moves: ``moves="de"`` (default) mixes emcee's differential-evolution move (80%, Ter Braak 2006)
with its snooker variant (20%, Ter Braak & Vrugt 2008, which also jumps between the modes of the
twin posterior); on the 7-parameter posterior of ``experiments/inverse_study.py`` it halves τ
against the affine-invariant stretch move (τ ≈ 24 vs 50–58 steps), so 50 τ comes twice as soon.
``moves="stretch"`` is emcee's default; any emcee move list is passed through.
``backend_path`` (HDF5, emcee's ``HDFBackend``) saves the chain and resumes it — the one posterior
format of the package (``vrr sample`` and ``vrr run`` both write it; read it back with
:func:`read_chain`). A fit loaded from its file (:meth:`~vrr_jax.inverse.ImageFit.load`) samples
like a fresh one: its fitter is rebuilt from the saved data and settings, nothing is refitted.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .inverse import ImageFit
from .io import read_population_statistics

TARGET_TAU = 50.0  # a chain this many τ_max long is converged (the stopping rule and the result's flag)

__all__ = ["GaussianPrior", "population_prior", "PosteriorResult", "sample_posterior", "read_chain", "corner_plot"]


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

    def interval(self, level: float = 0.68) -> np.ndarray:
        """Central credible intervals ``[P, 2]``."""
        lo, hi = 50 * (1 - level), 50 * (1 + level)
        return np.percentile(self.samples, [lo, hi], axis=0).T

    @property
    def mean(self) -> np.ndarray:
        return self.samples.mean(axis=0)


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


def sample_posterior(
    fit: ImageFit,
    *,
    n_walkers: int = 32,
    n_steps: int = 2000,
    prior: GaussianPrior | None = None,
    key: jax.Array,
    backend_path: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    init_scale: float = 0.5,
    moves="de",
    target_tau: float | None = TARGET_TAU,
    check_every: int = 100,
) -> PosteriorResult:
    """Sample ``p(θ | data)`` around ``fit`` with emcee (see the module docstring).

    ``n_steps`` is the step budget: every ``check_every`` steps the integrated autocorrelation
    time is estimated and sampling stops once the chain is ``target_tau`` τ_max long (default 50,
    the convergence rule of the result; ``None`` runs the whole budget). Stopping early changes
    nothing else: the chain is the first part of the one the full budget would give.

    Reproducible from ``key``: the walkers' start and emcee's own generator are both seeded from
    it. ``backend_path`` (HDF5) keeps the chain: an existing file is continued with
    ``resume=True``, replaced with ``overwrite=True`` (the old chain stays until the new one is
    complete), and otherwise refused — a chain is never silently reset.
    """
    import emcee

    n_par = fit.theta.size
    if n_walkers < 2 * n_par:
        raise ValueError(f"emcee needs at least 2 x {n_par} walkers for {n_par} parameters, got {n_walkers}")
    if int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"n_steps must be a positive integer, got {n_steps}")
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other")
    lp = _batched(_log_prob_fn(fit, prior), -(-n_walkers // WALKER_BATCH_DIVISOR))

    scale = np.sqrt(np.clip(np.diag(fit.covariance), 1e-12, None))
    seed = np.asarray(jax.random.key_data(key), dtype=np.uint32).ravel()
    rng = np.random.default_rng(seed)
    backend = None
    start = fit.theta + init_scale * scale * rng.normal(size=(n_walkers, n_par))
    final_path = tmp_path = None
    if backend_path is not None:
        backend, start, final_path, tmp_path = _open_backend(Path(backend_path), start, n_walkers, n_par,
                                                             resume=resume, overwrite=overwrite)
    if isinstance(moves, str):
        if moves not in ("de", "stretch"):
            raise ValueError(f"moves must be 'de', 'stretch' or a list of emcee moves, got {moves!r}")
        moves = ([(emcee.moves.DEMove(), 0.8), (emcee.moves.DESnookerMove(), 0.2)] if moves == "de"
                 else emcee.moves.StretchMove())
    sampler = emcee.EnsembleSampler(n_walkers, n_par, lp, vectorize=True, backend=backend, moves=moves)
    if start is not None:  # a fresh chain: emcee's moves draw from a RandomState seeded by the key (emcee
        sampler.random_state = np.random.RandomState(seed).get_state()  # silently ignores other states)
    try:
        _run_until_converged(sampler, start, int(n_steps), progress=progress, target_tau=target_tau,
                             check_every=int(check_every))
    except BaseException:
        if tmp_path is not None:
            tmp_path.unlink(missing_ok=True)
        raise
    if final_path is not None:  # the names travel with the chain
        import h5py

        with h5py.File(tmp_path or final_path, "a") as f:
            f[backend.name].attrs["parameter_names"] = list(fit.parameter_names)
    if tmp_path is not None:
        os.replace(tmp_path, final_path)  # the new chain replaces the old one only when complete
        backend.filename = str(final_path)
    return _summarise(sampler, fit.parameter_names, stacklevel=3)


def _run_until_converged(sampler, start, n_steps: int, *, progress: bool, target_tau, check_every: int) -> None:
    """Run ``n_steps`` more steps in blocks of ``check_every``, stopping once the whole chain is
    ``target_tau`` τ_max long (emcee continues its state and random stream between blocks)."""
    if check_every < 1:
        raise ValueError(f"check_every must be a positive integer, got {check_every}")
    done, state = 0, start
    while done < n_steps:
        block = min(check_every, n_steps - done) if target_tau else n_steps
        sampler.run_mcmc(state, block, progress=progress)
        state, done = None, done + block
        if target_tau and done < n_steps:
            tau = np.asarray(sampler.get_autocorr_time(tol=0), dtype=np.float64)
            if np.all(np.isfinite(tau)) and sampler.iteration >= target_tau * float(np.max(tau)):
                return


def _summarise(chain, names, *, stacklevel: int = 2) -> PosteriorResult:
    """Burn-in 2 τ_max, thinning τ_max/2 and the 50 τ convergence rule, from an emcee sampler or backend."""
    chain_len = int(chain.iteration)
    tau = np.asarray(chain.get_autocorr_time(tol=0), dtype=np.float64)
    tau_max = float(np.nanmax(tau))
    converged = chain_len >= TARGET_TAU * tau_max
    if not converged:
        warnings.warn(f"chain of {chain_len} steps is shorter than 50 τ = {50 * tau_max:.0f} steps "
                      f"(τ_max = {tau_max:.1f}); intervals may be unreliable — run longer", stacklevel=stacklevel)
    burn = int(min(2 * tau_max, chain_len // 2))
    thin = max(1, int(tau_max / 2))
    samples = chain.get_chain(discard=burn, thin=thin, flat=True)
    acceptance = float(np.mean(chain.acceptance_fraction)) if hasattr(chain, "acceptance_fraction") else \
        float(np.mean(chain.accepted / max(chain_len, 1)))
    return PosteriorResult(samples, tuple(names), tau, acceptance, chain_len, burn, thin, bool(converged))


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


def _open_backend(path: Path, start, n_walkers: int, n_par: int, *, resume: bool, overwrite: bool):
    """``(backend, start or None, final path, temporary path or None)`` for an HDF5 chain file."""
    import emcee
    import h5py

    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: folder {str(path.parent)!r} does not exist")
    exists = path.exists()
    if exists and not (resume or overwrite):
        raise FileExistsError(f"{path} exists (a saved chain?): pass resume=True (--resume) to continue it or "
                              f"overwrite=True (--overwrite) to replace it")
    if exists and resume:
        if not h5py.is_hdf5(path):
            raise ValueError(f"{path}: not an HDF5 chain file; cannot resume from it")
        backend = emcee.backends.HDFBackend(str(path))
        try:
            shape = backend.shape
            iteration = backend.iteration
        except (KeyError, OSError, AttributeError) as err:
            raise ValueError(f"{path}: not an emcee chain ({err}); cannot resume from it") from None
        if tuple(shape) != (n_walkers, n_par):
            raise ValueError(f"{path}: the saved chain has {shape[0]} walkers x {shape[1]} parameters, this fit "
                             f"needs {n_walkers} x {n_par}")
        if iteration > 0:
            return backend, None, path, None
        backend.reset(n_walkers, n_par)
        return backend, start, path, None
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}{path.suffix}") if exists else None
    backend = emcee.backends.HDFBackend(str(tmp or path))
    backend.reset(n_walkers, n_par)
    return backend, start, path, tmp


def corner_plot(result: PosteriorResult, path: str | Path, *, truths=None, n_modes: int | None = None) -> Path:
    """Corner plot (the ``corner`` package) of the coefficients (first ``n_modes`` parameters)."""
    import corner

    from .charts import new_figure, save_figure

    n = n_modes or sum(name.startswith("c") for name in result.parameter_names)
    fig = corner.corner(result.samples[:, :n], labels=list(result.parameter_names[:n]),
                        truths=None if truths is None else list(truths)[:n], quantiles=[0.16, 0.5, 0.84],
                        show_titles=True, title_fmt=".3f", fig=new_figure(n, n, figsize=(2.0 * n, 2.0 * n))[0])
    return save_figure(fig, path, dpi=90)
