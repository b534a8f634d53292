"""Property-based fuzzing of the public entry points (hypothesis): shapes, dtypes, NaN/inf, ranges.

Every call either returns finite values of the promised shape or raises a *clear* error — one of
the user-error types, with a message — never another exception (a crash) and never NaN/inf (a
silent wrong result). ``experiments/reliability.py`` runs the same entry points with a larger
budget and tabulates the outcomes for BENCHMARKS.md.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import vrr_jax as vrr  # noqa: E402
from vrr_jax import io  # noqa: E402

CLEAR_ERRORS = (ValueError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError)
EXAMPLES = int(os.environ.get("VRR_FUZZ_EXAMPLES", "40"))
KEY = jax.random.key(0)

BAD_NUMBERS = [0.0, -1.0, math.nan, math.inf, -math.inf, 1e-12, 1e12]


def classify(call) -> tuple[str, str]:
    """``("ok" | "clear error" | "crash" | "silent wrong", detail)`` of running ``call()``."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = call()
    except CLEAR_ERRORS as err:
        text = str(err).strip()
        return ("clear error", text.splitlines()[0]) if text else ("crash", f"{type(err).__name__} without message")
    except Exception as err:  # noqa: BLE001 — what we are hunting for
        return "crash", f"{type(err).__name__}: {err}"
    arrays = [np.asarray(a) for a in (out if isinstance(out, tuple) else (out,)) if a is not None]
    if any(a.dtype.kind in "fc" and not np.all(np.isfinite(a)) for a in arrays):
        return "silent wrong", "non-finite values in the result"
    return "ok", ""


class Corrupt:
    """Half of the calls are valid; the other half corrupt exactly one argument (so every bad
    value is met on its own, and valid calls are common enough to check their results)."""

    def __init__(self, draw, names):
        self.target = draw(st.sampled_from([None] * len(names) + list(names)))
        self.draw = draw

    def __call__(self, name, good, bad):
        return self.draw(bad if self.target == name else good)


def numbers(low, high):
    return st.floats(low, high, allow_nan=False)


BAD = st.sampled_from(BAD_NUMBERS)
SHAPES = [(1, 6), (4, 4), (5, 3)]
EYES = ["aberration-free", "lasik-post", "astigmatism"]


@st.composite
def render_calls(draw):
    pick = Corrupt(draw, ["image", "dtype", "depth", "shape", "fov", "focus", "method", "layers", "pupil", "rays"])
    h, w = draw(st.sampled_from(SHAPES))
    channels = draw(st.sampled_from([None, 1, 3]))
    shape = (h, w) if channels is None else (h, w, channels)
    n = h * w * (channels or 1)
    image = np.asarray(pick("image", st.lists(numbers(0, 1), min_size=n, max_size=n),
                            st.lists(st.one_of(numbers(0, 1), BAD, st.just(-0.5)), min_size=n, max_size=n)),
                       np.float64).reshape(shape)
    dtype = pick("dtype", st.sampled_from([np.float32, np.float64]), st.sampled_from([np.uint8, np.int32, bool]))
    image = (image * 255).clip(0, 255).astype(dtype) if dtype in (np.uint8, np.int32, bool) else image.astype(dtype)
    depth = np.asarray(pick("depth", st.lists(st.one_of(numbers(0.2, 10.0), st.just(math.inf)), min_size=h * w,
                                              max_size=h * w),
                            st.lists(st.one_of(numbers(0.2, 10.0), st.sampled_from([0.0, -1.0, math.nan, -math.inf])),
                                     min_size=h * w, max_size=h * w)), np.float64).reshape(h, w)
    if pick("shape", st.just(False), st.just(True)):
        depth = depth.T if h != w else depth[:, :-1]
    eye = vrr.preset(draw(st.sampled_from(EYES)))
    kw = dict(fov_deg=pick("fov", numbers(0.5, 5.0), st.sampled_from([0.0, -3.0, 200.0, math.nan, math.inf])),
              focus_m=pick("focus", st.one_of(numbers(0.3, 5.0), st.just(math.inf)), st.sampled_from(BAD_NUMBERS[:5])),
              psf_method=pick("method", st.sampled_from(["histogram", "splat"]), st.sampled_from(["bogus", "", "wave!"])),
              max_layers=pick("layers", st.sampled_from([24, 3]), st.sampled_from([0, -1])),
              pupil_diameter_mm=pick("pupil", st.sampled_from([None, 3.0, 5.5]), st.sampled_from([0.0, -1.0, 7.0, math.nan])),
              n_rays=pick("rays", st.sampled_from([2000, 4000]), st.sampled_from([0, 5, -100])))
    return lambda: vrr.render(image, depth, eye, key=KEY, **kw)


