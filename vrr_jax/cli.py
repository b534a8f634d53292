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
    """An output path with a known suffix (its folder and the other checks: :func:`_check_outputs`)."""
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise UsageError(f"{flag} {path}: expected a file ending in {' / '.join(suffixes)}")
    return p


def _check_outputs(outputs: dict[str, str | Path], inputs: dict[str, str | Path | None] | None = None) -> None:
    """Every file a command will write — its main output and the side outputs named after it — checked
    before any work (:func:`vrr_jax.safe_files.check_output_paths`): an existing folder that takes a
    new file, not a folder, no two outputs alike, no output that is an input."""
    from .safe_files import check_output_paths

    try:
        check_output_paths(outputs, inputs)
    except (OSError, ValueError) as err:
        raise UsageError(str(err)) from None


def _eye_file(spec: str) -> str | None:
    """``spec`` when it names an eye file (an input the outputs must not overwrite), None for a preset."""
    return spec if Path(spec).is_file() else None


def _load_eye(spec: str):
    from .eye import PRESETS, Eye, preset

    if spec in PRESETS:
        return preset(spec)
    if not Path(spec).is_file():
        raise UsageError(f"{spec}: neither a preset ({', '.join(PRESETS)}) nor an eye file")
    return Eye.load(spec)


def _cmd_eye(args) -> int:
    outputs = {flag: _check_output(path, suffix, flag) for flag, path, suffix in
               (("--plot", args.plot, (".png",)), ("--export-table", args.export_table, (".csv",))) if path}
    _check_outputs(outputs, {"eye": _eye_file(args.eye)})
    eye = _load_eye(args.eye)
    if args.pupil_diameter_mm is not None:
        eye = eye.with_pupil(args.pupil_diameter_mm)
    print(f"eye {eye.id or args.eye} {eye.eye}  pupil {eye.pupil_diameter_mm:g} mm  λ {eye.wavelength_nm:g} nm")
    from .clinical import paraxial_refraction
    from .metrics import metric_refraction

    print(f"refraction: {eye.refraction()}  (second-order terms)")
    print(f"refraction: {paraxial_refraction(eye.zernike_um, eye.pupil_diameter_mm)}  (paraxial: curvature at the "
          f"pupil centre)")
    print(f"refraction: {metric_refraction(eye)}  (sphere maximising the MTF area)")
    r = eye.rms()
    print(f"RMS: total {r.total_um:.4f} µm, lower order {r.lower_order_um:.4f} µm, higher order {r.higher_order_um:.4f} µm")
    print(eye.coefficient_table())
    from .metrics import image_quality

    quality = image_quality(eye, defocus_D=args.defocus_d)
    print(quality.summary())
    if args.export_table:
        from . import io

        io.write_zernike_table(args.export_table, eye.zernike_um, pupil_diameter_mm=eye.pupil_diameter_mm,
                               eye=eye.eye, wavelength_nm=eye.wavelength_nm)
        print(f"wrote {args.export_table}")
    if args.plot:
        _eye_plot(args.plot, eye, quality, args.defocus_d)
        print(f"wrote {args.plot}")
    return 0


def _eye_plot(path: str, eye, quality, defocus_D: float) -> None:
    """``vrr eye --plot``: the wavefront map, PSF and MTF of ``eye`` at ``defocus_D``."""
    from .charts import eye_chart
    from .metrics import wavefront_map_um
    from .psf import psf_stack

    common = dict(pixel_arcmin=quality.pixel_arcmin, on_clip="ignore")
    try:
        psf = psf_stack(eye, [defocus_D], method="wave", **common).psfs[0]
    except ValueError:  # too steep for wave optics: the geometric PSF, as image_quality does
        import jax

        psf = psf_stack(eye, [defocus_D], method="histogram", n_rays=1_000_000, key=jax.random.key(0),
                        noise_tolerance=1.0, **common).psfs[0]
    eye_chart(path, wavefront_map_um(eye, defocus_D), eye.pupil_radius_mm, psf, quality.pixel_arcmin, quality,
              title=f"{eye.id or 'eye'} {eye.eye}: {eye.pupil_diameter_mm:g} mm pupil, {defocus_D:+g} D; "
                    f"{quality.acuity_text()}")


def _cmd_fit_slopes(args) -> int:
    from . import io
    from .shack_hartmann import FRAME_OPTIONS, slopes_from_frame_files
    from .slope_fit import fit_slopes

    _check_outputs({"-o": _check_output(args.output, (".json",))},
                   {"slopes": args.slopes, "--spots": args.spots, "--reference": args.reference, "--dark": args.dark,
                    "--reference-dark": args.reference_dark})
    if args.spots:
        missing = [n for n in ("reference", "pixel_size_um", "focal_length_mm") if getattr(args, n) is None]
        if missing:
            raise UsageError(f"--spots needs {', '.join('--' + m.replace('_', '-') for m in missing)}")
        meas = slopes_from_frame_files(
            args.spots, args.reference, dark=args.dark, reference_dark=args.reference_dark,
            pixel_size_um=args.pixel_size_um, focal_length_mm=args.focal_length_mm,
            pupil_diameter_mm=args.pupil_diameter_mm, **{k: getattr(args, k) for k in FRAME_OPTIONS})
        print(meas.report(), file=sys.stderr)
        import warnings

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            fit = meas.fit(args.n_max, wavelength_nm=args.wavelength_nm)
        for w in caught:  # the untrustworthy flag's own warning is said once, below
            if str(w.message) != fit.untrustworthy:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        if fit.untrustworthy:
            import dataclasses

            flagged = dataclasses.replace(fit.eye, notes=f"UNTRUSTWORTHY: {fit.untrustworthy}")
            flagged.save(args.output)
            print(f"vrr fit-slopes: untrustworthy: {fit.untrustworthy} (wrote {args.output}, marked so in its notes)",
                  file=sys.stderr)
            return EXIT_UNTRUSTWORTHY
    elif args.slopes:
        cols = io.read_slopes_csv(args.slopes)
        fit = fit_slopes(cols["x_mm"], cols["y_mm"], cols["slope_x_mrad"], cols["slope_y_mrad"],
                         pupil_diameter_mm=args.pupil_diameter_mm, n_max=args.n_max, weights=cols.get("weight"),
                         lenslet_pitch_mm=args.lenslet_pitch_mm, wavelength_nm=args.wavelength_nm)
    else:
        raise UsageError("give a slopes CSV or --spots IMAGE --reference IMAGE")
    spot_residual = (f" ({fit.residual_rms_mrad * args.focal_length_mm:.3g} µm of spot motion)"
                     if args.spots else "")
    noise = (f", chi2/dof {fit.reduced_chi2:.3g} against the centroid noise" if fit.reduced_chi2 is not None else "")
    print(f"{fit.n_lenslets} lenslets, residual {fit.residual_rms_mrad:.4g} mrad RMS{spot_residual}, "
          f"condition number {fit.condition_number:.3g}{noise}", file=sys.stderr)
    fit.eye.save(args.output)
    print(f"wrote {args.output}: {fit.eye.refraction()}")
    return 0


