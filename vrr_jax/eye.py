"""The measured eye: Zernike coefficients over a pupil, as an equinox pytree.

An :class:`Eye` is one eye (many eyes sharing a pupil are a :class:`vrr_jax.cohort.Cohort`). It holds ``zernike_um`` (OSA/ANSI j from 0, µm, see :mod:`vrr_jax.zernike`) over a
pupil of ``pupil_diameter_mm``, measured at ``wavelength_nm``. Only ``zernike_um`` is an array
leaf: pupil, wavelength and metadata are static fields, so ``jax.grad`` of any function of an Eye
is a gradient in the coefficients, and shapes that depend on the pupil stay static under ``jit``.

Eye files are JSON (documented in README.md)::

    {"format": "vrr_jax.eye/1", "zernike_um": [0, 0, 0, 0.1, ...], "pupil_diameter_mm": 6.0,
     "wavelength_nm": 550.0, "id": "patient-17", "eye": "OD", "notes": "..."}

Coefficients are in the ANSI frame of each eye as measured (the examiner's view: +x to the
examiner's right). :meth:`Eye.mirrored` turns a right eye into the equivalent left eye by negating
the modes that are odd in x (Thibos et al. 2002 pool OD and OS eyes this way).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import clinical
from .zernike import n_max_for, nm_from_osa, osa_from_nm, rescale_pupil, x_odd_modes

__all__ = ["Eye", "PRESETS", "preset"]

FORMAT = "vrr_jax.eye/1"


MAX_RADIAL_ORDER = 20  # the highest Zernike order an eye may carry (work and memory grow as its square)
MAX_MODES = (MAX_RADIAL_ORDER + 1) * (MAX_RADIAL_ORDER + 2) // 2


class Eye(eqx.Module):
    """An eye's wavefront aberration: ``W = sum_j zernike_um[j] Z_j`` over ``pupil_diameter_mm``."""

    zernike_um: Float[Array, " J"]
    pupil_diameter_mm: float = eqx.field(static=True, default=6.0)
    wavelength_nm: float = eqx.field(static=True, default=550.0)
    id: str = eqx.field(static=True, default="")
    eye: str = eqx.field(static=True, default="")  # "OD" (right), "OS" (left) or ""
    notes: str = eqx.field(static=True, default="")

    def __check_init__(self):
        if not (isinstance(self.pupil_diameter_mm, (int, float)) and 0 < self.pupil_diameter_mm < 20):
            raise ValueError(f"pupil_diameter_mm must be a positive number of millimetres below 20, got "
                             f"{self.pupil_diameter_mm!r}")
        if not (isinstance(self.wavelength_nm, (int, float)) and 300 <= self.wavelength_nm <= 1100):
            raise ValueError(f"wavelength_nm must be between 300 and 1100 nm, got {self.wavelength_nm!r}")
        if self.eye not in ("", "OD", "OS"):
            raise ValueError(f"eye must be 'OD', 'OS' or '', got {self.eye!r}")
        shape = jnp.shape(self.zernike_um)
        if len(shape) != 1 or shape[0] < 1:  # one eye; many eyes are a vrr_jax.cohort.Cohort
            raise ValueError(f"zernike_um must be a non-empty 1-D vector (OSA j from 0), got shape {shape}; "
                             f"several eyes are a vrr_jax.cohort.Cohort")
        if shape[0] > MAX_MODES:
            raise ValueError(f"zernike_um has {shape[0]:,} coefficients; an eye has at most {MAX_MODES} (radial "
                             f"order {MAX_RADIAL_ORDER}: aberrometers report 6 to 10)")
        if not isinstance(self.zernike_um, jax.core.Tracer):
            values = np.asarray(self.zernike_um)
            if not np.all(np.isfinite(values)):
                bad = np.flatnonzero(~np.isfinite(values)).tolist()
                raise ValueError(f"zernike_um has non-finite coefficients at OSA j = {bad}")

    # --- construction ----------------------------------------------------------------------
    @classmethod
    def from_coefficients(cls, coefficients: dict[tuple[int, int] | int, float], **kwargs) -> "Eye":
        """Build from ``{(n, m): µm}`` or ``{j: µm}``; the vector runs to the highest order given."""
        js = {osa_from_nm(*k) if isinstance(k, tuple) else int(k): v for k, v in coefficients.items()}
        size = max(js, default=0) + 1
        c = np.zeros(max(size, 6))
        for j, v in js.items():
            c[j] = v
        return cls(jnp.asarray(c, dtype=jnp.result_type(float)), **kwargs)

    # --- derived quantities -----------------------------------------------------------------
    @property
    def pupil_radius_mm(self) -> float:
        return 0.5 * self.pupil_diameter_mm

    @property
    def n_max(self) -> int:
        return n_max_for(int(self.zernike_um.shape[0]))

    def refraction(self) -> clinical.Refraction:
        """M, J0, J45 and minus-cylinder sphere/cylinder/axis in diopters (Thibos et al. 2004)."""
        return clinical.refraction(self.zernike_um, self.pupil_diameter_mm)

    def rms(self) -> clinical.WavefrontRMS:
        """Total, lower-order (n = 2) and higher-order (n >= 3) RMS in µm, piston and tilt excluded."""
        return clinical.rms(self.zernike_um)

    # --- transformations --------------------------------------------------------------------
    def with_pupil(self, pupil_diameter_mm: float, *, allow_extrapolation: bool = False) -> "Eye":
        """The same eye described over another pupil (exact polynomial rescaling).

        A pupil larger than measured would extrapolate the wavefront beyond the data and is refused
        unless ``allow_extrapolation=True``.
        """
        if not (pupil_diameter_mm > 0 and math.isfinite(pupil_diameter_mm)):
            raise ValueError(f"pupil_diameter_mm must be a positive number, got {pupil_diameter_mm}")
        if pupil_diameter_mm > self.pupil_diameter_mm * (1 + 1e-9) and not allow_extrapolation:
            raise ValueError(
                f"pupil {pupil_diameter_mm} mm is larger than the measured pupil "
                f"{self.pupil_diameter_mm} mm: the wavefront is unknown there. Pass "
                f"allow_extrapolation=True to extrapolate the Zernike polynomials anyway."
            )
        c = rescale_pupil(self.zernike_um, self.pupil_diameter_mm, pupil_diameter_mm)
        return dataclasses.replace(self, zernike_um=c, pupil_diameter_mm=float(pupil_diameter_mm))

    def mirrored(self) -> "Eye":
        """The mirror-image eye (right ↔ left): x-odd modes change sign, the OD/OS label swaps."""
        sign = jnp.where(jnp.asarray(x_odd_modes(self.zernike_um.shape[0])), -1.0, 1.0)
        other = {"OD": "OS", "OS": "OD"}.get(self.eye, "")
        return dataclasses.replace(self, zernike_um=self.zernike_um * sign.astype(self.zernike_um.dtype), eye=other)

    def with_zernike(self, zernike_um) -> "Eye":
        """Same pupil, wavelength and metadata, new coefficients (works under jit/grad)."""
        return dataclasses.replace(self, zernike_um=jnp.asarray(zernike_um))

    # --- files ------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "zernike_um": [float(v) for v in np.asarray(self.zernike_um)],
            "pupil_diameter_mm": float(self.pupil_diameter_mm),
            "wavelength_nm": float(self.wavelength_nm),
            "id": self.id,
            "eye": self.eye,
            "notes": self.notes,
        }

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "eye data") -> "Eye":
        if not isinstance(data, dict):
            raise ValueError(f"{source}: an eye file is a JSON object with 'zernike_um' and 'pupil_diameter_mm', "
                             f"got a JSON {type(data).__name__}")
        if data.get("format", FORMAT) != FORMAT:
            raise ValueError(f"{source}: unknown format {data.get('format')!r}, expected {FORMAT!r}")
        for key in ("zernike_um", "pupil_diameter_mm"):
            if key not in data:
                raise ValueError(f"{source}: missing required key {key!r}")
        unknown = set(data) - {"format", "zernike_um", "pupil_diameter_mm", "wavelength_nm", "id", "eye", "notes"}
        if unknown:
            raise ValueError(f"{source}: unknown keys {sorted(unknown)}")
        try:
            zernike = np.asarray(data["zernike_um"], dtype=np.float64)
            pupil, wavelength = float(data["pupil_diameter_mm"]), float(data.get("wavelength_nm", 550.0))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{source}: zernike_um, pupil_diameter_mm and wavelength_nm must be numbers ({err})"
                             ) from None
        if zernike.ndim != 1:
            raise ValueError(f"{source}: zernike_um must be a flat list (OSA j from 0), got shape {zernike.shape}")
        return cls(
            jnp.asarray(zernike, dtype=jnp.result_type(float)),
            pupil,
            wavelength,
            str(data.get("id", "")),
            str(data.get("eye", "")),
            str(data.get("notes", "")),
        )

    @classmethod
    def load(cls, path: str | Path) -> "Eye":
        """Read an eye JSON file (format in README.md)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such eye file")
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from None
        return cls.from_dict(data, source=str(path))

    def save(self, path: str | Path) -> Path:
        from .io import write_json

        return write_json(path, self.to_dict())

    def coefficient_table(self) -> str:
        """A plain-text table of the non-zero coefficients with (n, m) and names."""
        rows = ["   j  (n, m)   name                      µm"]
        for j, v in enumerate(np.asarray(self.zernike_um)):
            if v != 0:
                n, m = nm_from_osa(j)
                rows.append(f"{j:4d}  ({n},{m:+d})  {_MODE_NAMES.get(j, ''):22s} {v:+9.4f}")
        return "\n".join(rows)


_MODE_NAMES = {
    0: "piston", 1: "vertical tilt", 2: "horizontal tilt", 3: "oblique astigmatism",
    4: "defocus", 5: "WTR/ATR astigmatism", 6: "oblique trefoil", 7: "vertical coma",
    8: "horizontal coma", 9: "horizontal trefoil", 10: "oblique quadrafoil",
    11: "oblique sec. astigmatism", 12: "spherical aberration", 13: "sec. astigmatism",
    14: "quadrafoil",
}


# ---------------------------------------------------------------------------------------------
# Presets (all at a 6 mm pupil, 550 nm)
# ---------------------------------------------------------------------------------------------
def _sphero_cyl(s, c, axis, pupil=6.0) -> dict[int, float]:
    return dict(enumerate(clinical.zernike_from_sphero_cylinder(s, c, axis, pupil)))


def aberration_free() -> Eye:
    """A diffraction-limited emmetrope (all coefficients zero)."""
    return Eye.from_coefficients({}, id="aberration-free", notes="all coefficients zero")


def myopia_3D() -> Eye:
    """A -3.00 D simple myope: c(2,0) = 3·3²/(4√3) = +3.897 µm (Thibos et al. 2004 power vectors)."""
    return Eye.from_coefficients(_sphero_cyl(-3.0, 0.0, 0.0), id="myopia-3D", notes="-3.00 DS")


def astigmatism() -> Eye:
    """Plano / -1.50 DC x 180 with-the-rule astigmatism (J0 = +0.75 D, c(2,2) = -0.689 µm)."""
    return Eye.from_coefficients(_sphero_cyl(0.0, -1.5, 180.0), id="astigmatism", notes="pl / -1.50 x 180")


def keratoconus() -> Eye:
    """Keratoconus-like eye: dominant negative vertical coma (inferior cone) with trefoil.

    Magnitudes at 6 mm follow the moderate-keratoconus group of Maeda et al. 2002 (IOVS 43:3,
    coma-like RMS ~1–2 µm, about 2.5x trefoil) and Alió & Shabayek 2006 (primary coma > 1 µm in
    grade II): c(3,-1) = -1.6 µm, c(3,-3) = -0.6 µm, plus -2.00/-2.00 x 30 of irregular refraction
    and a little negative spherical aberration. Illustrative, not a particular patient.
    """
    c = _sphero_cyl(-2.0, -2.0, 30.0)
    c.update({(3, -1): -1.6, (3, -3): -0.6, (3, 1): 0.3, (4, 0): -0.15})
    return Eye.from_coefficients(c, id="keratoconus", notes="keratoconus-like: large vertical coma, trefoil")


def lasik_pre() -> Eye:
    """Before myopic LASIK: -4.00 DS with population-typical higher orders at 6 mm.

    Higher orders from the Indiana Aberration Study means (Thibos, Hong, Bradley & Cheng 2002):
    c(4,0) = +0.094 µm, c(3,-1) = -0.032 µm, c(3,-3) = -0.021 µm.
    """
    c = _sphero_cyl(-4.0, -0.5, 175.0)
    c.update({(4, 0): 0.094, (3, -1): -0.032, (3, -3): -0.021})
    return Eye.from_coefficients(c, id="lasik-pre", notes="-4.00 / -0.50 x 175 before LASIK")


def lasik_post() -> Eye:
    """After myopic LASIK (same eye): refraction corrected, spherical aberration and coma induced.

    Moreno-Barriuso et al. 2001 (IOVS 42:1396) and Oshika et al. 1999 found spherical aberration
    rising about fourfold after a -4 D correction and coma rising with decentration:
    c(4,0) = +0.40 µm, c(3,-1) = -0.20 µm, residual +0.25 DS.
    """
    c = _sphero_cyl(0.25, 0.0, 0.0)
    c.update({(4, 0): 0.40, (3, -1): -0.20, (3, -3): -0.05, (3, 1): 0.08})
    return Eye.from_coefficients(c, id="lasik-post", notes="after -4.00 D LASIK")


PRESETS: dict[str, Callable[[], Eye]] = {
    "aberration-free": aberration_free,
    "myopia-3D": myopia_3D,
    "astigmatism": astigmatism,
    "keratoconus": keratoconus,
    "lasik-pre": lasik_pre,
    "lasik-post": lasik_post,
}


def preset(name: str) -> Eye:
    """One of :data:`PRESETS` by name."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown eye preset {name!r}; choose from {sorted(PRESETS)}") from None

