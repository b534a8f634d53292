"""Lenslet layouts and real sensor frames: cell quadrature, reading a layout from a reference, hexagonal
frames, dark frames and haze, centroid noise, a normalisation pupil beyond the lenslets, frame files, and
the real hexagonal frame of ../shared/data/shwfs-mshwfs (read from there, never copied)."""

import math
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax import io
from vrr_jax.lenslet_lattice import aperture_vertices, detect_layout, lattice_sites, polygon_quadrature
from vrr_jax.shack_hartmann import LensletArray, flat_reference, simulate_spots, slopes_from_spots
from vrr_jax.slope_fit import slope_design_matrix
from vrr_jax.zernike import basis_grad

HEX = LensletArray(layout="hex")  # 0.4 mm pitch, f = 24 mm, 10 µm pixels, 720 px sensor
GEOMETRY = dict(pixel_size_um=10.0, focal_length_mm=24.0, pupil_diameter_mm=6.0)
MSHWFS = Path(__file__).resolve().parents[2] / "shared" / "data" / "shwfs-mshwfs"


def rms_error_um(eye, truth) -> float:
    a, b = np.asarray(eye.zernike_um), np.asarray(truth.zernike_um)
    n = max(a.size, b.size)
    a, b = np.pad(a, (0, n - a.size)), np.pad(b, (0, n - b.size))
    return float(np.sqrt(np.mean((a[3:] - b[3:]) ** 2)))


@pytest.fixture(scope="module")
def hex_reference():
    return np.asarray(flat_reference(HEX))


def test_cell_quadrature_has_the_analytic_moments():
    # square of side p: <x²> = p²/12, <x⁴> = p⁴/80, <x²y²> = p⁴/144
    p = 0.4
    nodes, w = polygon_quadrature(aperture_vertices("square", p), 3)
    x, y = nodes.T
    assert np.sum(w * x**2) == pytest.approx(p**2 / 12, rel=1e-12)
    assert np.sum(w * x**4) == pytest.approx(p**4 / 80, rel=1e-12)
    assert np.sum(w * x**2 * y**2) == pytest.approx(p**4 / 144, rel=1e-12)
    # regular hexagon of circumradius a: <x²> = <y²> = 5a²/24, and odd moments vanish
    a = p / math.sqrt(3)
    nodes, w = polygon_quadrature(aperture_vertices("hex", p, 13.0), 3)
    x, y = nodes.T
    assert np.sum(w * x**2) == pytest.approx(5 * a**2 / 24, rel=1e-12)
    assert np.sum(w * y**2) == pytest.approx(5 * a**2 / 24, rel=1e-12)
    assert abs(np.sum(w * x**3)) < 1e-15 and abs(np.sum(w * x * y)) < 1e-15


def test_hexagonal_cell_average_of_the_gradient_matches_brute_force():
    """The design matrix's cell average against a 600² point average over the hexagon (n_max = 6)."""
    radius, p = 3.0, 0.4
    centre = np.array([[1.1, -0.7]])
    verts = aperture_vertices("hex", p)
    design = np.asarray(slope_design_matrix(centre[:, 0], centre[:, 1], pupil_radius_mm=radius, n_max=6,
                                            lenslet_aperture_mm=verts))
    g = ((np.arange(600) + 0.5) / 600 - 0.5) * 2 * p / math.sqrt(3)  # the circumscribed square of the hexagon
    xx, yy = np.meshgrid(g, g)
    inside = np.ones(xx.shape, bool)
    for a, b in zip(verts, np.roll(verts, -1, axis=0)):
        inside &= (b[0] - a[0]) * (yy - a[1]) - (b[1] - a[1]) * (xx - a[0]) >= 0
    gx, gy = (np.asarray(v) for v in basis_grad((centre[0, 0] + xx[inside]) / radius,
                                                (centre[0, 1] + yy[inside]) / radius, 6))
    brute = np.concatenate([gx.mean(axis=0)[1:], gy.mean(axis=0)[1:]]) / radius
    np.testing.assert_allclose(design.ravel(), brute, atol=2e-4 * np.abs(brute).max())
    centre_only = np.asarray(slope_design_matrix(centre[:, 0], centre[:, 1], pupil_radius_mm=radius, n_max=6))
    assert np.abs(centre_only.ravel() - brute).max() > 10 * np.abs(design.ravel() - brute).max()