def _cmd_simulate_spots(args) -> int:
    import jax

    from . import io
    from .shack_hartmann import LensletArray, flat_reference, simulate_spots

    _check_outputs({"-o": _check_output(args.output, (".npy", ".png", ".tif", ".tiff")),
                    "--reference": _check_output(args.reference, (".npy", ".png", ".tif", ".tiff"), "--reference")},
                   {"--eye": _eye_file(args.eye)})
    eye = _load_eye(args.eye)
    lenslets = LensletArray(args.lenslet_pitch_mm, args.focal_length_mm, args.pixel_size_um, args.sensor_pixels,
                            layout=args.layout)
    key = jax.random.key(args.seed) if args.photons_per_spot > 0 else None
    spots = simulate_spots(eye, lenslets, key=key, photons_per_spot=max(args.photons_per_spot, 1.0),
                           read_noise_e=args.read_noise_e)
    ref = flat_reference(lenslets)
    io.write_sensor_image(args.output, spots)
    io.write_sensor_image(args.reference, ref)
    print(f"wrote {args.output} and {args.reference} ({spots.shape[0]}x{spots.shape[1]} px)")
    return 0


def _cmd_import_zernike(args) -> int:
    from . import io
    from .eye import Eye

    _check_outputs({"-o": _check_output(args.output, (".json",))}, {"table": args.table})
    data = io.read_zernike_table(args.table, pupil_diameter_mm=args.pupil_diameter_mm, eye=args.eye,
                                 wavelength_nm=args.wavelength_nm, negate=args.negate)
    eye = Eye.from_dict(data, source=args.table)
    eye.save(args.output)
    print(f"wrote {args.output}: {int((np.asarray(eye.zernike_um) != 0).sum())} coefficients over "
          f"{eye.pupil_diameter_mm:g} mm, {eye.refraction()}")
    return 0


def _cmd_scene(args) -> int:
    from . import io
    from .scenes import load_scene

    _check_outputs({"-o": _check_output(args.output, (".exr",))})
    image, depth, fov = load_scene(args.name)
    io.write_exr(args.output, image, depth)
    print(f"wrote {args.output}: {image.shape[1]}x{image.shape[0]} px, linear RGB + Z (m), "
          f"{np.min(depth):.2f}–{np.max(depth):.2f} m; render it with --fov-deg {fov:.6g}")
    return 0


def _cmd_simulate_slopes(args) -> int:
    from . import io
    from .shack_hartmann import LensletArray
    from .zernike import slopes_mrad

    _check_outputs({"-o": _check_output(args.output, (".csv",))},
                   {"--eye": _eye_file(args.eye)})
    eye = _load_eye(args.eye)
    pupil = args.pupil_diameter_mm or eye.pupil_diameter_mm
    eye = eye.with_pupil(pupil)
    lenslets = LensletArray(pitch_mm=args.lenslet_pitch_mm)
    x, y = lenslets.centres_mm()
    keep = lenslets.fully_inside(x, y, pupil)
    x, y = x[keep], y[keep]
    sx, sy = (np.asarray(v, np.float64) for v in slopes_mrad(eye.zernike_um, x, y, eye.pupil_radius_mm))
    if args.noise_mrad > 0:
        rng = np.random.default_rng(args.seed)
        sx, sy = sx + args.noise_mrad * rng.normal(size=sx.shape), sy + args.noise_mrad * rng.normal(size=sy.shape)
    io.write_slopes_csv(args.output, x, y, sx, sy)
    print(f"wrote {args.output}: {x.size} lenslets of {args.lenslet_pitch_mm} mm inside the {pupil:g} mm pupil "
          f"(slopes at the lenslet centres{f', noise {args.noise_mrad} mrad' if args.noise_mrad > 0 else ''}); "
          f"fit it with: vrr fit-slopes {args.output} --pupil-diameter-mm {pupil:g}")
    return 0


def _pupil_centre(text: str):
    """An argparse type: ``image``, ``reference`` or ``X_MM,Y_MM``."""
    if text in ("image", "reference"):
        return text
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'image', 'reference' or X_MM,Y_MM, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"the pupil centre must be finite, got {text!r}")
    return (x, y)


def _number_or_auto(kind, minimum: float):
    """An argparse type: ``auto`` or a number (``kind``) of at least ``minimum``."""
    number = _number(kind, minimum=minimum, exclusive=False)

    def parse(text: str):
        return "auto" if text == "auto" else number(text)

    return parse


