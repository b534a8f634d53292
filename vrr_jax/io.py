"""Files in and out: slope tables, sensor images, RGB + depth (EXR, PNG/TIFF, .npy), sRGB ↔ linear.

* Slope CSV: a header row with ``x_mm,y_mm,slope_x_mrad,slope_y_mrad`` (an optional ``weight``
  column), one lenslet per row, pupil-frame coordinates (ANSI, +x examiner's right, +y up).
* Sensor images: ``.npy`` (any float), or 8/16-bit ``.png`` / ``.tif`` read as linear counts.
"""

from __future__ import annotations

import contextlib
import csv
import glob
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np

from .safe_files import pid_alive
from .units import MAX_LINEAR_VALUE

__all__ = ["read_array", "read_slopes_csv", "write_slopes_csv", "read_sensor_image", "write_sensor_image", "srgb_to_linear",
           "linear_to_srgb", "read_image", "read_depth", "read_rgbd", "check_depth", "write_png", "write_exr",
           "read_population_statistics", "check_covariance", "read_weights", "atomic_output", "write_text",
           "write_json", "image_shape", "MAX_IMAGE_PIXELS", "read_zernike_table", "write_zernike_table",
           "check_linear_image", "split_mat_variable"]

SLOPE_COLUMNS = ("x_mm", "y_mm", "slope_x_mrad", "slope_y_mrad")


# ---------------------------------------------------------------------------------------------
# Writing safely: every writer goes through a temporary sibling and os.replace
# ---------------------------------------------------------------------------------------------
@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so writers that dispatch on it work);
    on success it is ``os.replace``d onto ``path``, on any failure removed.

    A reader never sees a half-written file, and an existing ``path`` is only replaced by a
    complete one. The folder must exist (checked here, with a message naming it).
    """
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"{path}: folder {str(folder) or '.'!r} does not exist")
    _remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.{os.getpid()}-", suffix=f".partial{path.suffix}")
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def _remove_stale_temporaries(path: Path) -> None:
    """Remove the temporaries of ``path`` that a killed writer left (``.NAME.PID-XXXX.partial.EXT``,
    the PID's process gone): a kill leaves no file behind for longer than the next write."""
    prefix = f".{path.name}."
    for tmp in path.parent.glob(f"{glob.escape(prefix)}*-*.partial{glob.escape(path.suffix)}"):
        pid = tmp.name[len(prefix):].split("-", 1)[0]
        if pid.isdigit() and not pid_alive(int(pid)) and tmp.is_file() and not tmp.is_symlink():
            tmp.unlink(missing_ok=True)


def read_json_object(path: str | Path, what: str = "JSON") -> dict:
    """A JSON file holding an object (a dict); clear errors for a missing, non-JSON or non-object file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such {what} file")
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a JSON {what} file ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a {what} file holds a JSON object, got a JSON {type(data).__name__}")
    return data


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` atomically (see :func:`atomic_output`)."""
    with atomic_output(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: str | Path, data) -> Path:
    """Write ``data`` as indented JSON atomically (Python's ``Infinity`` / ``NaN`` for non-finite floats)."""
    return write_text(path, json.dumps(data, indent=2) + "\n")


def read_slopes_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a slope CSV as float arrays; ``weight`` included when present."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    text = path.read_text()
    if text and not text.endswith(("\n", "\r")):
        raise ValueError(f"{path}: the last line has no line end — the file looks truncated (an interrupted "
                         f"write?); if it is complete, end it with a newline")
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in SLOPE_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{path}: missing columns {missing}; expected header {','.join(SLOPE_COLUMNS)}[,weight]")
    rows = []
    for line, row in enumerate(reader, start=2):
        if None in row or any(v is None for v in row.values()):
            raise ValueError(f"{path}: line {line} does not have the header's {len(header)} fields "
                             f"(a torn or hand-edited row?)")
        rows.append({k.strip(): v for k, v in row.items()})
    if not rows:
        raise ValueError(f"{path}: no lenslet rows")
    cols = SLOPE_COLUMNS + (("weight",) if "weight" in header else ())
    out = {}
    for c in cols:
        try:
            out[c] = np.array([float(r[c]) for r in rows])
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}: column {c!r} has a non-numeric entry ({err})") from err
        bad = np.flatnonzero(~np.isfinite(out[c]))
        if bad.size:
            raise ValueError(f"{path}: column {c!r} has NaN/inf at line {int(bad[0]) + 2}")
    return out


