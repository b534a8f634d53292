"""The camera stage (vrr_jax.camera): which PSF maps a sharp image to a photo (shown on a 4×
supersampled truth), the Gaussian blur and measured transfer functions against independent
references, and the symmetry images of an eye (vrr_jax.inverse) against the wavefront itself."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from vrr_jax.camera import apply_camera, gaussian_transfer, integrate_pixels, measured_transfer, padded_shape
from vrr_jax.inverse import mirror_coefficients, point_reflection_coefficients
from vrr_jax.zernike import wavefront_um

FINE = 4


def _box(img, k=FINE):
    h, w = img.shape[0] // k, img.shape[1] // k
    return img[:h * k, :w * k].reshape(h, k, w, k).mean(axis=(1, 3))


def _photo_and_models(smooth_fine_px, sigma_px, seed=0):
    """A fine random scene (4× the sensor, smoothed by ``smooth_fine_px``), blurred by a Gaussian PSF
    of ``sigma_px`` on the fine grid and integrated over sensor pixels: the photo. The sharp image is
    the scene's pixel integral. Models: sharp ⊛ the pixel-integrated PSF (what vrr_jax.psf makes),
    and the same with one pixel sinc divided out (sharp_pixels="integrated"). Errors relative to the
    photo's contrast."""
    rng = np.random.default_rng(seed)
    fine = ndimage.gaussian_filter(rng.random((96 * FINE, 96 * FINE)), smooth_fine_px, mode="wrap")
    photo = _box(ndimage.gaussian_filter(fine, sigma_px * FINE, mode="wrap"))
    sharp = _box(fine)
    n = 15
    t = (np.arange(n * FINE) + 0.5) / FINE - n / 2
    g = np.exp(-0.5 * (t / sigma_px) ** 2)
    k_int = _box(np.outer(g, g))
    k_int /= k_int.sum()
    integrated = ndimage.convolve(sharp, k_int, mode="wrap")
    corrected = np.asarray(apply_camera(jnp.asarray(integrated), jnp.zeros(2), sharp_pixels="integrated", pad_px=0))
    err = lambda m: float(np.sqrt(np.mean((m - photo) ** 2)) / photo.std())  # noqa: E731
    return err(integrated), err(corrected)


def test_the_sharp_to_photo_map_is_the_sampled_psf_where_the_psf_band_limits_the_scene():
    """Physics (vrr_jax.camera's docstring): photo = sample(A ∗ PSF ∗ scene), sharp = sample(A ∗ scene).
    Where the PSF is wider than a pixel and the scene has little power above the sensor's Nyquist
    frequency, the kernel is the PSF sampled: the pixel-integrated PSF blurs by one pixel twice
    (errors 10-20x larger than with the sinc divided out)."""
    for smooth, sigma in ((4.0, 0.7), (4.0, 1.5), (6.0, 0.7)):
        integrated, corrected = _photo_and_models(smooth, sigma)
        assert corrected < 0.15 * integrated, (smooth, sigma, integrated, corrected)


def test_where_the_psf_is_narrower_than_a_pixel_aliasing_favours_the_integrated_psf():
    """The other regime, and why the camera blur is a fitted nuisance that may go negative: a PSF
    narrower than a pixel on a scene with power above Nyquist leaves the photo's aliasing equal to
    the sharp image's, and the integrated PSF (no sinc division) is the better map. The difference
    between the conventions is a pixel box, variance 1/12 px², which the fitted variance spans."""
    integrated, corrected = _photo_and_models(2.0, 0.4)
    assert integrated < 0.5 * corrected