@st.composite
def psf_calls(draw):
    pick = Corrupt(draw, ["defocus", "pixel", "method", "size", "rays", "extra"])
    eye = vrr.preset(draw(st.sampled_from(EYES)))
    method = pick("method", st.sampled_from(["histogram", "splat", "wave"]), st.sampled_from(["fft", "Histogram"]))
    defocus = pick("defocus", st.lists(numbers(-1.5, 1.5), min_size=1, max_size=3),
                   st.one_of(st.just([]), st.lists(BAD, min_size=1, max_size=2)))
    pixel = pick("pixel", numbers(1.0, 4.0), st.sampled_from([0.0, -1.0, math.nan, math.inf]))
    size = pick("size", st.sampled_from([None, 15]), st.sampled_from([2, 0, -5]))
    n_rays = pick("rays", st.sampled_from([4000, 10_000]), st.sampled_from([10, 0, -1]))
    extra = pick("extra", st.sampled_from([{}, {"frame": "subject"}, {"oversample": 2}] if method == "wave" else
                                          [{}, {"frame": "subject"}, {"sampling": "grid"}]),
                 st.sampled_from([{"oversample": 0}, {"pupil_samples": 8}, {"wavelengths_nm": [450.0, math.nan]},
                                  {"spectral_weights": [1.0, 2.0]}, {"frame": "mirror"}, {"sampling": "sobol"}]))
    return lambda: vrr.psf_stack(eye, defocus, pixel_arcmin=pixel, method=method, size=size, n_rays=n_rays,
                                 key=KEY, on_clip="ignore", **extra).psfs


@st.composite
def eye_dicts(draw):
    pick = Corrupt(draw, ["zernike", "pupil", "wavelength", "extra", "missing", "side"])
    junk = st.one_of(BAD, st.text(max_size=3), st.none(), st.booleans(), st.lists(numbers(-1, 1), max_size=2))
    data = {"zernike_um": pick("zernike", st.lists(numbers(-1, 1), min_size=1, max_size=10),
                               st.one_of(st.just([]), junk, st.lists(BAD, min_size=1, max_size=3),
                                         st.just([[0.0, 0.1], [0.2, 0.3]]))),
            "pupil_diameter_mm": pick("pupil", numbers(2.0, 8.0), junk),
            "wavelength_nm": pick("wavelength", numbers(450, 700), junk),
            "eye": pick("side", st.sampled_from(["OD", "OS", ""]), st.sampled_from(["left", "R", 3])),
            "id": draw(st.text(max_size=5))}
    if pick("extra", st.just(False), st.just(True)):
        data["colour"] = "blue"
    if pick("missing", st.just(False), st.just(True)):
        data.pop(draw(st.sampled_from(["zernike_um", "pupil_diameter_mm"])))
    return lambda: vrr.Eye.from_dict(data).zernike_um


