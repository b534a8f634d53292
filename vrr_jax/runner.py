"""Run a :class:`~vrr_jax.config.RunConfig`: render, fit, sample, write the run folder.

Each run folder holds ``config.yaml`` (resolved), ``versions.json``, ``image.png`` (sRGB),
``image.exr`` (linear + depth), ``psfs.png`` (the depth PSFs used) and ``metrics.json`` (with
what ``auto`` chose and its predicted error); a fit adds ``fit.json`` and ``fit.png``, sampling
``posterior.npz`` and ``corner.png``; a population of several eyes renders them batched
(:func:`vrr_jax.cohort.render_cohort`, sharded over the available devices) into ``eye_NNN.png``
and a ``contact_sheet.png``; a sweep adds ``sweep.csv`` and a contact sheet of its images. An
existing folder is never overwritten unless ``overwrite=True`` (``--overwrite``).
"""

from __future__ import annotations

import csv
import itertools
import json
import time
from pathlib import Path

from .config import ConfigError, EyeConfig, RunConfig, SceneConfig, apply_overrides, config_from_dict, config_to_dict

__all__ = ["run_config"]


def _resolve_scene(cfg: SceneConfig):
    import numpy as np

    from . import io, scenes

    if cfg.file:
        image, depth = io.read_rgbd(cfg.file, cfg.depth, depth_scale_m=cfg.depth_scale_m)
        if cfg.fov_deg is None:
            raise ConfigError("scene.fov_deg is required for a scene read from a file")
        fov = cfg.fov_deg
    else:
        image, depth, fov = scenes.load_scene(cfg.name)
        fov = cfg.fov_deg or fov
    f = int(cfg.downsample)
    if f < 1:
        raise ConfigError(f"scene.downsample must be >= 1, got {f}")
    if f > 1:  # block means; depth through its vergence (1/m), so near and far average fairly
        width = image.shape[1]
        h, w = (image.shape[0] // f) * f, (width // f) * f
        block = lambda x: x[:h, :w].reshape(h // f, f, w // f, f, *x.shape[2:]).mean(axis=(1, 3))  # noqa: E731
        image = block(np.asarray(image, np.float64))
        depth = 1.0 / np.maximum(block(1.0 / np.asarray(depth, np.float64)), 1e-12)
        fov = fov * w / width  # the columns cropped to a multiple of f leave the frame
    return image, depth, fov


def _resolve_eyes(cfg: EyeConfig, seed: int):
    """One Eye, or a batched Eye for a population of several."""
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
        return eyes if cfg.population_size > 1 else eyes.with_zernike(eyes.zernike_um[0])
    if cfg.population_size != 1:
        raise ConfigError("eye.population_size needs eye.population (a statistics file)")
    eye = Eye.load(cfg.file) if cfg.file else preset(cfg.preset or "aberration-free")
    return eye.with_pupil(cfg.pupil_diameter_mm) if cfg.pupil_diameter_mm else eye


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for pkg in ("vrr_jax", "jax", "jaxlib", "numpy", "equinox", "optimistix", "emcee", "scikit-image", "OpenEXR"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def _render_options(config: RunConfig) -> dict:
    r, o = config.rendering, config.optics
    out = dict(focus_m=r.focus_m, psf_method=o.psf_method, n_rays=o.n_rays, max_layers=r.max_layers,
               layer_spacing_D=r.layer_spacing_D, soft_layers=r.soft_layers, normalize=r.normalize,
               fill_hidden=r.fill_hidden, tolerance=o.tolerance, psf_size=o.psf_size,
               pupil_diameter_mm=o.pupil_diameter_mm)
    if o.wavelengths_nm is not None:
        out.update(wavelengths_nm=o.wavelengths_nm, spectral_weights=o.spectral_weights)
    return out


def _run_cohort(config: RunConfig, folder: Path, image, depth, fov, eyes) -> tuple[dict, list]:
    import jax
    import numpy as np

    from . import charts, io
    from .cohort import render_cohort
    from .psf import psf_grid_size
    from .render import plan_render

    opts = _render_options(config)
    if "auto" in (opts["psf_method"], opts["n_rays"], opts["layer_spacing_D"]):
        raise ConfigError("auto settings are chosen per eye; a population run needs explicit optics/rendering")
    if opts.pop("pupil_diameter_mm") is not None:
        raise ConfigError("optics.pupil_diameter_mm: population statistics hold for their own pupil; use the file "
                          "for the pupil you want")
    size = opts.pop("psf_size")
    if size is None:  # one grid for all: the largest blur among the eyes
        setup = plan_render(depth, fov_deg=fov, width_px=image.shape[1], pupil_diameter_mm=eyes.pupil_diameter_mm,
                            focus_m=opts["focus_m"], layer_spacing_D=opts["layer_spacing_D"],
                            max_layers=opts["max_layers"])
        size = max(psf_grid_size(eyes.with_zernike(z), setup.defocus_D, pixel_arcmin=setup.pixel_arcmin,
                                 method=opts["psf_method"]) for z in eyes.zernike_um)
    opts.pop("tolerance")
    t0 = time.perf_counter()
    outs = np.asarray(render_cohort(image, depth, eyes, fov_deg=fov, psf_size=size, key=jax.random.key(config.seed),
                                    **opts))
    seconds = time.perf_counter() - t0
    labels = []
    for i, out in enumerate(outs):
        io.write_png(folder / f"eye_{i:03d}.png", out)
        r = eyes.with_zernike(eyes.zernike_um[i]).refraction()
        labels.append(f"eye {i}: {r.sphere:+.2f}/{r.cylinder:+.2f}x{r.axis_deg:.0f}")
    charts.contact_sheet(folder / "contact_sheet.png", list(outs), labels, title=f"{config.name}: population draws")
    np.save(folder / "zernike_um.npy", np.asarray(eyes.zernike_um))
    return {"seconds_with_compilation": seconds, "eyes": int(len(outs)), "psf_size": int(size),
            "devices": len(jax.devices()), "mean_linear_intensity": float(outs.mean())}, list(outs)


def _fit(config: RunConfig, folder: Path, image, depth, fov, eye) -> dict:
    import jax
    import numpy as np

    from . import charts, io
    from .inverse import fit_image

    f = config.fitting
    key = jax.random.key(config.seed)
    truth = None
    if f.observed:
        observed = io.read_image(f.observed)
    else:  # simulate the photo: render with the fitting model, add noise
        from .render import render

        truth = np.asarray(eye.zernike_um, np.float64)
        clean = np.asarray(render(image, depth, eye, fov_deg=fov, focus_m=config.rendering.focus_m,
                                  psf_method=f.psf_method, n_rays=f.n_rays, key=key, on_clip="ignore"))
        observed = clean + f.noise_level * np.random.default_rng(config.seed).normal(size=clean.shape)
    t0 = time.perf_counter()
    fit = fit_image(image, depth, observed, fov_deg=fov, focus_m=config.rendering.focus_m,
                    pupil_diameter_mm=eye.pupil_diameter_mm, n_max=f.n_max, key=key, psf_method=f.psf_method,
                    n_rays=f.n_rays, noise_sigma=f.noise_sigma)
    seconds = time.perf_counter() - t0
    n = len(fit.zernike_um)
    out = {"zernike_um": fit.zernike_um.tolist(), "standard_error_um": fit.standard_error_um.tolist(),
           "converged": fit.converged, "ambiguous": fit.ambiguous, "iterations": fit.iterations,
           "noise_sigma": fit.noise_sigma, "seconds_with_compilation": seconds}
    if truth is not None:
        t = np.zeros(n)
        t[: min(n, truth.size)] = truth[:n]
        out["truth_um"] = t.tolist()
        out["rms_error_um"] = float(np.sqrt(np.mean((fit.zernike_um - t)[3:] ** 2)))
    (folder / "fit.json").write_text(json.dumps(out, indent=2))
    charts.fit_chart(folder / "fit.png", fit.parameter_names[: n - 3], fit.zernike_um[3:], fit.standard_error_um,
                     None if truth is None else out["truth_um"][3:])
    metrics = {"fit_" + k: v for k, v in out.items() if not isinstance(v, list)}
    s = config.sampling
    if s.n_steps > 0:
        from .posterior import corner_plot, population_prior, sample_posterior

        prior = population_prior(s.prior, pupil_diameter_mm=eye.pupil_diameter_mm) if s.prior else None
        post = sample_posterior(fit, n_walkers=s.n_walkers, n_steps=s.n_steps, prior=prior, key=key, progress=False)
        np.savez(folder / "posterior.npz", samples=post.samples, tau=post.tau, names=np.asarray(post.parameter_names))
        corner_plot(post, folder / "corner.png", truths=None if truth is None else out["truth_um"][3:])
        metrics.update(posterior_tau_max=float(post.tau.max()), posterior_acceptance=post.acceptance_fraction,
                       posterior_converged=post.converged)
    return metrics


def _run_one(config: RunConfig, folder: Path) -> tuple[dict, list]:
    import jax
    import numpy as np
    import yaml

    from . import charts, io
    from .render import render_layers

    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text(yaml.safe_dump(config_to_dict(config), sort_keys=False))
    (folder / "versions.json").write_text(json.dumps(_versions(), indent=2))
    image, depth, fov = _resolve_scene(config.scene)
    eye = _resolve_eyes(config.eye, config.seed)
    if eye.zernike_um.ndim == 2:
        metrics, images = _run_cohort(config, folder, image, depth, fov, eye)
        (folder / "metrics.json").write_text(json.dumps(metrics, indent=2))
        return metrics, images
    t0 = time.perf_counter()
    out, info = render_layers(image, depth, eye, fov_deg=fov, key=jax.random.key(config.seed), on_clip="warn",
                              **_render_options(config))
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
    }
    if info.auto is not None:
        metrics["auto"] = info.auto.as_dict()
    if config.fitting.enabled:
        metrics.update(_fit(config, folder, image, depth, fov, eye))
    elif config.sampling.n_steps > 0:
        raise ConfigError("sampling.n_steps > 0 needs fitting.enabled: true (the posterior is around a fit)")
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics, [out]


def run_config(config: RunConfig, *, overwrite: bool = False) -> Path:
    """Run ``config`` (and its sweep) into ``output_dir/name``; return that folder."""
    import shutil

    import numpy as np

    root = Path(config.output_dir) / config.name
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) or choose another name")
        shutil.rmtree(root)
    if not config.sweep:
        _run_one(config, root)
        return root
    keys = list(config.sweep)
    rows, sheet, labels = [], [], []
    for i, values in enumerate(itertools.product(*(config.sweep[k] for k in keys))):
        data = apply_overrides(config_to_dict(config), [f"{k}={json.dumps(v)}" for k, v in zip(keys, values)])
        data["sweep"] = {}
        single = config_from_dict(data)
        metrics, images = _run_one(single, root / f"{i:03d}")
        flat = {k: v for k, v in metrics.items() if not isinstance(v, (dict, list))}
        rows.append({**dict(zip(keys, values)), **flat, "folder": f"{i:03d}"})
        sheet.append(images[0])
        labels.append(", ".join(f"{k.split('.')[-1]}={v}" for k, v in zip(keys, values)))
    if len({np.shape(x) for x in sheet}) == 1:
        from .charts import contact_sheet

        contact_sheet(root / "contact_sheet.png", sheet, labels, title=config.name)
    with (root / "sweep.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    return root
