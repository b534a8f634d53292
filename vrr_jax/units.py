"""Units and the viewing-geometry formulas every stage shares (written once).

* Angles: ``1 arcmin = π/(180·60) rad = 0.290888 mrad`` (``ARCMIN_IN_MRAD``).
* Pixels: an image ``width_px`` wide spanning a horizontal field of view ``fov_deg`` has square
  pixels of ``pixel_arcmin = 60 · fov_deg / width_px``.
* Depth: a point at ``depth_m`` has vergence ``1/depth_m`` diopters; an eye focused at ``focus_m``
  sees it with dioptric error ``defocus_D = 1/focus_m − 1/depth_m`` (see :mod:`vrr_jax.psf`).
* Acuity: 20/20 resolves one arcmin, ``ACUITY_20_20_RAD = 2.91e-4`` rad.
* Linear light: finite, non-negative, at most ``MAX_LINEAR_VALUE = 1e12`` (a float32 render sums up
  to 10⁷ pixels × PSF weights; above this the sums overflow).
"""

from __future__ import annotations

import math

__all__ = ["ARCMIN_IN_MRAD", "ACUITY_20_20_RAD", "MAX_LINEAR_VALUE", "pixel_arcmin"]

ARCMIN_IN_MRAD = math.pi / (180.0 * 60.0) * 1000.0  # 0.290888 mrad
ACUITY_20_20_RAD = 2.91e-4
MAX_LINEAR_VALUE = 1e12


def pixel_arcmin(fov_deg: float, width_px: int) -> float:
    """Square pixel size (arcmin) of an image ``width_px`` wide over ``fov_deg`` horizontally."""
    return 60.0 * float(fov_deg) / int(width_px)
