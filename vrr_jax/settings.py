r"""Settings objects: every default of the PSFs, the renderer and the fitter, written once.

Three frozen dataclasses hold the knobs (not the data, not the viewing geometry):

* :class:`PSFSettings` — how depth PSFs are computed (:func:`vrr_jax.psf.psf_stack`);
* :class:`RenderSettings` — how layers are planned, blurred and composited
  (:func:`vrr_jax.render.render`), with a :class:`PSFSettings` inside (``.psf``);
* :class:`FitSettings` — the inverse fit (:class:`vrr_jax.inverse.ImageFitter`), with the
  :class:`RenderSettings` of its forward model inside (``.render``).

Constructing one validates every field, so a bad value fails at the call that named it, and an
unknown keyword fails with a suggestion (``fil_hidden`` → "did you mean 'fill_hidden'?").
The configs (:mod:`vrr_jax.config`), the CLI flags and the Python functions all build these
objects, and every output that depends on them records ``to_dict()``.

``AUTO`` is a typed choice, not a string: a field that :mod:`vrr_jax.auto` may choose is typed
``X | Auto`` and holds either a value or the singleton ``AUTO``. The string ``"auto"`` (from YAML,
the command line or a keyword) is accepted on construction and stored as ``AUTO``.

Flat names. The functions of the package take the settings either as an object (``settings=``)
or as flat keywords, and the config sections and CLI flags use the same flat names: a
:class:`PSFSettings` field is spelled ``psf_<field>`` when the bare name would be ambiguous
(``psf_method``, ``psf_size``) and as itself otherwise (``n_rays``, ``pupil_samples``, …); the
fields of an enclosing object keep their names. :meth:`RenderSettings.replace_flat` /
:meth:`FitSettings.replace_flat` map flat keywords onto a copy.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import numbers
import typing
from typing import Literal

from .error_model import MIN_TAIL_DOF

__all__ = ["AUTO", "Auto", "is_auto", "SettingsError", "PSFSettings", "RenderSettings", "FitSettings",
           "DEFAULT_RAYS", "FIT_RAYS", "MAX_LAYERS", "PSF_FLAT_NAMES", "POSTERIOR_MOVES", "LIMITS", "MAX_CHAIN_STEPS",
           "MAX_WALKERS", "MAX_POPULATION", "CALIBRATED_ERROR_MODEL", "DEFAULT_UNMODELLED_ORDERS",
           "default_walkers"]


class Auto:
    """The typed choice "let :mod:`vrr_jax.auto` pick this". One instance, :data:`AUTO`."""

    _instance: "Auto | None" = None

    def __new__(cls):
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "AUTO"

    def __str__(self) -> str:
        return "auto"

    def __reduce__(self):
        return (Auto, ())


AUTO = Auto()


def is_auto(value) -> bool:
    return value is AUTO


class SettingsError(ValueError):
    """A settings value that does not validate; ``field`` is the flat name of the offending field."""

    def __init__(self, message: str, field: str = ""):
        super().__init__(message)
        self.field = field


DEFAULT_RAYS = {"histogram": 1_000_000, "splat": 100_000}  # n_rays=None
FIT_RAYS = 20_000  # splat rays of the fitting model (per PSF; a fit evaluates hundreds of them)
MAX_LAYERS = 24
PSF_METHODS = ("histogram", "splat", "wave")
FIT_PSF_METHODS = ("wave", "splat")  # differentiable; or AUTO
POSTERIOR_MOVES = ("laplace", "de", "stretch")  # vrr_jax.posterior.sample_posterior's named moves (default first)
PSF_FLAT_NAMES = {"method": "psf_method", "size": "psf_size"}  # PSFSettings field -> flat name

# Upper bounds of every count (flat names), so that no setting asks for unbounded work or memory: a
# 2047-pixel PSF spans 34° at 1 arcmin/pixel, 10⁸ rays per PSF take minutes, 4096² pupil samples a
# 128 MiB complex field, 10⁴ solver steps hours.
LIMITS = {"n_rays": 100_000_000, "psf_size": 2047, "pupil_samples": 4096, "oversample": 16, "splat_supersample": 16,
          "max_layers": 512, "fill_downsample": 64, "size_classes": 64, "layer_chunk": 1024, "n_max": 10,
          "max_steps": 10_000, "tile_px": 4096, "refine_supersample": 16,
          "sharp_supersample": 8, "unmodelled_orders": 4}
MAX_CHAIN_STEPS = 1_000_000  # a posterior's step budget (sampling.n_steps, vrr sample --steps)
MAX_WALKERS = 4096  # emcee walkers (sampling.n_walkers, vrr sample --walkers)
# (λ, ν, f): the σ multiplier, the Student-t's degrees of freedom and the floor (µm) that
# uncertainty_scale / uncertainty_tail_dof / uncertainty_floor_um = AUTO take, per (sharp_supersample,
# unmodelled_orders), calibrated on the errors of the independent camera generator's fits at 96² and
# 128² given a sharp image of that pitch and that model-discrepancy term (experiments/
# discrepancy_calibration.py [--sharp-supersample K] [--unmodelled-orders K]; tests/test_error_model.py
# holds the table to the committed fits): the most likely floored Student-t (σ² = λ² σ²_fit + f²) among
# those whose 68% / 95% intervals and 3σ bound meet the camera-photo targets on every step of the
# generator, or, where none does, the most likely Student-t without a floor. A sharp_supersample
# between two entries takes the coarser one's. A pair not in the table has no AUTO.
CALIBRATED_ERROR_MODEL = {(1, 0): (2.9, 4.5, 0.0), (2, 0): (2.19, 3.49, 0.0), (2, 2): (1.35, 3.0, 0.007),
                          (4, 2): (1.45, 4.0, 0.0015)}
# unmodelled_orders = AUTO, per sharp_supersample: the orders above n_max whose population size enters
# the error bars. 0 at k = 1, where the pixel model's own error dominates (not measured with them).
DEFAULT_UNMODELLED_ORDERS = {1: 0, 2: 2}
MIN_DEFAULT_WALKERS = 32  # the walkers of n_walkers=None, unless the fit has more than 16 parameters
MAX_POPULATION = 10_000  # eyes of one population run (eye.population_size)


def default_walkers(n_parameters: int) -> int:
    """The ensemble of ``n_walkers=None``: 32 walkers, or 2 per parameter where that is more (emcee's
    minimum is 2 × the parameters; a camera-blur fit of ``n_max=4`` has 17)."""
    return max(MIN_DEFAULT_WALKERS, 2 * int(n_parameters))


def _unknown(owner: str, names, allowed) -> None:
    bad = [n for n in names if n not in allowed]
    if bad:
        close = difflib.get_close_matches(bad[0], list(allowed), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise TypeError(f"{owner} has no setting {bad[0]!r}{hint}; settings: {', '.join(sorted(allowed))}")


def _settings(cls):
    """A frozen, keyword-only dataclass whose constructor rejects unknown names with a suggestion."""
    cls = dataclasses.dataclass(frozen=True, kw_only=True)(cls)
    init = cls.__init__
    names = tuple(f.name for f in dataclasses.fields(cls))

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        if args:
            raise TypeError(f"{cls.__name__} takes keyword arguments only")
        _unknown(cls.__name__, kwargs, names)
        init(self, **kwargs)

    cls.__init__ = __init__
    return cls


class _Base:
    def replace(self, **changes):
        """A copy with ``changes`` (validated; unknown names fail with a suggestion)."""
        _unknown(type(self).__name__, changes, [f.name for f in dataclasses.fields(self)])
        return dataclasses.replace(self, **changes)

    _change = replace  # how `of` applies keywords: field names here, flat names where a class nests settings

    @classmethod
    def of(cls, settings=None, **changes):
        """``settings`` (None: the defaults) with ``changes`` — what a function taking ``settings=`` and
        keywords uses (``PSFSettings``: its field names; ``RenderSettings`` / ``FitSettings``: flat names)."""
        base = cls() if settings is None else settings
        return base._change(**changes) if changes else base

    def to_dict(self) -> dict:
        """JSON/YAML-ready: ``AUTO`` → ``"auto"``, infinities → ``"inf"``, tuples → lists."""
        def clean(x):
            if x is AUTO:
                return "auto"
            if isinstance(x, _Base):
                return x.to_dict()
            if isinstance(x, float) and math.isinf(x):
                return "inf" if x > 0 else "-inf"
            if isinstance(x, (tuple, list)):
                return [clean(v) for v in x]
            return x

        return {f.name: clean(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: dict):
        """Inverse of :meth:`to_dict` (nested settings included)."""
        if not isinstance(data, dict):
            raise SettingsError(f"{cls.__name__}: expected a mapping, got {data!r}")
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for name, value in data.items():
            kind = hints.get(name)
            if isinstance(kind, type) and issubclass(kind, _Base):
                value = kind.from_dict(value)
            kwargs[name] = value
        return cls(**kwargs)

    def _set(self, name, value):
        object.__setattr__(self, name, value)

    def _auto(self, name: str, allowed: bool) -> bool:
        """Turn ``"auto"`` into ``AUTO``; True when the field is AUTO. Refuses it where not allowed."""
        value = getattr(self, name)
        if isinstance(value, str) and value == "auto":
            self._set(name, AUTO)
            value = AUTO
        if value is AUTO and not allowed:
            raise SettingsError(f"{self._flat(name)}: 'auto' is not a choice here", self._flat(name))
        return value is AUTO

    def _flat(self, name: str) -> str:
        return name

    def _fail(self, name: str, expected: str):
        flat = self._flat(name)
        raise SettingsError(f"{flat}: expected {expected}, got {getattr(self, name)!r}", flat)

    def _wavelengths(self, name: str, lo: float, hi: float, what: str) -> bool:
        """An optional list of wavelengths (nm) in [lo, hi], stored as a tuple; True when given."""
        v = getattr(self, name)
        if v is None:
            return False
        try:
            lams = tuple(float(x) for x in v)
        except (TypeError, ValueError):
            self._fail(name, f"a list of wavelengths in nm{what}")
        if not lams or not all(math.isfinite(x) and lo <= x <= hi for x in lams):
            self._fail(name, f"finite wavelengths in [{lo:g}, {hi:g}] nm{what}")
        self._set(name, lams)
        return True

    def _int(self, name: str, minimum: int, *, optional: bool = True) -> None:
        """An integer (Python's or NumPy's, or an integral float) in ``[minimum, LIMITS[name]]``: every
        count has an upper bound that keeps the work finite (:data:`LIMITS`)."""
        v = getattr(self, name)
        if v is None and optional:
            return
        top = LIMITS.get(self._flat(name))
        ok = (not isinstance(v, bool) and isinstance(v, numbers.Real) and math.isfinite(v) and int(v) == v
              and v >= minimum and (top is None or v <= top))
        if not ok:
            span = f"an integer >= {minimum}" if top is None else f"an integer in [{minimum}, {top:,}]"
            self._fail(name, span + (" (or None)" if optional else ""))
        self._set(name, int(v))

    def _number(self, name: str, *, optional: bool = False, allow_zero: bool = False, allow_inf: bool = False) -> None:
        v = getattr(self, name)
        if v is None and optional:
            return
        ok = (not isinstance(v, bool) and isinstance(v, numbers.Real)
              and (v >= 0 if allow_zero else v > 0) and (math.isfinite(v) or (allow_inf and v == math.inf)))
        if not ok:
            self._fail(name, ("a non-negative" if allow_zero else "a positive") + " number"
                       + (" (inf allowed)" if allow_inf else "") + (" or None" if optional else ""))
        self._set(name, float(v))

    def _choice(self, name: str, choices) -> None:
        if getattr(self, name) not in choices:
            self._fail(name, "one of " + ", ".join(repr(c) for c in choices))

    def _flag(self, name: str) -> None:
        if not isinstance(getattr(self, name), bool):
            self._fail(name, "true or false")


@_settings
class PSFSettings(_Base):
    """How depth PSFs are computed (:func:`vrr_jax.psf.psf_stack`; the methods and knobs are
    documented in :mod:`vrr_jax.psf`).

    ``method``: ``"histogram"`` (fast, not differentiable), ``"splat"`` (differentiable rays),
    ``"wave"`` (diffraction) or ``AUTO``. ``n_rays``: rays per PSF (None: ``DEFAULT_RAYS`` of the
    method; ``AUTO``). ``size``: odd grid in pixels (None: holds ≥ 99.9% of the energy).
    ``pupil_samples`` (wave; None: from the wavefront's steepness), ``oversample`` (wave: midpoint
    rule instead of exact pixel integration), ``splat_supersample`` (None:
    :func:`~vrr_jax.psf.splat_supersample_for`), ``sampling`` of the pupil rays,
    ``stiles_crawford`` apodisation, ``wavelengths_nm`` + ``spectral_weights`` (wave:
    polychromatic with the eye's chromatic defocus), and what to do when the grid clips energy
    (``on_clip`` above ``clip_tolerance``) or rays are too few (``noise_tolerance``).
    ``trace_allowance_mrad``: under ``jax.jit`` / ``grad`` with ``size=None``, the ray angle the grid
    allows the eye beyond the depths' defocus (10 mrad: every preset but lasik-pre and keratoconus;
    an eye beyond it raises inside the program).
    """

    method: Literal["histogram", "splat", "wave"] | Auto = "histogram"
    n_rays: int | Auto | None = None
    size: int | None = None
    pupil_samples: int | None = None
    oversample: int | None = None
    splat_supersample: int | None = None
    sampling: Literal["stratified", "random", "grid"] = "stratified"
    stiles_crawford: bool = False
    wavelengths_nm: tuple[float, ...] | None = None
    spectral_weights: tuple[float, ...] | None = None
    on_clip: Literal["warn", "raise", "ignore"] = "warn"
    clip_tolerance: float = 1e-3
    noise_tolerance: float = 0.25
    trace_allowance_mrad: float = 10.0  # size=None under jit/grad: ray angle allowed for the (traced) eye

    def _flat(self, name: str) -> str:
        return PSF_FLAT_NAMES.get(name, name)

    def __post_init__(self):
        if not self._auto("method", True):
            self._choice("method", PSF_METHODS)
        if not self._auto("n_rays", True):
            self._int("n_rays", 16)
        self._int("size", 3)
        if self.size is not None and self.size % 2 == 0:  # the PSF's centre is its middle pixel
            self._fail("size", "an odd integer >= 3 (or None)")
        self._int("pupil_samples", 16)
        self._int("oversample", 1)
        self._int("splat_supersample", 1)
        self._choice("sampling", ("stratified", "random", "grid"))
        self._flag("stiles_crawford")
        self._choice("on_clip", ("warn", "raise", "ignore"))
        self._number("clip_tolerance", allow_zero=True)
        self._number("noise_tolerance")
        self._number("trace_allowance_mrad")
        if self.trace_allowance_mrad > 1000:
            self._fail("trace_allowance_mrad", "a positive number of mrad up to 1000")
        if self._wavelengths("wavelengths_nm", 300, 1100, ""):
            if self.method not in ("wave", AUTO):
                raise SettingsError(f"wavelengths_nm (polychromatic PSFs) needs psf_method='wave', got "
                                    f"{self.method!r}", "wavelengths_nm")
        lams, weights = self.wavelengths_nm, self.spectral_weights
        if weights is not None:
            try:
                weights = tuple(float(w) for w in weights)
            except (TypeError, ValueError):
                self._fail("spectral_weights", "a list of weights")
            if (lams is None or len(weights) != len(lams) or not all(math.isfinite(w) and w >= 0 for w in weights)
                    or sum(weights) <= 0):
                raise SettingsError(f"spectral_weights must be finite, non-negative, one per wavelength "
                                    f"(wavelengths_nm) and not all zero, got {list(weights)}", "spectral_weights")
            self._set("spectral_weights", weights)

    @property
    def rays(self) -> int:
        """The number of rays a ray method traces (``n_rays`` or the method's default)."""
        return DEFAULT_RAYS[self.method] if self.n_rays is None else int(self.n_rays)


@_settings
class RenderSettings(_Base):
    """How a scene is split into layers, blurred and composited (:mod:`vrr_jax.render`).

    ``psf``: the :class:`PSFSettings` of the layers' PSFs. ``layer_spacing_D``: dioptric layer
    spacing (None: θ/p, :func:`vrr_jax.layers.default_spacing_D`; ``AUTO``), at most
    ``max_layers``; ``exact_depths`` gives a scene with few distinct depths one layer at each;
    ``soft_layers`` (tent weights between layers), ``normalize`` and ``fill_hidden`` are the
    occlusion fixes; ``fill_downsample`` the pull-push fill's working scale; ``crop_layers``
    blurs each layer on its support padded by the PSF's reach (:mod:`vrr_jax.crops`; off: the
    whole frame, same image), in at most ``size_classes`` compiled shapes; ``layer_chunk`` layers
    per compiled call (None: chosen to bound memory); ``tolerance``: what ``AUTO`` fields must
    meet (RMS error relative to the image contrast). ``channel_wavelengths_nm``: one wavelength per
    image channel (e.g. ``(610, 550, 465)`` for R, G, B): each channel is rendered with its own PSFs,
    shifted by the eye's longitudinal chromatic aberration from the measurement wavelength (and
    diffracting at its own wavelength with ``psf_method="wave"``); None: one PSF for every channel.
    ``channel_tca_arcmin``: with ``channel_wavelengths_nm``, the eye's transverse chromatic aberration
    as each channel's image offset ``(right, up)`` in arcmin, flattened ``(x₁, y₁, x₂, y₂, …)`` —
    rendered as a wavefront tilt of that channel (:func:`vrr_jax.render.tilt_for_image_shift`).
    """

    psf: PSFSettings = dataclasses.field(default_factory=PSFSettings)
    layer_spacing_D: float | Auto | None = None
    max_layers: int = MAX_LAYERS
    soft_layers: bool = True
    exact_depths: bool = True
    normalize: bool = True
    fill_hidden: bool = True
    fill_downsample: int = 4
    crop_layers: bool = True
    size_classes: int = 4
    layer_chunk: int | None = None
    tolerance: float = 0.005
    channel_wavelengths_nm: tuple[float, ...] | None = None
    channel_tca_arcmin: tuple[float, ...] | None = None

    def __post_init__(self):
        if not isinstance(self.psf, PSFSettings):
            self._fail("psf", "a PSFSettings")
        if not self._auto("layer_spacing_D", True):
            self._number("layer_spacing_D", optional=True)
        self._int("max_layers", 1, optional=False)
        for name in ("soft_layers", "exact_depths", "normalize", "fill_hidden", "crop_layers"):
            self._flag(name)
        self._int("fill_downsample", 1, optional=False)
        self._int("size_classes", 1, optional=False)
        self._int("layer_chunk", 1)
        self._number("tolerance")
        if self._wavelengths("channel_wavelengths_nm", 380, 780, ", one visible wavelength per image channel"):
            if self.psf.wavelengths_nm is not None:
                raise SettingsError("channel_wavelengths_nm gives each channel its wavelength; it excludes the "
                                    "broadband wavelengths_nm", "channel_wavelengths_nm")
        if self.channel_tca_arcmin is not None:
            try:
                tca = tuple(float(v) for v in self.channel_tca_arcmin)
            except (TypeError, ValueError):
                self._fail("channel_tca_arcmin", "a list of numbers (arcmin), x and y per channel")
            lams = self.channel_wavelengths_nm
            if lams is None or len(tca) != 2 * len(lams) or not all(math.isfinite(v) for v in tca):
                self._fail("channel_tca_arcmin", "finite (x, y) offsets in arcmin for each channel of "
                           "channel_wavelengths_nm, flattened (x1, y1, x2, y2, ...)")
            self._set("channel_tca_arcmin", tca)

    @property
    def uses_auto(self) -> bool:
        return AUTO in (self.psf.method, self.psf.n_rays, self.layer_spacing_D)

    @classmethod
    def flat_names(cls) -> tuple[str, ...]:
        own = tuple(f.name for f in dataclasses.fields(cls) if f.name != "psf")
        return own + tuple(PSF_FLAT_NAMES.get(f.name, f.name) for f in dataclasses.fields(PSFSettings))

    def replace_flat(self, **flat) -> "RenderSettings":
        """A copy with flat-named changes (``psf_method=``, ``n_rays=``, ``max_layers=`` …)."""
        _unknown(type(self).__name__, flat, self.flat_names() + ("psf",))
        psf_names = {PSF_FLAT_NAMES.get(f.name, f.name): f.name for f in dataclasses.fields(PSFSettings)}
        psf_changes = {psf_names[k]: v for k, v in flat.items() if k in psf_names}
        own = {k: v for k, v in flat.items() if k not in psf_names}
        psf = own.pop("psf", self.psf)
        return dataclasses.replace(self, psf=psf.replace(**psf_changes) if psf_changes else psf, **own)

    _change = replace_flat

    def flat(self) -> dict:
        """The flat-named fields (the inverse of :meth:`replace_flat`)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "psf"}
        out.update({PSF_FLAT_NAMES.get(f.name, f.name): getattr(self.psf, f.name) for f in dataclasses.fields(PSFSettings)})
        return out


def _fit_render_default() -> RenderSettings:
    """The fit's forward model: one window size class (``size_classes=1``; the layers still cropped to
    the largest one's support). The fit's frames are small and it compiles a Jacobian through every
    layer, so fewer shapes pay more than tighter crops: the 256² room fit compiled 1.8 s sooner and
    ran a second photo 0.8 s slower; a 24-layer 48×64 splat fit compiled each solve in 6.6 s against
    12 s (BENCHMARKS, "Compilation of the fit")."""
    return RenderSettings(psf=PSFSettings(method=AUTO, n_rays=FIT_RAYS), size_classes=1)


@_settings
class FitSettings(_Base):
    """The inverse fit (:mod:`vrr_jax.inverse`, whose docstring states the model).

    ``n_max``: highest radial order fitted (c_3 … c_J−1). ``render``: the forward model's
    :class:`RenderSettings`; its ``psf.method`` is ``AUTO`` (wave optics where the pupil grid
    stays ≤ ``FIT_WAVE_MAX_PUPIL_SAMPLES``, else splat), ``"wave"`` or ``"splat"``, its
    ``psf.size`` None = from the scene's largest blur plus ``aberration_mrad``; by default one window
    size class (``size_classes=1``: fewer shapes to compile through the Jacobian).
    ``noise_sigma`` (None: fitted) and ``noise_model``; the solver's ``max_steps``, ``rtol``,
    ``atol``; ``twin_tolerance`` (NLL difference under which two minima are "equally good");
    ``covariance`` (``"robust"`` | ``"fisher"`` | ``"hessian"``) with ``tile_px`` tiles for the
    sandwich; ``aberration_mrad``: the ray-angle allowance for the unknown eye (PSF grid, wave
    pupil grid, trust masks); ``border`` / ``depth_edges``: the trust masks;
    ``refine_supersample``: the splat's polishing deposit grid (None: ``splat_supersample_for``);
    ``wavelength_nm`` of the fitted eye; ``restart_on_misfit``: when the best solve is flagged misfit,
    one more solve from a typical eye (:func:`vrr_jax.population.typical_eye_um`).
    The camera (:mod:`vrr_jax.camera`): ``camera_blur`` ``"fit"`` (a Gaussian's variance, a
    nuisance parameter), ``"off"``, or ``"auto"`` (fitted unless a measured camera PSF/MTF is given);
    ``camera_crosstalk`` ``"fit"`` (the sensor's nearest-neighbour crosstalk, its kernel's variance a
    second nuisance parameter: :func:`vrr_jax.camera.crosstalk_transfer`) or ``"off"`` (default: the
    error model's calibrations were made without it; BENCHMARKS, "The sensor's crosstalk");
    ``sharp_pixels`` ``"integrated"`` (the sharp image's pixels integrate light, as a photo's do: one
    pixel sinc is divided out of the pixel-integrated PSFs) or ``"point"`` (point samples);
    ``sharp_supersample`` k: the sharp image and depth map hold k × k pixels per photo pixel (a
    target known finer than the camera samples it); the model renders at that pitch and integrates
    over each photo pixel, so it makes the photo's aliasing too (≈ k² the work; :mod:`vrr_jax.inverse`);
    a target at 4× the photo's pitch also removes most of the eye-specific biases that k = 2 leaves
    (BENCHMARKS, "The tail is the sharp image's resolution"; ≈ 3× k = 2's fit time);
    ``model_discrepancy`` ``"spread"`` (the intervals include the spread of the answer across the
    plausible forward models: :mod:`vrr_jax.inverse`, "Model discrepancy") or ``"off"``, each
    alternative's difference taken as ``discrepancy_scale`` σ — among them ``unmodelled_orders``: the
    radial orders n_max + 1 … n_max + that many, which the fit leaves out, at their size in the
    built-in population (:func:`vrr_jax.population.unmodelled_orders_covariance`, the table ends at
    order 6; 0: none; ``AUTO``: :data:`DEFAULT_UNMODELLED_ORDERS`, 2 with a finer sharp image, else 0),
    which also moves the answer by what the photo says about them; with ``"spread"`` the covariance is
    then multiplied by ``uncertainty_scale``² and ``uncertainty_floor_um``² added to each
    coefficient's variance, and the intervals are those of a Student-t with ``uncertainty_tail_dof``
    degrees of freedom (> 2; None: Gaussian) whose standard deviation is the reported σ
    (:mod:`vrr_jax.error_model`); ``AUTO`` (all three defaults; the floor only with λ ``AUTO``):
    :data:`CALIBRATED_ERROR_MODEL` for the ``sharp_supersample`` — calibrated on the independent camera
    generator's photos at 96² and 128² (BENCHMARKS, "Model error"; :meth:`error_model`);
    ``symmetry_starts``: also start from the point reflection and the x / y mirrors of the answer.
    """

    n_max: int = 4
    render: RenderSettings = dataclasses.field(default_factory=_fit_render_default)
    noise_sigma: float | None = None
    noise_model: Literal["gaussian", "poisson"] = "gaussian"
    max_steps: int = 100
    rtol: float = 1e-3
    atol: float = 1e-3
    twin_tolerance: float = 1.0
    covariance: Literal["robust", "fisher", "hessian"] = "robust"
    tile_px: int = 8
    aberration_mrad: float = 3.0
    border: Literal["auto", "keep"] = "auto"
    depth_edges: Literal["exclude", "keep"] = "exclude"
    refine_supersample: int | None = None
    wavelength_nm: float = 550.0
    restart_on_misfit: bool = True
    camera_blur: Literal["auto", "fit", "off"] = "auto"
    camera_crosstalk: Literal["fit", "off"] = "off"
    sharp_pixels: Literal["integrated", "point"] = "integrated"
    sharp_supersample: int = 1
    model_discrepancy: Literal["spread", "off"] = "spread"
    discrepancy_scale: float = 1.0
    unmodelled_orders: int | Auto = AUTO  # AUTO: DEFAULT_UNMODELLED_ORDERS of the sharp_supersample
    uncertainty_scale: float | Auto = AUTO  # σ multiplier λ = s·√(ν/(ν−2)); AUTO: CALIBRATED_ERROR_MODEL
    uncertainty_floor_um: float | Auto = AUTO  # f (µm), added in quadrature; AUTO: CALIBRATED_ERROR_MODEL
    uncertainty_tail_dof: float | Auto | None = AUTO  # ν (heavy tails); None: Gaussian; AUTO: as λ
    symmetry_starts: bool = True

    def __post_init__(self):
        self._int("n_max", 2, optional=False)
        if not isinstance(self.render, RenderSettings):
            self._fail("render", "a RenderSettings")
        psf = self.render.psf
        if psf.method not in FIT_PSF_METHODS + (AUTO,):
            raise SettingsError(f"psf_method: expected 'auto', 'wave' or 'splat' (differentiable), got "
                                f"{psf.method!r}", "psf_method")
        if psf.n_rays is AUTO or self.render.layer_spacing_D is AUTO:
            raise SettingsError("n_rays / layer_spacing_D: 'auto' is a rendering choice; a fit needs fixed values",
                                "n_rays" if psf.n_rays is AUTO else "layer_spacing_D")
        self._number("noise_sigma", optional=True)
        self._choice("noise_model", ("gaussian", "poisson"))
        self._int("max_steps", 1, optional=False)
        self._number("rtol")
        self._number("atol")
        self._number("twin_tolerance", allow_zero=True)
        self._choice("covariance", ("robust", "fisher", "hessian"))
        self._int("tile_px", 1, optional=False)
        self._number("aberration_mrad", allow_zero=True)
        self._flag("restart_on_misfit")
        self._choice("border", ("auto", "keep"))
        self._choice("depth_edges", ("exclude", "keep"))
        self._int("refine_supersample", 1)
        self._number("wavelength_nm")
        self._choice("camera_blur", ("auto", "fit", "off"))
        self._choice("camera_crosstalk", ("fit", "off"))
        self._choice("sharp_pixels", ("integrated", "point"))
        self._int("sharp_supersample", 1, optional=False)
        self._choice("model_discrepancy", ("spread", "off"))
        self._number("discrepancy_scale")
        if not self._auto("unmodelled_orders", True):
            self._int("unmodelled_orders", 0, optional=False)
        if not self._auto("uncertainty_scale", True):
            self._number("uncertainty_scale")
        if not self._auto("uncertainty_floor_um", True):
            self._number("uncertainty_floor_um", allow_zero=True)
        if not self._auto("uncertainty_tail_dof", True):
            self._number("uncertainty_tail_dof", optional=True)
        if self.uncertainty_tail_dof not in (None, AUTO) and self.uncertainty_tail_dof <= MIN_TAIL_DOF:
            self._fail("uncertainty_tail_dof", f"a number > {MIN_TAIL_DOF:g} (a Student-t with finite variance) "
                                               "or None (Gaussian)")
        self._flag("symmetry_starts")

    def resolved_unmodelled_orders(self) -> int:
        """``unmodelled_orders`` with ``AUTO`` resolved: :data:`DEFAULT_UNMODELLED_ORDERS` of this
        ``sharp_supersample`` (k ≥ 3: k = 2's)."""
        if self.unmodelled_orders is not AUTO:
            return self.unmodelled_orders
        return DEFAULT_UNMODELLED_ORDERS[min(self.sharp_supersample, max(DEFAULT_UNMODELLED_ORDERS))]

    def error_model(self) -> tuple[float, float | None, float]:
        """``(uncertainty_scale, uncertainty_tail_dof, uncertainty_floor_um)`` with ``AUTO`` resolved:
        the calibration of :data:`CALIBRATED_ERROR_MODEL` for this ``unmodelled_orders`` and the largest
        calibrated ``sharp_supersample`` not above this one; a pair without one is refused by name
        (give the values). An ``AUTO`` floor goes with an ``AUTO`` λ (they are calibrated together):
        with λ given it is 0."""
        lam, nu, floor = self.uncertainty_scale, self.uncertainty_tail_dof, self.uncertainty_floor_um
        if lam is not AUTO and nu is not AUTO:
            return lam, nu, 0.0 if floor is AUTO else floor
        orders = self.resolved_unmodelled_orders() if self.model_discrepancy == "spread" else 0  # else unused
        calibrated_k = [a for a, b in CALIBRATED_ERROR_MODEL if a <= self.sharp_supersample and b == orders]
        if not calibrated_k:
            known = ", ".join(f"sharp_supersample={a} with unmodelled_orders={b}" for a, b in CALIBRATED_ERROR_MODEL)
            raise SettingsError(f"uncertainty_scale: 'auto' has no calibration for sharp_supersample="
                                f"{self.sharp_supersample} with unmodelled_orders={orders} (calibrated: {known}); "
                                "give uncertainty_scale and "
                                "uncertainty_tail_dof", "uncertainty_scale")
        c_lam, c_nu, c_floor = CALIBRATED_ERROR_MODEL[max(calibrated_k), orders]
        return (c_lam if lam is AUTO else lam, c_nu if nu is AUTO else nu,
                (c_floor if lam is AUTO else 0.0) if floor is AUTO else floor)

    @classmethod
    def flat_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls) if f.name != "render") + RenderSettings.flat_names()

    def replace_flat(self, **flat) -> "FitSettings":
        """A copy with flat-named changes (``n_max=``, ``psf_method=``, ``max_layers=`` …)."""
        _unknown(type(self).__name__, flat, self.flat_names() + ("render",))
        own_names = {f.name for f in dataclasses.fields(self)}
        render_changes = {k: v for k, v in flat.items() if k not in own_names}
        own = {k: v for k, v in flat.items() if k in own_names}
        render = own.pop("render", self.render)
        return dataclasses.replace(self, render=render.replace_flat(**render_changes) if render_changes else render,
                                   **own)

    _change = replace_flat

    def flat(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "render"}
        out.update(self.render.flat())
        return out

