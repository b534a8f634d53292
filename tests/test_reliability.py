"""Crash never, never a silent wrong number: every bad input of the reliability review gets one clear
line and a documented exit code (CLI) or a ValueError naming it (API); kernels larger than the
image; the silent-wrong-result cases fixed or refused."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax import io
from vrr_jax.cli import EXIT_USAGE, main
from vrr_jax.scenes import room

KEY = jax.random.key(0)


def cli(args, capsys):
    """(exit code, stderr) of ``vrr args`` run in-process; argparse's own exits included."""
    try:
        code = main(args)
    except SystemExit as stop:
        code = stop.code
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return make_bad_inputs(tmp_path_factory.mktemp("inputs"))


def make_bad_inputs(d):
    """The good and bad input files the CLI cases refer to (``{d}`` in :data:`CLI_CASES`)."""
    scene = room(shape=(24, 32), fov_deg=32 * 3.0 / 60)
    image, depth = scene.flatten()
    io.write_exr(d / "scene.exr", image, depth)
    io.write_png(d / "photo.png", image)
    (d / "corrupt.exr").write_bytes(b"\x76\x2f\x31\x01" + b"garbage" * 10)
    (d / "empty.png").write_bytes(b"")
    (d / "text.png").write_text("not a png")
    (d / "list.json").write_text("[1, 2, 3]")
    (d / "notyaml.yaml").write_text("name: [unclosed\n  - :")
    (d / "binary.yaml").write_bytes(bytes(range(256)))
    (d / "fit_missing.json").write_text(json.dumps({"format": "vrr_jax.image_fit/1", "settings": {"sharp": "x"}}))
    (d / "pop_1d.json").write_text(json.dumps({"pupil_diameter_mm": 6.0, "mean": [0] * 6, "cov": [0.01] * 6}))
    bad = np.eye(6) * 0.01
    bad[4, 4] = -0.01
    (d / "pop_indefinite.json").write_text(json.dumps({"pupil_diameter_mm": 6.0, "mean": [0] * 6, "cov": bad.tolist()}))
    np.save(d / "depth.npy", depth)
    return d


RENDER = ["render", "--eye", "lasik-post", "--fov-deg", "1.6"]


CLI_CASES = [
    ("missing EXR", RENDER + ["--image", "{d}/nope.exr", "-o", "{d}/o.png"], "no such file"),
    ("corrupt EXR", RENDER + ["--image", "{d}/corrupt.exr", "-o", "{d}/o.png"], "not a readable OpenEXR"),
    ("empty PNG", RENDER + ["--image", "{d}/empty.png", "--depth", "{d}/depth.npy", "-o", "{d}/o.png"], "empty"),
    ("not a PNG", RENDER + ["--image", "{d}/text.png", "--depth", "{d}/depth.npy", "-o", "{d}/o.png"],
     "not a readable image"),
    ("PNG without depth", RENDER + ["--image", "{d}/photo.png", "-o", "{d}/o.png"], "give the depth separately"),
    ("focus 0", RENDER + ["--image", "{d}/scene.exr", "--focus-m", "0", "-o", "{d}/o.png"], "--focus-m"),
    ("focus negative", RENDER + ["--image", "{d}/scene.exr", "--focus-m", "-2", "-o", "{d}/o.png"], "--focus-m"),
    ("pupil 0", RENDER + ["--image", "{d}/scene.exr", "--pupil-diameter-mm", "0", "-o", "{d}/o.png"],
     "--pupil-diameter-mm"),
    ("pupil inf", RENDER + ["--image", "{d}/scene.exr", "--pupil-diameter-mm", "inf", "-o", "{d}/o.png"],
     "finite"),
    ("max layers 0", RENDER + ["--image", "{d}/scene.exr", "--max-layers", "0", "-o", "{d}/o.png"], "--max-layers"),
    ("output without extension", RENDER + ["--image", "{d}/scene.exr", "-o", "{d}/out"], "expected a file ending"),
    ("output into a missing folder", RENDER + ["--image", "{d}/scene.exr", "-o", "{d}/no/such/o.png"],
     "does not exist"),
    ("n-rays not a number", RENDER + ["--image", "{d}/scene.exr", "--n-rays", "lots", "-o", "{d}/o.png"],
     "--n-rays"),
    ("non-YAML config", ["run", "{d}/notyaml.yaml"], "not a YAML config"),
    ("binary config", ["run", "{d}/binary.yaml"], "config"),
    ("eye JSON not an object", ["eye", "{d}/list.json"], "JSON object"),
    ("unknown eye", ["eye", "no-such-eye"], "neither a preset"),
    ("fit file missing keys", ["sample", "{d}/fit_missing.json", "-o", "{d}/chain.h5"], "missing"),
    ("steps 0", ["sample", "{d}/fit_missing.json", "-o", "{d}/chain.h5", "--steps", "0"], "--steps"),
    ("unknown moves", ["sample", "{d}/fit_missing.json", "-o", "{d}/chain.h5", "--moves", "gibbs"], "--moves"),
    ("1-D covariance", ["fit-image", "--sharp", "{d}/scene.exr", "--observed", "{d}/photo.png", "--fov-deg", "1.6",
                        "--pupil-diameter-mm", "6", "--start-population", "{d}/pop_1d.json", "-o", "{d}/f.json"],
     "'cov' must be 6 x 6"),
    ("indefinite covariance", ["fit-image", "--sharp", "{d}/scene.exr", "--observed", "{d}/photo.png", "--fov-deg",
                               "1.6", "--pupil-diameter-mm", "6", "--start-population", "{d}/pop_indefinite.json", "-o",
                               "{d}/f.json"], "not positive definite"),
    ("fit-image output missing folder", ["fit-image", "--sharp", "{d}/scene.exr", "--observed", "{d}/photo.png",
                                         "--fov-deg", "1.6", "--pupil-diameter-mm", "6", "-o", "{d}/no/f.json"],
     "does not exist"),
    ("slopes: too few arguments", ["fit-slopes", "--pupil-diameter-mm", "6", "-o", "{d}/e.json"],
     "give a slopes CSV"),
    ("simulate-spots: bad output", ["simulate-spots", "-o", "{d}/s.txt", "--reference", "{d}/r.npy"],
     "expected a file ending"),
]


