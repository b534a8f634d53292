"""Wave-optics PSF accuracy against the analytic Airy pattern: pixel integration, lost energy, grid.

For a diffraction-limited eye (λ = 550 nm) at 3 and 6 mm pupils and 0.25′ and 1′ pixels:

* pixel integration — L1 distance and peak (pixel-Strehl) error of a 121-pixel wave PSF against the
  Airy pattern integrated over each pixel (16×16 Gauss–Legendre), for the default exact
  integration (the OTF times the pixel sinc) and the midpoint rule with k×k sub-samples;
* lost energy — the reported ``lost_fraction`` against the exact energy outside the square grid
  (Bessel functions), for grids of 41–121 pixels;
* ``size=None`` — the grid chosen and the exact energy it holds.

    .venv/bin/python experiments/bench_wave.py      → experiments/results/wave_accuracy.{csv,md,png}
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from common import RESULTS, machine, write_csv  # noqa: E402
from test_wave_optics import airy_lost_outside_square, airy_pixel_integral  # noqa: E402

import vrr_jax as vrr  # noqa: E402
from vrr_jax.psf import psf_stack  # noqa: E402

CONFIGS = [(3.0, 0.25), (3.0, 1.0), (6.0, 0.25), (6.0, 1.0)]


def timed(fn):
    fn()  # compile
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def main() -> None:
    rows = []
    for diameter, pixel in CONFIGS:
        eye = vrr.preset("aberration-free").with_pupil(diameter)
        ref = airy_pixel_integral(121, pixel, diameter)
        for over in (None, 1, 2, 4, 8):
            stack, seconds = timed(lambda: psf_stack(eye, [0.0], pixel_arcmin=pixel, size=121, method="wave",
                                                     oversample=over, on_clip="ignore"))
            psf = np.asarray(stack.psfs[0], np.float64)
            rows.append(dict(study="pixel integration", pupil_mm=diameter, pixel_arcmin=pixel, size=121,
                             integration="exact (OTF x sinc)" if over is None else f"midpoint {over}x{over}",
                             l1_error=float(np.abs(psf - ref).sum()), peak_error=float(psf.max() / ref.max() - 1),
                             seconds=seconds, reported_lost=float(stack.lost_fraction[0]), exact_lost=float("nan")))
            print(rows[-1], flush=True)
        for size in (41, 61, 121, None):
            stack = psf_stack(eye, [0.0], pixel_arcmin=pixel, size=size, method="wave", on_clip="ignore")
            n = int(stack.psfs.shape[-1])
            rows.append(dict(study="lost energy" if size else "size=None", pupil_mm=diameter, pixel_arcmin=pixel,
                             size=n, integration="exact (OTF x sinc)", l1_error=float("nan"), peak_error=float("nan"),
                             seconds=float("nan"), reported_lost=float(stack.lost_fraction[0]),
                             exact_lost=airy_lost_outside_square(n, pixel, diameter)))
            print(rows[-1], flush=True)
    write_csv(RESULTS / "wave_accuracy.csv", rows)

    lines = [f"Machine: {machine()}", "", "Pixel integration (121-pixel grid, vs the pixel-integrated Airy pattern):", "",
             "| pupil | pixel | integration | L1 | peak | time (s) |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['pupil_mm']:g} mm | {r['pixel_arcmin']:g}′ | {r['integration']} | {r['l1_error']:.4f} | "
              f"{r['peak_error']:+.4f} | {r['seconds']:.3f} |" for r in rows if r["study"] == "pixel integration"]
    lines += ["", "Energy outside the grid (reported `lost_fraction` vs exact, Bessel functions):", "",
              "| pupil | pixel | grid (px) | reported | exact |", "|---|---|---|---|---|"]
    lines += [f"| {r['pupil_mm']:g} mm | {r['pixel_arcmin']:g}′ | {r['size']}{' (size=None)' if r['study'] == 'size=None' else ''} "
              f"| {r['reported_lost']:.5f} | {r['exact_lost']:.5f} |" for r in rows if r["study"] != "pixel integration"]
    (RESULTS / "wave_accuracy.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), constrained_layout=True)
    for diameter, pixel in CONFIGS:
        sel = [r for r in rows if r["study"] == "pixel integration" and r["pupil_mm"] == diameter
               and r["pixel_arcmin"] == pixel]
        mid = [r for r in sel if r["integration"].startswith("midpoint")]
        line, = ax.loglog([r["seconds"] for r in mid], [r["l1_error"] for r in mid], "o--",
                          label=f"{diameter:g} mm, {pixel:g}′: midpoint 1–8×")
        exact = [r for r in sel if r["integration"].startswith("exact")][0]
        ax.loglog([exact["seconds"]], [exact["l1_error"]], "*", ms=12, color=line.get_color())
    ax.axhline(0.01, color="gray", lw=0.8, ls=":")
    ax.set_xlabel("time per PSF (s)")
    ax.set_ylabel("L1 vs integrated Airy")
    ax.set_title("wave PSF pixel integration (★ = exact default)", fontsize=9)
    ax.legend(fontsize=6)
    fig.savefig(RESULTS / "wave_accuracy.png", dpi=110)


if __name__ == "__main__":
    main()
