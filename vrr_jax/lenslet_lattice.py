r"""Lenslet layouts: square and hexagonal lattices, their apertures, and reading a layout from spots.

Coordinates are pupil millimetres, +x to the right and +y up (the image convention of
:mod:`vrr_jax.shack_hartmann`: image columns grow toward +x, rows toward −y).

Lattices. A lattice of ``pitch_mm`` (centre-to-centre distance of nearest neighbours) at
``angle_deg`` (the direction of its first basis vector from +x) has basis vectors

- square:    ``a1 = p (cos θ, sin θ)``,  ``a2 = p (−sin θ, cos θ)``;
- hexagonal: ``a1 = p (cos θ, sin θ)``,  ``a2 = p (cos(θ+60°), sin(θ+60°))``,

and sites ``origin + i a1 + j a2``. At θ = 0 a hexagonal lattice has horizontal rows, each offset by half
a pitch from the next (``√3/2 p`` apart).

Apertures. A lenslet of a lattice fills its Voronoi cell: the square of side ``p`` for a square lattice,
the regular hexagon of inradius ``p/2`` (circumradius ``p/√3``; its flat sides face the six
neighbours) for a hexagonal one. A Shack–Hartmann spot's centroid is the gradient averaged over that
cell; :func:`polygon_quadrature` gives nodes and weights that average a polynomial over any convex
polygon exactly: the polygon is fanned into triangles from its centre, and each triangle is the image
of the unit square under the collapsed (Duffy) map ``(s, t) → v0 + s (v1 − v0) + s t (v2 − v1)``
(Jacobian ∝ s), with ``q``-point Gauss–Legendre in s and t — exact to degree ``2q − 2`` in x, y.

Reading a layout (:func:`detect_layout`). From the spot positions of a flat reference: the pitch is the
median nearest-neighbour distance; the number of neighbours within 1.25 pitches (median 6 or 4 away
from the edge) and the spread of the neighbour directions modulo 60° or 90° tell hexagonal from square;
the angle is the circular mean of those directions; every spot is given integer lattice indices by
rounding its coordinates in the basis, and pitch, angle and origin are refined by least squares on
them. A spot more than ``IRREGULAR_TOLERANCE`` pitches from its lattice site, or two spots on one site,
make the layout ``"irregular"`` (spot positions are then the lenslet centres and the gradient is taken
at the centre). Lattice sites inside the lit area (the convex hull of the spots) without a spot are the
*missing* lenslets (masked, dead or shadowed), reported by position.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = [
    "LAYOUTS", "IRREGULAR_TOLERANCE", "LensletLayout", "aperture_vertices", "polygon_quadrature",
    "polygon_area", "inside_polygon", "median_spacing", "lattice_sites", "detect_layout",
]

LAYOUTS = ("square", "hex")
IRREGULAR_TOLERANCE = 0.15  # pitches a spot may sit off its lattice site before the layout is irregular
PITCH_TOLERANCE = 0.03  # relative difference between a given pitch and the reference's before it is an error


def _check_layout(layout: str) -> str:
    if layout not in LAYOUTS:
        raise ValueError(f"lenslet layout must be one of {LAYOUTS}, got {layout!r}")
    return layout


def basis_vectors(layout: str, pitch_mm: float, angle_deg: float = 0.0) -> np.ndarray:
    """``[2, 2]``: rows ``a1`` and ``a2`` of the lattice (module docstring)."""
    _check_layout(layout)
    t = math.radians(angle_deg)
    second = t + (math.pi / 3 if layout == "hex" else math.pi / 2)
    return pitch_mm * np.array([[math.cos(t), math.sin(t)], [math.cos(second), math.sin(second)]])


def aperture_vertices(layout: str, pitch_mm: float, angle_deg: float = 0.0) -> np.ndarray:
    """``[V, 2]`` vertices (mm, counter-clockwise, relative to the lenslet centre) of a lattice's cell."""
    _check_layout(layout)
    t = math.radians(angle_deg)
    if layout == "square":
        r, start, k = pitch_mm / math.sqrt(2), t + math.pi / 4, 4
    else:
        r, start, k = pitch_mm / math.sqrt(3), t + math.pi / 6, 6
    a = start + 2 * math.pi * np.arange(k) / k
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