@st.composite
def slope_fit_calls(draw):
    pick = Corrupt(draw, ["values", "count", "pupil", "n_max"])
    la = vrr.LensletArray()
    x, y = la.centres_mm()
    keep = la.fully_inside(x, y, 6.0)
    x, y = x[keep], y[keep]
    n = pick("count", st.just(x.size), st.sampled_from([0, 2]))
    x, y = x[:n], y[:n]
    sx = np.asarray(pick("values", st.lists(numbers(-5, 5), min_size=n, max_size=n),
                         st.lists(st.one_of(numbers(-5, 5), BAD), min_size=n, max_size=n)), np.float64)
    sy = np.asarray(draw(st.lists(numbers(-5, 5), min_size=n, max_size=n)), np.float64)
    pupil = pick("pupil", st.sampled_from([6.0, 6.4]), st.sampled_from([0.0, -2.0, math.nan, math.inf, 1.0]))
    n_max = pick("n_max", st.sampled_from([2, 4, 6]), st.sampled_from([0, -1, 30]))
    return lambda: vrr.fit_slopes(x, y, sx, sy, pupil_diameter_mm=pupil, n_max=n_max).eye.zernike_um


GOOD_FILES = {
    ".csv": b"x_mm,y_mm,slope_x_mrad,slope_y_mrad\n0,0,1,2\n1,0,0.5,0.1\n0,1,0.2,0.3\n",
    ".json": json.dumps({"zernike_um": [0, 0, 0, 0.1, 0.2], "pupil_diameter_mm": 6}).encode(),
    ".pop": json.dumps({"mean": [0, 0, 0, 0.1], "cov": np.eye(4).tolist(), "pupil_diameter_mm": 6}).encode(),
}


def _good_image_files() -> dict:
    """Bytes of small valid PNG / EXR (with Z) / .npy files, written by our own writers."""
    out = {}
    rgb = np.linspace(0.0, 1.0, 4 * 5 * 3).reshape(4, 5, 3)
    with tempfile.TemporaryDirectory() as tmp:
        writers = {".png": lambda p: io.write_png(p, rgb), ".exr": lambda p: io.write_exr(p, rgb, 1.0 + rgb[..., 0]),
                   ".npy": lambda p: np.save(p, 0.5 + rgb[..., 0])}
        for name, write in writers.items():
            path = Path(tmp) / f"g{name}"
            write(path)
            out[name] = path.read_bytes()
    return out


GOOD_FILES.update(_good_image_files())
BAD_FILES = [b"", b"x_mm,y_mm,slope_x_mrad,slope_y_mrad\n0,0,1,nan\n", b"x_mm,y_mm,slope_x_mrad,slope_y_mrad\n0,0,1",
             json.dumps({"mean": [0, 0], "cov": [[1, 2], [2, 1]]}).encode(), b"[1, 2]",
             json.dumps({"zernike_um": [0, "a"], "pupil_diameter_mm": 6}).encode(), b"\x93NUMPY\x01\x00garbage",
             json.dumps({"mean": [0, 0], "cov": [0.1, 0.1]}).encode()]


@st.composite
def file_reads(draw):
    """Each reader on a good file, a known-bad file, or random bytes / text."""
    reader, suffix, good = draw(st.sampled_from([
        (io.read_slopes_csv, ".csv", ".csv"), (vrr.Eye.load, ".json", ".json"),
        (io.read_population_statistics, ".json", ".pop"), (io.read_image, ".png", ".png"),
        (io.read_image, ".exr", ".exr"), (io.read_image, ".npy", ".npy"), (io.read_depth, ".npy", ".npy"),
        (io.read_depth, ".exr", ".exr")]))
    choice = draw(st.sampled_from(["good", "bad", "random"]))
    if choice == "good":
        content = GOOD_FILES[good]
    elif choice == "bad":
        content = draw(st.sampled_from(BAD_FILES))
    else:
        content = draw(st.one_of(st.binary(max_size=64), st.text(max_size=80).map(str.encode)))

    def call():
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"f{suffix}"
            path.write_bytes(content)
            out = reader(path)
            if isinstance(out, vrr.Eye):
                return out.zernike_um
            values = out.values() if isinstance(out, dict) else (out if isinstance(out, tuple) else (out,))
            return tuple(np.asarray(v, np.float64) for v in values if v is not None)

    return call


