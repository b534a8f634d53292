"""Clinical conversions (Thibos et al. 2004) and the Eye pytree: files, presets, pupils, mirroring."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax import clinical
from vrr_jax import zernike as zk


def zernike_of_quadratic_wavefront(power_matrix_D, radius_mm):
    """Project W = -½ xᵀ P x (µm, x in mm, P in D) onto Zernikes by an exact quadrature."""
    x, y, w = zk.disc_quadrature(2)
    X, Y = x * radius_mm, y * radius_mm
    W = -0.5 * (power_matrix_D[0, 0] * X * X + 2 * power_matrix_D[0, 1] * X * Y + power_matrix_D[1, 1] * Y * Y)
    z = np.asarray(zk._evaluate(x, y, 2, False, np))
    return (z * w[:, None]).T @ W / np.pi


@pytest.mark.parametrize("sphere, cyl, axis", [(-2.0, -1.0, 90.0), (1.5, -0.75, 30.0), (-0.5, -2.25, 165.0)])
def test_refraction_of_a_textbook_spherocylinder(sphere, cyl, axis):
    # Power matrix of S / C x α (Harris 1988 / Keating):
    #   P_xx = S + C sin²α, P_yy = S + C cos²α, P_xy = -C sinα cosα.
    a = math.radians(axis)
    P = np.array([[sphere + cyl * math.sin(a) ** 2, -cyl * math.sin(a) * math.cos(a)],
                  [-cyl * math.sin(a) * math.cos(a), sphere + cyl * math.cos(a) ** 2]])
    c = zernike_of_quadratic_wavefront(P, radius_mm=2.5)
    r = clinical.refraction(c, pupil_diameter_mm=5.0)
    assert r.sphere == pytest.approx(sphere, abs=1e-9)
    assert r.cylinder == pytest.approx(cyl, abs=1e-9)
    assert r.axis_deg == pytest.approx(axis % 180, abs=1e-7)
    assert r.M == pytest.approx(sphere + cyl / 2, abs=1e-9)
    np.testing.assert_allclose(clinical.zernike_from_sphero_cylinder(sphere, cyl, axis, 5.0)[1:], c[1:], atol=1e-12)


def test_power_vector_formulas_on_indiana_mean_eye():
    # Thibos et al. 2002 mean 6 mm eye: c20 = +0.335, c22 = -0.170 µm -> M = -0.26 D, J0 = +0.09 D.
    c = np.zeros(6)
    c[4], c[5] = 0.33497520094037037, -0.16995960668651786
    r = clinical.refraction(c, 6.0)
    assert r.M == pytest.approx(-4 * math.sqrt(3) * c[4] / 9) and round(r.M, 2) == -0.26
    assert r.J0 == pytest.approx(-2 * math.sqrt(6) * c[5] / 9) and round(r.J0, 2) == 0.09
    assert r.J45 == 0.0


def test_rms_groups():
    c = np.zeros(15)
    c[1], c[4], c[5], c[7], c[12] = 5.0, 0.3, 0.4, 0.6, 0.8
    r = clinical.rms(c)
    assert r.lower_order_um == pytest.approx(0.5)
    assert r.higher_order_um == pytest.approx(1.0)
    assert r.total_um == pytest.approx(math.sqrt(0.25 + 1.0))  # tilt excluded


def test_presets_have_the_documented_refraction():
    assert vrr.preset("myopia-3D").refraction().M == pytest.approx(-3.0, abs=1e-6)
    ast = vrr.preset("astigmatism").refraction()
    assert (ast.sphere, ast.cylinder, ast.J0) == pytest.approx((0.0, -1.5, 0.75), abs=1e-6)
    kc = vrr.preset("keratoconus")
    assert kc.rms().higher_order_um > 1.0 and float(kc.zernike_um[7]) < -1.0  # dominant vertical coma
    pre, post = vrr.preset("lasik-pre"), vrr.preset("lasik-post")
    assert post.rms().higher_order_um > 3 * pre.rms().higher_order_um
    assert abs(post.refraction().M) < 0.5 < abs(pre.refraction().M)
    assert vrr.preset("aberration-free").rms().total_um == 0.0
    with pytest.raises(ValueError, match="unknown eye preset"):
        vrr.preset("cyclops")


def test_eye_json_roundtrip_and_errors(tmp_path):
    eye = vrr.Eye(jnp.asarray([0, 0, 0, 0.1, 0.5, -0.2, 0.05, -0.3]), 5.0, 600.0, "p17", "OD", "test")
    path = eye.save(tmp_path / "eye.json")
    back = vrr.Eye.load(path)
    np.testing.assert_allclose(back.zernike_um, eye.zernike_um)
    assert (back.pupil_diameter_mm, back.wavelength_nm, back.id, back.eye, back.notes) == (5.0, 600.0, "p17", "OD", "test")
    assert json.loads(path.read_text())["format"] == "vrr_jax.eye/1"

    (tmp_path / "bad.json").write_text(json.dumps({"zernike_um": [0, 1]}))
    with pytest.raises(ValueError, match="pupil_diameter_mm"):
        vrr.Eye.load(tmp_path / "bad.json")
    (tmp_path / "nan.json").write_text('{"zernike_um": [0, NaN], "pupil_diameter_mm": 6}')
    with pytest.raises(ValueError, match="non-finite"):
        vrr.Eye.load(tmp_path / "nan.json")
    (tmp_path / "typo.json").write_text('{"zernike_um": [0], "pupil_diameter_mm": 6, "pupil_mm": 3}')
    with pytest.raises(ValueError, match="unknown keys"):
        vrr.Eye.load(tmp_path / "typo.json")
    with pytest.raises(ValueError, match="positive"):
        vrr.Eye(jnp.zeros(6), pupil_diameter_mm=-1.0)


def test_with_pupil_crops_and_refuses_extrapolation():
    eye = vrr.preset("lasik-post")
    small = eye.with_pupil(4.0)
    p = np.array([[0.3, -0.8], [1.2, 1.0], [-1.9, 0.1]])
    np.testing.assert_allclose(zk.wavefront_um(small.zernike_um, p[:, 0], p[:, 1], 2.0),
                               zk.wavefront_um(eye.zernike_um, p[:, 0], p[:, 1], 3.0), atol=1e-5)
    assert small.pupil_diameter_mm == 4.0
    with pytest.raises(ValueError, match="larger than the measured pupil"):
        eye.with_pupil(7.0)
    big = eye.with_pupil(7.0, allow_extrapolation=True)
    assert big.pupil_diameter_mm == 7.0


def test_mirroring_right_to_left_eye():
    od = vrr.Eye(jnp.asarray(np.linspace(0.1, 1.0, 15)), eye="OD")
    os_ = od.mirrored()
    assert os_.eye == "OS" and os_.mirrored().eye == "OD"
    x, y = np.array([0.5, -1.0, 2.0]), np.array([1.0, 0.3, -2.0])
    np.testing.assert_allclose(zk.wavefront_um(os_.zernike_um, x, y, 3.0),
                               zk.wavefront_um(od.zernike_um, -x, y, 3.0), rtol=1e-5)


def test_eye_is_a_pytree_with_only_the_coefficients_as_leaves():
    eye = vrr.preset("keratoconus")
    leaves = jax.tree_util.tree_leaves(eye)
    assert len(leaves) == 1 and leaves[0].shape == eye.zernike_um.shape
    g = jax.grad(lambda e: jnp.sum(e.zernike_um**2))(eye)
    np.testing.assert_allclose(g.zernike_um, 2 * eye.zernike_um)
    batched = jax.vmap(lambda c: eye.with_zernike(c).zernike_um.sum())(jnp.stack([eye.zernike_um] * 3))
    assert batched.shape == (3,)


def test_paraxial_refraction_is_the_wavefront_curvature_at_the_centre(x64):
    """Against finite differences of the wavefront itself: W ≈ a ρ² + b ρ² cos 2θ + c ρ² sin 2θ near the
    centre, M = −2a/r², J0 = −2b/r², J45 = −2c/r² (the second-order formulas when only n = 2 is present)."""
    from vrr_jax import zernike as zk
    from vrr_jax.clinical import paraxial_refraction, refraction

    rng = np.random.default_rng(4)
    z = rng.normal(0, 0.1, 28)  # up to n = 6
    r = 2.5
    h = 1e-2  # mm (float64: the ρ⁴ terms add ~(h/r)² ≈ 2e-5 relative)
    w = lambda x, y: float(np.asarray(zk.wavefront_um(z, np.array([x]), np.array([y]), r))[0])  # noqa: E731
    wxx = (w(h, 0) - 2 * w(0, 0) + w(-h, 0)) / h**2
    wyy = (w(0, h) - 2 * w(0, 0) + w(0, -h)) / h**2
    wxy = (w(h, h) - w(h, -h) - w(-h, h) + w(-h, -h)) / (4 * h**2)
    # ρ² = (x² + y²)/r²: a = r² (wxx + wyy)/4, b = r² (wxx − wyy)/4, c = r² wxy/2
    a, b, c = r * r * (wxx + wyy) / 4, r * r * (wxx - wyy) / 4, r * r * wxy / 2
    got = paraxial_refraction(z, 2 * r)
    assert got.M == pytest.approx(-2 * a / r**2, abs=1e-4)
    assert got.J0 == pytest.approx(-2 * b / r**2, abs=1e-4) and got.J45 == pytest.approx(-2 * c / r**2, abs=1e-4)
    second_order_only = np.zeros(28)
    second_order_only[3:6] = z[3:6]
    assert paraxial_refraction(second_order_only, 5.0) == pytest.approx(refraction(second_order_only, 5.0))
    sa = np.zeros(15)
    sa[12] = 0.4  # Z(4,0): M = 12√5 c/r² = +1.19 D more than the second-order terms at 6 mm
    assert paraxial_refraction(sa, 6.0).M == pytest.approx(12 * np.sqrt(5) * 0.4 / 9, rel=1e-9)
