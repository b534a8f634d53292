"""The ``vrr`` command line: fit-slopes (CSV and spot images), eye, clear errors."""

import json
from pathlib import Path

import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax import io
from vrr_jax import zernike as zk
from vrr_jax.cli import main


def test_fit_slopes_csv_then_eye(tmp_path, capsys):
    la = vrr.LensletArray()
    x, y = la.centres_mm()
    keep = la.fully_inside(x, y, 6.0)
    x, y = x[keep], y[keep]
    truth = vrr.preset("astigmatism")
    sx, sy = zk.slopes_mrad(truth.zernike_um, x, y, 3.0)
    csv = io.write_slopes_csv(tmp_path / "slopes.csv", x, y, sx, sy)
    out = tmp_path / "eye.json"
    assert main(["fit-slopes", str(csv), "--pupil-diameter-mm", "6", "--n-max", "4", "-o", str(out)]) == 0
    fitted = vrr.Eye.load(out)
    np.testing.assert_allclose(np.asarray(fitted.zernike_um)[:6], np.asarray(truth.zernike_um)[:6], atol=1e-4)
    assert main(["eye", str(out)]) == 0
    text = capsys.readouterr().out
    assert "-1.50 DC x 180" in text and "RMS" in text and "defocus" in text
    assert "Strehl" in text and "c/deg" in text and "encircled-energy" in text
    assert "(paraxial: curvature at the pupil centre)" in text and "(sphere maximising the MTF area)" in text


def test_fit_slopes_from_spot_images(tmp_path):
    spots, ref = tmp_path / "spots.npy", tmp_path / "ref.npy"
    assert main(["simulate-spots", "--eye", "lasik-post", "-o", str(spots), "--reference", str(ref)]) == 0
    out = tmp_path / "eye.json"
    assert main(["fit-slopes", "--spots", str(spots), "--reference", str(ref), "--pixel-size-um", "10",
                 "--lenslet-pitch-mm", "0.4", "--focal-length-mm", "24", "--pupil-diameter-mm", "6",
                 "--n-max", "4", "-o", str(out)]) == 0
    c = json.loads(out.read_text())["zernike_um"]
    assert abs(c[12] - 0.40) < 0.02  # the induced spherical aberration