def write_slopes_csv(path: str | Path, x_mm, y_mm, slope_x_mrad, slope_y_mrad) -> Path:
    path = Path(path)
    data = np.column_stack([np.asarray(a, dtype=np.float64) for a in (x_mm, y_mm, slope_x_mrad, slope_y_mrad)])
    with atomic_output(path) as tmp:
        np.savetxt(tmp, data, delimiter=",", header=",".join(SLOPE_COLUMNS), comments="", fmt="%.9g")
    return path


ZERNIKE_TABLE_INDEX = ("j", "osa", "noll", "n")  # the index columns a Zernike table may have (n goes with m)
ZERNIKE_TABLE_VALUE = {"coefficient_um": 1.0, "c_um": 1.0, "um": 1.0, "coefficient_nm": 1e-3, "nm": 1e-3}


def read_zernike_table(path: str | Path, *, pupil_diameter_mm: float | None = None, eye: str | None = None,
                       wavelength_nm: float | None = None, negate: bool = False) -> dict:
    """An aberrometer's exported Zernike table as the dict of an eye file (``Eye.from_dict``).

    Format: CSV with a header naming an index — ``j`` (or ``osa``: OSA/ANSI Z80.28 single index from
    0), ``noll`` (Noll's index from 1) or ``n,m`` (radial order and signed azimuthal frequency, ANSI
    sign: m > 0 cosine, m < 0 sine) — and a value column ``coefficient_um`` (or ``c_um``, ``um``;
    ``coefficient_nm`` / ``nm`` in nanometres). Lines starting with ``#`` may carry
    ``# pupil_diameter_mm: 6``, ``# eye: OD``, ``# wavelength_nm: 555``; the keywords override them;
    the pupil is required (in one or the other). The convention stated: the normalisation of
    OSA/ANSI Z80.28 (``√((2−δ_m0)(n+1)) R_n^|m|``, the same for Noll's order) over the pupil radius,
    the ANSI pupil frame (+x the examiner's right, +y up, the eye as the examiner sees it), µm of
    wavefront; ``negate`` flips every sign, for an instrument that reports the reference minus the
    wavefront. Indices not listed are 0; a repeated index is an error."""
    from .zernike import osa_from_nm, osa_from_noll

    path = Path(path)
    _check_readable(path)
    text = path.read_text()
    if len(text) > 1 << 20:
        raise ValueError(f"{path}: {len(text):,} characters; a Zernike table is a few hundred lines")
    meta, rows = {}, []
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("#"):
            if ":" in s:
                k, v = s[1:].split(":", 1)
                meta[k.strip().lower()] = v.strip()
        elif s:
            rows.append(s)
    if not rows:
        raise ValueError(f"{path}: no header and no rows")
    reader = csv.DictReader(rows)
    header = [h.strip().lower() for h in (reader.fieldnames or [])]
    value_col = next((c for c in header if c in ZERNIKE_TABLE_VALUE), None)
    index_col = next((c for c in header if c in ZERNIKE_TABLE_INDEX), None)
    if value_col is None or index_col is None or (index_col == "n" and "m" not in header):
        raise ValueError(f"{path}: the header must name an index (j, osa, noll, or n and m) and a value "
                         f"({', '.join(ZERNIKE_TABLE_VALUE)}); got {header}")
    scale = ZERNIKE_TABLE_VALUE[value_col] * (-1.0 if negate else 1.0)
    coefficients: dict[int, float] = {}
    for line, raw in enumerate(reader, start=2):
        row = {k.strip().lower(): (v or "").strip() for k, v in raw.items() if k is not None}
        try:
            if index_col == "n":
                n, m = int(row["n"]), int(row["m"])
                if n < 0 or abs(m) > n or (n - m) % 2:
                    raise ValueError(f"no Zernike term (n={n}, m={m})")
                j = osa_from_nm(n, m)
            elif index_col == "noll":
                j = osa_from_noll(int(row["noll"]))
            else:
                j = int(row[index_col])
            value = float(row[value_col]) * scale
        except (KeyError, ValueError, TypeError) as err:
            raise ValueError(f"{path}: line {line}: {err}") from None
        if j < 0 or not np.isfinite(value):
            raise ValueError(f"{path}: line {line}: index {j} / value {value} out of range")
        if j in coefficients:
            raise ValueError(f"{path}: line {line}: OSA j = {j} is listed twice")
        coefficients[j] = value
    if not coefficients:
        raise ValueError(f"{path}: no coefficient rows")
    z = np.zeros(max(coefficients) + 1)
    for j, v in coefficients.items():
        z[j] = v
    pupil = pupil_diameter_mm if pupil_diameter_mm is not None else meta.get("pupil_diameter_mm")
    if pupil is None:
        raise ValueError(f"{path}: no pupil: give pupil_diameter_mm (--pupil-diameter-mm) or a "
                         f"'# pupil_diameter_mm: 6' line")
    out = {"format": "vrr_jax.eye/1", "zernike_um": z.tolist(), "pupil_diameter_mm": float(pupil),
           "wavelength_nm": float(wavelength_nm if wavelength_nm is not None else meta.get("wavelength_nm", 550.0)),
           "eye": str(eye if eye is not None else meta.get("eye", "")).upper(),
           "id": str(meta.get("id", path.stem)),
           "notes": f"imported from {path.name} ({index_col} index, {value_col}{', negated' if negate else ''})"}
    return out


