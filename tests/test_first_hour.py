"""A first hour without traps (issue 29): focus as the eye would, CLI habits, display fixes."""

import json
import warnings

import jax
import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax import io
from vrr_jax.accommodation import focus_for
from vrr_jax.cli import main
from vrr_jax.clinical import zernike_from_sphero_cylinder


def _myope(m_D: float = -3.0) -> vrr.Eye:
    z = np.zeros(15)
    z[:6] = zernike_from_sphero_cylinder(m_D, 0.0, 0.0, 6.0)
    return vrr.Eye(z, 6.0)


def _checker(n=48):
    img = np.zeros((n, n, 3))
    img[(np.arange(n)[:, None] // 4 + np.arange(n)[None, :] // 4) % 2 == 0] = 1.0
    return img


def test_a_minus_3_myope_sees_a_target_at_a_third_of_a_metre_sharp_and_one_at_2_m_blurred(tmp_path, capsys):
    eye = _myope()
    assert focus_for(eye, 1 / 3).accommodation_D == pytest.approx(0.0, abs=1e-6)  # its far point: relaxed
    assert focus_for(eye, 2.0).limited_by == "far point"
    eye.save(tmp_path / "eye.json")
    img = _checker()
    contrast = {}
    for target in (1 / 3, 2.0):
        scene = tmp_path / f"plane_{target:.2f}.exr"
        io.write_exr(scene, img, np.full(img.shape[:2], target))
        out = tmp_path / f"seen_{target:.2f}.exr"
        assert main(["--quiet", "render", "--image", str(scene), "--eye", str(tmp_path / "eye.json"),
                     "--fov-deg", "0.8", "--focus-m", str(target), "--psf-method", "wave", "-o", str(out)]) == 0
        seen, _ = io.read_rgbd(out)
        contrast[target] = float(seen[8:-8, 8:-8, 1].std() / img[8:-8, 8:-8, 1].std())
        record = json.loads(out.with_suffix(".render.json").read_text())
        assert record["focus"]["target_m"] == pytest.approx(target)
    assert contrast[1 / 3] > 0.8  # in focus: the checker (1 arcmin squares at 3 mm … 6 mm pupil) survives
    assert contrast[2.0] < 0.1  # 2.5 D beyond its far point: washed out, as a relaxed −3 D myope sees it
    assert "limited by the far point" in capsys.readouterr().out


def test_global_flags_after_the_subcommand_and_overrides_after_flags(tmp_path, capsys):
    assert main(["eye", "aberration-free", "--quiet"]) == 0
    capsys.readouterr()
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"name: c\noutput_dir: {tmp_path / 'runs'}\nscene: {{name: eye-chart, downsample: 4}}\n"
                   f"optics: {{n_rays: 2000}}\n")
    assert main(["run", str(cfg), "--quiet", "--overwrite", "scene.downsample=8", "name=c8"]) == 0
    assert "downsample: 8" in (tmp_path / "runs" / "c8" / "config.yaml").read_text()
    with pytest.raises(SystemExit) as stop:
        main(["eye", "aberration-free", "--bogus"])
    assert stop.value.code == 2


def test_warnings_name_the_callers_line():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        vrr.psf_stack(vrr.preset("keratoconus"), [0.0], pixel_arcmin=1.0, size=5, method="histogram", n_rays=2000,
                      key=jax.random.key(0))
    assert caught and all(w.filename == __file__ for w in caught), [(w.filename, w.lineno) for w in caught]


def test_fit_slopes_flags_an_untrustworthy_fit_on_the_result_not_its_message():
    from vrr_jax.shack_hartmann import LensletArray, flat_reference, simulate_spots, slopes_from_spots

    lenslets = LensletArray()
    eye = vrr.preset("keratoconus").with_zernike(2.0 * np.asarray(vrr.preset("keratoconus").zernike_um))
    spots = simulate_spots(eye, lenslets, key=jax.random.key(0))
    meas = slopes_from_spots(spots, flat_reference(lenslets), pixel_size_um=10, lenslet_pitch_mm=0.4,
                             focal_length_mm=24, pupil_diameter_mm=6)
    with pytest.warns(UserWarning):
        fit = meas.fit(6)
    assert "do not trust" in fit.untrustworthy
    good = slopes_from_spots(simulate_spots(vrr.preset("lasik-post"), lenslets, key=jax.random.key(0)),
                             flat_reference(lenslets), pixel_size_um=10, lenslet_pitch_mm=0.4, focal_length_mm=24,
                             pupil_diameter_mm=6).fit(6)
    assert good.untrustworthy == ""


def test_a_zero_cylinder_prints_no_axis():
    r = vrr.preset("aberration-free").refraction()
    assert str(r).startswith("+0.00 DS  (M +0.00") and "DC" not in str(r)
    assert " DC x " in str(vrr.preset("astigmatism").refraction())


def test_the_psf_chart_runs_its_vertical_axis_up(tmp_path, monkeypatch):
    from vrr_jax import charts

    seen = {}
    real = charts.save_figure

    def keep(fig, path, **kw):
        seen["fig"] = fig
        return real(fig, path, **kw)

    monkeypatch.setattr(charts, "save_figure", keep)
    psf = np.zeros((1, 9, 9))
    psf[0, 1, 4] = 1.0  # a point above the centre (rows grow downward: row 1 is +y)
    charts.psf_chart(tmp_path / "p.png", psf, [0.0], 1.0)
    ax = seen["fig"].axes[0]
    bottom, top = ax.get_ylim()
    assert top > 0 > bottom  # +y up, as the pupil and image conventions have it


def test_corner_titles_keep_small_numbers(tmp_path, monkeypatch):
    from vrr_jax import charts
    from vrr_jax.posterior import PosteriorResult, corner_plot

    seen = {}
    real = charts.save_figure
    monkeypatch.setattr(charts, "save_figure", lambda fig, path, **kw: (seen.setdefault("fig", fig), real(fig, path, **kw))[1])
    rng = np.random.default_rng(0)
    samples = rng.normal([0.0012, 0.3], [0.0003, 0.01], size=(4000, 2))
    res = PosteriorResult(samples, ("c3", "c4"), np.ones(2), 0.5, 100, 2, 1, True)
    corner_plot(res, tmp_path / "c.png")
    title = seen["fig"].axes[0].get_title()
    import re

    numbers = [float(v) for v in re.findall(r"[-+]?\d*\.\d+", title)]
    assert len(numbers) == 3 and all(v != 0 for v in numbers), title  # median and both errors, none rounded to 0
    assert numbers[0] == pytest.approx(0.0012, rel=0.05)


def test_split_rhat_and_ess_against_analytic_chains():
    from vrr_jax.posterior import split_rhat_and_ess

    rng = np.random.default_rng(1)
    iid = rng.normal(size=(2000, 8, 2))
    rhat, ess = split_rhat_and_ess(iid)
    assert np.all(rhat < 1.01) and np.all((0.85 * 16000 < ess) & (ess < 1.15 * 16000))
    rho = 0.9  # AR(1): ESS = N (1 − ρ) / (1 + ρ)
    ar = np.zeros((4000, 8, 1))
    noise = rng.normal(size=ar.shape) * np.sqrt(1 - rho**2)
    for t in range(1, len(ar)):
        ar[t] = rho * ar[t - 1] + noise[t]
    _, ess_ar = split_rhat_and_ess(ar)
    assert ess_ar[0] == pytest.approx(32000 * (1 - rho) / (1 + rho), rel=0.25)
    stuck = iid.copy()
    stuck[:, :4] += 1.0  # half the walkers elsewhere: not mixed
    assert np.all(split_rhat_and_ess(stuck)[0] > 1.1)


def test_the_progress_bar_ends_where_the_stop_rule_predicts(tmp_path, capsys):
    import re

    from test_data_safety import _gaussian_fit
    from vrr_jax.posterior import sample_posterior

    res = sample_posterior(_gaussian_fit(), n_walkers=8, n_steps=100_000, key=jax.random.key(0), progress=True, moves="de")
    totals = [int(t) for t in re.findall(r"/(\d+) \[", capsys.readouterr().err)]
    assert res.converged and res.n_steps < 5000
    assert totals[0] == 100_000 and totals[-1] < 5000  # the budget first, then the predicted stop
    assert totals[-1] == res.n_steps  # ... which is where it stopped (a multiple of check_every)
    assert res.rhat is not None and np.all(res.rhat < 1.1) and np.all(res.ess > 100)


def test_import_zernike_tables_in_every_index_convention(tmp_path):
    from vrr_jax.zernike import nm_from_osa, noll_from_osa

    eye = vrr.preset("lasik-post")
    z = np.asarray(eye.zernike_um, np.float64)
    js = [j for j in range(z.size) if z[j] != 0]
    z = [float(v) for v in z]
    tables = {
        "j": "j,coefficient_um\n" + "".join(f"{j},{z[j]!r}\n" for j in js),
        "nm": "n,m,coefficient_um\n" + "".join(f"{nm_from_osa(j)[0]},{nm_from_osa(j)[1]},{z[j]!r}\n" for j in js),
        "noll": "noll,coefficient_nm\n" + "".join(f"{noll_from_osa(j)},{1000 * z[j]!r}\n" for j in js[::-1]),
    }
    for name, body in tables.items():
        path = tmp_path / f"{name}.csv"
        path.write_text("# pupil_diameter_mm: 6\n# eye: od\n" + body)
        out = tmp_path / f"{name}.json"
        assert main(["import-zernike", str(path), "-o", str(out)]) == 0
        got = vrr.Eye.load(out)
        np.testing.assert_allclose(np.asarray(got.zernike_um)[:len(z)], z, atol=1e-6)
        assert got.eye == "OD" and got.pupil_diameter_mm == 6.0
    from vrr_jax.io import read_zernike_table

    flipped = read_zernike_table(tmp_path / "j.csv", negate=True, pupil_diameter_mm=5.0)
    assert flipped["pupil_diameter_mm"] == 5.0 and flipped["zernike_um"][js[0]] == pytest.approx(-z[js[0]])
    (tmp_path / "dup.csv").write_text("j,coefficient_um\n4,0.1\n4,0.2\n")
    with pytest.raises(ValueError, match="listed twice"):
        read_zernike_table(tmp_path / "dup.csv", pupil_diameter_mm=6)
    (tmp_path / "nopupil.csv").write_text("j,coefficient_um\n4,0.1\n")
    with pytest.raises(ValueError, match="no pupil"):
        read_zernike_table(tmp_path / "nopupil.csv")
    (tmp_path / "bad.csv").write_text("n,m,coefficient_um\n2,1,0.1\n")
    with pytest.raises(ValueError, match="no Zernike term"):
        read_zernike_table(tmp_path / "bad.csv", pupil_diameter_mm=6)


def test_render_a_photo_without_a_depth_map_and_plot_an_eye(tmp_path):
    photo = tmp_path / "photo.png"
    io.write_png(photo, _checker(32))
    out = tmp_path / "seen.png"
    assert main(["--quiet", "render", "--image", str(photo), "--distance-m", "0.5", "--eye", "aberration-free",
                 "--fov-deg", "0.6", "--focus-m", "2", "-o", str(out)]) == 0
    record = json.loads(out.with_suffix(".render.json").read_text())
    assert record["focus"]["target_m"] == 2.0 and io.read_image(out).shape == (32, 32, 3)
    assert io.read_image(out)[..., 1].std() < 0.5 * io.read_image(photo)[..., 1].std()  # 1.5 D out of focus
    assert main(["render", "--image", str(photo), "--distance-m", "1", "--depth", str(photo), "--eye",
                 "aberration-free", "--fov-deg", "1", "-o", str(tmp_path / "x.png")]) == 2
    chart = tmp_path / "eye.png"
    assert main(["--quiet", "eye", "astigmatism", "--pupil-diameter-mm", "4", "--defocus-d", "0.5", "--plot",
                 str(chart)]) == 0
    from PIL import Image

    assert Image.open(chart).size[0] > 1000


def test_the_wavefront_map_is_in_the_ansi_frame():
    from vrr_jax.metrics import wavefront_map_um

    z = np.zeros(6)
    z[1] = 0.1  # OSA j = 1: Z(1, −1) = 2ρ sin θ, the y tilt: positive toward +y
    z[2] = 0.2  # j = 2: Z(1, 1) = 2ρ cos θ, positive toward +x
    w = wavefront_map_um(vrr.Eye(z, 6.0), samples=64)
    assert np.isnan(w[0, 0]) and np.isfinite(w[32, 32])  # NaN outside the pupil
    assert w[1, 32] > 0 > w[-2, 32]  # the top row is +y
    assert w[32, -2] > 0 > w[32, 1]  # the last column is +x
    assert np.nanmax(w) == pytest.approx(2 * np.hypot(0.1, 0.2), rel=0.02)
