"""Typed configs: validation names the bad key, overrides, sweeps, no silent overwrite."""

import json
import math

import numpy as np
import pytest

from vrr_jax.cli import main
from vrr_jax.config import ConfigError, config_to_dict, load_config, render_settings
from vrr_jax.settings import AUTO
from vrr_jax.runner import run_config


def test_configs_in_the_repo_validate():
    import pathlib

    for path in sorted(pathlib.Path(__file__).resolve().parents[1].glob("configs/**/*.yaml")):
        load_config(path)


def test_unknown_keys_and_bad_types_are_named():
    with pytest.raises(ConfigError, match="unknown config key 'rendering.focus'.*focus_m"):
        load_config({"rendering": {"focus": 2.0}})
    with pytest.raises(ConfigError, match="rendering.max_layers: expected an integer"):
        load_config({"rendering": {"max_layers": "many"}})
    with pytest.raises(ConfigError, match="unknown config key 'colour'"):
        load_config({"colour": "red"})
    with pytest.raises(ConfigError, match="in sweep"):
        load_config({"sweep": {"rendering.zoom": [1, 2]}})
    assert load_config({"fitting": {"camera_crosstalk": "fit"}}).fitting.camera_crosstalk == "fit"
    with pytest.raises(ConfigError, match="fitting.camera_crosstalk: expected one of 'fit', 'off'"):
        load_config({"fitting": {"camera_crosstalk": "auto"}})
    with pytest.raises(ConfigError, match="fitting.sharp_supersample: expected 1 in a run"):
        load_config({"fitting": {"sharp_supersample": 2}})
    with pytest.raises(ConfigError, match="fitting.uncertainty_scale: 'auto' has no calibration for sharp_supersample=1 "
                                          "with unmodelled_orders=2"):
        load_config({"fitting": {"unmodelled_orders": 2}})
    assert load_config({"fitting": {"unmodelled_orders": 2, "uncertainty_scale": 2.0,
                                    "uncertainty_tail_dof": None}}).fitting.unmodelled_orders == 2
    assert load_config({"sampling": {"n_walkers": None}}).sampling.n_walkers is None


def test_overrides_and_infinity():
    cfg = load_config({"rendering": {"focus_m": 2.0}}, ["rendering.focus_m=0.5", "eye.preset=keratoconus"])
    assert cfg.rendering.focus_m == 0.5 and cfg.eye.preset == "keratoconus"
    assert load_config({"rendering": {"focus_m": "inf"}}).rendering.focus_m == math.inf
    with pytest.raises(ConfigError, match="key=value"):
        load_config({}, ["rendering.focus_m"])


def test_sweep_writes_one_folder_per_value_and_a_table(tmp_path):
    cfg = load_config({"name": "t", "output_dir": str(tmp_path), "scene": {"name": "eye-chart"},
                       "optics": {"n_rays": 20000}, "sweep": {"rendering.focus_m": [6.0, 1.0]}})
    root = run_config(cfg)
    lines = (root / "sweep.csv").read_text().splitlines()
    assert len(lines) == 3 and lines[0].startswith("rendering.focus_m")
    sharp = json.loads((root / "000" / "metrics.json").read_text())
    assert sharp["layers_used"] == 1 and (root / "001" / "image.png").exists()
    assert (root / "000" / "versions.json").exists() and "focus_m: 6.0" in (root / "000" / "config.yaml").read_text()
    with pytest.raises(FileExistsError, match="exists"):
        run_config(cfg)
    run_config(cfg, overwrite=True)


def test_vrr_run_command(tmp_path, capsys):
    path = tmp_path / "c.yaml"
    path.write_text(f"name: one\noutput_dir: {tmp_path}\nscene: {{name: eye-chart}}\noptics: {{n_rays: 20000}}\n")
    assert main(["run", str(path)]) == 0
    assert (tmp_path / "one" / "image.exr").exists()
    assert "vrr run one: 100%" in capsys.readouterr().err  # the progress bar (--quiet: none)
    from vrr_jax.eye import Eye

    assert Eye.load(tmp_path / "one" / "eye.json").id == "lasik-post"  # the eye used, as an eye file
    provenance = json.loads((tmp_path / "one" / "provenance.json").read_text())
    assert provenance["devices"] and provenance["platform"] and "git_commit" in provenance
    assert main(["run", str(path)]) == 2  # exists: refuses
    assert "exists" in capsys.readouterr().err
    # An override names its own run (it does not collide with the run it varies) ...
    assert main(["run", str(path), "rendering.focus_m=2"]) == 0
    assert (tmp_path / "one+rendering.focus_m=2" / "image.exr").exists()
    # ... unless it names the run itself; the written settings show the override
    assert main(["run", str(path), "rendering.focus_m=0.5", "optics.n_rays=30000", "name=near"]) == 0
    metrics = json.loads((tmp_path / "near" / "metrics.json").read_text())
    assert metrics["settings"]["psf"]["n_rays"] == 30000 and metrics["settings"]["max_layers"] == 24


