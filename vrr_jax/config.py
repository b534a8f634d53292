"""Typed, validated run configurations and the ``vrr run`` runner.

A config is YAML with the sections below (every key optional; unknown keys are errors that name
the key). ``key=value`` overrides use dotted paths (``rendering.focus_m=0.5``) and YAML values. A
``sweep:`` block maps dotted keys to lists; the runner renders every combination into its own
sub-folder and collects one ``sweep.csv`` table.

.. code-block:: yaml

    name: room-lasik
    seed: 0
    output_dir: runs
    eye: {preset: lasik-post}          # or {file: eye.json}; pupil_diameter_mm to crop the pupil
    scene: {name: room}                # room | eye-chart | motorcycle | {file: in.exr} (+ depth, fov_deg)
    optics: {psf_method: histogram, n_rays: 1000000}
    rendering: {focus_m: 1.5, max_layers: 24, soft_layers: true, normalize: true, fill_hidden: true}
    sweep: {rendering.focus_m: [0.5, 1.5, 4.0]}

Each run folder holds ``config.yaml`` (resolved), ``versions.json``, ``image.png`` (sRGB),
``image.exr`` (linear + depth) and ``metrics.json``. An existing folder is never overwritten
unless ``overwrite=True`` (``--overwrite``).
"""

from __future__ import annotations

import csv
import dataclasses
import difflib
import itertools
import json
import math
import time
import types
import typing
from pathlib import Path
from typing import Any

__all__ = ["RunConfig", "load_config", "apply_overrides", "run_config", "ConfigError"]


class ConfigError(ValueError):
    """A config that does not validate; the message names the key."""


@dataclasses.dataclass
class EyeConfig:
    preset: str | None = "lasik-post"
    file: str | None = None
    pupil_diameter_mm: float | None = None


@dataclasses.dataclass
class SceneConfig:
    name: str | None = "room"
    file: str | None = None
    depth: str | None = None
    depth_scale_m: float | None = None
    fov_deg: float | None = None


@dataclasses.dataclass
class OpticsConfig:
    psf_method: str = "histogram"
    n_rays: int | None = None


@dataclasses.dataclass
class RenderingConfig:
    focus_m: float = math.inf
    max_layers: int = 24
    layer_spacing_D: float | None = None
    soft_layers: bool = True
    normalize: bool = True
    fill_hidden: bool = True


@dataclasses.dataclass
class RunConfig:
    name: str = "run"
    seed: int = 0
    output_dir: str = "runs"
    eye: EyeConfig = dataclasses.field(default_factory=EyeConfig)
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    optics: OpticsConfig = dataclasses.field(default_factory=OpticsConfig)
    rendering: RenderingConfig = dataclasses.field(default_factory=RenderingConfig)
    sweep: dict[str, list] = dataclasses.field(default_factory=dict)


def _coerce(value: Any, kind: Any, path: str) -> Any:
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], path)
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, str) and value.lower() in ("inf", "infinity", ".inf"):
            return math.inf
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {value!r}")
        return {str(k): list(v) if isinstance(v, (list, tuple)) else [v] for k, v in value.items()}
    if dataclasses.is_dataclass(kind):
        return _build(kind, value, path)
    return value


def _build(cls, data: Any, path: str = ""):
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'config'}: expected a mapping, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"unknown config key {(path + '.' if path else '') + str(key)!r}{hint}")
    kwargs = {k: _coerce(v, hints[k], (path + "." if path else "") + k) for k, v in data.items()}
    return cls(**kwargs)


def load_config(source: str | Path | dict, overrides: list[str] | tuple[str, ...] = ()) -> RunConfig:
    """Read a YAML file (or a dict), apply ``key=value`` overrides, validate."""
    import yaml

    if isinstance(source, dict):
        data = source
    else:
        path = Path(source)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such config file")
        data = yaml.safe_load(path.read_text()) or {}
    data = apply_overrides(data, overrides)
    config = _build(RunConfig, data)
    for key in config.sweep:
        _lookup(config, key)  # every swept key must exist
    return config