@st.composite
def config_calls(draw):
    from vrr_jax.config import load_config

    good = {"rendering.focus_m": st.one_of(numbers(0.2, 5), st.just("inf")), "rendering.max_layers": st.integers(1, 30),
            "rendering.layer_spacing_D": st.one_of(numbers(0.01, 1), st.just("auto")),
            "optics.psf_method": st.sampled_from(["histogram", "splat", "wave", "auto"]),
            "optics.n_rays": st.one_of(st.integers(16, 10**6), st.just("auto")), "optics.tolerance": numbers(1e-4, 0.1),
            "eye.preset": st.sampled_from(EYES), "scene.name": st.sampled_from(["room", "eye-chart"]),
            "scene.downsample": st.integers(1, 8), "fitting.n_max": st.integers(2, 6), "name": st.just("run-1"),
            "seed": st.integers(0, 10)}
    bad = st.one_of(BAD, st.integers(-3, 0), st.text(max_size=6), st.none(), st.booleans(),
                    st.sampled_from(["..", "/etc", "", "a/b", "bogus"]))
    pick = Corrupt(draw, list(good))
    overrides = []
    for key in draw(st.lists(st.sampled_from(list(good)), min_size=1, max_size=4, unique=True)) + \
            ([pick.target] if pick.target else []):
        value = pick(key, good[key], bad)
        overrides.append(f"{key}={json.dumps(value)}")
    return lambda: load_config({}, overrides) and None


@st.composite
def acuity_calls(draw):
    from vrr_jax.acuity import AcuitySettings, predicted_acuity

    pick = Corrupt(draw, ["psf", "pixel", "settings"])
    n = draw(st.sampled_from([9, 15]))
    sigma = draw(numbers(0.3, 6.0))
    x = np.arange(n) - n // 2
    good = np.exp(-(x[:, None] ** 2 + x[None, :] ** 2) / (2 * sigma**2))
    bad_psfs = [np.zeros((n, n)), np.full((n, n), math.nan), np.ones((n, n + 1)), np.ones(n), -good,
                np.where(x[:, None] == 0, math.inf, good)]
    psf = pick("psf", st.just(good), st.sampled_from(bad_psfs))
    pixel = pick("pixel", numbers(0.2, 3.0), st.sampled_from([0.0, -1.0, math.nan, math.inf]))
    options = pick("settings", st.just({}), st.sampled_from([{"neural_blur_arcmin": -1.0}, {"threshold_contrast": 0.0},
                                                             {"threshold_contrast": math.nan}, {"min_logmar": 2.0}]))

    def call():
        logmar = predicted_acuity(psf, pixel, AcuitySettings(**options)).logmar
        return np.float64(0.0 if logmar == math.inf else logmar)  # inf is the documented "not even the top row"

    return call


IMAGE_MODES = ["L", "LA", "RGB", "RGBA", "P", "PA", "1", "I;16", "CMYK", "YCbCr"]


@st.composite
def image_file_reads(draw):
    """An image of a random Pillow mode (opaque or not), format and size — or its bytes cut short —
    read by :func:`vrr_jax.io.read_image`: linear RGB [H, W, 3] in [0, 1], or a clear error."""
    from PIL import Image

    mode = draw(st.sampled_from(IMAGE_MODES))
    fmt = draw(st.sampled_from(["PNG", "TIFF", "JPEG"]))
    h, w = draw(st.sampled_from([(1, 1), (3, 5), (8, 4)]))
    alpha = draw(st.sampled_from([255, 255, 0, 128]))
    cut = draw(st.sampled_from([None, None, None, 10, 40]))

    def call():
        rng = np.random.default_rng(h * w)
        im = Image.fromarray(rng.integers(0, 256, (h, w, 4), dtype=np.uint8), "RGBA")
        if "A" in mode:
            im.putalpha(alpha)
        if mode == "P" or mode == "PA":
            im = im.convert("RGB").convert("P")
            if mode == "PA":
                im = im.convert("PA")
        elif mode == "I;16":
            im = Image.fromarray((rng.integers(0, 65536, (h, w))).astype(np.uint16))
        else:
            im = im.convert(mode)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"f.{fmt.lower()}"
            try:
                im.save(path, format=fmt)
            except (OSError, ValueError, KeyError):
                return None  # this format cannot hold this mode: nothing to read
            if cut:
                path.write_bytes(path.read_bytes()[:cut])
            out = io.read_image(path)
        if out.shape != (h, w, 3) or out.min() < 0 or out.max() > 1:
            return np.array([math.nan])  # the wrong shape or range: a silent wrong result
        return out

    return call


