"""The predictive error distribution of a fitted coefficient: what a reported σ and interval promise.

A fit reports, per coefficient, a standard deviation σ (:attr:`vrr_jax.inverse.ImageFit.standard_error_um`,
the square root of the covariance's diagonal). On photos the model did not make, the error
``e = fitted − true`` is not Gaussian: most errors are near the model's noise-plus-discrepancy
σ₁, a few are many times it (a fit whose forward model misses the photo misses it in every
coefficient). We describe ``e / σ₁`` by a Student-t distribution with ν degrees of freedom and
scale ``s`` (ν > 2, so its variance is finite), calibrated by maximum likelihood on photos that
share no code with the model (:func:`calibrate_student_t`; ``experiments/discrepancy_calibration.py``):

    e = s · σ₁ · t_ν,     reported σ = s · √(ν / (ν − 2)) · σ₁   (the distribution's standard deviation)

so σ stays a standard deviation and the central interval at probability ``level`` is

    ± t_ν⁻¹((1 + level) / 2) · √((ν − 2) / ν) · σ,

narrower than ±1 σ at 68% and wider than ±1.96 σ at 95% (heavy tails). ``tail_dof = None`` is the
Gaussian limit (ν → ∞): ± Φ⁻¹((1 + level) / 2) · σ. A multivariate t with one scale per fit has these
same marginals, so a fit's errors being correlated (all large together) does not change the
intervals.

A floor f (µm, ``FitSettings.uncertainty_floor_um``) adds a model error that does not shrink with the
noise: reported σ² = λ² σ₁² + f² (λ the σ multiplier above), the same Student-t about it. Where a
sharp image finer than the photo removes most of the aliasing, what remains is the generator's eye-
and scene-specific error of about the same size in every fit; a λ alone then over-covers the noisy
fits and under-covers the precise ones. (λ, ν, f) are calibrated together
(``experiments/discrepancy_calibration.py``, part 3): the most likely on a grid among those whose
68% / 95% intervals and 3σ bound hold on every step of the independent generator, a conformal-style
calibration of the intervals with the likelihood choosing among those that hold.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["MIN_TAIL_DOF", "interval_factor", "central_interval", "calibrate_student_t", "sigma_multiplier"]

MIN_TAIL_DOF = 2.0  # exclusive: ν ≤ 2 has no finite variance, so no σ to report


def _check_dof(tail_dof: float | None) -> None:
    if tail_dof is not None and not (math.isfinite(tail_dof) and tail_dof > MIN_TAIL_DOF):
        raise ValueError(f"tail_dof: expected a number > {MIN_TAIL_DOF:g} (finite variance) or None (Gaussian), "
                         f"got {tail_dof!r}")


def interval_factor(level: float, tail_dof: float | None) -> float:
    """Half-width of the central interval holding probability ``level``, in units of the reported σ
    (the distribution's standard deviation): t_ν⁻¹((1+level)/2)·√((ν−2)/ν), or Φ⁻¹((1+level)/2) for
    ``tail_dof=None``."""
    from scipy import stats  # here, not at the top: importing scipy.stats adds 0.4 s to `import vrr_jax`

    if not 0.0 < level < 1.0:
        raise ValueError(f"level: expected a probability in (0, 1), got {level!r}")
    _check_dof(tail_dof)
    p = 0.5 * (1.0 + level)
    if tail_dof is None:
        return float(stats.norm.ppf(p))
    return float(stats.t.ppf(p, tail_dof) * math.sqrt((tail_dof - 2.0) / tail_dof))


def central_interval(value, sigma, level: float, tail_dof: float | None) -> np.ndarray:
    """``[..., 2]`` lower and upper bounds of the central ``level`` interval around ``value`` with
    standard deviation ``sigma`` (same units), heavy-tailed when ``tail_dof`` is a number."""
    value, sigma = np.asarray(value, np.float64), np.asarray(sigma, np.float64)
    if np.any(sigma < 0) or not np.all(np.isfinite(sigma)):
        raise ValueError("sigma: expected finite standard deviations ≥ 0")
    half = interval_factor(level, tail_dof) * sigma
    return np.stack([value - half, value + half], axis=-1)


def calibrate_student_t(z) -> tuple[float, float]:
    """Maximum-likelihood ``(scale, tail_dof)`` of a zero-centred Student-t for normalised errors
    ``z = e / σ₁`` (any shape; non-finite values refused). The reported-σ multiplier is then
    ``scale · √(ν / (ν − 2))`` (:func:`sigma_multiplier`)."""
    from scipy import optimize, stats  # (as in interval_factor)

    z = np.asarray(z, np.float64).ravel()
    if z.size < 10 or not np.all(np.isfinite(z)):
        raise ValueError(f"z: expected at least 10 finite normalised errors, got {z.size} "
                         f"({int(np.sum(~np.isfinite(z)))} not finite)")

    def nll(p):  # log-parameters; ν kept above 2
        return -float(np.sum(stats.t.logpdf(z, df=MIN_TAIL_DOF + math.exp(p[1]), scale=math.exp(p[0]))))

    start = [math.log(float(np.median(np.abs(z))) / 0.6745 + 1e-12), math.log(3.0)]
    res = optimize.minimize(nll, start, method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-8})
    return math.exp(res.x[0]), MIN_TAIL_DOF + math.exp(res.x[1])


def sigma_multiplier(scale: float, tail_dof: float | None) -> float:
    """The standard deviation of ``scale · t_ν``: ``scale · √(ν/(ν−2))`` (``scale`` for the Gaussian)."""
    _check_dof(tail_dof)
    return scale if tail_dof is None else scale * math.sqrt(tail_dof / (tail_dof - 2.0))