def _settings_from_flags(cls, args, names: dict[str, str]):
    """A settings object (:mod:`vrr_jax.settings`) from the flags that were given (the others keep
    the settings' defaults, which the help shows); a value the settings refuse is a usage error."""
    from .settings import SettingsError

    changes = {name: getattr(args, dest) for dest, name in names.items() if getattr(args, dest) is not None}
    try:
        return cls().replace_flat(**changes)
    except SettingsError as err:
        flag = {name: "--" + dest.replace("_", "-") for dest, name in names.items()}.get(err.field, err.field)
        raise UsageError(f"{flag}: {str(err).split(': ', 1)[-1]}") from None


RENDER_FLAGS = {"psf_method": "psf_method", "n_rays": "n_rays", "max_layers": "max_layers",
                "layer_spacing_d": "layer_spacing_D", "tolerance": "tolerance", "layer_chunk": "layer_chunk",
                "psf_size": "psf_size", "channel_wavelengths_nm": "channel_wavelengths_nm",
                "channel_tca_arcmin": "channel_tca_arcmin",
                "wavelengths_nm": "wavelengths_nm", "spectral_weights": "spectral_weights",
                "stiles_crawford": "stiles_crawford"}


def _int_or_auto(text: str) -> int | str:
    """An argparse type: an integer, or ``auto`` (the settings' AUTO; they check the range)."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or auto, got {text!r}") from None


def _numbers(text: str) -> tuple[float, ...]:
    """An argparse type: comma-separated numbers (``610,550,465``)."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return values


FIT_FLAGS = {"n_max": "n_max", "psf_method": "psf_method", "n_rays": "n_rays", "noise_sigma": "noise_sigma",
             "border": "border", "depth_edges": "depth_edges", "psf_size": "psf_size",
             "aberration_mrad": "aberration_mrad", "camera_blur": "camera_blur", "camera_crosstalk": "camera_crosstalk",
             "sharp_pixels": "sharp_pixels",
             "sharp_supersample": "sharp_supersample", "model_discrepancy": "model_discrepancy",
             "unmodelled_orders": "unmodelled_orders"}


def _cmd_render(args) -> int:
    from . import io
    from .render import render_layers
    from .settings import RenderSettings

    output = _check_output(args.output, (".png", ".tif", ".tiff", ".exr"))
    record = output.with_suffix(".render.json")  # what made the image: settings, eye, geometry
    _check_outputs({"-o": output, "-o (its record)": record},
                   {"--image": args.image, "--depth": args.depth, "--eye": _eye_file(args.eye)})
    settings = _settings_from_flags(RenderSettings, args, RENDER_FLAGS)
    eye = _load_eye(args.eye)
    if args.spectacles:
        from .accommodation import corrected

        eye = corrected(eye)
    from .accommodation import focus_for

    # --focus-m is the target: the eye accommodates to it as far as its far point (and, with --age-years,
    # its amplitude) allows — a relaxed myope sees beyond its far point blurred, not its whole myopia.
    focus = focus_for(eye, args.focus_m, age_years=args.age_years, lag_per_D=args.lag_per_d)
    focus_m = focus.focus_m
    print(f"accommodation: {focus}")
    if args.distance_m is not None:  # a photo without a depth map: one plane at that distance
        if args.depth is not None:
            raise UsageError("--distance-m puts the whole image at one distance; it excludes --depth")
        image = io.read_image(args.image)
        depth = np.full(image.shape[:2], float(args.distance_m))
    else:
        image, depth = io.read_rgbd(args.image, args.depth, depth_scale_m=args.depth_scale_m)
    out, info = render_layers(image, depth, eye, fov_deg=args.fov_deg, focus_m=focus_m, settings=settings,
                              pupil_diameter_mm=args.pupil_diameter_mm, progress=not args.quiet)
    # auto's choices: logged by vrr_jax.auto (shown unless --quiet)
    out = np.asarray(out)
    if args.output.lower().endswith(".exr"):
        io.write_exr(args.output, out, depth)
    else:
        io.write_png(args.output, out)
    io.write_json(record, {"image": Path(args.output).name, "settings": info.settings.to_dict(),
                           "eye": eye.to_dict(), "fov_deg": args.fov_deg,
                           "focus_m": "inf" if math.isinf(focus_m) else focus_m,
                           "focus": focus.as_dict(),
                           "pupil_diameter_mm": args.pupil_diameter_mm or eye.pupil_diameter_mm,
                           "auto": None if info.auto is None else info.auto.as_dict()})
    print(f"wrote {args.output} (+ {record.name}): {len(info.used_layers)} layers of {info.plan.n_layers} at "
          f"{info.plan.spacing_D:.3f} D, {info.pixel_arcmin:.2f} arcmin/pixel, PSFs {info.psfs.psfs.shape[-1]} px "
          f"({info.psfs.method})")
    return 0


