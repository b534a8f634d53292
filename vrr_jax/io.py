"""Files in and out: slope tables, grey sensor images (more formats arrive with rendering).

* Slope CSV: a header row with ``x_mm,y_mm,slope_x_mrad,slope_y_mrad`` (an optional ``weight``
  column), one lenslet per row, pupil-frame coordinates (ANSI, +x examiner's right, +y up).
* Sensor images: ``.npy`` (any float), or 8/16-bit ``.png`` / ``.tif`` read as linear counts.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

__all__ = ["read_slopes_csv", "write_slopes_csv", "read_sensor_image", "write_sensor_image"]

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
