"""Layer crops (vrr_jax.crops): the windows hold what each layer's blur needs, and rendering on them
gives the full-frame renderer's image — checked against an independent full-frame implementation
(SciPy convolutions, the hidden-background fill before every layer) for every switch."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import fftconvolve

import vrr_jax as vrr
from vrr_jax.crops import fft_lengths, fft_shape, layer_bits, plan_crops, support_boxes
from vrr_jax.layers import vergence_D
from vrr_jax.psf import psf_stack
from vrr_jax.render import layer_crops, plan_render, render_layers
from vrr_jax.settings import RenderSettings

render_module = importlib.import_module("vrr_jax.render")
KEY = jax.random.key(3)
FOV_DEG = 64 * 1.5 / 60  # 1.5 arcmin pixels


@pytest.fixture(scope="module")
def ramp_with_occluder():
    """A textured left-to-right ramp from 4 m to 0.5 m with a near card (0.35 m) over its far end: layers
    whose support is a narrow stripe, one that is a small box, far layers whose blurred edges
    reveal the hidden-background fill, and the frame edges."""
    rng = np.random.default_rng(5)
    h, w = 40, 64
    image = rng.uniform(0.05, 1.0, (h, w, 3))
    depth = np.broadcast_to(1.0 / np.linspace(0.25, 2.0, w)[None, :], (h, w)).copy()
    depth[12:26, 3:15] = 0.35
    return image, depth


def full_frame_reference(image, depth, eye, settings):
    """The layered render as it was before crops: every layer's colour, coverage and cumulative
    coverage convolved with its PSF over the whole frame (SciPy), composited far → near, with the
    pull-push fill before every layer."""
    setup = plan_render(depth, fov_deg=FOV_DEG, width_px=image.shape[1], pupil_diameter_mm=eye.pupil_diameter_mm,
                        focus_m=0.6, settings=settings)
    psfs = np.asarray(psf_stack(eye, setup.defocus_D, pixel_arcmin=setup.pixel_arcmin, key=KEY, frame="subject",
                                settings=settings.psf).psfs, np.float64)
    v = vergence_D(depth)
    below, above = setup.plan.gaps_D()
    levels = max(1, int(np.ceil(np.log2(max(2.0, psfs.shape[-1] / settings.fill_downsample)))) + 1)
    acc_c, acc_a = jnp.zeros((image.shape[2],) + depth.shape), jnp.zeros(depth.shape)
    for i, k in enumerate(setup.used_layers):
        if settings.fill_hidden:
            acc_c, acc_a = render_module._fill(acc_c, acc_a, settings.fill_downsample, levels)
        alpha, cumulative = (np.asarray(m, np.float64) for m in render_module._layer_masks(
            v, setup.plan.vergence_D[k], below[k], above[k], settings.soft_layers))
        blur = lambda x: fftconvolve(x, psfs[i], mode="same")  # noqa: E731
        color = np.stack([blur(alpha * image[..., ch]) for ch in range(image.shape[2])])
        a = blur(alpha)
        if settings.normalize:
            s = blur(cumulative)
            inv = np.where(s > 1e-6, 1.0 / np.where(s > 1e-6, s, 1.0), 0.0)
            color, a = color * inv, a * inv
        a = np.clip(a, 0.0, 1.0)
        acc_c = np.maximum(color, 0.0) + (1.0 - a) * np.asarray(acc_c)
        acc_a = a + (1.0 - a) * np.asarray(acc_a)
    return np.moveaxis(np.asarray(acc_c), 0, -1)


SWITCHES = {
    "all fixes": {},
    "no fill": {"fill_hidden": False},
    "naive": {"fill_hidden": False, "normalize": False, "soft_layers": False},
    "hard layers, normalized, filled": {"soft_layers": False},
}


@pytest.mark.parametrize("name", SWITCHES)
def test_cropped_render_equals_the_full_frame_reference(ramp_with_occluder, name):
    image, depth = ramp_with_occluder
    eye = vrr.preset("lasik-post")
    # 13-pixel PSFs clipped by their grid: the blur reaches the grid's edge, so a window short of the
    # PSF radius would show
    settings = RenderSettings(layer_spacing_D=0.25, exact_depths=False, **SWITCHES[name]).replace_flat(
        n_rays=20_000, psf_size=13, noise_tolerance=1.0, on_clip="ignore")
    ref = full_frame_reference(image, depth, eye, settings)
    variants = {"crops": {}, "one size class, one layer per call": {"size_classes": 1, "layer_chunk": 1}}
    if name == "all fixes":
        variants["whole frame"] = {"crop_layers": False}
    for label, change in variants.items():
        out, info = render_layers(image, depth, eye, fov_deg=FOV_DEG, focus_m=0.6, key=KEY,
                                  settings=settings.replace(**change))
        assert len(info.used_layers) >= 6
        # float32 against float64: the renderer before crops differed from this reference by up to
        # 3.1e-5 (the normalisation divides by small blurred coverages near the edges)
        np.testing.assert_allclose(np.asarray(out), ref, atol=1e-4, err_msg=f"{name}: {label}")


def test_windows_hold_what_each_layer_needs(ramp_with_occluder):
    image, depth = ramp_with_occluder
    setup = plan_render(depth, fov_deg=FOV_DEG, width_px=64, pupil_diameter_mm=6.0, focus_m=0.6,
                        settings=RenderSettings(layer_spacing_D=0.25, exact_depths=False))
    h, w = depth.shape
    size, pad = 9, 4
    crops = plan_crops(setup.support_px, (h, w), size, max_classes=2)
    assert len(crops.shapes) <= 2 and sorted(k for c in crops.classes for k in c) == list(range(len(setup.used_layers)))
    ladder = set(fft_lengths(4 * (h + w)).tolist())
    for k, box in enumerate(setup.support_px):
        wh, ww = crops.shape_of(k)
        y0, x0 = crops.starts[k]
        assert 0 <= y0 and y0 + wh <= h and 0 <= x0 and x0 + ww <= w
        # the input window holds the support padded by 2r (clipped to the frame) ...
        assert y0 <= max(box[0] - 2 * pad, 0) and y0 + wh >= min(box[1] + 2 * pad, h)
        assert x0 <= max(box[2] - 2 * pad, 0) and x0 + ww >= min(box[3] + 2 * pad, w)
        # ... the output window is the support padded by r
        r0, r1, c0, c1 = crops.valid[k] + np.array([y0, y0, x0, x0])
        assert (r0, r1, c0, c1) == (max(box[0] - pad, 0), min(box[1] + pad, h), max(box[2] - pad, 0), min(box[3] + pad, w))
        # sizes come from the FFT ladder (less the margin of a window at a frame edge) unless they are the
        # whole frame
        assert wh == h or wh in ladder or wh + pad in ladder
        assert ww == w or ww in ladder or ww + pad in ladder
        # the FFT buffer: every input the circular convolution reads for an output pixel is the window's
        # data, or a zero of the buffer standing for a pixel past the frame edge (no wrap-around)
        fh, fw = crops.ffts[[i for i, m in enumerate(crops.classes) if k in m][0]]
        for origin, v0, v1, window, buffer, frame in ((y0, r0 - y0, r1 - y0, wh, fh, h), (x0, c0 - x0, c1 - x0, ww, fw, w)):
            reads = np.arange(v0 - pad, v1 + pad)
            outside = (reads < 0) | (reads >= window)
            assert buffer >= window and np.all((reads[outside] + origin < 0) | (reads[outside] + origin >= frame))
            assert np.all(reads[outside] % buffer >= window)
    # the support boxes contain every pixel a layer's mask touches
    v = vergence_D(depth)
    below, above = setup.plan.gaps_D()
    for k, box in zip(setup.used_layers, setup.support_px):
        alpha, _ = render_module._layer_masks(jnp.asarray(v, jnp.float32), setup.plan.vergence_D[k], below[k], above[k], True)
        rows, cols = np.nonzero(np.asarray(alpha) > 0)
        assert rows.min() >= box[0] and rows.max() < box[1] and cols.min() >= box[2] and cols.max() < box[3]


def test_layer_work_follows_content_on_a_ramp():
    """A 1280-pixel-wide ramp over 2 D in 11 layers: each layer is a stripe of about 2/10 of the frame,
    so the windows add up to about 3 frames instead of 11."""
    h, w = 72, 1280
    depth = np.broadcast_to(1.0 / np.linspace(1e-6, 2.0, w)[None, :], (h, w)).copy()
    setup = plan_render(depth, fov_deg=60.0, width_px=w, pupil_diameter_mm=6.0, focus_m=0.6,
                        settings=RenderSettings(layer_spacing_D=0.2, exact_depths=False))
    assert len(setup.used_layers) == 11
    crops = layer_crops(setup, 25, RenderSettings())
    assert 2.0 < crops.area_fraction((h, w)) < 3.5
    # the stripes inside the frame need no wrap-around margin across the width: their FFT buffer is their
    # window; the rows (the frame's height) and the stripes at the frame's sides have it
    inside = [i for i, m in enumerate(crops.classes)
              if all(setup.support_px[k][2] > 24 and setup.support_px[k][3] < w - 24 for k in m)]
    assert inside and all(crops.ffts[i][1] == crops.shapes[i][1] for i in inside)
    assert all(fh >= sh + 12 for (sh, _), (fh, _) in zip(crops.shapes, crops.ffts))
    assert all(fw >= sw + 12 for i, ((_, sw), (_, fw)) in enumerate(zip(crops.shapes, crops.ffts)) if i not in inside)
    whole = layer_crops(setup, 25, RenderSettings(crop_layers=False))
    assert whole.area_fraction((h, w)) == 11 and whole.shapes == ((h, w),)


def test_hard_layer_boxes_keep_pixels_on_the_midpoint():
    """A pixel exactly halfway between two hard layers belongs to whichever side float32 puts it:
    both boxes hold it."""
    # vergences 0, 0.5, 1 on layers at 0 and 1 D: (lo, hi, t) as LayerPlan.weights gives them
    lo, hi, t = np.array([[0, 0, 1]]), np.array([[1, 1, 1]]), np.array([[0.0, 0.5, 0.0]])
    boxes = support_boxes(lo, hi, t, 2, soft=False)
    assert boxes[0].tolist() == [0, 1, 0, 2] and boxes[1].tolist() == [0, 1, 1, 3]


@pytest.mark.parametrize("n_layers", [40, 150])
def test_layer_bits_match_a_per_layer_scan(n_layers):
    """The row/column hits (bit-packed up to 63 layers, counted beyond) equal a direct per-layer
    scan, pixels touching none, one or both of their layers."""
    rng = np.random.default_rng(3)
    shape = (23, 31)
    lo = rng.integers(0, n_layers - 1, shape)
    code = rng.integers(0, 4, shape).astype(np.uint8)
    rows, cols = layer_bits(lo, code, n_layers)
    for k in range(n_layers):
        touched = ((lo == k) & (code & 1 > 0)) | ((lo + 1 == k) & (code & 2 > 0))
        assert (rows[k] == touched.any(axis=1)).all() and (cols[k] == touched.any(axis=0)).all()
    assert rows.any() and not rows.all()


def test_fft_shape_of_a_class_is_the_full_frame_rule():
    assert fft_shape(720, 1280, 21) == (750, 1296)
    assert all(int(n) == n for n in fft_lengths(4000))


@pytest.mark.parametrize("size,channels,extra,pack", [(1, 3, 0, True), (3, 3, 1, True), (7, 3, 0, True), (3, 2, 0, True),
                                                       (7, 4, 1, True), (3, 5, 1, True), (3, 5, 1, False)])
def test_fft_blur_is_the_same_convolution(size, channels, extra, pack, monkeypatch):
    """The window blur is SciPy's 'same' convolution with the centred PSF, zero outside the window
    (asymmetric PSFs: a flipped or shifted kernel, a wrong separable kernel transform or a wrong
    Hermitian half of the kernel's spectrum would show; channels paired into complex FFTs, an odd one
    left over; odd and even buffer widths)."""
    rng = np.random.default_rng(size)
    stack = rng.random((2, channels, 20, 24)).astype(np.float32)
    psfs = rng.random((2, size, size)).astype(np.float32)
    ref = np.stack([[fftconvolve(stack[n, ch], psfs[n], mode="same") for ch in range(channels)] for n in range(2)])
    buffer = jnp.pad(jnp.asarray(stack), ((0, 0), (0, 0), (0, size + extra), (0, size + extra)))
    if not pack:  # the real-FFT-per-channel path of large batches
        monkeypatch.setattr(render_module, "PACK_MAX_BATCH_PIXELS", 0)
    fft = render_module._fft_blur(buffer, jnp.asarray(psfs), (20, 24), colours=3 if channels == 5 else None)
    np.testing.assert_allclose(np.asarray(fft), ref, rtol=1e-5, atol=1e-5)


def test_consecutive_layers_of_one_class_composite_in_one_scan():
    """The far-to-near composite runs as one lax.scan per run of consecutive layers of one size class,
    cut where the fill runs: every layer exactly once, in order."""
    from vrr_jax.render import _runs_of_one_class

    a, b = (8, 8), (4, 6)
    assert _runs_of_one_class([a, a, b, b, b, a], None) == [(0, 2), (2, 5), (5, 6)]
    assert _runs_of_one_class([a, a, a], 1) == [(0, 1), (1, 3)]
    assert _runs_of_one_class([a], 1) == [(0, 1)]
