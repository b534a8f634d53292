"""``vrr demo``: the built-in main job — render the demo scenes as each preset eye sees them.

Writes into the output folder:

* ``room_<eye>.png`` — the room scene (planes at 0.5, 1.5 and 4 m) with the eye looking at the
  poster at 1.5 m — accommodating to it as far as its far point allows
  (:func:`vrr_jax.accommodation.focus_for`: the −4.25 D myope stays relaxed, focused at 0.24 m);
  ``chart_<eye>.png`` — a tumbling-E chart at 6 m, looked at the same way, so uncorrected
  refractive error shows;
* ``contact_sheet.png`` — all of them, labelled with each eye's refraction;
* ``shack_hartmann_spots.png``, ``fitted_eye.json`` — a simulated aberrometer measurement of the
  LASIK-post eye and the eye fitted from it (the first stage of the pipeline).
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import numpy as np

from .accommodation import focus_for
from .charts import contact_sheet
from .eye import preset
from .io import write_json, write_png, write_sensor_image
from .render import render
from .settings import RenderSettings
from .scenes import eye_chart, room
from .shack_hartmann import LensletArray, flat_reference, simulate_spots, slopes_from_spots

__all__ = ["run_demo", "DEMO_EYES"]

DEMO_EYES = ("aberration-free", "astigmatism", "lasik-pre", "lasik-post", "keratoconus")


def _contact_sheet(path: Path, images: dict[tuple[str, str], np.ndarray], eyes, scenes) -> Path:
    """Scenes as rows, eyes as columns, each column titled with the eye's refraction and HOA RMS."""
    titles = []
    for name in eyes:
        r = preset(name).refraction()
        titles.append(f"{name}\n{r.sphere:+.2f}/{r.cylinder:+.2f}x{r.axis_deg:.0f}, "
                      f"HOA {preset(name).rms().higher_order_um:.2f} µm")
    return contact_sheet(path, [images[(s, e)] for s in scenes for e in eyes],
                         titles + [""] * (len(eyes) * (len(scenes) - 1)), ncols=len(eyes), row_labels=list(scenes),
                         title="vrr_jax demo: what each eye sees (6 mm pupil)", dpi=120)


def run_demo(out: Path, *, seed: int = 0, progress: bool = True) -> list[Path]:
    """Run the demo into ``out`` (created if needed) and return the files written."""
    out.mkdir(parents=True, exist_ok=True)
    key = jax.random.key(seed)
    written: list[Path] = []
    scenes = {"room": (room(), 1.5), "chart": (eye_chart(pixel_arcmin=1.0, distance_m=6.0), math.inf)}
    settings = RenderSettings().replace_flat(on_clip="ignore")  # the defaults (clipping is not this demo's topic)
    images = {}
    jobs = [(s, e) for s in scenes for e in DEMO_EYES]
    if progress:
        from tqdm.auto import tqdm

        jobs = tqdm(jobs, desc="vrr demo", unit="image")
    for scene_name, eye_name in jobs:
        scene, target_m = scenes[scene_name]
        image, depth = scene.flatten()
        eye = preset(eye_name)
        focus = focus_for(eye, target_m)  # looking at the target: a myope focuses no farther than its far point
        images[(scene_name, eye_name)] = render(image, depth, eye, fov_deg=scene.fov_deg, focus_m=focus.focus_m,
                                                key=key, settings=settings)
        written.append(write_png(out / f"{scene_name}_{eye_name}.png", images[(scene_name, eye_name)]))
    written.append(_contact_sheet(out / "contact_sheet.png", images, DEMO_EYES, tuple(scenes)))
    written.append(write_json(out / "render_settings.json", {
        "settings": settings.to_dict(), "seed": seed,
        "scenes": {name: {"fov_deg": sc.fov_deg, "focus_m": "inf" if math.isinf(f) else f}
                   for name, (sc, f) in scenes.items()}}))

    lenslets = LensletArray()
    truth = preset("lasik-post")
    spots = simulate_spots(truth, lenslets, key=key, photons_per_spot=5000.0, read_noise_e=3.0)
    ref = flat_reference(lenslets)
    written.append(write_sensor_image(out / "shack_hartmann_spots.png", spots))
    meas = slopes_from_spots(spots, ref, pixel_size_um=lenslets.pixel_size_um, lenslet_pitch_mm=lenslets.pitch_mm,
                             focal_length_mm=lenslets.focal_length_mm, pupil_diameter_mm=truth.pupil_diameter_mm)
    written.append(meas.fit(n_max=6, id="demo-fit").eye.save(out / "fitted_eye.json"))
    return written
