"""Real Shack–Hartmann frames: hexagonal and square recovery, and the real mshwfs frame.

1. Simulated frames of every preset eye on a square and on a hexagonal lattice (0.4 mm pitch, f = 24 mm,
   10 µm pixels, 720² px) at the default noise (5000 photons per spot, 3 e read noise), two seeds each: the
   coefficient error (RMS over j = 3…27, n_max = 6) of the fit with the layout read from the reference, and,
   on the hexagonal frames, of the old square-cell model.
2. The real frame of ``--data`` (default ``../shared/data/shwfs-mshwfs``, GPL-3, read from there): 127
   hexagonal lenslets, 300 µm, f = 18 mm, 7.4 µm pixels, 632.8 nm, normalised over the toolbox's 2 mm radius
   about the middle of the lit array; dark frame subtracted. Orientation assumed: columns → +x, rows → −y
   (the frame cannot say; a mirrored camera flips the x-odd modes).

Writes ``results/real_shack_hartmann.{csv,md,png}`` (recovery) and ``results/real_frame.{md,png}``
(coefficients, lenslets, residual spot RMS; spot overlay, lenslet map, wavefront).
Run: ``python experiments/real_shack_hartmann.py [--data DIR]``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import jax
import numpy as np

import vrr_jax as vrr
from vrr_jax import io
from vrr_jax.charts import new_figure, shack_hartmann_chart
from vrr_jax.metrics import wavefront_map_um
from vrr_jax.shack_hartmann import LensletArray, flat_reference, simulate_spots, slopes_from_spots

from common import RESULTS, machine, markdown_table, save_chart_and_table, write_csv

N_MAX = 6
SEEDS = (0, 1)
REAL = dict(pixel_size_um=7.4, lenslet_pitch_mm=0.3, focal_length_mm=18.0, pupil_diameter_mm=4.0,
            pupil_centre="reference", electrons_per_count=65535.0)  # 16-bit frames divided by 2^16 - 1; 1 e/ADU assumed
REAL_N_MAX = 5  # the toolbox's radial order
REAL_WAVELENGTH_NM = 632.8


def rms_error_um(eye, truth) -> float:
    a, b = np.asarray(eye.zernike_um), np.asarray(truth.zernike_um)
    n = max(a.size, b.size)
    a, b = np.pad(a, (0, n - a.size)), np.pad(b, (0, n - b.size))
    return float(np.sqrt(np.mean((a[3:] - b[3:]) ** 2)))


def recovery() -> list[dict]:
    rows = []
    for layout in ("square", "hex"):
        lenslets = LensletArray(layout=layout)
        ref = np.asarray(flat_reference(lenslets))
        for name in vrr.PRESETS:
            truth = vrr.preset(name)
            for seed in SEEDS:
                img = simulate_spots(truth, lenslets, key=jax.random.key(seed), read_noise_e=3.0)
                m = slopes_from_spots(img, ref, pixel_size_um=10.0, focal_length_mm=24.0,
                                      pupil_diameter_mm=truth.pupil_diameter_mm, reference_frames=math.inf)
                fit = m.fit(N_MAX)
                square_cells = vrr.fit_slopes(m.x_mm, m.y_mm, m.slope_x_mrad, m.slope_y_mrad,
                                              pupil_diameter_mm=truth.pupil_diameter_mm, n_max=N_MAX,
                                              lenslet_pitch_mm=m.lenslet_pitch_mm)
                rows.append({"layout": layout, "eye": name, "seed": seed, "read_as": m.layout.kind,
                             "lenslets": m.n_lenslets, "excluded": len(m.excluded),
                             "error_um": rms_error_um(fit.eye, truth),
                             "square_cell_error_um": rms_error_um(square_cells.eye, truth),
                             "noise_sigma_um": float(np.sqrt(np.mean(fit.noise_error_um[3:] ** 2))),
                             "chi2_dof": fit.reduced_chi2})
                print(rows[-1])
    return rows


def real_frame(data: Path) -> dict:
    frames = {n: io.read_sensor_image(data / f"{n}.mat") for n in ("img", "sh_flat", "sh_flat_bg")}
    m = slopes_from_spots(frames["img"], frames["sh_flat"], dark_image=frames["sh_flat_bg"], **REAL)
    fit = m.fit(REAL_N_MAX, wavelength_nm=REAL_WAVELENGTH_NM)
    print(m.report())
    shack_hartmann_chart(RESULTS / "real_frame.png", frames["img"] - frames["sh_flat_bg"], m,
                         wavefront_map_um(fit.eye), pixel_size_um=REAL["pixel_size_um"],
                         focal_length_mm=REAL["focal_length_mm"],
                         title=f"mshwfs example frame (GPL-3 data, read from {data.name}); {machine()}")
    residual_um = fit.residual_rms_mrad * REAL["focal_length_mm"]
    rows = [{"j": j, "coefficient_um": float(c), "noise_sigma_um": float(n), "residual_sigma_um": float(s)}
            for j, (c, n, s) in enumerate(zip(np.asarray(fit.eye.zernike_um), fit.noise_error_um,
                                              fit.standard_error_um)) if j >= 1]
    summary = {
        "layout": m.layout.describe(), "lenslets_used": m.n_lenslets, "excluded": len(m.excluded),
        "missing_sites": len(m.layout.missing_mm), "pupil_centre_mm": m.pupil_centre_mm,
        "covered_radius_mm": m.covered_radius_mm, "condition_number": fit.condition_number,
        "residual_mrad": fit.residual_rms_mrad, "residual_spot_um": residual_um,
        "residual_spot_px": residual_um / REAL["pixel_size_um"],
        "slope_rms_mrad": float(np.sqrt(np.mean(np.concatenate([m.slope_x_mrad, m.slope_y_mrad]) ** 2))),
        "centroid_noise_mrad": float(np.median(np.hypot(m.slope_sigma_x_mrad, m.slope_sigma_y_mrad))),
        "chi2_dof": fit.reduced_chi2, "refraction": fit.eye.refraction(),
        "residual_by_order": {n: m.fit(n, wavelength_nm=REAL_WAVELENGTH_NM).residual_rms_mrad for n in range(2, 9)},
    }
    text = ["# The real mshwfs frame", "", machine(), "",
            *(f"- {k}: {v:.4g}" if isinstance(v, float) else f"- {k}: {v}" for k, v in summary.items()), "",
            markdown_table(rows, {"coefficient_um": ".4f", "noise_sigma_um": ".4f", "residual_sigma_um": ".4f"})]
    (RESULTS / "real_frame.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    here = Path(__file__).resolve().parents[1]
    parser.add_argument("--data", type=Path, default=here.parent / "shared" / "data" / "shwfs-mshwfs")
    args = parser.parse_args()
    if args.data.is_dir():
        real_frame(args.data)
    else:
        print(f"{args.data}: not found; the real frame is skipped")
    rows = recovery()
    write_csv(RESULTS / "real_shack_hartmann.csv", rows)
    table = []
    for layout in ("square", "hex"):
        sel = [r for r in rows if r["layout"] == layout]
        err = np.array([r["error_um"] for r in sel])
        table.append({"layout": layout, "frames": len(sel), "read_as": ",".join(sorted({r["read_as"] for r in sel})),
                      "median_error_um": float(np.median(err)), "max_error_um": float(err.max()),
                      "square_cell_max_um": float(max(r["square_cell_error_um"] for r in sel)),
                      "median_noise_sigma_um": float(np.median([r["noise_sigma_um"] for r in sel])),
                      "median_chi2": float(np.median([r["chi2_dof"] for r in sel]))})
    fig, ax = new_figure(1, 1, figsize=(7.0, 3.4), constrained_layout=True)
    for k, layout in enumerate(("square", "hex")):
        sel = [r for r in rows if r["layout"] == layout]
        x = np.arange(len(sel)) + 0.4 * k
        ax.bar(x, [r["error_um"] for r in sel], width=0.4, label=f"{layout}: layout read from the reference")
    ax.axhline(0.005, color="k", ls="--", lw=0.8, label="target 0.005 µm")
    ax.set_xticks(np.arange(len(sel)) + 0.2, [f"{r['eye']}/{r['seed']}" for r in sel], rotation=60, fontsize=7)
    ax.set_ylabel("RMS error j ≥ 3 (µm)")
    ax.legend(fontsize=7)
    save_chart_and_table(fig, table, "real_shack_hartmann",
                         {k: ".4f" for k in ("median_error_um", "max_error_um", "square_cell_max_um",
                                             "median_noise_sigma_um")} | {"median_chi2": ".2f"})


if __name__ == "__main__":
    main()