def _cmd_fit_image(args) -> int:
    import jax

    from . import io
    from .inverse import fit_image
    from .settings import FitSettings, SettingsError

    output = _check_output(args.output, (".json",))
    residual_png = output.with_name(output.stem + "_residual.png")
    given = {"--sharp": args.sharp, "--depth": args.depth, "--observed": args.observed, "--weights": args.weights,
             "--camera-psf": args.camera_psf, "--camera-mtf": args.camera_mtf}
    if args.camera_psf is not None and args.camera_mtf is not None:
        raise UsageError("--camera-psf and --camera-mtf: give one measured camera, not both")
    for flag, value in given.items():
        if value is not None and not Path(value).is_file():
            raise UsageError(f"{flag} {value}: no such file")
    _check_outputs({"-o": output, "-o (its data)": output.with_name(output.stem + ".data.npz"),
                    "-o (its residual chart)": residual_png}, given)
    settings = _settings_from_flags(FitSettings, args, FIT_FLAGS)
    try:
        settings.error_model()  # the error bars' calibration exists for these flags
    except SettingsError as err:
        raise UsageError(f"--unmodelled-orders {settings.unmodelled_orders} with --sharp-supersample "
                         f"{settings.sharp_supersample}: {str(err).split(': ', 1)[-1]}") from None
    sharp, depth = io.read_rgbd(args.sharp, args.depth)
    observed = io.read_image(args.observed)
    weights = None if args.weights is None else io.read_weights(args.weights)
    camera = {"camera_psf": None if args.camera_psf is None else io.read_array(args.camera_psf, "--camera-psf", ndim=2),
              "camera_mtf": None if args.camera_mtf is None else io.read_array(args.camera_mtf, "--camera-mtf", ndim=2)}
    start = None
    if args.start_population:
        from .posterior import population_prior

        start = np.concatenate([np.zeros(3), population_prior(args.start_population,
                                                              pupil_diameter_mm=args.pupil_diameter_mm).mean_um])
    fit = fit_image(sharp, depth, observed, fov_deg=args.fov_deg, focus_m=args.focus_m,
                    pupil_diameter_mm=args.pupil_diameter_mm, key=jax.random.key(args.seed), settings=settings,
                    weights=weights, start_um=start, progress=not args.quiet, **camera)
    from .charts import residual_chart

    residual_chart(residual_png, fit.residual, fit.noise_sigma)
    inputs = {k: None if v is None else str(Path(v).resolve()) for k, v in
              (("sharp", args.sharp), ("depth", args.depth), ("observed", args.observed), ("weights", args.weights),
               ("camera_psf", args.camera_psf), ("camera_mtf", args.camera_mtf))}
    fit.save(args.output, extra={"inputs": inputs, "observed": "photo", "seed": args.seed,
                                 "start_um": None if start is None else start.tolist()})
    print(f"wrote {args.output} (+ {Path(args.output).stem}.data.npz) and {residual_png}: {fit.eye.refraction()}; "
          f"reduced chi-square {fit.reduced_chi2:.2f} on {fit.used_fraction:.0%} of the pixels ({fit.psf_method} PSFs)"
          + ("  (AMBIGUOUS: another solution fits equally well, see alternatives)" if fit.ambiguous else "")
          + ("  (MISFIT: the model does not explain the photo to its noise; errors are the robust ones — see the "
             "residual image)" if fit.misfit else ""))
    if fit.misfit:  # written, but flagged: the exit code says so
        orders = (f", orders above --n-max beyond the population's (p = {fit.unmodelled_orders_p_value:.1e}; fit "
                  "with a larger --n-max)" if fit.unmodelled_orders_flagged else "")
        print(f"vrr fit-image: untrustworthy: reduced chi-square {fit.reduced_chi2:.2f}, residual correlation "
              f"{fit.residual_correlation:.2f}{orders} (wrote {args.output})", file=sys.stderr)
        return EXIT_UNTRUSTWORTHY
    return 0


def _cmd_sample(args) -> int:
    import jax

    from . import io
    from .inverse import ImageFit
    from .posterior import claim_chain, corner_plot, population_prior, sample_posterior, sandwich_adjusted

    out_path = _check_output(args.output, (".h5", ".hdf5"))
    stem = out_path.with_suffix("")
    corner_png, summary_json = Path(f"{stem}_corner.png"), Path(f"{stem}_summary.json")
    fit_path = Path(args.fit)
    data_path = fit_path.with_name(fit_path.stem + ".data.npz")
    _check_outputs({"-o": out_path, "-o (its corner plot)": corner_png, "-o (its summary)": summary_json},
                   {"fit": fit_path, "fit (its data)": data_path, "--prior": args.prior})
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    if out_path.exists() and not (args.resume or args.overwrite):
        raise UsageError(f"-o {args.output} exists (a saved chain?): --resume continues it, --overwrite replaces it")
    if args.resume and out_path.exists():
        import h5py

        if not h5py.is_hdf5(out_path):
            raise UsageError(f"-o {args.output}: not an HDF5 chain file; cannot --resume from it")
    try:
        fit = ImageFit.load(args.fit)
    except (ValueError, FileNotFoundError) as err:
        raise UsageError(str(err)) from None
    pupil = fit.geometry["pupil_diameter_mm"]
    prior = population_prior(args.prior, pupil_diameter_mm=pupil) if args.prior else None
    key = jax.random.wrap_key_data(np.asarray(fit.geometry["key_data"], np.uint32))
    with claim_chain(out_path):  # a second sampler of this chain is refused before anything is touched
        if out_path.exists():  # the old chain's plot and summary would describe a chain about to change:
            for derived in (corner_png, summary_json):  # removed now (the chain itself stays until the new
                derived.unlink(missing_ok=True)       # one is complete); rewritten from the new chain below
        result = sample_posterior(fit, n_walkers=args.walkers, n_steps=args.steps, prior=prior, key=key,
                                  backend_path=args.output, resume=args.resume, overwrite=args.overwrite,
                                  progress=not args.quiet, moves=args.moves)
    if args.adjust == "sandwich":
        result = sandwich_adjusted(result, fit, prior)
    corner_plot(result, corner_png)
    summary = {"parameter_names": list(result.parameter_names), "mean": result.mean.tolist(),
               "interval_68": result.interval(0.68).tolist(), "interval_95": result.interval(0.95).tolist(),
               "tau": result.tau.tolist(), "acceptance_fraction": result.acceptance_fraction,
               "n_steps": result.n_steps, "burn": result.burn, "thin": result.thin, "converged": result.converged,
               "moves": args.moves, "fit_misfit": bool(fit.misfit), "adjusted": result.adjusted,
               "rhat": result.rhat.tolist(), "ess_bulk": result.ess.tolist()}
    io.write_json(summary_json, summary)
    d = {k: math.nan if v is None else v for k, v in result.diagnostics().items()}  # nan: too short to estimate
    print(f"wrote {args.output}, {corner_png}, {summary_json} (τ_max {d['tau_max']:.1f}, acceptance "
          f"{result.acceptance_fraction:.2f}, R-hat max {d['rhat_max']:.3f}, bulk ESS min {d['ess_bulk_min']:.0f})")
    return 0


