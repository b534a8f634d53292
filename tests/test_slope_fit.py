"""Least-squares Zernike fit to slopes: exact recovery, optimistix vs lstsq, weights, bad input."""

import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax import zernike as zk
from vrr_jax.slope_fit import slope_design_matrix


def lattice(pupil_diameter_mm=6.0, pitch_mm=0.4):
    la = vrr.LensletArray(pitch_mm=pitch_mm)
    x, y = la.centres_mm()
    keep = la.fully_inside(x, y, pupil_diameter_mm)
    return x[keep], y[keep]


def averaged_slopes(c, x, y, radius, pitch, n=24):
    """Brute-force lenslet-averaged gradient: an n x n midpoint average over each lenslet square."""
    o = ((np.arange(n) + 0.5) / n - 0.5) * pitch
    ox, oy = np.meshgrid(o, o)
    sx, sy = zk.slopes_mrad(c, x[:, None] + ox.ravel(), y[:, None] + oy.ravel(), radius)
    return np.asarray(sx).mean(1), np.asarray(sy).mean(1)


@pytest.fixture
def truth():
    rng = np.random.default_rng(0)
    c = np.zeros(zk.n_modes(6))
    c[1:] = rng.normal(0, 0.2, c.size - 1)
    return c


def test_exact_recovery_from_noise_free_slopes(x64, truth):
    x, y = lattice()
    assert 100 <= x.size <= 200
    sx, sy = zk.slopes_mrad(truth, x, y, 3.0)
    fit = vrr.fit_slopes(x, y, sx, sy, pupil_diameter_mm=6.0, n_max=6)
    assert fit.converged
    assert np.max(np.abs(np.asarray(fit.eye.zernike_um) - truth)[1:]) <= 1e-6
    assert float(fit.eye.zernike_um[0]) == 0.0  # piston unobservable, stays 0
    assert fit.residual_rms_mrad < 1e-9
    assert 1 < fit.condition_number < 100


def test_lenslet_averaged_design_is_exact_against_brute_force_average(x64, truth):
    x, y = lattice()
    sx, sy = averaged_slopes(truth, x, y, 3.0, 0.4)
    fit = vrr.fit_slopes(x, y, sx, sy, pupil_diameter_mm=6.0, n_max=6, lenslet_pitch_mm=0.4)
    # The midpoint average is O(h²)-accurate; the Gauss design is exact: agreement to ~1e-5 µm.
    assert np.max(np.abs(np.asarray(fit.eye.zernike_um) - truth)[1:]) < 1e-4
    point = vrr.fit_slopes(x, y, sx, sy, pupil_diameter_mm=6.0, n_max=6)  # ignoring the averaging
    assert np.max(np.abs(np.asarray(point.eye.zernike_um) - truth)[1:]) > 1e-3


def test_optimistix_solution_agrees_with_direct_lstsq(x64, truth):
    x, y = lattice()
    rng = np.random.default_rng(1)
    sx, sy = zk.slopes_mrad(truth, x, y, 3.0)
    sx = np.asarray(sx) + rng.normal(0, 0.02, x.size)
    sy = np.asarray(sy) + rng.normal(0, 0.02, x.size)
    w = rng.uniform(0.5, 2.0, x.size)
    fit = vrr.fit_slopes(x, y, sx, sy, pupil_diameter_mm=6.0, n_max=6, weights=w)
    G = np.asarray(slope_design_matrix(x, y, pupil_radius_mm=3.0, n_max=6))
    rw = np.sqrt(np.concatenate([w, w]))
    direct = np.linalg.lstsq(G * rw[:, None], np.concatenate([sx, sy]) * rw, rcond=None)[0]
    np.testing.assert_allclose(np.asarray(fit.eye.zernike_um)[1:], direct, atol=1e-10)
    unweighted = vrr.fit_slopes(x, y, sx, sy, pupil_diameter_mm=6.0, n_max=6)
    assert np.max(np.abs(np.asarray(unweighted.eye.zernike_um)[1:] - direct)) > 1e-5  # weights matter
    # The reported standard errors match the scatter of the estimate (noise 0.02 mrad).
    assert np.all(fit.standard_error_um[1:] > 0) and np.all(fit.standard_error_um[1:] < 0.05)


def test_float32_default_recovers_to_single_precision(truth):
    x, y = lattice()
    sx, sy = zk.slopes_mrad(truth, x, y, 3.0)
    fit = vrr.fit_slopes(x, y, sx, sy, pupil_diameter_mm=6.0, n_max=6)
    assert fit.eye.zernike_um.dtype == np.float32
    assert np.max(np.abs(np.asarray(fit.eye.zernike_um) - truth)[1:]) < 1e-4


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d.update(sx=np.where(np.arange(d["x"].size) == 3, np.nan, d["sx"])), "slope_x_mrad has NaN"),
        (lambda d: d.update(x=d["x"][:0], y=d["y"][:0], sx=d["sx"][:0], sy=d["sy"][:0]), "no lenslets"),
        (lambda d: d.update(x=d["x"] * 1.5), "outside the 6 mm pupil"),
        (lambda d: d.update(x=d["x"] * 0.4, y=d["y"] * 0.4), "pupil mismatch"),
        (lambda d: d.update(x=d["x"][:10], y=d["y"][:10], sx=d["sx"][:10], sy=d["sy"][:10]), "outnumber|modes"),
        (lambda d: d.update(y=0.0 * d["y"]), "ill-conditioned"),
        (lambda d: d.update(sy=d["sy"][:-1]), "equal length"),
    ],
)
def test_bad_inputs_raise_clear_errors(mutate, match):
    x, y = lattice()
    c = np.zeros(28)
    c[4] = 0.3
    sx, sy = map(np.asarray, zk.slopes_mrad(c, x, y, 3.0))
    d = {"x": x, "y": y, "sx": sx, "sy": sy}
    mutate(d)
    with pytest.raises(ValueError, match=match):
        vrr.fit_slopes(d["x"], d["y"], d["sx"], d["sy"], pupil_diameter_mm=6.0, n_max=6)


def test_too_high_order_for_a_sparse_lattice_is_refused():
    x, y = lattice(pitch_mm=1.0)  # a coarse lattice: ~20 lenslets
    assert x.size < 30
    sx = sy = np.zeros(x.size)
    vrr.fit_slopes(x, y, sx, sy, pupil_diameter_mm=6.0, n_max=3)  # fine
    with pytest.raises(ValueError, match="modes|ill-conditioned"):
        vrr.fit_slopes(x, y, sx, sy, pupil_diameter_mm=6.0, n_max=8)
