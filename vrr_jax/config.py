"""Typed, validated run configurations (YAML) for ``vrr run``: the schema, loading and overrides.

A config is YAML with the sections below (every key optional; unknown keys are errors that name
the key). ``optics``, ``rendering`` and ``fitting`` hold the flat names of
:mod:`vrr_jax.settings` (types, defaults and validation come from there: one set of defaults for
configs, the CLI and the Python API). ``key=value`` overrides use dotted paths
(``rendering.focus_m=0.5``) and YAML values; an overridden run is named
``<name>+rendering.focus_m=0.5`` (:func:`run_name`) unless the overrides set ``name=``. A
``sweep:`` block maps dotted keys to lists; the runner renders every combination into its own
sub-folder and collects one ``sweep.csv`` table.

.. code-block:: yaml

    name: room-lasik
    seed: 0
    output_dir: runs
    eye: {preset: lasik-post}          # or {file: eye.json}, or {population: stats.json, population_size: 8};
                                       # + age_years: 45 (focus_m is then a target), spectacles: true;
                                       # or {aberrometer: {spots: img.mat, reference: flat.mat, dark: dark.mat,
                                       #   pixel_size_um: 7.4, focal_length_mm: 18, pupil_diameter_mm: 4,
                                       #   pupil_centre: reference, n_max: 5, wavelength_nm: 632.8}}
    scene: {name: room, downsample: 1} # room | eye-chart | motorcycle | {file: in.exr} (+ depth, fov_deg)
    optics: {psf_method: histogram, n_rays: 1000000, tolerance: 0.005}   # "auto" for psf_method / n_rays;
                                       # pupil_diameter_mm, wavelengths_nm + spectral_weights (wave),
                                       # stiles_crawford: true
    rendering: {focus_m: 1.5, max_layers: 24, layer_spacing_D: null, soft_layers: true}  # spacing "auto";
                                       # layer_chunk / cohort_batch_size: memory (default: from the frame size);
                                       # channel_wavelengths_nm: [610, 550, 465] — each channel its own PSFs;
                                       # channel_tca_arcmin: [x1, y1, x2, y2, x3, y3] — transverse chromatic offsets
    fitting: {enabled: false, n_max: 2, noise_level: 0.01}   # fit the eye back from a simulated photo
    sampling: {n_steps: 0, n_walkers: null, prior: null, moves: laplace}  # emcee posterior of that fit;
                                       # n_walkers null: 32, or 2 per parameter where that is more
    sweep: {rendering.focus_m: [0.5, 1.5, 4.0]}

Running a config (``vrr run``, :func:`vrr_jax.runner.run_config`) is :mod:`vrr_jax.runner`'s job.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import types
import typing
from pathlib import Path
from typing import Any

from .settings import (AUTO, MAX_CHAIN_STEPS, MAX_POPULATION, MAX_WALKERS, POSTERIOR_MOVES, PSF_FLAT_NAMES, Auto,
                       FitSettings, PSFSettings, RenderSettings, SettingsError)

__all__ = ["RunConfig", "load_config", "render_settings", "fit_settings", "run_name", "apply_overrides", "config_from_dict", "config_to_dict", "validate_config",
           "check_run_name", "ConfigError"]


class ConfigError(ValueError):
    """A config that does not validate; the message names the key."""


@dataclasses.dataclass
class AberrometerConfig:
    """eye.aberrometer: the eye measured from Shack–Hartmann frames (vrr_jax.shack_hartmann.slopes_from_spots,
    then a Zernike fit to n_max at wavelength_nm). Options left null take slopes_from_spots's defaults."""

    spots: str | None = None  # spot frame: .npy, .png/.tif, .mat (FILE.mat:VARIABLE)
    reference: str | None = None  # flat-wavefront reference frame
    dark: str | None = None
    reference_dark: str | None = None
    pixel_size_um: float | None = None
    focal_length_mm: float | None = None
    pupil_diameter_mm: float | None = None  # the Zernike normalisation pupil
    lenslet_pitch_mm: float | None = None
    lenslet_layout: str | None = None
    pupil_centre: str | list[float] | None = None  # image | reference | [x_mm, y_mm]
    electrons_per_count: float | None = None
    reference_frames: float | None = None
    n_max: int = 6
    wavelength_nm: float = 550.0


