"""Where does the fit's model error on independent photos come from? Three suspects removed one at a
time, on photos that share no code with the model (``independent_camera.py``):

1. **The PSF itself.** The fitting model's wave-optics PSF (``psf_stack(method="wave")``, subject
   frame) against an independent Fraunhofer PSF: numpy's FFT of the pupil function
   ``P · exp(2πi W_total / λ)`` (the generator's own Zernike code, W_total = W + ΔD·r²/2), sampled
   q× finer than the pixel and summed over each pixel; L1 distance at the sensor pitch (3.75′) and at
   the generator's fine pitch (3.75′/4).
2. **The generator's optics** (rays + the Airy core) and **occlusion**: single-plane photos (no
   occlusion at all) of the far plane of each scene, made twice — by the generator's per-ray render
   with the Airy core, and by exact wave optics (the FFT PSF above convolved with the fine texture)
   — then pixel-integrated, 1% Gaussian noise; fitted with the defaults (λ = 1, Gaussian: the raw
   error in units of the fit's own σ). The best of the fit and its alternatives is scored (one depth:
   the twin is reported as an alternative).
3. **The step to sensor pixels.** The model's prediction at the true eye (shift 0, gain 1, offset 0,
   no camera blur) against the noise-free exact-wave single-plane photo, RMS over the trusted pixels,
   for the scene as it is and band-limited (textures blurred by σ = 2 sensor px before anything:
   little power above the sensor's Nyquist frequency, so the sharp image at sensor resolution is
   hardly aliased), with either pixel convention, and from a sharp image 2× and 4× finer than the
   photo (``sharp_supersample``: the model renders there and integrates over each photo pixel).

    .venv/bin/python experiments/model_error_diagnosis.py [--eyes 6]

Output: experiments/results/model_error_diagnosis.{csv,md}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.signal import fftconvolve

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import RESULTS, machine, markdown_table, write_csv  # noqa: E402
import independent_camera as ic  # noqa: E402

import vrr_jax as vrr  # noqa: E402
from vrr_jax.inverse import ImageFitter  # noqa: E402
from vrr_jax.psf import psf_stack  # noqa: E402

EYES = HERE.parents[1] / "shared" / "data" / "thibos2002" / "thibos2002_pupil6mm.json"
PUPIL, PIXEL_ARCMIN, N, MARGIN = 6.0, 3.75, 96, 16


def fft_psf(c_um, defocus_D: float, *, pixel_arcmin: float, q: int, m: int, wavelength_nm: float = 550.0) -> np.ndarray:
    """[m, m] PSF (sum 1) on pixels of ``pixel_arcmin``, each the sum of q×q Fraunhofer samples;
    rows = −θy, cols = −θx (the generator's image frame = the model's subject frame)."""
    n = q * m  # odd m and q: the zero frequency sits at a pixel's centre
    dtheta = pixel_arcmin * ic.ARCMIN_MRAD * 1e-3 / q
    du = wavelength_nm * 1e-6 / (n * dtheta)  # mm
    u = (np.arange(n) - (n - 1) / 2) * du
    x, y = np.meshgrid(u, u)
    r = PUPIL / 2
    inside = np.hypot(x, y) <= r
    w = np.where(inside, ic.wavefront_um(c_um, x, y, r) + defocus_D * (x**2 + y**2) / 2, 0.0)
    field = np.where(inside, np.exp(2j * np.pi * w / (wavelength_nm * 1e-3)), 0)
    intensity = np.abs(np.fft.fftshift(np.fft.fft2(np.fft.ifftshift(field)))) ** 2
    psf = intensity[::-1, ::-1].reshape(m, q, m, q).sum(axis=(1, 3))
    return psf / psf.sum()


def psf_rows(eyes) -> list[dict]:
    rows = []
    for i, c in enumerate(eyes[:3]):
        eye = vrr.Eye(jnp.asarray(c, jnp.float32), pupil_diameter_mm=PUPIL)
        for d in (0.0, 0.5, 0.8):
            for pitch, q, m, samples in ((PIXEL_ARCMIN, 21, 31, 1024), (PIXEL_ARCMIN / 4, 7, 125, 512)):
                ours = np.asarray(psf_stack(eye, jnp.asarray([d]), pixel_arcmin=pitch, method="wave", size=m,
                                            frame="subject", pupil_samples=samples).psfs[0], np.float64)
                ours /= ours.sum()
                ref = fft_psf(c, d, pixel_arcmin=pitch, q=q, m=m)
                rows.append(dict(eye=10 + i, defocus_D=d, pixel_arcmin=pitch, l1=float(np.abs(ours - ref).sum()),
                                 max_abs=float(np.abs(ours - ref).max()), peak=float(ref.max())))
                print(rows[-1], flush=True)
    return rows


def far_plane(name: str, smooth_px: float = 0.0):
    """The far plane of scene ``name`` alone (no occlusion anywhere) and the focus of the full scene."""
    full, focus = ic.make_scene(name, N, MARGIN, seed=0, smooth_px=smooth_px)
    scene = dataclasses.replace(full, textures=full.textures[:1], outlines=[lambda x, y: np.ones_like(x, bool)],
                                depths_m=full.depths_m[:1])
    return scene, focus


def exact_wave_image(scene, c_um, focus_m: float) -> np.ndarray:
    """The eye's fine-grid image of a one-plane ``scene`` by exact wave optics: its texture convolved
    with :func:`fft_psf`, cropped to the region :func:`independent_camera.render_eye_image` renders."""
    psf = fft_psf(c_um, 1 / focus_m - 1 / scene.depths_m[0], pixel_arcmin=PIXEL_ARCMIN / ic.FINE, q=7, m=73)
    t = (scene.pad_px + 8) * ic.FINE
    return np.stack([fftconvolve(scene.textures[0][..., k], psf, mode="same") for k in range(3)], -1)[t:-t, t:-t]


def fit_rows(eyes) -> list[dict]:
    rows, fitters = [], {}
    for i, c in enumerate(eyes):
        name = ("shelf", "frame")[i % 2]
        scene, focus = far_plane(name)
        sharp, depth = ic.sharp_and_depth(scene)
        if name not in fitters:
            fitters[name] = ImageFitter(sharp, depth, fov_deg=scene.wide_px * PIXEL_ARCMIN / 60, focus_m=focus,
                                        pupil_diameter_mm=PUPIL, n_max=4, key=jax.random.key(0), observed_shape=(N, N),
                                        uncertainty_scale=1.0, uncertainty_tail_dof=None)
        rays = ic.render_eye_image(scene, c, focus_m=focus, pupil_diameter_mm=PUPIL, pixel_arcmin=PIXEL_ARCMIN,
                                   n_rays=1024, seed=i)
        wave = exact_wave_image(scene, c, focus)
        for optics, image, airy in (("rays + Airy core", rays, True), ("exact wave optics (FFT)", wave, False)):
            photo = ic.take_photo(image, scene, N, seed=i, diffraction=airy)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit = fitters[name].fit(photo.observed)
            best = min([fit, *fit.alternatives], key=lambda f: float(np.sum((f.zernike_um[3:] - c[3:]) ** 2)))
            err = best.zernike_um[3:] - c[3:]
            rows.append(dict(eye=10 + i, scene=name, plane_m=float(scene.depths_m[0]), optics=optics,
                             rms_error_um=float(np.sqrt(np.mean(err**2))),
                             rms_z=float(np.sqrt(np.mean((err / best.standard_error_um) ** 2))),
                             sigma_um=float(np.median(best.standard_error_um))))
            print(rows[-1], flush=True)
    return rows


def residual_rows(eyes) -> list[dict]:
    rows = []
    for i in (0, 3):
        c = eyes[i]
        name = ("shelf", "frame")[i % 2]
        for smooth in (0.0, 2.0):
            scene, focus = far_plane(name, smooth)
            photo = ic.take_photo(exact_wave_image(scene, c, focus), scene, N, seed=i, diffraction=False, noise_sigma=0.0).observed
            for pixels, per_px in (("integrated", 1), ("point", 1), ("integrated", 2), ("integrated", 4)):
                if smooth > 0 and per_px > 1:
                    continue
                sharp, depth = ic.sharp_and_depth(scene, per_px)
                fitter = ImageFitter(sharp, depth, fov_deg=scene.wide_px * PIXEL_ARCMIN / 60, focus_m=focus,
                                     pupil_diameter_mm=PUPIL, n_max=4, key=jax.random.key(0), observed_shape=(N, N),
                                     camera_blur="off", sharp_pixels=pixels, sharp_supersample=per_px)
                pred = np.asarray(fitter.predict(np.concatenate([c[3:], [0.0, 0.0, 1.0, 0.0]])))
                used = np.asarray(fitter.weights) > 0
                resid = (pred - photo)[used]
                rows.append(dict(eye=10 + i, scene=name, band_limited=smooth > 0, sharp_pixels=pixels,
                                 sharp_supersample=per_px, residual_rms=float(np.sqrt(np.mean(resid**2))),
                                 photo_std=float(np.std(photo[used]))))
                print(rows[-1], flush=True)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--eyes", type=int, default=6)
    args = p.parse_args()
    eyes = np.asarray(json.loads(EYES.read_text())["OD_right_eyes"], np.float64)[10:10 + args.eyes, :15]
    eyes[:, :3] = 0.0
    psf = psf_rows(eyes)
    residuals = residual_rows(eyes)
    fits = fit_rows(eyes)
    write_csv(RESULTS / "model_error_diagnosis.csv", fits)
    summary = []
    for optics in dict.fromkeys(r["optics"] for r in fits):
        sel = [r for r in fits if r["optics"] == optics]
        summary.append(dict(photos=f"one plane, {optics}", fits=len(sel),
                            rms_error_um=float(np.median([r["rms_error_um"] for r in sel])),
                            rms_z=float(np.median([r["rms_z"] for r in sel])),
                            sigma_um=float(np.median([r["sigma_um"] for r in sel]))))
    text = (f"Machine: {machine()}\n\nPSF: ours (wave, subject frame) against an independent FFT PSF\n\n"
            + markdown_table(psf, {"l1": ".4f", "max_abs": ".5f", "peak": ".4f"})
            + "\n\nSingle-plane fits (defaults, λ = 1, Gaussian; medians over eyes)\n\n"
            + markdown_table(summary, {"rms_error_um": ".4f", "rms_z": ".2f", "sigma_um": ".4f"})
            + "\n\nThe model at the true eye against the noise-free exact-wave photo (one plane; noise in the studies: 0.01)\n\n"
            + markdown_table(residuals, {"residual_rms": ".5f", "photo_std": ".4f"}) + "\n")
    (RESULTS / "model_error_diagnosis.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
