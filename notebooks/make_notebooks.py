"""Writes the research notebooks (outputs stripped) from the cells below: ``python notebooks/make_notebooks.py``.

The notebooks are the source of truth once written; this script keeps their cells reviewable in a
diff. Each starts with a ``SMALL`` switch: the test suite (tests/test_notebooks.py) runs them with
small sizes.
"""

import pathlib

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = pathlib.Path(__file__).resolve().parent

QUICKSTART = [
    new_markdown_cell("# Quick start: an eye → its depth PSFs → what it sees\n\n"
                      "An eye is a vector of OSA/ANSI Zernike coefficients (µm) over a pupil. Its depth PSF at "
                      "a defocus of *D* diopters is the histogram of ray angles +∇W_total; rendering splits the "
                      "scene into depth layers, blurs each with its PSF and composites far to near."),
    new_code_cell("SMALL = False  # the test suite sets True: small images, fewer rays"),
    new_code_cell("import jax\nimport matplotlib.pyplot as plt\nimport numpy as np\n\nimport vrr_jax as vrr\n"
                  "from vrr_jax.psf import psf_stack\nfrom vrr_jax.scenes import room\n\nkey = jax.random.key(0)"),
    new_markdown_cell("## The eye\nA preset (or `vrr.Eye.load('patient.json')`, or a Shack–Hartmann fit)."),
    new_code_cell("eye = vrr.preset('astigmatism')\nprint(eye)\nprint('refraction:', vrr.clinical.refraction(eye.zernike_um, eye.pupil_diameter_mm))"),
    new_markdown_cell("## Depth PSFs\nOne PSF per defocus, on a grid of constant angular spacing (arcmin per "
                      "pixel), in the subject's frame."),
    new_code_cell("defocus_D = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])\n"
                  "stack = psf_stack(eye, defocus_D, pixel_arcmin=1.0, method='histogram', "
                  "n_rays=100_000 if SMALL else 1_000_000, key=key, frame='subject')\n"
                  "half = stack.psfs.shape[-1] * stack.pixel_arcmin / 2  # the grid's half-width, arcmin\n"
                  "fig, axes = plt.subplots(1, len(defocus_D), figsize=(13, 2.8), constrained_layout=True)\n"
                  "for ax, psf, d in zip(axes, np.asarray(stack.psfs), defocus_D):\n"
                  "    im = ax.imshow(psf, cmap='magma', extent=[-half, half, -half, half])\n"
                  "    ax.set_title(f'{d:+.1f} D'); ax.set_xlabel('arcmin')\n"
                  "fig.colorbar(im, ax=axes, shrink=0.8, label='energy per pixel')\n"
                  "print('energy lost off the grid:', np.asarray(stack.lost_fraction).max())"),
    new_markdown_cell("## Render a scene\nThe built-in room: planes at 0.5, 1.5 and 4 m. Focus on the poster "
                      "(1.5 m). `psf_method='auto'` would pick the cheapest PSF model that meets a tolerance."),
    new_code_cell("scene = room(shape=(96, 128) if SMALL else (240, 320), fov_deg=(128 if SMALL else 320) * 3 / 60)\n"
                  "image, depth_m = scene.flatten()\n"
                  "seen, info = vrr.render_layers(image, depth_m, eye, fov_deg=scene.fov_deg, focus_m=1.5, key=key,\n"
                  "                               n_rays=50_000 if SMALL else 1_000_000)\n"
                  "print(len(info.used_layers), 'layers at', info.defocus_D.round(2), 'D')\n"
                  "fig, axes = plt.subplots(1, 2, figsize=(10, 4))\n"
                  "for ax, im, title in zip(axes, (image, seen), ('sharp', 'as this eye sees it')):\n"
                  "    ax.imshow(vrr.io.linear_to_srgb(np.clip(np.asarray(im), 0, 1))); ax.set_title(title); "
                  "ax.axis('off')"),
    new_code_cell("assert np.isfinite(np.asarray(seen)).all() and abs(float(seen.mean()) - float(image.mean())) < 0.05"),
]

