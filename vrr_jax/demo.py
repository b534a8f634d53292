"""``vrr demo``: the built-in main job on defaults — measure a demo eye, fit it, write images.

Stage by stage it shows the pipeline on built-in data: the keratoconus preset is "measured" with a
simulated Shack–Hartmann sensor (photon and read noise), its slopes are fitted, and the demo writes
the spot image, the fitted eye file, and wavefront maps of every preset eye.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from .eye import PRESETS, preset
from .io import write_sensor_image
from .shack_hartmann import LensletArray, simulate_spots, slopes_from_spots
from .zernike import wavefront_um

__all__ = ["run_demo"]


def _wavefront_maps(path: Path, eyes: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = 101
    fig, axes = plt.subplots(1, len(eyes), figsize=(3 * len(eyes), 3.2), constrained_layout=True)
    for ax, (name, eye) in zip(np.atleast_1d(axes), eyes.items()):
        r = eye.pupil_radius_mm
        x = np.linspace(-r, r, n)
        xx, yy = np.meshgrid(x, x[::-1])  # rows grow downward: first row is +y
        w = np.array(wavefront_um(eye.zernike_um, xx, yy, r))
        w[xx**2 + yy**2 > r**2] = np.nan
        im = ax.imshow(w, extent=(-r, r, -r, r), cmap="RdBu_r")
        ax.set_title(f"{name}\n{eye.refraction().sphere:+.2f}/{eye.refraction().cylinder:+.2f}x{eye.refraction().axis_deg:.0f}",
                     fontsize=9)
        ax.set_xlabel("x (mm)")
        fig.colorbar(im, ax=ax, shrink=0.7, label="W (µm)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_demo(out: Path, *, seed: int = 0) -> list[Path]:
    """Run the demo into ``out`` (created if needed) and return the files written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    lenslets = LensletArray()
    truth = preset("lasik-post")
    spots = simulate_spots(truth, lenslets, key=jax.random.key(seed), photons_per_spot=5000.0, read_noise_e=3.0)
    ref = simulate_spots(preset("aberration-free"), lenslets, illuminated_diameter_mm=lenslets.sensor_size_mm)
    written.append(write_sensor_image(out / "shack_hartmann_spots.png", spots))
    meas = slopes_from_spots(spots, ref, pixel_size_um=lenslets.pixel_size_um, lenslet_pitch_mm=lenslets.pitch_mm,
                             focal_length_mm=lenslets.focal_length_mm, pupil_diameter_mm=truth.pupil_diameter_mm)
    fit = meas.fit(n_max=6, id="demo-fit")
    written.append(fit.eye.save(out / "fitted_eye.json"))
    eyes = {name: make() for name, make in PRESETS.items()}
    eyes["fitted (lasik-post)"] = fit.eye
    written.append(_wavefront_maps(out / "wavefronts.png", eyes))
    err = np.asarray(fit.eye.zernike_um[3:15]) - np.asarray(np.pad(truth.zernike_um, (0, 28))[3:15])
    (out / "summary.txt").write_text(
        f"{meas.report()}\nfit residual {fit.residual_rms_mrad:.4f} mrad, condition {fit.condition_number:.2f}\n"
        f"coefficient error j=3..14: {np.sqrt(np.mean(err**2)):.4f} µm RMS\n"
        f"true refraction   {truth.refraction()}\nfitted refraction {fit.eye.refraction()}\n")
    written.append(out / "summary.txt")
    return written
