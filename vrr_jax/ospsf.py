r"""The object-space PSF (OSPSF): a stack of depth PSFs at constant dioptric spacing.

Depth enters the PSF only through ``defocus_D = 1/focus_m − 1/depth_m`` (see :mod:`vrr_jax.psf`),
so one stack on a uniform dioptric grid ``D_k = D_0 + k ΔD`` serves every depth and every focus:
refocusing the eye is a re-indexing of the stack, not a recomputation. The default spacing is
the just-noticeable blur step ``ΔD = θ/p`` with ``θ = 2.91e-4 rad`` (20/20 acuity, one arcmin) and
``p`` the pupil diameter in metres (0.048 D at 6 mm): two depths closer than ΔD blur alike to
within the resolution of a normal eye.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .eye import Eye
from .psf import defocus_for_depth, psf_stack

__all__ = ["ACUITY_20_20_RAD", "default_spacing_D", "OSPSF", "ospsf"]

ACUITY_20_20_RAD = 2.91e-4


def default_spacing_D(pupil_diameter_mm: float) -> float:
    """ΔD = θ/p: θ = 2.91e-4 rad (20/20), p the pupil diameter in metres."""
    return ACUITY_20_20_RAD / (pupil_diameter_mm * 1e-3)


@dataclasses.dataclass(frozen=True)
class OSPSF:
    """Depth PSFs ``psfs[k]`` at ``defocus_D = start_D + k * spacing_D``."""

    psfs: Float[Array, "K size size"]
    start_D: float
    spacing_D: float
    pixel_arcmin: float
    method: str

    @property
    def defocus_D(self) -> np.ndarray:
        return self.start_D + self.spacing_D * np.arange(self.psfs.shape[0])

    def index(self, defocus_D: ArrayLike) -> np.ndarray:
        """Nearest slice for each dioptric error; outside the stack's range is an error."""
        d = np.asarray(defocus_D, dtype=np.float64)
        k = np.rint((d - self.start_D) / self.spacing_D).astype(int)
        bad = (k < 0) | (k >= self.psfs.shape[0]) | ~np.isfinite(d)
        if np.any(bad):
            lo, hi = self.defocus_D[0], self.defocus_D[-1]
            raise ValueError(f"defocus {np.unique(d[bad])[:5]} D is outside this OSPSF's range "
                             f"[{lo - self.spacing_D / 2:+.3f}, {hi + self.spacing_D / 2:+.3f}] D")
        return k

    def at(self, defocus_D: ArrayLike) -> Float[Array, "... size size"]:
        return self.psfs[jnp.asarray(self.index(defocus_D))]

    def for_depths(self, depth_m: ArrayLike, focus_m: float = math.inf) -> Float[Array, "... size size"]:
        """PSFs for layers at ``depth_m`` with the eye focused at ``focus_m`` (re-indexing only)."""
        return self.at(defocus_for_depth(depth_m, focus_m))


def ospsf(eye: Eye, *, pixel_arcmin: float, defocus_range_D: tuple[float, float], spacing_D: float | None = None,
          size: int | None = None, method: str = "histogram", **psf_options) -> OSPSF:
    """Compute the OSPSF of ``eye`` covering ``defocus_range_D = (lo, hi)`` at ``spacing_D`` (default θ/p).

    The grid is anchored at 0 D (in-focus is always a slice). Other options go to :func:`vrr_jax.psf.psf_stack`.
    """
    lo, hi = sorted(float(v) for v in defocus_range_D)
    step = default_spacing_D(psf_options.get("pupil_diameter_mm") or eye.pupil_diameter_mm) if spacing_D is None else float(spacing_D)
    if not step > 0:
        raise ValueError(f"spacing_D must be positive, got {spacing_D}")
    k_lo, k_hi = math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9)
    if k_hi - k_lo + 1 > 4096:
        raise ValueError(f"{k_hi - k_lo + 1} depth slices for {lo}..{hi} D at {step:.4f} D: widen spacing_D")
    grid = step * np.arange(k_lo, k_hi + 1)
    stack = psf_stack(eye, grid, pixel_arcmin=pixel_arcmin, size=size, method=method, **psf_options)
    return OSPSF(stack.psfs, float(grid[0]), step, pixel_arcmin, method)
