"""Inverse fits as each mismatch between model and photo is added in turn (photos of
:mod:`vrr_jax.photos`, which shares the model's PSF code: self-consistency), and the calibration
ladder of every study: error, error in units of the reported σ, and interval coverage.

Setup (the inverse-robustness issue's case): 128×128 photos at 3.75′ pixels, scenes of three
textured planes at 0.4 / 1 / 2.5 m, eye focused at 1 m, 5 mm pupil, n_max = 4 (j = 3…14). Eyes are
drawn from the Indiana Aberration Study statistics (Thibos et al. 2002, 6 mm,
``../shared/data/thibos2002``), truncated to n ≤ 4 and rescaled exactly to 5 mm; c(2,0) is replaced
by N(0, 0.15 µm) (a corrected refraction; the population's ±1.5 D would dominate the blur). Two
scenes: ``room`` (brick wall, poster, cup) and ``cards`` (gravel, a cat card, a text card).

Ladder (photo → what the fit is given); every photo has 1% Gaussian noise unless said otherwise:

1. ``self-consistent`` — the fitting model's own render (labelled so: an inverse crime).
2. ``+ exact occlusion`` — :func:`vrr_jax.photos.render_truth`: per-ray, front-to-back, true hidden
   surfaces (16 384 pupil rays).
3. ``+ scene beyond the frame`` — the photo is the centre crop of a wider scene; the fit gets the crop.
4. ``+ diffraction`` — wave-optics truth (each true plane blurred by its wave PSF).
5. ``+ 8-bit sRGB`` — encoded, rounded, decoded. **The target case** (all mismatches of the issue's
   target, plus diffraction and 8 bits): every eye.
6. ``+ Poisson & read noise`` — 10⁴ photons per unit intensity, 3 e⁻ read noise, instead of Gaussian.
7. ``+ misregistration`` — the photo shifted by (0.3, −0.2) px: every eye.

Fits: ``naive`` (every pixel trusted, Fisher covariance, splat PSFs), ``splat`` (the defaults but
geometric PSFs), ``default`` (the defaults: border and depth-edge bands left out, cluster-robust
covariance, ``psf_method="auto"`` → wave optics), and ``default, wide sharp`` (the wider scene given
as ``sharp``).

    .venv/bin/python experiments/inverse_independent.py [--eyes 30] [--ladder-eyes 4]
    .venv/bin/python experiments/inverse_independent.py --time-256
    .venv/bin/python experiments/inverse_independent.py --calibration-ladder

Output: experiments/results/inverse_independent.{csv,md,png} and inverse_independent_256.json.

Every photo above comes from :mod:`vrr_jax.photos`, whose wave "truth" blurs each plane with the
fitting model's own PSF code: these steps are self-consistency checks, not accuracy claims.
``--calibration-ladder`` puts them beside the photos that share no code with the model — the
independent camera generator's ladder (``inverse_camera.py`` at 96² and 128², 30 Indiana eyes per
step, fitted at λ = 1 and scored here with the current defaults' λ and Student-t intervals; given a
sharp image at the photo's pitch, 2× finer without the unmodelled orders (``_k2``), and 2× finer with
its defaults, ``unmodelled_orders=2`` (``_k2_orders2``), each at its own calibration) and
``../shared/data/camera-photos-v1`` (``camera_photos_v1.py`` with the defaults) — as one table and one
chart of the error in units of the reported σ per step: experiments/results/calibration_ladder.{csv,md,png}.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import COMMITTED_RESULTS, RESULTS, machine, write_csv  # noqa: E402

import vrr_jax as vrr  # noqa: E402
from vrr_jax.inverse import ImageFitter  # noqa: E402
from vrr_jax.photos import render_truth, simulate_photo  # noqa: E402
from vrr_jax.scenes import LayeredScene  # noqa: E402
from vrr_jax.scenes import _texture, room  # noqa: E402

KEY = jax.random.key(0)
SIZE, MARGIN, PIXEL_ARCMIN, FOCUS, PUPIL, N_MAX = 128, 16, 3.75, 1.0, 5.0, 4
DEPTHS = np.array([0.4, 1.0, 2.5])
POPULATION = HERE.parents[1] / "shared" / "data" / "thibos2002" / "thibos2002_pupil6mm.json"


def scenes() -> dict:
    full = SIZE + 2 * MARGIN
    fov = full * PIXEL_ARCMIN / 60
    r = room(shape=(full, full), fov_deg=fov)
    rows, cols = np.mgrid[0:full, 0:full]
    back = np.concatenate([_texture("gravel", (full, full)), np.ones((full, full, 1))], axis=-1)
    cat = np.zeros((full, full, 4))
    cat[..., :3] = _texture("chelsea", (full, full))
    cat[..., 3] = ((cols > 0.45 * full) & (rows > 0.15 * full) & (rows < 0.7 * full)).astype(float)
    text = np.zeros((full, full, 4))
    text[..., :3] = np.repeat(_texture("text", (full, full))[..., :1], 3, axis=-1) * 0.9 + 0.05
    text[..., 3] = ((cols < 0.5 * full) & (rows > 0.55 * full)).astype(float)
    return {"room": LayeredScene(r.rgba, DEPTHS, fov, "room"),
            "cards": LayeredScene(np.stack([text, cat, back]), DEPTHS, fov, "cards")}


def draw_eyes(n: int, seed: int) -> np.ndarray:
    from vrr_jax.cohort import draw_population
    from vrr_jax.zernike import n_modes

    eyes = draw_population(POPULATION, n, key=jax.random.key(seed), n_modes=n_modes(N_MAX))
    out = []
    rng = np.random.default_rng(seed)
    for z in np.asarray(eyes.zernike_um):
        c = np.asarray(vrr.Eye(jnp.asarray(z), pupil_diameter_mm=6.0).with_pupil(PUPIL).zernike_um, np.float64)
        c[:3] = 0.0
        c[4] = rng.normal(0.0, 0.15)
        out.append(c)
    return np.array(out)


def crop(scene: LayeredScene) -> LayeredScene:
    m = MARGIN
    return LayeredScene(scene.rgba[:, m:-m, m:-m], scene.depth_m, scene.fov_deg * SIZE / (SIZE + 2 * m), scene.name)


TARGET, LAST = "+ 8-bit sRGB", "+ misregistration"


def photos(scene: LayeredScene, c: np.ndarray, seed: int, own_model, ladder: bool) -> dict:
    """Each ladder step's photo (the target and last steps only, unless ``ladder``)."""
    eye = vrr.Eye(jnp.asarray(c, jnp.float32), pupil_diameter_mm=PUPIL)
    key = jax.random.key(seed)
    common = dict(focus_m=FOCUS, key=key, margin_px=MARGIN)
    wave = render_truth(scene, eye, focus_m=FOCUS, key=key, optics="wave")
    out = {}
    if ladder:
        rng = np.random.default_rng(seed)
        own = np.asarray(own_model(np.concatenate([c[3:], [0.0, 0.0, 1.0, 0.0]])))
        out["self-consistent"] = own + 0.01 * rng.normal(size=own.shape)
        out["+ exact occlusion"] = simulate_photo(crop(scene), eye, focus_m=FOCUS, key=key, margin_px=0,
                                                  optics="rays", bits=None).observed
        out["+ scene beyond the frame"] = simulate_photo(scene, eye, optics="rays", bits=None, **common).observed
        out["+ diffraction"] = simulate_photo(scene, eye, truth=wave, bits=None, **common).observed
    out[TARGET] = simulate_photo(scene, eye, truth=wave, bits=8, **common).observed
    if ladder:
        out["+ Poisson & read noise"] = simulate_photo(scene, eye, truth=wave, bits=8, photons=1e4, read_noise=3.0,
                                                       **common).observed
    out[LAST] = simulate_photo(scene, eye, truth=wave, bits=8, photons=1e4, read_noise=3.0, shift_px=(0.3, -0.2),
                               **common).observed
    return out


