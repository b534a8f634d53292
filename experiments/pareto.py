"""Speed vs accuracy: one Pareto chart per stage (PSF, render, inverse fit), with the auto choices.

* **PSF** — lasik-post eye, 6 mm pupil, 11 depths over ±1 D, 1-arcmin pixels. Error: mean total-
  variation distance (fraction of PSF energy misplaced) against (a) converged wave optics (
  768² pupil samples, 8× oversampling: the physics, diffraction included) and (b) converged rays
  (histogram, 16·10⁶ rays: the geometric limit). Knobs: method, n_rays, pupil samples /
  oversampling, PSF grid size (energy beyond a small grid is lost and renormalized), float32 /
  float64.
* **Render** — the room's textures on a slanted depth ramp 0.4 → 6 m (every vergence present, so
  the layer count matters), 240×320 at 2 arcmin, lasik-post eye focused at 1.5 m. Error: RMS
  difference / contrast against a converged render (4·10⁶ rays, layers 2× finer than θ/p).
  Knobs: n_rays, layer spacing, float32 / float64; ``auto`` (rays and layers) at four tolerances
  — the points should sit on or near the front. The same data calibrate ``vrr_jax.auto``'s
  ``K_RAYS`` and ``K_LAYERS``.
* **Inverse** — 2 Indiana-population eyes (6 mm, n_max 3), room scene, 1% noise. Error: coefficient
  RMS error. Knobs: image size, n_rays. Time: one fit after compilation (compile time listed).

Writes ``results/pareto_{psf,render,inverse}.csv``, ``results/pareto.png`` and
``results/pareto.md``. Run: ``python experiments/pareto.py``.
"""

from __future__ import annotations

import csv
import json
import math
import pathlib
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

import vrr_jax as vrr
from vrr_jax.inverse import ImageFitter
from vrr_jax.photos import add_gaussian_noise
from vrr_jax.psf import psf_stack
from vrr_jax.render import render_layers
from vrr_jax.scenes import room
from vrr_jax.zernike import n_modes

from common import RESULTS, best_time, best_times_interleaved, machine, markdown_table, write_csv

KEY = jax.random.key(0)
POPULATION = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "thibos2002" / "thibos2002_pupil6mm.json"
THETA_P = 2.91e-4 / 6e-3  # default layer spacing (D) at 6 mm


def tv(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.mean(0.5 * np.abs(a - b).sum(axis=(-1, -2))))


