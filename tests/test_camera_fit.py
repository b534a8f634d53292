"""A fit of a photo that shares no code with the model: experiments/independent_camera.py renders a
scene 4× finer than the sensor per pupil ray with exact occlusion, adds the Airy core, integrates
over pixels, blurs by a camera (σ = 0.3 px, unknown to the fit) and adds noise. The fit's camera
model (the blur as a nuisance) and its error bars must hold."""

import sys
import warnings
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import independent_camera as ic  # noqa: E402

from vrr_jax.inverse import ImageFitter  # noqa: E402

N, MARGIN, PUPIL, PIXEL_ARCMIN = 48, 12, 5.0, 3.75


def test_a_small_supersampled_camera_photo_is_recovered_within_3_sigma(tmp_path):
    scene, focus = ic.make_scene("frame", N, MARGIN, seed=1)
    truth = np.zeros(15)
    truth[4], truth[5], truth[7], truth[12] = 0.12, -0.09, 0.05, 0.07
    fine = ic.render_eye_image(scene, truth, focus_m=focus, pupil_diameter_mm=PUPIL, pixel_arcmin=PIXEL_ARCMIN,
                               n_rays=400)
    photo = ic.take_photo(fine, scene, N, pupil_diameter_mm=PUPIL, camera_sigma_px=0.3, seed=0)
    assert photo.observed.shape == (N, N, 3) and photo.sharp_wide.shape == (N + 2 * MARGIN, N + 2 * MARGIN, 3)
    fitter = ImageFitter(photo.sharp_wide, photo.depth_wide_m, fov_deg=(N + 2 * MARGIN) * PIXEL_ARCMIN / 60,
                         focus_m=focus, pupil_diameter_mm=PUPIL, n_max=4, key=jax.random.key(0), observed_shape=(N, N))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fitter.fit(photo.observed)
    err = fit.zernike_um[3:] - truth[3:]
    assert np.all(np.abs(err) < 3 * fit.standard_error_um), (err, fit.standard_error_um)  # measured: max 2.6 σ
    assert np.sqrt(np.mean(err**2)) < 0.04  # measured: 0.019–0.023 µm over three noise seeds
    # The camera's blur is found (the fit's pixel convention adds up to a pixel box, 1/12 px², to it).
    assert 0.2 < fit.camera_blur_px < 0.5 and "model discrepancy" in fit.uncertainty
    # Heavy-tailed intervals (vrr_jax.error_model): the 95% one is inside the truth's reach, the 68% one
    # narrower than ±1 σ; the fit file carries them and their family, and they read back.
    lo, hi = fit.interval(0.95).T
    assert fit.tail_dof == fitter.settings.uncertainty_tail_dof and "Student-t" in fit.uncertainty
    assert np.all((hi - lo) / 2 < 2.5 * fit.standard_error_um) and np.all((hi - lo) / 2 > 1.9 * fit.standard_error_um)
    assert np.all(np.diff(fit.interval(0.68), axis=1)[:, 0] < 2 * fit.standard_error_um)
    import json

    from vrr_jax.inverse import ImageFit

    path = fit.save(tmp_path / "fit.json")
    saved = json.loads(path.read_text())
    assert saved["error_distribution"] == {"family": "student-t", "dof": fit.tail_dof}
    np.testing.assert_allclose(saved["interval_95_um"], fit.interval(0.95))
    back = ImageFit.load(path)
    assert back.tail_dof == fit.tail_dof and np.allclose(back.interval(0.68), fit.interval(0.68))
