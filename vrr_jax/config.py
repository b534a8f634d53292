"""Typed, validated run configurations (YAML) for ``vrr run``: the schema, loading and overrides.

A config is YAML with the sections below (every key optional; unknown keys are errors that name
the key). ``key=value`` overrides use dotted paths (``rendering.focus_m=0.5``) and YAML values. A
``sweep:`` block maps dotted keys to lists; the runner renders every combination into its own
sub-folder and collects one ``sweep.csv`` table.

.. code-block:: yaml

    name: room-lasik
    seed: 0
    output_dir: runs
    eye: {preset: lasik-post}          # or {file: eye.json}, or {population: stats.json, population_size: 8}
    scene: {name: room, downsample: 1} # room | eye-chart | motorcycle | {file: in.exr} (+ depth, fov_deg)
    optics: {psf_method: histogram, n_rays: 1000000, tolerance: 0.005}   # "auto" for psf_method / n_rays;
                                       # pupil_diameter_mm, wavelengths_nm + spectral_weights (wave)
    rendering: {focus_m: 1.5, max_layers: 24, layer_spacing_D: null, soft_layers: true}  # spacing "auto";
                                       # layer_chunk / cohort_batch_size: memory (default: from the frame size)
    fitting: {enabled: false, n_max: 2, noise_level: 0.01}   # fit the eye back from a simulated photo
    sampling: {n_steps: 0, n_walkers: 32, prior: null}       # emcee posterior of that fit
    sweep: {rendering.focus_m: [0.5, 1.5, 4.0]}

Running a config (``vrr run``, :func:`vrr_jax.runner.run_config`) is :mod:`vrr_jax.runner`'s job.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from pathlib import Path
from typing import Any

__all__ = ["RunConfig", "load_config", "apply_overrides", "config_from_dict", "config_to_dict", "validate_config",
           "check_run_name", "ConfigError"]


class ConfigError(ValueError):
    """A config that does not validate; the message names the key."""


@dataclasses.dataclass
class EyeConfig:
    preset: str | None = "lasik-post"
    file: str | None = None
    population: str | None = None  # population statistics file (Thibos-2002 JSON): draw virtual eyes
    population_size: int = 1
    n_max: int | None = None  # truncate drawn eyes to this radial order
    pupil_diameter_mm: float | None = None


@dataclasses.dataclass
class SceneConfig:
    name: str | None = "room"
    file: str | None = None
    depth: str | None = None
    depth_scale_m: float | None = None
    fov_deg: float | None = None
    downsample: int = 1  # block-average by this factor (image; depth through its vergence)


@dataclasses.dataclass
class OpticsConfig:
    psf_method: str = "histogram"  # histogram | splat | wave | auto
    n_rays: int | str | None = None  # or "auto"
    psf_size: int | None = None
    tolerance: float = 0.005  # for auto: RMS render error relative to the image contrast
    pupil_diameter_mm: float | None = None  # render at a smaller pupil than the eye was measured over
    wavelengths_nm: list[float] | None = None  # polychromatic (wave optics), relative to the eye's wavelength
    spectral_weights: list[float] | None = None


@dataclasses.dataclass
class RenderingConfig:
    focus_m: float = math.inf
    max_layers: int = 24
    layer_spacing_D: float | str | None = None  # or "auto"
    soft_layers: bool = True
    exact_depths: bool = True  # a scene with few distinct depths gets one layer at each (vrr_jax.layers)
    normalize: bool = True
    fill_hidden: bool = True
    layer_chunk: int | None = None  # layers per compiled call (None: chosen from the frame size to bound memory)
    cohort_batch_size: int | None = None  # eyes per compiled call of a population run (None: from memory)


@dataclasses.dataclass
class FittingConfig:
    enabled: bool = False
    observed: str | None = None  # a photo to fit; default: the scene rendered by the fitting model + noise_level
    noise_level: float = 0.01
    n_max: int = 2
    psf_method: str = "auto"  # auto (wave where it can sample the blur, else splat) | wave | splat
    n_rays: int = 20_000
    noise_sigma: float | None = None  # None: fitted
    border: str = "auto"  # auto | keep: leave out pixels the blur reaches from beyond the frame
    depth_edges: str = "exclude"  # exclude | keep: leave out the blur band around depth discontinuities
    weights: str | None = None  # per-pixel weights of the photo (.npy or grey PNG/TIFF)


@dataclasses.dataclass
class SamplingConfig:
    n_steps: int = 0  # 0: no sampling
    n_walkers: int = 32
    prior: str | None = None  # population statistics file for a population prior; None: flat


@dataclasses.dataclass
class RunConfig:
    name: str = "run"
    seed: int = 0
    output_dir: str = "runs"
    eye: EyeConfig = dataclasses.field(default_factory=EyeConfig)
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    optics: OpticsConfig = dataclasses.field(default_factory=OpticsConfig)
    rendering: RenderingConfig = dataclasses.field(default_factory=RenderingConfig)
    fitting: FittingConfig = dataclasses.field(default_factory=FittingConfig)
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    sweep: dict[str, list] = dataclasses.field(default_factory=dict)


def _coerce(value: Any, kind: Any, path: str) -> Any:
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:  # Optional[X]: X's own message
            return _coerce(value, inner[0], path)
        errors = []
        for option in inner:  # the first type that accepts the value
            try:
                return _coerce(value, option, path)
            except ConfigError as err:
                errors.append(str(err).split(": ", 1)[-1].split(", got ")[0].removeprefix("expected "))
        raise ConfigError(f"{path}: expected " + " or ".join(errors) + f", got {value!r}")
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
        if path.endswith(("n_rays", "layer_spacing_D")) and value != "auto":
            raise ConfigError(f"{path}: expected 'auto', got {value!r}")
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        return [_coerce(v, args[0], f"{path}[{i}]") for i, v in enumerate(value)] if args else list(value)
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
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such config file")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except (yaml.YAMLError, UnicodeDecodeError) as err:
            raise ConfigError(f"{path}: not a YAML config ({str(err).splitlines()[0]})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a config is a YAML mapping of sections, got {type(data).__name__}")
    data = apply_overrides(data, overrides)
    config = config_from_dict(data)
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


def config_from_dict(data: dict) -> RunConfig:
    """Validate a nested dict (no overrides, no sweep-key check) into a :class:`RunConfig`."""
    config = _build(RunConfig, data)
    validate_config(config)
    return config


_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-+=,")


def check_run_name(name: str) -> str:
    """A run name is one safe path component: letters, digits and ``. _ - + = ,``, not starting
    with a dot (so never ``.``/``..``, a hidden folder or a path), at most 128 characters."""
    if not name or len(name) > 128 or name.startswith(".") or not set(name) <= _NAME_CHARS:
        raise ConfigError(f"name: {name!r} is not a safe run-folder name (letters, digits and . _ - + = , only, "
                          f"not starting with '.', at most 128 characters)")
    return name


def _require(ok: bool, key: str, what: str, value) -> None:
    if not ok:
        raise ConfigError(f"{key}: expected {what}, got {value!r}")


def _positive(key: str, value, *, allow_inf: bool = False, allow_zero: bool = False) -> None:
    if value is None:
        return
    ok = (value >= 0 if allow_zero else value > 0) and (math.isfinite(value) or (allow_inf and value == math.inf))
    _require(ok, key, ("a non-negative" if allow_zero else "a positive") + (" number (inf allowed)" if allow_inf
                                                                             else " finite number"), value)


def _existing_file(key: str, value) -> None:
    if value is not None and not Path(value).is_file():
        raise ConfigError(f"{key}: no such file {value!r}")


def validate_config(config: RunConfig) -> RunConfig:
    """Check every value of ``config`` (names, choices, ranges, input files) — before a run writes
    anything. Raises :class:`ConfigError` naming the key."""
    from .eye import PRESETS
    from .psf import METHODS
    from .scenes import SCENES

    check_run_name(config.name)
    _require(config.seed >= 0, "seed", "a non-negative integer", config.seed)
    _require(bool(config.output_dir), "output_dir", "a folder", config.output_dir)
    e, sc, o, r, f, sa = (config.eye, config.scene, config.optics, config.rendering, config.fitting,
                          config.sampling)
    if e.file is None and e.population is None and e.preset is not None:
        _require(e.preset in PRESETS, "eye.preset", f"one of {sorted(PRESETS)}", e.preset)
    _existing_file("eye.file", e.file)
    _existing_file("eye.population", e.population)
    _require(e.population_size >= 1, "eye.population_size", "an integer >= 1", e.population_size)
    _require(e.n_max is None or e.n_max >= 1, "eye.n_max", "an integer >= 1", e.n_max)
    _positive("eye.pupil_diameter_mm", e.pupil_diameter_mm)
    if sc.file is None:
        _require(sc.name in SCENES, "scene.name", f"one of {list(SCENES)} (or scene.file)", sc.name)
    else:
        _existing_file("scene.file", sc.file)
        _require(sc.fov_deg is not None, "scene.fov_deg", "the field of view of scene.file (degrees)", sc.fov_deg)
    _existing_file("scene.depth", sc.depth)
    _positive("scene.depth_scale_m", sc.depth_scale_m)
    _require(sc.fov_deg is None or 0 < sc.fov_deg < 180, "scene.fov_deg", "degrees in (0, 180)", sc.fov_deg)
    _require(sc.downsample >= 1, "scene.downsample", "an integer >= 1", sc.downsample)
    _require(o.psf_method in METHODS + ("auto",), "optics.psf_method", f"one of {list(METHODS) + ['auto']}",
             o.psf_method)
    _require(o.n_rays is None or o.n_rays == "auto" or o.n_rays >= 16, "optics.n_rays", "an integer >= 16 or 'auto'",
             o.n_rays)
    _require(o.psf_size is None or o.psf_size >= 3, "optics.psf_size", "an integer >= 3", o.psf_size)
    _positive("optics.tolerance", o.tolerance)
    _positive("optics.pupil_diameter_mm", o.pupil_diameter_mm)
    for i, v in enumerate(o.wavelengths_nm or ()):
        _require(math.isfinite(v) and 300 <= v <= 1100, f"optics.wavelengths_nm[{i}]", "nanometres in [300, 1100]", v)
    if o.spectral_weights is not None:
        _require(o.wavelengths_nm is not None and len(o.spectral_weights) == len(o.wavelengths_nm),
                 "optics.spectral_weights", "one weight per optics.wavelengths_nm entry", o.spectral_weights)
        _require(all(math.isfinite(w) and w >= 0 for w in o.spectral_weights) and sum(o.spectral_weights) > 0,
                 "optics.spectral_weights", "finite non-negative weights, not all zero", o.spectral_weights)
    if o.wavelengths_nm is not None:
        _require(o.psf_method == "wave", "optics.wavelengths_nm", "optics.psf_method: wave (polychromatic PSFs)",
                 o.psf_method)
    _positive("rendering.focus_m", r.focus_m, allow_inf=True)
    _require(r.max_layers >= 1, "rendering.max_layers", "an integer >= 1", r.max_layers)
    _require(r.layer_chunk is None or r.layer_chunk >= 1, "rendering.layer_chunk", "an integer >= 1", r.layer_chunk)
    _require(r.cohort_batch_size is None or r.cohort_batch_size >= 1, "rendering.cohort_batch_size",
             "an integer >= 1", r.cohort_batch_size)
    if r.layer_spacing_D != "auto":
        _positive("rendering.layer_spacing_D", r.layer_spacing_D)
    _existing_file("fitting.observed", f.observed)
    _positive("fitting.noise_level", f.noise_level, allow_zero=True)
    _require(2 <= f.n_max <= 10, "fitting.n_max", "an integer in [2, 10] (piston and tilt are not fitted)", f.n_max)
    _require(f.psf_method in ("auto", "wave", "splat"), "fitting.psf_method",
             "'auto', 'wave' or 'splat' (differentiable)", f.psf_method)
    _require(f.n_rays >= 16, "fitting.n_rays", "an integer >= 16", f.n_rays)
    _positive("fitting.noise_sigma", f.noise_sigma)
    _require(f.border in ("auto", "keep"), "fitting.border", "'auto' or 'keep'", f.border)
    _require(f.depth_edges in ("exclude", "keep"), "fitting.depth_edges", "'exclude' or 'keep'", f.depth_edges)
    _existing_file("fitting.weights", f.weights)
    _require(sa.n_steps >= 0, "sampling.n_steps", "an integer >= 0", sa.n_steps)
    _require(sa.n_walkers >= 2, "sampling.n_walkers", "an integer >= 2", sa.n_walkers)
    _existing_file("sampling.prior", sa.prior)
    _require(sa.n_steps == 0 or f.enabled, "sampling.n_steps", "0 unless fitting.enabled: true (the posterior is "
             "around a fit)", sa.n_steps)
    return config


def config_to_dict(config: RunConfig) -> dict:
    """The plain-dict (YAML-ready) form of a config; infinities become ``"inf"``."""
    def clean(x):
        if isinstance(x, float) and math.isinf(x):
            return "inf"
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x

    return clean(dataclasses.asdict(config))
