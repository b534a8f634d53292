"""Objective refraction of the Indiana eyes (Thibos et al. 2004's comparison of methods), measured through
their correction.

For every eye of ``--data`` (default ``../shared/data/thibos2002/thibos2002_pupil6mm.json``, 200 eyes at
6 mm; read from there, not shipped): the least-squares (second-order Zernike) refraction, the paraxial
(curvature at the pupil centre) one, and the metric refraction ``vrr eye`` prints (the sphere that maximises
the MTF area, :func:`vrr_jax.metrics.metric_refraction`). Thibos, Hong, Bradley & Applegate (2004, J. Vision
4:329) found least squares the most myopic of their 33 methods and paraxial curvature matching near the
subjective refraction; these eyes were measured through their spectacles, so a method that matches the
subjective refraction should give M ≈ 0.

Writes ``results/objective_refraction.{csv,md,png}``. Run: ``python experiments/objective_refraction.py``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

import vrr_jax as vrr
from vrr_jax.charts import new_figure
from vrr_jax.clinical import paraxial_refraction, refraction
from vrr_jax.metrics import metric_refraction

from common import RESULTS, save_chart_and_table, write_csv

PUPIL_MM = 6.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    here = Path(__file__).resolve().parents[1]
    parser.add_argument("--data", type=Path,
                        default=here.parent / "shared" / "data" / "thibos2002" / "thibos2002_pupil6mm.json")
    parser.add_argument("--eyes", type=int, default=None, help="only the first N eyes")
    args = parser.parse_args()
    eyes = np.asarray(json.loads(args.data.read_text())["eyes_OU"], np.float64)[: args.eyes]
    rows = []
    for k, c in enumerate(eyes):
        eye = vrr.Eye(c, PUPIL_MM, 550.0)
        rows.append({"eye": k, "least_squares_M_D": refraction(c, PUPIL_MM).M,
                     "paraxial_M_D": paraxial_refraction(c, PUPIL_MM).M,
                     "metric_M_D": metric_refraction(eye).M})
        print(rows[-1])
        jax.clear_caches()  # each eye's PSF grid is its own shape: without this, 200 compilations fill the memory
    write_csv(RESULTS / "objective_refraction.csv", rows)
    table = []
    for key, name in (("least_squares_M_D", "least squares (2nd order)"), ("paraxial_M_D", "paraxial curvature"),
                      ("metric_M_D", "metric (MTF area, vrr eye)")):
        v = np.array([r[key] for r in rows])
        table.append({"method": name, "eyes": len(v), "mean_M_D": float(v.mean()), "sd_M_D": float(v.std(ddof=1)),
                      "median_M_D": float(np.median(v))})
    fig, ax = new_figure(1, 1, figsize=(6.0, 3.4), constrained_layout=True)
    for key, label in (("least_squares_M_D", "least squares"), ("paraxial_M_D", "paraxial"),
                       ("metric_M_D", "metric (MTF area)")):
        ax.hist([r[key] for r in rows], bins=30, histtype="step", label=label)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_xlabel(f"objective M (D) at {PUPIL_MM:g} mm, through the eyes' correction")
    ax.set_ylabel("eyes")
    ax.legend(fontsize=8)
    save_chart_and_table(fig, table, "objective_refraction",
                         {"mean_M_D": "+.3f", "sd_M_D": ".3f", "median_M_D": "+.3f"})


if __name__ == "__main__":
    main()