@dataclasses.dataclass
class EyeConfig:
    preset: str | None = "lasik-post"
    file: str | None = None
    population: str | None = None  # population statistics file (Thibos-2002 JSON): draw virtual eyes
    population_size: int = 1
    n_max: int | None = None  # truncate drawn eyes to this radial order
    pupil_diameter_mm: float | None = None
    # Accommodation (vrr_jax.accommodation): with age_years, rendering.focus_m is the *target* the
    # eye tries to focus (its far point, Hofstetter amplitude and lag decide what it reaches)
    age_years: float | None = None
    accommodation_lag_per_D: float = 0.0
    spectacles: bool = False  # behind a full correction of the eye's second-order refraction
    aberrometer: AberrometerConfig | None = None  # the eye measured from Shack–Hartmann frames instead


@dataclasses.dataclass
class SceneConfig:
    name: str | None = "room"
    file: str | None = None
    depth: str | None = None
    depth_scale_m: float | None = None
    fov_deg: float | None = None
    downsample: int = 1  # block-average by this factor (image; depth through its vergence)


def _section(name: str, doc: str, extra: list, settings_cls, flat_names: tuple[str, ...]):
    """A config section: its own ``extra`` fields plus flat-named settings fields whose types and
    defaults are read from ``settings_cls`` (:mod:`vrr_jax.settings`: each default written once)."""
    defaults = settings_cls().flat()
    hints = {**typing.get_type_hints(PSFSettings), **typing.get_type_hints(RenderSettings),
             **typing.get_type_hints(FitSettings)}
    psf_field = {flat: field for field, flat in PSF_FLAT_NAMES.items()}
    fields = [(n, hints[psf_field.get(n, n)], dataclasses.field(default=defaults[n])) for n in flat_names]
    cls = dataclasses.make_dataclass(name, [*extra, *fields])
    cls.__doc__ = doc
    cls.__module__ = __name__
    return cls


_PSF_FLAT = tuple(PSF_FLAT_NAMES.get(f.name, f.name) for f in dataclasses.fields(PSFSettings))
OPTICS_SETTINGS = _PSF_FLAT + ("tolerance",)  # → RenderSettings (with RENDERING_SETTINGS)
RENDERING_SETTINGS = tuple(f.name for f in dataclasses.fields(RenderSettings) if f.name not in ("psf", "tolerance"))
FITTING_SETTINGS = (tuple(f.name for f in dataclasses.fields(FitSettings) if f.name != "render")
                    + ("psf_method", "n_rays", "psf_size", "pupil_samples"))  # → FitSettings

OpticsConfig = _section("OpticsConfig", "optics: the PSF settings (vrr_jax.settings.PSFSettings, flat names) and "
                        "auto's tolerance; pupil_diameter_mm renders at a smaller pupil than measured.",
                        [("pupil_diameter_mm", float | None, dataclasses.field(default=None))], RenderSettings,
                        OPTICS_SETTINGS)
RenderingConfig = _section("RenderingConfig", "rendering: where the eye focuses, the layer settings "
                           "(vrr_jax.settings.RenderSettings) and eyes per compiled call of a population run.",
                           [("focus_m", float, dataclasses.field(default=math.inf)),
                            ("cohort_batch_size", int | None, dataclasses.field(default=None))], RenderSettings,
                           RENDERING_SETTINGS)
FittingConfig = _section("FittingConfig", "fitting: fit the eye back from a photo (observed) or, by default, from "
                         "the fitting model's own render plus noise_level (a self-consistency check); the fit "
                         "settings (vrr_jax.settings.FitSettings, flat names).",
                         [("enabled", bool, dataclasses.field(default=False)),
                          ("observed", str | None, dataclasses.field(default=None)),
                          ("noise_level", float, dataclasses.field(default=0.01)),
                          ("weights", str | None, dataclasses.field(default=None)),
                          ("camera_psf", str | None, dataclasses.field(default=None)),
                          ("camera_mtf", str | None, dataclasses.field(default=None))], FitSettings, FITTING_SETTINGS)


def render_settings(config: "RunConfig") -> RenderSettings:
    """The :class:`~vrr_jax.settings.RenderSettings` of a config's ``optics`` and ``rendering`` sections."""
    flat = {n: getattr(config.optics, n) for n in OPTICS_SETTINGS}
    flat.update({n: getattr(config.rendering, n) for n in RENDERING_SETTINGS})
    section = {**{n: "optics" for n in OPTICS_SETTINGS}, **{n: "rendering" for n in RENDERING_SETTINGS}}
    try:
        return RenderSettings().replace_flat(**flat)
    except SettingsError as err:
        raise ConfigError(f"{section.get(err.field, 'optics')}.{err}") from None