@pytest.mark.parametrize("kind", ["hex", "square"])
def test_layout_is_read_from_the_spots(kind):
    rng = np.random.default_rng(3)
    sites = lattice_sites(kind, 0.3, 7.0, (0.02, -0.01), 1.9)
    interior = int(np.argmin(np.hypot(*(sites - [0.6, 0.3]).T)))
    spots = np.delete(sites, interior, axis=0) + rng.normal(0, 0.003, (sites.shape[0] - 1, 2))
    layout = detect_layout(spots)
    assert layout.kind == kind
    assert layout.pitch_mm == pytest.approx(0.3, rel=0.005)
    assert layout.angle_deg == pytest.approx(7.0, abs=0.3)
    assert layout.missing_mm.shape == (1, 2)
    np.testing.assert_allclose(layout.missing_mm[0], sites[interior], atol=0.01)
    with pytest.raises(ValueError, match="µm apart but lenslet_pitch_mm=0.4"):
        detect_layout(spots, pitch_mm=0.4)
    other = "square" if kind == "hex" else "hex"
    with pytest.raises(ValueError, match=f"do not lie on a {other} lattice"):
        detect_layout(spots, layout=other)
    assert detect_layout(rng.uniform(-2, 2, (120, 2))).kind == "irregular"


def test_hexagonal_frame_recovery(hex_reference):
    """A simulated hexagonal frame at the default noise (5000 photons per spot, 3 e read noise): the layout
    is read from the reference and the eye recovered within 0.005 µm RMS (j >= 3)."""
    truth = vrr.preset("lasik-post")
    img = simulate_spots(truth, HEX, key=jax.random.key(2), read_noise_e=3.0)
    m = slopes_from_spots(img, hex_reference, reference_frames=math.inf, **GEOMETRY)
    assert m.layout.kind == "hex" and m.layout.pitch_mm == pytest.approx(0.4, rel=1e-3)
    x, y = HEX.centres_mm()
    assert m.n_lenslets == int(HEX.fully_inside(x, y, 6.0).sum()) and not m.excluded
    fit = m.fit(6)
    assert rms_error_um(fit.eye, truth) <= 0.005
    # the square-cell model of the old code misreads the hexagonal cells: the hexagon's own is better
    square = vrr.fit_slopes(m.x_mm, m.y_mm, m.slope_x_mrad, m.slope_y_mrad, pupil_diameter_mm=6.0, n_max=6,
                            lenslet_pitch_mm=0.4)
    assert rms_error_um(square.eye, truth) > rms_error_um(fit.eye, truth)


def test_centroid_noise_predicts_the_coefficient_scatter():
    """``covariance_um2`` from the centroid noise against the scatter of 10 noisy frames of one eye (a 4 mm
    hexagonal sensor, 3.6 mm pupil)."""
    small = LensletArray(layout="hex", sensor_pixels=400)
    reference = np.asarray(flat_reference(small))
    truth = vrr.preset("keratoconus").with_pupil(3.6)
    mean = np.asarray(simulate_spots(truth, small, photons_per_spot=2000.0))
    rng = np.random.default_rng(0)
    coefs, predicted = [], []
    for _ in range(10):
        img = rng.poisson(mean) + rng.normal(0.0, 3.0, mean.shape)
        fit = slopes_from_spots(img, reference, reference_frames=math.inf, **{**GEOMETRY, "pupil_diameter_mm": 3.6}
                                ).fit(4)
        coefs.append(np.asarray(fit.eye.zernike_um))
        predicted.append(np.diag(fit.covariance_um2))
    empirical = np.var(np.array(coefs), axis=0, ddof=1)[1:]
    ratio = np.mean(empirical / np.mean(predicted, axis=0)[1:])  # 14 modes × 9 dof: ±13% at 1σ
    assert 0.6 < ratio < 1.5
    assert 0.5 < fit.reduced_chi2 < 2.0