LASIK = [
    new_markdown_cell("# A patient before and after LASIK\n\nThe `lasik-pre` and `lasik-post` presets: a myope "
                      "corrected by LASIK, which removes most of the defocus but adds spherical aberration and "
                      "coma. Clinical numbers, PSFs and the same eye chart through both eyes."),
    new_code_cell("SMALL = False  # the test suite sets True"),
    new_code_cell("import jax\nimport matplotlib.pyplot as plt\nimport numpy as np\n\nimport vrr_jax as vrr\n"
                  "from vrr_jax.psf import psf_stack\nfrom vrr_jax.scenes import eye_chart\n\nkey = jax.random.key(0)\n"
                  "pre, post = vrr.preset('lasik-pre'), vrr.preset('lasik-post')"),
    new_code_cell("for name, eye in (('pre', pre), ('post', post)):\n"
                  "    r = vrr.clinical.refraction(eye.zernike_um, eye.pupil_diameter_mm)\n"
                  "    print(name, r, f'HOA RMS {vrr.clinical.rms(eye.zernike_um).higher_order_um:.3f} µm')"),
    new_markdown_cell("Predicted high-contrast acuity, unaided, for a distant chart (`vrr_jax.acuity`: an ideal observer "
                      "reading a tumbling-E chart through each eye's PSF; about ±0.1–0.2 logMAR, method and checks in its "
                      "docstring)."),
    new_code_cell("from vrr_jax.metrics import image_quality\n\n"
                  "acuity = {name: image_quality(eye).logmar for name, eye in (('pre', pre), ('post', post))}\n"
                  "for name, logmar in acuity.items():\n"
                  "    print(f'{name}: logMAR {logmar:+.2f} (20/{20 * 10**logmar:.0f})')\n"
                  "assert acuity['post'] < acuity['pre'] - 0.5  # LASIK gives back most of the chart"),
    new_code_cell("stacks = {name: psf_stack(eye, [0.0], pixel_arcmin=0.5, method='histogram', key=key, frame='subject',\n"
                  "                          n_rays=100_000 if SMALL else 1_000_000, on_clip='ignore')\n"
                  "          for name, eye in (('pre', pre), ('post', post))}\n"
                  "# The two grids differ in size (each holds its eye's blur): draw both on one arcmin scale.\n"
                  "reach = max(st.psfs.shape[-1] * st.pixel_arcmin / 2 for st in stacks.values())\n"
                  "fig, axes = plt.subplots(1, 2, figsize=(9, 4), constrained_layout=True)\n"
                  "for ax, (name, st) in zip(axes, stacks.items()):\n"
                  "    half = st.psfs.shape[-1] * st.pixel_arcmin / 2\n"
                  "    im = ax.imshow(np.asarray(st.psfs[0]) ** 0.5, cmap='magma', extent=[-half, half, -half, half])\n"
                  "    ax.set_xlim(-reach, reach); ax.set_ylim(-reach, reach); ax.set_xlabel('arcmin')\n"
                  "    ax.set_title(f'{name}: a distant object (0 D, unaccommodated)')\n"
                  "    fig.colorbar(im, ax=ax, shrink=0.8, label='√(energy per pixel)')"),
    new_code_cell("chart = eye_chart(pixel_arcmin=1.0, rows=(20, 40, 80) if SMALL else (20, 30, 40, 60, 80, 100))\n"
                  "image, depth_m = chart.flatten()\nfov = chart.fov_deg\n"
                  "seen = {name: vrr.render(image, depth_m, eye, fov_deg=fov, key=key, n_rays=50_000 if SMALL else 1_000_000)\n"
                  "        for name, eye in (('pre', pre), ('post', post))}\n"
                  "fig, axes = plt.subplots(1, 3, figsize=(13, 4))\n"
                  "for ax, im, title in zip(axes, (image, seen['pre'], seen['post']), ('chart', 'before LASIK', 'after LASIK')):\n"
                  "    ax.imshow(vrr.io.linear_to_srgb(np.clip(np.asarray(im), 0, 1))); ax.set_title(title); "
                  "ax.axis('off')"),
    new_code_cell("contrast = {k: float(np.asarray(v).std()) for k, v in seen.items()}\nprint('image contrast (std):', contrast)\n"
                  "assert contrast['post'] > contrast['pre']  # the correction restores contrast"),
]