def test_cli_errors_are_clear(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("x_mm,y_mm,slope_x\n0,0,1\n")
    assert main(["fit-slopes", str(bad), "--pupil-diameter-mm", "6", "-o", str(tmp_path / "e.json")]) == 2
    assert "missing columns ['slope_x_mrad', 'slope_y_mrad']" in capsys.readouterr().err
    assert main(["eye", str(tmp_path / "nope.json")]) == 2


def test_render_command_reads_exr_and_writes_png(tmp_path, capsys):
    from vrr_jax.scenes import room

    scene = room(shape=(48, 64), fov_deg=64 * 3.0 / 60)
    image, depth = scene.flatten()
    exr = io.write_exr(tmp_path / "scene.exr", image, depth)
    out = tmp_path / "seen.png"
    assert main(["render", "--image", str(exr), "--eye", "keratoconus", "--fov-deg", str(scene.fov_deg),
                 "--focus-m", "1.5", "--n-rays", "20000", "-o", str(out)]) == 0
    seen = io.read_image(out)
    assert seen.shape == (48, 64, 3) and 0 < seen.mean() < 1
    printed = capsys.readouterr()
    assert "layers" in printed.out and "layers: 100%" in printed.err  # the result, and a progress bar
    auto = ["render", "--image", str(exr), "--eye", "lasik-post", "--fov-deg", str(scene.fov_deg), "--focus-m", "1.5",
            "--psf-method", "auto", "--n-rays", "auto", "--layer-spacing-d", "auto", "-o", str(out)]
    assert main(auto) == 0
    assert "vrr: auto settings: " in capsys.readouterr().err  # vrr_jax.auto's log, through the CLI's handler
    assert main(["--quiet", *auto]) == 0
    quiet = capsys.readouterr()
    assert "auto settings" not in quiet.err and "%" not in quiet.err and "wrote" in quiet.out
    record = json.loads((tmp_path / "seen.render.json").read_text())  # the concrete settings auto chose
    assert record["settings"]["psf"]["method"] in ("histogram", "wave") and record["auto"]["reasons"]
    # --focus-m is the target: the +0.25 D lasik-post eye accommodates 1/1.5 + 0.25 D to see it
    assert record["eye"]["id"] == "lasik-post" and record["focus"]["target_m"] == 1.5
    assert record["focus_m"] == pytest.approx(1 / (1 / 1.5 + 0.25), rel=1e-3)
    with pytest.raises(SystemExit) as exited:  # a usage error: one line, exit 2
        main(["render", "--image", str(exr), "--eye", "lasik-post", "--fov-deg", "3", "--n-rays", "5", "-o", str(out)])
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert "--n-rays" in err and "16" in err
    io.write_exr(tmp_path / "flat.exr", image)
    assert main(["render", "--image", str(tmp_path / "flat.exr"), "--eye", "keratoconus", "--fov-deg", "3",
                 "-o", str(out)]) == 2
    assert "no depth channel" in capsys.readouterr().err


def test_version(capsys):
    with pytest.raises(SystemExit) as exited:
        main(["--version"])
    assert exited.value.code == 0 and capsys.readouterr().out.strip() == f"vrr {vrr.__version__}"


def test_demo_writes_the_contact_sheet(tmp_path):
    from vrr_jax.demo import run_demo

    written = run_demo(tmp_path, progress=False)
    names = {p.name for p in written}
    assert {"contact_sheet.png", "room_keratoconus.png", "chart_lasik-pre.png", "fitted_eye.json",
            "render_settings.json"} <= names
    chart_free = io.read_image(tmp_path / "chart_aberration-free.png")
    chart_myope = io.read_image(tmp_path / "chart_lasik-pre.png")
    assert chart_free.std() > 2 * chart_myope.std()  # the uncorrected -4 D myope sees the chart washed out


def test_fit_image_then_sample(tmp_path, capsys):
    import jax
    import jax.numpy as jnp

    from vrr_jax.render import render
    from vrr_jax.scenes import room

    scene = room(shape=(40, 56), fov_deg=56 * 3.0 / 60)
    sharp, depth = scene.flatten()
    eye = vrr.Eye(jnp.asarray([0, 0, 0, 0.1, 0.3, -0.15], jnp.float32))
    seen = render(sharp, depth, eye, fov_deg=scene.fov_deg, focus_m=1.5, psf_method="splat", n_rays=20_000,
                  key=jax.random.key(0), psf_size=41)
    io.write_exr(tmp_path / "sharp.exr", sharp, depth)
    io.write_exr(tmp_path / "seen.exr", np.asarray(seen))
    fit_json = tmp_path / "fit.json"
    population = tmp_path / "pop.json"
    population.write_text(json.dumps({"pupil_diameter_mm": 6.0, "mean": [0, 0, 0, 0, 0.2, 0],
                                      "cov": (0.01 * np.eye(6)).tolist()}))
    assert main(["fit-image", "--sharp", str(tmp_path / "sharp.exr"), "--observed", str(tmp_path / "seen.exr"),
                 "--fov-deg", str(scene.fov_deg), "--focus-m", "1.5", "--pupil-diameter-mm", "6", "--n-max", "2",
                 "--start-population", str(population), "--border", "keep", "--depth-edges", "keep",
                 "--psf-method", "splat", "-o", str(fit_json)]) == 3  # self-consistency: our own splat render,
    # noise-free, so even the model's own PSF-grid difference shows: flagged MISFIT, written, exit 3
    err = capsys.readouterr().err
    assert "untrustworthy" in err and "vrr: UserWarning: the model does not fit this photo" in err
    assert "return fitter.fit(" not in err  # warnings are one line each, without the source line
    assert "fit: starts: 100%" in err  # a progress bar over the solves
    assert (tmp_path / "fit_residual.png").exists()
    saved = json.loads(fit_json.read_text())
    assert saved["start_um"][4] == 0.2 and saved["psf"]["method"] == "splat"  # from the population mean
    assert saved["settings"]["n_max"] == 2 and saved["settings"]["border"] == "keep"  # the settings travel along
    np.testing.assert_allclose(saved["zernike_um"][3:6], [0.1, 0.3, -0.15], atol=0.02)
    assert main(["sample", str(fit_json), "--walkers", "16", "--steps", "60", "-o", str(tmp_path / "post.h5")]) == 0
    summary = json.loads((tmp_path / "post_summary.json").read_text())
    assert len(summary["interval_95"]) == len(saved["parameter_names"]) == 8 and (tmp_path / "post_corner.png").exists()
    assert summary["adjusted"] is None and summary["moves"] == "laplace"
    # The same chain, resumed by 10 steps, summarised at the fit's robust (sandwich) spread: never narrower.
    assert main(["sample", str(fit_json), "--steps", "10", "--walkers", "16", "--resume", "--adjust", "sandwich",
                 "-o", str(tmp_path / "post.h5")]) == 0
    wide = json.loads((tmp_path / "post_summary.json").read_text())
    assert wide["adjusted"] == "sandwich" and wide["n_steps"] == summary["n_steps"] + 10
    width = lambda s: np.diff(np.asarray(s["interval_68"]), axis=1)[:3, 0]  # noqa: E731
    assert np.all(width(wide) > 0.9 * width(summary))


def test_the_readme_chain_from_built_in_data(tmp_path, capsys):
    """`vrr scene` and `vrr simulate-slopes` write the inputs the README's render and fit-slopes rows take."""
    scene = tmp_path / "in.exr"
    assert main(["scene", "eye-chart", "-o", str(scene)]) == 0
    fov = capsys.readouterr().out.split("--fov-deg ")[1].split()[0]
    image, depth = io.read_rgbd(scene)
    assert image.shape[2] == 3 and depth.shape == image.shape[:2] and np.all(depth > 0)
    slopes = tmp_path / "slopes.csv"
    assert main(["simulate-slopes", "--eye", "lasik-post", "-o", str(slopes)]) == 0
    assert main(["fit-slopes", str(slopes), "--pupil-diameter-mm", "6", "--n-max", "4", "-o",
                 str(tmp_path / "eye.json")]) == 0
    fitted = vrr.Eye.load(tmp_path / "eye.json")
    truth = np.pad(np.asarray(vrr.preset("lasik-post").zernike_um), (0, 15))[:15]  # n <= 4: exact point slopes
    np.testing.assert_allclose(np.asarray(fitted.zernike_um)[3:15], truth[3:15], atol=1e-4)
    assert float(fov) > 0
    assert main(["simulate-slopes", "--eye", "lasik-post", "--pupil-diameter-mm", "7", "-o", str(slopes)]) == 2
    assert "larger than the measured pupil" in capsys.readouterr().err


def test_every_option_of_every_command_has_help():
    import argparse

    from vrr_jax.cli import _parser

    sub = next(a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction))
    missing = [f"{name} {a.option_strings or a.dest}" for name, p in sub.choices.items() for a in p._actions
               if not a.help and not isinstance(a, argparse._HelpAction)]
    assert not missing, missing


