r"""Depth → dioptric layers: the layer grid, soft (tent) assignment, and hidden-surface fill.

Layers live in *vergence* ``v = 1/depth_m`` (diopters; infinity is 0 D), because blur is linear
in diopters: ``defocus_D = 1/focus_m − v``. Two grids (:func:`plan_layers`):

* **the scene's own depths** (``exact_depths=True``, the default, when they are few): a scene
  whose depth map holds no more distinct vergences than the uniform grid would need layers (a
  stack of planes, a coarsely quantised depth map) gets one layer at each of them — no layering
  error, and no more layers than the scene has. (Measured in the inverse study: a plane that falls
  between two uniform layers is blurred by a mix of PSFs ±ΔD/2 away from its own, which biased
  fitted coefficients by up to 5 σ at 1% noise.)
* otherwise **constant spacing** ``ΔD`` (default θ/p, :func:`default_spacing_D`) spanning the scene's
  actual vergence range ``[v_min, v_max]``, widened when more than ``max_layers`` would be needed.

Assignment (evaluated inside the renderer, :func:`vrr_jax.render._layer_masks`). Soft layers give
each pixel tent weights on the two nearest layers, ``w_k = max(0, 1 − |v − v_k|/g)`` with ``g``
the gap to the neighbouring layer on the pixel's side (``ΔD`` on a uniform grid; the weights sum
to 1), so a surface that crosses a layer boundary fades from one layer into the next instead of
leaving a seam. The weights depend only on the pixel's own depth, so they never blend across a
true depth discontinuity. Hard layers are the nearest-layer assignment, for comparison.

Fill. :func:`pull_push_fill` (Gortler et al. 1996) extends a partially covered premultiplied
image into its uncovered pixels from the nearest covered ones, through an image pyramid — the
renderer uses it to guess the background hidden behind nearer objects.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from .messages import warn
from .units import ACUITY_20_20_RAD

__all__ = ["LayerPlan", "plan_layers", "vergence_D", "default_spacing_D", "pull_push_fill"]


def default_spacing_D(pupil_diameter_mm: float) -> float:
    """The just-noticeable blur step ΔD = θ/p: θ = 2.91e-4 rad (20/20, one arcmin), p the pupil diameter in
    metres (0.048 D at 6 mm): two depths closer than ΔD blur alike to within a normal eye's resolution."""
    return ACUITY_20_20_RAD / (pupil_diameter_mm * 1e-3)


def vergence_D(depth_m) -> np.ndarray:
    """1/depth in diopters (infinite depth → 0). Checks depth is positive and not NaN."""
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth_m must be a 2-D map (H, W), got shape {d.shape}")
    if np.isnan(d).any():
        n = int(np.isnan(d).sum())
        raise ValueError(f"depth_m has {n} NaN pixels (first at {tuple(np.argwhere(np.isnan(d))[0])}); "
                         f"fill or mask them before rendering")
    if (d <= 0).any():
        raise ValueError(f"depth_m must be positive metres (inf allowed); min is {d.min():g}")
    return 1.0 / d


