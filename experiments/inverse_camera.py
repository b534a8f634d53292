"""Inverse fits of photos from the independent camera generator (``independent_camera.py``: no
vrr_jax code; per-ray exact occlusion on a 4× finer grid, the Airy core, pixel integration, a camera
blur, noise, 8 bits, misregistration), as each camera effect is added: error, error in units of the
reported σ, interval coverage.

Eyes: measured right eyes of the Indiana Aberration Study (``../shared/data/thibos2002``,
``OD_right_eyes[10:10+N]`` at 6 mm; camera-photos-v1 used eyes 0–5), piston and tilt zero; 64×64
photos at 3.75′ with 16 px of known scene around them, two scenes (``shelf``, ``frame``), 6 mm pupil,
550 nm; fits with the defaults and n_max = 4 (j = 3…14), the wide sharp scene given, except
``uncertainty_scale = 1``: these fits are the input of its calibration (``discrepancy_calibration.py``).

Ladder:
1. ``rays + Airy + pixels`` — truth to n = 4, Gaussian noise σ = 0.01, float.
2. ``+ camera`` — a camera blur σ ~ U(0, 0.5) px, Poisson (10⁴ photons per unit) + 3 e⁻ read noise,
   8-bit sRGB, misregistration by whole fine pixels in [−2, 2] (±0.5 px).
3. ``+ orders 5–6`` — step 2 with the eye's measured 5th and 6th orders in the truth (the fit
   models n ≤ 4).

    .venv/bin/python experiments/inverse_camera.py [--eyes 30] [--size 64] [--sharp-supersample 2 --tag _k2_orders2]
    (the ``_k2`` files: ``--sharp-supersample 2 --unmodelled-orders 0 --tag _k2``)
    .venv/bin/python experiments/inverse_camera.py --time 128 256 [--sharp-supersample 2]
    .venv/bin/python experiments/inverse_camera.py --orders-flag   (the unmodelled orders' flag on the k = 2 ladders)
    .venv/bin/python experiments/inverse_camera.py --eyes 30 --size 96 --sharp-supersample 2 --camera-crosstalk fit --tag _k2_xtalk
    .venv/bin/python experiments/inverse_camera.py --crosstalk-table   (those fits against the _k2_orders2 ones)
    .venv/bin/python experiments/inverse_camera.py --eyes 30 --size 96 --sharp-supersample 4 --steps 2 3 --tag _k4
    .venv/bin/python experiments/inverse_camera.py --eyes 30 --size 96 --sharp-supersample 4 --steps 1 --tag _k4_step1
    .venv/bin/python experiments/inverse_camera.py --eyes 30 --size 128 --sharp-supersample 4 --steps 2 --tag _128_k4_step2
    .venv/bin/python experiments/inverse_camera.py --eyes 30 --size 128 --sharp-supersample 4 --steps 3 --tag _128_k4_step3
    .venv/bin/python experiments/inverse_camera.py --eyes 30 --size 128 --sharp-supersample 4 --steps 1 --tag _128_k4_step1
    .venv/bin/python experiments/inverse_camera.py --supersample-table   (those fits against the _k2_orders2 ones)
    .venv/bin/python experiments/inverse_camera.py --eyes 30 --first-eye 40 --size 96 --sharp-supersample 2 --tag _k2_orders2_heldout
    .venv/bin/python experiments/inverse_camera.py --eyes 30 --first-eye 40 --size 96 --sharp-supersample 4 --steps 2 3 --tag _k4_heldout
    (eyes 40–69, which no calibration saw: the held-out check of the k = 2 and k = 4 error models)
    .venv/bin/python experiments/inverse_camera.py --held-out-table

``--sharp-supersample 2`` gives each fit a sharp image (and depth map) 2× finer than the photo, as a
researcher with a target known at a higher resolution than the camera samples it would
(``FitSettings.sharp_supersample``); the fits are then at λ = 1 of that calibration. ``4`` gives the
generator's own scene grid (``independent_camera.FINE``): the scene exactly as the eye saw it.

Output: experiments/results/inverse_camera.{csv,md,png}; with ``--time``, the wall time of two fits
(eyes 60 and 61, ``+ camera`` photos with a 0.3 px blur) per size on one compiled fitter, the first
with setup and compilation: experiments/results/inverse_camera_timing.json.
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import sys
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from camera_photos_v1 import score  # noqa: E402
from common import COMMITTED_RESULTS, RESULTS, machine, write_csv  # noqa: E402
import independent_camera as ic  # noqa: E402

from vrr_jax.inverse import ImageFitter  # noqa: E402

EYES = HERE.parents[1] / "shared" / "data" / "thibos2002" / "thibos2002_pupil6mm.json"
PUPIL, PIXEL_ARCMIN, MARGIN, N_MAX = 6.0, 3.75, 16, 4
STEPS = ("rays + Airy + pixels", "+ camera", "+ orders 5–6")


def ladder_fitter(fitters: dict, name: str, size: int, sharp_supersample: int, **changes):
    """The ladder's scene ``name`` at ``size``² photo pixels, its focus, and its fitter (one per scene,
    kept in ``fitters``; the wide sharp scene ``sharp_supersample``× finer than the photo)."""
    scene, focus = ic.make_scene(name, size, MARGIN, seed=0)
    if name not in fitters:
        sharp, depth = ic.sharp_and_depth(scene, sharp_supersample)
        fitters[name] = ImageFitter(sharp, depth, fov_deg=scene.wide_px * PIXEL_ARCMIN / 60, focus_m=focus,
                                    pupil_diameter_mm=PUPIL, n_max=N_MAX, key=jax.random.key(0),
                                    observed_shape=(size, size), sharp_supersample=sharp_supersample, **changes)
    return scene, focus, fitters[name]


def ladder_camera(i: int) -> dict:
    """The ``+ camera`` step's take_photo arguments for the ladder's i-th eye (its own seeded draws: a
    camera blur σ ~ U(0, 0.5) px, then a misregistration of whole fine pixels in [−2, 2]; Poisson +
    read noise, 8 bits)."""
    rng = np.random.default_rng(1000 + i)
    return dict(camera_sigma_px=float(rng.uniform(0, 0.5)), photons=1e4, read_noise_e=3.0, bits=8,
                shift_fine=tuple(int(v) for v in rng.integers(-2, 3, 2)))


@functools.cache
def _ladder_eyes() -> np.ndarray:
    """``OD_right_eyes`` to n = 6 with piston and tilt 0, read once (read-only)."""
    eyes = np.asarray(json.loads(EYES.read_text())["OD_right_eyes"], np.float64)[:, :28]
    eyes[:, :3] = 0.0
    eyes.flags.writeable = False
    return eyes


class LadderEye(NamedTuple):
    i: int  # eye_id − 10: the ladder's index, which its seeds and scene follow
    scene: ic.Scene
    focus_m: float
    fitter: ImageFitter
    truth: np.ndarray  # [28] to n = 6 (step 3's truth)
    low: np.ndarray  # [28] to n = 4 (steps 1–2's truth)
    camera: dict  # its ``+ camera`` draws (ladder_camera)


def ladder_eye(fitters: dict, eye_id: int, size: int, sharp_supersample: int, **changes) -> LadderEye:
    """Eye ``eye_id`` of the ladder (``OD_right_eyes[10:]``), its scene and fitter (:func:`ladder_fitter`,
    ``changes`` to its settings) and its camera."""
    i = eye_id - 10
    scene, focus, fitter = ladder_fitter(fitters, ("shelf", "frame")[i % 2], size, sharp_supersample, **changes)
    truth = _ladder_eyes()[eye_id].copy()
    low = truth.copy()
    low[15:] = 0.0
    return LadderEye(i, scene, focus, fitter, truth, low, ladder_camera(i))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--eyes", type=int, default=30)
    p.add_argument("--first-eye", type=int, default=10, metavar="ID",
                   help="the ladder's eyes are OD_right_eyes[ID:ID + eyes] (default 10: the calibration's 10–39; "
                        "40 gives 30 eyes the calibration never saw)")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--tag", default="")
    p.add_argument("--sharp-supersample", type=int, default=1, metavar="K",
                   help="give the fit a sharp image K× finer than the photo (FitSettings.sharp_supersample)")
    p.add_argument("--unmodelled-orders", type=int, metavar="K",
                   help="FitSettings.unmodelled_orders (default: its AUTO, 2 with --sharp-supersample 2, else 0)")
    p.add_argument("--camera-crosstalk", choices=("fit", "off"), help="FitSettings.camera_crosstalk (default: its default)")
    p.add_argument("--steps", type=int, nargs="+", choices=(1, 2, 3), default=(1, 2, 3), help="ladder steps to fit")
    p.add_argument("--time", type=int, nargs="+", metavar="SIZE", help="only time fits at these photo sizes")
    p.add_argument("--crosstalk-table", action="store_true",
                   help="only the table of the saved 96² k = 2 ladders with and without the sensor's crosstalk fitted")
    p.add_argument("--supersample-table", action="store_true",
                   help="only the table of the saved 96² ladders fitted with a sharp image 2× and 4× finer than the photo")
    p.add_argument("--held-out-table", action="store_true",
                   help="only the table of the held-out eyes' ladders (--first-eye 40) at the defaults' error models")
    p.add_argument("--orders-flag", action="store_true",
                   help="only the table of the unmodelled orders' misfit flag on the saved k = 2 ladders")
    args = p.parse_args()
    if args.orders_flag:
        orders_flag_table()
        return
    if args.crosstalk_table:
        crosstalk_table()
        return
    if args.supersample_table:
        supersample_table()
        return
    if args.held_out_table:
        held_out_table()
        return
    if args.time:
        time_fits(args.time, args.sharp_supersample)
        return
    n = args.size
    rows = []
    fitters = {}
    if not 10 <= args.first_eye <= len(_ladder_eyes()) - args.eyes:
        p.error(f"--first-eye: expected 10 … {len(_ladder_eyes()) - args.eyes} for {args.eyes} eyes")
    for eye_id in range(args.first_eye, args.first_eye + args.eyes):
        i, scene, focus, fitter, eye, low, camera = ladder_eye(
            fitters, eye_id, n, args.sharp_supersample, uncertainty_scale=1.0,
            **({} if args.unmodelled_orders is None else {"unmodelled_orders": args.unmodelled_orders}),
            **({} if args.camera_crosstalk is None else {"camera_crosstalk": args.camera_crosstalk}))
        images = {}
        for label, c in (("low", low), ("high", eye)):
            images[label] = ic.render_eye_image(scene, c, focus_m=focus, pupil_diameter_mm=PUPIL,
                                                pixel_arcmin=PIXEL_ARCMIN, n_rays=1024, seed=i)
        photos = {STEPS[0]: ic.take_photo(images["low"], scene, n, seed=i),
                  STEPS[1]: ic.take_photo(images["low"], scene, n, seed=i, **camera),
                  STEPS[2]: ic.take_photo(images["high"], scene, n, seed=i, **camera)}
        for step, photo in photos.items():
            if STEPS.index(step) + 1 not in args.steps:
                continue
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit = fitter.fit(photo.observed)
            row = dict(eye=eye_id, scene=scene.name, step=step, camera_sigma_px=camera["camera_sigma_px"] if step != STEPS[0] else 0.0,
                       **score(fit, eye), camera_blur_px=fit.camera_blur_px,
                       camera_crosstalk_var_px2=fit.camera_crosstalk_var_px2, seconds=time.perf_counter() - t0)
            rows.append(row)
            print(row, flush=True)
        write_csv(RESULTS / f"inverse_camera{args.tag}.csv", rows)
    summarize(rows, args.tag)


def time_fits(sizes, supersample: int = 1) -> None:
    eyes = _ladder_eyes()[:, :15]  # to n = 4, piston and tilt 0
    out = {"machine": machine(), "sharp_supersample": supersample, "fits": []}
    for n in sizes:
        scene, focus = ic.make_scene("shelf", n, MARGIN)
        sharp, depth = ic.sharp_and_depth(scene, supersample)
        photos = [ic.take_photo(ic.render_eye_image(scene, eyes[k], focus_m=focus, pupil_diameter_mm=PUPIL,
                                                    pixel_arcmin=PIXEL_ARCMIN, n_rays=1024, seed=k),
                                scene, n, seed=k, camera_sigma_px=0.3) for k in (60, 61)]
        t0 = time.perf_counter()  # the photos are made first: what is timed is the user's part
        fitter = ImageFitter(sharp, depth, fov_deg=scene.wide_px * PIXEL_ARCMIN / 60, focus_m=focus,
                             pupil_diameter_mm=PUPIL, n_max=N_MAX, key=jax.random.key(0), observed_shape=(n, n),
                             sharp_supersample=supersample)
        for k, photo in zip((60, 61), photos):
            t1 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit = fitter.fit(photo.observed)
            t2 = time.perf_counter()
            out["fits"].append(dict(size=n, eye=k, seconds=t2 - t1, seconds_with_setup_and_compilation=t2 - t0,
                                    **{k_: v for k_, v in score(fit, eyes[k]).items() if k_ in ("rms_error_um", "max_abs_z")}))
            print(out["fits"][-1], flush=True)
    tag = "" if supersample == 1 else f"_k{supersample}"
    (RESULTS / f"inverse_camera_timing{tag}.json").write_text(json.dumps(out, indent=1) + "\n")


def orders_flag_table() -> None:
    """The unmodelled orders' score and misfit flag (``ImageFit.unmodelled_orders_p_value`` <
    ``UNMODELLED_ORDERS_MISFIT_P``) per step of the saved k = 2 ladders (``_k2_orders2``, 96² and 128²),
    scored at k = 2's λ before the floor (``K2_UNFLOORED``): how often it fires, and what it adds to "within 3σ or flagged"
    beyond the χ² / correlation flag. Output: inverse_camera_orders_flag.md."""
    from discrepancy_calibration import load

    from discrepancy_calibration import K2_UNFLOORED

    from vrr_jax.inverse import MISFIT_CHI2, UNMODELLED_ORDERS_MISFIT_P

    lam = K2_UNFLOORED[0]
    lines = [f"Machine: {machine()}", "", f"λ = {lam:g} (k = 2's calibration before the floor), flag at p < "
             f"{UNMODELLED_ORDERS_MISFIT_P:g}", "",
             "| photo | step | fits | orders score (median) | flagged by the orders | misfit (any) | "
             "within 3σ | within 3σ or flagged, χ² flag only | within 3σ or flagged, now |", "|---|---|---|---|---|---|---|---|---|"]
    for size, tag in ((96, "_k2_orders2"), (128, "_128_k2_orders2")):
        path = COMMITTED_RESULTS / f"inverse_camera{tag}.csv"
        rows, data = list(csv.DictReader(path.open())), load(path)
        z = np.abs(data["err"] / data["sig"]) / lam  # in reported σ
        for step in STEPS:
            m = np.array([s == step for s in data["steps"]])
            sel = [r for r, keep in zip(rows, m) if keep]
            within = np.all(z[m] <= 3, axis=1)
            orders = np.array([float(r["orders_p_value"]) < UNMODELLED_ORDERS_MISFIT_P for r in sel])
            misfit = data["misfit"][m]
            # the χ² / residual-correlation flag alone: where the orders flagged too, χ² > MISFIT_CHI2 tells
            # (the residual correlation is not saved: such a fit counts as unflagged by it)
            before = (misfit & ~orders) | np.array([float(r["reduced_chi2"]) > MISFIT_CHI2 for r in sel])
            lines.append(f"| {size}² | {step} | {len(sel)} | {np.median([float(r['orders_score']) for r in sel]):.1f} | "
                         f"{orders.mean():.0%} | {misfit.mean():.0%} | {within.mean():.0%} | "
                         f"{(within | before).mean():.0%} | {(within | misfit).mean():.0%} |")
    (RESULTS / "inverse_camera_orders_flag.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def crosstalk_table() -> None:
    """The 96² k = 2 ladder fitted with the sensor's crosstalk as a second nuisance parameter
    (``--camera-crosstalk fit``, ``_k2_xtalk``) against the same photos fitted without it
    (``_k2_orders2``), both scored at the calibration made without it (K2_UNFLOORED).
    Output: inverse_camera_crosstalk.md."""
    comparison_table({"Gaussian": ("_k2_orders2",), "Gaussian + crosstalk": ("_k2_xtalk",)}, "camera model",
                     "96², sharp_supersample=2, unmodelled_orders=2", "calibrated without the crosstalk",
                     "inverse_camera_crosstalk.md")


def supersample_table() -> None:
    """The ladder's photos fitted with a sharp image 4× finer than the photo (``--sharp-supersample 4``:
    the generator's own scene grid; 96²: ``_k4`` steps 2–3 and ``_k4_step1``; 128²: ``_128_k4_step2`` and
    ``_128_k4_step3``; ``_128_k4_step1``) against 2× finer (``_k2_orders2``, ``_128_k2_orders2``), all scored at
    k = 2's calibration before the floor (``K2_UNFLOORED``, which k = 4 took until it had its own: the
    comparison of the fits, not of the error models; the defaults' scores: ``inverse_independent.py
    --calibration-ladder``). Output: inverse_camera_supersample.md."""
    comparison_table({"96², 2× finer": ("_k2_orders2",), "96², 4× finer": ("_k4_step1", "_k4"),
                      "128², 2× finer": ("_128_k2_orders2",),
                      "128², 4× finer": ("_128_k4_step1", "_128_k4_step2", "_128_k4_step3")}, "photo, sharp image",
                     "unmodelled_orders=2", "k = 2's calibration before the floor", "inverse_camera_supersample.md")


def comparison_table(sets: dict, column: str, setting: str, calibration: str, out: str, models: dict | None = None) -> None:
    """Per step, the ladder fitted several ways (``sets``: label → the tags of its CSVs, concatenated),
    each scored at its error model (``models``: label → (λ, ν, floor µm); default: k = 2's calibration
    before the floor, ``K2_UNFLOORED``, for every set): median error, coverage, "within 3σ or flagged",
    the fits beyond 3σ, and the median fit time."""
    from discrepancy_calibration import K2_UNFLOORED, load, pool, reported_sigma, scored

    if models is None:
        lam, nu = K2_UNFLOORED
        models = {name: (lam, nu, 0.0) for name in sets}
        scoring = f"scored at λ = {lam:g}, ν = {nu:g} (K2_UNFLOORED, {calibration})"
    else:
        scoring = f"each scored at its error model ({calibration})"
    lines = [f"Machine: {machine()}", "", f"{setting}; {scoring}", "",
             f"| step | {column} | fits | RMS error (µm, median) | inside 68% | inside 95% | within 3σ or flagged | "
             "fits beyond 3σ (eye: worst \\|z\\|) | fit (s, median) |", "|---|---|---|---|---|---|---|---|---|"]
    loaded = {}
    for name, tags in sets.items():
        paths = [COMMITTED_RESULTS / f"inverse_camera{tag}.csv" for tag in tags]
        missing = [tag for tag, path in zip(tags, paths) if not path.exists()]
        if missing:  # a table without some of its fits would look complete
            raise FileNotFoundError(f"no fits for {name!r} ({', '.join(missing)}): run inverse_camera.py with --tag "
                                    f"{missing[0]}")
        loaded[name] = (pool([load(p) for p in paths]), [r for p in paths for r in csv.DictReader(p.open())])
    per_step = {name: {r["step"]: r for r in scored(data, *models[name])} for name, (data, _) in loaded.items()}
    for step in STEPS:
        for name, (data, rows) in loaded.items():
            m = np.array([s == step for s in data["steps"]])
            if not m.any():
                continue
            r = per_step[name][step]
            lam, _, floor = models[name]
            z = (np.abs(data["err"][m]) / reported_sigma(data["sig"][m], lam, floor)).max(axis=1)
            sel = [x for x, keep in zip(rows, m) if keep]
            rms = np.sqrt(np.mean(data["err"][m] ** 2, axis=1))
            beyond = ", ".join(f"{x['eye']}: {v:.1f}" for x, v, f in zip(sel, z, data["misfit"][m]) if v > 3 and not f)
            seconds = np.median([float(x["seconds"]) for x in sel])
            lines.append(f"| {step} | {name} | {r['fits']} | {np.median(rms):.4f} | {r['inside_68']:.0%} | "
                         f"{r['inside_95']:.0%} | {r['within_3_sigma_or_flagged']:.0%} | {beyond or '—'} | {seconds:.1f} |")
    (RESULTS / out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def held_out_table() -> None:
    """The ladder of eyes 40–69, which no calibration saw (``--first-eye 40``; discrepancy_calibration.HELD_OUT:
    ``_k2_orders2_heldout``, ``_k4_heldout``), scored at the error models calibrated on eyes 10–39 alone: the floor
    held to the targets (part 3's "held"), the most likely with a floor ("ml") and k = 2's most likely
    without one (``K2_UNFLOORED``, which k = 4 took before it had its own). Output: inverse_camera_heldout.md."""
    from discrepancy_calibration import HELD_OUT, K2_UNFLOORED, calibrate_with_floor, load_committed

    sets, models = {}, {}
    for key, files in HELD_OUT.items():
        k = key[0]
        tags = tuple(name.removeprefix("inverse_camera").removesuffix(".csv") for name in files.values())
        first = calibrate_with_floor(load_committed(key))  # eyes 10–39
        candidates = [("floor held to the targets (the default)", first["held"]), ("most likely with a floor", first["ml"])]
        for what, c in candidates:
            if c is not None:
                lam, nu, floor = c["lam"], c["dof"], c["floor_um"]
                label = f"{k}× finer, {what}: λ {lam:g}, ν {nu:g}, floor {floor:g} µm"
                sets[label], models[label] = tags, (lam, nu, floor)
        label = f"{k}× finer, before the floor: λ {K2_UNFLOORED[0]:g}, ν {K2_UNFLOORED[1]:g}"  # both k took it
        sets[label], models[label] = tags, (*K2_UNFLOORED, 0.0)
    comparison_table(sets, "sharp image, error model", "96², eyes held out of the calibration (k = 2: 40–69; k = 4: as far as its run reached, see fits), unmodelled_orders=2",
                     "λ, ν and the floor calibrated on eyes 10–39", "inverse_camera_heldout.md", models)


def summarize(rows, tag="") -> None:
    lines = [f"Machine: {machine()}", "", "| step | eyes | RMS error (µm, median) | RMS error (µm, worst) | max abs z (median) | "
             "within 3σ or misfit | inside 68% | inside 95% | misfit | ambiguous | fit (s, median) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for step in STEPS:
        sel = [r for r in rows if r["step"] == step]
        if not sel:
            continue
        med = lambda k: float(np.median([r[k] for r in sel]))  # noqa: E731
        lines.append(f"| {step} | {len(sel)} | {med('rms_error_um'):.4f} | {max(r['rms_error_um'] for r in sel):.4f} | "
                     f"{med('max_abs_z'):.1f} | {np.mean([r['within_3_sigma'] or r['misfit'] for r in sel]):.0%} | "
                     f"{np.mean([r['inside_68'] for r in sel]):.0%} | {np.mean([r['inside_95'] for r in sel]):.0%} | "
                     f"{np.mean([r['misfit'] for r in sel]):.0%} | {np.mean([r['ambiguous'] for r in sel]):.0%} | "
                     f"{med('seconds'):.1f} |")
    (RESULTS / f"inverse_camera{tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
    for k, step in enumerate(STEPS):
        sel = [r for r in rows if r["step"] == step]
        if sel:
            axes[0].plot(np.full(len(sel), k) + np.linspace(-0.15, 0.15, len(sel)), [r["rms_error_um"] for r in sel], ".")
            axes[1].plot(np.full(len(sel), k) + np.linspace(-0.15, 0.15, len(sel)), [r["max_abs_z"] for r in sel], ".")
    for ax, label in zip(axes, ("RMS error j = 3…14 (µm)", "max |error| / reported σ")):
        ax.set_xticks(range(len(STEPS)), STEPS, rotation=15, fontsize=7)
        ax.set_ylabel(label)
        ax.set_yscale("log")
    axes[0].axhline(0.015, color="gray", lw=0.8, ls=":")
    axes[1].axhline(3.0, color="gray", lw=0.8, ls=":")
    fig.savefig(RESULTS / f"inverse_camera{tag}.png", dpi=110)


if __name__ == "__main__":
    main()
