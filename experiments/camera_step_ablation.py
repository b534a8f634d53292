"""Which element of the ladder's ``+ camera`` step puts a fit beyond 3σ? Eyes 13 and 25 of the 96²
k = 2 ladder (``inverse_camera.py --sharp-supersample 2``) are the step's fits with a coefficient
beyond 3 reported σ that the crosstalk term does not bring back (BENCHMARKS, "The sensor's
crosstalk"). Their photos are remade here with one element of the step changed at a time — no
misregistration, no 8 bits, Gaussian noise (σ = 0.01) instead of Poisson + read noise, no camera
blur, another noise seed — and fitted with the ladder's fitter (defaults at ``sharp_supersample=2``,
scored at k = 2's λ before the floor (``K2_UNFLOORED``)).

    VRR_REFRESH_RESULTS=1 .venv/bin/python experiments/camera_step_ablation.py [--eyes 13 25]

Output: experiments/results/camera_step_ablation.md.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import RESULTS, machine  # noqa: E402
import independent_camera as ic  # noqa: E402
from inverse_camera import PIXEL_ARCMIN, PUPIL, ladder_eye  # noqa: E402

from discrepancy_calibration import K2_UNFLOORED  # noqa: E402

SIZE = 96


def variants(camera: dict) -> dict:
    """The photo's take_photo arguments per variant (the ladder's: ``step 2``)."""
    return {"step 2 (the ladder's photo)": camera, "no misregistration": {**camera, "shift_fine": (0, 0)},
            "no 8 bits": {**camera, "bits": None}, "Gaussian noise σ = 0.01": {**camera, "photons": None},
            "no camera blur": {**camera, "camera_sigma_px": 0.0}, "step 2, noise seed 7": {**camera, "seed": 7},
            "step 1 (the ladder's photo)": {}, "step 1, noise seed 7": {"seed": 7}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--eyes", type=int, nargs="+", default=(13, 25))
    args = p.parse_args()
    lam = K2_UNFLOORED[0]  # the calibration these were measured at
    lines = [f"Machine: {machine()}", "", f"96², sharp_supersample=2, z in reported σ at λ = {lam:g}", "",
             "| eye | photo | worst coefficient | its z | z of c3 … c14 |", "|---|---|---|---|---|"]
    fitters = {}
    for eye_id in args.eyes:
        i, scene, focus, fitter, _, low, camera = ladder_eye(fitters, eye_id, SIZE, 2, uncertainty_scale=1.0)
        image = ic.render_eye_image(scene, low, focus_m=focus, pupil_diameter_mm=PUPIL, pixel_arcmin=PIXEL_ARCMIN,
                                    n_rays=1024, seed=i)
        for label, cam in variants(camera).items():
            photo = ic.take_photo(image, scene, SIZE, **{"seed": i, **cam})
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit = fitter.fit(photo.observed)
            z = (fit.zernike_um[3:] - low[3:15]) / (lam * fit.standard_error_um)
            j = int(np.argmax(np.abs(z)))
            lines.append(f"| {eye_id} | {label} | c{j + 3} | {z[j]:+.1f} | {' '.join(f'{v:+.1f}' for v in z)} |")
            print(lines[-1], flush=True)
    (RESULTS / "camera_step_ablation.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
