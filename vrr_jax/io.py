"""Files in and out: slope tables, sensor images, RGB + depth (EXR, PNG/TIFF, .npy), sRGB ↔ linear.

* Slope CSV: a header row with ``x_mm,y_mm,slope_x_mrad,slope_y_mrad`` (an optional ``weight``
  column), one lenslet per row, pupil-frame coordinates (ANSI, +x examiner's right, +y up).
* Sensor images: ``.npy`` (any float), or 8/16-bit ``.png`` / ``.tif`` read as linear counts.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

__all__ = ["read_slopes_csv", "write_slopes_csv", "read_sensor_image", "write_sensor_image", "srgb_to_linear",
           "linear_to_srgb", "read_image", "read_depth", "read_rgbd", "check_depth", "write_png", "write_exr",
           "read_population_statistics"]

SLOPE_COLUMNS = ("x_mm", "y_mm", "slope_x_mrad", "slope_y_mrad")


def read_slopes_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a slope CSV as float arrays; ``weight`` included when present."""
    path = Path(path)
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in SLOPE_COLUMNS if c not in header]
        if missing:
            raise ValueError(f"{path}: missing columns {missing}; expected header {','.join(SLOPE_COLUMNS)}[,weight]")
        rows = [{k.strip(): v for k, v in row.items()} for row in reader]
    if not rows:
        raise ValueError(f"{path}: no lenslet rows")
    cols = SLOPE_COLUMNS + (("weight",) if "weight" in header else ())
    out = {}
    for c in cols:
        try:
            out[c] = np.array([float(r[c]) for r in rows])
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}: column {c!r} has a non-numeric entry ({err})") from err
    return out


def write_slopes_csv(path: str | Path, x_mm, y_mm, slope_x_mrad, slope_y_mrad) -> Path:
    path = Path(path)
    data = np.column_stack([np.asarray(a, dtype=np.float64) for a in (x_mm, y_mm, slope_x_mrad, slope_y_mrad)])
    np.savetxt(path, data, delimiter=",", header=",".join(SLOPE_COLUMNS), comments="", fmt="%.9g")
    return path


def read_population_statistics(path: str | Path, *, pupil_diameter_mm: float | None = None):
    """``(mean [J], cov [J, J], pupil_diameter_mm or None)`` from a population statistics JSON file.

    The format of README ("Population statistics files"): OSA j from 0, µm over the file's pupil.
    Given ``pupil_diameter_mm``, a file for another pupil is refused (statistics do not rescale
    linearly: use the file for that pupil).
    """
    import json

    path = Path(path)
    data = json.loads(path.read_text())
    for key in ("mean", "cov"):
        if key not in data:
            raise ValueError(f"{path}: missing {key!r} (expected the Thibos-2002 JSON format, see README)")
    file_pupil = data.get("pupil_diameter_mm")
    if pupil_diameter_mm is not None and file_pupil is not None and abs(float(file_pupil) - pupil_diameter_mm) > 1e-6:
        raise ValueError(f"{path}: statistics are for a {file_pupil} mm pupil, not {pupil_diameter_mm} mm; "
                         f"use the file for that pupil")
    mean = np.asarray(data["mean"], dtype=np.float64)
    cov = np.asarray(data["cov"], dtype=np.float64)
    return mean, cov, None if file_pupil is None else float(file_pupil)