def pareto_front(points):
    """Indices of the non-dominated (time, error) points."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def psf_stage(x64: bool):
    eye = vrr.preset("lasik-post")
    defocus = np.linspace(-1.0, 1.0, 11)
    common = dict(pixel_arcmin=1.0, frame="subject", on_clip="ignore", noise_tolerance=1.0)
    wave_ref = psf_stack(eye, defocus, method="wave", pupil_samples=768, oversample=8, **common)
    size = int(wave_ref.psfs.shape[-1])
    ray_ref = psf_stack(eye, defocus, method="histogram", n_rays=16_000_000, size=size, key=KEY, **common)
    rows = []
    precision = "float64" if x64 else "float32"
    settings = [("histogram", dict(n_rays=n)) for n in (1_000, 10_000, 100_000, 1_000_000, 4_000_000)]
    settings += [("splat", dict(n_rays=n)) for n in (1_000, 10_000, 100_000)]
    settings += [("wave", dict(pupil_samples=p, oversample=o)) for p in (352, 512) for o in (1, 2, 4)]
    settings += [("histogram", dict(n_rays=1_000_000, size=g)) for g in (25, 41, 61)]  # grid size (reference: 97)
    for method, opts in settings:
        def run(method=method, opts=opts):
            grid = opts.get("size", size)
            out = psf_stack(eye, defocus, method=method, key=KEY, **{"size": size, **opts}, **common).psfs
            pad = (size - grid) // 2  # a smaller grid, centred in the reference's for comparison
            return jnp.pad(out, ((0, 0), (pad, pad), (pad, pad)))
        seconds = best_time(run, repeats=3)
        psfs = run()
        rows.append(dict(stage="psf", method=method, precision=precision, setting=json.dumps(opts), seconds=seconds,
                         error_vs_wave=tv(psfs, wave_ref.psfs), error_vs_rays=tv(psfs, ray_ref.psfs)))
        print(rows[-1])
    return rows


def render_stage(x64: bool, reference=None):
    s = room(shape=(240, 320), fov_deg=320 * 2.0 / 60)
    image, _ = s.flatten()
    depth = np.broadcast_to(1.0 / np.linspace(1 / 0.4, 1 / 6.0, 240)[:, None], (240, 320)).copy()  # a ramp
    eye = vrr.preset("lasik-post")
    base = dict(fov_deg=s.fov_deg, focus_m=1.5, key=KEY, on_clip="ignore", noise_tolerance=1.0, max_layers=100)
    if reference is None:
        reference = np.asarray(render_layers(image, depth, eye, n_rays=4_000_000, layer_spacing_D=THETA_P / 2,
                                             **base)[0], np.float64)
    contrast = float(image.max() - image.min())
    precision = "float64" if x64 else "float32"
    rows = []

    runs = []

    def measure(label, kind, **opts):
        runs.append(lambda: render_layers(image, depth, eye, **opts, **base)[0])  # timed below, all together
        out, info = render_layers(image, depth, eye, **opts, **base)
        err = float(np.sqrt(np.mean((np.asarray(out, np.float64) - reference) ** 2)) / contrast)
        row = dict(stage="render", kind=kind, precision=precision, setting=label, n_rays=info.psfs.n_rays,
                   layer_spacing_D=float(info.plan.spacing_D), layers=len(info.used_layers), seconds=None,
                   error=err)
        if info.auto is not None:
            row["predicted_error"] = info.auto.predicted_error["total"]
        rows.append(row)

    spacings = (0.5, 1, 2, 4, 8) if not x64 else (1,)
    rays = (10_000, 100_000, 1_000_000) if not x64 else (100_000,)
    for n in rays:
        for f in spacings:
            measure(f"n_rays={n}, spacing={f}·θ/p", "grid", n_rays=n, layer_spacing_D=f * THETA_P)
    if not x64:
        for tol in (0.02, 0.01, 0.005, 0.002):
            measure(f"auto tol={tol}", "auto", psf_method="histogram", n_rays="auto", layer_spacing_D="auto",
                    tolerance=tol)
    # this machine scatters ±15%: each setting's best of 7 round-robin passes over all of them
    for row, seconds in zip(rows, best_times_interleaved(runs, rounds=7)):
        row["seconds"] = seconds
        print(row)
    return rows, reference


def inverse_stage():
    data = json.loads(POPULATION.read_text())
    draws = np.random.default_rng(11).multivariate_normal(data["mean"], data["cov"], size=2)[:, : n_modes(3)]
    draws[:, :3] = 0
    rows = []
    for shape in ((48, 64), (96, 128)):
        s = room(shape=shape, fov_deg=shape[1] * 3.0 / 60)
        sharp, depth = s.flatten()
        observations = []
        for i, truth in enumerate(draws):
            clean = np.asarray(vrr.render(sharp, depth, vrr.Eye(jnp.asarray(truth, jnp.float32)), fov_deg=s.fov_deg,
                                          focus_m=1.5, psf_method="splat", n_rays=160_000, key=jax.random.key(99),
                                          psf_size=41))
            observations.append(add_gaussian_noise(clean, 0.01, seed=i))
        for n in (2_500, 10_000, 40_000):
            t0 = time.perf_counter()
            fitter = ImageFitter(sharp, depth, fov_deg=s.fov_deg, focus_m=1.5, pupil_diameter_mm=6.0, n_max=3, key=KEY,
                                 n_rays=n, border="keep", depth_edges="keep", psf_method="splat")  # self-consistency
            fitter.fit(observations[0])
            compile_and_first = time.perf_counter() - t0
            errs, times = [], []
            for truth, obs in zip(draws, observations):
                t0 = time.perf_counter()
                fit = fitter.fit(obs)
                times.append(time.perf_counter() - t0)
                errs.append(float(np.sqrt(np.mean((fit.zernike_um - truth)[3:] ** 2))))
            rows.append(dict(stage="inverse", size=f"{shape[0]}x{shape[1]}", n_rays=n, seconds=float(np.mean(times)),
                             first_fit_with_compile_s=compile_and_first, error_um=float(np.mean(errs))))
            print(rows[-1])
    return rows


def calibrate(render_rows):
    """K_RAYS (e·n^¾) from the finest-layer points, K_LAYERS (e/s^1.5) from the most-ray points."""
    grid = [r for r in render_rows if r["kind"] == "grid" and r["precision"] == "float32"]
    pixel_rad = 2.0 / 60 * math.pi / 180
    fine = min(r["layer_spacing_D"] for r in grid)
    k_rays = [r["error"] * r["n_rays"] ** 0.75 for r in grid if r["layer_spacing_D"] == fine]
    most = max(r["n_rays"] for r in grid)
    k_layers = [r["error"] / (r["layer_spacing_D"] * 6e-3 / pixel_rad) ** 1.5 for r in grid
                if r["n_rays"] == most and r["layer_spacing_D"] > fine]
    return {"K_RAYS (max over n_rays)": max(k_rays), "K_LAYERS (max over spacings)": max(k_layers)}


def read_csv(path):
    def value(v):
        try:
            return float(v) if v not in ("",) else ""
        except ValueError:
            return v

    with path.open() as fh:
        return [{k: value(v) for k, v in r.items()} for r in csv.DictReader(fh)]


def main():
    warnings.simplefilter("ignore", UserWarning)
    only = set(sys.argv[1:]) or {"psf", "render", "inverse"}  # stages to (re)run ("charts": none); others read back
    if "psf" in only:
        psf_rows = psf_stage(False)
        jax.config.update("jax_enable_x64", True)
        psf_rows += psf_stage(True)
        jax.config.update("jax_enable_x64", False)
        write_csv(RESULTS / "pareto_psf.csv", psf_rows)
    if "render" in only:
        render_rows, reference = render_stage(False)
        jax.config.update("jax_enable_x64", True)
        render_rows += render_stage(True, reference)[0]
        jax.config.update("jax_enable_x64", False)
        keys = list(dict.fromkeys(k for r in render_rows for k in r))
        write_csv(RESULTS / "pareto_render.csv", [{k: r.get(k, "") for k in keys} for r in render_rows])
    if "inverse" in only:
        write_csv(RESULTS / "pareto_inverse.csv", inverse_stage())
    psf_rows = read_csv(RESULTS / "pareto_psf.csv")
    render_table = render_rows = read_csv(RESULTS / "pareto_render.csv")
    inverse_rows = read_csv(RESULTS / "pareto_inverse.csv")
    cal = calibrate(render_rows)
    print(cal)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6), constrained_layout=True)
    ax = axes[0]
    markers = {"histogram": "o", "splat": "s", "wave": "^"}
    for r in psf_rows:
        ax.loglog(r["seconds"], r["error_vs_wave"], markers[r["method"]],
                  color="C0" if r["precision"] == "float32" else "C1", alpha=0.8)
    pts = [(r["seconds"], r["error_vs_wave"]) for r in psf_rows]
    front = pareto_front(pts)
    ax.loglog([pts[i][0] for i in front], [pts[i][1] for i in front], "k--", lw=1, label="Pareto front")
    for m, mk in markers.items():
        ax.plot([], [], mk, color="gray", label=m)
    ax.plot([], [], "o", color="C0", label="float32")
    ax.plot([], [], "o", color="C1", label="float64")
    ax.set(xlabel="wall time (s), 11 depths", ylabel="TV distance to converged wave PSF", title="PSF")
    ax.legend(fontsize=7)
    ax = axes[1]
    grid = [r for r in render_rows if r["kind"] == "grid"]
    for r in grid:
        ax.loglog(r["seconds"], r["error"], "o", color="C0" if r["precision"] == "float32" else "C1", alpha=0.8)
    pts = [(r["seconds"], r["error"]) for r in grid]
    front = pareto_front(pts)
    ax.loglog([pts[i][0] for i in front], [pts[i][1] for i in front], "k--", lw=1, label="Pareto front (grid)")
    for r in render_rows:
        if r["kind"] == "auto":
            ax.loglog(r["seconds"], r["error"], "*", ms=13, color="C3")
            ax.annotate(r["setting"].replace("auto ", ""), (r["seconds"], r["error"]), fontsize=7)
    ax.plot([], [], "*", color="C3", ms=10, label="auto (tolerance)")
    ax.set(xlabel="wall time (s), 240x320 frame", ylabel="RMS error / contrast vs converged render", title="render")
    ax.legend(fontsize=7)
    ax = axes[2]
    for size, c in (("48x64", "C0"), ("96x128", "C2")):
        sel = [r for r in inverse_rows if r["size"] == size]
        ax.loglog([r["seconds"] for r in sel], [r["error_um"] for r in sel], "o-", color=c, label=size)
        for r in sel:
            ax.annotate(f"{int(r['n_rays'])}", (r["seconds"], r["error_um"]), fontsize=7)
    ax.set(xlabel="wall time per fit (s, after compilation)", ylabel="coefficient RMS error (µm)",
           title="inverse fit (labels: n_rays)")
    ax.legend(fontsize=7)
    fig.suptitle(f"speed vs accuracy — {machine()}", fontsize=8)
    fig.savefig(RESULTS / "pareto.png", dpi=110)

    fmt = {"seconds": ".4f", "error_vs_wave": ".4f", "error_vs_rays": ".4f", "error": ".2e", "error_um": ".4f",
           "n_rays": ".0f", "layers": ".0f",
           "layer_spacing_D": ".3f", "first_fit_with_compile_s": ".1f", "predicted_error": ".4f"}
    md = [f"Machine: {machine()}", "", "### PSF", markdown_table(psf_rows, fmt), "", "### Render",
          markdown_table(render_table, fmt), "",
          "### Inverse", markdown_table(inverse_rows, fmt), "", "### auto calibration", json.dumps(cal)]
    (RESULTS / "pareto.md").write_text("\n".join(md) + "\n")


if __name__ == "__main__":
    main()
