"""auto mode: the method follows diffraction, flat scenes get one layer, the predicted error is honest."""

import jax
import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax.auto import choose_settings
from vrr_jax.render import render_layers
from vrr_jax.scenes import room

KEY = jax.random.key(0)


def test_wave_optics_only_where_diffraction_matters():
    image, _ = room(shape=(96, 128)).flatten()
    depth = np.full((96, 128), 2.0)
    eye = vrr.preset("lasik-post")
    coarse = choose_settings(eye, depth, fov_deg=128 * 3 / 60, width_px=128, focus_m=2.0, image=image, tolerance=0.01)
    assert coarse.psf_method == "histogram" and coarse.n_layers == 1  # 3' pixels: the Airy disc is ≪ a pixel
    assert coarse.predicted_error["diffraction"] < 0.01 / np.sqrt(3)
    fine = choose_settings(vrr.preset("aberration-free").with_pupil(3.0), depth, fov_deg=128 * 0.25 / 60,
                           width_px=128, focus_m=2.0, image=image, tolerance=0.01)
    assert fine.psf_method == "wave" and fine.n_rays is None  # 0.25' pixels, 3 mm: the Airy disc spans pixels
    assert choose_settings(eye, depth, fov_deg=128 * 3 / 60, width_px=128, focus_m=2.0, image=image, tolerance=0.01,
                           differentiable=True).psf_method == "splat"
    # Without the image only the bound C·TV is known: conservative, it asks for wave optics here.
    assert choose_settings(eye, depth, fov_deg=128 * 3 / 60, width_px=128, focus_m=2.0).psf_method == "wave"
    with pytest.raises(ValueError, match="tolerance"):
        choose_settings(eye, depth, fov_deg=1.0, width_px=128, tolerance=0.0)


def test_tighter_tolerance_costs_more_and_the_prediction_bounds_the_error():
    s = room(shape=(96, 128), fov_deg=128 * 2.0 / 60)
    image, depth = s.flatten()
    eye = vrr.preset("lasik-post")
    # The uniform layer grid (a stack of planes would get exact layers: no layering error to trade).
    kw = dict(fov_deg=s.fov_deg, focus_m=1.5, key=KEY, on_clip="ignore", noise_tolerance=1.0, max_layers=96,
              exact_depths=False)
    reference = np.asarray(render_layers(image, depth, eye, n_rays=2_000_000, layer_spacing_D=0.012, **kw)[0])
    common = dict(fov_deg=s.fov_deg, width_px=128, focus_m=1.5, image=image, psf_method="histogram")
    loose = choose_settings(eye, depth, tolerance=0.02, exact_depths=False, **common)
    tight = choose_settings(eye, depth, tolerance=0.004, exact_depths=False, **common)
    exact = choose_settings(eye, depth, tolerance=0.004, **common)
    assert exact.n_layers == 3 and exact.predicted_error["layers"] == 0.0
    # the cheapest settings meeting each tolerance: a tighter one never costs less
    assert tight.predicted_seconds >= loose.predicted_seconds and tight.n_rays >= loose.n_rays
    assert tight.predicted_error["total"] <= 0.004 and loose.predicted_error["total"] <= 0.02
    out, info = render_layers(image, depth, eye, psf_method="histogram", n_rays="auto", layer_spacing_D="auto",
                              tolerance=0.004, **kw)
    error = float(np.sqrt(np.mean((np.asarray(out) - reference) ** 2)) / (image.max() - image.min()))
    assert info.auto.n_rays == tight.n_rays and error <= 0.004


def test_too_few_layers_warn():
    s = room(shape=(48, 64), fov_deg=64 * 2.0 / 60)
    image, _ = s.flatten()
    slanted = np.broadcast_to(np.linspace(0.4, 6.0, 64)[None, :], (48, 64)).copy()
    with pytest.warns(UserWarning, match="max_layers=2 widens the layer spacing"):
        render_layers(image, slanted, vrr.preset("lasik-post"), fov_deg=s.fov_deg, focus_m=6.0, max_layers=2,
                      n_rays=10_000, key=KEY, on_clip="ignore")


def test_auto_spends_the_budget_where_it_is_cheapest():
    """Rays are cheap (10⁴ stratified rays: 1.6e-4 of the contrast, ~0.1 ms a layer) and layers are
    not, so the cost model gives the rays what they need and the layers the rest of the tolerance —
    fewer layers than an equal three-way split of the budget. With layer crops a ramp's layer costs
    its stripe (without, a frame), so where the cost is flat auto buys finer layers with crops."""
    h, w = 360, 640
    ramp = np.broadcast_to(1.0 / np.linspace(0.2, 2.5, w)[None, :], (h, w)).copy()
    image = np.random.default_rng(0).uniform(0.0, 1.0, (h, w, 3))
    eye = vrr.preset("lasik-post")

    def choose(tolerance, **change):
        return choose_settings(eye, ramp, fov_deg=w * 2.0 / 60, width_px=w, focus_m=1.5, image=image,
                               psf_method="histogram", exact_depths=False, tolerance=tolerance, max_layers=64,
                               **change)

    tight = choose(0.0005)
    thirds = choose(0.0005, n_rays=tight.n_rays)  # rays given: the budget is split in equal thirds
    assert any(r.startswith("split:") for r in tight.reasons) and not any(r.startswith("split:") for r in thirds.reasons)
    assert tight.n_layers < thirds.n_layers
    assert thirds.predicted_error["total"] < tight.predicted_error["total"] <= 0.0005
    cropped, whole = choose(0.005), choose(0.005, crop_layers=False)
    assert cropped.n_layers > whole.n_layers
    assert whole.predicted_seconds > 2 * cropped.predicted_seconds
    assert max(cropped.predicted_error["total"], whole.predicted_error["total"]) <= 0.005