def polygon_quadrature(vertices_mm, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes ``[Q, 2]`` (mm, relative to the polygon's vertex mean) and weights ``[Q]`` summing to 1 that
    average any polynomial of degree ≤ ``2 order − 2`` over the convex polygon exactly (module docstring).
    The nodes are relative to the vertex mean, which is the centre of a regular cell."""
    v = np.asarray(vertices_mm, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
        raise ValueError(f"a lenslet aperture needs >= 3 vertices [V, 2], got shape {v.shape}")
    if order < 1:
        raise ValueError(f"quadrature order must be >= 1, got {order}")
    centre = v.mean(axis=0)
    g, w = np.polynomial.legendre.leggauss(order)
    g, w = 0.5 * (g + 1.0), 0.5 * w  # on [0, 1]
    s, t = np.meshgrid(g, g, indexing="ij")
    ws = np.outer(w, w) * s  # Duffy Jacobian ∝ s
    nodes, weights = [], []
    for a, b in zip(v, np.roll(v, -1, axis=0)):
        p0, p1, p2 = centre, a, b
        area = 0.5 * ((p1[0] - p0[0]) * (p2[1] - p0[1]) - (p1[1] - p0[1]) * (p2[0] - p0[0]))
        if area <= 0:
            raise ValueError("lenslet aperture vertices must be convex and counter-clockwise")
        pts = p0 + s[..., None] * (p1 - p0) + (s * t)[..., None] * (p2 - p1)
        nodes.append(pts.reshape(-1, 2) - centre)
        weights.append((2 * area * ws).ravel())  # ∫ over the triangle = 2·area ∫∫ f s ds dt
    weights = np.concatenate(weights)
    return np.concatenate(nodes), weights / weights.sum()


def lattice_sites(layout: str, pitch_mm: float, angle_deg: float, origin_mm, radius_mm: float) -> np.ndarray:
    """``[N, 2]`` lattice sites (mm) within ``radius_mm`` of ``origin_mm`` (a site of the lattice)."""
    basis = basis_vectors(layout, pitch_mm, angle_deg)
    k = int(math.ceil(radius_mm / pitch_mm * 1.2)) + 2
    i, j = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij")
    sites = np.stack([i.ravel(), j.ravel()], axis=1) @ basis + np.asarray(origin_mm, np.float64)
    keep = np.hypot(*(sites - np.asarray(origin_mm)).T) <= radius_mm + 1e-9
    return sites[keep]


@dataclasses.dataclass(frozen=True)
class LensletLayout:
    """A lenslet layout read from a flat reference's spots (:func:`detect_layout`).

    ``kind``: ``"square"``, ``"hex"`` or ``"irregular"``; ``pitch_mm`` and ``angle_deg`` as in the module
    docstring (for ``"irregular"``: the median nearest-neighbour distance, angle 0); ``indices`` ``[N, 2]``
    lattice indices of the spots (None when irregular); ``missing_mm`` ``[M, 2]`` lattice sites inside the lit
    area without a spot (in the frame of the points given: :func:`vrr_jax.shack_hartmann.slopes_from_spots`
    passes mm from the image centre); ``max_offset_pitch`` the largest distance of a spot from its lattice
    site, in pitches.
    """

    kind: str
    pitch_mm: float
    angle_deg: float
    n_spots: int
    indices: np.ndarray | None
    missing_mm: np.ndarray
    max_offset_pitch: float

    def aperture_mm(self) -> np.ndarray | None:
        """The lenslet cell's vertices (mm), or None for an irregular layout (gradient at the centre)."""
        if self.kind == "irregular":
            return None
        return aperture_vertices(self.kind, self.pitch_mm, self.angle_deg)

    def describe(self) -> str:
        name = {"square": "square", "hex": "hexagonal", "irregular": "irregular"}[self.kind]
        text = f"{name} lenslet layout, pitch {self.pitch_mm * 1000:.1f} µm"
        if self.kind != "irregular":
            text += f", angle {self.angle_deg:+.2f}°"
        text += f", {self.n_spots} reference spots"
        if len(self.missing_mm):
            text += f", {len(self.missing_mm)} lattice sites without a spot (missing or masked lenslets)"
        return text


def median_spacing(points) -> float:
    """The median distance from each point ``[N, 2]`` to its nearest neighbour (the pitch of a lattice)."""
    pts = np.asarray(points, dtype=np.float64)
    d = np.hypot(*(pts[None, :, :] - pts[:, None, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(axis=1)))


def polygon_area(vertices) -> float:
    """The area of a polygon ``[V, 2]`` (the shoelace formula)."""
    v = np.asarray(vertices, dtype=np.float64)
    return 0.5 * abs(float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])))