def _cmd_run(args) -> int:
    from .config import load_config
    from .runner import run_config

    folder = run_config(load_config(args.config, args.overrides), overwrite=args.overwrite, progress=not args.quiet)
    print(f"wrote {folder}")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    _check_outputs({"--out": out / "contact_sheet.png"})  # a read-only folder is found now, not after the renders
    for path in run_demo(out, seed=args.seed):
        print(f"wrote {path}")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``vrr render: error: argument --focus-m: …``), exit code 2, and no
    abbreviated flags (``--fov`` is not silently ``--fov-deg``: a script means what it spells)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _global_flags() -> argparse.ArgumentParser:
    """``--debug`` and ``--quiet``, also accepted after the subcommand (``vrr render … --quiet``);
    their defaults are the main parser's (SUPPRESS here, so a flag not repeated does not reset it)."""
    flags = argparse.ArgumentParser(add_help=False)
    flags.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the traceback of an error (and debug log messages)")
    flags.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS,
                       help="no progress bars and no info messages")
    return flags


def _command(sub, name: str, **kwargs) -> argparse.ArgumentParser:
    """A subcommand's parser, with the global flags."""
    return sub.add_parser(name, parents=[_global_flags()], **kwargs)


def _parser() -> argparse.ArgumentParser:
    from .settings import DEFAULT_RAYS, POSTERIOR_MOVES, FitSettings, RenderSettings

    p = _Parser(prog="vrr", description="vision-realistic rendering from measured eye optics",
                                epilog="exit codes: 0 ok, 2 usage or input error (nothing written), 1 internal "
                                       "failure, 3 result flagged untrustworthy. Compiled programs are kept in "
                                       "~/.cache/vrr_jax/xla ($VRR_JAX_COMPILE_CACHE: another folder, or 'off')")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error (and debug log messages)")
    p.add_argument("--quiet", action="store_true", help="no progress bars and no info messages (warnings and "
                   "errors still go to stderr)")
    from . import __version__

    p.add_argument("--version", action="version", version=f"vrr {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    e = _command(sub, "eye", help="print an eye's refraction, RMS, coefficients and image quality (Strehl, MTF, "
                                   "encircled energy)")
    e.add_argument("eye", help="eye JSON file or preset name")
    e.add_argument("--pupil-diameter-mm", type=_POSITIVE, help="evaluate at a smaller pupil (default: the eye's)")
    e.add_argument("--defocus-d", type=_number(float), default=0.0, help="image quality of a point this many "
                   "diopters from focus (positive: nearer, as myopia; default: 0)")
    e.add_argument("--plot", help="also write a chart: wavefront map, PSF and MTF (.png)")
    e.add_argument("--export-table", help="also write the coefficients as a Zernike table (.csv, the format of "
                   "vrr import-zernike)")
    e.set_defaults(func=_cmd_eye)

    f = _command(sub, "fit-slopes", help="fit Zernike coefficients to Shack-Hartmann slopes or spot images")
    f.add_argument("slopes", nargs="?", help="CSV with x_mm,y_mm,slope_x_mrad,slope_y_mrad[,weight]")
    f.add_argument("--spots", help="spot frame instead of a CSV: .npy, 8/16-bit .png/.tif (raw counts, not "
                   "sRGB), or MATLAB .mat (FILE.mat:VARIABLE when it holds several)")
    f.add_argument("--reference", help="flat-wavefront reference frame (the lenslet layout is read from it)")
    f.add_argument("--dark", help="dark frame subtracted from the spot frame (and from the reference unless "
                   "--reference-dark)")
    f.add_argument("--reference-dark", help="the reference's own dark frame")
    f.add_argument("--pixel-size-um", type=_POSITIVE, help="sensor pixel pitch (with --spots)")
    f.add_argument("--lenslet-pitch-mm", type=_POSITIVE, help="lenslet pitch; with --spots, checked against the "
                   "reference (default: read from it); with a CSV, average the model over square lenslets")
    f.add_argument("--lenslet-layout", choices=["auto", "square", "hex"], help="what the array is; a reference "
                   "that contradicts it is an error (default: auto, read from the reference)")
    f.add_argument("--pupil-centre", type=_pupil_centre, help="'image' (default), 'reference' (the middle of the "
                   "reference's spots) or X_MM,Y_MM from the image centre")
    f.add_argument("--electrons-per-count", type=_POSITIVE, help="photo-electrons per frame unit, for the "
                   "centroid noise (default: 1, a frame in electrons)")
    f.add_argument("--reference-frames", type=_number(float, minimum=1, exclusive=False, allow_inf=True),
                   help="frames averaged into the reference (inf: noise-free; default: 1)")
    f.add_argument("--focal-length-mm", type=_POSITIVE, help="lenslet focal length (with --spots)")
    f.add_argument("--pupil-diameter-mm", type=_POSITIVE, required=True, help="the measured pupil")
    f.add_argument("--n-max", type=_count(1), default=6, help="highest radial order fitted (default: 6)")
    f.add_argument("--wavelength-nm", type=_POSITIVE, default=550.0, help="measurement wavelength (default: 550)")
    f.add_argument("-o", "--output", required=True, help="eye JSON to write")
    f.set_defaults(func=_cmd_fit_slopes)

    s = _command(sub, "simulate-spots", help="simulate a Shack-Hartmann spot image and its reference")
    s.add_argument("--eye", default="keratoconus", help="eye JSON or preset (default: keratoconus)")
    s.add_argument("--lenslet-pitch-mm", type=_POSITIVE, default=0.4, help="lenslet pitch (default: 0.4)")
    s.add_argument("--focal-length-mm", type=_POSITIVE, default=24.0, help="lenslet focal length (default: 24)")
    s.add_argument("--pixel-size-um", type=_POSITIVE, default=10.0, help="sensor pixel pitch (default: 10)")
    s.add_argument("--sensor-pixels", type=_count(16), default=720, help="sensor side in pixels (default: 720)")
    s.add_argument("--layout", choices=["square", "hex"], default="square", help="lenslet lattice (default: square)")
    s.add_argument("--photons-per-spot", type=_number(float, minimum=0, exclusive=False), default=5000.0,
                   help="photons per spot; 0 for a noise-free image (default: 5000)")
    s.add_argument("--read-noise-e", type=_number(float, minimum=0, exclusive=False), default=3.0,
                   help="read noise, electrons RMS (default: 3)")
    s.add_argument("--seed", type=_count(0), default=0, help="noise seed (default: 0)")
    s.add_argument("-o", "--output", required=True, help="spot image to write (.npy, or 16-bit .png/.tif)")
    s.add_argument("--reference", required=True, help="where to write the flat reference image")
    s.set_defaults(func=_cmd_simulate_spots)

    iz = _command(sub, "import-zernike", help="an aberrometer's exported Zernike table (CSV) as an eye file")
    iz.add_argument("table", help="CSV with an index column (j, osa, noll, or n and m) and coefficient_um (or "
                    "coefficient_nm); '# pupil_diameter_mm: 6' / '# eye: OD' lines are read (vrr_jax.io."
                    "read_zernike_table states the convention)")
    iz.add_argument("--pupil-diameter-mm", type=_POSITIVE, help="the pupil the coefficients are over (default: "
                    "the table's)")
    iz.add_argument("--eye", choices=["OD", "OS"], help="right or left eye (default: the table's)")
    iz.add_argument("--wavelength-nm", type=_POSITIVE, help="measurement wavelength (default: the table's, or 550)")
    iz.add_argument("--negate", action="store_true", help="flip every sign (an instrument that reports the "
                    "reference minus the wavefront)")
    iz.add_argument("-o", "--output", required=True, help="eye.json to write")
    iz.set_defaults(func=_cmd_import_zernike)

    sc = _command(sub, "scene", help="write a built-in scene (room, eye-chart, motorcycle) as EXR: RGB + depth")
    sc.add_argument("name", choices=["room", "eye-chart", "motorcycle"], help="the built-in scene")
    sc.add_argument("-o", "--output", required=True, help="scene.exr (linear RGB + Z in metres)")
    sc.set_defaults(func=_cmd_scene)

    ss = _command(sub, "simulate-slopes", help="write an eye's Shack-Hartmann slope table (CSV) for fit-slopes")
    ss.add_argument("--eye", default="lasik-post", help="eye JSON or preset (default: lasik-post)")
    ss.add_argument("--pupil-diameter-mm", type=_POSITIVE, help="measured pupil (default: the eye's)")
    ss.add_argument("--lenslet-pitch-mm", type=_POSITIVE, default=0.4, help="lenslet pitch (default: 0.4)")
    ss.add_argument("--noise-mrad", type=_number(float, minimum=0, exclusive=False), default=0.0,
                    help="Gaussian slope noise, mrad (default: 0)")
    ss.add_argument("--seed", type=_count(0), default=0, help="noise seed (default: 0)")
    ss.add_argument("-o", "--output", required=True, help="slopes.csv (x_mm,y_mm,slope_x_mrad,slope_y_mrad)")
    ss.set_defaults(func=_cmd_simulate_slopes)

    r = _command(sub, "render", help="render an image + depth as an eye sees it")
    r.add_argument("--image", required=True, help="EXR with R,G,B(+Z), or PNG/TIFF (sRGB) with --depth")
    r.add_argument("--depth", help="depth in metres: EXR (Z), .npy, or 16-bit PNG with --depth-scale-m")
    r.add_argument("--depth-scale-m", type=_POSITIVE, help="metres per count of an integer depth image")
    r.add_argument("--distance-m", type=_DISTANCE, help="no depth map: the whole image is one plane at this "
                   "distance (a photo, a chart, a screen; inf allowed)")
    r.add_argument("--eye", required=True, help="eye JSON file or preset name")
    r.add_argument("--fov-deg", type=_POSITIVE, required=True, help="horizontal field of view of the image")
    r.add_argument("--focus-m", type=_DISTANCE, default=float("inf"), help="the target the eye looks at: it "
                   "accommodates to it within its far point (a relaxed myope focuses no farther than -1/M) and, "
                   "with --age-years, its amplitude (default: infinity, the eye relaxed)")
    r.add_argument("--age-years", type=_number(float, minimum=0, exclusive=False), help="the eye's age: its "
                   "accommodation is bounded by Hofstetter's amplitude (default: unbounded, only the far point "
                   "limits it)")
    r.add_argument("--lag-per-d", type=_number(float, minimum=0, exclusive=False), default=0.0,
                   help="accommodative lag per diopter of demand, with --age-years (default: 0)")
    r.add_argument("--spectacles", action="store_true", help="render behind a full correction of the eye's "
                   "second-order refraction (default: off)")
    r.add_argument("--pupil-diameter-mm", type=_POSITIVE, help="smaller than measured is fine; larger is refused "
                   "(default: the eye's)")
    rd = RenderSettings().flat()  # the defaults shown are the settings' own (vrr_jax.settings)
    r.add_argument("--psf-method", choices=["histogram", "splat", "wave", "auto"],
                   help=f"PSF method (default: {rd['psf_method']})")
    r.add_argument("--max-layers", type=_count(1), help=f"at most this many depth layers (default: {rd['max_layers']})")
    r.add_argument("--layer-spacing-d", type=_number_or_auto(float, 1e-6),
                   help="layer spacing in diopters, or 'auto' (default: θ/p)")
    r.add_argument("--n-rays", type=_number_or_auto(int, 16), help="rays per PSF, or 'auto' (default: "
                   f"{DEFAULT_RAYS['histogram']:,} histogram, {DEFAULT_RAYS['splat']:,} splat)")
    r.add_argument("--psf-size", type=_count(3), help="PSF grid in pixels, odd (default: holds 99.9%% of the energy)")
    r.add_argument("--tolerance", type=_POSITIVE, help=f"auto: RMS error relative to the contrast (default: "
                   f"{rd['tolerance']})")
    r.add_argument("--layer-chunk", type=_count(1), help="layers blurred per compiled call (default: chosen from "
                   "the frame size to bound memory)")
    r.add_argument("--channel-wavelengths-nm", type=_numbers, help="one wavelength per image channel, e.g. "
                   "610,550,465: each channel rendered with its own PSFs and the eye's chromatic aberration "
                   "(default: one PSF for all channels)")
    r.add_argument("--channel-tca-arcmin", type=_numbers, help="with --channel-wavelengths-nm: transverse "
                   "chromatic aberration, each channel's image offset right,up in arcmin, e.g. 0.5,0,0,0,-0.8,0.2 "
                   "(default: none)")
    r.add_argument("--wavelengths-nm", type=_numbers, help="wave optics: one broadband PSF summed over these "
                   "wavelengths (default: the eye's)")
    r.add_argument("--spectral-weights", type=_numbers, help="weights of --wavelengths-nm (default: equal)")
    r.add_argument("--stiles-crawford", action="store_const", const=True, help="apodise the pupil by the "
                   "Stiles-Crawford effect (default: off)")
    r.add_argument("-o", "--output", required=True, help=".png (sRGB) or .exr (linear, with Z); the settings used "
                   "go to <output stem>.render.json beside it")
    r.set_defaults(func=_cmd_render)

    fi = _command(sub, "fit-image", help="recover Zernike coefficients from a blurred photo of a known scene")
    fi.add_argument("--sharp", required=True, help="the sharp scene: EXR with Z, or an image with --depth")
    fi.add_argument("--depth", help="depth in metres (EXR/.npy) when --sharp has none")
    fi.add_argument("--observed", required=True, help="the photo as blurred by the eye (PNG/TIFF sRGB or EXR)")
    fi.add_argument("--fov-deg", type=_POSITIVE, required=True, help="horizontal field of view of --sharp (degrees)")
    fi.add_argument("--focus-m", type=_DISTANCE, default=float("inf"), help="where the eye was focused (default: inf)")
    fi.add_argument("--pupil-diameter-mm", type=_POSITIVE, required=True, help="the eye's pupil in the photo")
    fd = FitSettings().flat()
    fi.add_argument("--n-max", type=_count(2), help=f"highest radial order fitted (default: {fd['n_max']})")
    fi.add_argument("--psf-method", choices=["auto", "wave", "splat"],
                    help="forward-model PSFs (default auto: wave optics where it can sample the blur, else splat)")
    fi.add_argument("--n-rays", type=_count(16), help=f"splat rays per PSF (default: {fd['n_rays']:,})")
    fi.add_argument("--noise-sigma", type=_POSITIVE, help="known Gaussian noise (linear units); default: fitted")
    fi.add_argument("--psf-size", type=_count(3), help="the model's PSF grid in pixels, odd (default: the scene's "
                    "largest defocus blur plus --aberration-mrad)")
    fi.add_argument("--aberration-mrad", type=_POSITIVE, help="ray-angle allowance for the unknown eye, sizing the "
                    f"PSF and wave pupil grids (default: {fd['aberration_mrad']:g})")
    fi.add_argument("--start-population", help="population statistics file (README format): start from its mean "
                    "eye (a population-typical start) instead of zero; the twin restarts follow either way")
    fi.add_argument("--seed", type=_count(0), default=0, help="PRNG seed of the model's rays (default: 0)")
    fi.add_argument("--border", choices=["auto", "keep"],
                    help="auto (default): leave out pixels the blur reaches from beyond the frame")
    fi.add_argument("--depth-edges", choices=["exclude", "keep"],
                    help="exclude (default): leave out the blur band around depth discontinuities (hidden surfaces)")
    fi.add_argument("--weights", help="per-pixel weights of the photo (.npy, or a grey PNG/TIFF: black = ignore)")
    fi.add_argument("--camera-blur", choices=["auto", "fit", "off"],
                    help="the camera's own blur: fit a Gaussian's variance (a nuisance parameter), off, or auto "
                    "(default: fitted unless --camera-psf/--camera-mtf is given)")
    fi.add_argument("--camera-crosstalk", choices=["fit", "off"],
                    help="the sensor's nearest-neighbour crosstalk: fit its variance (a second nuisance parameter) "
                    "or off (default; the calibrated error model was made without it)")
    fi.add_argument("--camera-psf", help="a measured camera PSF in sensor pixels (.npy [k, k], odd k, centred)")
    fi.add_argument("--camera-mtf", help="a measured radial camera MTF (.npy or .csv [n, 2]: cycles/pixel, MTF)")
    fi.add_argument("--sharp-pixels", choices=["integrated", "point"],
                    help="integrated (default): --sharp is a camera image whose pixels integrate light; point: "
                    "point samples of the scene at pixel centres")
    fi.add_argument("--sharp-supersample", type=int, metavar="K",
                    help="--sharp and --depth hold KxK pixels per photo pixel (a target known finer than the camera "
                    "samples it): the model renders at that pitch and integrates over each photo pixel (default: 1)")
    fi.add_argument("--model-discrepancy", choices=["spread", "off"],
                    help="spread (default): the error bars include the answer's spread across plausible forward "
                    "models; off: noise only")
    fi.add_argument("--unmodelled-orders", type=_int_or_auto, metavar="K",
                    help="the K radial orders above --n-max that the fit leaves out enter the error bars at their "
                    "population size, and move the answer by what the photo says of them (default auto: 2 with "
                    "--sharp-supersample 2 or more, else 0)")
    fi.add_argument("-o", "--output", required=True, help="fit.json")
    fi.set_defaults(func=_cmd_fit_image)

    sp = _command(sub, "sample", help="emcee posterior of a saved fit (HDF5 chain + corner plot)")
    sp.add_argument("fit", help="fit.json from 'vrr fit-image' or a 'vrr run' folder (sampled without refitting)")
    sp.add_argument("--walkers", type=_count(2), default=None,
                    help="emcee walkers (default: 32, or 2 per parameter where that is more)")
    sp.add_argument("--steps", type=_count(1), default=2000, help="step budget: sampling stops earlier once the chain "
                    "is 50 autocorrelation times long (default: 2000)")
    sp.add_argument("--moves", choices=POSTERIOR_MOVES, default=POSTERIOR_MOVES[0],
                    help="laplace (default): proposals mostly from the fit's Laplace approximation, Metropolis-"
                    "Hastings corrected (tau ~ 3-6 steps); de: differential evolution alone; stretch: emcee's default")
    sp.add_argument("--adjust", choices=["none", "sandwich"], default="none",
                    help="sandwich: map the samples to the fit's robust (sandwich) spread for the corner plot and "
                    "intervals, where the residuals are not white noise (a fit flagged misfit); the chain file "
                    "keeps the raw samples (default: none)")
    sp.add_argument("--prior", help="population statistics JSON (Thibos 2002 format, see README)")
    sp.add_argument("--resume", action="store_true", help="continue the chain saved in --output")
    sp.add_argument("--overwrite", action="store_true", help="replace the chain in --output (kept until the new "
                    "one is complete)")
    sp.add_argument("-o", "--output", required=True, help="posterior.h5")
    sp.set_defaults(func=_cmd_sample)

    c = _command(sub, "run", help="run a YAML config (with key=value overrides and sweeps) into a folder")
    c.add_argument("config", help="configs/*.yaml")
    c.add_argument("overrides", nargs="*", help="dotted key=value, e.g. rendering.focus_m=0.5")
    c.add_argument("--overwrite", action="store_true", help="replace an existing run folder (only one vrr run "
                   "made; replaced when the new run is complete)")
    c.set_defaults(func=_cmd_run)

    d = _command(sub, "demo", help="the main job on defaults: demo scenes as each preset eye sees them")
    d.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    d.add_argument("--seed", type=_count(0), default=0, help="PRNG seed (default: 0)")
    d.set_defaults(func=_cmd_demo)
    return p


