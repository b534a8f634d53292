"""Accommodation (vrr_jax.accommodation): far point, Hofstetter amplitude, lag, spectacle correction,
and what the renderer does with the focus it returns."""

import math

import jax
import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax.accommodation import corrected, focus_for, hofstetter_amplitude_D
from vrr_jax.clinical import zernike_from_sphero_cylinder
from vrr_jax.render import render


def myope(diopters=3.0):
    return vrr.Eye(np.pad(zernike_from_sphero_cylinder(-diopters, 0.0, 0.0, 5.0), (0, 9)), 5.0)


def test_hofstetter_amplitudes():
    assert [hofstetter_amplitude_D(20, w) for w in ("minimum", "average", "maximum")] == pytest.approx([10, 12.5, 17])
    assert hofstetter_amplitude_D(70) == 0.0
    with pytest.raises(ValueError, match="age_years"):
        hofstetter_amplitude_D(-1)


def test_far_point_amplitude_and_lag():
    eye = myope(3.0)
    at_far_point = focus_for(eye, 1 / 3, age_years=20)
    assert at_far_point.accommodation_D == pytest.approx(0.0, abs=1e-9) and at_far_point.limited_by is None
    assert at_far_point.far_point_m == pytest.approx(1 / 3)
    distant = focus_for(eye, math.inf, age_years=20)  # a myope cannot relax past the far point
    assert distant.accommodation_D == 0.0 and distant.limited_by == "far point"
    assert distant.residual_defocus_D == pytest.approx(-3.0) and math.isinf(distant.focus_m)
    emmetrope = vrr.preset("aberration-free")
    assert focus_for(emmetrope, 0.5, age_years=20).focus_m == pytest.approx(0.5)  # the plain 1/focus_m
    presbyope = focus_for(emmetrope, 0.4, age_years=55)  # amplitude 2.0 D < 2.5 D demand
    assert presbyope.accommodation_D == pytest.approx(2.0) and presbyope.limited_by == "amplitude"
    assert presbyope.near_point_m == pytest.approx(0.5)
    lagging = focus_for(emmetrope, 0.4, amplitude_D=8.0, lag_per_D=0.2)
    assert lagging.accommodation_D == pytest.approx(2.0) and lagging.residual_defocus_D == pytest.approx(0.5)
    hyperope = focus_for(myope(-2.0), math.inf, age_years=20)  # +2 D: accommodates 2 D for a distant object
    assert hyperope.accommodation_D == pytest.approx(2.0) and hyperope.far_point_m == pytest.approx(-0.5)
    unbounded = focus_for(emmetrope, 0.1)  # no age: only the far point limits the accommodation
    assert unbounded.accommodation_D == pytest.approx(10.0) and unbounded.limited_by is None
    assert "of" not in str(unbounded).split("(")[0]  # no amplitude to quote
    with pytest.raises(ValueError, match="amplitude_D"):
        focus_for(eye, 1.0, amplitude_D=-1.0)


def test_the_renderer_sees_what_the_eye_reaches():
    """A −3 D myope looking at a plane at its far point (relaxed) sees what an emmetrope focused on it
    sees; asked to look at a plane at 1 m it cannot relax further and sees it 2 D blurred — until its
    spectacles correct it, and then it sees what the emmetrope sees."""
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 1, (24, 24, 3))
    kw = dict(fov_deg=24 / 60, key=jax.random.key(1), n_rays=40_000, noise_tolerance=1.0, on_clip="ignore", psf_size=33)
    eye, free = myope(3.0), vrr.Eye(np.zeros(15), 5.0)
    for distance in (1 / 3, 1.0):
        depth = np.full((24, 24), distance)
        sharp = np.asarray(render(image, depth, free, focus_m=distance, **kw))
        seen = np.asarray(render(image, depth, eye, focus_m=focus_for(eye, distance, age_years=30).focus_m, **kw))
        if distance < 0.5:
            np.testing.assert_allclose(seen, sharp, atol=2e-3)
        else:
            assert np.std(seen[8:-8, 8:-8]) < 0.5 * np.std(sharp[8:-8, 8:-8])
            glasses = corrected(eye)
            with_glasses = np.asarray(render(image, depth, glasses, focus_m=focus_for(glasses, distance, age_years=30).focus_m,
                                             **kw))
            np.testing.assert_allclose(with_glasses, sharp, atol=2e-3)


def test_spectacles_remove_the_second_order_refraction():
    eye = vrr.preset("keratoconus")
    full = corrected(eye)
    assert full.refraction().M == pytest.approx(0.0, abs=1e-9) and full.refraction().cylinder == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(np.asarray(full.zernike_um)[6:], np.asarray(eye.zernike_um)[6:])  # higher orders stay
    under = corrected(eye, -1.0)  # a −1.00 DS lens on a −2.00 DS / −2.00 DC × 30 eye
    r = under.refraction()
    assert r.M == pytest.approx(eye.refraction().M + 1.0) and r.cylinder == pytest.approx(eye.refraction().cylinder)
    assert "corrected by -1.00 DS" in under.notes


def test_cli_render_with_an_age_and_spectacles(tmp_path, capsys):
    import json

    from vrr_jax import io
    from vrr_jax.cli import main

    exr = io.write_exr(tmp_path / "s.exr", np.random.default_rng(0).uniform(0, 1, (16, 16, 3)), np.full((16, 16), 0.4))
    out = tmp_path / "o.png"
    assert main(["render", "--image", str(exr), "--eye", "myopia-3D", "--fov-deg", "0.5", "--focus-m", "0.4",
                 "--age-years", "60", "--n-rays", "20000", "-o", str(out)]) == 0
    assert "limited by the far point" in capsys.readouterr().out
    assert json.loads((tmp_path / "o.render.json").read_text())["focus"]["accommodation_D"] == 0.0
    assert main(["render", "--image", str(exr), "--eye", "myopia-3D", "--fov-deg", "0.5", "--focus-m", "0.4",
                 "--age-years", "60", "--spectacles", "--n-rays", "20000", "-o", str(out)]) == 0
    record = json.loads((tmp_path / "o.render.json").read_text())
    # corrected, the 60-year-old needs 2.5 D for 0.4 m and has Hofstetter's 0.5 D: a presbyope
    assert record["focus"]["limited_by"] == "amplitude" and record["focus"]["accommodation_D"] == pytest.approx(0.5)
    assert "corrected by -3.00 DS" in record["eye"]["notes"]
