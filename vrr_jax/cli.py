"""The ``vrr`` command line: ``vrr <subcommand> --help`` for each."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

__all__ = ["main"]


def _load_eye(spec: str):
    from .eye import PRESETS, Eye, preset

    if spec in PRESETS:
        return preset(spec)
    return Eye.load(spec)


def _cmd_eye(args) -> int:
    eye = _load_eye(args.eye)
    print(f"eye {eye.id or args.eye} {eye.eye}  pupil {eye.pupil_diameter_mm:g} mm  λ {eye.wavelength_nm:g} nm")
    print(f"refraction: {eye.refraction()}")
    r = eye.rms()
    print(f"RMS: total {r.total_um:.4f} µm, lower order {r.lower_order_um:.4f} µm, higher order {r.higher_order_um:.4f} µm")
    print(eye.coefficient_table())
    return 0


def _cmd_fit_slopes(args) -> int:
    from . import io
    from .shack_hartmann import slopes_from_spots
    from .slope_fit import fit_slopes

    if args.spots:
        missing = [n for n in ("reference", "pixel_size_um", "lenslet_pitch_mm", "focal_length_mm") if getattr(args, n) is None]
        if missing:
            raise SystemExit(f"vrr fit-slopes --spots needs {', '.join('--' + m.replace('_', '-') for m in missing)}")
        meas = slopes_from_spots(
            io.read_sensor_image(args.spots), io.read_sensor_image(args.reference),
            pixel_size_um=args.pixel_size_um, lenslet_pitch_mm=args.lenslet_pitch_mm,
            focal_length_mm=args.focal_length_mm, pupil_diameter_mm=args.pupil_diameter_mm)
        print(meas.report(), file=sys.stderr)
        fit = meas.fit(args.n_max, wavelength_nm=args.wavelength_nm)
    elif args.slopes:
        cols = io.read_slopes_csv(args.slopes)
        fit = fit_slopes(cols["x_mm"], cols["y_mm"], cols["slope_x_mrad"], cols["slope_y_mrad"],
                         pupil_diameter_mm=args.pupil_diameter_mm, n_max=args.n_max, weights=cols.get("weight"),
                         lenslet_pitch_mm=args.lenslet_pitch_mm, wavelength_nm=args.wavelength_nm)
    else:
        raise SystemExit("vrr fit-slopes: give a slopes CSV or --spots IMAGE --reference IMAGE")
    print(f"{fit.n_lenslets} lenslets, residual {fit.residual_rms_mrad:.4g} mrad RMS, "
          f"condition number {fit.condition_number:.3g}", file=sys.stderr)
    fit.eye.save(args.output)
    print(f"wrote {args.output}: {fit.eye.refraction()}")
    return 0


def _cmd_simulate_spots(args) -> int:
    import jax

    from . import io
    from .eye import preset
    from .shack_hartmann import LensletArray, simulate_spots

    eye = _load_eye(args.eye)
    lenslets = LensletArray(args.lenslet_pitch_mm, args.focal_length_mm, args.pixel_size_um, args.sensor_pixels)
    key = jax.random.key(args.seed) if args.photons_per_spot > 0 else None
    spots = simulate_spots(eye, lenslets, key=key, photons_per_spot=max(args.photons_per_spot, 1.0),
                           read_noise_e=args.read_noise_e)
    ref = simulate_spots(preset("aberration-free"), lenslets, illuminated_diameter_mm=lenslets.sensor_size_mm)
    io.write_sensor_image(args.output, spots)
    io.write_sensor_image(args.reference, ref)
    print(f"wrote {args.output} and {args.reference} ({spots.shape[0]}x{spots.shape[1]} px)")
    return 0


def _number_or_auto(value, kind, flag):
    """``"auto"``, None, or ``kind(value)`` — with an error that names the flag."""
    if value is None or value == "auto":
        return value
    try:
        return kind(value)
    except ValueError:
        raise SystemExit(f"{flag}: expected {'an integer' if kind is int else 'a number'} or 'auto', "
                         f"got {value!r}") from None


def _cmd_render(args) -> int:
    from . import io
    from .render import render_layers

    eye = _load_eye(args.eye)
    image, depth = io.read_rgbd(args.image, args.depth, depth_scale_m=args.depth_scale_m)
    out, info = render_layers(image, depth, eye, fov_deg=args.fov_deg, focus_m=args.focus_m, psf_method=args.psf_method,
                              pupil_diameter_mm=args.pupil_diameter_mm, max_layers=args.max_layers,
                              n_rays=_number_or_auto(args.n_rays, int, "--n-rays"), tolerance=args.tolerance,
                              layer_spacing_D=_number_or_auto(args.layer_spacing_d, float, "--layer-spacing-d"), progress=True)
    if info.auto is not None:
        print("auto: " + "; ".join(info.auto.reasons) + f"; predicted error {info.auto.predicted_error['total']:.4f}")
    out = np.asarray(out)
    if args.output.lower().endswith(".exr"):
        io.write_exr(args.output, out, depth)
    else:
        io.write_png(args.output, out)
    print(f"wrote {args.output}: {len(info.used_layers)} layers of {info.plan.n_layers} at "
          f"{info.plan.spacing_D:.3f} D, {info.pixel_arcmin:.2f} arcmin/pixel, PSFs {info.psfs.psfs.shape[-1]} px")
    return 0


def _fit_from_settings(settings: dict, start_um=None):
    import jax

    from . import io
    from .inverse import fit_image

    sharp, depth = io.read_rgbd(settings["sharp"], settings.get("depth"))
    observed = io.read_image(settings["observed"])
    return fit_image(sharp, depth, observed, fov_deg=settings["fov_deg"], focus_m=settings["focus_m"],
                     pupil_diameter_mm=settings["pupil_diameter_mm"], n_max=settings["n_max"],
                     key=jax.random.key(settings["seed"]), psf_method=settings["psf_method"],
                     n_rays=settings["n_rays"], noise_sigma=settings.get("noise_sigma"), start_um=start_um)


def _cmd_fit_image(args) -> int:
    import json

    settings = {"sharp": args.sharp, "depth": args.depth, "observed": args.observed, "fov_deg": args.fov_deg,
                "focus_m": args.focus_m, "pupil_diameter_mm": args.eye_pupil_mm, "n_max": args.n_max,
                "psf_method": args.psf_method, "n_rays": args.n_rays, "noise_sigma": args.noise_sigma,
                "seed": args.seed}
    start = None
    if args.start_population:
        from .posterior import population_prior

        start = np.concatenate([np.zeros(3), population_prior(args.start_population,
                                                              pupil_diameter_mm=args.eye_pupil_mm).mean_um])
        settings["start_um"] = start.tolist()
    fit = _fit_from_settings(settings, start_um=start)
    out = {"format": "vrr_jax.image_fit/1", "settings": settings, "eye": fit.eye.to_dict(),
           "zernike_um": fit.zernike_um.tolist(), "standard_error_um": fit.standard_error_um.tolist(),
           "parameter_names": list(fit.parameter_names), "covariance": fit.covariance.tolist(),
           "noise_sigma": fit.noise_sigma, "neg_log_likelihood": fit.neg_log_likelihood,
           "converged": fit.converged, "ambiguous": fit.ambiguous,
           "alternatives": [{"zernike_um": a.zernike_um.tolist(), "neg_log_likelihood": a.neg_log_likelihood}
                            for a in fit.alternatives]}
    Path(args.output).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.output}: {fit.eye.refraction()}" + ("  (AMBIGUOUS: another solution fits equally well, see alternatives)" if fit.ambiguous else ""))
    return 0


def _cmd_sample(args) -> int:
    import json

    import jax

    from .posterior import corner_plot, population_prior, sample_posterior

    saved = json.loads(Path(args.fit).read_text())
    if saved.get("format") != "vrr_jax.image_fit/1":
        raise ValueError(f"{args.fit}: not a 'vrr fit-image' result")
    fit = _fit_from_settings(saved["settings"], start_um=saved["zernike_um"])
    prior = population_prior(args.prior, pupil_diameter_mm=saved["settings"]["pupil_diameter_mm"]) if args.prior else None
    result = sample_posterior(fit, n_walkers=args.walkers, n_steps=args.steps, prior=prior,
                              key=jax.random.key(saved["settings"]["seed"]), backend_path=args.output,
                              resume=args.resume)
    stem = Path(args.output).with_suffix("")
    corner_plot(result, f"{stem}_corner.png")
    summary = {"parameter_names": list(result.parameter_names), "mean": result.mean.tolist(),
               "interval_68": result.interval(0.68).tolist(), "interval_95": result.interval(0.95).tolist(),
               "tau": result.tau.tolist(), "acceptance_fraction": result.acceptance_fraction,
               "n_steps": result.n_steps, "burn": result.burn, "thin": result.thin, "converged": result.converged}
    Path(f"{stem}_summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {args.output}, {stem}_corner.png, {stem}_summary.json (τ_max {max(result.tau):.1f}, "
          f"acceptance {result.acceptance_fraction:.2f})")
    return 0


def _cmd_run(args) -> int:
    from .config import load_config
    from .runner import run_config

    folder = run_config(load_config(args.config, args.overrides), overwrite=args.overwrite)
    print(f"wrote {folder}")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    for path in run_demo(Path(args.out), seed=args.seed):
        print(f"wrote {path}")
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vrr", description="vision-realistic rendering from measured eye optics")
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("eye", help="print an eye's refraction, RMS and coefficients")
    e.add_argument("eye", help="eye JSON file or preset name")
    e.set_defaults(func=_cmd_eye)

    f = sub.add_parser("fit-slopes", help="fit Zernike coefficients to Shack-Hartmann slopes or spot images")
    f.add_argument("slopes", nargs="?", help="CSV with x_mm,y_mm,slope_x_mrad,slope_y_mrad[,weight]")
    f.add_argument("--spots", help="spot image (.npy/.png/.tif) instead of a CSV")
    f.add_argument("--reference", help="flat-wavefront reference spot image")
    f.add_argument("--pixel-size-um", type=float)
    f.add_argument("--lenslet-pitch-mm", type=float, help="also: average the model over each lenslet")
    f.add_argument("--focal-length-mm", type=float)
    f.add_argument("--pupil-diameter-mm", type=float, required=True)
    f.add_argument("--n-max", type=int, default=6)
    f.add_argument("--wavelength-nm", type=float, default=550.0)
    f.add_argument("-o", "--output", required=True, help="eye JSON to write")
    f.set_defaults(func=_cmd_fit_slopes)

    s = sub.add_parser("simulate-spots", help="simulate a Shack-Hartmann spot image and its reference")
    s.add_argument("--eye", default="keratoconus", help="eye JSON or preset")
    s.add_argument("--lenslet-pitch-mm", type=float, default=0.4)
    s.add_argument("--focal-length-mm", type=float, default=24.0)
    s.add_argument("--pixel-size-um", type=float, default=10.0)
    s.add_argument("--sensor-pixels", type=int, default=720)
    s.add_argument("--photons-per-spot", type=float, default=5000.0, help="0 for a noise-free image")
    s.add_argument("--read-noise-e", type=float, default=3.0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--reference", required=True, help="where to write the flat reference image")
    s.set_defaults(func=_cmd_simulate_spots)

    r = sub.add_parser("render", help="render an image + depth as an eye sees it")
    r.add_argument("--image", required=True, help="EXR with R,G,B(+Z), or PNG/TIFF (sRGB) with --depth")
    r.add_argument("--depth", help="depth in metres: EXR (Z), .npy, or 16-bit PNG with --depth-scale-m")
    r.add_argument("--depth-scale-m", type=float, help="metres per count of an integer depth image")
    r.add_argument("--eye", required=True, help="eye JSON file or preset name")
    r.add_argument("--fov-deg", type=float, required=True, help="horizontal field of view of the image")
    r.add_argument("--focus-m", type=float, default=float("inf"), help="where the eye is focused (default: infinity)")
    r.add_argument("--psf-method", default="histogram", choices=["histogram", "splat", "wave", "auto"])
    r.add_argument("--pupil-diameter-mm", type=float, help="smaller than measured is fine; larger is refused")
    r.add_argument("--max-layers", type=int, default=24)
    r.add_argument("--layer-spacing-d", help="layer spacing in diopters, or 'auto' (default θ/p)")
    r.add_argument("--n-rays", help="rays per PSF, or 'auto'")
    r.add_argument("--tolerance", type=float, default=0.005, help="auto: RMS error relative to the contrast")
    r.add_argument("-o", "--output", required=True, help=".png (sRGB) or .exr (linear, with Z)")
    r.set_defaults(func=_cmd_render)

    fi = sub.add_parser("fit-image", help="recover Zernike coefficients from a blurred photo of a known scene")
    fi.add_argument("--sharp", required=True, help="the sharp scene: EXR with Z, or an image with --depth")
    fi.add_argument("--depth", help="depth in metres (EXR/.npy) when --sharp has none")
    fi.add_argument("--observed", required=True, help="the photo as blurred by the eye (PNG/TIFF sRGB or EXR)")
    fi.add_argument("--fov-deg", type=float, required=True)
    fi.add_argument("--focus-m", type=float, default=float("inf"))
    fi.add_argument("--eye-pupil-mm", type=float, required=True)
    fi.add_argument("--n-max", type=int, default=4)
    fi.add_argument("--psf-method", default="splat", choices=["splat", "wave"])
    fi.add_argument("--n-rays", type=int, default=20_000)
    fi.add_argument("--noise-sigma", type=float, help="known Gaussian noise (linear units); default: fitted")
    fi.add_argument("--start-population", help="population statistics file (README format): start from its mean "
                    "eye (a population-typical start) instead of zero; the twin restarts follow either way")
    fi.add_argument("--seed", type=int, default=0)
    fi.add_argument("-o", "--output", required=True, help="fit.json")
    fi.set_defaults(func=_cmd_fit_image)

    sp = sub.add_parser("sample", help="emcee posterior of a fit-image result (HDF5 chain + corner plot)")
    sp.add_argument("fit", help="fit.json from 'vrr fit-image'")
    sp.add_argument("--walkers", type=int, default=32)
    sp.add_argument("--steps", type=int, default=2000)
    sp.add_argument("--prior", help="population statistics JSON (Thibos 2002 format, see README)")
    sp.add_argument("--resume", action="store_true", help="continue the chain saved in --output")
    sp.add_argument("-o", "--output", required=True, help="posterior.h5")
    sp.set_defaults(func=_cmd_sample)

    c = sub.add_parser("run", help="run a YAML config (with key=value overrides and sweeps) into a folder")
    c.add_argument("config", help="configs/*.yaml")
    c.add_argument("overrides", nargs="*", help="dotted key=value, e.g. rendering.focus_m=0.5")
    c.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    c.set_defaults(func=_cmd_run)

    d = sub.add_parser("demo", help="the main job on defaults: demo scenes as each preset eye sees them")
    d.add_argument("--out", default="demo_out")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=_cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        print(f"vrr {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
