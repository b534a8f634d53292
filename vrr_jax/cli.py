"""The ``vrr`` command line: ``vrr <subcommand> --help`` for each.

Exit codes: ``0`` success; ``2`` a usage or input error (a bad flag or value, a missing or
unreadable file, an output path that cannot be written, a refused overwrite) — reported as one
line naming the input, and nothing is written; ``1`` an unexpected failure inside vrr (one line;
``vrr --debug …`` shows the traceback); ``3`` the work finished but its result is flagged
untrustworthy (e.g. a Shack–Hartmann image whose spots could not be assigned to lenslets).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

__all__ = ["main", "EXIT_OK", "EXIT_FAILURE", "EXIT_USAGE", "EXIT_UNTRUSTWORTHY"]

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_UNTRUSTWORTHY = 0, 1, 2, 3


class UsageError(ValueError):
    """A bad command line or input, reported in one line with exit code 2."""


def _number(kind=float, *, minimum=None, exclusive=True, allow_inf=False):
    """An argparse type: a finite number (``kind``) above ``minimum``; ``inf`` only if allowed."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if isinstance(value, float) and (math.isnan(value) or (math.isinf(value) and not allow_inf)):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if minimum is not None and (value <= minimum if exclusive else value < minimum):
            raise argparse.ArgumentTypeError(f"expected a number {'>' if exclusive else '>='} {minimum}, got {text!r}")
        return value

    return parse


_POSITIVE = _number(float, minimum=0)
_DISTANCE = _number(float, minimum=0, allow_inf=True)  # metres: positive, inf = optical infinity


def _count(minimum: int):
    return _number(int, minimum=minimum, exclusive=False)


def _check_output(path: str, suffixes: tuple[str, ...], flag: str = "-o") -> Path:
    """An output path we can write: a known suffix and an existing folder (checked before any work)."""
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise UsageError(f"{flag} {path}: expected a file ending in {' / '.join(suffixes)}")
    if not p.parent.is_dir():
        raise UsageError(f"{flag} {path}: folder {str(p.parent)!r} does not exist")
    if p.is_dir():
        raise UsageError(f"{flag} {path}: is a folder")
    return p


def _load_eye(spec: str):
    from .eye import PRESETS, Eye, preset

    if spec in PRESETS:
        return preset(spec)
    if not Path(spec).is_file():
        raise UsageError(f"{spec}: neither a preset ({', '.join(PRESETS)}) nor an eye file")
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

    _check_output(args.output, (".json",))
    if args.spots:
        missing = [n for n in ("reference", "pixel_size_um", "lenslet_pitch_mm", "focal_length_mm") if getattr(args, n) is None]
        if missing:
            raise UsageError(f"--spots needs {', '.join('--' + m.replace('_', '-') for m in missing)}")
        meas = slopes_from_spots(
            io.read_sensor_image(args.spots), io.read_sensor_image(args.reference),
            pixel_size_um=args.pixel_size_um, lenslet_pitch_mm=args.lenslet_pitch_mm,
            focal_length_mm=args.focal_length_mm, pupil_diameter_mm=args.pupil_diameter_mm)
        print(meas.report(), file=sys.stderr)
        import warnings

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            fit = meas.fit(args.n_max, wavelength_nm=args.wavelength_nm)
        doubts = [str(w.message) for w in caught if "do not trust" in str(w.message)]
        for w in caught:
            if str(w.message) not in doubts:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        if doubts:
            import dataclasses

            flagged = dataclasses.replace(fit.eye, notes=f"UNTRUSTWORTHY: {doubts[0]}")
            flagged.save(args.output)
            print(f"vrr fit-slopes: untrustworthy: {doubts[0]} (wrote {args.output}, marked so in its notes)",
                  file=sys.stderr)
            return EXIT_UNTRUSTWORTHY
    elif args.slopes:
        cols = io.read_slopes_csv(args.slopes)
        fit = fit_slopes(cols["x_mm"], cols["y_mm"], cols["slope_x_mrad"], cols["slope_y_mrad"],
                         pupil_diameter_mm=args.pupil_diameter_mm, n_max=args.n_max, weights=cols.get("weight"),
                         lenslet_pitch_mm=args.lenslet_pitch_mm, wavelength_nm=args.wavelength_nm)
    else:
        raise UsageError("give a slopes CSV or --spots IMAGE --reference IMAGE")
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

    _check_output(args.output, (".npy", ".png", ".tif", ".tiff"))
    _check_output(args.reference, (".npy", ".png", ".tif", ".tiff"), "--reference")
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
        raise UsageError(f"{flag}: expected {'an integer' if kind is int else 'a number'} or 'auto', "
                         f"got {value!r}") from None