def fit_settings(config: "RunConfig") -> FitSettings:
    """The :class:`~vrr_jax.settings.FitSettings` of a config's ``fitting`` section."""
    try:
        return FitSettings().replace_flat(**{n: getattr(config.fitting, n) for n in FITTING_SETTINGS})
    except SettingsError as err:
        raise ConfigError(f"fitting.{err}") from None


@dataclasses.dataclass
class SamplingConfig:
    n_steps: int = 0  # step budget (0: no sampling); stops earlier once the chain is 50 τ long
    n_walkers: int | None = None  # None: settings.default_walkers (32, or 2 per parameter where more)
    prior: str | None = None  # population statistics file for a population prior; None: flat
    moves: str = POSTERIOR_MOVES[0]  # "laplace", "de" or "stretch" (vrr_jax.posterior)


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
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return int(value)
    if kind is float:
        if isinstance(value, str) and value.lower() in ("inf", "infinity", ".inf"):
            return math.inf
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if kind is Auto:
        if value is AUTO or value == "auto":
            return AUTO
        raise ConfigError(f"{path}: expected 'auto', got {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{path}: expected one of {', '.join(repr(a) for a in args)}, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        items = [_coerce(v, args[0], f"{path}[{i}]") for i, v in enumerate(value)] if args else list(value)
        return tuple(items) if origin is tuple else items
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

    if isinstance(source, dict):
        data = source
    else:
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such config file")
        if path.stat().st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{path}: {path.stat().st_size:,} bytes; a config is at most {MAX_CONFIG_BYTES:,}")
        try:
            data = _load_yaml(path.read_text(), str(path), "not a YAML config") or {}
        except UnicodeDecodeError as err:
            raise ConfigError(f"{path}: not a YAML config ({str(err).splitlines()[0]})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a config is a YAML mapping of sections, got {type(data).__name__}")
    data = apply_overrides(data, overrides)
    if overrides and not any(item.split("=", 1)[0].strip() == "name" for item in overrides):
        data["name"] = run_name(str(data.get("name", RunConfig.name)), overrides)
    config = config_from_dict(data)
    for key in config.sweep:
        _lookup(config, key)  # every swept key must exist
    return config


def apply_overrides(data: dict, overrides) -> dict:
    """``["rendering.focus_m=0.5", ...]`` → nested dict updates (values parsed as YAML)."""
    import copy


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
        node[parts[-1]] = _load_yaml(raw, f"override {key.strip()!r}")
    return data


MAX_CONFIG_BYTES = 1 << 20  # a config file (YAML) is at most 1 MiB
MAX_CONFIG_VALUES = 100_000  # ... and expands to at most this many values (YAML aliases counted each time)
MAX_SWEEP_POINTS = 1000  # runs of one sweep (the product of its lists' lengths)


def _load_yaml(text: str, source: str, bad: str = "not valid YAML"):
    """``yaml.safe_load`` with its errors as :class:`ConfigError` and the expansion bounded: aliases
    are references, so a kilobyte of nested aliases stands for billions of values; every value is
    counted each time it is reachable, and the walk stops at :data:`MAX_CONFIG_VALUES`."""
    import yaml

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{source}: {bad} ({' '.join(str(err).split())[:200]})") from None
    count = 0
    stack = [data]
    while stack:
        node = stack.pop()
        count += 1
        if count > MAX_CONFIG_VALUES:
            raise ConfigError(f"{source}: expands to more than {MAX_CONFIG_VALUES:,} values (nested YAML aliases?); "
                              f"a config is a few hundred")
        if isinstance(node, dict):
            stack.extend(node.keys())
            stack.extend(node.values())
        elif isinstance(node, (list, tuple)):
            stack.extend(node)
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


def run_name(base: str, overrides) -> str:
    """The run name of ``base`` with ``key=value`` overrides: ``base+key=value+…`` (the value's
    characters outside the safe set become ``_``), so an override never collides with the run it
    varies; ``output_dir`` is not part of it (a folder is no variation, and no path enters a name). A ``name=...`` override names the run instead (applied by :func:`load_config`). Names
    longer than 128 characters keep their first 115 and a 12-digit hash of the rest."""
    import hashlib

    parts = []
    for item in overrides:
        key, _, raw = item.partition("=")
        if key.strip() in ("output_dir", "name"):  # where a run goes is not what it varies (no paths in names)
            continue
        parts.append(key.strip() + "=" + "".join(ch if ch in _NAME_CHARS else "_" for ch in raw.strip()))
    name = "+".join([base, *parts])
    if len(name) > 128:
        name = name[:115] + "-" + hashlib.sha1(name.encode()).hexdigest()[:12]
    return name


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


def _existing_file(key: str, value, *, builtin_ok: bool = False) -> None:
    from .population import builtin_statistics, is_builtin

    if builtin_ok and is_builtin(value):
        try:
            builtin_statistics(value)
        except ValueError as err:
            raise ConfigError(f"{key}: {err}") from None
        return
    if value is not None and not Path(value).is_file():
        raise ConfigError(f"{key}: no such file {value!r}")


def _validate_aberrometer(e: EyeConfig) -> None:
    """eye.aberrometer: the frames exist, the geometry is given and positive, the options are valid."""
    from .io import split_mat_variable
    from .lenslet_lattice import LAYOUTS

    a = e.aberrometer
    _require(e.file is None and e.population is None, "eye.aberrometer", "the only source of the eye (not with "
             "eye.file or eye.population)", "both")
    for key in ("spots", "reference", "pixel_size_um", "focal_length_mm", "pupil_diameter_mm"):
        _require(getattr(a, key) is not None, f"eye.aberrometer.{key}", "given", None)
    for key in ("spots", "reference", "dark", "reference_dark"):
        value = getattr(a, key)
        _existing_file(f"eye.aberrometer.{key}", None if value is None else split_mat_variable(value)[0])
    for key in ("pixel_size_um", "focal_length_mm", "pupil_diameter_mm", "lenslet_pitch_mm", "electrons_per_count",
                "wavelength_nm"):
        _positive(f"eye.aberrometer.{key}", getattr(a, key))
    _require(a.reference_frames is None or a.reference_frames >= 1, "eye.aberrometer.reference_frames",
             "a number >= 1 (inf: a noise-free reference)", a.reference_frames)
    _require(a.lenslet_layout in (None, "auto", *LAYOUTS), "eye.aberrometer.lenslet_layout",
             f"one of {['auto', *LAYOUTS]}", a.lenslet_layout)
    c = a.pupil_centre
    _require(c is None or c in ("image", "reference") or (isinstance(c, list) and len(c) == 2
             and all(math.isfinite(v) for v in c)), "eye.aberrometer.pupil_centre",
             "'image', 'reference' or [x_mm, y_mm]", c)
    _require(1 <= a.n_max <= 10, "eye.aberrometer.n_max", "an integer in [1, 10]", a.n_max)


def validate_config(config: RunConfig) -> RunConfig:
    """Check every value of ``config`` (names, choices, ranges, input files) — before a run writes
    anything. Raises :class:`ConfigError` naming the key."""
    from .eye import PRESETS
    from .scenes import SCENES

    check_run_name(config.name)
    _require(config.seed >= 0, "seed", "a non-negative integer", config.seed)
    _require(bool(config.output_dir), "output_dir", "a folder", config.output_dir)
    e, sc, o, r, f, sa = (config.eye, config.scene, config.optics, config.rendering, config.fitting,
                          config.sampling)
    if e.file is None and e.population is None and e.preset is not None:
        _require(e.preset in PRESETS, "eye.preset", f"one of {sorted(PRESETS)}", e.preset)
    _existing_file("eye.file", e.file)
    _existing_file("eye.population", e.population, builtin_ok=True)
    _require(e.population_size >= 1, "eye.population_size", "an integer >= 1", e.population_size)
    _require(e.n_max is None or e.n_max >= 1, "eye.n_max", "an integer >= 1", e.n_max)
    _positive("eye.pupil_diameter_mm", e.pupil_diameter_mm)
    _require(e.age_years is None or 0 <= e.age_years <= 120, "eye.age_years", "an age between 0 and 120", e.age_years)
    _require(0 <= e.accommodation_lag_per_D < 1, "eye.accommodation_lag_per_D", "a fraction in [0, 1)",
             e.accommodation_lag_per_D)
    if e.aberrometer is not None:
        _validate_aberrometer(e)
    if sc.file is None:
        _require(sc.name in SCENES, "scene.name", f"one of {list(SCENES)} (or scene.file)", sc.name)
    else:
        _existing_file("scene.file", sc.file)
        _require(sc.fov_deg is not None, "scene.fov_deg", "the field of view of scene.file (degrees)", sc.fov_deg)
    _existing_file("scene.depth", sc.depth)
    _positive("scene.depth_scale_m", sc.depth_scale_m)
    _require(sc.fov_deg is None or 0 < sc.fov_deg < 180, "scene.fov_deg", "degrees in (0, 180)", sc.fov_deg)
    _require(sc.downsample >= 1, "scene.downsample", "an integer >= 1", sc.downsample)
    _positive("optics.pupil_diameter_mm", o.pupil_diameter_mm)
    render_settings(config)  # every optics / rendering setting, validated once (vrr_jax.settings)
    _positive("rendering.focus_m", r.focus_m, allow_inf=True)
    _require(r.cohort_batch_size is None or r.cohort_batch_size >= 1, "rendering.cohort_batch_size",
             "an integer >= 1", r.cohort_batch_size)
    _existing_file("fitting.observed", f.observed)
    _positive("fitting.noise_level", f.noise_level, allow_zero=True)
    fit = fit_settings(config)
    _require(fit.sharp_supersample == 1, "fitting.sharp_supersample",
             "1 in a run (its photo has the scene's pixels; vrr fit-image --sharp-supersample or the API take a sharp "
             "image finer than the photo)", f.sharp_supersample)
    try:
        fit.error_model()  # an AUTO error model must have its calibration (e.g. unmodelled_orders at k = 1)
    except SettingsError as err:
        raise ConfigError(f"fitting.{err}") from None
    _existing_file("fitting.weights", f.weights)
    _existing_file("fitting.camera_psf", f.camera_psf)
    _existing_file("fitting.camera_mtf", f.camera_mtf)
    _require(f.camera_psf is None or f.camera_mtf is None, "fitting.camera_psf",
             "no fitting.camera_mtf beside it (one measured camera)", f.camera_psf)
    _require(sa.n_steps >= 0, "sampling.n_steps", "an integer >= 0", sa.n_steps)
    _require(sa.n_walkers is None or sa.n_walkers >= 2, "sampling.n_walkers", "an integer >= 2 or null",
             sa.n_walkers)
    _require(sa.moves in POSTERIOR_MOVES, "sampling.moves", ", ".join(POSTERIOR_MOVES[:-1]) + " or " + POSTERIOR_MOVES[-1],
             sa.moves)
    _existing_file("sampling.prior", sa.prior, builtin_ok=True)
    points = 1
    for key, values in config.sweep.items():
        _require(len(values) >= 1, f"sweep.{key}", "a non-empty list", values)
        points *= len(values)
    _require(points <= MAX_SWEEP_POINTS, "sweep", f"at most {MAX_SWEEP_POINTS} combinations (split a larger study "
             f"into several runs)", f"{points:,} combinations")
    _require(e.population_size <= MAX_POPULATION, "eye.population_size", f"an integer in [1, {MAX_POPULATION}]",
             e.population_size)
    _require(sc.downsample <= 64, "scene.downsample", "an integer in [1, 64]", sc.downsample)
    _require(0 <= config.seed < 2**63, "seed", "an integer in [0, 2^63)", config.seed)
    _require(sa.n_steps <= MAX_CHAIN_STEPS, "sampling.n_steps", f"an integer in [0, {MAX_CHAIN_STEPS:,}]", sa.n_steps)
    _require(sa.n_walkers is None or sa.n_walkers <= MAX_WALKERS, "sampling.n_walkers", f"an integer in [2, {MAX_WALKERS:,}]", sa.n_walkers)
    _require(sa.n_steps == 0 or f.enabled, "sampling.n_steps", "0 unless fitting.enabled: true (the posterior is "
             "around a fit)", sa.n_steps)
    return config


def config_to_dict(config: RunConfig) -> dict:
    """The plain-dict (YAML-ready) form of a config; infinities become ``"inf"``."""
    def clean(x):
        if x is AUTO:
            return "auto"
        if isinstance(x, tuple):
            return [clean(v) for v in x]
        if isinstance(x, float) and math.isinf(x):
            return "inf"
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x

    return clean(dataclasses.asdict(config))
