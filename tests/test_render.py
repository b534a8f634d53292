"""The layered renderer against independent references: impulse response, convolution, exact layered
reference, seams on slanted planes, gradients, bad input."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import fftconvolve

import vrr_jax as vrr
from vrr_jax.psf import psf_stack
from vrr_jax.reference import render_reference
from vrr_jax.scenes import LayeredScene
from vrr_jax.render import fast_fft_size, render, render_layers
from vrr_jax.scenes import room

KEY = jax.random.key(0)
FREE = vrr.preset("aberration-free")


def psnr(a, b, mask=None):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if mask is not None:
        a, b = a[mask], b[mask]
    return 10 * np.log10(1.0 / np.mean((a - b) ** 2))


def test_fast_fft_size():
    assert [fast_fft_size(n) for n in (1, 7, 97, 740, 1300)] == [1, 8, 100, 750, 1350]


def test_impulse_response_is_the_subject_frame_psf():
    eye = vrr.Eye.from_coefficients({(3, 1): 0.4, (2, 2): 0.2})  # asymmetric: catches flips and shifts
    h, w = 41, 57
    img = np.zeros((h, w, 1))
    img[20, 25] = 1.0
    depth = np.full((h, w), 2.0)
    fov = w * 1.0 / 60  # 1 arcmin pixels
    out = np.asarray(render(img, depth, eye, fov_deg=fov, focus_m=math.inf, key=KEY, psf_size=15, n_rays=200_000))
    psf = np.asarray(psf_stack(eye, [-0.5], pixel_arcmin=1.0, size=15, key=KEY, n_rays=200_000, frame="subject").psfs[0])
    np.testing.assert_allclose(out[13:28, 18:33, 0], psf, atol=1e-6)
    assert out[..., 0].sum() == pytest.approx(1.0, abs=1e-5)


def test_single_plane_equals_convolution_with_its_psf():
    rng = np.random.default_rng(0)
    img = rng.uniform(0.1, 0.9, (48, 64, 3))
    depth = np.full((48, 64), 0.8)
    eye = vrr.preset("lasik-post")
    out, info = render_layers(img, depth, eye, fov_deg=64 * 2.0 / 60, focus_m=4.0, key=KEY, n_rays=100_000)
    assert len(info.used_layers) == 1
    psf = np.asarray(info.psfs.psfs[0])
    ref = np.stack([fftconvolve(img[..., c], psf, mode="same") for c in range(3)], axis=-1)
    m = psf.shape[0] // 2
    np.testing.assert_allclose(np.asarray(out)[m:-m, m:-m], ref[m:-m, m:-m], atol=1e-5)


def test_in_focus_plane_is_unchanged():
    img = np.random.default_rng(1).uniform(0, 1, (32, 40, 3))
    out = render(img, np.full((32, 40), 3.0), FREE, fov_deg=40 * 3.0 / 60, focus_m=3.0, key=KEY)
    np.testing.assert_allclose(np.asarray(out), img, atol=1e-5)


def test_slanted_uniform_plane_has_no_seams_with_soft_layers():
    h, w = 40, 96
    gray = 0.5
    img = np.full((h, w, 3), gray)
    depth = np.broadcast_to(1.0 / np.linspace(2.0, 0.25, w), (h, w)).copy()  # 2 D → 0.25 D across the image
    kw = dict(fov_deg=w * 2.0 / 60, focus_m=math.inf, key=KEY, n_rays=50_000, layer_spacing_D=0.25)
    good = np.asarray(render(img, depth, FREE, **kw))
    naive = np.asarray(render(img, depth, FREE, soft_layers=False, normalize=False, fill_hidden=False, **kw))
    interior = (slice(12, -12), slice(24, -24))
    np.testing.assert_allclose(good[interior], gray, atol=2e-3)  # a uniform surface stays uniform
    assert naive[interior].min() < 0.95 * gray  # hard layers + plain over-compositing: dark seams


@pytest.fixture(scope="module")
def small_room():
    return room(shape=(96, 128), fov_deg=128 * 3.0 / 60)


@pytest.mark.parametrize("focus_m", [4.0, 0.5])
def test_render_matches_the_exact_reference_on_an_occluding_scene(small_room, focus_m):
    eye = vrr.preset("lasik-post")
    ref = np.asarray(render_reference(small_room, eye, focus_m=focus_m, key=KEY, n_rays=64 * 64))
    img, depth = small_room.flatten()
    kw = dict(fov_deg=small_room.fov_deg, focus_m=focus_m, key=KEY, n_rays=64 * 64, on_clip="ignore",
              noise_tolerance=1.0)
    fixed = np.asarray(render(img, depth, eye, **kw))
    naive = np.asarray(render(img, depth, eye, soft_layers=False, normalize=False, fill_hidden=False, **kw))
    interior = np.zeros(small_room.shape, bool)
    interior[14:-14, 14:-14] = True
    band = small_room.occlusion_edges(6) & interior
    assert psnr(fixed, ref, interior) > 38.0
    assert psnr(fixed, ref, band) > 32.0
    assert psnr(fixed, ref, band) > psnr(naive, ref, band) + 3.0


def test_reference_equals_convolution_without_occlusion():
    rng = np.random.default_rng(2)
    rgba = np.concatenate([rng.uniform(0.2, 0.8, (1, 48, 64, 3)), np.ones((1, 48, 64, 1))], axis=-1)
    scene = LayeredScene(rgba, np.array([1.0]), fov_deg=64 * 2.0 / 60)
    eye = vrr.preset("astigmatism")
    ref = np.asarray(render_reference(scene, eye, focus_m=2.0, key=KEY, n_rays=48 * 48))
    img, depth = scene.flatten()
    out, info = render_layers(img, depth, eye, fov_deg=scene.fov_deg, focus_m=2.0, key=KEY, n_rays=48 * 48,
                              noise_tolerance=1.0)
    m = info.psfs.psfs.shape[-1] // 2  # beyond the frame the plane does not exist: score the interior
    assert m < 20
    np.testing.assert_allclose(np.asarray(out)[m:-m, m:-m], ref[m:-m, m:-m], atol=1e-4)


def test_empty_layers_are_skipped_and_chunking_changes_nothing(small_room):
    img, depth = small_room.flatten()
    kw = dict(fov_deg=small_room.fov_deg, focus_m=1.0, key=KEY, n_rays=20_000, noise_tolerance=1.0, on_clip="ignore",
              exact_depths=False)
    out, info = render_layers(img, depth, FREE, **kw)
    assert not info.plan.exact
    assert info.plan.n_layers > len(info.used_layers) <= 6  # three planes touch at most six layers
    chunked, _ = render_layers(img, depth, FREE, layer_chunk=1, **kw)
    np.testing.assert_allclose(np.asarray(chunked), np.asarray(out), atol=1e-6)


def test_psfs_queued_before_the_plan_change_nothing(small_room):
    """render_layers queues the PSFs before planning the windows when a pixel sample already uses every
    layer (a ramp), and not when it does not (three planes leave layers empty); either way its image
    and PSFs are render_planned's on plan_render's setup. The sample never claims a layer it misses."""
    from vrr_jax.render import _every_layer_used, plan_render, render_planned
    from vrr_jax.layers import plan_layers, vergence_D

    h, w = 24, 40
    rng = np.random.default_rng(2)
    ramp = (rng.uniform(0.1, 1.0, (h, w, 3)), np.broadcast_to(1.0 / np.linspace(0.5, 2.0, w)[None, :], (h, w)).copy())
    kw = dict(n_rays=20_000, noise_tolerance=1.0, on_clip="ignore", exact_depths=False, layer_spacing_D=0.25)
    settings = vrr.RenderSettings().replace_flat(**kw)
    for (img, depth), queued, fov in ((ramp, True, 2.0), (small_room.flatten(), False, small_room.fov_deg)):
        v = vergence_D(depth)
        plan = plan_layers(v, spacing_D=0.25, max_layers=settings.max_layers, exact_depths=False)
        assert _every_layer_used(plan, v, True) is queued
        out, info = render_layers(img, depth, FREE, fov_deg=fov, focus_m=1.0, key=KEY, settings=settings)
        setup = plan_render(depth, fov_deg=fov, width_px=img.shape[1], pupil_diameter_mm=FREE.pupil_diameter_mm,
                            focus_m=1.0, settings=settings)
        ref, stack = render_planned(img, v, FREE, setup, settings=settings, key=KEY)
        np.testing.assert_array_equal(np.asarray(info.psfs.psfs), np.asarray(stack.psfs))
        np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-6)
    # one pixel alone uses the far layer: the sample (every 2nd pixel here) misses it
    v = np.full((64, 64), 1.0)
    v[10:20, 10:20] = 0.5
    v[1, 1] = 0.0
    plan = plan_layers(v, spacing_D=0.5, exact_depths=False)
    assert plan.n_layers == 3 and not _every_layer_used(plan, v, True, samples=32 * 32)
    assert _every_layer_used(plan, v, True, samples=64 * 64)


def test_a_stack_of_planes_gets_one_layer_per_plane_and_matches_the_reference_better(small_room):
    """Three planes at 0.4 / 1 / 2.5 m span 2.1 D: the uniform grid (24 layers at 0.091 D) puts the
    1 m plane between two layers and blurs it with a mix of PSFs ±0.05 D off its own."""
    eye = vrr.preset("lasik-post")
    scene = LayeredScene(small_room.rgba, np.array([0.4, 1.0, 2.5]), small_room.fov_deg)
    img, depth = scene.flatten()
    kw = dict(fov_deg=scene.fov_deg, focus_m=1.0, key=KEY, n_rays=64 * 64, noise_tolerance=1.0, on_clip="ignore")
    exact, info = render_layers(img, depth, eye, **kw)
    uniform, info_u = render_layers(img, depth, eye, exact_depths=False, **kw)
    assert info.plan.exact and np.allclose(np.sort(info.plan.vergence_D), [0.4, 1.0, 2.5])
    assert len(info.used_layers) == 3 < len(info_u.used_layers)
    ref = np.asarray(render_reference(scene, eye, focus_m=1.0, key=KEY, n_rays=64 * 64))
    interior = np.zeros(scene.shape, bool)
    interior[16:-16, 16:-16] = True
    inside = interior & ~scene.occlusion_edges(8)  # away from edges the layered model is exact
    assert psnr(np.asarray(exact), ref, inside) > psnr(np.asarray(uniform), ref, inside) + 3.0
    assert psnr(np.asarray(exact), ref, inside) > 60.0


@pytest.mark.parametrize("soft", [True, False])
def test_layer_weights_on_an_uneven_grid_partition_every_pixel(soft):
    from vrr_jax.layers import LayerPlan
    from vrr_jax.render import _layer_masks

    plan = LayerPlan(np.array([0.1, 0.25, 1.0, 1.1, 3.0]), 0.1, exact=True)
    v = jnp.asarray(np.random.default_rng(0).uniform(0.1, 3.0, (40, 40)))
    below, above = plan.gaps_D()
    masks = [_layer_masks(v, vk, b, a, soft) for vk, b, a in zip(plan.vergence_D, below, above)]
    alpha = np.stack([np.asarray(m[0]) for m in masks])
    cumulative = np.stack([np.asarray(m[1]) for m in masks])
    np.testing.assert_allclose(alpha.sum(axis=0), 1.0, atol=1e-6)
    np.testing.assert_allclose(cumulative, np.cumsum(alpha, axis=0), atol=1e-6)  # S_k = Σ_{j ≤ k} α_j
    lo, hi, t = plan.weights(np.asarray(v), soft)  # the planner's rule is the renderer's
    ref = np.zeros_like(alpha)
    rows, cols = np.indices(v.shape)
    np.add.at(ref, (lo, rows, cols), 1 - t)
    np.add.at(ref, (hi, rows, cols), t)
    np.testing.assert_allclose(alpha, ref, atol=1e-6)
    if not soft:
        assert set(np.unique(alpha)) <= {0.0, 1.0}


def test_reference_composites_each_ray_exactly():
    """Brute force: every ray's own front-to-back composite of whole-pixel-shifted planes, averaged."""
    from vrr_jax.units import ARCMIN_IN_MRAD
    from vrr_jax.reference import reference_rays

    rng = np.random.default_rng(1)
    rgba = rng.uniform(0.1, 0.9, (2, 20, 24, 4))
    rgba[0, ..., 3] = (rng.uniform(size=(20, 24)) > 0.5).astype(float)
    rgba[1, ..., 3] = 1.0
    scene = LayeredScene(rgba, np.array([0.5, 2.0]), fov_deg=24 * 2.0 / 60)
    eye = vrr.preset("lasik-post")
    got = np.asarray(render_reference(scene, eye, focus_m=1.0, key=KEY, n_rays=16 * 16), np.float64)
    x, y, gx, gy = (np.asarray(a, np.float64) for a in reference_rays(eye, KEY, 16))
    pixel = scene.pixel_arcmin * ARCMIN_IN_MRAD
    total = np.zeros((20, 24, 3))
    for xi, yi, gxi, gyi in zip(x, y, gx, gy):
        out = np.zeros((20, 24, 4))
        for plane, d in zip(rgba, scene.depth_m):
            defocus = 1.0 - 1.0 / d
            dc = int(np.floor(-(gxi + defocus * xi) / pixel + 0.5))
            dr = int(np.floor(-(gyi + defocus * yi) / pixel + 0.5))
            pre = np.concatenate([plane[..., :3] * plane[..., 3:], plane[..., 3:]], axis=-1)
            shifted = np.zeros_like(pre)
            src = pre[max(0, -dr):20 - max(0, dr), max(0, -dc):24 - max(0, dc)]
            shifted[max(0, dr):max(0, dr) + src.shape[0], max(0, dc):max(0, dc) + src.shape[1]] = src
            out = out + (1 - out[..., 3:]) * shifted
        total += out[..., :3]
    np.testing.assert_allclose(got, total / x.size, atol=2e-5)