def _cmd_render(args) -> int:
    from . import io
    from .render import render_layers

    _check_output(args.output, (".png", ".tif", ".tiff", ".exr"))
    n_rays = _number_or_auto(args.n_rays, int, "--n-rays")
    spacing = _number_or_auto(args.layer_spacing_d, float, "--layer-spacing-d")
    if isinstance(n_rays, int) and n_rays < 16:
        raise UsageError(f"--n-rays: expected at least 16 rays, got {n_rays}")
    if isinstance(spacing, float) and not (spacing > 0 and math.isfinite(spacing)):
        raise UsageError(f"--layer-spacing-d: expected a positive number of diopters, got {args.layer_spacing_d}")
    eye = _load_eye(args.eye)
    image, depth = io.read_rgbd(args.image, args.depth, depth_scale_m=args.depth_scale_m)
    out, info = render_layers(image, depth, eye, fov_deg=args.fov_deg, focus_m=args.focus_m, psf_method=args.psf_method,
                              pupil_diameter_mm=args.pupil_diameter_mm, max_layers=args.max_layers,
                              n_rays=n_rays, tolerance=args.tolerance, layer_spacing_D=spacing,
                              layer_chunk=args.layer_chunk, progress=True)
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


FIT_SETTINGS = ("sharp", "depth", "observed", "fov_deg", "focus_m", "pupil_diameter_mm", "n_max", "psf_method",
                "n_rays", "noise_sigma", "seed")
FIT_PATHS = ("sharp", "depth", "observed", "weights")



def _fit_from_settings(settings: dict, start_um=None):
    import jax

    from . import io
    from .inverse import fit_image

    sharp, depth = io.read_rgbd(settings["sharp"], settings.get("depth"))
    observed = io.read_image(settings["observed"])
    return fit_image(sharp, depth, observed, fov_deg=settings["fov_deg"], focus_m=settings["focus_m"],
                     pupil_diameter_mm=settings["pupil_diameter_mm"], n_max=settings["n_max"],
                     key=jax.random.key(settings["seed"]), psf_method=settings["psf_method"],
                     n_rays=settings["n_rays"], noise_sigma=settings.get("noise_sigma"), start_um=start_um,
                     border=settings.get("border", "auto"), depth_edges=settings.get("depth_edges", "exclude"),
                     weights=None if settings.get("weights") is None else io.read_weights(settings["weights"]))