FITS = {  # which fits each step gets
    "self-consistent": ["default"],
    "+ exact occlusion": ["naive", "splat"],
    "+ scene beyond the frame": ["naive", "splat"],
    "+ diffraction": ["naive", "splat", "default"],
    TARGET: ["naive", "splat", "default", "default, wide sharp"],
    "+ Poisson & read noise": ["default"],
    LAST: ["default", "default, wide sharp"],
}
COVERAGE_FITS = {TARGET: ["default"], LAST: ["default", "default, wide sharp"]}  # the eyes beyond the ladder


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--eyes", type=int, default=30, help="eyes per scene for the target and last steps (coverage)")
    p.add_argument("--ladder-eyes", type=int, default=4, help="eyes per scene for every step")
    p.add_argument("--summarize", action="store_true", help="only redo the table and chart from the saved CSV")
    p.add_argument("--time-256", action="store_true", help="only time a 256x256 fit of an independent photo")
    p.add_argument("--calibration-ladder", action="store_true",
                   help="only the table and chart of every study's steps in units of the reported σ (from saved CSVs)")
    args = p.parse_args()
    if args.calibration_ladder:
        calibration_ladder()
        return
    if args.time_256:
        time_256()
        return
    if args.summarize:
        import csv

        with (RESULTS / "inverse_independent.csv").open() as fh:
            rows = [{k: (v == "True" if v in ("True", "False") else float(v) if k not in ("scene", "step", "fit") else v)
                     for k, v in r.items()} for r in csv.DictReader(fh)]
        summarize(rows)
        return
    rows = []
    for s_index, (name, scene) in enumerate(scenes().items()):
        small = crop(scene)
        sharp, depth = small.flatten()
        wide_sharp, wide_depth = scene.flatten()
        common = dict(focus_m=FOCUS, pupil_diameter_mm=PUPIL, n_max=N_MAX, key=KEY)
        fitters = {
            "naive": ImageFitter(sharp, depth, fov_deg=small.fov_deg, border="keep", depth_edges="keep",
                                 covariance="fisher", psf_method="splat", **common),
            "splat": ImageFitter(sharp, depth, fov_deg=small.fov_deg, psf_method="splat", **common),
            "default": ImageFitter(sharp, depth, fov_deg=small.fov_deg, **common),
            "default, wide sharp": ImageFitter(wide_sharp, wide_depth, fov_deg=scene.fov_deg,
                                               observed_shape=(SIZE, SIZE), **common),
        }
        eyes = draw_eyes(args.eyes, seed=100 + s_index)
        for i, truth in enumerate(eyes):
            ladder = i < args.ladder_eyes
            steps = photos(scene, truth, 1000 * s_index + i, fitters["default"].predict, ladder)
            for step, observed in steps.items():
                for variant in (FITS if ladder else COVERAGE_FITS)[step]:
                    t0 = time.perf_counter()
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        fit = fitters[variant].fit(observed)
                    err = fit.zernike_um[3:] - truth[3:]
                    z = err / np.maximum(fit.standard_error_um, 1e-12)
                    rows.append(dict(scene=name, eye=i, step=step, fit=variant, rms_error_um=float(np.sqrt(np.mean(err**2))),
                                     worst_error_um=float(np.abs(err).max()), max_abs_z=float(np.abs(z).max()),
                                     inside_68=float(np.mean(np.abs(z) <= 1.0)), inside_95=float(np.mean(np.abs(z) <= 1.96)),
                                     within_3_sigma=bool(np.all(np.abs(z) <= 3)), reduced_chi2=fit.reduced_chi2,
                                     misfit=fit.misfit, used_fraction=fit.used_fraction,
                                     seconds=time.perf_counter() - t0))
                    print(rows[-1], flush=True)
            write_csv(RESULTS / "inverse_independent.csv", rows)
    summarize(rows)


