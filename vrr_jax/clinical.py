r"""Clinical summaries of a Zernike wavefront: power vector, sphero-cylinder, RMS.

Power vector (Thibos, Wheeler & Horner 2004, "Power vectors: an application of Fourier analysis
to the description and statistical analysis of refractive error"), with ``r`` the pupil radius in
mm and coefficients ``c(n, m)`` in µm (OSA/ANSI):

    M   = -4 sqrt(3) c(2, 0)  / r^2        [D]
    J0  = -2 sqrt(6) c(2, 2)  / r^2
    J45 = -2 sqrt(6) c(2, -2) / r^2

Positive c(2, 0) is myopic (M < 0). Sphero-cylinder in minus-cylinder form:

    S = M + sqrt(J0^2 + J45^2),  C = -2 sqrt(J0^2 + J45^2),  axis = ½ atan2(J45, J0)  (0–180°)

with the axis angle measured like θ in :mod:`vrr_jax.zernike` (from +x toward +y in the ANSI pupil
frame). The inverse, used by the presets, is :func:`zernike_from_sphero_cylinder`.

The formulas above read only the second-order terms. :func:`paraxial_refraction` matches the
wavefront's curvature at the pupil centre instead — the ρ² coefficients of every rotationally
symmetric (m = 0) and m = ±2 term, e.g. ``M = (−4√3 c(2,0) + 12√5 c(4,0) − 24√7 c(6,0) …)/r²``,
``J0 = (−2√6 c(2,2) + 6√10 c(4,2) …)/r²`` — so spherical aberration moves it (the refraction of the
pupil's centre, where a small pupil sees). :func:`vrr_jax.metrics.metric_refraction` chooses the
sphere that optimises an image-quality metric instead.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from jaxtyping import ArrayLike

from .zernike import nm_from_osa

__all__ = [
    "Refraction",
    "WavefrontRMS",
    "refraction",
    "paraxial_refraction",
    "rms",
    "zernike_from_sphero_cylinder",
    "defocus_um_from_diopters",
]

_SQRT3 = math.sqrt(3.0)
_SQRT6 = math.sqrt(6.0)


class Refraction(NamedTuple):
    """Refraction in diopters; ``axis_deg`` in [0, 180)."""

    M: float
    J0: float
    J45: float
    sphere: float
    cylinder: float
    axis_deg: float

    @classmethod
    def from_power_vector(cls, M: float, J0: float, J45: float) -> "Refraction":
        """The sphero-cylinder (minus-cylinder form) of a power vector (module docstring)."""
        half_cyl = math.hypot(J0, J45)
        axis = 0.5 * math.degrees(math.atan2(J45, J0)) % 180.0 if half_cyl > 0 else 0.0
        return cls(M + 0.0, J0 + 0.0, J45 + 0.0, M + half_cyl + 0.0, -2.0 * half_cyl + 0.0, axis)  # no -0.00

    def __str__(self) -> str:  # e.g. "-2.00 DS / -1.00 DC x 90°  (M -2.50, J0 -0.50, J45 +0.00)"
        # A cylinder that rounds to 0.00 D has no axis worth printing (its axis is the noise's): "DS" alone.
        cyl = f" / {self.cylinder:+.2f} DC x {self.axis_deg:.0f}°" if abs(self.cylinder) >= 0.005 else ""
        return f"{self.sphere + 0.0:+.2f} DS{cyl}  (M {self.M + 0.0:+.2f}, J0 {self.J0 + 0.0:+.2f}, J45 {self.J45 + 0.0:+.2f})"


class WavefrontRMS(NamedTuple):
    """RMS wavefront error in µm: total (piston and tilt excluded), n = 2, and n >= 3."""

    total_um: float
    lower_order_um: float
    higher_order_um: float


def _coefficient(zernike_um: np.ndarray, j: int) -> float:
    return float(zernike_um[j]) if j < zernike_um.shape[0] else 0.0


def refraction(zernike_um: ArrayLike, pupil_diameter_mm: float) -> Refraction:
    """Power vector and minus-cylinder sphero-cylinder from second-order Zernike terms."""
    c = np.asarray(zernike_um, dtype=np.float64)
    r2 = (0.5 * pupil_diameter_mm) ** 2
    # M = −4√3 c(2,0)/r², J0 = −2√6 c(2,2)/r², J45 = −2√6 c(2,−2)/r²: the curvature of the n = 2 terms
    return _from_curvature(2.0 * _SQRT3 * _coefficient(c, 4), _SQRT6 * _coefficient(c, 5),
                           _SQRT6 * _coefficient(c, 3), r2)


def _rho2_coefficient(n: int, m: int) -> float:
    """The ρ² coefficient of the OSA-normalised radial polynomial N_n^m R_n^|m| (0 when it has none)."""
    m = abs(m)
    if n < 2 or (n - m) % 2 or m > 2:
        return 0.0
    k = (n - 2) // 2  # the term ρ^(n − 2k) = ρ²
    radial = (-1) ** k * math.factorial(n - k) / (
        math.factorial(k) * math.factorial((n + m) // 2 - k) * math.factorial((n - m) // 2 - k))
    norm = math.sqrt(2 * (n + 1) / (2 if m == 0 else 1))
    return norm * radial


def _from_curvature(a: float, b: float, c: float, r2: float) -> Refraction:
    """The refraction of ``W ≈ a ρ² + b ρ² cos 2θ + c ρ² sin 2θ`` near the centre (µm, r² in mm²)."""
    return Refraction.from_power_vector(-2.0 * a / r2, -2.0 * b / r2, -2.0 * c / r2)


def paraxial_refraction(zernike_um: ArrayLike, pupil_diameter_mm: float) -> Refraction:
    """The refraction matching the wavefront's curvature at the pupil centre (module docstring)."""
    c = np.asarray(zernike_um, dtype=np.float64)
    a = b = s = 0.0
    for j, value in enumerate(c):
        n, m = nm_from_osa(j)
        k = _rho2_coefficient(n, m) * float(value)
        if m == 0:
            a += k
        elif m == 2:
            b += k
        elif m == -2:
            s += k
    return _from_curvature(a, b, s, (0.5 * pupil_diameter_mm) ** 2)