def _readme_rows():
    """tests/scripts/readme_rows.py (the README table's commands) as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("readme_rows", Path(__file__).parent / "scripts" / "readme_rows.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_readme_command_is_accepted_as_written():
    """Each command of README's command table, with and without its [optional] parts, parses with the
    CLI as written (flags, choices, value types), and the repository files it names exist — so a
    renamed flag or a moved config cannot leave the README behind. (The chain scene → render and
    simulate-slopes → fit-slopes is run for real by test_the_readme_chain_from_built_in_data.)"""
    import re
    import shlex

    from vrr_jax.cli import _parser

    root = Path(__file__).resolve().parents[1]
    commands = _readme_rows().commands()
    vrr = [c for c in commands if c.startswith("vrr ")]
    assert len(vrr) >= 10 and {c.split()[1] for c in vrr} >= {"demo", "render", "fit-image", "sample", "run", "eye"}
    for command in vrr:
        bare = re.sub(r"\s*\[[^\]]*\]", "", command)
        full = re.sub(r"\[([^\]|]*)(\|[^\]]*)?\]", r"\1", command).replace(" ...", "")
        for variant in {bare, full}:
            try:
                _parser().parse_args(shlex.split(variant)[1:])
            except SystemExit as exited:
                raise AssertionError(f"README command does not parse: {variant!r}") from exited
        for token in shlex.split(full):
            if token.startswith(("configs/", "experiments/")):
                assert (root / token).exists(), f"README names {token}, which is not in the repository"
    for script in (c.split()[1] for c in commands if c.startswith(".venv/bin/python ")):
        assert (root / script).is_file(), f"README runs {script}, which is not in the repository"


def test_compile_cache_folder_follows_the_environment(tmp_path):
    """vrr keeps compiled programs in the user's cache folder unless told another folder or 'off'."""
    from vrr_jax.cli import compile_cache_dir

    assert compile_cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "vrr_jax" / "xla"
    assert compile_cache_dir({"VRR_JAX_COMPILE_CACHE": str(tmp_path / "c")}) == tmp_path / "c"
    for off in ("off", "0", "", "OFF"):
        assert compile_cache_dir({"VRR_JAX_COMPILE_CACHE": off, "XDG_CACHE_HOME": str(tmp_path)}) is None
    assert compile_cache_dir({}).parts[-3:] == (".cache", "vrr_jax", "xla")