def calibration_ladder() -> None:
    """Every step of every study in units of the reported σ at the current defaults (the module docstring)."""
    import csv

    from discrepancy_calibration import HELD_OUT, committed_sets, load, pool, reported_sigma, scored

    from vrr_jax.error_model import interval_factor
    from vrr_jax.settings import FitSettings

    s = FitSettings()
    lam, nu, _ = s.error_model()
    h68, h95 = interval_factor(0.68, nu), interval_factor(0.95, nu)
    table, boxed = [], []  # boxed: (label, |error| / reported σ of every coefficient) of the per-coefficient studies
    with (COMMITTED_RESULTS / "inverse_independent.csv").open() as fh:
        old = [r for r in csv.DictReader(fh) if r["fit"] == "default"]
    for step in dict.fromkeys(r["step"] for r in old):
        sel = [r for r in old if r["step"] == step]
        table.append(dict(step=f"{step} (vrr_jax.photos)",
                          photos="self-consistency: shares the model's PSF code (issue-10 run, its defaults)",
                          fits=len(sel), rms_error_um=float(np.median([float(r["rms_error_um"]) for r in sel])),
                          inside_68=np.mean([float(r["inside_68"]) for r in sel]),
                          inside_95=np.mean([float(r["inside_95"]) for r in sel]),
                          within_3_sigma_or_flagged=np.mean([r["within_3_sigma"] == "True" or r["misfit"] == "True"
                                                             for r in sel]),
                          z_median=float("nan"), z_95th=float("nan")))
    models = {key: FitSettings(sharp_supersample=key[0], unmodelled_orders=key[1]).error_model()
              for key in ((1, 0), (2, 0), (2, 2), (4, 2))}  # (λ, ν, floor) of each setting's defaults
    lam2, nu2, floor2 = models[2, 2]
    lam4, nu4, floor4 = models[4, 2]
    studies = []  # (label prefix, kind, fits at λ = 1, (λ, ν, floor) they are scored at)
    for label, key in (("", (1, 0)), (", sharp 2× finer, unmodelled_orders=0", (2, 0)), (", sharp 2× finer", (2, 2)),
                       (", sharp 4× finer", (4, 2))):
        by_size = {}
        for set_label, name in committed_sets(key)[1].items():
            by_size.setdefault(set_label.split()[0], []).append(load(COMMITTED_RESULTS / name))
        studies += [(f"{size}{label}: ", "independent generator (calibration data)", pool(parts), models[key])
                    for size, parts in by_size.items()]
    for key, files in HELD_OUT.items():  # eyes 40–69: no calibration used them
        for size, name in files.items():
            with (COMMITTED_RESULTS / name).open() as fh:
                eyes = sorted({int(r["eye"]) for r in csv.DictReader(fh)})
            studies.append((f"{size}, sharp {key[0]}× finer, eyes {eyes[0]}–{eyes[-1]} (held out): ",
                            "independent generator (held out of the calibration)", load(COMMITTED_RESULTS / name), models[key]))
    benchmark = load(COMMITTED_RESULTS / "camera_photos_v1.csv")  # fitted with the defaults: σ as reported
    benchmark["steps"] = ["camera-photos-v1 (128²)"] * len(benchmark["steps"])
    studies.append(("", "benchmark: measured, never tuned to", benchmark, (1.0, nu, 0.0)))
    for prefix, kind, data, (scale, nu_, floor) in studies:
        for r in scored(data, scale, nu_, floor)[:-1]:  # scale, floor: of the stored σ; [:-1]: not the pooled row
            m = np.array([st == r["step"] for st in data["steps"]])
            z = np.abs(data["err"][m]) / reported_sigma(data["sig"][m], scale, floor)
            boxed.append((prefix + r["step"], z.ravel()))
            table.append(dict(step=prefix + r["step"], photos=kind, fits=r["fits"],
                              rms_error_um=float(np.median(np.sqrt(np.mean(data["err"][m] ** 2, axis=1)))),
                              inside_68=r["inside_68"], inside_95=r["inside_95"],
                              within_3_sigma_or_flagged=r["within_3_sigma_or_flagged"],
                              z_median=float(np.median(z)), z_95th=float(np.quantile(z, 0.95))))
    write_csv(RESULTS / "calibration_ladder.csv", table)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common import save_chart_and_table

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2), constrained_layout=True, gridspec_kw={"width_ratios": [3, 2]})
    ax = axes[0]
    ax.boxplot([z for _, z in boxed], orientation="horizontal", whis=(5, 95), showfliers=True, flierprops=dict(markersize=2))
    ax.set_yticks(range(1, len(boxed) + 1), [label for label, _ in boxed], fontsize=7)
    for x, style, name in ((h68, ":", "68% interval"), (h95, "--", "95% interval"), (3.0, "-", "3σ")):
        ax.axvline(x, color="C3", ls=style, lw=1, label=name)
    ax.set_xlim(0, 6)
    ax.set_xlabel(f"|error| / reported σ (defaults: λ = {lam:g}, ν = {nu:g}; sharp 2× finer: λ = {lam2:g}, ν = {nu2:g}, "
                  f"floor {floor2:g} µm; 4×: λ = {lam4:g}, ν = {nu4:g}, floor {floor4:g} µm); whiskers 5–95%; lines: ν = {nu:g}",
                  fontsize=7)
    ax.legend(fontsize=7)
    ax.invert_yaxis()
    ax = axes[1]
    y = np.arange(len(table))
    colours = ["0.6" if r["photos"].startswith("self") else "C0" if r["photos"].startswith("indep") else "C2" for r in table]
    ax.barh(y - 0.2, [r["inside_68"] for r in table], 0.4, color=colours, alpha=0.6, label="inside 68%")
    ax.barh(y + 0.2, [r["inside_95"] for r in table], 0.4, color=colours, label="inside 95%")
    for lo, hi in ((0.61, 0.75), (0.91, 0.99)):
        ax.axvspan(lo, hi, color="C3", alpha=0.12)
    ax.set_yticks(y, [r["step"] for r in table], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("inside 68% (light) / 95% (dark); targets shaded")
    ax.set_title("grey: shares the model's code · blue: generator · green: benchmark", fontsize=7)
    save_chart_and_table(fig, table, "calibration_ladder", {
        "rms_error_um": ".4f", "inside_68": ".0%", "inside_95": ".0%", "within_3_sigma_or_flagged": ".0%",
        "z_median": ".2f", "z_95th": ".2f"})


def time_256() -> None:
    """Wall time of a default fit of a 256×256 independent photo (the target case's mismatches), the
    first call (with compilation) and a second photo of another eye on the same compiled fitter."""
    import json

    size, margin = 256, MARGIN
    full = size + 2 * margin
    fov = full * PIXEL_ARCMIN / 60
    scene = LayeredScene(room(shape=(full, full), fov_deg=fov).rgba, DEPTHS, fov, "room")
    small = LayeredScene(scene.rgba[:, margin:-margin, margin:-margin], DEPTHS, fov * size / full)
    sharp, depth = small.flatten()
    eyes = draw_eyes(2, seed=7)
    out = {"machine": machine(), "shape": [size, size], "n_max": N_MAX}
    photos = [simulate_photo(scene, vrr.Eye(jnp.asarray(c, jnp.float32), pupil_diameter_mm=PUPIL), focus_m=FOCUS,
                             key=jax.random.key(50 + k), margin_px=margin) for k, c in enumerate(eyes)]
    t0 = time.perf_counter()  # the photos are made first: what is timed is the user's part
    fitter = ImageFitter(sharp, depth, fov_deg=small.fov_deg, focus_m=FOCUS, pupil_diameter_mm=PUPIL, n_max=N_MAX,
                         key=KEY)
    for k, (c, photo) in enumerate(zip(eyes, photos)):
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = fitter.fit(photo.observed)
        t2 = time.perf_counter()
        err = fit.zernike_um[3:] - c[3:]
        out[f"fit_{k}"] = {"seconds": t2 - t1, "seconds_with_setup_and_compilation": t2 - t0 if k == 0 else None,
                           "rms_error_um": float(np.sqrt(np.mean(err**2))),
                           "max_abs_z": float(np.max(np.abs(err) / fit.standard_error_um)),
                           "psf_method": fit.psf_method, "iterations": fit.iterations}
        print(out[f"fit_{k}"], flush=True)
    (RESULTS / "inverse_independent_256.json").write_text(json.dumps(out, indent=1) + "\n")


def summarize(rows) -> None:
    keys = list(dict.fromkeys((r["step"], r["fit"]) for r in rows))
    lines = [f"Machine: {machine()}", "", "| step | fit | eyes | RMS error (µm, median) | RMS error (µm, worst eye) | "
             "worst coef. (µm, median) | max abs z (median) | all within 3σ | inside 68% | inside 95% | misfit flagged | "
             "fit (s, median) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for step, fit in keys:
        sel = [r for r in rows if r["step"] == step and r["fit"] == fit]
        med = lambda k: float(np.median([r[k] for r in sel]))  # noqa: E731
        worst = max(r["rms_error_um"] for r in sel)
        lines.append(f"| {step} | {fit} | {len(sel)} | {med('rms_error_um'):.4f} | {worst:.4f} | {med('worst_error_um'):.4f} | "
                     f"{med('max_abs_z'):.1f} | {np.mean([r['within_3_sigma'] for r in sel]):.0%} | "
                     f"{np.mean([r['inside_68'] for r in sel]):.0%} | {np.mean([r['inside_95'] for r in sel]):.0%} | "
                     f"{np.mean([r['misfit'] for r in sel]):.0%} | {med('seconds'):.1f} |")
    lines += ["", "Per scene, default fits (coverage pooled over the 12 coefficients of every eye):", "",
              "| step | scene | eyes | RMS error (µm, median) | inside 68% | inside 95% | all within 3σ |", "|---|---|---|---|---|---|---|"]
    for step in (TARGET, LAST):
        for scene in dict.fromkeys(r["scene"] for r in rows):
            sel = [r for r in rows if r["step"] == step and r["fit"] == "default" and r["scene"] == scene]
            if sel:
                lines.append(f"| {step} | {scene} | {len(sel)} | {np.median([r['rms_error_um'] for r in sel]):.4f} | "
                             f"{np.mean([r['inside_68'] for r in sel]):.0%} | {np.mean([r['inside_95'] for r in sel]):.0%} | "
                             f"{np.mean([r['within_3_sigma'] for r in sel]):.0%} |")
    (RESULTS / "inverse_independent.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    steps = list(dict.fromkeys(r["step"] for r in rows))
    for fit, marker in (("naive", "o"), ("splat", "s"), ("default", "^"), ("default, wide sharp", "*")):
        xs, rms, z = [], [], []
        for k, step in enumerate(steps):
            sel = [r for r in rows if r["step"] == step and r["fit"] == fit]
            if sel:
                xs.append(k)
                rms.append(np.median([r["rms_error_um"] for r in sel]))
                z.append(np.median([r["max_abs_z"] for r in sel]))
        axes[0].semilogy(xs, rms, marker + "-", label=fit)
        axes[1].semilogy(xs, z, marker + "-", label=fit)
    for ax, label in zip(axes, ("RMS error j = 3…14 (µm), median", "max |error| / reported σ, median")):
        ax.set_xticks(range(len(steps)), steps, rotation=25, ha="right", fontsize=7)
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
    axes[0].axhline(0.01, color="gray", lw=0.8, ls=":")
    axes[1].axhline(3.0, color="gray", lw=0.8, ls=":")
    fig.savefig(RESULTS / "inverse_independent.png", dpi=110)


if __name__ == "__main__":
    main()