def read_sensor_image(path: str | Path) -> np.ndarray:
    """A grey sensor image as float64 counts (RGB files are refused: a sensor is monochrome)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.suffix.lower() == ".npy":
        img = np.load(path)
    else:
        import skimage.io

        img = skimage.io.imread(path)
    img = np.asarray(img, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel sensor image, got shape {img.shape}")
    return img


def write_sensor_image(path: str | Path, image) -> Path:
    """``.npy`` keeps floats; ``.png``/``.tif`` are scaled to the full 16-bit range."""
    path = Path(path)
    img = np.asarray(image, dtype=np.float64)
    if path.suffix.lower() == ".npy":
        np.save(path, img)
        return path
    import skimage.io

    peak = img.max() if img.max() > 0 else 1.0
    skimage.io.imsave(path, np.clip(np.round(img / peak * 65535), 0, 65535).astype(np.uint16), check_contrast=False)
    return path


# ---------------------------------------------------------------------------------------------
# Colour: images are linear light inside the pipeline
# ---------------------------------------------------------------------------------------------
def srgb_to_linear(x):
    """IEC 61966-2-1 sRGB decoding of values in [0, 1] (NumPy or JAX arrays)."""
    xp = _xp(x)
    x = xp.clip(x, 0.0, 1.0)
    return xp.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x):
    """sRGB encoding of linear values (clipped to [0, 1])."""
    xp = _xp(x)
    x = xp.clip(x, 0.0, 1.0)
    return xp.where(x <= 0.0031308, 12.92 * x, 1.055 * xp.power(x, 1 / 2.4) - 0.055)


def _xp(x):
    import jax.numpy as jnp

    return np if isinstance(x, (np.ndarray, float, int)) else jnp


# ---------------------------------------------------------------------------------------------
# Images and depth
# ---------------------------------------------------------------------------------------------
DEPTH_CHANNELS = ("Z", "ViewLayer.Depth.Z", "depth.Z", "Depth.Z", "depth", "Depth", "distance")


def _read_exr(path: Path) -> dict[str, np.ndarray]:
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {name: np.asarray(ch.pixels, dtype=np.float64) for name, ch in f.channels().items()}


def _exr_rgb(channels: dict, path: Path) -> np.ndarray:
    for names in (("R", "G", "B"), ("ViewLayer.Combined.R", "ViewLayer.Combined.G", "ViewLayer.Combined.B")):
        if all(n in channels for n in names):
            return np.stack([channels[n] for n in names], axis=-1)
    if "Y" in channels:
        return np.repeat(channels["Y"][..., None], 3, axis=-1)
    raise ValueError(f"{path}: no colour channels (looked for R,G,B; found {sorted(channels)})")


def _exr_depth(channels: dict, path: Path) -> np.ndarray:
    for name in DEPTH_CHANNELS:
        if name in channels:
            return channels[name]
    z = [n for n in channels if n.endswith(".Z")]
    if len(z) == 1:
        return channels[z[0]]
    raise ValueError(f"{path}: no depth channel (looked for {', '.join(DEPTH_CHANNELS)}; found "
                     f"{sorted(channels)}); give the depth separately (--depth)")


def check_depth(depth_m: np.ndarray, source: str = "depth") -> np.ndarray:
    """A 2-D depth map in metres: NaN and non-positive values are errors (inf is allowed)."""
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"{source}: depth must be a single channel, got shape {d.shape}")
    if np.isnan(d).any():
        raise ValueError(f"{source}: depth has {int(np.isnan(d).sum())} NaN pixels")
    if (d <= 0).any():
        raise ValueError(f"{source}: depth must be positive metres (inf allowed), min is {d.min():g}")
    return d


def read_image(path: str | Path) -> np.ndarray:
    """Linear-light RGB ``[H, W, 3]`` float64. PNG/TIFF/JPEG (8 or 16 bit) are sRGB-decoded; EXR is linear."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.suffix.lower() == ".exr":
        return _exr_rgb(_read_exr(path), path)
    if path.suffix.lower() == ".npy":
        img = np.load(path).astype(np.float64)
        return img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=-1)
    import skimage.io

    raw = skimage.io.imread(path)
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(raw.dtype)
    if scale is None:
        raise ValueError(f"{path}: unsupported pixel type {raw.dtype} (use 8/16-bit PNG/TIFF or EXR)")
    img = raw.astype(np.float64) / scale
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    return srgb_to_linear(img[..., :3])


def read_depth(path: str | Path, *, scale_m: float | None = None) -> np.ndarray:
    """Depth in metres from EXR (Z, Blender's ``ViewLayer.Depth.Z``, ...), ``.npy``, or 16-bit PNG × ``scale_m``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".exr":
        d = _exr_depth(_read_exr(path), path)
    elif suffix == ".npy":
        d = np.load(path).astype(np.float64)
    else:
        if scale_m is None:
            raise ValueError(f"{path}: an integer depth image needs scale_m (metres per count)")
        import skimage.io

        d = skimage.io.imread(path).astype(np.float64) * scale_m
    return check_depth(d, str(path))


def read_rgbd(image_path: str | Path, depth_path: str | Path | None = None, *, depth_scale_m: float | None = None):
    """Image and depth: from one EXR with R, G, B + Z, or an image plus a separate depth file."""
    image_path = Path(image_path)
    if depth_path is None:
        if image_path.suffix.lower() != ".exr":
            raise ValueError(f"{image_path}: only EXR files carry depth; give the depth separately (--depth)")
        channels = _read_exr(image_path)
        image, depth = _exr_rgb(channels, image_path), check_depth(_exr_depth(channels, image_path), str(image_path))
    else:
        image, depth = read_image(image_path), read_depth(depth_path, scale_m=depth_scale_m)
    if image.shape[:2] != depth.shape:
        raise ValueError(f"image {image.shape[:2]} and depth {depth.shape} differ in size")
    return image, depth


def write_png(path: str | Path, linear_image, *, bits: int = 8) -> Path:
    """sRGB-encode a linear image and write it: 8-bit PNG, or 8/16-bit TIFF (``.tif``/``.tiff``)."""
    path = Path(path)
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    tiff = path.suffix.lower() in (".tif", ".tiff")
    if bits == 16 and not tiff:
        raise ValueError("16-bit output needs a .tif/.tiff path (Pillow writes only 8-bit RGB PNG)")
    img = linear_to_srgb(np.asarray(linear_image, dtype=np.float64))
    top = 255 if bits == 8 else 65535
    out = np.round(img * top).astype(np.uint8 if bits == 8 else np.uint16)
    if tiff:
        import tifffile

        tifffile.imwrite(path, out)
    else:
        import skimage.io

        skimage.io.imsave(path, out, check_contrast=False)
    return path


def write_exr(path: str | Path, linear_image, depth_m=None) -> Path:
    """Write linear RGB (float32) and optionally ``Z`` depth in metres to an OpenEXR file."""
    import OpenEXR

    path = Path(path)
    img = np.asarray(linear_image, dtype=np.float32)
    channels = {"R": img[..., 0].copy(), "G": img[..., 1].copy(), "B": img[..., 2].copy()}
    if depth_m is not None:
        d = np.asarray(depth_m, dtype=np.float32)
        if d.shape != img.shape[:2]:
            raise ValueError(f"depth {d.shape} and image {img.shape[:2]} differ in size")
        channels["Z"] = d.copy()
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))
    return path
