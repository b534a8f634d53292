r"""Pupil sampling and pupil-plane physics shared by the PSF methods.

* :func:`stratified_disc` — ray positions: one jittered sample per cell of an ``n × n`` grid on the
  unit square, carried onto the unit disc by the Shirley–Chiu concentric map, which is
  area-preserving and keeps neighbouring strata neighbours. Why stratified rather than i.i.d. or
  quasi-random: the histogram error then falls faster than the i.i.d. 1/√N (each stratum holds
  exactly one ray, so no region of the pupil is over- or under-represented), the jitter avoids the
  moiré a regular grid prints into a histogram, and the samples follow from an explicit PRNG key
  (reproducible, and the same rays whatever the chunking). ``jitter=False`` gives the cell
  centres (a deterministic, still uniform, layout); ``stratify=False`` i.i.d. points.
* :func:`stiles_crawford_intensity` — η(r) = 10^(−ρ r²), ρ ≈ 0.05 mm⁻² (intensity efficiency; the
  wave method applies its square root to the amplitude).
* :func:`chromatic_defocus_D` — the eye's longitudinal chromatic aberration, Thibos et al. (1992)
  "chromatic eye": refraction R(λ) = 1.68524 − 0.63346/(λ[µm] − 0.2141) D; the extra *myopic*
  defocus at λ relative to the reference wavelength is R(λ_ref) − R(λ) (blue is myopic).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "stratified_disc",
    "concentric_disc",
    "stiles_crawford_intensity",
    "chromatic_refraction_D",
    "chromatic_defocus_D",
    "STILES_CRAWFORD_RHO_PER_MM2",
]

STILES_CRAWFORD_RHO_PER_MM2 = 0.05


def concentric_disc(u, v):
    """Shirley–Chiu map of ``(u, v) ∈ [0, 1]²`` onto the unit disc (area-preserving)."""
    a = 2.0 * u - 1.0
    b = 2.0 * v - 1.0
    use_a = jnp.abs(a) > jnp.abs(b)
    safe_a = jnp.where(a == 0, 1.0, a)
    safe_b = jnp.where(b == 0, 1.0, b)
    r = jnp.where(use_a, a, b)
    phi = jnp.where(use_a, (jnp.pi / 4) * (b / safe_a), jnp.pi / 2 - (jnp.pi / 4) * (a / safe_b))
    return r * jnp.cos(phi), r * jnp.sin(phi)


def _hash_uniform(seed, counter, dtype):
    """Uniform [0, 1) from a counter-based integer hash (the murmur3 finalizer) of ``counter ^ seed``."""
    h = counter * jnp.uint32(0x9E3779B1) ^ seed
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    h = h ^ (h >> 16)
    return (h >> 8).astype(dtype) * (1.0 / (1 << 24))


def stratified_disc(key, n_side: int, *, rows: tuple | None = None, jitter: bool = True, dtype=None,
                    stratify: bool = True):
    """Jittered-stratified samples on the unit disc: ``n_side²`` points (or the strata ``rows``).

    ``rows=(start, count)`` returns only strata rows ``start .. start+count-1`` (for chunking; ``start``
    may be traced). The jitter of stratum ``k`` is a counter-based hash of ``k`` seeded by one draw
    from ``key``, so every stratum gets the same ray whatever the chunking, and generating 10^7
    jitters costs a few integer operations each (threefry for that many numbers dominated the
    histogram's run time on the CPU). ``stratify=False`` draws i.i.d. uniform points instead (for
    comparison: the variance then falls only as 1/N). Returns flat ``(x, y)`` arrays.
    """
    dtype = dtype or jnp.result_type(float)
    start, count = (0, n_side) if rows is None else rows
    i = (jnp.arange(count, dtype=jnp.uint32)[:, None] + jnp.asarray(start, jnp.uint32)) * jnp.ones((1, n_side), jnp.uint32)
    j = jnp.arange(n_side, dtype=jnp.uint32)[None, :] * jnp.ones((count, 1), jnp.uint32)
    if jitter:
        seed = jax.random.bits(key, (), jnp.uint32)
        stratum = (i * jnp.uint32(n_side) + j) * jnp.uint32(2)
        ju = _hash_uniform(seed, stratum, dtype)
        jv = _hash_uniform(seed, stratum + jnp.uint32(1), dtype)
    else:
        ju = jv = jnp.full((count, n_side), 0.5, dtype)
    if not stratify:
        return concentric_disc(ju.ravel(), jv.ravel())
    u = (j.astype(dtype) + ju) / n_side
    v = (i.astype(dtype) + jv) / n_side
    return concentric_disc(u.ravel(), v.ravel())


def stiles_crawford_intensity(r_mm, rho_per_mm2: float = STILES_CRAWFORD_RHO_PER_MM2):
    """Relative luminous efficiency of light entering the pupil at ``r_mm`` from its centre."""
    return 10.0 ** (-rho_per_mm2 * r_mm * r_mm)


def chromatic_refraction_D(wavelength_nm):
    """Thibos et al. (1992) chromatic-eye refraction at ``wavelength_nm`` (D; ~0 at 589 nm)."""
    lam_um = np.asarray(wavelength_nm, dtype=np.float64) / 1000.0
    return 1.68524 - 0.63346 / (lam_um - 0.2141)


def chromatic_defocus_D(wavelength_nm, reference_nm: float):
    """Extra myopic defocus (D, vrr_jax sign: positive = more myopic) at λ relative to ``reference_nm``."""
    return chromatic_refraction_D(reference_nm) - chromatic_refraction_D(wavelength_nm)
