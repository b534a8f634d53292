"""Rendering accuracy: vrr_jax.render against the exact layered reference (vrr_jax.reference).

Room scene (planes at 0.5, 1.5, 4 m with occlusion edges), lasik-post eye, 3 arcmin pixels. The
render and the reference share the same 96² pupil rays, so differences are compositing and
layering error only. Focus on the background (4 m), foreground (0.5 m), between (1 m) and beyond
both (0.3 m, infinity); each occlusion switch off in turn; versus the number of layers.
PSNR (peak 1) over interior pixels and over an 8-px band around occlusion edges.

Writes ``results/render_accuracy.{csv,png,md}``. Run: ``python experiments/render_accuracy.py``.
"""

from __future__ import annotations

import math

import jax
import numpy as np

import vrr_jax as vrr
from vrr_jax.reference import render_reference
from vrr_jax.render import render_layers
from vrr_jax.scenes import room

from common import RESULTS, machine, save_chart_and_table, write_csv

KEY = jax.random.key(0)
N_RAYS = 96 * 96
FOCI = {"background 4 m": 4.0, "foreground 0.5 m": 0.5, "between 1 m": 1.0, "beyond near 0.3 m": 0.3,
        "beyond far (inf)": math.inf}
SWITCHES = {
    "all fixes": {},
    "no hidden fill": {"fill_hidden": False},
    "no normalization (hard layers)": {"normalize": False, "soft_layers": False},
    "hard layers": {"soft_layers": False},
    "naive (all off)": {"fill_hidden": False, "normalize": False, "soft_layers": False},
}


def psnr(a, b, mask) -> float:
    return float(10 * np.log10(1.0 / np.mean((np.asarray(a)[mask] - np.asarray(b)[mask]) ** 2)))


def main():
    scene = room()
    image, depth = scene.flatten()
    eye = vrr.preset("lasik-post")
    h, w = scene.shape
    interior = np.zeros((h, w), bool)
    interior[24:-24, 24:-24] = True
    band = scene.occlusion_edges(8) & interior
    rows = []
    for focus_name, focus in FOCI.items():
        ref = np.asarray(render_reference(scene, eye, focus_m=focus, key=KEY, n_rays=N_RAYS))
        for switch_name, switches in SWITCHES.items():
            out, info = render_layers(image, depth, eye, fov_deg=scene.fov_deg, focus_m=focus, key=KEY, n_rays=N_RAYS,
                                      on_clip="ignore", noise_tolerance=1.0, **switches)
            rows.append(dict(study="switches", focus=focus_name, setting=switch_name, layers=len(info.used_layers),
                             psnr_db=psnr(out, ref, interior), edge_psnr_db=psnr(out, ref, band)))
            print(rows[-1])
        for max_layers in (2, 3, 4, 6, 8, 12, 24, 48):
            out, info = render_layers(image, depth, eye, fov_deg=scene.fov_deg, focus_m=focus, key=KEY, n_rays=N_RAYS,
                                      on_clip="ignore", noise_tolerance=1.0, max_layers=max_layers,
                                      layer_spacing_D=0.01)
            rows.append(dict(study="layers", focus=focus_name, setting=f"max_layers={max_layers}",
                             layers=len(info.used_layers), psnr_db=psnr(out, ref, interior),
                             edge_psnr_db=psnr(out, ref, band)))
            print(rows[-1])
    write_csv(RESULTS / "render_accuracy.csv", rows)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.5), constrained_layout=True)
    names = list(SWITCHES)
    x = np.arange(len(FOCI))
    for i, name in enumerate(names):
        sel = [r for r in rows if r["study"] == "switches" and r["setting"] == name]
        a.bar(x + (i - 2) * 0.16, [r["edge_psnr_db"] for r in sel], 0.16, label=name)
    a.axhline(35, color="k", ls=":", lw=1)
    a.set_xticks(x, list(FOCI), fontsize=8)
    a.set_ylabel("PSNR in the occlusion-edge band (dB)")
    a.set_title("occlusion switches (target ≥ 35 dB with the fixes)")
    a.legend(fontsize=7)
    for focus_name in FOCI:
        sel = [r for r in rows if r["study"] == "layers" and r["focus"] == focus_name]
        b.plot([int(r["setting"].split("=")[1]) for r in sel], [r["psnr_db"] for r in sel], "o-", label=focus_name)
    b.axhline(40, color="k", ls=":", lw=1)
    b.set_xscale("log", base=2)
    b.set_xlabel("max_layers (planes at 0.25, 0.67, 2 D)")
    b.set_ylabel("PSNR overall (dB)")
    b.set_title("layer count (target ≥ 40 dB)")
    b.legend(fontsize=7)
    save_chart_and_table(fig, rows, "render_accuracy", {"psnr_db": ".1f", "edge_psnr_db": ".1f"},
                         title=f"render vs exact reference, room scene, lasik-post — {machine()}")


if __name__ == "__main__":
    main()
