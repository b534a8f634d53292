"""Shack–Hartmann: spot simulation, image axes, centroid bias, recovery from noisy spots, QC."""

import jax
import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax import zernike as zk
from vrr_jax.shack_hartmann import LensletArray, flat_reference, simulate_spots, slopes_from_spots

LENSLETS = LensletArray()  # 0.4 mm pitch, f = 24 mm, 10 µm pixels, 720 px sensor
GEOMETRY = dict(pixel_size_um=10.0, lenslet_pitch_mm=0.4, focal_length_mm=24.0, pupil_diameter_mm=6.0)


@pytest.fixture(scope="module")
def reference():
    return flat_reference(LENSLETS)


def tilt_eye(x_um, y_um):
    return vrr.Eye.from_coefficients({(1, 1): x_um, (1, -1): y_um})


def image_centroid(img):
    img = np.asarray(img, dtype=np.float64)
    r, c = np.indices(img.shape)
    return (img * r).sum() / img.sum(), (img * c).sum() / img.sum()


def test_image_axes_cols_are_plus_x_rows_are_minus_y(reference):
    r0, c0 = image_centroid(simulate_spots(vrr.preset("aberration-free"), LENSLETS))
    # W = 1 µm * Z(1,1) = 2x/R µm: slope 2/3 mrad -> 24 mm * 0.667 mrad = 16 µm = 1.6 px toward +x.
    r, c = image_centroid(simulate_spots(tilt_eye(1.0, 0.0), LENSLETS))
    assert c - c0 == pytest.approx(1.6, abs=0.05) and abs(r - r0) < 0.02
    r, c = image_centroid(simulate_spots(tilt_eye(0.0, 1.0), LENSLETS))  # +y tilt: spots move UP (lower row)
    assert r - r0 == pytest.approx(-1.6, abs=0.05) and abs(c - c0) < 0.02
    m = slopes_from_spots(simulate_spots(tilt_eye(0.0, 1.0), LENSLETS), reference, **GEOMETRY)
    assert np.median(m.slope_y_mrad) == pytest.approx(2 / 3, rel=0.01)
    assert np.max(m.y_mm) > 2.0 and np.argmax(m.y_mm) != np.argmin(m.y_mm)


@pytest.mark.parametrize("tilt_um", [1.0, 2.0, 4.0])
def test_windowed_centroid_removes_the_plain_cog_bias(reference, tilt_um):
    img = simulate_spots(tilt_eye(tilt_um, 0.4 * tilt_um), LENSLETS)
    true_x, true_y = 2 * tilt_um / 3.0, 2 * 0.4 * tilt_um / 3.0
    plain = slopes_from_spots(img, reference, method="cog", **GEOMETRY)
    ours = slopes_from_spots(img, reference, **GEOMETRY)
    plain_ratio = np.mean(plain.slope_x_mrad) / true_x
    ours_ratio = np.mean(ours.slope_x_mrad) / true_x
    assert plain_ratio < 0.975  # the full-window centre of gravity reads 3–5% low on these spots
    assert abs(ours_ratio - 1) < 0.006
    assert abs(np.mean(ours.slope_y_mrad) / true_y - 1) < 0.015


def test_recovery_from_noisy_spot_image(reference):
    truth = vrr.preset("lasik-post")
    img = simulate_spots(truth, LENSLETS, key=jax.random.key(7), photons_per_spot=2000.0, read_noise_e=3.0)
    again = simulate_spots(truth, LENSLETS, key=jax.random.key(7), photons_per_spot=2000.0, read_noise_e=3.0)
    np.testing.assert_array_equal(np.asarray(img), np.asarray(again))  # reproducible from the seed
    m = slopes_from_spots(img, reference, **GEOMETRY)
    assert m.n_lenslets == 145 and not m.excluded
    fit = m.fit(n_max=6)
    c_true = np.pad(np.asarray(truth.zernike_um), (0, zk.n_modes(6) - truth.zernike_um.size))
    err = np.asarray(fit.eye.zernike_um) - c_true
    assert np.sqrt(np.mean(err[3:15] ** 2)) < 0.01  # µm RMS over j = 3..14
    assert abs(fit.eye.refraction().M - truth.refraction().M) < 0.05
    assert fit.eye.pupil_diameter_mm == 6.0


def test_missing_spots_are_excluded_with_a_report(reference):
    img = np.array(simulate_spots(vrr.preset("lasik-post"), LENSLETS))
    img[250:330, 250:330] = 0.0  # an opacity (or eyelash) shadow over ~4 lenslets
    m = slopes_from_spots(img, reference, **GEOMETRY)
    assert 2 <= len(m.excluded) <= 9
    assert all("missing spot" in e.reason for e in m.excluded)
    assert "excluded" in m.report()
    with pytest.raises(ValueError, match="missing spot"):
        slopes_from_spots(img, reference, strict=True, **GEOMETRY)
    m.fit(n_max=6)  # the rest still fits


