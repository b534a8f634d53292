"""Does the fit's Gaussian camera model recover a camera blur, and what does a blur of another shape
cost? The ``+ camera`` step of the generator ladder (``inverse_camera.py``) blurs the photo with
``scipy.ndimage.gaussian_filter`` on the *sensor* grid: for σ < 0.5 px that kernel has 3–5 taps and
less variance than σ² (σ = 0.42 px: 0.105 px², not 0.176), and its transfer function is not a
Gaussian's (at Nyquist 0.79 against 0.60 for the Gaussian of the same variance). Here the same photos
(same eyes, scenes, rays, noise, misregistration, 8 bits) are made with the blur a well-sampled
Gaussian of σ sensor pixels on the generator's 4× fine grid before pixel integration — the shape the
fit models — and fitted with the defaults at ``sharp_supersample=2``; the ladder's own fits are read
from ``inverse_camera_k2_orders2.csv`` (96²).

    VRR_REFRESH_RESULTS=1 .venv/bin/python experiments/camera_blur_shape.py [--eyes 30]

Output: experiments/results/camera_blur_shape.{csv,md}.
"""

from __future__ import annotations

import argparse
import csv
import sys
import warnings
from pathlib import Path

import numpy as np
from scipy import ndimage

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from camera_photos_v1 import score  # noqa: E402
from common import COMMITTED_RESULTS, RESULTS, machine, write_csv  # noqa: E402
import independent_camera as ic  # noqa: E402
from inverse_camera import PIXEL_ARCMIN, PUPIL, ladder_eye  # noqa: E402


SIZE, WAVELENGTH_NM = 96, 550.0


def sampled_kernel_variance(sigma_px: float) -> float:
    """Variance (px²) of ``scipy.ndimage.gaussian_filter``'s kernel of σ = ``sigma_px`` (truncated at
    4σ, sampled at the pixel centres, normalised): what the ladder's camera blur really is."""
    if sigma_px <= 0:
        return 0.0
    x = np.zeros(41)
    x[20] = 1.0
    k = ndimage.gaussian_filter1d(x, sigma_px, mode="nearest")
    return float(np.sum(k * (np.arange(41) - 20.0) ** 2))


def z_scores(row: dict, scale: float) -> np.ndarray:
    """Errors of c3…c14 in units of the reported σ: ``scale`` × the row's σ (λ for the ladder's CSV, fitted
    at λ = 1; 1 for a fit at the defaults)."""
    return np.array([float(row[f"err_c{j}"]) / (scale * float(row[f"sigma_c{j}"])) for j in range(3, 15)])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--eyes", type=int, default=30)
    args = p.parse_args()
    ladder = {int(r["eye"]): r for r in csv.DictReader((COMMITTED_RESULTS / "inverse_camera_k2_orders2.csv").open())
              if r["step"] == "+ camera"}
    fitters, rows = {}, []
    lam = None
    for i in range(args.eyes):
        _, scene, focus, fitter, eye, low, camera = ladder_eye(fitters, 10 + i, SIZE, 2)
        lam = fitter.settings.uncertainty_scale
        fine = ic.render_eye_image(scene, low, focus_m=focus, pupil_diameter_mm=PUPIL, pixel_arcmin=PIXEL_ARCMIN,
                                   n_rays=1024, seed=i)
        # camera: the ladder's draws; its blur is made here on the fine grid instead
        sigma = camera["camera_sigma_px"]
        airy = ic.airy_kernel(PUPIL, WAVELENGTH_NM, PIXEL_ARCMIN)
        fine = np.stack([ndimage.convolve(fine[..., c], airy, mode="nearest") for c in range(3)], axis=-1)
        if sigma > 0:  # the camera blur on the fine grid, before the pixels: a Gaussian of σ sensor pixels
            fine = np.stack([ndimage.gaussian_filter(fine[..., c], sigma * ic.FINE, mode="nearest")
                             for c in range(3)], axis=-1)
        photo = ic.take_photo(fine, scene, SIZE, diffraction=False, seed=i, **{**camera, "camera_sigma_px": 0.0})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = fitter.fit(photo.observed)
        new = score(fit, eye)
        z_new = z_scores(new, 1.0)  # this fit's σ is already the reported one
        old = ladder[10 + i]
        z_old = z_scores(old, lam)
        assert abs(float(old["camera_sigma_px"]) - sigma) < 1e-9, "the ladder's draws differ"
        rows.append(dict(eye=10 + i, scene=scene.name, camera_sigma_px=sigma,
                         sampled_kernel_sigma_px=float(np.sqrt(sampled_kernel_variance(sigma))),
                         ladder_fitted_blur_px=float(old["camera_blur_px"]), gaussian_fitted_blur_px=fit.camera_blur_px,
                         ladder_rms_error_um=float(old["rms_error_um"]), gaussian_rms_error_um=new["rms_error_um"],
                         ladder_z_c4=float(z_old[1]), gaussian_z_c4=float(z_new[1]),
                         ladder_z_c12=float(z_old[9]), gaussian_z_c12=float(z_new[9]),
                         ladder_max_abs_z=float(np.abs(z_old).max()), gaussian_max_abs_z=float(np.abs(z_new).max())))
        print(rows[-1], flush=True)
        write_csv(RESULTS / "camera_blur_shape.csv", rows)
    summarize(rows)


def summarize(rows: list[dict]) -> None:
    col = lambda k: np.array([r[k] for r in rows])  # noqa: E731
    true_var, kernel_var = col("camera_sigma_px") ** 2, col("sampled_kernel_sigma_px") ** 2
    lines = [f"# The camera blur's shape ({machine()})", "",
             f"{len(rows)} eyes, 96², `sharp_supersample=2`, the ladder's `+ camera` photos; slope of the fitted"
             " blur's variance on the photo's (least squares with intercept).", "",
             "| camera blur in the photo | its variance against σ² | fitted variance: slope, intercept (px²) | "
             "median RMS error (µm) | median \\|z\\| c4 | median \\|z\\| c12 | corr(z c12, variance shortfall) | "
             "every coefficient within 3σ |", "|---|---|---|---|---|---|---|---|"]
    for label, key, var in (("sampled on the sensor grid (the ladder)", "ladder", kernel_var),
                            ("a Gaussian on the 4× fine grid (the fit's shape)", "gaussian", true_var)):
        fitted = col(f"{key}_fitted_blur_px") ** 2
        slope, icpt = np.polyfit(var, fitted, 1)
        ratio = np.median(var[true_var > 0.04] / true_var[true_var > 0.04])
        corr = np.corrcoef(col(f"{key}_z_c12"), var - fitted)[0, 1]
        lines.append(f"| {label} | ×{ratio:.2f} (median, σ > 0.2 px) | {slope:.2f}, {icpt:+.3f} | "
                     f"{np.median(col(f'{key}_rms_error_um')):.4f} | {np.median(np.abs(col(f'{key}_z_c4'))):.2f} | "
                     f"{np.median(np.abs(col(f'{key}_z_c12'))):.2f} | {corr:+.2f} | "
                     f"{np.mean(col(f'{key}_max_abs_z') <= 3):.0%} |")
    (RESULTS / "camera_blur_shape.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