def test_the_readme_rows_run_as_written_in_order(tmp_path, monkeypatch, capsys):
    """The README table's quick rows, as written and in order, in one empty folder: each finds the
    files an earlier row wrote and exits 0. (fit-image, sample, run, demo and the paper figures take
    minutes: tests/scripts/readme_rows.py runs every row; BENCHMARKS records its last run.)"""
    import shlex

    readme = _readme_rows()
    quick = {"scene", "simulate-slopes", "fit-slopes", "render", "eye", "import-zernike", "simulate-spots"}
    commands = [c for c in readme.rows() if readme.subcommand(c) in quick]
    assert [readme.subcommand(c) for c in commands] == ["scene", "simulate-slopes", "fit-slopes", "render", "eye",
                                                        "import-zernike", "simulate-spots", "fit-slopes"]
    monkeypatch.chdir(tmp_path)
    for command in commands:
        assert main(shlex.split(command)[1:]) == 0, command
    assert {"in.exr", "slopes.csv", "eye.json", "out.png", "s.npy", "r.npy", "spots_eye.json", "zernike.csv",
            "imported.json"} <= {p.name for p in tmp_path.iterdir()}
    from vrr_jax.eye import Eye

    np.testing.assert_allclose(Eye.load(tmp_path / "imported.json").zernike_um, Eye.load(tmp_path / "eye.json").zernike_um,
                               atol=1e-8)
    record = json.loads((tmp_path / "out.render.json").read_text())
    assert record["focus"]["focus_m"] == pytest.approx(1.333, abs=0.002)  # what the fit-image row passes
    assert "image quality" in capsys.readouterr().out