def test_render_is_differentiable_in_the_zernike_coefficients(x64):
    rng = np.random.default_rng(3)
    img = rng.uniform(0, 1, (24, 32, 1))
    depth = np.where(np.arange(32)[None, :] < 16, 0.5, 2.0) * np.ones((24, 1))
    eye = vrr.preset("lasik-post")
    target = rng.uniform(0, 1, (24, 32, 1))

    def loss(c):
        out = render(img, depth, eye.with_zernike(c), fov_deg=32 * 2.0 / 60, focus_m=1.0, psf_method="splat",
                     n_rays=20_000, key=KEY, psf_size=21)
        return jnp.sum((out - target) ** 2)

    c0 = jnp.asarray(eye.zernike_um, jnp.float64)
    g = jax.grad(loss)(c0)
    for j in (4, 12):
        # The splat is piecewise linear in the ray positions (kinks every 1/supersample pixel): a small
        # step stays on one piece for almost every ray.
        fd = (loss(c0.at[j].add(1e-6)) - loss(c0.at[j].add(-1e-6))) / 2e-6
        assert float(g[j]) == pytest.approx(float(fd), rel=0.03, abs=1e-3)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(depth=np.where(np.eye(16, 20, dtype=bool), np.nan, 1.0)), "NaN"),
        (dict(depth=-np.ones((16, 20))), "positive"),
        (dict(depth=np.ones((15, 20))), "does not match"),
        (dict(image=-np.ones((16, 20, 3))), "negative"),
        (dict(fov_deg=0.0), "fov_deg"),
    ],
)
def test_bad_inputs_raise_clear_errors(change, match):
    args = dict(image=np.ones((16, 20, 3)) * 0.5, depth=np.ones((16, 20)), fov_deg=5.0)
    args.update(change)
    with pytest.raises(ValueError, match=match):
        render(args["image"], args["depth"], FREE, fov_deg=args["fov_deg"], key=KEY)


