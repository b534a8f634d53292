"""Typed configs: validation names the bad key, overrides, sweeps, no silent overwrite."""

import json
import math

import pytest

from vrr_jax.cli import main
from vrr_jax.config import ConfigError, load_config, run_config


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
    assert main(["run", str(path), "rendering.focus_m=inf"]) == 0
    assert (tmp_path / "one" / "image.exr").exists()
    assert main(["run", str(path)]) == 2  # exists: refuses
    assert "exists" in capsys.readouterr().err