@dataclasses.dataclass(frozen=True)
class LayerPlan:
    """Layer vergences ``vergence_D[k]`` (increasing: far → near).

    ``spacing_D`` is the uniform grid's step; on a grid of the scene's own depths (``exact``) it is
    the nominal spacing that was asked for, and the layers lie wherever the scene's depths are.
    """

    vergence_D: np.ndarray
    spacing_D: float
    exact: bool = False

    @property
    def n_layers(self) -> int:
        return int(self.vergence_D.size)

    def gaps_D(self) -> tuple[np.ndarray, np.ndarray]:
        """Gaps from each layer to its farther and nearer neighbour (D; ``inf`` past the ends): the
        widths of its tent's two sides."""
        d = np.diff(self.vergence_D)
        return np.concatenate([[np.inf], d]), np.concatenate([d, [np.inf]])

    def weights(self, vergence: np.ndarray, soft: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each pixel: the farther of its two layers (index), the nearer one, and the nearer one's
        weight (NumPy, for planning; the renderer evaluates the same rule in JAX). Hard layers: the
        nearest layer with weight 1."""
        v = np.asarray(vergence, np.float64)
        g = self.vergence_D
        lo = np.searchsorted(g, v, side="right")
        lo -= 1
        np.clip(lo, 0, g.size - 1, out=lo)
        last = lo == g.size - 1
        hi = lo + ~last
        # t = (v − g[lo]) / (g[lo+1] − g[lo]) in [0, 1]; 0 on the last layer (its gap is 1/∞ here)
        inv_gap = np.append(1.0 / np.diff(g), 0.0)
        t = v - g[lo]
        t *= inv_gap[lo]
        np.clip(t, 0.0, 1.0, out=t)
        if not soft:
            lo = np.where(t >= 0.5, hi, lo)
            return lo, lo, np.zeros_like(t)
        return lo, hi, t

    def defocus_D(self, focus_m: float) -> np.ndarray:
        """Dioptric error of each layer for an eye focused at ``focus_m`` (1/focus − v)."""
        return 1.0 / focus_m - self.vergence_D


def plan_layers(vergence: np.ndarray, *, spacing_D: float, max_layers: int = 24,
                exact_depths: bool = True) -> LayerPlan:
    """The layer grid of a scene (see the module docstring).

    With ``exact_depths``, a scene with no more distinct vergences than the uniform grid would use
    (at most ``max_layers``) gets one layer at each of them. Otherwise: layers at constant spacing
    exactly spanning ``[min, max]`` of ``vergence``, the fewest whose spacing is at most
    ``spacing_D`` (so the first and last layer sit on the scene's farthest and nearest vergence,
    never beyond them), widened past ``max_layers``."""
    if not (spacing_D > 0 and math.isfinite(spacing_D)):
        raise ValueError(f"layer spacing must be a positive number of diopters, got {spacing_D}")
    if int(max_layers) != max_layers or max_layers < 1:
        raise ValueError(f"max_layers must be a positive integer, got {max_layers}")
    lo, hi = float(np.min(vergence)), float(np.max(vergence))
    span = hi - lo
    if span <= 1e-12:
        return LayerPlan(np.array([lo]), float(spacing_D), exact=True)
    if max_layers == 1:
        raise ValueError(f"max_layers=1 cannot hold this scene's {span:.3f} D of depth (one layer is one plane); "
                         f"use max_layers >= 2")
    wanted = spacing_D
    n = int(math.ceil(span / spacing_D - 1e-9)) + 1
    if exact_depths:
        distinct = _distinct(vergence, limit=min(n, max_layers))
        if distinct is not None:
            return LayerPlan(distinct, float(spacing_D), exact=True)
    if n > max_layers:
        n = max_layers
        spacing_D = span / (n - 1)
        if spacing_D > 2.0 * wanted:
            warn(f"max_layers={max_layers} widens the layer spacing from {wanted:.3f} D to {spacing_D:.3f} D "
                 f"over this scene's {span:.2f} D: expect layering error between layer centres — raise "
                 f"max_layers or pass layer_spacing_D='auto' with a tolerance")
    else:
        spacing_D = span / (n - 1)  # ≤ the requested spacing; the grid ends on the nearest vergence
    return LayerPlan(lo + spacing_D * np.arange(n), float(spacing_D))


def _distinct(vergence, limit: int):
    """The sorted distinct values of ``vergence`` (values within 1e-9 D merged), or None if there are
    more than ``limit``. A strided sample is checked first: if it already holds more than ``limit``
    distinct values, so does the map (a photo's or a ramp's depth answers without sorting it all)."""
    flat = np.asarray(vergence, np.float64).ravel()
    if flat.size > 8192:
        sample = np.sort(flat[:: flat.size // 4096])
        if int(np.count_nonzero(np.diff(sample) > 1e-9)) + 1 > limit:
            return None
    v = np.sort(flat)
    starts = np.concatenate([[True], np.diff(v) > 1e-9])
    if int(starts.sum()) > limit:
        return None
    return v[starts]


def _down(x):
    h, w = x.shape[:2]
    x = jnp.pad(x, ((0, h % 2), (0, w % 2)) + ((0, 0),) * (x.ndim - 2))
    return x.reshape(x.shape[0] // 2, 2, x.shape[1] // 2, 2, *x.shape[2:]).sum(axis=(1, 3))


def _up(x, shape):
    y = jnp.repeat(jnp.repeat(x, 2, axis=0), 2, axis=1)
    return y[: shape[0], : shape[1]]


def pull_push_fill(color, alpha, levels: int | None = None):
    """Fill ``color`` (premultiplied ``[H, W, C]``) where ``alpha`` ``[H, W]`` < 1 from covered pixels.

    Returns the *straight* (un-premultiplied) colour guess everywhere: equal to ``color/alpha``
    where ``alpha = 1`` and an average of nearby covered pixels, weighted by their distance in the
    pyramid, elsewhere. Pixels with no covered pixel anywhere get 0.
    """
    h, w = alpha.shape
    levels = levels or max(1, int(math.ceil(math.log2(max(h, w)))))
    cs, as_ = [color], [alpha]
    for _ in range(levels):  # pull: sum colour and weight over 2x2 blocks, weight capped at 1
        c, a = _down(cs[-1]), _down(as_[-1])
        scale = jnp.where(a > 1.0, 1.0 / jnp.where(a > 0, a, 1.0), 1.0)
        cs.append(c * scale[..., None])
        as_.append(a * scale)
    c, a = cs[-1], as_[-1]
    for lvl in range(levels - 1, -1, -1):  # push: fill the uncovered part from the coarser level
        coarse = c / jnp.where(a > 0, a, 1.0)[..., None]
        fine_c, fine_a = cs[lvl], as_[lvl]
        up_c = _up(coarse, fine_a.shape)
        up_a = _up(jnp.minimum(a, 1.0), fine_a.shape)
        missing = jnp.clip(1.0 - fine_a, 0.0, 1.0)
        c = fine_c + missing[..., None] * up_c * up_a[..., None]
        a = fine_a + missing * up_a
    return c / jnp.where(a > 0, a, 1.0)[..., None]