@st.composite
def settings_calls(draw):
    """Any flat setting with a good value or a bad one: huge, NumPy-typed, fractional, negative."""
    from vrr_jax.settings import FitSettings

    fields = ["n_rays", "psf_size", "pupil_samples", "oversample", "splat_supersample", "max_layers",
              "fill_downsample", "size_classes", "layer_chunk", "n_max", "max_steps", "tile_px", "refine_supersample"]
    field = draw(st.sampled_from(fields))
    value = draw(st.one_of(st.integers(-5, 10**15), st.sampled_from([1e9, 1e300, 2.5, math.nan, math.inf]),
                           st.integers(1, 40).map(np.int64), st.integers(1, 40).map(np.int32)))
    return lambda: (FitSettings().replace_flat(**{field: value}), None)[1]


def _fit_files():
    """A small saved fit (tests/test_data_races.py's synthetic one), as {name: bytes}."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_data_races import _synthetic_fit

    with tempfile.TemporaryDirectory() as tmp:
        _synthetic_fit().save(Path(tmp) / "fit.json")
        return {p.name: p.read_bytes() for p in Path(tmp).iterdir()}


@st.composite
def fit_file_loads(draw):
    """A saved fit with one JSON field replaced by junk, or its data file cut or swapped: loads
    finite and whole, or a clear error."""
    from vrr_jax.inverse import ImageFit

    fields = ["covariance", "fisher_covariance", "theta", "zernike_um", "noise_sigma", "settings", "geometry", "eye",
              "parameter_names", "data", "fit_id", None]
    field = draw(st.sampled_from(fields))
    junk = draw(st.one_of(BAD, st.none(), st.text(max_size=4), st.lists(numbers(-1, 1), max_size=3),
                          st.just([[1.0, 2.0], [2.0, 1.0]]), st.just({})))
    cut = draw(st.sampled_from([None, None, 0.5, 0.9]))

    def call():
        files = dict(FIT_FILES)
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            data = json.loads(files["fit.json"])
            if field is not None:
                data[field] = junk
            (d / "fit.json").write_text(json.dumps(data))
            raw = files["fit.data.npz"]
            (d / "fit.data.npz").write_bytes(raw[: int(len(raw) * cut)] if cut else raw)
            fit = ImageFit.load(d / "fit.json")
        return fit.theta, fit.covariance, fit.data.observed

    return call


FIT_FILES = _fit_files()

ENTRY_POINTS = {"render": render_calls(), "psf_stack": psf_calls(), "Eye.from_dict": eye_dicts(),
                "fit_slopes": slope_fit_calls(), "file readers": file_reads(), "load_config": config_calls(),
                "predicted_acuity": acuity_calls(), "image files (modes)": image_file_reads(),
                "settings (bounds)": settings_calls(), "fit files": fit_file_loads()}


@pytest.mark.parametrize("name", list(ENTRY_POINTS))
def test_entry_points_return_finite_values_or_raise_a_clear_error(name):
    seen = []

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(ENTRY_POINTS[name])
    def check(call):
        outcome, detail = classify(call)
        seen.append(outcome)
        assert outcome in ("ok", "clear error"), f"{name}: {outcome}: {detail}"

    check()
    assert seen  # the property ran
