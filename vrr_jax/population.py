"""A small built-in population prior: published summary statistics of normal eyes.

``BUILTIN_POPULATION = "builtin:thibos2002-6mm"`` names, wherever a population statistics file is
accepted (``vrr sample --prior``, ``vrr fit-image --start-population``, config ``eye.population`` /
``sampling.prior``, :func:`vrr_jax.cohort.draw_population`,
:func:`vrr_jax.posterior.population_prior`), the mean and standard deviation of the second- to
fourth-order Zernike coefficients (OSA/ANSI j = 3…14, µm over a 6 mm pupil) of the Indiana
Aberration Study: Thibos, Hong, Bradley & Cheng (2002), "Statistical variation of aberration
structure and image quality in a normal population of healthy eyes", J. Opt. Soc. Am. A
19(12):2329–2348 — 200 eyes of 100 young adults, left and right eyes pooled mirror-symmetrically
(right eyes mirrored into the left eye's frame). Values rounded to 0.001 µm.

The table also holds the fifth and sixth orders (j = 15…27), but :func:`builtin_statistics` gives
j ≤ 14 only (what a prior, a drawn cohort or a starting eye uses); the higher orders serve one
purpose, :func:`unmodelled_orders_covariance`: how large the orders a fit leaves out are.

It is a *diagonal* Gaussian: the paper's correlations between modes (e.g. defocus and spherical
aberration) are not in it, and piston and tilt are zero. For the full statistics (covariance,
other pupils, higher orders, the individual eyes) give the study's own file (README, "Population
statistics files"); this package ships no measured eyes.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BUILTIN_POPULATION", "is_builtin", "builtin_statistics", "typical_eye_um", "unmodelled_orders_covariance",
           "BUILTIN_PUPIL_DIAMETER_MM", "BUILTIN_MAX_ORDER"]

BUILTIN_POPULATION = "builtin:thibos2002-6mm"
BUILTIN_PUPIL_DIAMETER_MM = 6.0  # the pupil of the built-in table
BUILTIN_MAX_ORDER = 6  # its highest radial order (j ≤ 27)
# j: (mean, standard deviation), µm over a 6 mm pupil (Thibos et al. 2002, 200 eyes pooled)
_THIBOS2002_6MM = {
    3: (-0.019, 0.204), 4: (0.335, 0.373), 5: (-0.170, 0.256),
    6: (-0.021, 0.115), 7: (-0.032, 0.168), 8: (0.002, 0.105), 9: (-0.003, 0.094),
    10: (-0.017, 0.035), 11: (0.009, 0.029), 12: (0.094, 0.098), 13: (-0.010, 0.050), 14: (-0.011, 0.046),
}
_PRIOR_MAX_J = 14  # builtin_statistics: orders 2-4
_THIBOS2002_6MM_ORDERS_5_6 = {
    15: (-0.004, 0.023), 16: (0.007, 0.023), 17: (-0.010, 0.025), 18: (0.002, 0.020), 19: (-0.002, 0.015),
    20: (-0.002, 0.023), 21: (0.000, 0.012), 22: (-0.001, 0.008), 23: (0.001, 0.007), 24: (-0.001, 0.019),
    25: (0.001, 0.014), 26: (0.009, 0.013), 27: (-0.001, 0.013),
}


def _table(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(mean, sd)`` [n] of OSA j = 0 … n − 1 from the built-in table (0 where it has none)."""
    mean, sd = np.zeros(n), np.zeros(n)
    for j, (m, s) in {**_THIBOS2002_6MM, **_THIBOS2002_6MM_ORDERS_5_6}.items():
        if j < n:
            mean[j], sd[j] = m, s
    return mean, sd


def is_builtin(name) -> bool:
    return isinstance(name, str) and name.startswith("builtin:")


def builtin_statistics(name: str) -> tuple[np.ndarray, np.ndarray, float]:
    """``(mean [15], cov [15, 15], pupil_diameter_mm)`` of a built-in population (OSA j from 0)."""
    if name != BUILTIN_POPULATION:
        raise ValueError(f"unknown built-in population {name!r}; the built-in one is {BUILTIN_POPULATION!r}")
    mean, sd = _table(_PRIOR_MAX_J + 1)
    return mean, np.diag(sd**2), BUILTIN_PUPIL_DIAMETER_MM


def typical_eye_um(n_coef: int, pupil_diameter_mm: float) -> np.ndarray:
    """The built-in population's mean eye as ``n_coef`` OSA coefficients (µm) over ``pupil_diameter_mm``:
    rescaled to a smaller pupil (exact), kept as it is over a larger one (a fit's starting point, not a
    prediction of the larger pupil's aberrations)."""
    from .zernike import rescale_pupil

    mean, _, pupil = builtin_statistics(BUILTIN_POPULATION)
    if pupil_diameter_mm < pupil:
        mean = np.asarray(rescale_pupil(mean, pupil, pupil_diameter_mm), np.float64)
    out = np.zeros(n_coef)
    out[: min(n_coef, mean.size)] = mean[:n_coef]
    out[:3] = 0.0
    return out


def unmodelled_orders_covariance(n_max: int, orders: int, pupil_diameter_mm: float) -> np.ndarray:
    """The second moment E[h hᵀ] (µm², mean² + variance: the model takes h = 0) of the built-in
    population's Zernike modes of radial orders ``n_max + 1 … n_max + orders`` over
    ``pupil_diameter_mm``: ``[n_h, n_h]`` for the OSA modes j = n_modes(n_max) … of those orders the
    table holds (it ends at order 6: empty from ``n_max = 6``). Over a smaller pupil than the
    table's 6 mm the whole table is rescaled (exact: :func:`~vrr_jax.zernike.rescale_pupil_matrix`)
    and the block of those orders kept; over a larger one the 6 mm values are kept (an
    underestimate: aberrations grow with the pupil)."""
    from .zernike import n_modes, rescale_pupil_matrix

    top = n_modes(BUILTIN_MAX_ORDER) - 1
    lo, hi = n_modes(n_max), min(n_modes(n_max + orders), top + 1)
    if hi <= lo:
        return np.zeros((0, 0))
    mean, sd = _table(top + 1)
    second = np.diag(sd**2) + np.outer(mean, mean)
    second[:3, :] = second[:, :3] = 0.0  # piston and tilt: not aberrations a fit sees
    if pupil_diameter_mm < BUILTIN_PUPIL_DIAMETER_MM:
        t = rescale_pupil_matrix(BUILTIN_MAX_ORDER, pupil_diameter_mm / BUILTIN_PUPIL_DIAMETER_MM)  # [top + 1]²
        second = t @ second @ t.T
    return second[lo:hi, lo:hi]