def _aliased_photo_and_models(sigma_px, seed=0):
    """A scene with detail above the sensor's Nyquist frequency (a fine random field smoothed by
    1.5 fine pixels), a Gaussian PSF of ``sigma_px``, the photo integrated over sensor pixels; models
    from a sharp image at the sensor's pitch (k = 1) and 2× finer (k = 2: the PSF sampled there, the
    fine pixel's sinc divided out, then each sensor pixel integrating its 2 × 2 block,
    sharp_supersample). Errors relative to the photo's contrast."""
    rng = np.random.default_rng(seed)
    fine = ndimage.gaussian_filter(rng.random((64 * FINE, 64 * FINE)), 1.5, mode="wrap")
    photo = _box(ndimage.gaussian_filter(fine, sigma_px * FINE, mode="wrap"))
    err = {}
    for k in (1, 2):
        sharp = _box(fine, FINE // k)  # the sharp image's pixels integrate light
        n = 15 * k + 1 - k % 2  # odd: the kernel centred on a pixel
        t = (np.arange(n * FINE // k) + 0.5) / (FINE // k) - n / 2
        g = np.exp(-0.5 * (t * 1.0 / k / sigma_px) ** 2)
        kernel = _box(np.outer(g, g), FINE // k)  # the PSF integrated over the model's pixels
        kernel /= kernel.sum()
        model = ndimage.convolve(sharp, kernel, mode="wrap")
        model = apply_camera(jnp.asarray(model), jnp.zeros(2), sharp_pixels="integrated", pad_px=0)
        model = np.asarray(integrate_pixels(model, k))
        err[k] = float(np.sqrt(np.mean((model - photo) ** 2)) / photo.std())
    return err


def test_a_sharp_image_finer_than_the_photo_removes_the_aliasing_the_model_misses():
    """At the photo's pitch the model has only the sharp image's samples: the scene's detail above
    Nyquist aliases into the photo through the PSF, which no kernel on that grid reproduces. Rendered
    from a sharp image 2× finer and integrated over each photo pixel, the model makes that aliasing
    too (measured: 20× closer at σ = 0.5 px, 14× at 0.8 px)."""
    for sigma in (0.5, 0.8):
        err = _aliased_photo_and_models(sigma)
        assert err[2] < 0.15 * err[1], (sigma, err)


def test_pixel_integration_is_the_block_mean():
    rng = np.random.default_rng(2)
    img = rng.random((6, 9, 2))
    brute = np.array([[img[3 * r:3 * r + 3, 3 * c:3 * c + 3].mean(axis=(0, 1)) for c in range(3)] for r in range(2)])
    np.testing.assert_allclose(integrate_pixels(img, 3), brute)
    np.testing.assert_allclose(np.asarray(integrate_pixels(jnp.asarray(img), 3)), brute, atol=1e-6)
    assert integrate_pixels(img, 1) is img
    with pytest.raises(ValueError, match="whole 2x2"):
        integrate_pixels(img, 2)


def test_gaussian_camera_blur_matches_scipy():
    rng = np.random.default_rng(1)
    img = ndimage.gaussian_filter(rng.random((64, 64, 1)), (1.0, 1.0, 0))
    for sigma in (0.8, 1.2):  # (a sampled Gaussian kernel, scipy's, aliases below ~0.7 px)
        ours = np.asarray(apply_camera(jnp.asarray(img), jnp.zeros(2), blur_var_px2=sigma**2, pad_px=0))[..., 0]
        ref = ndimage.gaussian_filter(img[..., 0], sigma, mode="wrap", truncate=8.0)
        assert np.max(np.abs(ours - ref)) < 4e-3 * np.ptp(img)
        wrong = ndimage.gaussian_filter(img[..., 0], 1.2 * sigma, mode="wrap", truncate=8.0)
        assert np.max(np.abs(ours - wrong)) > 3 * np.max(np.abs(ours - ref))  # the bound can tell σ from 1.2σ


def test_pixel_crosstalk_is_scipys_small_gaussian_kernel():
    """The crosstalk of variance c is the per-axis kernel [c/2, 1 − c, c/2] on the pixel grid — exactly
    scipy's ``gaussian_filter`` for σ small enough that its taps at ±2 px vanish (the kernel the
    independent camera generator uses), whatever the Gaussian of the same variance would do."""
    rng = np.random.default_rng(2)
    img = rng.random((32, 40, 1))
    for sigma in (0.25, 0.35):
        taps = np.exp(-0.5 * np.arange(-4, 5) ** 2 / sigma**2)
        taps /= taps.sum()
        assert taps[2] < 1e-7  # its taps at ±2 px are nothing: a nearest-neighbour kernel
        c = 2 * taps[3]  # the kernel's variance
        ref = ndimage.gaussian_filter(img[..., 0], sigma, mode="wrap")
        ours = np.asarray(apply_camera(jnp.asarray(img), jnp.zeros(2), crosstalk_var_px2=c, pad_px=0))[..., 0]
        np.testing.assert_allclose(ours, ref, atol=1e-5)
        gauss = np.asarray(apply_camera(jnp.asarray(img), jnp.zeros(2), blur_var_px2=c, pad_px=0))[..., 0]
        assert np.max(np.abs(gauss - ref)) > 30 * np.max(np.abs(ours - ref))  # the shapes differ


def test_measured_transfer_of_a_psf_and_an_mtf():
    shape = (40, 40)
    hp, wp = padded_shape(shape)
    delta = np.zeros((5, 5))
    delta[2, 2] = 1.0
    assert np.allclose(measured_transfer(shape, psf=delta), 1.0)
    # A sampled Gaussian PSF ≈ the Gaussian transfer function (its sampling aliases a little at Nyquist).
    r = np.arange(-7, 8)
    g = np.exp(-0.5 * (r[:, None] ** 2 + r[None, :] ** 2) / 0.8**2)
    fy, fx = np.fft.fftfreq(hp)[:, None], np.fft.rfftfreq(wp)[None, :]
    low = np.hypot(fy, fx) <= 0.3 + 0 * fx
    diff = np.abs(measured_transfer(shape, psf=g) - np.asarray(gaussian_transfer(fy, fx, 0.64)))
    assert np.max(diff[low]) < 2e-3 and np.max(diff) > 1e-2  # the aliasing of a sampled PSF shows near Nyquist
    mtf = measured_transfer(shape, mtf=[[0.0, 1.0], [0.5, 0.5], [1.0, 0.2]])
    assert mtf[0, 0] == 1.0 and mtf[0, wp // 4] == pytest.approx(1.0 - 0.5 * (wp // 4) / wp / 0.5, abs=1e-9)
    # A shifted PSF is a phase ramp, not a blur: |transfer| = 1.
    shifted = np.zeros((5, 5))
    shifted[2, 3] = 1.0
    assert np.allclose(np.abs(measured_transfer(shape, psf=shifted)), 1.0)


@pytest.mark.parametrize("bad, match", [
    (dict(psf=np.ones((4, 4))), "odd square"),
    (dict(psf=-np.ones((3, 3))), "non-negative"),
    (dict(mtf=[[0.1, 1.0], [0.5, 0.5]]), "start at 0"),
    (dict(mtf=[[0.0, 1.0], [0.5, 1.5]]), "lie in"),
    (dict(), "exactly one"),
])
def test_measured_transfer_refuses_bad_input(bad, match):
    with pytest.raises(ValueError, match=match):
        measured_transfer((32, 32), **bad)


def test_symmetry_images_of_an_eye_are_its_reflected_wavefront():
    """point_reflection_coefficients gives W(−x, −y); mirror_coefficients(·, 'x') W(−x, y) and 'y'
    W(x, −y): checked on the wavefront itself, evaluated by vrr_jax.zernike on a grid."""
    rng = np.random.default_rng(2)
    c = rng.normal(0, 0.1, 28)
    t = np.linspace(-0.99, 0.99, 33)
    x, y = np.meshgrid(t, t)
    inside = x**2 + y**2 <= 1

    def w(coef, xx, yy):
        return np.asarray(wavefront_um(jnp.asarray(coef), jnp.asarray(xx), jnp.asarray(yy), 1.0))

    for new, xx, yy in ((point_reflection_coefficients(c), -x, -y), (mirror_coefficients(c, "x"), -x, y),
                        (mirror_coefficients(c, "y"), x, -y)):
        assert np.allclose(w(new, x, y)[inside], w(c, xx, yy)[inside], atol=1e-9)
    assert math.isclose(np.linalg.norm(point_reflection_coefficients(point_reflection_coefficients(c))), np.linalg.norm(c))