def test_run_names_reflect_overrides_and_stay_safe():
    from vrr_jax.config import check_run_name, run_name

    assert run_name("room", ["rendering.focus_m=0.5"]) == "room+rendering.focus_m=0.5"
    odd = run_name("room", ["scene.file=/data/my scene.exr"])
    assert odd == "room+scene.file=_data_my_scene.exr" and check_run_name(odd) == odd
    long = run_name("room", [f"rendering.focus_m={i}" for i in range(40)])
    assert len(long) <= 128 and check_run_name(long) == long
    assert long != run_name("room", [f"rendering.focus_m={i}" for i in range(41)])  # the hash keeps them apart


def test_unions_accept_auto_and_name_bad_values():
    cfg = load_config({"optics": {"psf_method": "auto", "n_rays": "auto"}, "rendering": {"layer_spacing_D": "auto"}})
    assert cfg.optics.n_rays is AUTO and cfg.rendering.layer_spacing_D is AUTO  # a typed choice, not a string
    assert render_settings(cfg).uses_auto and config_to_dict(cfg)["optics"]["n_rays"] == "auto"
    assert load_config({"optics": {"n_rays": 5000}}).optics.n_rays == 5000
    with pytest.raises(ConfigError, match="optics.n_rays: expected an integer or 'auto', got 'lots'"):
        load_config({"optics": {"n_rays": "lots"}})


def test_auto_run_records_its_choice_and_charts(tmp_path):
    cfg = load_config({"name": "a", "output_dir": str(tmp_path), "scene": {"name": "room", "downsample": 4},
                       "optics": {"psf_method": "auto", "n_rays": "auto", "tolerance": 0.01},
                       "rendering": {"focus_m": 1.5, "layer_spacing_D": "auto"}})
    root = run_config(cfg)
    metrics = json.loads((root / "metrics.json").read_text())
    auto = metrics["auto"]
    assert auto["psf_method"] == metrics["psf_method"] and auto["predicted_error"]["total"] <= 0.01
    assert metrics["layer_spacing_D"] == pytest.approx(auto["layer_spacing_D"], rel=0.2)  # plan may round
    quality = metrics["image_quality"]  # the eye's optics (lasik-post at 6 mm): far from diffraction-limited
    assert 0 < quality["strehl"] < 0.1 and quality["psf_method"] == "wave" and len(quality["mtf"]) == 4
    assert 0 < quality["vsx"] < 0.2 and quality["neural_csf"].startswith("Campbell")  # Thibos 2004's visual Strehl
    assert 0.0 < quality["logmar"] < 1.0  # predicted acuity (vrr_jax.acuity): blurred, yet reads part of a chart
    assert quality["logmar_corrected"] <= quality["logmar"]  # best-corrected: spectacles, or none
    assert (root / "image_quality.png").exists()  # MTF in cycles/degree, encircled energy in arcmin
    assert (root / "psfs.png").exists()


def test_fitting_and_sampling_sections(tmp_path):
    cfg = load_config({"name": "f", "output_dir": str(tmp_path), "seed": 3, "eye": {"preset": "astigmatism"},
                       "scene": {"name": "room", "downsample": 5}, "optics": {"n_rays": 20000},
                       "rendering": {"focus_m": 1.5},
                       "fitting": {"enabled": True, "n_max": 2, "border": "keep", "depth_edges": "keep",
                                   "psf_method": "splat", "camera_blur": "off", "model_discrepancy": "off",
                                   "symmetry_starts": False},  # self-consistency: the model's own render
                       "sampling": {"n_steps": 30, "n_walkers": 16}})
    with pytest.warns(UserWarning, match="shorter than 50"):  # 30 steps: the chain warns, and the run logs it
        root = run_config(cfg)
    assert "shorter than 50" in (root / "run.log").read_text()
    fit = json.loads((root / "fit.json").read_text())
    assert fit["converged"] and fit["rms_error_um"] < 0.03 and not fit["ambiguous"]
    assert fit["psf"]["method"] == "splat" and fit["observed"].startswith("self-consistency")
    assert fit["settings"]["n_max"] == 2 and fit["settings"]["render"]["psf"]["n_rays"] == 20000  # settings written
    assert fit["settings"]["symmetry_starts"] is False and fit["start"] == "zero"
    assert fit["settings"]["camera_blur"] == "off" and "parameter_names" in fit and "camera_blur_var_px2" not in \
        fit["parameter_names"] and fit["uncertainty"].endswith("no model-discrepancy term")
    assert (root / "fit.png").exists() and (root / "corner.png").exists() and (root / "posterior.h5").exists()
    assert (root / "fit_residual.png").exists() and np.isfinite(fit["goodness"]["reduced_chi2"])
    # One posterior format, one fit format: the run's chain reads back, and `vrr sample` takes the run's fit
    from vrr_jax.posterior import read_chain

    chain = read_chain(root / "posterior.h5")
    assert chain.n_steps == 30 and chain.parameter_names[0] == "c3"
    from vrr_jax.inverse import ImageFit

    saved = ImageFit.load(root / "fit.json")  # what `vrr sample runs/f/fit.json` reads (sampling it: test_posterior)
    assert saved.parameter_names == chain.parameter_names and saved.settings.n_max == 2
    assert saved.data.observed.shape == saved.residual.shape
    with pytest.raises(ConfigError, match="fitting.enabled"):
        run_config(load_config({"name": "g", "output_dir": str(tmp_path), "sampling": {"n_steps": 10}}))
    with pytest.raises(ConfigError, match="sampling.moves: expected laplace, de or stretch"):
        load_config({"sampling": {"moves": "gibbs"}})