@pytest.mark.parametrize("method", ["splat", "wave"])
def test_grad_and_jit_of_render_and_psf_stack_need_no_grid_sizes(x64, method):
    """Issue 29: without psf_size (or pupil_samples) the traced grid holds the depths' defocus plus
    trace_allowance_mrad for the eye; the gradient matches central differences of the same (jitted)
    function to 0.5%, with and without sizes given (the gradient eager without them, jitted with them);
    an eye beyond the allowance raises."""
    rng = np.random.default_rng(3)
    img = rng.uniform(0, 1, (16, 20, 1))
    depth = np.where(np.arange(20)[None, :] < 10, 0.5, 2.0) * np.ones((16, 1))
    target = rng.uniform(0, 1, img.shape)
    eye = vrr.preset("lasik-post")
    c0 = jnp.asarray(eye.zernike_um, jnp.float64)
    sizes = {"splat": dict(psf_size=31), "wave": dict(psf_size=31, pupil_samples=96)}[method]
    for extra in ({}, sizes):
        def loss(c, extra=extra):
            out = render(img, depth, eye.with_zernike(c), fov_deg=20 * 2.0 / 60, focus_m=1.0, psf_method=method,
                         n_rays=5000, key=KEY, on_clip="ignore", **extra)
            return jnp.sum((out - target) ** 2)

        g = (jax.grad(loss) if not extra else jax.jit(jax.grad(loss)))(c0)  # eager and jitted gradients both
        jitted = jax.jit(loss)
        for j in (4, 12):
            fd = (jitted(c0.at[j].add(1e-6)) - jitted(c0.at[j].add(-1e-6))) / 2e-6
            assert float(g[j]) == pytest.approx(float(fd), rel=5e-3), (extra, j)

    def psf_loss(c):
        return jnp.sum(psf_stack(eye.with_zernike(c), [0.0, 1.0], pixel_arcmin=2.0, method=method, n_rays=5000,
                                 key=KEY, on_clip="ignore").psfs ** 2)

    g = jax.grad(psf_loss)(c0)
    fd = (jax.jit(psf_loss)(c0.at[7].add(1e-6)) - jax.jit(psf_loss)(c0.at[7].add(-1e-6))) / 2e-6
    assert float(g[7]) == pytest.approx(float(fd), rel=5e-3)
    steep = jnp.asarray(vrr.preset("keratoconus").zernike_um, jnp.float64)  # 21 mrad: beyond 10 + the defocus
    with pytest.raises(Exception, match="trace_allowance_mrad"):
        jax.block_until_ready(jax.grad(psf_loss)(steep))
