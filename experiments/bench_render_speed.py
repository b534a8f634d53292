"""Rendering speed: 1280×720 RGB, 11 layers — vrr_jax.render against NumPy/SciPy layered
implementations (``scipy.signal.fftconvolve`` per layer and channel: the same algorithm, and the plain
hard-layer one) timed in the same run, with and without layer crops (:mod:`vrr_jax.crops`), on two
scenes: a left-to-right depth ramp over 2 D (each layer a stripe) and the Middlebury motorcycle
(layers scattered over the frame); peak memory; a 4K frame; and a 1920×1080, 33-layer frame,
forward and forward + gradient in the Zernike coefficients (splat PSFs, compiled once); with
``--only-blur``, direct summation against the FFT blur for small PSF grids, alone and inside the
renderer (``results/blur_crossover_<platform>.json``).

Runs unchanged on whatever device JAX sees (the CPU, or a GPU: ``machine()`` names it; the SciPy
baseline always runs on the CPU). Writes ``results/render_speed.{json,md}`` (``--only-1080p``:
``results/render_speed_1080p_<platform>.json``). Run: ``.venv/bin/python experiments/bench_render_speed.py``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import jax
import numpy as np
from scipy.signal import fftconvolve
from skimage.transform import resize

import vrr_jax as vrr
from vrr_jax.render import layer_crops, plan_render, render_layers
from vrr_jax.settings import RenderSettings
from vrr_jax.scenes import motorcycle

from common import RESULTS, machine

FOV_DEG = 60.0
FOCUS_M = 0.6


def scene_720p():
    image, depth, _ = motorcycle(near_m=0.5)
    return resize(image, (720, 1280), order=1), resize(depth, (720, 1280), order=0)


def ramp_720p():
    """The motorcycle's texture on a left-to-right depth ramp from optical infinity to 0.5 m (0 → 2 D):
    with ``layer_spacing_D=0.2``, 11 layers, each a vertical stripe."""
    image, _ = scene_720p()
    depth = np.broadcast_to(1.0 / np.linspace(1e-6, 2.0, 1280)[None, :], (720, 1280)).copy()
    return image, depth


def numpy_pull_push(color, alpha, levels):
    """NumPy port of vrr_jax.layers.pull_push_fill (same algorithm)."""
    cs, as_ = [color], [alpha]
    for _ in range(levels):
        c, a = cs[-1], as_[-1]
        h, w = a.shape
        c = np.pad(c, ((0, h % 2), (0, w % 2), (0, 0)))
        a = np.pad(a, ((0, h % 2), (0, w % 2)))
        c = c.reshape(c.shape[0] // 2, 2, c.shape[1] // 2, 2, -1).sum(axis=(1, 3))
        a = a.reshape(a.shape[0] // 2, 2, a.shape[1] // 2, 2).sum(axis=(1, 3))
        scale = np.where(a > 1, 1 / np.where(a > 0, a, 1), 1)
        cs.append(c * scale[..., None])
        as_.append(a * scale)
    c, a = cs[-1], as_[-1]
    for lvl in range(levels - 1, -1, -1):
        coarse = c / np.where(a > 0, a, 1)[..., None]
        fine_c, fine_a = cs[lvl], as_[lvl]
        up_c = np.repeat(np.repeat(coarse, 2, 0), 2, 1)[: fine_a.shape[0], : fine_a.shape[1]]
        up_a = np.repeat(np.repeat(np.minimum(a, 1), 2, 0), 2, 1)[: fine_a.shape[0], : fine_a.shape[1]]
        missing = np.clip(1 - fine_a, 0, 1)
        c = fine_c + missing[..., None] * up_c * up_a[..., None]
        a = fine_a + missing * up_a
    return c / np.where(a > 0, a, 1)[..., None]


def scipy_render(image, depth, psfs, layer_vergence, gaps):
    """The same soft layers + normalized compositing + pull-push fill, with SciPy FFT convolutions of
    the whole frame. Like vrr_jax it fills once, before the second layer (after that fill the
    accumulated alpha is 1 and further fills add nothing: vrr_jax.render's docstring, tested)."""
    vergence = 1.0 / depth
    levels = max(1, int(np.ceil(np.log2(max(2.0, psfs.shape[-1])))) + 1)
    acc_c = np.zeros_like(image)
    acc_a = np.zeros(depth.shape)
    for k, (v_k, psf, (below, above)) in enumerate(zip(layer_vergence, psfs, gaps)):
        alpha = np.where(vergence <= v_k, np.clip(1 - (v_k - vergence) / below, 0, 1),
                         np.clip(1 - (vergence - v_k) / above, 0, 1))
        cumulative = np.clip(1 - (vergence - v_k) / above, 0, 1)
        if k == 1:
            guess = numpy_pull_push(acc_c, acc_a, levels)
            hole = 1 - acc_a
            acc_c = acc_c + hole[..., None] * guess
            acc_a = acc_a + hole
        blur = lambda x: fftconvolve(x, psf, mode="same")  # noqa: E731
        s = blur(cumulative)
        inv = np.where(s > 1e-6, 1 / np.where(s > 1e-6, s, 1), 0)
        color = np.stack([blur(alpha * image[..., ch]) for ch in range(3)], axis=-1) * inv[..., None]
        a = np.clip(blur(alpha) * inv, 0, 1)
        acc_c = np.maximum(color, 0) + (1 - a)[..., None] * acc_c
        acc_a = a + (1 - a) * acc_a
    return acc_c


def scipy_plain(image, depth, psfs, layer_vergence, gaps):
    """The plain layered baseline: hard layers, ``fftconvolve`` per layer and channel, over-compositing."""
    vergence = 1.0 / depth
    acc = np.zeros_like(image)
    for v_k, psf, (below, above) in zip(layer_vergence, psfs, gaps):
        alpha = ((vergence >= v_k - 0.5 * below) & (vergence < v_k + 0.5 * above)).astype(float)
        a = np.clip(fftconvolve(alpha, psf, mode="same"), 0, 1)
        color = np.stack([fftconvolve(alpha * image[..., ch], psf, mode="same") for ch in range(3)], axis=-1)
        acc = np.maximum(color, 0) + (1 - a)[..., None] * acc
    return acc


def _fft_floor(n_layers, shape, psf_size):
    import jax.numpy as jnp

    from vrr_jax.render import fast_fft_size

    h, w = shape
    s = (fast_fft_size(h + psf_size // 2), fast_fft_size(w + psf_size // 2))
    x = jnp.ones((n_layers * 5, h, w), jnp.float32)
    return jax.jit(lambda x: jnp.fft.irfft2(jnp.fft.rfft2(x, s=s), s=s)[..., :h, :w])(x)


def direct_blur(stack, psfs):
    """``stack`` [n, ch, h, w] convolved with ``psfs`` [n, s, s] (centred), zero outside the window, by
    direct summation: ``out[y, x] = Σ_ab psf[a, b] · in[y + s//2 − a, x + s//2 − b]`` as s² shifted
    multiply-adds (the alternative to ``vrr_jax.render._fft_blur`` measured here, not adopted)."""
    import jax.numpy as jnp

    size = psfs.shape[-1]
    pad = size // 2
    h, w = stack.shape[-2:]
    padded = jnp.pad(stack, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
    out = jnp.zeros_like(stack)
    for a in range(size):
        for b in range(size):
            out = out + psfs[:, a, b][:, None, None, None] * padded[:, :, 2 * pad - a:2 * pad - a + h,
                                                                     2 * pad - b:2 * pad - b + w]
    return out


def blur_crossover(sizes=(3, 5, 7, 9, 11, 13, 15), shape=(720, 1280), n_layers=11, channels=5) -> dict:
    """Direct summation against the renderer's FFT blur, for small PSF grids: (1) alone — seconds to
    blur ``n_layers × channels`` whole-frame windows, each compiled once; (2) inside the renderer —
    the 720p ramp with an 11-pixel PSF grid, ``vrr_jax.render._fft_blur`` swapped for
    :func:`direct_blur` (first call with compilation, then best of 3)."""
    import importlib

    import jax.numpy as jnp

    from vrr_jax.crops import fft_shape

    render_module = importlib.import_module("vrr_jax.render")
    h, w = shape
    out = {"alone": {}}
    for size in sizes:
        fh, fw = fft_shape(h, w, size)
        window = jnp.ones((n_layers, channels, h, w), jnp.float32)
        buffer = jnp.pad(window, ((0, 0), (0, 0), (0, fh - h), (0, fw - w)))
        psfs = jnp.full((n_layers, size, size), 1.0 / size**2, jnp.float32)
        fft = jax.jit(lambda b, p: render_module._fft_blur(b, p, (h, w)))
        row = {"fft s": best_of(lambda: fft(buffer, psfs), 5), "direct s": best_of(lambda: jax.jit(direct_blur)(window, psfs), 5)}
        pixels = n_layers * channels * h * w
        row.update({k.replace(" s", " ns/px"): v / pixels * 1e9 for k, v in list(row.items())})
        out["alone"][size] = row
        print("blur", size, row)
    image, depth = ramp_720p()
    eye = vrr.preset("lasik-post")
    settings = RenderSettings(layer_spacing_D=0.2, exact_depths=False).replace_flat(on_clip="ignore", psf_size=11)
    fn = lambda: render_layers(image, depth, eye, fov_deg=FOV_DEG, focus_m=FOCUS_M, settings=settings)[0]  # noqa: E731
    fft_blur = render_module._fft_blur
    for name, blur in (("fft", fft_blur), ("direct", lambda buf, p, hw: direct_blur(buf[..., :hw[0], :hw[1]], p))):
        render_module._fft_blur = blur
        try:
            jax.clear_caches()
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            out[f"in the renderer, 720p ramp, 11 px PSFs: {name} first call s"] = time.perf_counter() - t0
            out[f"in the renderer, 720p ramp, 11 px PSFs: {name} s"] = best_of(fn)
        finally:
            render_module._fft_blur = fft_blur
    print(out)
    return out


def best_of(fn, repeats=3, times=None):
    """The fastest of ``repeats`` calls of ``fn`` after a warm-up call (the wall times appended to ``times``)."""
    fn()
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        elapsed = time.perf_counter() - t
        best = min(best, elapsed)
        if times is not None:
            times.append(elapsed)
    return best


def peak_rss_4k() -> float:
    """Peak resident memory (MB) of a fresh process rendering a 3840×2160 frame with the default chunks."""
    code = (
        "import resource, jax, numpy as np, vrr_jax as vrr\n"
        "from skimage.transform import resize\n"
        "from vrr_jax.scenes import motorcycle\n"
        "img, d, _ = motorcycle()\n"
        "img = resize(img, (2160, 3840), order=1); d = resize(d, (2160, 3840), order=0)\n"
        "out = vrr.render(img, d, vrr.preset('lasik-post'), fov_deg=60.0, focus_m=0.6, max_layers=11, on_clip='ignore')\n"
        "jax.block_until_ready(out)\n"
        # VmHWM: this process's own peak (ru_maxrss would carry the parent's peak across exec on Linux)
        "print([int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmHWM')][0] / 1024)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def case_1080p_33_layers() -> dict:
    """1920×1080 RGB, 33 layers over the motorcycle's depth, splat PSFs on a fixed 41-pixel grid:
    forward and forward + gradient (w.r.t. 12 Zernike coefficients, n ≤ 4) through the planned
    render, each jit-compiled once and timed best-of-3 after the compile."""
    import jax.numpy as jnp

    from vrr_jax.layers import vergence_D
    from vrr_jax.render import plan_render, render_planned
    from vrr_jax.settings import RenderSettings

    image, depth, _ = motorcycle(near_m=0.5)
    image, depth = resize(image, (1080, 1920), order=1), resize(depth, (1080, 1920), order=0)
    eye = vrr.preset("lasik-post")
    v = vergence_D(depth)
    spacing = float(v.max() - v.min()) / 32.0  # 33 layers over the scene's vergence range
    settings = RenderSettings(max_layers=33, layer_spacing_D=spacing, exact_depths=False).replace_flat(
        psf_method="splat", n_rays=20_000, psf_size=41, on_clip="ignore")
    setup = plan_render(depth, fov_deg=FOV_DEG, width_px=1920, pupil_diameter_mm=eye.pupil_diameter_mm,
                        focus_m=FOCUS_M, settings=settings)
    scene = (jnp.asarray(image, jnp.float32), jnp.asarray(v, jnp.float32))
    z0 = jnp.asarray(eye.zernike_um[:15], jnp.float32)
    base = vrr.Eye(z0, eye.pupil_diameter_mm)

    def forward(z, scene):
        return render_planned(scene[0], scene[1], base.with_zernike(z), setup, settings=settings,
                              key=jax.random.key(0))[0]

    fwd = jax.jit(forward)
    loss_grad = jax.jit(jax.value_and_grad(lambda z, scene: jnp.mean(forward(z, scene) ** 2)))
    t0 = time.perf_counter()
    jax.block_until_ready(fwd(z0, scene))
    compile_fwd = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(loss_grad(z0, scene))
    compile_grad = time.perf_counter() - t0
    return {"machine": machine(), "device": str(jax.devices()[0]), "frame": "1920x1080 RGB, motorcycle",
            "layers": int(len(setup.used_layers)), "psf": "splat, 20000 rays, 41 px",
            "forward s": best_of(lambda: fwd(z0, scene)),
            "forward + gradient s": best_of(lambda: loss_grad(z0, scene)),
            "first forward (with compilation) s": compile_fwd,
            "first forward + gradient (with compilation) s": compile_grad}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only-1080p", action="store_true", help="only the 1920x1080, 33-layer case")
    parser.add_argument("--only-blur", action="store_true", help="only the FFT / direct-summation crossover")
    args = parser.parse_args()
    if args.only_blur:
        crossover = blur_crossover()
        (RESULTS / f"blur_crossover_{jax.devices()[0].platform}.json").write_text(json.dumps(
            {"machine": machine(), "device": str(jax.devices()[0]), "blur 11 layers x 5 channels, 1280x720": crossover},
            indent=2))
        return
    if args.only_1080p:
        big = case_1080p_33_layers()
        print(json.dumps(big, indent=2))
        (RESULTS / f"render_speed_1080p_{jax.devices()[0].platform}.json").write_text(json.dumps(big, indent=2))
        return
    eye = vrr.preset("lasik-post")
    results = {"machine": machine(), "frame": "1280x720 RGB, focus 0.6 m, lasik-post eye, histogram PSFs (1e6 rays)"}
    scenes = {"ramp": (ramp_720p(), {"layer_spacing_D": 0.2, "exact_depths": False}),
              "motorcycle": (scene_720p(), {"max_layers": 11})}
    variants = {"all occlusion fixes": {}, "all fixes, whole-frame layers (no crops)": {"crop_layers": False},
                "no hidden fill": {"fill_hidden": False},
                "naive (no fixes)": {"fill_hidden": False, "normalize": False, "soft_layers": False}}
    for scene, ((image, depth), layer_options) in scenes.items():
        base = RenderSettings(**layer_options).replace_flat(on_clip="ignore")
        for name, options in variants.items():
            fn = lambda: render_layers(image, depth, eye, fov_deg=FOV_DEG, focus_m=FOCUS_M,  # noqa: E731
                                       settings=base.replace(**options))[0]
            if name == "all occlusion fixes":  # the headline: best and median of 9 (this machine scatters ±15%)
                times = []
                results[f"{scene}: vrr_jax {name} s"] = best_of(fn, 9, times)
                results[f"{scene}: vrr_jax {name}, median of 9 s"] = float(np.median(times))
            else:
                results[f"{scene}: vrr_jax {name} s"] = best_of(fn)
            print(scene, name, results[f"{scene}: vrr_jax {name} s"])
        out, info = render_layers(image, depth, eye, fov_deg=FOV_DEG, focus_m=FOCUS_M, settings=base)
        crops = layer_crops(plan_render(depth, fov_deg=FOV_DEG, width_px=1280, pupil_diameter_mm=eye.pupil_diameter_mm,
                                        focus_m=FOCUS_M, settings=base), int(info.psfs.psfs.shape[-1]), base)
        results[f"{scene}: layers"] = int(len(info.used_layers))
        results[f"{scene}: psf_size"] = int(info.psfs.psfs.shape[-1])
        results[f"{scene}: layer windows / frame area (FFT work; 11 without crops)"] = crops.area_fraction((720, 1280))
        psfs = np.asarray(info.psfs.psfs, dtype=np.float64)
        layer_v = info.plan.vergence_D[info.used_layers]
        below, above = info.plan.gaps_D()
        gaps = np.stack([below, above], -1)[info.used_layers]
        t0 = time.perf_counter()
        scipy_out = scipy_render(image, depth, psfs, layer_v, gaps)
        results[f"{scene}: scipy same algorithm s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        scipy_plain(image, depth, psfs, layer_v, gaps)
        results[f"{scene}: scipy plain hard layers s"] = time.perf_counter() - t0
        exact = np.asarray(render_layers(image, depth, eye, fov_deg=FOV_DEG, focus_m=FOCUS_M,
                                         settings=base.replace(fill_downsample=1))[0])
        results[f"{scene}: max |scipy - vrr_jax (fill at full resolution)| (same-algorithm check)"] = float(
            np.abs(scipy_out - exact)[40:-40, 40:-40].max())
        fixes = results[f"{scene}: vrr_jax all occlusion fixes s"]
        results[f"{scene}: speed-up vs scipy same algorithm"] = results[f"{scene}: scipy same algorithm s"] / fixes
        results[f"{scene}: speed-up vs scipy plain hard layers"] = results[f"{scene}: scipy plain hard layers s"] / fixes
    image, depth = scenes["motorcycle"][0]
    psfs = np.asarray(info.psfs.psfs)
    t_fft = best_of(lambda: _fft_floor(11, image.shape[:2], psfs.shape[-1]))
    results["FFT floor: 11 layers x 5 channels forward+inverse rfft2 s"] = t_fft
    results["peak RSS this process MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    results["4K (3840x2160), default layer chunks: peak RSS MB (own process)"] = peak_rss_4k()
    print(json.dumps(results, indent=2))
    (RESULTS / "render_speed.json").write_text(json.dumps(results, indent=2))
    rows = "\n".join(f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in results.items())
    (RESULTS / "render_speed.md").write_text(f"| quantity | value |\n|---|---|\n{rows}\n")
    chart(results, list(scenes), list(variants))


def chart(results, scenes, variants):
    """Wall time per method and scene (log scale), SciPy baselines beside vrr_jax's variants."""
    from vrr_jax.charts import new_figure, save_figure

    labels = [f"vrr_jax {v}" for v in variants] + ["scipy same algorithm", "scipy plain hard layers"]
    fig, ax = new_figure(figsize=(8, 4.2), constrained_layout=True)
    width = 0.8 / len(scenes)
    for i, scene in enumerate(scenes):
        times = [results[f"{scene}: {label} s"] for label in labels]
        ax.barh(np.arange(len(labels)) + i * width, times, height=width, label=f"{scene} "
                f"({results[f'{scene}: layers']} layers)")
    ax.set_yticks(np.arange(len(labels)) + 0.4 - width / 2, labels, fontsize=8)
    ax.set_xscale("log")
    ax.axvline(0.25, color="k", ls="--", lw=0.8, label="target 0.25 s")
    ax.set_xlabel("seconds per 1280x720 frame (2 CPU cores)")
    ax.legend(fontsize=8)
    save_figure(fig, RESULTS / "render_speed.png")


if __name__ == "__main__":
    main()
