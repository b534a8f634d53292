r"""Where an eye can focus: far point, accommodation amplitude and lag, and spectacle correction.

The renderer's ``focus_m`` is the eye's *accommodation*: ``A = 1/focus_m`` diopters of focusing
power on top of the refractive error its Zernike coefficients carry (a layer at vergence ``v`` is
defocused by ``A − v``; :mod:`vrr_jax.render`). What a person can do is narrower, and
:func:`focus_for` turns a *target* distance into that accommodation:

* **Far point.** Relaxed (``A = 0``) the eye is focused at the vergence ``v_far = −M`` (``M`` the
  spherical equivalent of the second-order refraction, :func:`vrr_jax.clinical.refraction`): a
  −4 D myope at 0.25 m, an emmetrope at infinity, a +2 D hyperope "beyond infinity" (−2 D).
* **Demand.** Focusing a target at vergence ``t = 1/target_m`` needs ``A = t − v_far = t + M``.
* **Range.** ``0 ≤ A ≤ amplitude``: a target beyond the far point is seen with the eye relaxed
  (a myope cannot relax past its far point), one nearer than the near point with all the
  amplitude there is. The amplitude defaults to Hofstetter's (1950) average for the age,
  ``18.5 − 0.30·age`` D (his minimum and maximum: ``15 − 0.25·age``, ``25 − 0.40·age``), never
  below 0; give ``amplitude_D`` to override.
* **Lag.** Real accommodation falls short of near demands: ``A = demand·(1 − lag_per_D)`` (0 by
  default; ~0.1–0.3 is typical of young adults at reading distance), before the range clamp.

:func:`corrected` adds a spectacle or contact-lens correction: the prescription's sphero-cylinder
is subtracted from the eye's second-order terms (vertex distance neglected; the default
prescription is the eye's own second-order refraction, a full correction). Higher-order terms stay.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .clinical import refraction, zernike_from_sphero_cylinder
from .eye import Eye

__all__ = ["Focus", "focus_for", "hofstetter_amplitude_D", "corrected"]


def hofstetter_amplitude_D(age_years: float, which: str = "average") -> float:
    """Hofstetter's (1950) accommodation amplitude for ``age_years``: ``"minimum"`` 15 − 0.25·age,
    ``"average"`` 18.5 − 0.30·age, ``"maximum"`` 25 − 0.40·age diopters (at least 0)."""
    if not (math.isfinite(age_years) and 0 <= age_years <= 120):
        raise ValueError(f"age_years must be between 0 and 120, got {age_years}")
    a, b = {"minimum": (15.0, 0.25), "average": (18.5, 0.30), "maximum": (25.0, 0.40)}[which]
    return max(0.0, a - b * age_years)


def _distance_m(vergence_D: float) -> float:
    """1/vergence in metres (inf at 0; negative: a virtual point behind the eye)."""
    return math.inf if abs(vergence_D) < 1e-12 else 1.0 / vergence_D


@dataclasses.dataclass(frozen=True)
class Focus:
    """What :func:`focus_for` decided. ``focus_m`` is what :func:`vrr_jax.render.render` takes (1 / the
    accommodation; ``inf`` relaxed). Distances in metres; a negative far point lies behind the eye
    (hyperopia: no real object is in focus relaxed)."""

    target_m: float
    focus_m: float
    accommodation_D: float
    demand_D: float
    amplitude_D: float
    far_point_m: float
    near_point_m: float
    limited_by: str | None  # None, "far point" (target beyond it) or "amplitude" (nearer than the near point)

    @property
    def residual_defocus_D(self) -> float:
        """Target vergence minus the vergence in focus (positive: the target is nearer than the focus)."""
        t = 0.0 if math.isinf(self.target_m) else 1.0 / self.target_m
        return t - (self.accommodation_D + (0.0 if math.isinf(self.far_point_m) else 1.0 / self.far_point_m))

    def as_dict(self) -> dict:
        return {k: ("inf" if isinstance(v, float) and math.isinf(v) else v) for k, v in dataclasses.asdict(self).items()}

    def __str__(self) -> str:
        why = "" if self.limited_by is None else f", limited by the {self.limited_by}"
        of = "" if math.isinf(self.amplitude_D) else f" of {self.amplitude_D:.2f} D"
        return (f"target {self.target_m:g} m: accommodation {self.accommodation_D:.2f} D{of} (demand {self.demand_D:.2f} D{why}); residual defocus {self.residual_defocus_D:+.2f} D")


def focus_for(eye: Eye, target_m: float, *, age_years: float | None = None, amplitude_D: float | None = None,
              lag_per_D: float = 0.0) -> Focus:
    """The accommodation ``eye`` brings to a target at ``target_m`` (module docstring): ``age_years``
    (Hofstetter's average amplitude) or ``amplitude_D`` bound it; with neither, only the far point
    does (an eye of unknown age focuses any target it can reach by accommodating: a myope's far
    point still limits it). ``lag_per_D`` the lag."""
    if not (target_m > 0):
        raise ValueError(f"target_m must be a positive distance (inf allowed), got {target_m}")
    if amplitude_D is None:
        amplitude_D = math.inf if age_years is None else hofstetter_amplitude_D(age_years)
    if not (amplitude_D >= 0):
        raise ValueError(f"amplitude_D must be a number >= 0 (inf: unlimited), got {amplitude_D}")
    if not (0.0 <= lag_per_D < 1.0):
        raise ValueError(f"lag_per_D must be in [0, 1), got {lag_per_D}")
    m = refraction(np.asarray(eye.zernike_um), eye.pupil_diameter_mm).M
    v_far = -m
    t = 0.0 if math.isinf(target_m) else 1.0 / target_m
    demand = t - v_far
    response = demand * (1.0 - lag_per_D) if demand > 0 else demand
    accommodation = min(max(response, 0.0), amplitude_D)
    limited = "far point" if demand < -1e-9 else "amplitude" if response > amplitude_D + 1e-9 else None
    return Focus(float(target_m), _distance_m(accommodation), float(accommodation), float(demand), float(amplitude_D),
                 _distance_m(v_far), _distance_m(v_far + amplitude_D), limited)


def corrected(eye: Eye, sphere_D: float | None = None, cylinder_D: float = 0.0, axis_deg: float = 0.0) -> Eye:
    """``eye`` behind a spectacle / contact lens of ``sphere_D`` / ``cylinder_D`` × ``axis_deg`` (default:
    the eye's own second-order refraction — a full correction): the lens's sphero-cylinder is
    subtracted from the second-order terms; vertex distance neglected, higher orders untouched."""
    z = np.array(eye.zernike_um, dtype=np.float64)
    if sphere_D is None:
        r = refraction(z, eye.pupil_diameter_mm)
        sphere_D, cylinder_D, axis_deg = r.sphere, r.cylinder, r.axis_deg
    lens = zernike_from_sphero_cylinder(sphere_D, cylinder_D, axis_deg, eye.pupil_diameter_mm)
    z = np.pad(z, (0, max(0, 6 - z.size)))
    z[:6] -= lens
    notes = (eye.notes + "; " if eye.notes else "") + f"corrected by {sphere_D:+.2f} DS / {cylinder_D:+.2f} DC x {axis_deg:.0f}"
    return dataclasses.replace(eye.with_zernike(z), notes=notes)