def _cmd_fit_image(args) -> int:
    from . import io

    _check_output(args.output, (".json",))
    for flag, value in (("--sharp", args.sharp), ("--depth", args.depth), ("--observed", args.observed),
                        ("--weights", args.weights)):
        if value is not None and not Path(value).is_file():
            raise UsageError(f"{flag} {value}: no such file")
    settings = {"sharp": args.sharp, "depth": args.depth, "observed": args.observed, "fov_deg": args.fov_deg,
                "focus_m": args.focus_m, "pupil_diameter_mm": args.eye_pupil_mm, "n_max": args.n_max,
                "psf_method": args.psf_method, "n_rays": args.n_rays, "noise_sigma": args.noise_sigma,
                "seed": args.seed, "border": args.border, "depth_edges": args.depth_edges, "weights": args.weights}
    for key in FIT_PATHS:  # absolute: the fit file can be moved or read from another folder
        if settings[key] is not None:
            settings[key] = str(Path(settings[key]).resolve())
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
           "goodness": {"reduced_chi2": fit.reduced_chi2, "residual_correlation": fit.residual_correlation,
                        "noise_sigma_estimate": fit.noise_sigma_estimate, "used_fraction": fit.used_fraction,
                        "misfit": fit.misfit},
           "psf_method": fit.psf_method,
           "alternatives": [{"zernike_um": a.zernike_um.tolist(), "neg_log_likelihood": a.neg_log_likelihood}
                            for a in fit.alternatives]}
    from .charts import residual_chart

    residual_png = Path(args.output).with_name(Path(args.output).stem + "_residual.png")
    residual_chart(residual_png, fit.residual, fit.noise_sigma)
    io.write_json(args.output, out)
    print(f"wrote {args.output} and {residual_png}: {fit.eye.refraction()}; reduced chi-square {fit.reduced_chi2:.2f} "
          f"on {fit.used_fraction:.0%} of the pixels"
          + ("  (AMBIGUOUS: another solution fits equally well, see alternatives)" if fit.ambiguous else "")
          + ("  (MISFIT: the model does not explain the photo to its noise; errors are the robust ones — see the "
             "residual image)" if fit.misfit else ""))
    return 0


def _read_fit_file(path: str) -> dict:
    """A ``vrr fit-image`` result, checked; relative input paths resolved against the file's folder."""
    from . import io

    p = Path(path)
    try:
        saved = io.read_json_object(p, "fit")
    except (ValueError, FileNotFoundError) as err:
        raise UsageError(str(err)) from None
    if saved.get("format") != "vrr_jax.image_fit/1":
        raise UsageError(f"{path}: not a 'vrr fit-image' result (format 'vrr_jax.image_fit/1')")
    settings = saved.get("settings")
    missing = [k for k in FIT_SETTINGS if not isinstance(settings, dict) or k not in settings]
    missing += [k for k in ("zernike_um",) if k not in saved]
    if missing:
        raise UsageError(f"{path}: missing {', '.join(missing)} (a truncated or hand-edited fit file?)")
    for key in FIT_PATHS:
        if settings.get(key) is not None:
            q = Path(settings[key])
            settings[key] = str(q if q.is_absolute() else (p.parent / q).resolve())
            if not Path(settings[key]).is_file():
                raise UsageError(f"{path}: its {key} file {settings[key]} does not exist")
    return saved


