"""Run a :class:`~vrr_jax.config.RunConfig`: render, fit, sample, write the run folder.

Each run folder holds ``config.yaml`` (resolved), ``versions.json``, ``provenance.json`` (command
line, git commit, platform, devices), ``eye.json`` (the eye used; a cohort: ``eyes.json``), ``run.log``
(every warning the run raised), ``image.png`` (sRGB),
``image.exr`` (linear + depth), ``psfs.png`` (the depth PSFs used) and ``metrics.json`` (with
what ``auto`` chose, its predicted error and the concrete settings); a fit adds ``fit.json`` (the
format of :meth:`vrr_jax.inverse.ImageFit.save`, with its ``fit.data.npz``: ``vrr sample`` reads it)
and ``fit.png``, sampling ``posterior.h5`` (emcee's HDF5 chain, as ``vrr sample``) and ``corner.png``; a population of several eyes renders them batched
(:func:`vrr_jax.cohort.render_cohort`, sharded over the available devices) into ``eye_NNN.png``
and a ``contact_sheet.png``; a sweep adds ``sweep.csv`` and a contact sheet of its images.

Data safety (what a run may touch):

* The whole config — every sweep combination — is validated and its input files read *before*
  anything is written; a config error leaves no folder behind.
* The run name is one safe path component (:func:`vrr_jax.config.check_run_name`); the folder is
  ``output_dir/name`` and nothing outside it is ever written or removed.
* The name is claimed for the whole run (``output_dir/.name.lock``, :class:`vrr_jax.safe_files.Claim`):
  a second run of the same name while one is under way is refused at its start.
* A run is written into a hidden partial folder ``output_dir/.name.partial-PID-XXXX`` and renamed
  into place when complete (a sweep's ``sweep.csv`` is its last file) without replacing anything
  (``RENAME_NOREPLACE``): a folder named after the run is always a finished run, and a folder
  someone created under the name while the run was under way is kept — the run lands beside it as
  ``name-2`` and says so. A killed run leaves only its partial folder, which the next run of that
  name removes (its process being gone).
* Every run folder carries a marker file ``.vrr_run`` whose manifest lists every file the run
  wrote, with its size. ``overwrite=True`` (``--overwrite``) replaces an existing folder only if its
  marker is such a manifest and the folder holds nothing else (no file it does not list, no changed
  size, no symbolic link) — checked at the start and again just before the replacement, which
  happens only once the new run is complete. The old run is moved aside (``.name.replaced-PID-…``),
  the new one renamed in, the old one removed; a kill between the two renames is rolled back by the
  next run of that name (the old run is put back).
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import io as _stdio
import itertools
import json
import logging
import os
import shutil
import time
import uuid
from pathlib import Path

from .messages import warn
from .cohort import Cohort
from .config import (ConfigError, EyeConfig, RunConfig, SceneConfig, _lookup, apply_overrides, check_run_name,
                     config_from_dict, config_to_dict, fit_settings, render_settings, validate_config)
from .safe_files import Claim, pid_alive, rename_noreplace

__all__ = ["run_config", "RUN_MARKER"]

RUN_MARKER = ".vrr_run"  # every folder the runner made holds this file; --overwrite replaces nothing else


def _resolve_scene(cfg: SceneConfig):
    import numpy as np

    from . import io, scenes

    if cfg.file:
        image, depth = io.read_rgbd(cfg.file, cfg.depth, depth_scale_m=cfg.depth_scale_m)
        fov = cfg.fov_deg  # required with scene.file (validate_config)
    else:
        image, depth, fov = scenes.load_scene(cfg.name)
        fov = cfg.fov_deg or fov
    f = int(cfg.downsample)  # >= 1 (validate_config)
    if f > 1:  # block means; depth through its vergence (1/m), so near and far average fairly
        width = image.shape[1]
        h, w = (image.shape[0] // f) * f, (width // f) * f
        block = lambda x: x[:h, :w].reshape(h // f, f, w // f, f, *x.shape[2:]).mean(axis=(1, 3))  # noqa: E731
        image = block(np.asarray(image, np.float64))
        depth = 1.0 / np.maximum(block(1.0 / np.asarray(depth, np.float64)), 1e-12)
        fov = fov * w / width  # the columns cropped to a multiple of f leave the frame
    return image, depth, fov


def _resolve_eyes(cfg: EyeConfig, seed: int):
    """One Eye, or a Cohort for a population of several."""
    import jax

    from .eye import Eye, preset

    if cfg.population:
        from .cohort import draw_population
        from .zernike import n_modes

        eyes = draw_population(cfg.population, cfg.population_size, key=jax.random.key(seed),
                               n_modes=None if cfg.n_max is None else n_modes(cfg.n_max))
        if cfg.pupil_diameter_mm:
            raise ConfigError("eye.pupil_diameter_mm: population statistics hold for their own pupil; use the "
                              "file for the pupil you want")
        return eyes if cfg.population_size > 1 else eyes[0]
    if cfg.population_size != 1:
        raise ConfigError("eye.population_size needs eye.population (a statistics file)")
    if cfg.aberrometer is not None:
        eye = _measured_eye(cfg.aberrometer)
    else:
        eye = Eye.load(cfg.file) if cfg.file else preset(cfg.preset or "aberration-free")
    eye = eye.with_pupil(cfg.pupil_diameter_mm) if cfg.pupil_diameter_mm else eye
    if cfg.spectacles:
        from .accommodation import corrected

        eye = corrected(eye)
    return eye


def _measured_eye(a):
    """The eye fitted from eye.aberrometer's Shack–Hartmann frames; an untrustworthy fit is an error."""
    from .shack_hartmann import FRAME_OPTIONS, slopes_from_frame_files

    try:
        meas = slopes_from_frame_files(a.spots, a.reference, dark=a.dark, reference_dark=a.reference_dark,
                                       pixel_size_um=a.pixel_size_um, focal_length_mm=a.focal_length_mm,
                                       pupil_diameter_mm=a.pupil_diameter_mm,
                                       **{k: getattr(a, k) for k in FRAME_OPTIONS})
        fit = meas.fit(a.n_max, wavelength_nm=a.wavelength_nm)
    except ValueError as err:
        raise ConfigError(f"eye.aberrometer: {err}") from None
    if fit.untrustworthy:
        raise ConfigError(f"eye.aberrometer: the fit is untrustworthy: {fit.untrustworthy}")
    return fit.eye