@pytest.mark.parametrize("case, args, says", CLI_CASES)
def test_user_errors_are_one_clear_line_with_exit_code_2(files, capsys, case, args, says):
    before = sorted(p.name for p in files.iterdir())
    code, err = cli([a.format(d=files) for a in args], capsys)
    assert code == EXIT_USAGE, (case, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, (case, err)
    assert says in lines[0], (case, lines[0])
    assert sorted(p.name for p in files.iterdir()) == before  # nothing written


def test_debug_shows_the_traceback_and_keeps_the_exit_code(files, capsys):
    assert main(["--debug", "render", "--eye", "lasik-post", "--fov-deg", "1.6", "--image", str(files / "nope.exr"),
                 "-o", str(files / "o.png")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "FileNotFoundError" in err and err.strip().endswith("no such file")


def test_kernels_larger_than_the_image_render_correctly():
    from scipy.signal import convolve2d

    img = np.zeros((1, 40, 3))
    img[0, 20] = 1.0
    depth = np.full((1, 40), 0.5)
    out, info = vrr.render_layers(img, depth, vrr.preset("aberration-free"), fov_deg=40 / 60 * 2, n_rays=20_000,
                                  fill_hidden=False, normalize=False, key=KEY)
    psf = np.asarray(info.psfs.psfs[0])
    assert psf.shape[0] > img.shape[0]  # 27-pixel kernel on a one-row image
    ref = convolve2d(img[..., 0], psf, mode="same")
    np.testing.assert_allclose(np.asarray(out)[..., 0], ref, atol=1e-6)
    full = np.asarray(vrr.render(img, depth, vrr.preset("keratoconus"), fov_deg=0.5, psf_method="wave", key=KEY))
    assert full.shape == img.shape and np.all(np.isfinite(full))


def test_silent_wrong_inputs_are_refused():
    image, depth = room(shape=(16, 20), fov_deg=1.0).flatten()
    eye = vrr.preset("lasik-post")
    with pytest.raises(ValueError, match="dtype uint8"):
        vrr.render((image * 255).astype(np.uint8), depth, eye, fov_deg=1.0)
    with pytest.raises(ValueError, match="focus_m must be a positive distance"):
        vrr.render(image, depth, eye, fov_deg=1.0, focus_m=-1.5)
    for bad in (math.inf, 0.0, math.nan):
        with pytest.raises(ValueError, match="pupil_diameter_mm"):
            vrr.Eye(jnp.zeros(6), pupil_diameter_mm=bad)
        with pytest.raises(ValueError, match="wavelength_nm"):
            vrr.Eye(jnp.zeros(6), wavelength_nm=bad)
    with pytest.raises(ValueError, match="oversample"):
        vrr.psf_stack(eye, [0.0], pixel_arcmin=1.0, size=21, method="wave", oversample=0)
    with pytest.raises(ValueError, match="spectral_weights"):
        vrr.psf_stack(eye, [0.0], pixel_arcmin=1.0, size=21, method="wave", wavelengths_nm=[450, 650],
                      spectral_weights=[1.0, math.nan])
    with pytest.raises(ValueError, match="max_layers"):
        vrr.render(image, depth, eye, fov_deg=1.0, max_layers=0)
    for pupil in (0.0, -1.0, math.nan):  # found by the fuzz study: a ZeroDivisionError in the layer spacing
        with pytest.raises(ValueError, match="pupil_diameter_mm"):
            vrr.render(image, depth, eye, fov_deg=1.0, pupil_diameter_mm=pupil)


def test_gradients_through_histogram_psfs_are_refused_not_zero():
    image, depth = room(shape=(16, 20), fov_deg=1.0).flatten()
    eye = vrr.preset("astigmatism")

    def loss(z, method):
        return jnp.sum(vrr.render(image, depth, eye.with_zernike(z), fov_deg=1.0, focus_m=1.5, psf_method=method,
                                  psf_size=15, n_rays=2000, key=KEY, on_clip="ignore"))

    with pytest.raises(ValueError, match="not differentiable"):
        jax.grad(loss)(eye.zernike_um, "histogram")
    assert float(jnp.abs(jax.grad(loss)(eye.zernike_um, "splat")).max()) > 0
    assert np.all(np.isfinite(np.asarray(loss(eye.zernike_um, "histogram"))))  # the forward render is fine


def test_prior_covariances_are_checked():
    from vrr_jax.posterior import GaussianPrior

    with pytest.raises(ValueError, match="not positive definite"):
        GaussianPrior(np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="not symmetric"):
        GaussianPrior(np.zeros(2), np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="must be 3 x 3"):
        GaussianPrior(np.zeros(3), np.eye(2))
    with pytest.raises(ValueError, match="finite"):
        GaussianPrior(np.zeros(2), np.array([[1.0, 0.0], [0.0, np.nan]]))


def test_high_order_ray_gradients_need_float64(x64):
    from vrr_jax import zernike as zk

    c = np.zeros(zk.n_modes(20))
    c[-5] = 0.01
    with jax.enable_x64(False):
        with pytest.raises(ValueError, match="too high for float32"):
            zk.wavefront_gradient_fn(jnp.asarray(c, jnp.float32), 3.0)
    x = jnp.linspace(-2.0, 2.0, 7)
    gx, _ = zk.wavefront_gradient_fn(jnp.asarray(c), 3.0)(x, 0.5 * x)  # float64: fine, and right
    rx, _ = zk.slopes_mrad(jnp.asarray(c), x, 0.5 * x, 3.0)
    np.testing.assert_allclose(np.asarray(gx), np.asarray(rx), rtol=1e-8, atol=1e-12)


def test_auto_tolerance_is_relative_to_the_contrast():
    from vrr_jax.auto import choose_settings

    image, depth = room(shape=(48, 64), fov_deg=64 * 2.0 / 60).flatten()
    common = dict(fov_deg=64 * 2.0 / 60, width_px=64, focus_m=1.5, tolerance=0.01, psf_method="histogram", key=KEY)
    bright = choose_settings(vrr.preset("lasik-post"), depth, image=image, **common)
    dim = choose_settings(vrr.preset("lasik-post"), depth, image=0.1 * image, **common)
    assert bright.n_rays == dim.n_rays and bright.layer_spacing_D == pytest.approx(dim.layer_spacing_D, rel=1e-12)
    assert bright.predicted_error["total"] == pytest.approx(dim.predicted_error["total"], rel=1e-6)
    assert bright.predicted_error["total"] <= 0.01


def test_layers_never_lie_beyond_the_scene():
    from vrr_jax.layers import plan_layers

    for spacing in (0.01, 0.3, 0.5, 2.0, 10.0):
        v = np.array([0.2, 0.5, 0.65])
        plan = plan_layers(v, spacing_D=spacing, max_layers=100)
        assert plan.vergence_D[0] == pytest.approx(0.2) and plan.vergence_D[-1] == pytest.approx(0.65)
        assert plan.spacing_D <= spacing + 1e-12
