"""Is the generator's diffraction the cause of the camera step's eye-specific biases? (Hypothesis 2
of ``camera_step_ablation.md``.)

The independent generator (``independent_camera.py``) renders the eye's image per pupil ray with
exact occlusion and then convolves it with the Airy pattern of the *aberration-free* pupil. The
wave-optics PSF of an aberrated pupil is not that convolution: interference makes its core and
its caustics differ from (ray histogram) ⊗ Airy most where the eye is near the diffraction limit,
and eyes 13 and 25, whose fits sit beyond 3σ again and again, are among the least aberrated. This
study remakes the ``+ camera`` step's photo of a few eyes three ways that share one layered
compositing, so that only the diffraction differs between the last two:

* ``rays + Airy`` — the ladder's photo (per ray, exact occlusion, Airy on the composite);
* ``layers, rays + Airy`` — each plane convolved with its own ray-histogram PSF (the generator's
  rays splatted bilinearly onto the fine grid), composited far to near with the blurred alpha
  ("over"), then the Airy pattern: the ladder's optics with an approximate occlusion;
* ``layers, wave`` — each plane convolved with its own wave-optics PSF, |FFT of the pupil
  field|² (NumPy's FFT, sampled 5× finer than the fine grid and binned; not vrr_jax's MFT), with
  the same compositing and no Airy: diffraction of the aberrated pupil.

All three then go through the same camera (``take_photo``: misregistration, pixels, camera blur,
Poisson + read noise, 8 bits) and are fitted by the ladder's fitter (96², ``sharp_supersample=2``,
defaults), two noise seeds each. z is in reported σ at k = 2's λ before the floor (``K2_UNFLOORED``). Eyes 13,
25 and 39 are the ladder's repeat offenders; 16 and 21 are controls. Nothing here is a claim of
accuracy: it tells which part of the generator the tail comes from.

    VRR_REFRESH_RESULTS=1 .venv/bin/python experiments/diffraction_ablation.py [--eyes 13 25 39 16 21]

Output: experiments/results/diffraction_ablation.md.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np
from scipy import signal

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import RESULTS, machine  # noqa: E402
import independent_camera as ic  # noqa: E402
from inverse_camera import PIXEL_ARCMIN, PUPIL, ladder_eye  # noqa: E402

from discrepancy_calibration import K2_UNFLOORED  # noqa: E402

SIZE = 96
WAVELENGTH_UM = 0.55  # the generator's Airy wavelength (take_photo's default)
KERNEL = 127  # PSF kernel side, fine pixels (odd: centre at index 63); ±15.75 sensor px
SUB = 5  # wave PSF samples per fine pixel and axis (odd: a fine pixel's block is centred)
N_PUPIL = 640  # pupil-plane samples per axis: the PSF field is N_PUPIL / SUB = 128 fine pixels


def wave_kernel(c_um, defocus_D: float) -> np.ndarray:
    """The wave-optics PSF of the pupil field ``P·exp(2πi W_total / λ)`` as a [KERNEL, KERNEL] kernel on
    the fine grid (normalised), in the generator's image convention: light arriving at angle θ
    (mrad) lands at (col, row) offset (−θx, −θy) / fine pixel, as a ray's shift does.

    |FFT|² at index k is the intensity at angle k·λ/L (L = N_PUPIL·du, the pupil grid's width), so
    L = SUB·λ / fine pixel gives SUB samples per fine pixel, summed over SUB × SUB blocks."""
    length_mm = SUB * WAVELENGTH_UM / (PIXEL_ARCMIN * ic.ARCMIN_MRAD / ic.FINE)  # µm / (mrad per fine px) = mm
    du = length_mm / N_PUPIL
    radius = PUPIL / 2
    if 2 * radius >= length_mm:
        raise ValueError("the pupil does not fit in the pupil grid")
    coords = (np.arange(N_PUPIL) - N_PUPIL // 2) * du
    x, y = np.meshgrid(coords, coords)  # columns x, rows y
    inside = x**2 + y**2 <= radius**2
    w = ic.wavefront_um(c_um, x, y, radius) + defocus_D * (x**2 + y**2) / 2  # µm (D·mm² = µm)
    gy, gx = np.gradient(w, du)
    steepest = float(np.max(np.hypot(gx, gy)[inside]))  # mrad
    if steepest * du > WAVELENGTH_UM / 2:
        raise ValueError(f"wavefront too steep for the pupil grid: {steepest:.1f} mrad")
    psf = np.abs(np.fft.fft2(np.where(inside, np.exp(2j * np.pi * w / WAVELENGTH_UM), 0.0))) ** 2
    blocks = N_PUPIL // SUB
    centre_block = blocks // 2
    psf = np.roll(psf, (SUB * centre_block + SUB // 2,) * 2, axis=(0, 1))  # angle 0 → a block's centre
    binned = psf.reshape(blocks, SUB, blocks, SUB).sum(axis=(1, 3))  # block b: angle (b − centre_block) fine px
    lo = centre_block - KERNEL // 2
    by_angle = binned[lo:lo + KERNEL, lo:lo + KERNEL]  # [θy, θx] offsets −63 … 63
    kernel = by_angle[::-1, ::-1]  # image offset = −angle
    return kernel / kernel.sum()


def ray_kernel(shifts: np.ndarray) -> np.ndarray:
    """The ray histogram of one plane: its rays' (col, row) shifts [R, 2] in fine pixels splatted
    bilinearly (the weights of ``independent_camera._accumulate``'s bilinear shift), normalised."""
    k = np.zeros((KERNEL, KERNEL))
    c = KERNEL // 2
    dc, dr = shifts[:, 0], shifts[:, 1]
    ic_, ir = np.floor(dc).astype(int), np.floor(dr).astype(int)
    fc, fr = dc - ic_, dr - ir
    for a, b, wgt in ((0, 0, (1 - fr) * (1 - fc)), (1, 0, fr * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 1, fr * fc)):
        np.add.at(k, (c + ir + a, c + ic_ + b), wgt)
    return k / k.sum()


def layered_image(scene, kernels) -> np.ndarray:
    """Each plane's premultiplied colour and alpha convolved with its kernel, composited far to near
    ("over" with the blurred alpha), cropped as ``render_eye_image`` crops."""
    alpha = scene.alpha_fine()
    pad = ic.MAX_SHIFT_PX * ic.FINE
    out = None
    for k, kern in enumerate(kernels):
        a = signal.fftconvolve(alpha[k], kern, mode="same")
        c = np.stack([signal.fftconvolve(alpha[k] * scene.textures[k, ..., ch], kern, mode="same") for ch in range(3)], -1)
        out = c if out is None else c + (1 - a[..., None]) * out
    return out[pad:-pad, pad:-pad]


def centroid(kernel: np.ndarray) -> np.ndarray:
    idx = np.arange(KERNEL) - KERNEL // 2
    return np.array([np.sum(kernel.sum(0) * idx), np.sum(kernel.sum(1) * idx)])  # (col, row)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--eyes", type=int, nargs="+", default=(13, 25, 39, 16, 21))
    args = p.parse_args()
    lam = K2_UNFLOORED[0]  # the calibration these were measured at
    lines = [f"Machine: {machine()}", "", f"96², sharp_supersample=2, the `+ camera` step's camera; z in reported σ at "
             f"λ = {lam:g}. `photo RMS vs ladder`: the noise-free photo's RMS difference from the ladder's noise-free "
             "photo, in % of its mean.", "",
             "| eye | RMS µm | photo | noise seed | photo RMS vs ladder | worst coefficient | its z | RMS error µm | z of c3 … c14 |",
             "|---|---|---|---|---|---|---|---|---|"]
    fitters = {}
    for eye_id in args.eyes:
        i, scene, focus, fitter, _, low, camera = ladder_eye(fitters, eye_id, SIZE, 2, uncertainty_scale=1.0)
        shifts = ic.ray_shifts(scene, low, focus_m=focus, pupil_diameter_mm=PUPIL, pixel_arcmin=PIXEL_ARCMIN,
                               n_rays=1024, seed=i)
        geo = [ray_kernel(shifts[:, k]) for k in range(len(scene.depths_m))]
        wave = [wave_kernel(low, 1.0 / focus - 1.0 / d) for d in scene.depths_m]
        for g, w in zip(geo, wave):  # the two kernels' centroids agree (the mean ray = the wave centroid)
            if np.max(np.abs(centroid(g) - centroid(w))) > 0.1:
                raise AssertionError(f"ray and wave PSF centroids differ: {centroid(g)} vs {centroid(w)} fine px")
        images = {"rays + Airy": (ic.render_eye_image(scene, low, focus_m=focus, pupil_diameter_mm=PUPIL,
                                                      pixel_arcmin=PIXEL_ARCMIN, n_rays=1024, seed=i), True),
                  "layers, rays + Airy": (layered_image(scene, geo), True),
                  "layers, wave": (layered_image(scene, wave), False)}
        clean = {k: ic.take_photo(img, scene, SIZE, diffraction=d, **{**camera, "photons": None, "bits": None},
                                  noise_sigma=0.0).observed for k, (img, d) in images.items()}
        ref = clean["rays + Airy"]
        rms_um = float(np.sqrt(np.sum(low[3:15] ** 2)))
        for label, (img, diffraction) in images.items():
            diff = 100 * float(np.sqrt(np.mean((clean[label] - ref) ** 2)) / np.mean(ref))
            for seed in (i, 7):
                photo = ic.take_photo(img, scene, SIZE, diffraction=diffraction, **{**camera, "seed": seed})
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    fit = fitter.fit(photo.observed)
                err = fit.zernike_um[3:] - low[3:15]
                z = err / (lam * fit.standard_error_um)
                j = int(np.argmax(np.abs(z)))
                lines.append(f"| {eye_id} | {rms_um:.2f} | {label} | {seed} | {diff:.2f}% | c{j + 3} | {z[j]:+.1f} | "
                             f"{float(np.sqrt(np.mean(err**2))):.4f} | {' '.join(f'{v:+.1f}' for v in z)} |")
                print(lines[-1], flush=True)
    (RESULTS / "diffraction_ablation.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