FIT = [
    new_markdown_cell("# Recovering aberrations from a photo, with a posterior\n\nA known scene (sharp image + "
                      "depth) photographed through an unknown eye: fit the Zernike coefficients by differentiating "
                      "the renderer, then sample their posterior with emcee. Depth diversity in the scene breaks "
                      "the W(x) / −W(−x) twin that a single plane cannot resolve."),
    new_code_cell("SMALL = False  # the test suite sets True"),
    new_code_cell("import jax\nimport jax.numpy as jnp\nimport matplotlib.pyplot as plt\nimport numpy as np\n\n"
                  "import vrr_jax as vrr\nfrom vrr_jax.photos import add_gaussian_noise\nfrom vrr_jax.posterior import corner_plot, sample_posterior\n"
                  "from vrr_jax.scenes import room\n\nkey = jax.random.key(0)"),
    new_markdown_cell("## A synthetic photo\nThe truth: defocus, astigmatism (n_max = 2); 1% Gaussian noise."),
    new_code_cell("scene = room(shape=(48, 64) if SMALL else (96, 128), fov_deg=(64 if SMALL else 128) * 3 / 60)\n"
                  "sharp, depth_m = scene.flatten()\ntruth = np.array([0, 0, 0, 0.1, 0.3, -0.15])\n"
                  "clean = vrr.render(sharp, depth_m, vrr.Eye(jnp.asarray(truth, jnp.float32)), fov_deg=scene.fov_deg,\n"
                  "                   focus_m=1.5, psf_method='splat', n_rays=20_000, key=key, psf_size=41)\n"
                  "observed = add_gaussian_noise(clean, 0.01, seed=0)"),
    new_markdown_cell("## Fit\nLevenberg–Marquardt through the renderer (splat PSFs), restarted from the twin. "
                      "This photo is the model's own render, so this is a *self-consistency* check and the model is "
                      "trusted everywhere (`border='keep', depth_edges='keep'`). The camera model (a fitted blur) and "
                      "the calibrated model-error factor (`uncertainty_scale` = 2.5) stay on, so the error bars are "
                      "those a real photo would get. Accuracy and coverage on photos that share no code with the "
                      "model — `../shared/data/camera-photos-v1` and `experiments/independent_camera.py` — are in "
                      "BENCHMARKS (\"Fits of photos that share no code with the model\")."),
    new_code_cell("fit = vrr.fit_image(sharp, depth_m, observed, fov_deg=scene.fov_deg, focus_m=1.5, pupil_diameter_mm=6.0,\n"
                  "                    n_max=2, key=key, psf_size=41, border='keep', depth_edges='keep',\n"
                  "                    psf_method='splat')  # self-consistency: our own splat render\n"
                  "for name, value, se, t in zip(fit.parameter_names, fit.zernike_um[3:], fit.standard_error_um, truth[3:]):\n"
                  "    print(f'{name}: {value:+.4f} ± {se:.4f} µm (truth {t:+.4f})')\nprint('ambiguous:', fit.ambiguous)"),
    new_markdown_cell("## Posterior\nemcee, proposing from the fit's Laplace approximation (Metropolis–Hastings "
                      "corrected, so the target is the exact posterior); `n_steps` is a budget: sampling stops once "
                      "the chain is 50 τ long. τ, acceptance and a corner plot."),
    new_code_cell("post = sample_posterior(fit, n_walkers=16, n_steps=300 if SMALL else 2000, key=key, progress=False)\n"
                  "print('tau', post.tau.round(1), 'acceptance', round(post.acceptance_fraction, 2), "
                  "'steps', post.n_steps, 'converged', post.converged)\n"
                  "print('68% intervals (µm):', post.interval(0.68)[:3].round(4).tolist())\n"
                  "import tempfile, pathlib\n"
                  "corner_png = pathlib.Path(tempfile.mkdtemp(prefix='vrr-notebook-')) / 'corner.png'  # not beside the notebook\n"
                  "corner_plot(post, corner_png, truths=list(truth[3:]))\n"
                  "plt.imshow(plt.imread(corner_png)); plt.axis('off')"),
    new_code_cell("assert np.abs(fit.zernike_um - truth)[3:].max() < 0.03 and not fit.ambiguous"),
]