def _provenance() -> dict:
    """How this run was made: the command line, the vrr source's git commit (when it is a checkout),
    the platform and the devices JAX sees."""
    import platform
    import subprocess
    import sys

    import jax

    commit = dirty = None
    try:
        here = Path(__file__).resolve().parent
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                                timeout=10).stdout.strip() or None
        if commit:
            dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                        capture_output=True, text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return {"command": list(sys.argv), "git_commit": commit, "git_uncommitted_changes": dirty,
            "platform": platform.platform(), "python": platform.python_version(),
            "devices": [str(d) for d in jax.devices()],
            "written": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for pkg in ("vrr_jax", "jax", "jaxlib", "numpy", "equinox", "optimistix", "emcee", "scikit-image", "OpenEXR"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def _run_cohort(config: RunConfig, folder: Path, image, depth, fov, eyes) -> tuple[dict, list]:
    import jax
    import numpy as np

    from . import charts, io
    from .cohort import render_cohort
    from .psf import psf_grid_size
    from .render import plan_render

    settings = render_settings(config)  # auto and pupil overrides were refused by _prepare
    focus_m = config.rendering.focus_m
    size = settings.psf.size
    if size is None:  # one grid for all: the largest blur among the eyes
        setup = plan_render(depth, fov_deg=fov, width_px=image.shape[1], pupil_diameter_mm=eyes.pupil_diameter_mm,
                            focus_m=focus_m, settings=settings)
        size = max(psf_grid_size(eye, setup.defocus_D, pixel_arcmin=setup.pixel_arcmin, method=settings.psf.method)
                   for eye in eyes)
    t0 = time.perf_counter()
    outs = np.asarray(render_cohort(image, depth, eyes, fov_deg=fov, psf_size=size, focus_m=focus_m,
                                    settings=settings, key=jax.random.key(config.seed),
                                    batch_size=config.rendering.cohort_batch_size))
    seconds = time.perf_counter() - t0
    labels = []
    for i, out in enumerate(outs):
        io.write_png(folder / f"eye_{i:03d}.png", out)
        r = eyes[i].refraction()
        labels.append(f"eye {i}: {r.sphere:+.2f}/{r.cylinder:+.2f}x{r.axis_deg:.0f}")
    charts.contact_sheet(folder / "contact_sheet.png", list(outs), labels, title=f"{config.name}: population draws")
    with io.atomic_output(folder / "zernike_um.npy") as tmp:
        np.save(tmp, np.asarray(eyes.zernike_um))
    return {"seconds_with_compilation": seconds, "eyes": int(len(outs)), "psf_size": int(size),
            "devices": len(jax.devices()), "mean_linear_intensity": float(outs.mean()),
            "settings": settings.replace_flat(psf_size=int(size)).to_dict()}, list(outs)


@dataclasses.dataclass(frozen=True)
class _Inputs:
    """Everything a run reads, loaded (and so checked) before anything is written."""

    image: object
    depth: object
    fov_deg: float
    eye: object
    observed: object = None
    prior: object = None
    focus_m: float = float("inf")  # the accommodation rendered with (rendering.focus_m, or what the eye reaches)
    focus: object = None  # the vrr_jax.accommodation.Focus of a single eye (what it reached for the target)


def _prepare(config: RunConfig, cache: dict) -> _Inputs:
    """Read the scene, the eye(s), the photo to fit and the prior of one (sweep-expanded) config."""
    import numpy as np

    from . import io

    scene_key = json.dumps(dataclasses.asdict(config.scene), sort_keys=True)
    if scene_key not in cache:
        cache[scene_key] = _resolve_scene(config.scene)
    image, depth, fov = cache[scene_key]
    eye_key = json.dumps([dataclasses.asdict(config.eye), config.seed], sort_keys=True)
    if eye_key not in cache:
        cache[eye_key] = _resolve_eyes(config.eye, config.seed)
    eye = cache[eye_key]
    if isinstance(eye, Cohort):
        if render_settings(config).uses_auto:
            raise ConfigError("auto settings are chosen per eye; a population run needs explicit optics/rendering")
        if config.optics.pupil_diameter_mm is not None:
            raise ConfigError("optics.pupil_diameter_mm: population statistics hold for their own pupil; use the "
                              "file for the pupil you want")
        if config.fitting.enabled:
            raise ConfigError("fitting.enabled: a population run renders a cohort; fit one eye at a time")
    elif config.optics.pupil_diameter_mm is not None and config.optics.pupil_diameter_mm > eye.pupil_diameter_mm:
        raise ConfigError(f"optics.pupil_diameter_mm: {config.optics.pupil_diameter_mm} mm is larger than the "
                          f"eye's measured {eye.pupil_diameter_mm} mm pupil")
    observed = prior = None
    f = config.fitting
    if f.enabled and f.observed:
        observed = io.read_image(f.observed)
        if observed.shape[:2] != np.shape(image)[:2]:
            raise ConfigError(f"fitting.observed: {f.observed} is {observed.shape[1]}x{observed.shape[0]} px, the "
                              f"scene {np.shape(image)[1]}x{np.shape(image)[0]}")
    if config.sampling.n_steps > 0 and config.sampling.prior:
        from .posterior import population_prior

        prior = population_prior(config.sampling.prior, pupil_diameter_mm=eye.pupil_diameter_mm)
    focus_m, focus = config.rendering.focus_m, None
    if isinstance(eye, Cohort):  # one accommodation (1 / rendering.focus_m) for every eye of the population
        if config.eye.age_years is not None:
            raise ConfigError("eye.age_years: each eye of a population has its own far point; render one eye at a time")
    else:  # rendering.focus_m is the target: the eye reaches it within its far point (and amplitude, with an age)
        from .accommodation import focus_for

        try:
            focus = focus_for(eye, focus_m, age_years=config.eye.age_years, lag_per_D=config.eye.accommodation_lag_per_D)
        except ValueError as err:
            raise ConfigError(f"eye: {err}") from None
        focus_m = focus.focus_m
    return _Inputs(image, depth, fov, eye, observed, prior, focus_m, focus)


def _fit(config: RunConfig, folder: Path, inputs: _Inputs) -> dict:
    import jax
    import numpy as np

    from . import charts, io
    from .inverse import ImageFitter

    image, depth, fov, eye = inputs.image, inputs.depth, inputs.fov_deg, inputs.eye
    f = config.fitting
    key = jax.random.key(config.seed)
    truth = None
    t0 = time.perf_counter()
    fitter = ImageFitter(image, depth, fov_deg=fov, focus_m=inputs.focus_m,
                         pupil_diameter_mm=eye.pupil_diameter_mm, key=key, settings=fit_settings(config),
                         weights=None if f.weights is None else io.read_weights(f.weights),
                         camera_psf=None if f.camera_psf is None else io.read_array(f.camera_psf, "fitting.camera_psf", ndim=2),
                         camera_mtf=None if f.camera_mtf is None else io.read_array(f.camera_mtf, "fitting.camera_mtf", ndim=2))
    if inputs.observed is not None:
        observed = inputs.observed
    else:  # a self-consistency check: the fitting model's own render of the eye, plus noise
        from .photos import add_gaussian_noise

        # The fitting model's own prediction (its camera included: no shift, unit gain, no blur) of the
        # eye's fitted modes.
        truth = np.zeros(fitter.n_coef)
        z = np.asarray(eye.zernike_um, np.float64)[:fitter.n_coef]
        truth[:z.size] = z
        theta = np.concatenate([truth[3:], [0.0, 0.0, 1.0, 0.0], np.zeros(fitter.n_camera - 4)])
        clean = np.asarray(fitter.predict(theta), np.float64)
        observed = add_gaussian_noise(clean, f.noise_level, seed=config.seed)
    fit = fitter.fit(observed)
    seconds = time.perf_counter() - t0
    n = len(fit.zernike_um)
    extra = {"seconds_with_compilation": seconds,
             "observed": "photo" if truth is None else "self-consistency: the fitting model's own render plus noise"}
    if truth is not None:
        t = np.zeros(n)
        t[: min(n, truth.size)] = truth[:n]
        extra["truth_um"] = t.tolist()
        extra["rms_error_um"] = float(np.sqrt(np.mean((fit.zernike_um - t)[3:] ** 2)))
    fit.save(folder / "fit.json", extra=extra)
    charts.residual_chart(folder / "fit_residual.png", fit.residual, fit.noise_sigma)
    charts.fit_chart(folder / "fit.png", fit.parameter_names[: n - 3], fit.zernike_um[3:], fit.standard_error_um,
                     None if truth is None else extra["truth_um"][3:])
    metrics = {"fit_converged": fit.converged, "fit_ambiguous": fit.ambiguous, "fit_iterations": fit.iterations,
               "fit_noise_sigma": fit.noise_sigma, "fit_reduced_chi2": fit.reduced_chi2,
               "fit_residual_correlation": fit.residual_correlation, "fit_used_fraction": fit.used_fraction,
               "fit_misfit": fit.misfit, "fit_psf_method": fit.psf_method, "fit_psf_size": fit.psf_size,
               "fit_psf_lost_fraction": fit.psf_lost_fraction, "fit_seconds_with_compilation": seconds,
               "fit_observed": extra["observed"]}
    if truth is not None:
        metrics["fit_rms_error_um"] = extra["rms_error_um"]
    s = config.sampling
    if s.n_steps > 0:
        from .posterior import corner_plot, sample_posterior

        post = sample_posterior(fit, n_walkers=s.n_walkers, n_steps=s.n_steps, prior=inputs.prior, key=key,
                                progress=False, backend_path=folder / "posterior.h5", moves=s.moves)
        corner_plot(post, folder / "corner.png", truths=None if truth is None else extra["truth_um"][3:])
        metrics.update({f"posterior_{k}": v for k, v in post.diagnostics().items()},
                       posterior_acceptance=post.acceptance_fraction, posterior_converged=post.converged)
    return metrics


def _run_one(config: RunConfig, folder: Path, inputs: _Inputs, bar) -> tuple[dict, list]:
    """:func:`_render_and_fit` with every warning it raised kept in ``run.log`` (and still shown);
    ``bar`` (a tqdm bar, possibly disabled) shows the stage and counts the finished run."""
    import warnings

    from . import io

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = _render_and_fit(config, folder, inputs, bar)
    lines = [f"{w.category.__name__}: {w.message}" for w in caught]
    io.write_text(folder / "run.log", "".join(line + "\n" for line in lines) or "no warnings\n")
    for w in caught:  # the user still sees them, once each
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    bar.update(1)
    return result


def _render_and_fit(config: RunConfig, folder: Path, inputs: _Inputs, bar) -> tuple[dict, list]:
    import jax
    import numpy as np
    import yaml

    from . import charts, io
    from .metrics import image_quality
    from .render import render_layers

    folder.mkdir(exist_ok=True)
    io.write_text(folder / "config.yaml", yaml.safe_dump(config_to_dict(config), sort_keys=False))
    io.write_json(folder / "versions.json", _versions())
    io.write_json(folder / "provenance.json", _provenance())
    image, depth, fov, eye = inputs.image, inputs.depth, inputs.fov_deg, inputs.eye
    if isinstance(eye, Cohort):  # the eyes actually used, with their refractions
        io.write_json(folder / "eyes.json", {"pupil_diameter_mm": eye.pupil_diameter_mm,
                                             "wavelength_nm": eye.wavelength_nm,
                                             "eyes": [{**e.to_dict(), "refraction": e.refraction()._asdict()}
                                                      for e in eye]})
    else:
        io.write_json(folder / "eye.json", eye.to_dict())
    bar.set_postfix_str("render")
    if isinstance(eye, Cohort):
        metrics, images = _run_cohort(config, folder, image, depth, fov, eye)
        io.write_json(folder / "metrics.json", metrics)
        return metrics, images
    t0 = time.perf_counter()
    if inputs.focus is not None and inputs.focus.limited_by:
        warn(f"accommodation: {inputs.focus}")
    out, info = render_layers(image, depth, eye, fov_deg=fov, focus_m=inputs.focus_m,
                              settings=render_settings(config), key=jax.random.key(config.seed),
                              pupil_diameter_mm=config.optics.pupil_diameter_mm)
    out = np.asarray(jax.block_until_ready(out))
    seconds = time.perf_counter() - t0
    io.write_png(folder / "image.png", out)
    io.write_exr(folder / "image.exr", out, depth)
    charts.psf_chart(folder / "psfs.png", info.psfs.psfs, info.defocus_D, info.pixel_arcmin)
    metrics = {
        "seconds_with_compilation": seconds,
        "layers_used": int(len(info.used_layers)),
        "layer_spacing_D": float(info.plan.spacing_D),
        "pixel_arcmin": float(info.pixel_arcmin),
        "psf_method": info.psfs.method,
        "n_rays": int(info.psfs.n_rays) if info.psfs.n_rays else None,
        "psf_size": int(info.psfs.psfs.shape[-1]),
        "psf_lost_fraction_max": float(np.max(np.asarray(info.psfs.lost_fraction))),
        "mean_linear_intensity": float(out.mean()),
        "settings": info.settings.to_dict(),  # concrete: what auto chose included
    }
    if info.auto is not None:
        metrics["auto"] = info.auto.as_dict()
    if inputs.focus is not None:
        metrics["focus"] = inputs.focus.as_dict()  # the target, the accommodation reached and why
    pupil = config.optics.pupil_diameter_mm
    used = eye if pupil is None or pupil == eye.pupil_diameter_mm else eye.with_pupil(pupil)
    quality = image_quality(used)  # the eye's optics for a distant object
    metrics["image_quality"] = quality.as_dict()
    charts.quality_chart(folder / "image_quality.png", quality)
    if config.fitting.enabled:
        bar.set_postfix_str("fit" + (" + sample" if config.sampling.n_steps > 0 else ""))
        metrics.update(_fit(config, folder, inputs))
    io.write_json(folder / "metrics.json", metrics)
    return metrics, [out]


def _expand_sweep(config: RunConfig) -> list[RunConfig]:
    """The single-run configs of a sweep (each validated), or ``[config]``."""
    if not config.sweep:
        return [config]
    keys = list(config.sweep)
    singles = []
    for values in itertools.product(*(config.sweep[k] for k in keys)):
        data = apply_overrides(config_to_dict(config), [f"{k}={json.dumps(v)}" for k, v in zip(keys, values)])
        data["sweep"] = {}
        try:
            singles.append(config_from_dict(data))
        except ConfigError as err:
            raise ConfigError(f"sweep point {dict(zip(keys, values))}: {err}") from None
    return singles


RUN_FORMAT = "vrr_jax.run/2"  # the marker: the run's name, its process and, once complete, its manifest


def _manifest(folder: Path) -> dict[str, int]:
    """``{relative path: size in bytes}`` of every file under ``folder`` but the marker."""
    files = {}
    for here, dirs, names in os.walk(folder):
        for n in names:
            p = Path(here) / n
            rel = p.relative_to(folder).as_posix()
            if rel != RUN_MARKER:
                files[rel] = p.lstat().st_size
    return files


def _not_ours(root: Path, name: str | None = None) -> str | None:
    """Why ``root`` may not be replaced or removed by the runner, or None when it is a complete run of
    ours (of ``name``, default the folder's name) whose marker lists every file in it: no file it
    does not list, no changed size, no symbolic link."""
    if root.is_symlink() or not root.is_dir():
        return "it is not a plain folder"
    marker = root / RUN_MARKER
    if marker.is_symlink() or not marker.is_file():
        return f"it has no {RUN_MARKER} marker"
    try:
        record = json.loads(marker.read_text())
    except (OSError, ValueError):
        return f"its {RUN_MARKER} marker is not one vrr wrote"
    files = record.get("files") if isinstance(record, dict) else None
    if not isinstance(record, dict) or record.get("format") != RUN_FORMAT or not isinstance(files, dict):
        return f"its {RUN_MARKER} marker records no manifest of what vrr wrote (an older or a hand-made marker)"
    if record.get("name") != (name or root.name):
        return f"its {RUN_MARKER} marker is for the run {record.get('name')!r}"
    foreign = []
    for here, dirs, names in os.walk(root):
        for n in dirs + names:
            p = Path(here) / n
            rel = p.relative_to(root).as_posix()
            if p.is_symlink():
                return f"it holds a symbolic link ({rel})"
            if rel == RUN_MARKER or p.is_dir():
                continue
            if files.get(rel) != p.lstat().st_size:
                foreign.append(rel)
    if foreign:
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        return f"it holds files vrr did not write there ({', '.join(sorted(foreign)[:3])}{more})"
    return None


def _destination(output_dir: Path, name: str, overwrite: bool) -> Path:
    """``output_dir/name``, checked: inside ``output_dir``, and replaceable only if the runner made it
    and it holds nothing else (:func:`_not_ours`)."""
    if output_dir.exists() and not output_dir.is_dir():
        raise ConfigError(f"output_dir: {output_dir} exists and is not a folder")
    root = output_dir / check_run_name(name)
    if output_dir.is_dir() and root.resolve().parent != output_dir.resolve():  # a symlinked run folder
        raise FileExistsError(f"{root} resolves outside {output_dir}; refusing to write there")
    if root.exists() or root.is_symlink():
        if not overwrite:
            raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) or choose another name")
        why = _not_ours(root)
        if why:
            raise FileExistsError(f"{root} was not made by vrr run as it is now ({why}); refusing to replace it "
                                  f"— move it away or choose another name")
    return root


def _dead(folder: Path) -> bool:
    """A partial or replaced folder whose process (the PID in its name) is gone."""
    try:
        pid = int(folder.name.rsplit("-", 2)[-2])
    except (IndexError, ValueError):
        return False
    return not pid_alive(pid)


def _recover(output_dir: Path, name: str) -> list[str]:
    """Under the run's claim: clean up after killed runs of ``name``. A partial folder whose process is
    gone is removed; a previous run moved aside by an ``--overwrite`` that was killed before its new
    run landed is put back (or, if the new run did land, removed — when it verifies as ours).
    Returns what was done, for the log."""
    done = []
    for folder in sorted(output_dir.glob(f".{name}.partial-*")):
        try:
            record = json.loads((folder / RUN_MARKER).read_text())
        except (OSError, ValueError):
            continue  # not ours, or unreadable: leave it
        if record.get("name") == name and _dead(folder):
            shutil.rmtree(folder, ignore_errors=True)
            done.append(f"removed the partial folder {folder.name} of a killed run")
    root = output_dir / name
    for folder in sorted(output_dir.glob(f".{name}.replaced-*")):
        if not _dead(folder):
            continue
        if not (root.exists() or root.is_symlink()):
            rename_noreplace(folder, root)
            done.append(f"restored {root} (an --overwrite was killed before its new run landed)")
        elif _not_ours(folder, name) is None:
            shutil.rmtree(folder)
            done.append(f"removed {folder.name}, the old run an --overwrite replaced")
    return done


def _new_partial(output_dir: Path, name: str) -> Path:
    from . import io

    folder = output_dir / f".{name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    folder.mkdir()
    io.write_json(folder / RUN_MARKER, {"format": RUN_FORMAT, "name": name, "pid": os.getpid(), "complete": False,
                                        "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat()})
    return folder


def _seal(folder: Path, name: str) -> None:
    """Write the finished run's manifest into its marker: what ``--overwrite`` may later delete."""
    from . import io

    record = json.loads((folder / RUN_MARKER).read_text())
    record.update(complete=True, files=_manifest(folder),
                  finished_utc=datetime.datetime.now(datetime.timezone.utc).isoformat())
    io.write_json(folder / RUN_MARKER, record)


def _named_apart(partial: Path, root: Path, why: str) -> Path:
    """Land ``partial`` beside ``root`` as ``root-2``, ``root-3``, … and say so."""

    for k in range(2, 1000):
        other = root.with_name(f"{root.name}-{k}")
        try:
            rename_noreplace(partial, other)
        except FileExistsError:
            continue
        warn(f"{root}: {why}; this run was written to {other} instead")
        return other
    raise FileExistsError(f"{root}: {why}, and no free name {root.name}-2 … -999; the run is kept in {partial}")


def _commit(partial: Path, root: Path, overwrite: bool) -> Path:
    """Rename the finished ``partial`` folder to ``root``, atomically and without replacing anything
    the runner did not make: an existing run is replaced only with ``overwrite`` and only if it still
    verifies as ours; a folder that appeared under the name during the run makes this run land under
    a name apart (:func:`_named_apart`). Returns where the run landed."""
    if root.exists() or root.is_symlink():
        why = _not_ours(root) if overwrite else "it was created while this run was under way"
        if why is not None:
            return _named_apart(partial, root, why if not overwrite else f"it changed during the run ({why})")
        old = root.with_name(f".{root.name}.replaced-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        rename_noreplace(root, old)  # a kill from here to the next rename is undone by the next run (_recover)
        try:
            rename_noreplace(partial, root)
        except FileExistsError:  # someone made the name again in between: keep both, lose nothing
            landed = _named_apart(partial, root, "it was created again while the old run was being replaced")
            rename_noreplace(old, root.with_name(f"{root.name}-old-{uuid.uuid4().hex[:6]}"))
            return landed
        shutil.rmtree(old)
        return root
    try:
        rename_noreplace(partial, root)
    except FileExistsError:
        return _named_apart(partial, root, "it was created while this run was under way")
    return root


def _run_sweep(config: RunConfig, singles: list[RunConfig], inputs: list[_Inputs], root: Path, bar) -> None:
    import numpy as np

    from . import io

    keys = list(config.sweep)
    rows, sheet, labels = [], [], []
    for i, (single, inp) in enumerate(zip(singles, inputs)):
        values = [_lookup(single, k) for k in keys]
        metrics, images = _run_one(single, root / f"{i:03d}", inp, bar)
        flat = {k: v for k, v in metrics.items() if not isinstance(v, (dict, list))}
        rows.append({**dict(zip(keys, values)), **flat, "folder": f"{i:03d}"})
        sheet.append(images[0])
        labels.append(", ".join(f"{k.split('.')[-1]}={v}" for k, v in zip(keys, values)))
    if len({np.shape(x) for x in sheet}) == 1:
        from .charts import contact_sheet

        contact_sheet(root / "contact_sheet.png", sheet, labels, title=config.name)
    text = _stdio.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
    writer.writeheader()
    writer.writerows(rows)
    io.write_text(root / "sweep.csv", text.getvalue())  # last: a sweep with its table is complete


def run_config(config: RunConfig, *, overwrite: bool = False, progress: bool = False) -> Path:
    """Run ``config`` (and its sweep) into ``output_dir/name``; return that folder. ``progress``
    shows a bar over the runs (the stage of the current one beside it) on stderr.

    See the module docstring for what is validated first and how the folder is written.
    """
    from tqdm.auto import tqdm

    validate_config(config)
    singles = _expand_sweep(config)
    cache: dict = {}
    inputs = [_prepare(single, cache) for single in singles]
    output_dir = Path(config.output_dir)
    name = config.name
    _destination(output_dir, name, overwrite)  # refused before anything is written
    output_dir.mkdir(parents=True, exist_ok=True)
    with Claim(output_dir / f".{name}.lock", what=f"another 'vrr run' of {name!r}",
               subject=f"the run name {name!r} in {output_dir}"):
        for line in _recover(output_dir, name):
            logging.getLogger("vrr_jax").info("vrr run %s: %s", name, line)
        root = _destination(output_dir, name, overwrite)  # again, under the claim
        partial = _new_partial(output_dir, name)
        try:
            with tqdm(total=len(singles), desc=f"vrr run {name}", unit="run", disable=not progress) as bar:
                if config.sweep:
                    _run_sweep(config, singles, inputs, partial, bar)
                else:
                    _run_one(config, partial, inputs[0], bar)
            _seal(partial, name)
            root = _commit(partial, root, overwrite)
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
    return root