def rms(zernike_um: ArrayLike) -> WavefrontRMS:
    """RMS over the pupil, excluding piston and tilt (n <= 1): total, lower (n = 2), higher (n >= 3)."""
    c = np.asarray(zernike_um, dtype=np.float64)
    orders = np.array([nm_from_osa(j)[0] for j in range(c.shape[0])])
    lower = float(np.sqrt(np.sum(c[orders == 2] ** 2)))
    higher = float(np.sqrt(np.sum(c[orders >= 3] ** 2)))
    return WavefrontRMS(math.hypot(lower, higher), lower, higher)


def defocus_um_from_diopters(defocus_D, pupil_diameter_mm: float):
    """c(2,0) in µm that adds ``defocus_D`` of myopic (positive) dioptric error: D r^2 / (4 sqrt 3).

    Works on floats and arrays alike (JAX or NumPy).
    """
    return defocus_D * (0.5 * pupil_diameter_mm) ** 2 / (4.0 * _SQRT3)


def zernike_from_sphero_cylinder(
    sphere_D: float, cylinder_D: float, axis_deg: float, pupil_diameter_mm: float
) -> np.ndarray:
    """Coefficients j = 0..5 (µm) of a sphero-cylinder refractive error (inverse of :func:`refraction`).

    M = S + C/2, J0 = -(C/2) cos 2α, J45 = -(C/2) sin 2α (Thibos et al. 1997).
    """
    r2 = (0.5 * pupil_diameter_mm) ** 2
    M = sphere_D + 0.5 * cylinder_D
    a = math.radians(axis_deg)
    J0 = -0.5 * cylinder_D * math.cos(2 * a)
    J45 = -0.5 * cylinder_D * math.sin(2 * a)
    c = np.zeros(6)
    c[4] = -M * r2 / (4.0 * _SQRT3)
    c[5] = -J0 * r2 / (2.0 * _SQRT6)
    c[3] = -J45 * r2 / (2.0 * _SQRT6)
    return c