def write_zernike_table(path: str | Path, zernike_um, *, pupil_diameter_mm: float, eye: str = "",
                        wavelength_nm: float = 550.0) -> Path:
    """Write coefficients as the Zernike table :func:`read_zernike_table` reads (``j,coefficient_um``,
    OSA/ANSI j from 0, with ``#`` lines for the pupil, eye and wavelength), atomically."""
    z = np.asarray(zernike_um, np.float64)
    return write_text(path, f"# pupil_diameter_mm: {pupil_diameter_mm:g}\n# eye: {eye}\n# wavelength_nm: "
                            f"{wavelength_nm:g}\n# OSA/ANSI Z80.28 single index j, µm\nj,coefficient_um\n"
                      + "".join(f"{j},{v:.9g}\n" for j, v in enumerate(z)))


def read_population_statistics(path: str | Path, *, pupil_diameter_mm: float | None = None):
    """``(mean [J], cov [J, J], pupil_diameter_mm or None)`` from a population statistics JSON file.

    The format of README ("Population statistics files"): OSA j from 0, µm over the file's pupil.
    Given ``pupil_diameter_mm``, a file for another pupil is refused (statistics do not rescale
    linearly: use the file for that pupil). ``path`` may instead name the built-in summary
    statistics, :data:`vrr_jax.population.BUILTIN_POPULATION`.
    """
    from .population import builtin_statistics, is_builtin

    if is_builtin(path):
        mean, cov, file_pupil = builtin_statistics(path)
        data = {"pupil_diameter_mm": file_pupil, "mean": mean, "cov": cov}
    else:
        data = read_json_object(Path(path), "population statistics")
    for key in ("mean", "cov"):
        if key not in data:
            raise ValueError(f"{path}: missing {key!r} (expected the Thibos-2002 JSON format, see README)")
    file_pupil = data.get("pupil_diameter_mm")
    if pupil_diameter_mm is not None and file_pupil is not None and abs(float(file_pupil) - pupil_diameter_mm) > 1e-6:
        raise ValueError(f"{path}: statistics are for a {file_pupil} mm pupil, not {pupil_diameter_mm} mm; "
                         f"use the file for that pupil")
    try:
        mean = np.asarray(data["mean"], dtype=np.float64)
        cov = np.asarray(data["cov"], dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: 'mean' and 'cov' must be numbers ({err})") from None
    try:
        check_covariance(mean, cov, positive_from=3)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return mean, cov, None if file_pupil is None else float(file_pupil)


def check_covariance(mean, cov, *, positive_from: int = 0) -> None:
    """A mean ``[J]`` and covariance ``[J, J]``: finite, matching sizes, symmetric, and positive
    definite over modes ``positive_from…`` (piston and tilt may be zero in population files)."""
    mean, cov = np.asarray(mean), np.asarray(cov)
    if mean.ndim != 1 or mean.size == 0:
        raise ValueError(f"'mean' must be a non-empty list, got shape {mean.shape}")
    if cov.shape != (mean.size, mean.size):
        raise ValueError(f"'cov' must be {mean.size} x {mean.size} (one row per mean entry), got shape {cov.shape}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ValueError("'mean' and 'cov' must be finite")
    scale = max(float(np.max(np.abs(cov))), 1e-300)
    if np.max(np.abs(cov - cov.T)) > 1e-8 * scale:
        raise ValueError("'cov' is not symmetric")
    block = cov[positive_from:, positive_from:]
    if block.size:
        try:
            np.linalg.cholesky(block)
        except np.linalg.LinAlgError:
            low = float(np.linalg.eigvalsh(block)[0])
            raise ValueError(f"'cov' is not positive definite (smallest eigenvalue {low:.3g} over modes j >= "
                             f"{positive_from})") from None


def read_sensor_image(path: str | Path, variable: str | None = None) -> np.ndarray:
    """A grey sensor frame as float64 in the file's own units (counts; RGB files are refused: a sensor is
    monochrome). ``.npy``; 8/16-bit PNG or TIFF (the stored integers, *not* sRGB-decoded: a sensor frame is
    linear); MATLAB ``.mat`` (v5–v7.2) — the one 2-D numeric variable it holds, or ``variable`` (also written
    ``FILE.mat:NAME``)."""
    path, named = split_mat_variable(path)
    variable = variable if variable is not None else named
    if path.suffix.lower() == ".mat":
        img = _mat_array(path, variable)
    else:
        if variable is not None:
            raise ValueError(f"{path}: a variable name ({variable!r}) is only for .mat files")
        image_shape(path)
        img = _npload(path) if path.suffix.lower() == ".npy" else _opaque(_imread(path), path)
    if img.dtype.kind not in "fiu":
        raise ValueError(f"{path}: a sensor image holds real counts, got dtype {img.dtype}")
    img = np.asarray(img, dtype=np.float64)
    if not np.all(np.isfinite(img)):
        raise ValueError(f"{path}: {int(np.sum(~np.isfinite(img)))} NaN/inf pixels")
    if img.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel sensor image, got shape {img.shape}")
    return img


def split_mat_variable(path: str | Path) -> tuple[Path, str | None]:
    """``FILE.mat:NAME`` → ``(FILE.mat, NAME)``; any other path → ``(path, None)``."""
    text = str(path)
    if ".mat:" in text.lower():
        cut = text.lower().rindex(".mat:") + 4
        return Path(text[:cut]), text[cut + 1:]
    return Path(text), None


def _mat_array(path: Path, variable: str | None) -> np.ndarray:
    """A numeric array from a MATLAB v5 ``.mat`` file: ``variable``, or the only 2-D numeric one."""
    import scipy.io

    _check_readable(path)
    try:
        data = scipy.io.loadmat(path)
    except NotImplementedError:  # v7.3 files are HDF5
        raise ValueError(f"{path}: a MATLAB v7.3 (HDF5) file; save it with save(..., '-v7') or as .npy") from None
    except Exception as err:
        raise ValueError(f"{path}: not a readable MATLAB .mat file ({' '.join(str(err).split())})") from None
    arrays = {k: v for k, v in data.items() if not k.startswith("__") and isinstance(v, np.ndarray)
              and v.dtype.kind in "fiu" and v.ndim == 2 and min(v.shape) > 1}
    if variable is not None:
        if variable not in data or variable.startswith("__"):
            raise ValueError(f"{path}: no variable {variable!r} (it holds {sorted(k for k in data if not k.startswith('__'))})")
        arr = data[variable]
        if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu" or arr.ndim != 2:
            raise ValueError(f"{path}: variable {variable!r} is not a 2-D numeric array")
        shape = arr.shape
    elif len(arrays) == 1:
        arr = next(iter(arrays.values()))
        shape = arr.shape
    else:
        raise ValueError(f"{path}: {len(arrays)} 2-D numeric variables ({sorted(arrays)}); name one "
                         f"({path.name}:NAME on the command line)")
    if shape[0] * shape[1] > MAX_IMAGE_PIXELS:
        raise ValueError(f"{path}: {shape[1]} x {shape[0]} px is larger than {MAX_IMAGE_PIXELS:,} pixels")
    return arr


def write_sensor_image(path: str | Path, image) -> Path:
    """``.npy`` keeps floats; ``.png``/``.tif`` are scaled to the full 16-bit range."""
    path = Path(path)
    img = np.asarray(image, dtype=np.float64)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".png", ".tif", ".tiff"):
        raise ValueError(f"{path}: sensor images are written as .npy, .png or .tif")
    with atomic_output(path) as tmp:
        if suffix == ".npy":
            np.save(tmp, img)
        else:
            peak = img.max() if img.max() > 0 else 1.0
            counts = np.clip(np.round(img / peak * 65535), 0, 65535).astype(np.uint16)
            if suffix == ".png":
                _pillow_save(tmp, counts)
            else:
                import tifffile

                tifffile.imwrite(tmp, counts)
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

    _check_readable(path)
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            return {name: np.asarray(ch.pixels, dtype=np.float64) for name, ch in f.channels().items()}
    except Exception as err:  # OpenEXR raises RuntimeError/OSError/TypeError on damaged files
        raise ValueError(f"{path}: not a readable OpenEXR file ({' '.join(str(err).split()) or type(err).__name__})"
                         ) from None


def _check_readable(path: Path) -> None:
    """An existing, non-empty regular file (else a clear error naming it)."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path}: not a file")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: the file is empty")


MAX_IMAGE_PIXELS = 100_000_000  # an input image is at most 100 Mpx (10,000²), checked from its header


def image_shape(path: str | Path) -> tuple[int, int]:
    """``(rows, cols)`` of an image file read from its header alone (EXR, .npy, TIFF, PNG/JPEG/…),
    refused above :data:`MAX_IMAGE_PIXELS` — before any pixel is decoded."""
    path = Path(path)
    _check_readable(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".exr":
            import OpenEXR

            with OpenEXR.File(str(path), header_only=True) as f:
                lo, hi = (np.asarray(v) for v in f.header()["dataWindow"])
            shape = (int(hi[1] - lo[1] + 1), int(hi[0] - lo[0] + 1))
        elif suffix == ".npy":
            shape = tuple(int(n) for n in np.load(path, mmap_mode="r", allow_pickle=False).shape[:2])
        elif suffix in (".tif", ".tiff"):
            import tifffile

            with tifffile.TiffFile(path) as tf:
                page = tf.pages[0]
                shape = (int(page.imagelength), int(page.imagewidth))
        else:
            import warnings

            from PIL import Image

            with warnings.catch_warnings():  # Pillow's own bomb warning: the bound here is MAX_IMAGE_PIXELS
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                with Image.open(path) as im:  # lazy: the header only
                    shape = (int(im.size[1]), int(im.size[0]))
    except Exception as err:  # each codec raises its own types on a damaged header
        kind = {".exr": "OpenEXR file", ".npy": ".npy array"}.get(suffix, "image")
        raise ValueError(f"{path}: not a readable {kind} ({' '.join(str(err).split()) or type(err).__name__})"
                         ) from None
    if len(shape) < 2 or shape[0] * shape[1] > MAX_IMAGE_PIXELS:
        raise ValueError(f"{path}: {shape[1] if len(shape) > 1 else '?'} x {shape[0]} px is larger than "
                         f"{MAX_IMAGE_PIXELS:,} pixels; downsample it first")
    return shape


def _imread(path: Path) -> np.ndarray:
    """The pixels of an 8/16-bit image file as what they are: ``[H, W]`` grey, ``[H, W, 3]`` RGB or
    ``[H, W, 4]`` RGB + alpha (uint8 or uint16). Grey + alpha, palettes (with their transparency),
    CMYK (converted to RGB), bilevel and 16-bit grey are decoded by their mode, not by their channel
    count. The callers check the size from the header first (:func:`image_shape`)."""
    try:
        if path.suffix.lower() in (".tif", ".tiff"):
            return _tiff_pixels(path)
        return _pillow_pixels(path)
    except ValueError:
        raise
    except Exception as err:  # Pillow / tifffile each raise their own types
        raise ValueError(f"{path}: not a readable image ({' '.join(str(err).split()) or type(err).__name__})"
                         ) from None


def _pillow_pixels(path: Path) -> np.ndarray:
    import warnings

    from PIL import Image

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # bounded by image_shape already
        im = Image.open(path)
    with im:
        mode = im.mode
        if mode in ("L", "RGB", "RGBA", "I;16", "I;16L", "I;16B"):
            out = np.asarray(im)
        elif mode == "LA":
            out = _grey_alpha_as_rgba(np.asarray(im))
        elif mode in ("P", "PA"):
            out = np.asarray(im.convert("RGBA") if ("transparency" in im.info or mode == "PA") else im.convert("RGB"))
        elif mode == "1":
            out = np.asarray(im.convert("L"))
        elif mode == "I":  # 16-bit grey in some Pillow versions; refuse wider values
            out = np.asarray(im)
            if out.min() < 0 or out.max() > 65535:
                raise ValueError(f"{path}: 32-bit integer pixels (range {out.min()}…{out.max()}); use 8/16-bit or EXR")
            out = out.astype(np.uint16)
        elif mode in ("CMYK", "YCbCr", "LAB", "HSV", "RGBX", "RGBa", "La"):
            out = np.asarray(im.convert("RGBA" if mode in ("RGBa", "La") else "RGB"))
        else:
            raise ValueError(f"{path}: unsupported image mode {mode!r} (use 8/16-bit grey or RGB PNG/TIFF, or EXR)")
    return out


def _tiff_pixels(path: Path) -> np.ndarray:
    import tifffile

    with tifffile.TiffFile(path) as tf:
        page = tf.pages[0]
        photometric = int(page.photometric) if page.photometric is not None else 1
        extra = len(page.extrasamples or ())
        raw = page.asarray()
    if raw.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: unsupported pixel type {raw.dtype} (use 8/16-bit PNG/TIFF or EXR)")
    if photometric == 5:  # SEPARATED: CMYK ink, not light
        raise ValueError(f"{path}: a CMYK TIFF holds ink amounts, not light; convert it to RGB first")
    if photometric == 3:  # PALETTE
        raise ValueError(f"{path}: a palette TIFF; convert it to RGB first")
    if raw.ndim == 2:
        return raw
    if raw.ndim == 3 and raw.shape[-1] == 2:
        return _grey_alpha_as_rgba(raw)
    if raw.ndim == 3 and raw.shape[-1] == 3 + extra and raw.shape[-1] in (3, 4):
        return raw
    if raw.ndim == 3 and raw.shape[-1] == 1:
        return raw[..., 0]
    raise ValueError(f"{path}: expected grey or RGB(A) pixels, got shape {raw.shape}")


def _grey_alpha_as_rgba(pixels: np.ndarray) -> np.ndarray:
    """``[H, W, 2]`` grey + alpha as ``[H, W, 4]`` RGB + alpha (the grey in every colour channel)."""
    return np.concatenate([np.repeat(pixels[..., :1], 3, axis=-1), pixels[..., 1:]], axis=-1)


def _opaque(pixels: np.ndarray, path: Path) -> np.ndarray:
    """Drop an all-opaque alpha channel; refuse transparency (an opaque scene is what is rendered)."""
    if pixels.ndim == 3 and pixels.shape[-1] == 4:
        top = np.iinfo(pixels.dtype).max
        if np.any(pixels[..., 3] != top):
            raise ValueError(f"{path}: {int(np.sum(pixels[..., 3] != top))} pixels are transparent (alpha < 1); the "
                             f"renderer needs opaque light — flatten the image onto a background first")
        return pixels[..., :3]
    return pixels


def _npload(path: Path) -> np.ndarray:
    _check_readable(path)
    try:
        return np.load(path, allow_pickle=False)
    except Exception as err:
        raise ValueError(f"{path}: not a readable .npy array ({' '.join(str(err).split())})") from None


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
    image_shape(path)  # the header first: size bounded before decoding
    if path.suffix.lower() == ".exr":
        return _check_linear(_exr_rgb(_read_exr(path), path), path)
    if path.suffix.lower() == ".npy":
        raw = _npload(path)
        if not np.issubdtype(raw.dtype, np.floating):
            raise ValueError(f"{path}: a .npy image must hold linear float values, got {raw.dtype} (encoded "
                             f"integers belong in PNG/TIFF, which are sRGB-decoded)")
        img = raw.astype(np.float64)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=-1)
        if img.ndim != 3:
            raise ValueError(f"{path}: expected an H x W or H x W x C image, got shape {img.shape}")
        return _check_linear(img, path)
    raw = _opaque(_imread(path), path)
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(raw.dtype)
    if scale is None:
        raise ValueError(f"{path}: unsupported pixel type {raw.dtype} (use 8/16-bit PNG/TIFF or EXR)")
    img = raw.astype(np.float64) / scale
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"{path}: expected a grey or RGB image, got shape {raw.shape}")
    return srgb_to_linear(img)


def check_linear_image(img: np.ndarray, source: str = "image") -> np.ndarray:
    """Linear light, checked (the one check of every image entering the pipeline, from a file or from
    Python): finite, non-negative, at most :data:`vrr_jax.units.MAX_LINEAR_VALUE` (above, a float32
    render overflows). Errors name ``source``."""
    if not np.all(np.isfinite(img)):
        raise ValueError(f"{source}: {int(np.sum(~np.isfinite(img)))} NaN/inf pixels")
    if np.any(img < 0):
        raise ValueError(f"{source}: negative values (min {img.min():g}); linear light is >= 0 (decode sRGB "
                         f"with vrr_jax.io.srgb_to_linear)")
    if np.any(img > MAX_LINEAR_VALUE):
        raise ValueError(f"{source}: values up to {img.max():.3g}; linear light above {MAX_LINEAR_VALUE:.0e} "
                         f"overflows the render — rescale it (exposure is linear)")
    return img


def _check_linear(img: np.ndarray, path: Path) -> np.ndarray:
    return check_linear_image(img, str(path))


def read_depth(path: str | Path, *, scale_m: float | None = None) -> np.ndarray:
    """Depth in metres from EXR (Z, Blender's ``ViewLayer.Depth.Z``, ...), ``.npy``, or 16-bit PNG × ``scale_m``."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".exr":
        d = _exr_depth(_read_exr(path), path)
    elif suffix == ".npy":
        raw = _npload(path)
        if not np.issubdtype(raw.dtype, np.number):
            raise ValueError(f"{path}: depth must be numbers (metres), got {raw.dtype}")
        d = raw.astype(np.float64)
    else:
        if scale_m is None:
            raise ValueError(f"{path}: an integer depth image needs scale_m (metres per count, --depth-scale-m)")
        if not (scale_m > 0 and np.isfinite(scale_m)):
            raise ValueError(f"depth scale must be a positive number of metres per count, got {scale_m}")
        image_shape(path)
        raw = _imread(path)
        if raw.ndim != 2:
            raise ValueError(f"{path}: a depth image is one grey channel, got {raw.shape[-1]} channels")
        d = raw.astype(np.float64) * scale_m
    return check_depth(d, str(path))


def read_rgbd(image_path: str | Path, depth_path: str | Path | None = None, *, depth_scale_m: float | None = None):
    """Image and depth: from one EXR with R, G, B + Z, or an image plus a separate depth file."""
    image_path = Path(image_path)
    if depth_path is None:
        _check_readable(image_path)
        if image_path.suffix.lower() != ".exr":
            raise ValueError(f"{image_path}: only EXR files carry depth; give the depth separately (--depth)")
        image_shape(image_path)
        channels = _read_exr(image_path)
        image = _check_linear(_exr_rgb(channels, image_path), image_path)
        depth = check_depth(_exr_depth(channels, image_path), str(image_path))
    else:
        shapes = image_shape(image_path), image_shape(depth_path)  # compared before either is decoded
        if shapes[0] != shapes[1]:
            raise ValueError(f"image {image_path} ({shapes[0][1]} x {shapes[0][0]} px) and depth {depth_path} "
                             f"({shapes[1][1]} x {shapes[1][0]} px) differ in size")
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
    if path.suffix.lower() not in (".png", ".tif", ".tiff"):
        raise ValueError(f"{path}: images are written as .png or .tif/.tiff (sRGB), or .exr (linear)")
    img = np.asarray(linear_image, dtype=np.float64)
    if not np.all(np.isfinite(img)):
        raise ValueError(f"{path}: the image has {int(np.sum(~np.isfinite(img)))} NaN/inf values; nothing written")
    img = linear_to_srgb(img)
    top = 255 if bits == 8 else 65535
    out = np.round(img * top).astype(np.uint8 if bits == 8 else np.uint16)
    with atomic_output(path) as tmp:
        if tiff:
            import tifffile

            tifffile.imwrite(tmp, out)
        else:
            _pillow_save(tmp, out)
    return path


def _pillow_save(path: Path, pixels: np.ndarray) -> None:
    """A PNG of uint8 grey / RGB or uint16 grey pixels, through Pillow (errors raised, not swallowed)."""
    from PIL import Image

    Image.fromarray(pixels).save(path, format="PNG")


def write_exr(path: str | Path, linear_image, depth_m=None) -> Path:
    """Write linear RGB (float32) and optionally ``Z`` depth in metres to an OpenEXR file."""
    import OpenEXR

    path = Path(path)
    img = np.asarray(linear_image, dtype=np.float32)
    if not np.all(np.isfinite(img)):
        raise ValueError(f"{path}: the image has {int(np.sum(~np.isfinite(img)))} NaN/inf values (after float32 "
                         f"conversion); nothing written")
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"{path}: expected an H x W x 3 linear image, got shape {img.shape}")
    channels = {"R": img[..., 0].copy(), "G": img[..., 1].copy(), "B": img[..., 2].copy()}
    if depth_m is not None:
        d = np.asarray(depth_m, dtype=np.float32)
        if d.shape != img.shape[:2]:
            raise ValueError(f"depth {d.shape} and image {img.shape[:2]} differ in size")
        channels["Z"] = d.copy()
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_output(path) as tmp, OpenEXR.File(header, channels) as f:
        try:
            f.write(str(tmp))
        except RuntimeError as err:  # OpenEXR reports the OS's errors as RuntimeError: give them back their errno
            raise _os_error_in(err) from None
    return path


def _os_error_in(err: RuntimeError) -> Exception:
    """An ``OSError`` with the errno whose text a C++ library's ``RuntimeError`` quotes, else ``err``."""
    import errno as errnos

    text = str(err)
    for code in (errnos.ENOSPC, errnos.EDQUOT, errnos.EROFS, errnos.EACCES, errnos.EIO, errnos.EFBIG):
        if os.strerror(code) in text:
            return OSError(code, " ".join(text.split()))
    return err


def read_array(path: str | Path, what: str, *, ndim: int) -> np.ndarray:
    """A small numeric table or array from ``.npy`` or ``.csv`` (comma- or space-separated, ``#``
    comments): finite real numbers, ``ndim`` dimensions; ``what`` names it in errors (a flag)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".csv", ".txt"):
        raise ValueError(f"{what} {path}: expected .npy or .csv")
    try:
        a = (np.load(path, allow_pickle=False) if suffix == ".npy"
             else np.loadtxt(path, delimiter="," if suffix == ".csv" else None, ndmin=2))
    except FileNotFoundError:
        raise
    except (OSError, ValueError) as err:
        raise ValueError(f"{what} {path}: not a numeric array ({err})") from None
    if a.dtype.kind not in "fiu" or a.ndim != ndim or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} {path}: expected a finite {ndim}-D array of real numbers, got {a.dtype} {a.shape}")
    return a.astype(np.float64)


def read_weights(path: str | Path) -> np.ndarray:
    """A per-pixel weight map ``[H, W]``: ``.npy`` (floats ≥ 0) or an 8/16-bit grey PNG/TIFF scaled to
    [0, 1] (black = leave the pixel out, white = full weight)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        w = _npload(path).astype(np.float64)
    else:
        image_shape(path)
        raw = _imread(path)
        scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(raw.dtype)
        if scale is None:
            raise ValueError(f"{path}: a weight image must be 8 or 16 bit, got {raw.dtype}")
        if raw.ndim == 3 and raw.shape[-1] == 4:
            raw = raw[..., :3]  # a weight map's alpha is not a weight
        if raw.ndim == 3 and not np.all(raw == raw[..., :1]):
            raise ValueError(f"{path}: a weight map is grey; this image has colour (give one channel)")
        w = raw.astype(np.float64) / scale
        w = w if w.ndim == 2 else w[..., 0]
    if w.ndim != 2 or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"{path}: weights must be a finite, non-negative single-channel map, got shape {w.shape}")
    return w