def test_population_cohort_run(tmp_path):
    pop = tmp_path / "pop.json"
    pop.write_text(json.dumps({"pupil_diameter_mm": 6.0, "mean": [0] * 6, "cov": (0.01 * np.eye(6)).tolist()}))
    cfg = load_config({"name": "c", "output_dir": str(tmp_path), "eye": {"population": str(pop), "population_size": 3},
                       "scene": {"name": "room", "downsample": 5}, "optics": {"n_rays": 10000},
                       "rendering": {"focus_m": 1.5}})
    root = run_config(cfg)
    assert json.loads((root / "metrics.json").read_text())["eyes"] == 3
    eyes = json.loads((root / "eyes.json").read_text())["eyes"]
    assert len(eyes) == 3 and {"sphere", "cylinder"} <= set(eyes[0]["refraction"])
    assert (root / "eye_002.png").exists() and (root / "contact_sheet.png").exists()
    with pytest.raises(ConfigError, match="population"):
        run_config(load_config({"name": "d", "output_dir": str(tmp_path), "eye": {"population_size": 3}}))


def test_optics_pupil_and_wavelengths(tmp_path):
    cfg = load_config({"name": "w", "output_dir": str(tmp_path), "eye": {"preset": "astigmatism"},
                       "scene": {"name": "room", "downsample": 8},
                       "optics": {"psf_method": "wave", "pupil_diameter_mm": 4.0, "wavelengths_nm": [480, 550, 630],
                                  "spectral_weights": [0.3, 1.0, 0.6]}, "rendering": {"focus_m": 1.5}})
    assert cfg.optics.wavelengths_nm == (480.0, 550.0, 630.0)
    metrics = json.loads((run_config(cfg) / "metrics.json").read_text())
    assert metrics["psf_method"] == "wave" and metrics["layer_spacing_D"] == pytest.approx(2.91e-4 / 4e-3, rel=0.3)
    with pytest.raises(ConfigError, match=r"optics.wavelengths_nm\[1\]: expected a number"):
        load_config({"optics": {"wavelengths_nm": [480, "green"]}})
    with pytest.raises(ValueError, match="wavelengths_nm"):  # polychromatic needs wave optics: a clear error
        run_config(load_config({"name": "h", "output_dir": str(tmp_path), "scene": {"name": "room", "downsample": 8},
                                "optics": {"wavelengths_nm": [480, 630]}}))


def test_an_aged_eye_focuses_where_it_can(tmp_path):
    """eye.age_years makes rendering.focus_m a target: a −3 D myope asked for 0.4 m (beyond its far
    point at 0.33 m) stays relaxed; the run records the choice and warns about the limit."""
    cfg = load_config({"name": "aged", "output_dir": str(tmp_path), "eye": {"preset": "myopia-3D", "age_years": 60},
                       "scene": {"name": "eye-chart", "downsample": 4}, "optics": {"n_rays": 20000},
                       "rendering": {"focus_m": 0.4}})
    root = run_config(cfg)
    focus = json.loads((root / "metrics.json").read_text())["focus"]
    assert focus["limited_by"] == "far point" and focus["accommodation_D"] == 0.0 and focus["focus_m"] == "inf"
    assert "accommodation: target 0.4 m" in (root / "run.log").read_text()
    with pytest.raises(ConfigError, match="eye.age_years"):
        load_config({"eye": {"age_years": 200}})