def _cmd_sample(args) -> int:
    import jax

    from . import io
    from .posterior import corner_plot, population_prior, sample_posterior

    out_path = _check_output(args.output, (".h5", ".hdf5"))
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    if out_path.exists() and not (args.resume or args.overwrite):
        raise UsageError(f"-o {args.output} exists (a saved chain?): --resume continues it, --overwrite replaces it")
    if args.resume and out_path.exists():
        import h5py

        if not h5py.is_hdf5(out_path):
            raise UsageError(f"-o {args.output}: not an HDF5 chain file; cannot --resume from it")
    saved = _read_fit_file(args.fit)
    prior = population_prior(args.prior, pupil_diameter_mm=saved["settings"]["pupil_diameter_mm"]) if args.prior else None
    fit = _fit_from_settings(saved["settings"], start_um=saved["zernike_um"])
    result = sample_posterior(fit, n_walkers=args.walkers, n_steps=args.steps, prior=prior,
                              key=jax.random.key(saved["settings"]["seed"]), backend_path=args.output,
                              resume=args.resume, overwrite=args.overwrite)
    stem = out_path.with_suffix("")
    corner_plot(result, f"{stem}_corner.png")
    summary = {"parameter_names": list(result.parameter_names), "mean": result.mean.tolist(),
               "interval_68": result.interval(0.68).tolist(), "interval_95": result.interval(0.95).tolist(),
               "tau": result.tau.tolist(), "acceptance_fraction": result.acceptance_fraction,
               "n_steps": result.n_steps, "burn": result.burn, "thin": result.thin, "converged": result.converged}
    io.write_json(f"{stem}_summary.json", summary)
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


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``vrr render: error: argument --focus-m: …``), exit code 2."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="vrr", description="vision-realistic rendering from measured eye optics",
                                epilog="exit codes: 0 ok, 2 usage or input error (nothing written), 1 internal "
                                       "failure, 3 result flagged untrustworthy")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    e = sub.add_parser("eye", help="print an eye's refraction, RMS and coefficients")
    e.add_argument("eye", help="eye JSON file or preset name")
    e.set_defaults(func=_cmd_eye)

    f = sub.add_parser("fit-slopes", help="fit Zernike coefficients to Shack-Hartmann slopes or spot images")
    f.add_argument("slopes", nargs="?", help="CSV with x_mm,y_mm,slope_x_mrad,slope_y_mrad[,weight]")
    f.add_argument("--spots", help="spot image (.npy/.png/.tif) instead of a CSV")
    f.add_argument("--reference", help="flat-wavefront reference spot image")
    f.add_argument("--pixel-size-um", type=_POSITIVE)
    f.add_argument("--lenslet-pitch-mm", type=_POSITIVE, help="also: average the model over each lenslet")
    f.add_argument("--focal-length-mm", type=_POSITIVE)
    f.add_argument("--pupil-diameter-mm", type=_POSITIVE, required=True)
    f.add_argument("--n-max", type=_count(1), default=6)
    f.add_argument("--wavelength-nm", type=_POSITIVE, default=550.0)
    f.add_argument("-o", "--output", required=True, help="eye JSON to write")
    f.set_defaults(func=_cmd_fit_slopes)

    s = sub.add_parser("simulate-spots", help="simulate a Shack-Hartmann spot image and its reference")
    s.add_argument("--eye", default="keratoconus", help="eye JSON or preset")
    s.add_argument("--lenslet-pitch-mm", type=_POSITIVE, default=0.4)
    s.add_argument("--focal-length-mm", type=_POSITIVE, default=24.0)
    s.add_argument("--pixel-size-um", type=_POSITIVE, default=10.0)
    s.add_argument("--sensor-pixels", type=_count(16), default=720)
    s.add_argument("--photons-per-spot", type=_number(float, minimum=0, exclusive=False), default=5000.0,
                   help="0 for a noise-free image")
    s.add_argument("--read-noise-e", type=_number(float, minimum=0, exclusive=False), default=3.0)
    s.add_argument("--seed", type=_count(0), default=0)
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--reference", required=True, help="where to write the flat reference image")
    s.set_defaults(func=_cmd_simulate_spots)

    r = sub.add_parser("render", help="render an image + depth as an eye sees it")
    r.add_argument("--image", required=True, help="EXR with R,G,B(+Z), or PNG/TIFF (sRGB) with --depth")
    r.add_argument("--depth", help="depth in metres: EXR (Z), .npy, or 16-bit PNG with --depth-scale-m")
    r.add_argument("--depth-scale-m", type=_POSITIVE, help="metres per count of an integer depth image")
    r.add_argument("--eye", required=True, help="eye JSON file or preset name")
    r.add_argument("--fov-deg", type=_POSITIVE, required=True, help="horizontal field of view of the image")
    r.add_argument("--focus-m", type=_DISTANCE, default=float("inf"), help="where the eye is focused (default: infinity)")
    r.add_argument("--psf-method", default="histogram", choices=["histogram", "splat", "wave", "auto"])
    r.add_argument("--pupil-diameter-mm", type=_POSITIVE, help="smaller than measured is fine; larger is refused")
    r.add_argument("--max-layers", type=_count(1), default=24)
    r.add_argument("--layer-spacing-d", help="layer spacing in diopters, or 'auto' (default θ/p)")
    r.add_argument("--n-rays", help="rays per PSF, or 'auto'")
    r.add_argument("--tolerance", type=_POSITIVE, default=0.005, help="auto: RMS error relative to the contrast")
    r.add_argument("--layer-chunk", type=_count(1), help="layers blurred per compiled call (default: chosen from "
                   "the frame size to bound memory)")
    r.add_argument("-o", "--output", required=True, help=".png (sRGB) or .exr (linear, with Z)")
    r.set_defaults(func=_cmd_render)

    fi = sub.add_parser("fit-image", help="recover Zernike coefficients from a blurred photo of a known scene")
    fi.add_argument("--sharp", required=True, help="the sharp scene: EXR with Z, or an image with --depth")
    fi.add_argument("--depth", help="depth in metres (EXR/.npy) when --sharp has none")
    fi.add_argument("--observed", required=True, help="the photo as blurred by the eye (PNG/TIFF sRGB or EXR)")
    fi.add_argument("--fov-deg", type=_POSITIVE, required=True)
    fi.add_argument("--focus-m", type=_DISTANCE, default=float("inf"))
    fi.add_argument("--eye-pupil-mm", type=_POSITIVE, required=True)
    fi.add_argument("--n-max", type=_count(2), default=4)
    fi.add_argument("--psf-method", default="auto", choices=["auto", "wave", "splat"],
                    help="forward-model PSFs (auto: wave optics where it can sample the blur, else splat)")
    fi.add_argument("--n-rays", type=_count(16), default=20_000)
    fi.add_argument("--noise-sigma", type=_POSITIVE, help="known Gaussian noise (linear units); default: fitted")
    fi.add_argument("--start-population", help="population statistics file (README format): start from its mean "
                    "eye (a population-typical start) instead of zero; the twin restarts follow either way")
    fi.add_argument("--seed", type=_count(0), default=0)
    fi.add_argument("--border", choices=["auto", "keep"], default="auto",
                    help="auto: leave out pixels the blur reaches from beyond the frame")
    fi.add_argument("--depth-edges", choices=["exclude", "keep"], default="exclude",
                    help="exclude: leave out the blur band around depth discontinuities (hidden surfaces)")
    fi.add_argument("--weights", help="per-pixel weights of the photo (.npy, or a grey PNG/TIFF: black = ignore)")
    fi.add_argument("-o", "--output", required=True, help="fit.json")
    fi.set_defaults(func=_cmd_fit_image)

    sp = sub.add_parser("sample", help="emcee posterior of a fit-image result (HDF5 chain + corner plot)")
    sp.add_argument("fit", help="fit.json from 'vrr fit-image'")
    sp.add_argument("--walkers", type=_count(2), default=32)
    sp.add_argument("--steps", type=_count(1), default=2000)
    sp.add_argument("--prior", help="population statistics JSON (Thibos 2002 format, see README)")
    sp.add_argument("--resume", action="store_true", help="continue the chain saved in --output")
    sp.add_argument("--overwrite", action="store_true", help="replace the chain in --output (kept until the new "
                    "one is complete)")
    sp.add_argument("-o", "--output", required=True, help="posterior.h5")
    sp.set_defaults(func=_cmd_sample)

    c = sub.add_parser("run", help="run a YAML config (with key=value overrides and sweeps) into a folder")
    c.add_argument("config", help="configs/*.yaml")
    c.add_argument("overrides", nargs="*", help="dotted key=value, e.g. rendering.focus_m=0.5")
    c.add_argument("--overwrite", action="store_true", help="replace an existing run folder (only one vrr run "
                   "made; replaced when the new run is complete)")
    c.set_defaults(func=_cmd_run)

    d = sub.add_parser("demo", help="the main job on defaults: demo scenes as each preset eye sees them")
    d.add_argument("--out", default="demo_out")
    d.add_argument("--seed", type=_count(0), default=0)
    d.set_defaults(func=_cmd_demo)
    return p


# Errors that come from what the user gave (values, files, paths): one line, exit 2.
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError, PermissionError)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except USER_ERRORS as err:
        if args.debug:
            raise
        print(f"vrr {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"vrr {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # a bug in vrr, not in the input: say so, without a wall of traceback
        if args.debug:
            raise
        print(f"vrr {args.command}: internal error: {type(err).__name__}: {_one_line(err)} "
              f"(rerun with 'vrr --debug {args.command} …' for the traceback)", file=sys.stderr)
        return EXIT_FAILURE


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= 600 else text[:597] + "..."


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
