r"""Where each layer is blurred: its support's bounding box padded by its PSF's reach, snapped to a
few shared FFT sizes (layer work proportional to its content, :mod:`vrr_jax.render` step 3).

A layer ``k`` covers the pixels ``B_k`` (bounding box, rows × columns, of the pixels its mask can
reach: vergence strictly inside its tent, hard layers inside their half gaps). With the PSF radius
``r = size // 2`` (pixels):

* **output window** ``W_k = B_k ⊕ r``: outside it the blurred colour and coverage of the layer are
  exactly 0, so compositing leaves the accumulated image unchanged there — the layer is composited
  on ``W_k`` only.
* **input window** ``R_k = B_k ⊕ 2r`` (clipped to the frame): the colour and coverage vanish
  outside ``B_k``, but the cumulative coverage ``S_k`` (this layer and everything farther) does
  not; its blur on ``W_k`` needs ``S_k`` within ``r`` of ``W_k``. Past the frame edge the crop's
  zero padding equals the full frame's.

Each window is widened to a **size class** ``(h, w)`` from a ladder of 2·3·5-smooth FFT lengths
``n ∈ {2^a, 5·2^(a−2), 3·2^(a−1)}``, and the classes are merged greedily (the merge that adds the
least FFT area first) down to ``max_classes``, so a render compiles a handful of batched FFT shapes
however many layers it has, and nearby frames of a video keep their compiled shapes.

**FFT buffer** of a class (``LayerCrops.ffts``): the circular convolution on an ``N``-long buffer
holding the window's data in ``[0, L)`` and zeros beyond reads, for an output pixel ``x`` of
``W_k``, the inputs ``x − r … x + r``. Where ``R_k`` lies inside the frame on an axis, those reads
stay inside ``R_k`` — inside the window — so ``N = L`` suffices: no wrap-around can reach ``W_k``.
Where ``R_k`` is clipped by a frame edge, the reads past that edge must see zeros, which the buffer
has only ``r`` pixels past the data: ``N ≥ L + r`` (one margin serves both edges, the wrap joining
them). So a window's length is ``n`` (inside the frame) or ``n − r`` (at an edge) for a ladder
length ``n``, at most the frame, and a class's buffer is the 2·3·5-smooth length of ``L``, or of
``L + r`` when any member is at an edge on that axis, and at least the kernel — the full frame's rule,
:func:`fft_shape`, for layers at the frame's edges. The window origin is placed inside the frame
(``min(R_k start, frame − h)``), so it always contains ``R_k``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["LayerCrops", "plan_crops", "full_frame_crops", "support_boxes", "layer_bits", "side_code", "fft_lengths",
           "fast_fft_size", "fft_shape"]


def fast_fft_size(n: int) -> int:
    """Smallest 2·3·5-smooth integer ≥ n (FFT-friendly)."""
    best = None
    p2 = 1
    while p2 < 2 * n:
        p3 = p2
        while p3 < 2 * n:
            p5 = p3
            while p5 < n:
                p5 *= 5
            best = p5 if best is None or p5 < best else best
            p3 *= 3
        p2 *= 2
    return best


def fft_shape(h: int, w: int, psf_size: int) -> tuple[int, int]:
    """The FFT buffer of a layer blur: the frame plus the kernel radius (no wrap-around), and at least
    the whole kernel (which may be larger than the frame), each 2·3·5-smooth."""
    pad = psf_size // 2
    return fast_fft_size(max(h + pad, psf_size)), fast_fft_size(max(w + pad, psf_size))


def fft_lengths(limit: int) -> np.ndarray:
    """The ladder of FFT lengths ≤ ``limit``: 16, 20, 24, 32, 40, 48, 64, … (ratio ≤ 4/3)."""
    out = []
    p = 16
    while p <= limit:
        out += [v for v in (p, 5 * p // 4, 3 * p // 2) if v <= limit]
        p *= 2
    return np.asarray(sorted(set(out)), dtype=np.int64)


def layer_bits(lo: np.ndarray, code: np.ndarray, n_layers: int) -> tuple[np.ndarray, np.ndarray]:
    """Which layers each row and each column touches: ``(row_hits [L, h], col_hits [L, w])`` (bool).

    Pixel ``(r, c)`` touches layer ``lo[r, c] + j`` where bit ``j`` of ``code[r, c]`` is set (j = 0, 1:
    a pixel's farther and nearer layer). Up to 63 layers each pixel's layers are set bits of one
    64-bit word, OR-reduced along the rows and along the columns (a few passes over the frame);
    beyond, one scatter-count per side and axis."""
    h, w = lo.shape
    if n_layers <= 63:
        bits = np.left_shift(code.astype(np.uint64), lo.astype(np.uint64))
        layers = np.arange(n_layers, dtype=np.uint64)[:, None]
        one = np.uint64(1)
        rows, cols = np.bitwise_or.reduce(bits, axis=1), np.bitwise_or.reduce(bits, axis=0)
        return ((rows[None] >> layers) & one).astype(bool), ((cols[None] >> layers) & one).astype(bool)
    row_hits, col_hits = np.zeros((n_layers, h), bool), np.zeros((n_layers, w), bool)
    rows, cols = np.broadcast_to(np.arange(h)[:, None], (h, w)), np.broadcast_to(np.arange(w)[None, :], (h, w))
    for j in (0, 1):
        on = (code >> j) & 1 > 0
        k = lo[on] + j
        row_hits |= np.bincount(k * h + rows[on], minlength=n_layers * h)[:n_layers * h].reshape(n_layers, h) > 0
        col_hits |= np.bincount(k * w + cols[on], minlength=n_layers * w)[:n_layers * w].reshape(n_layers, w) > 0
    return row_hits, col_hits


def side_code(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The :func:`layer_bits` code from two masks: bit 0 where ``first`` (the farther layer is
    touched), bit 1 where ``second`` (the nearer)."""
    return first.astype(np.uint8) | (second.astype(np.uint8) << np.uint8(1))


def support_boxes(lo: np.ndarray, hi: np.ndarray, t: np.ndarray, n_layers: int, soft: bool) -> np.ndarray:
    """``[n_layers, 4]`` bounding boxes ``(row0, row1, col0, col1)`` (half-open) of the pixels each layer's
    mask touches, from the *soft* :meth:`vrr_jax.layers.LayerPlan.weights` (``lo``, ``hi = lo + 1``
    where ``t > 0``, ``t`` per pixel). Soft layers: ``lo`` where ``t < 1``, ``hi`` where ``t > 0`` (a
    weight the renderer's float32 could make non-zero instead is ≲ 1e-7). Hard layers (the nearer
    side from ``t ≥ 1/2``): a pixel within 1e-4 of the midpoint counts for both sides, so float32
    rounding cannot move a whole pixel outside its layer's box. A layer no pixel touches gets the
    empty box ``(0, 0, 0, 0)``."""
    code = side_code(t < 1.0, t > 0.0) if soft else side_code(t < 0.5 + 1e-4, t >= 0.5 - 1e-4)
    row_hits, col_hits = layer_bits(lo, code, n_layers)
    boxes = np.zeros((n_layers, 4), np.int64)
    for k in np.flatnonzero(row_hits.any(axis=1)):
        r, c = np.flatnonzero(row_hits[k]), np.flatnonzero(col_hits[k])
        boxes[k] = r[0], r[-1] + 1, c[0], c[-1] + 1
    return boxes


@dataclasses.dataclass(frozen=True)
class LayerCrops:
    """The windows of a render's layers (all NumPy / Python: static to the compiled render).

    ``starts`` ``[L, 2]``: each window's origin (row, col) in the frame; ``valid`` ``[L, 4]``: its
    output window ``W_k`` relative to that origin ``(row0, row1, col0, col1)``; ``classes``: the
    layer indices of each size class, ``shapes``: each class's window ``(h, w)``, ``ffts``: its FFT
    buffer ``(fh, fw)``.
    """

    starts: np.ndarray
    valid: np.ndarray
    classes: tuple[tuple[int, ...], ...]
    shapes: tuple[tuple[int, int], ...]
    ffts: tuple[tuple[int, int], ...]  # each class's FFT buffer (module docstring)

    def shape_of(self, k: int) -> tuple[int, int]:
        for members, shape in zip(self.classes, self.shapes):
            if k in members:
                return shape
        raise KeyError(k)

    def restricted(self, a: int, b: int) -> "LayerCrops":
        """The crops of layers ``a … b−1``, re-indexed from 0 (one compiled chunk of the render)."""
        classes, shapes, ffts = [], [], []
        for members, shape, fft in zip(self.classes, self.shapes, self.ffts):
            inside = tuple(k - a for k in members if a <= k < b)
            if inside:
                classes.append(inside)
                shapes.append(shape)
                ffts.append(fft)
        return LayerCrops(self.starts[a:b], self.valid[a:b], tuple(classes), tuple(shapes), tuple(ffts))

    def area_fraction(self, frame_hw: tuple[int, int]) -> float:
        """Σ window areas / frame area: the FFT work relative to blurring every layer on the frame."""
        h, w = frame_hw
        return float(sum(len(m) * sh * sw for m, (sh, sw) in zip(self.classes, self.shapes)) / (h * w))


def full_frame_crops(n_layers: int, frame_hw: tuple[int, int], psf_size: int) -> LayerCrops:
    """Every layer blurred on the whole frame (``crop_layers=False``), on :func:`fft_shape` buffers."""
    h, w = frame_hw
    return LayerCrops(np.zeros((n_layers, 2), np.int64), np.tile(np.array([0, h, 0, w], np.int64), (n_layers, 1)),
                      (tuple(range(n_layers)),) if n_layers else (), ((h, w),) if n_layers else (),
                      (fft_shape(h, w, psf_size),) if n_layers else ())


def _class_length(extent: int, frame: int, margin: int, ladder: np.ndarray) -> int:
    """The smallest window (ladder FFT length − ``margin``) holding ``extent`` pixels, at most the frame."""
    fits = ladder[ladder - margin >= extent]
    return int(min(frame, fits[0] - margin)) if fits.size else int(frame)


def _buffer_length(window: int, at_edge: bool, psf_size: int) -> int:
    """The FFT length of a class's window on one axis: ``window`` (+ the PSF radius when a member's
    input window is clipped by a frame edge), at least the kernel, 2·3·5-smooth (module docstring)."""
    return fast_fft_size(max(window + (psf_size // 2 if at_edge else 0), psf_size))


def plan_crops(boxes: np.ndarray, frame_hw: tuple[int, int], psf_size: int, max_classes: int = 4) -> LayerCrops:
    """The windows of layers with support ``boxes`` (:func:`support_boxes`) for PSFs of ``psf_size``
    pixels, in at most ``max_classes`` size classes (module docstring)."""
    h, w = frame_hw
    pad = psf_size // 2
    n = len(boxes)
    if n == 0:
        return full_frame_crops(0, frame_hw, psf_size)
    ladder_h, ladder_w = fft_lengths(2 * (h + pad) + psf_size), fft_lengths(2 * (w + pad) + psf_size)
    r0 = np.maximum(boxes[:, 0] - 2 * pad, 0)
    r1 = np.minimum(boxes[:, 1] + 2 * pad, h)
    c0 = np.maximum(boxes[:, 2] - 2 * pad, 0)
    c1 = np.minimum(boxes[:, 3] + 2 * pad, w)
    edge_h, edge_w = (r0 == 0) | (r1 == h), (c0 == 0) | (c1 == w)  # the input window clipped by the frame
    extent = np.stack([np.maximum(r1 - r0, 1), np.maximum(c1 - c0, 1)], axis=1)

    def window(need, edges):  # the class window holding inputs of ``need`` (rows, cols) pixels
        return (_class_length(int(need[0]), h, pad if edges[0] else 0, ladder_h),
                _class_length(int(need[1]), w, pad if edges[1] else 0, ladder_w))

    def cost(need, edges, count):
        sh, sw = window(need, edges)
        return count * _buffer_length(sh, edges[0], psf_size) * _buffer_length(sw, edges[1], psf_size)

    # a class: (the largest input extent of its members, any member at an edge (rows, columns)), members;
    # layers whose windows would coincide start in one class
    groups: dict[tuple, list[int]] = {}
    for k in range(n):
        edges = (bool(edge_h[k]), bool(edge_w[k]))
        groups.setdefault((window(extent[k], edges), edges), []).append(k)
    classes = [(tuple(extent[m].max(axis=0)), edges, m) for (_, edges), m in groups.items()]
    while len(classes) > max_classes:  # merge the pair whose union adds the least FFT area
        best = None
        for i in range(len(classes)):
            for j in range(i + 1, len(classes)):
                (ni, ei, mi), (nj, ej, mj) = classes[i], classes[j]
                need = (max(ni[0], nj[0]), max(ni[1], nj[1]))
                edges = (ei[0] or ej[0], ei[1] or ej[1])
                extra = cost(need, edges, len(mi) + len(mj)) - cost(ni, ei, len(mi)) - cost(nj, ej, len(mj))
                if best is None or extra < best[0]:
                    best = (extra, i, j, need, edges)
        _, i, j, need, edges = best
        members = sorted(classes[i][2] + classes[j][2])
        classes = [c for t, c in enumerate(classes) if t not in (i, j)] + [(need, edges, members)]
    classes = [(window(need, edges), edges, members) for need, edges, members in classes]
    starts = np.zeros((n, 2), np.int64)
    valid = np.zeros((n, 4), np.int64)
    for (sh, sw), _, members in classes:
        for k in members:
            y0, x0 = min(int(r0[k]), h - sh), min(int(c0[k]), w - sw)
            starts[k] = y0, x0
            empty = boxes[k, 1] <= boxes[k, 0]
            valid[k] = (0, 0, 0, 0) if empty else (max(boxes[k, 0] - pad, 0) - y0, min(boxes[k, 1] + pad, h) - y0,
                                                   max(boxes[k, 2] - pad, 0) - x0, min(boxes[k, 3] + pad, w) - x0)
    classes.sort(key=lambda c: c[2][0])
    return LayerCrops(starts, valid, tuple(tuple(m) for _, _, m in classes), tuple(s for s, _, _ in classes),
                      tuple((_buffer_length(sh, e[0], psf_size), _buffer_length(sw, e[1], psf_size))
                            for (sh, sw), e, _ in classes))