def inside_polygon(x, y, vertices) -> np.ndarray:
    """Whether points (broadcast ``x``, ``y``) lie inside the convex counter-clockwise polygon ``vertices``."""
    v = np.asarray(vertices, dtype=np.float64)
    inside = np.ones(np.broadcast_shapes(np.shape(x), np.shape(y)), dtype=bool)
    for a, b in zip(v, np.roll(v, -1, axis=0)):
        inside &= (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= 0
    return inside


def _neighbour_vectors(points: np.ndarray, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """All vectors between spots closer than 1.25 pitches, and each spot's neighbour count."""
    d = points[None, :, :] - points[:, None, :]
    dist = np.hypot(d[..., 0], d[..., 1])
    near = (dist > 0) & (dist < 1.25 * pitch)
    return d[near], near.sum(axis=1)


def _circular_spread(angles: np.ndarray, period: float) -> tuple[float, float]:
    """Mean direction (rad, in [0, period)) and circular spread (rad) of ``angles`` modulo ``period``."""
    z = np.exp(2j * math.pi * angles / period)
    m = z.mean()
    spread = math.sqrt(max(-2 * math.log(max(abs(m), 1e-12)), 0.0)) * period / (2 * math.pi)
    return (math.atan2(m.imag, m.real) * period / (2 * math.pi)) % period, spread


def detect_layout(points_mm, *, layout: str = "auto", pitch_mm: float | None = None) -> LensletLayout:
    """The lenslet layout of a flat reference's spot positions ``[N, 2]`` (mm; module docstring).

    ``layout`` (``"auto"``, ``"square"``, ``"hex"``) and ``pitch_mm`` (None: read from the spots) are what the
    user says the array is: a layout or a pitch (beyond 3%) that the spots contradict is an error naming both.
    """
    pts = np.asarray(points_mm, dtype=np.float64)
    if layout not in ("auto",) + LAYOUTS:
        raise ValueError(f"lenslet layout must be 'auto' or one of {LAYOUTS}, got {layout!r}")
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3:
        raise ValueError(f"need >= 3 reference spots to read a lenslet layout, got {pts.shape[0]}")
    spacing = median_spacing(pts)
    if pitch_mm is not None and abs(spacing / pitch_mm - 1) > PITCH_TOLERANCE:
        raise ValueError(
            f"the reference's spots are {spacing * 1000:.1f} µm apart but lenslet_pitch_mm={pitch_mm:g} was given "
            f"({spacing / pitch_mm - 1:+.0%}): wrong pitch, pixel size or magnification?")
    vectors, counts = _neighbour_vectors(pts, spacing)
    angles = np.arctan2(vectors[:, 1], vectors[:, 0])
    candidates = [layout] if layout != "auto" else (["hex", "square"] if np.median(counts) >= 5 else
                                                   ["square", "hex"])
    best = None
    for kind in candidates:
        period = math.pi / 3 if kind == "hex" else math.pi / 2
        mean, spread = _circular_spread(angles, period)
        mean = (mean + 0.5 * period) % period - 0.5 * period  # in [-period/2, period/2): 0 for an upright lattice
        fitted = _fit_lattice(pts, kind, spacing, math.degrees(mean))
        if best is None or fitted.max_offset_pitch < best.max_offset_pitch:
            best = fitted
        if fitted.max_offset_pitch <= IRREGULAR_TOLERANCE and spread < 0.1:
            break
    if best.max_offset_pitch > IRREGULAR_TOLERANCE or best.indices is None:
        if layout != "auto":
            raise ValueError(
                f"the reference's spots do not lie on a {layout} lattice (a spot {best.max_offset_pitch:.2f} pitches "
                f"from its site): {'is the array ' + ('hexagonal' if layout == 'square' else 'square') + '?'}")
        return LensletLayout("irregular", spacing, 0.0, pts.shape[0], None, np.zeros((0, 2)), best.max_offset_pitch)
    return best


def _fit_lattice(pts: np.ndarray, kind: str, pitch: float, angle_deg: float) -> LensletLayout:
    """Integer indices of each spot on the lattice, then pitch, angle and origin by least squares."""
    centre = pts[np.argmin(np.hypot(*(pts - pts.mean(axis=0)).T))]
    basis = basis_vectors(kind, pitch, angle_deg)
    for _ in range(3):
        ij = np.round(np.linalg.solve(basis.T, (pts - centre).T).T)
        # pts ≈ centre + ij @ basis: linear least squares in (basis, centre)
        design = np.concatenate([ij, np.ones((len(ij), 1))], axis=1)
        sol, *_ = np.linalg.lstsq(design, pts, rcond=None)
        basis, centre = sol[:2], sol[2]
    # a regular lattice: one pitch and one angle (the two basis vectors' mean)
    pitch_fit = float(np.mean(np.hypot(basis[:, 0], basis[:, 1])))
    a1 = math.atan2(basis[0, 1], basis[0, 0])
    a2 = math.atan2(basis[1, 1], basis[1, 0]) - (math.pi / 3 if kind == "hex" else math.pi / 2)
    angle = math.degrees(math.atan2(math.sin(a1) + math.sin(a2), math.cos(a1) + math.cos(a2)))
    basis = basis_vectors(kind, pitch_fit, angle)
    centre = np.mean(pts - ij @ basis, axis=0)
    offsets = np.hypot(*(pts - centre - ij @ basis).T) / pitch_fit
    unique = len({tuple(r) for r in ij.astype(int)}) == len(ij)
    if not unique or abs(pitch_fit / pitch - 1) > 0.2 or offsets.max() > IRREGULAR_TOLERANCE:
        # not this lattice: no missing sites to look for (a degenerate fit would span a huge index range)
        return LensletLayout(kind, pitch_fit, angle, pts.shape[0], None, np.zeros((0, 2)),
                             float(offsets.max()) if unique else math.inf)
    missing = _missing_sites(pts, kind, pitch_fit, angle, centre, ij)
    return LensletLayout(kind, pitch_fit, angle, pts.shape[0], ij.astype(int), missing, float(offsets.max()))


def _missing_sites(pts, kind, pitch, angle, centre, ij) -> np.ndarray:
    """Lattice sites inside the convex hull of the spots (shrunk by a tenth of a pitch) with no spot."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(pts)
    except QhullError:  # collinear spots: no area, nothing inside
        return np.zeros((0, 2))
    basis = basis_vectors(kind, pitch, angle)
    lo, hi = ij.min(axis=0) - 1, ij.max(axis=0) + 1
    i, j = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    grid = np.stack([i.ravel(), j.ravel()], axis=1)
    taken = {tuple(r) for r in ij.astype(int)}
    free = np.array([g for g in grid if tuple(g) not in taken]).reshape(-1, 2)
    if free.size == 0:
        return np.zeros((0, 2))
    sites = centre + free @ basis
    inside = np.all(sites @ hull.equations[:, :2].T + hull.equations[:, 2] <= -0.1 * pitch, axis=1)
    return sites[inside]