# Errors that come from what the user gave (values, files, paths): one line, exit 2.
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError, PermissionError)


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """Warnings go to the ``vrr_jax`` logger, one line each (``vrr: UserWarning: …``), without the source
    line that raised them."""
    import logging

    logging.getLogger("vrr_jax").warning("%s: %s", category.__name__, message)


COMPILE_CACHE_ENV = "VRR_JAX_COMPILE_CACHE"  # a folder for compiled programs, or "off"
COMPILE_CACHE_MAX_BYTES = 1 << 30  # JAX evicts the least recently used programs beyond this


def compile_cache_dir(environ=None) -> Path | None:
    """Where ``vrr`` keeps compiled XLA programs between runs: ``$VRR_JAX_COMPILE_CACHE`` (``off``, ``0``
    or empty: nowhere), else ``$XDG_CACHE_HOME/vrr_jax/xla`` (default ``~/.cache/vrr_jax/xla``)."""
    import os

    environ = os.environ if environ is None else environ
    value = environ.get(COMPILE_CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "0", "off", "no", "false") else Path(value).expanduser()
    return Path(environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "vrr_jax" / "xla"


def _use_compile_cache(log) -> None:
    """JAX's persistent compilation cache for this process (the command line's, not the library's,
    choice): a second ``vrr fit-image`` of a photo of the same size skips XLA's compilation (the
    built-in room, ``--n-max 3``: 25 → 22 s; BENCHMARKS). The folder holds only what JAX writes there."""
    import jax

    folder = compile_cache_dir()
    if folder is None:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        log.debug("compilation cache off: cannot create %s (%s)", folder, err)
        return
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_compilation_cache_max_size", COMPILE_CACHE_MAX_BYTES)
    log.debug("compiled programs cached in %s", folder)


def main(argv: list[str] | None = None) -> int:
    import logging
    import warnings

    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # config overrides may follow a flag (vrr run cfg.yaml --overwrite scene.downsample=8)
        if args.command == "run" and all("=" in e and not e.startswith("-") for e in extra):
            args.overrides = list(args.overrides) + extra
        else:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    log = logging.getLogger("vrr_jax")  # the package's messages: info (auto's choices …), warnings
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("vrr: %(message)s"))
    level, propagate = log.level, log.propagate
    log.addHandler(handler)
    log.propagate = False  # one line per message, even where a library configured the root logger
    log.setLevel(logging.DEBUG if args.debug else logging.WARNING if args.quiet else logging.INFO)
    _use_compile_cache(log)
    try:
        with warnings.catch_warnings():  # restored on return: only the command's own warnings are logged
            warnings.showwarning = _show_warning
            if not args.debug:  # a dependency's deprecation notices are not the user's business
                warnings.simplefilter("ignore", DeprecationWarning)
            return _dispatch(args)
    finally:
        log.removeHandler(handler)
        log.setLevel(level)
        log.propagate = propagate


def _dispatch(args) -> int:
    """Run the command; its exit code does not depend on ``--debug`` (which adds the traceback)."""
    import traceback

    from .safe_files import is_environment_error

    try:
        return args.func(args)
    except USER_ERRORS as err:
        if args.debug:
            traceback.print_exc()
        print(f"vrr {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"vrr {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        if args.debug:
            traceback.print_exc()
        if is_environment_error(err):  # the machine's, not ours: a full disk, a read-only folder, memory
            what = "out of memory" if isinstance(err, MemoryError) else _one_line(err)
            print(f"vrr {args.command}: error: {what}", file=sys.stderr)
            return EXIT_USAGE
        # a bug in vrr, not in the input: say so, without a wall of traceback
        print(f"vrr {args.command}: internal error: {type(err).__name__}: {_one_line(err)} "
              f"(rerun with 'vrr --debug {args.command} …' for the traceback)", file=sys.stderr)
        return EXIT_FAILURE


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= 600 else text[:597] + "..."


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