SPOTS = [
    new_markdown_cell("# From a Shack–Hartmann image to what the patient sees\n\n"
                      "The whole chain on simulated data: a spot image of a known eye (photon and read noise) → "
                      "sub-pixel centroids → slopes → a Zernike fit (optimistix least squares) → the fitted eye's "
                      "refraction and image quality → the eye chart through the fitted and the true eye."),
    new_code_cell("SMALL = False  # the test suite sets True"),
    new_code_cell("import math\n\nimport jax\nimport matplotlib.pyplot as plt\nimport numpy as np\n\n"
                  "import vrr_jax as vrr\nfrom vrr_jax import metrics\nfrom vrr_jax.scenes import eye_chart\n"
                  "from vrr_jax.shack_hartmann import LensletArray, flat_reference, simulate_spots, slopes_from_spots\n\n"
                  "key = jax.random.key(0)\ntruth = vrr.preset('lasik-post')"),
    new_markdown_cell("## The spot image\nA 0.4 mm-pitch, 24 mm lenslet array on 10 µm pixels (the defaults), "
                      "5000 photons per spot, 3 e⁻ read noise; the flat-wavefront reference is simulated the same way."),
    new_code_cell("lenslets = LensletArray()\n"
                  "spots = np.asarray(simulate_spots(truth, lenslets, key=key, photons_per_spot=5000.0, read_noise_e=3.0))\n"
                  "reference = flat_reference(lenslets)\n"
                  "fig, ax = plt.subplots(figsize=(5, 5))\n"
                  "ax.imshow(np.sqrt(spots), cmap='gray'); ax.set_title('spots (square-root stretch)'); ax.axis('off')"),
    new_markdown_cell("## Slopes and the Zernike fit\n`slopes_from_spots` finds each spot's windowed centroid, "
                      "checks the measurement (missing spots, saturation, spot sorting) and reports it."),
    new_code_cell("meas = slopes_from_spots(spots, reference, pixel_size_um=lenslets.pixel_size_um,\n"
                  "                         lenslet_pitch_mm=lenslets.pitch_mm, focal_length_mm=lenslets.focal_length_mm,\n"
                  "                         pupil_diameter_mm=truth.pupil_diameter_mm)\n"
                  "print(meas.report())\n"
                  "fitted = meas.fit(n_max=4 if SMALL else 6, id='fitted').eye\n"
                  "n = min(15, np.asarray(fitted.zernike_um).size, np.asarray(truth.zernike_um).size)\n"
                  "error = np.asarray(fitted.zernike_um)[3:n] - np.asarray(truth.zernike_um)[3:n]\n"
                  "fig, ax = plt.subplots(figsize=(8, 3))\n"
                  "ax.bar(np.arange(3, n) - 0.2, np.asarray(truth.zernike_um)[3:n], 0.4, label='true')\n"
                  "ax.bar(np.arange(3, n) + 0.2, np.asarray(fitted.zernike_um)[3:n], 0.4, label='fitted')\n"
                  "ax.set_xlabel('OSA index j'); ax.set_ylabel('µm'); ax.legend()\n"
                  "print('RMS coefficient error (j = 3…14):', float(np.sqrt(np.mean(error ** 2))), 'µm')"),
    new_markdown_cell("## Refraction and image quality\nThe second-order refraction, the paraxial one (curvature at "
                      "the pupil centre: spherical aberration counts) and the sphere that maximises the MTF area."),
    new_code_cell("print('second-order:', fitted.refraction())\n"
                  "print('paraxial:    ', vrr.clinical.paraxial_refraction(fitted.zernike_um, fitted.pupil_diameter_mm))\n"
                  "if not SMALL:\n"
                  "    print('MTF-optimal: ', metrics.metric_refraction(fitted))\n"
                  "quality = metrics.image_quality(fitted)\nprint(quality.summary())"),
    new_markdown_cell("## What the patient sees\nA 20/40 chart row at 6 m through the fitted and the true eye."),
    new_code_cell("chart = eye_chart(pixel_arcmin=1.0, distance_m=6.0)\nimage, depth = chart.flatten()\n"
                  "if SMALL:\n    image, depth = image[:64, :96], depth[:64, :96]\n"
                  "kw = dict(fov_deg=image.shape[1] / 60, focus_m=math.inf, key=key, n_rays=50_000 if SMALL else 1_000_000,\n"
                  "          on_clip='ignore')\n"
                  "seen_fit, seen_true = (np.asarray(vrr.render(image, depth, e, **kw)) for e in (fitted, truth))\n"
                  "fig, axes = plt.subplots(1, 2, figsize=(11, 4))\n"
                  "for ax, im, title in zip(axes, (seen_fit, seen_true), ('fitted eye', 'true eye')):\n"
                  "    ax.imshow(vrr.io.linear_to_srgb(np.clip(im, 0, 1))); ax.set_title(title); ax.axis('off')"),
    new_code_cell("assert np.sqrt(np.mean(error ** 2)) < 0.01\n"
                  "assert np.abs(seen_fit - seen_true).mean() < 0.01"),
]