def test_fit_image_flags_reach_the_fit_settings():
    """--psf-size and --aberration-mrad set the fitter's PSF grid (the clipping warning's advice can be
    followed from the command line); an even grid is a usage error naming the flag."""
    from vrr_jax.cli import FIT_FLAGS, UsageError, _parser, _settings_from_flags
    from vrr_jax.settings import FitSettings

    base = ["fit-image", "--sharp", "s.exr", "--observed", "o.png", "--fov-deg", "16", "--pupil-diameter-mm", "6",
            "-o", "fit.json"]
    args = _parser().parse_args(base + ["--psf-size", "61", "--aberration-mrad", "5"])
    settings = _settings_from_flags(FitSettings, args, FIT_FLAGS)
    assert settings.render.psf.size == 61 and settings.aberration_mrad == 5.0
    assert _settings_from_flags(FitSettings, _parser().parse_args(base), FIT_FLAGS) == FitSettings()
    with pytest.raises(UsageError, match="--psf-size"):
        _settings_from_flags(FitSettings, _parser().parse_args(base + ["--psf-size", "60"]), FIT_FLAGS)
    args = _parser().parse_args(base + ["--sharp-supersample", "2"])
    assert _settings_from_flags(FitSettings, args, FIT_FLAGS).sharp_supersample == 2
    args = _parser().parse_args(base + ["--camera-crosstalk", "fit"])
    assert _settings_from_flags(FitSettings, args, FIT_FLAGS).camera_crosstalk == "fit"
    with pytest.raises(UsageError, match="--sharp-supersample"):
        _settings_from_flags(FitSettings, _parser().parse_args(base + ["--sharp-supersample", "0"]), FIT_FLAGS)
    args = _parser().parse_args(base + ["--unmodelled-orders", "1"])
    assert _settings_from_flags(FitSettings, args, FIT_FLAGS).unmodelled_orders == 1
    args = _parser().parse_args(base + ["--unmodelled-orders", "auto"])
    assert _settings_from_flags(FitSettings, args, FIT_FLAGS).resolved_unmodelled_orders() == 0
    with pytest.raises(UsageError, match="--unmodelled-orders: expected an integer in \\[0, 4\\]"):
        _settings_from_flags(FitSettings, _parser().parse_args(base + ["--unmodelled-orders", "5"]), FIT_FLAGS)


def test_fit_image_takes_one_measured_camera_and_checks_it(tmp_path, capsys):
    """--camera-psf / --camera-mtf: one measured camera, validated before any fit (a bad table is a
    one-line error naming the flag, exit 2); the camera flags parse."""
    sharp = tmp_path / "s.npy"
    np.save(sharp, np.full((24, 24, 3), 0.5))
    depth = tmp_path / "d.npy"
    np.save(depth, np.full((24, 24), 1.0))
    psf = tmp_path / "psf.npy"
    np.save(psf, np.ones((3, 3)) / 9)
    mtf = tmp_path / "mtf.csv"
    mtf.write_text("0, 1\n0.5, 0.4\n")
    base = ["fit-image", "--sharp", str(sharp), "--depth", str(depth), "--observed", str(sharp), "--fov-deg", "2",
            "--pupil-diameter-mm", "4", "-o", str(tmp_path / "fit.json")]
    assert main(base + ["--camera-psf", str(psf), "--camera-mtf", str(mtf)]) == 2
    assert "one measured camera" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exited:
        main(base + ["--camera-blur", "sometimes"])
    assert exited.value.code == 2 and "--camera-blur" in capsys.readouterr().err
    assert main(base + ["--unmodelled-orders", "2"]) == 2  # no calibrated error bars at the photo's pitch
    assert "--unmodelled-orders 2 with --sharp-supersample 1: 'auto' has no calibration" in capsys.readouterr().err
    assert not (tmp_path / "fit.json").exists()
    np.testing.assert_allclose(io.read_array(mtf, "--camera-mtf", ndim=2), [[0, 1], [0.5, 0.4]])
    bad = tmp_path / "bad.csv"
    bad.write_text("0, x\n")
    with pytest.raises(ValueError, match="--camera-mtf .*not a numeric array"):
        io.read_array(bad, "--camera-mtf", ndim=2)
    vector = tmp_path / "v.npy"
    np.save(vector, np.ones(3))
    with pytest.raises(ValueError, match="expected a finite 2-D array"):
        io.read_array(vector, "--camera-psf", ndim=2)