def apply_overrides(data: dict, overrides) -> dict:
    """``["rendering.focus_m=0.5", ...]`` → nested dict updates (values parsed as YAML)."""
    import copy

    import yaml

    data = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not key=value")
        key, raw = item.split("=", 1)
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {key!r}: {part!r} is not a section")
        node[parts[-1]] = yaml.safe_load(raw)
    return data


def _lookup(config: RunConfig, dotted: str):
    node: Any = config
    for part in dotted.split("."):
        if not dataclasses.is_dataclass(node) or part not in {f.name for f in dataclasses.fields(node)}:
            raise ConfigError(f"unknown config key {dotted!r} in sweep")
        node = getattr(node, part)
    return node


def _as_dict(config: RunConfig) -> dict:
    def clean(x):
        if isinstance(x, float) and math.isinf(x):
            return "inf"
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x

    return clean(dataclasses.asdict(config))


def _resolve_scene(cfg: SceneConfig):
    from . import io, scenes

    if cfg.file:
        image, depth = io.read_rgbd(cfg.file, cfg.depth, depth_scale_m=cfg.depth_scale_m)
        if cfg.fov_deg is None:
            raise ConfigError("scene.fov_deg is required for a scene read from a file")
        return image, depth, cfg.fov_deg
    image, depth, fov = scenes.load_scene(cfg.name)
    return image, depth, cfg.fov_deg or fov


def _resolve_eye(cfg: EyeConfig):
    from .eye import Eye, preset

    eye = Eye.load(cfg.file) if cfg.file else preset(cfg.preset or "aberration-free")
    return eye.with_pupil(cfg.pupil_diameter_mm) if cfg.pupil_diameter_mm else eye


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for pkg in ("vrr_jax", "jax", "jaxlib", "numpy", "equinox", "optimistix", "scikit-image", "OpenEXR"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def _run_one(config: RunConfig, folder: Path) -> dict:
    import jax
    import numpy as np
    import yaml

    from . import io
    from .render import render_layers

    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text(yaml.safe_dump(_as_dict(config), sort_keys=False))
    (folder / "versions.json").write_text(json.dumps(_versions(), indent=2))
    image, depth, fov = _resolve_scene(config.scene)
    eye = _resolve_eye(config.eye)
    r = config.rendering
    t0 = time.perf_counter()
    out, info = render_layers(image, depth, eye, fov_deg=fov, focus_m=r.focus_m, psf_method=config.optics.psf_method,
                              n_rays=config.optics.n_rays, key=jax.random.key(config.seed), max_layers=r.max_layers,
                              layer_spacing_D=r.layer_spacing_D, soft_layers=r.soft_layers, normalize=r.normalize,
                              fill_hidden=r.fill_hidden, on_clip="warn")
    out = np.asarray(jax.block_until_ready(out))
    seconds = time.perf_counter() - t0
    io.write_png(folder / "image.png", out)
    io.write_exr(folder / "image.exr", out, depth)
    metrics = {
        "seconds_with_compilation": seconds,
        "layers_used": int(len(info.used_layers)),
        "layer_spacing_D": float(info.plan.spacing_D),
        "pixel_arcmin": float(info.pixel_arcmin),
        "psf_size": int(info.psfs.psfs.shape[-1]),
        "psf_lost_fraction_max": float(np.max(np.asarray(info.psfs.lost_fraction))),
        "mean_linear_intensity": float(out.mean()),
    }
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def run_config(config: RunConfig, *, overwrite: bool = False) -> Path:
    """Run ``config`` (and its sweep) into ``output_dir/name``; return that folder."""
    import shutil

    root = Path(config.output_dir) / config.name
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) or choose another name")
        shutil.rmtree(root)
    if not config.sweep:
        _run_one(config, root)
        return root
    keys = list(config.sweep)
    rows = []
    for i, values in enumerate(itertools.product(*(config.sweep[k] for k in keys))):
        data = apply_overrides(_as_dict(config), [f"{k}={json.dumps(v)}" for k, v in zip(keys, values)])
        data["sweep"] = {}
        single = _build(RunConfig, data)
        metrics = _run_one(single, root / f"{i:03d}")
        rows.append({**dict(zip(keys, values)), **metrics, "folder": f"{i:03d}"})
    with (root / "sweep.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return root