RGBD = [
    new_markdown_cell("# Bring your own RGB-D image\n\n"
                      "Any photo with a depth map: an sRGB PNG/TIFF and a depth file (EXR Z, `.npy` in metres, or a "
                      "16-bit PNG with a scale), or one EXR with R, G, B and Z. Here the Middlebury motorcycle that "
                      "ships with scikit-image (depth from its disparity) stands in for yours: written to disk the "
                      "way a camera pipeline would, read back, checked, rendered."),
    new_code_cell("SMALL = False  # the test suite sets True"),
    new_code_cell("import jax\nimport matplotlib.pyplot as plt\nimport numpy as np\nimport skimage.io\n"
                  "from skimage.transform import resize\n\nimport vrr_jax as vrr\nfrom vrr_jax import io\n"
                  "from vrr_jax.scenes import motorcycle\n\nkey = jax.random.key(0)\n"
                  "import pathlib, tempfile\n"
                  "work = pathlib.Path(tempfile.mkdtemp(prefix='vrr-notebook-'))  # this notebook's files: not beside it"),
    new_markdown_cell("## Your files\nAn 8-bit sRGB PNG and a 16-bit depth PNG in millimetres (scale 0.001 m per "
                      "count) — what a depth camera typically writes."),
    new_code_cell("image, depth_m, fov_deg = motorcycle(near_m=0.5)\n"
                  "if SMALL:\n    image, depth_m = resize(image, (100, 148), order=1), resize(depth_m, (100, 148), order=0)\n"
                  "io.write_png(work / 'photo.png', image)\n"
                  "skimage.io.imsave(work / 'depth_mm.png', np.round(depth_m * 1000).astype(np.uint16), check_contrast=False)\n"
                  "print(image.shape, 'depth', depth_m.min().round(2), '…', depth_m.max().round(2), 'm')"),
    new_markdown_cell("## Read and check\n`read_rgbd` decodes sRGB to linear light and checks the depth: NaN, zero "
                      "or negative depth, a size mismatch, a PNG without a scale — each is a clear error, never a "
                      "silent wrong image."),
    new_code_cell("photo, depth = io.read_rgbd(work / 'photo.png', work / 'depth_mm.png', depth_scale_m=0.001)\n"
                  "try:\n    io.read_rgbd(work / 'photo.png', work / 'depth_mm.png')\nexcept ValueError as err:\n"
                  "    print('refused:', err)\n"
                  "fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))\n"
                  "axes[0].imshow(io.linear_to_srgb(photo)); axes[0].set_title('photo (linear → sRGB)')\n"
                  "im = axes[1].imshow(depth, cmap='viridis'); axes[1].set_title('depth')\n"
                  "fig.colorbar(im, ax=axes[1], label='m')\nfor ax in axes: ax.axis('off')"),
    new_markdown_cell("## Render it\n`auto` picks the PSF method, rays and layers for a 0.5% tolerance; "
                      "`channel_wavelengths_nm` gives R, G and B their own PSFs with the eye's chromatic aberration. "
                      "The EXR keeps linear light and Z."),
    new_code_cell("eye = vrr.preset('keratoconus')\n"
                  "seen, info = vrr.render_layers(photo, depth, eye, fov_deg=fov_deg, focus_m=1.0, key=key,\n"
                  "                               psf_method='histogram', n_rays='auto', layer_spacing_D='auto',\n"
                  "                               channel_wavelengths_nm=(610, 550, 465))\n"
                  "print('; '.join(info.auto.reasons))\n"
                  "io.write_exr(work / 'seen.exr', np.asarray(seen), depth)\n"
                  "fig, ax = plt.subplots(figsize=(7, 5))\n"
                  "ax.imshow(io.linear_to_srgb(np.clip(np.asarray(seen), 0, 1))); ax.set_title('as this eye sees it, "
                  "focused at 1 m'); ax.axis('off')"),
    new_code_cell("back, z = io.read_rgbd(work / 'seen.exr')\n"
                  "assert np.allclose(back, np.asarray(seen), atol=1e-3) and np.allclose(z, depth)\n"
                  "assert info.auto.predicted_error['total'] <= 0.005"),
]