@pytest.fixture(scope="module")
def keratoconus_spots():
    return simulate_spots(vrr.preset("keratoconus"), LENSLETS, key=jax.random.key(3))  # photon + read noise


def test_spots_beyond_dynamic_range_are_sorted_and_measured(reference, keratoconus_spots):
    # ~10 mrad of coma at the edge > the 8.3 mrad range: 32 spots move more than half a pitch (up to 1.05).
    truth = np.pad(np.asarray(vrr.preset("keratoconus").zernike_um), (0, 30))
    m = slopes_from_spots(keratoconus_spots, reference, **GEOMETRY)
    assert m.sorted_spots and m.n_lenslets == 145 and not m.excluded
    fit = m.fit(n_max=5)
    err = np.asarray(fit.eye.zernike_um)[3:21] - truth[3:21]
    assert np.sqrt(np.mean(err**2)) <= 0.05  # j = 3..20 (measured: 0.0006 µm)


def test_without_sorting_out_of_range_spots_are_excluded_and_the_fit_warns(reference, keratoconus_spots):
    m = slopes_from_spots(keratoconus_spots, reference, spot_sorting="never", **GEOMETRY)
    assert any("out of window" in e.reason for e in m.excluded)
    with pytest.warns(UserWarning, match="dynamic range"):
        m.fit(n_max=6)


def test_beyond_what_sorting_can_unwrap_the_fit_is_flagged_and_the_cli_exits_3(reference, tmp_path, capsys):
    from vrr_jax.cli import EXIT_UNTRUSTWORTHY, main

    kc = vrr.preset("keratoconus")
    eye = kc.with_zernike(2.0 * kc.zernike_um)  # spots merge: 25 of 145 lenslets unassignable
    img = simulate_spots(eye, LENSLETS, key=jax.random.key(3))
    m = slopes_from_spots(img, reference, **GEOMETRY)
    with pytest.warns(UserWarning, match="do not trust this fit"):
        m.fit(n_max=5)
    np.save(tmp_path / "s.npy", img)
    np.save(tmp_path / "r.npy", reference)
    out = tmp_path / "eye.json"
    code = main(["fit-slopes", "--spots", str(tmp_path / "s.npy"), "--reference", str(tmp_path / "r.npy"),
                 "--pixel-size-um", "10", "--lenslet-pitch-mm", "0.4", "--focal-length-mm", "24",
                 "--pupil-diameter-mm", "6", "--n-max", "5", "-o", str(out)])
    assert code == EXIT_UNTRUSTWORTHY and "untrustworthy" in capsys.readouterr().err
    assert vrr.Eye.load(out).notes.startswith("UNTRUSTWORTHY")


def test_pupil_larger_than_measured_is_refused(reference):
    img = simulate_spots(vrr.preset("lasik-post"), LENSLETS)
    with pytest.raises(ValueError, match="illuminated\\) pupil is smaller"):
        slopes_from_spots(img, reference, **{**GEOMETRY, "pupil_diameter_mm": 7.0})


def test_bad_images_raise(reference):
    img = np.array(simulate_spots(vrr.preset("aberration-free"), LENSLETS))
    bad = img.copy()
    bad[10, 10] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        slopes_from_spots(bad, reference, **GEOMETRY)
    with pytest.raises(ValueError, match="differ in shape"):
        slopes_from_spots(img[:-2], reference, **GEOMETRY)
    with pytest.raises(ValueError, match="reference_image shows 0 spots"):
        slopes_from_spots(img, np.zeros_like(img), **GEOMETRY)
    # a pupil beyond what the spots light (6 mm here) is caught at the outermost reference lenslets, even when
    # it is larger than the sensor
    with pytest.raises(ValueError, match="illuminated\\) pupil is smaller"):
        slopes_from_spots(img, reference, **{**GEOMETRY, "pupil_diameter_mm": 9.0})


def test_merged_spots_are_excluded(reference):
    img = np.array(simulate_spots(vrr.preset("aberration-free"), LENSLETS))
    r0 = c0 = 359  # the lenslet on the axis: add a copy of its spot 9 px to the right (a double spot)
    img[r0 - 8:r0 + 9, c0 + 1:c0 + 18] += img[r0 - 8:r0 + 9, c0 - 8:c0 + 9]
    m = slopes_from_spots(img, reference, **GEOMETRY)
    assert len(m.excluded) >= 1
    assert any("merged" in e.reason for e in m.excluded)
    assert min(np.hypot(e.x_mm, e.y_mm) for e in m.excluded) < 0.3