def test_dim_hazy_frame_with_a_dark_frame(hex_reference):
    """1500 photons per spot, half as much again scattered into a haze, a striped dark level: every lenslet
    kept and the eye within 0.005 µm."""
    truth = vrr.preset("lasik-post")
    rng = np.random.default_rng(1)
    dark_level = 20.0 + 10.0 * ((np.arange(720)[:, None] // 7) % 2) * np.ones((1, 720))
    mean = np.asarray(simulate_spots(truth, HEX, photons_per_spot=1500.0, scatter_fraction=0.5,
                                     scatter_width_mm=1.5))
    img = rng.poisson(mean + dark_level) + rng.normal(0.0, 3.0, mean.shape)
    dark = rng.poisson(dark_level) + rng.normal(0.0, 3.0, mean.shape)
    m = slopes_from_spots(img, hex_reference + dark_level, dark_image=dark, reference_dark_image=dark_level,
                          reference_frames=math.inf, **GEOMETRY)
    assert not m.excluded
    assert rms_error_um(m.fit(6).eye, truth) <= 0.005


def test_masked_lenslet_is_reported_and_left_out(hex_reference):
    truth = vrr.preset("lasik-post")
    img = np.array(simulate_spots(truth, HEX, key=jax.random.key(4), read_noise_e=3.0))
    ref = hex_reference.copy()
    x, y = HEX.centres_mm()
    k = int(np.argmin(np.hypot(x - 0.8, y - 0.7)))
    col, row = int(round(x[k] / 0.01 + 359.5)), int(round(359.5 - y[k] / 0.01))
    for frame in (img, ref):  # an opaque mask over that lenslet
        frame[row - 15:row + 16, col - 15:col + 16] = 0.0
    m = slopes_from_spots(img, ref, reference_frames=math.inf, **GEOMETRY)
    assert m.layout.missing_mm.shape == (1, 2)
    np.testing.assert_allclose(m.layout.missing_mm[0], [x[k], y[k]], atol=0.01)
    assert "1 lattice sites without a spot" in m.report()
    assert m.n_lenslets == int(HEX.fully_inside(x, y, 6.0).sum()) - 1
    assert rms_error_um(m.fit(6).eye, truth) <= 0.005


def test_normalisation_pupil_beyond_the_lenslets():
    """Lenslets lit over 5 mm, coefficients normalised over 6 mm: said (warning, report, eye notes), and the
    5 mm part of the answer is the eye."""
    truth = vrr.preset("lasik-post").with_pupil(5.0)
    ref = simulate_spots(vrr.preset("aberration-free"), HEX, illuminated_diameter_mm=5.0)
    img = simulate_spots(truth, HEX, key=jax.random.key(5), read_noise_e=3.0)
    with pytest.warns(UserWarning, match="normalisation pupil \\(6 mm\\) is larger than the lenslets cover"):
        m = slopes_from_spots(img, ref, reference_frames=math.inf, **GEOMETRY)
    assert "normalised over a pupil larger than was measured" in m.report()
    fit = m.fit(6)
    assert "normalised over 6 mm" in fit.eye.notes
    assert rms_error_um(fit.eye.with_pupil(5.0), truth) <= 0.005


def test_frames_from_files(tmp_path):
    import scipy.io
    import tifffile
    from PIL import Image

    frame = np.arange(12 * 10, dtype=np.uint16).reshape(12, 10) * 500
    scipy.io.savemat(tmp_path / "one.mat", {"img": frame.astype(np.float64) / 65535})
    scipy.io.savemat(tmp_path / "two.mat", {"img": frame, "bg": frame})
    np.testing.assert_allclose(io.read_sensor_image(tmp_path / "one.mat"), frame / 65535)
    np.testing.assert_array_equal(io.read_sensor_image(f"{tmp_path / 'two.mat'}:bg"), frame)
    with pytest.raises(ValueError, match="2 2-D numeric variables \\(\\['bg', 'img'\\]\\); name one"):
        io.read_sensor_image(tmp_path / "two.mat")
    with pytest.raises(ValueError, match="no variable 'dark'"):
        io.read_sensor_image(tmp_path / "two.mat", "dark")
    tifffile.imwrite(tmp_path / "f16.tif", frame)
    np.testing.assert_array_equal(io.read_sensor_image(tmp_path / "f16.tif"), frame)  # counts, not sRGB-decoded
    Image.fromarray((frame // 256).astype(np.uint8)).save(tmp_path / "f8.png")
    np.testing.assert_array_equal(io.read_sensor_image(tmp_path / "f8.png"), frame // 256)
    np.save(tmp_path / "f.npy", frame.astype(np.float32))
    np.testing.assert_array_equal(io.read_sensor_image(tmp_path / "f.npy"), frame)
    with pytest.raises(ValueError, match="only for .mat files"):
        io.read_sensor_image(tmp_path / "f.npy", "img")


@pytest.mark.skipif(not MSHWFS.is_dir(), reason="../shared/data/shwfs-mshwfs not present")
def test_real_hexagonal_frame():
    """The mshwfs frames: 127 hexagonal lenslets, 300 µm pitch, f = 18 mm, 7.4 µm pixels, normalised over the
    toolbox's 2 mm radius about the middle of the lit array."""
    frames = {name: io.read_sensor_image(MSHWFS / f"{name}.mat") for name in ("img", "sh_flat", "sh_flat_bg")}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to warn about on this frame
        m = slopes_from_spots(frames["img"], frames["sh_flat"], dark_image=frames["sh_flat_bg"], pixel_size_um=7.4,
                              lenslet_pitch_mm=0.3, focal_length_mm=18.0, pupil_diameter_mm=4.0,
                              pupil_centre="reference", electrons_per_count=65535.0)
    assert m.layout.kind == "hex" and m.layout.n_spots == 127 and not len(m.layout.missing_mm)
    assert m.layout.pitch_mm == pytest.approx(0.3, rel=0.01)
    assert m.n_lenslets == 127 and not m.excluded
    fit = m.fit(5, wavelength_nm=632.8)
    assert fit.condition_number < 10
    assert fit.residual_rms_mrad < 0.1  # 0.070 mrad measured: 1.25 µm of spot motion (BENCHMARKS)
    with pytest.raises(ValueError, match="do not lie on a square lattice"):
        slopes_from_spots(frames["img"], frames["sh_flat"], pixel_size_um=7.4, focal_length_mm=18.0,
                          pupil_diameter_mm=4.0, lenslet_layout="square")


def test_command_line_and_config_take_lab_frames(tmp_path, capsys):
    """`vrr fit-slopes --spots --reference --dark` on hexagonal .mat frames (FILE.mat:VARIABLE); a pitch the
    reference contradicts is a one-line error (exit 2) with nothing written; the config's eye.aberrometer
    section measures the run's eye the same way and names its bad keys."""
    import scipy.io

    from vrr_jax.cli import main
    from vrr_jax.config import ConfigError, load_config
    from vrr_jax.runner import run_config

    lenslets = LensletArray(layout="hex", sensor_pixels=400)  # 4 mm of sensor
    truth = vrr.preset("lasik-post").with_pupil(3.6)
    dark = np.full((400, 400), 20.0)
    spots = np.asarray(simulate_spots(truth, lenslets, key=jax.random.key(6), read_noise_e=3.0)) + dark
    scipy.io.savemat(tmp_path / "frames.mat", {"img": spots, "flat": np.asarray(flat_reference(lenslets)) + dark,
                                               "bg": dark})
    frames = [f"{tmp_path / 'frames.mat'}:{name}" for name in ("img", "flat", "bg")]
    common = ["fit-slopes", "--spots", frames[0], "--reference", frames[1], "--dark", frames[2],
              "--pixel-size-um", "10", "--focal-length-mm", "24", "--pupil-diameter-mm", "3.6", "--n-max", "4",
              "--reference-frames", "inf"]
    assert main(common + ["--lenslet-layout", "hex", "-o", str(tmp_path / "eye.json")]) == 0
    err = capsys.readouterr().err
    assert "hexagonal lenslet layout" in err and "chi2/dof" in err
    assert rms_error_um(vrr.Eye.load(tmp_path / "eye.json"), truth) < 0.005
    assert main(common + ["--lenslet-pitch-mm", "0.3", "-o", str(tmp_path / "bad.json")]) == 2
    assert "lenslet_pitch_mm=0.3" in capsys.readouterr().err and not (tmp_path / "bad.json").exists()

    section = {"spots": frames[0], "reference": frames[1], "dark": frames[2], "pixel_size_um": 10.0,
               "focal_length_mm": 24.0, "pupil_diameter_mm": 3.6, "n_max": 4, "reference_frames": math.inf}
    with pytest.raises(ConfigError, match="eye.aberrometer.pupil_centre"):
        load_config({"eye": {"aberrometer": {**section, "pupil_centre": "middle"}}})
    with pytest.raises(ConfigError, match="eye.aberrometer.focal_length_mm: expected given"):
        load_config({"eye": {"aberrometer": {k: v for k, v in section.items() if k != "focal_length_mm"}}})
    cfg = load_config({"name": "lab", "output_dir": str(tmp_path / "runs"), "eye": {"aberrometer": section},
                       "scene": {"name": "eye-chart", "downsample": 8}, "optics": {"n_rays": 20000}})
    root = run_config(cfg)
    assert rms_error_um(vrr.Eye.load(root / "eye.json"), truth) < 0.005


def test_irregular_layout_is_said_and_modelled_at_the_centres():
    """Spots on no lattice (a random layout, as of a custom array): warned, fitted with the gradient at each
    spot, and a tilt comes back."""
    rng = np.random.default_rng(8)
    n, pixel_mm = 400, 0.01
    sites = []
    while len(sites) < 30:  # random points at least 0.35 mm apart inside 3.2 mm
        p = rng.uniform(-1.6, 1.6, 2)
        if np.hypot(*p) < 1.6 and all(np.hypot(*(p - q)) > 0.35 for q in sites):
            sites.append(p)
    sites = np.array(sites)
    yy, xx = np.mgrid[0:n, 0:n]

    def frame(shift_px):
        img = np.zeros((n, n))
        for x, y in sites:
            col, row = x / pixel_mm + 0.5 * (n - 1) + shift_px[0], 0.5 * (n - 1) - y / pixel_mm + shift_px[1]
            img += 1000.0 * np.exp(-0.5 * ((xx - col) ** 2 + (yy - row) ** 2) / 2.5**2)
        return img

    # 0.24 px to the right: slope_x = 0.24 px × 10 µm / 24 mm = 0.1 mrad, a tilt c2 = 0.1 × R / 2 µm
    with pytest.warns(UserWarning, match="irregular layout"):
        m = slopes_from_spots(frame((0.24, 0.0)), frame((0.0, 0.0)), pixel_size_um=10.0, focal_length_mm=24.0,
                              pupil_diameter_mm=3.6, reference_frames=math.inf)
    assert m.layout.kind == "irregular" and m.lenslet_aperture_mm is None
    np.testing.assert_allclose(m.slope_x_mrad, 0.1, atol=0.006)  # sampled Gaussian spots: a few % of pixel locking
    fit = m.fit(2)
    assert float(fit.eye.zernike_um[2]) == pytest.approx(0.1 * 1.8 / 2, abs=0.003)  # x tilt Z(1,1): slope 2 c / R