REAL_FRAMES = [
    new_markdown_cell("# Real Shack–Hartmann frames → an eye → what it sees → predicted acuity\n\n"
                      "A lab's own frames: a flat-wavefront reference, a dark frame and a measurement, here the example "
                      "frames of the open MSHWFS toolbox (127 hexagonal lenslets, 300 µm pitch, f = 18 mm, 7.4 µm "
                      "pixels, 632.8 nm; GPL-3 data read from `../shared/data/shwfs-mshwfs`, never copied). Without "
                      "them the notebook simulates a hexagonal frame and writes it to disk the same way. The lenslet "
                      "layout is read from the reference, not assumed; the orientation is the frame's own (columns "
                      "→ +x, rows → −y)."),
    new_code_cell("SMALL = False  # the test suite sets True"),
    new_code_cell("import math, pathlib, tempfile\n\nimport jax\nimport matplotlib.pyplot as plt\nimport numpy as np\n"
                  "import scipy.io\nfrom IPython.display import Image, display\n\nimport vrr_jax as vrr\n"
                  "from vrr_jax import io, metrics\nfrom vrr_jax.charts import shack_hartmann_chart\n"
                  "from vrr_jax.scenes import eye_chart\n"
                  "from vrr_jax.shack_hartmann import LensletArray, flat_reference, simulate_spots, slopes_from_spots\n\n"
                  "work = pathlib.Path(tempfile.mkdtemp(prefix='vrr-notebook-'))  # this notebook's files: not beside it\n"
                  "data = pathlib.Path(vrr.__file__).resolve().parents[2] / 'shared' / 'data' / 'shwfs-mshwfs'"),
    new_markdown_cell("## The frames\nMATLAB `.mat` (v5), `.npy` and 8/16-bit PNG/TIFF read as the counts they hold "
                      "(a sensor frame is linear: no sRGB decoding)."),
    new_code_cell("if data.is_dir():\n"
                  "    files = {k: data / f'{v}.mat' for k, v in (('spots', 'img'), ('reference', 'sh_flat'), ('dark', 'sh_flat_bg'))}\n"
                  "    geometry = dict(pixel_size_um=7.4, lenslet_pitch_mm=0.3, focal_length_mm=18.0, pupil_diameter_mm=4.0,\n"
                  "                    pupil_centre='reference', electrons_per_count=65535.0)\n"
                  "    wavelength_nm = 632.8\n"
                  "else:  # a simulated hexagonal frame, written as a lab's files would be\n"
                  "    lenslets = LensletArray(pitch_mm=0.3, focal_length_mm=18.0, pixel_size_um=7.4, sensor_pixels=540, layout='hex')\n"
                  "    eye = vrr.preset('lasik-post').with_pupil(3.6)\n"
                  "    dark = np.full((540, 540), 20.0)\n"
                  "    frames = {'spots': np.asarray(simulate_spots(eye, lenslets, key=jax.random.key(0), read_noise_e=3.0)) + dark,\n"
                  "              'reference': np.asarray(flat_reference(lenslets)) + dark, 'dark': dark}\n"
                  "    files = {k: work / f'{k}.mat' for k in frames}\n"
                  "    for k, f in files.items():\n"
                  "        scipy.io.savemat(f, {k: frames[k]})\n"
                  "    geometry = dict(pixel_size_um=7.4, lenslet_pitch_mm=0.3, focal_length_mm=18.0, pupil_diameter_mm=3.6)\n"
                  "    wavelength_nm = 550.0\n"
                  "frames = {k: io.read_sensor_image(f) for k, f in files.items()}\n"
                  "print({k: v.shape for k, v in frames.items()})"),
    new_markdown_cell("## Slopes and the fit\nDark frame subtracted, layout read from the reference, every lenslet "
                      "inside the normalisation pupil used; the centroid noise goes into the coefficients' covariance."),
    new_code_cell("meas = slopes_from_spots(frames['spots'], frames['reference'], dark_image=frames['dark'], **geometry)\n"
                  "print(meas.report())\n"
                  "fit = meas.fit(n_max=5, wavelength_nm=wavelength_nm)\n"
                  "eye = fit.eye\n"
                  "print(f'{fit.n_lenslets} lenslets, residual {fit.residual_rms_mrad:.3f} mrad '\n"
                  "      f'({fit.residual_rms_mrad * geometry[\"focal_length_mm\"]:.2f} µm of spot motion), '\n"
                  "      f'condition number {fit.condition_number:.2f}, chi2/dof {fit.reduced_chi2:.3g} against the centroid noise')\n"
                  "chart_path = shack_hartmann_chart(work / 'measurement.png', frames['spots'] - frames['dark'], meas,\n"
                  "                                  metrics.wavefront_map_um(eye), pixel_size_um=geometry['pixel_size_um'],\n"
                  "                                  focal_length_mm=geometry['focal_length_mm'])\n"
                  "display(Image(filename=str(chart_path)))"),
    new_markdown_cell("## The eye\nRefraction (second-order and paraxial) and image quality with its predicted acuity."),
    new_code_cell("print('second-order:', eye.refraction())\n"
                  "print('paraxial:    ', vrr.clinical.paraxial_refraction(eye.zernike_um, eye.pupil_diameter_mm))\n"
                  "quality = metrics.image_quality(eye)\nprint(quality.summary())"),
    new_markdown_cell("## What this eye sees\nAn eye chart row at 6 m, through the measured wavefront."),
    new_code_cell("chart = eye_chart(pixel_arcmin=1.0, distance_m=6.0)\nimage, depth = chart.flatten()\n"
                  "if SMALL:\n    image, depth = image[:64, :96], depth[:64, :96]\n"
                  "seen = np.asarray(vrr.render(image, depth, eye, fov_deg=image.shape[1] / 60, focus_m=math.inf,\n"
                  "                             key=jax.random.key(1), n_rays=50_000 if SMALL else 1_000_000, on_clip='ignore'))\n"
                  "fig, axes = plt.subplots(1, 2, figsize=(11, 4))\n"
                  "for ax, im, title in zip(axes, (np.asarray(image), seen), ('chart', quality.acuity_text())):\n"
                  "    ax.imshow(io.linear_to_srgb(np.clip(im, 0, 1))); ax.set_title(title); ax.axis('off')"),
    new_code_cell("assert meas.layout.kind == 'hex' and not meas.excluded and fit.condition_number < 10\n"
                  "assert np.isfinite(seen).all()"),
]


def main():
    for name, cells in (("01_quickstart", QUICKSTART), ("02_lasik_before_after", LASIK),
                        ("03_fit_aberrations_from_a_photo", FIT), ("04_spots_to_fit_to_render", SPOTS),
                        ("05_bring_your_own_rgbd", RGBD), ("06_real_shack_hartmann_frames", REAL_FRAMES)):
        nb = new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                                "language": "python"}})
        path = HERE / f"{name}.ipynb"
        if path.exists() and [c.source for c in nbformat.read(path, as_version=4).cells] == [c.source for c in cells]:
            continue  # unchanged: keep the file (and its cell ids) as it is
        nbformat.write(nb, path)


if __name__ == "__main__":
    main()
