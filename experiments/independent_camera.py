"""Photos of layered scenes seen through an eye and taken by a camera, written from the physics with
no vrr_jax code at all (NumPy, SciPy, scikit-image and jax.numpy as an array library only): the
independent generator of the camera-photo issue, for fits whose accuracy and coverage are claimed.

What it does, and how it differs from the fitting model at every step:

* **Scene** — fronto-parallel textured planes (scikit-image sample images none of vrr_jax's scenes or
  ``camera-photos-v1`` use), each with an analytic outline (rectangle, ellipse, a frame with a hole),
  continuing behind the planes in front (true hidden surfaces), defined on a grid ``FINE`` = 4×
  finer than the sensor; linear light (the sRGB transfer function written out here).
* **Eye** — the ray through pupil point u (mm) lands at angle ``+∇W_total(u)`` (mrad), W_total the
  eye's Zernike wavefront (OSA/ANSI, evaluated here from the radial-polynomial formula, gradients by
  central differences) plus the plane's defocus ``(1/focus − 1/depth)·u``; drawn in the subject's
  frame (x mirrored): a ray displaces the plane by ``(−gx, −gy)`` (columns, rows up). Pupil points
  are jittered-stratified over the disc (concentric squares), ``n_rays`` of them.
* **Exact occlusion** — per ray, every plane is shifted by its own angle (bilinear on the fine grid)
  and composited front to back with its outline; the photo is the mean over rays.
* **Diffraction** — the Airy pattern of the aberration-free circular pupil (``2 J1(v)/v``², SciPy's
  Bessel function), integrated over each fine pixel by 5×5 sub-samples: the diffraction core, not
  our wave optics.
* **Camera** — misregistration (a shift of the fine image by whole fine pixels: quarter-pixel
  steps), pixel integration (the mean of each 4×4 block), a Gaussian camera blur of
  ``camera_sigma_px`` sensor pixels (``scipy.ndimage.gaussian_filter`` over an image wider than the
  photo; for σ < 0.5 px a 3–5-tap kernel of less variance than σ², ``experiments/camera_blur_shape.py``),
  optionally the sensor's nearest-neighbour crosstalk ``crosstalk_var_px2`` (``[c/2, 1 − c, c/2]``
  per axis, ``scipy.ndimage.convolve1d``), the photo's crop; noise: Gaussian σ, or Poisson with ``photons`` per unit intensity plus
  Gaussian read noise in electrons; optional 8-bit sRGB encoding (rounded, decoded back).
* **Sharp image** — the same camera's pinhole image of the wider scene (fine, box-averaged), without
  the camera's blur; depth: the front-most plane at each sensor pixel's centre.

    from independent_camera import make_scene, render_eye_image, take_photo
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage, special

FINE = 4  # fine samples per sensor pixel and axis
MAX_SHIFT_PX = 24  # the largest ray shift the per-ray render allows (sensor pixels)
ARCMIN_MRAD = math.pi / (180 * 60) * 1e3


# --- colour ----------------------------------------------------------------------------------------
def srgb_to_linear(v):
    v = np.asarray(v, np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(v):
    v = np.clip(np.asarray(v, np.float64), 0.0, 1.0)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)


# --- Zernike wavefront (OSA/ANSI Z80.28), written out here ----------------------------------------
def _nm(j: int) -> tuple[int, int]:
    n = 0
    while (n + 1) * (n + 2) // 2 <= j:
        n += 1
    m = 2 * j - n * (n + 2)
    return n, m


def wavefront_um(c_um, x_mm, y_mm, radius_mm: float):
    """W(x, y) in µm: Σ c_j N_nm R_n^|m|(ρ) {cos|m|θ (m ≥ 0), sin|m|θ (m < 0)}, ρ = r / radius."""
    rho = np.hypot(x_mm, y_mm) / radius_mm
    theta = np.arctan2(y_mm, x_mm)
    w = np.zeros_like(rho)
    for j, c in enumerate(np.asarray(c_um, np.float64)):
        if c == 0.0:
            continue
        n, m = _nm(j)
        am = abs(m)
        radial = sum((-1) ** k * math.factorial(n - k) / (math.factorial(k) * math.factorial((n + am) // 2 - k)
                                                          * math.factorial((n - am) // 2 - k)) * rho ** (n - 2 * k)
                     for k in range((n - am) // 2 + 1))
        norm = math.sqrt(n + 1) if m == 0 else math.sqrt(2 * (n + 1))
        w = w + c * norm * radial * (np.cos(am * theta) if m >= 0 else np.sin(am * theta))
    return w


def wavefront_gradient_mrad(c_um, x_mm, y_mm, radius_mm: float, h_mm: float = 1e-4):
    """∇W (µm/mm = mrad) by central differences of :func:`wavefront_um`."""
    gx = (wavefront_um(c_um, x_mm + h_mm, y_mm, radius_mm) - wavefront_um(c_um, x_mm - h_mm, y_mm, radius_mm)) / (2 * h_mm)
    gy = (wavefront_um(c_um, x_mm, y_mm + h_mm, radius_mm) - wavefront_um(c_um, x_mm, y_mm - h_mm, radius_mm)) / (2 * h_mm)
    return gx, gy


def pupil_points(n_rays: int, radius_mm: float, rng: np.random.Generator):
    """Jittered-stratified points on the disc: a jittered square grid mapped by Shirley–Chiu's
    concentric map (area-preserving)."""
    k = int(math.ceil(math.sqrt(n_rays)))
    a, b = np.meshgrid((np.arange(k) + 0.5) / k, (np.arange(k) + 0.5) / k)
    a = a + (rng.random(a.shape) - 0.5) / k
    b = b + (rng.random(b.shape) - 0.5) / k
    a, b = (2 * a - 1).ravel(), (2 * b - 1).ravel()
    r = np.where(np.abs(a) > np.abs(b), a, b)
    phi = np.where(np.abs(a) > np.abs(b), (math.pi / 4) * b / np.where(a == 0, 1, a),
                   math.pi / 2 - (math.pi / 4) * a / np.where(b == 0, 1, b))
    return radius_mm * r * np.cos(phi), radius_mm * r * np.sin(phi)


# --- scenes -----------------------------------------------------------------------------------------
@dataclasses.dataclass
class Scene:
    """Planes far to near: ``textures`` [P, Hf, Wf, 3] linear, ``outlines`` [P] functions of sensor
    coordinates (col, row from the wide scene's top-left corner, pixels) → bool, ``depths_m`` [P];
    ``wide_px`` the sharp scene's size (sensor pixels), ``pad_px`` the texture's extra border."""

    name: str
    textures: np.ndarray
    outlines: list
    depths_m: np.ndarray
    wide_px: int
    pad_px: int

    def alpha_fine(self) -> np.ndarray:
        n = self.textures.shape[1]
        centres = (np.arange(n) + 0.5) / FINE - self.pad_px  # fine sample centres, wide-scene pixels
        col, row = np.meshgrid(centres, centres)
        return np.stack([f(col, row).astype(np.float64) for f in self.outlines])


def _texture(name: str, n: int, rng: np.random.Generator) -> np.ndarray:
    import skimage.data
    from skimage.transform import resize

    img = np.asarray(getattr(skimage.data, name)(), np.float64)
    img = img / (255.0 if img.max() > 1.5 else 1.0)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    img = img[..., :3]
    side = min(img.shape[:2])
    r0 = rng.integers(0, img.shape[0] - side + 1)
    c0 = rng.integers(0, img.shape[1] - side + 1)
    img = resize(img[r0:r0 + side, c0:c0 + side], (n, n, 3), anti_aliasing=True)
    return 0.04 + 0.9 * srgb_to_linear(np.clip(img, 0, 1))


SCENES = {
    # name: (textures far → near, depths far → near, focus_m)
    "shelf": (("astronaut", "coffee", "rocket"), (3.5, 1.1, 0.55), 1.0),
    "frame": (("hubble_deep_field", "immunohistochemistry", "moon"), (2.5, 0.9, 0.45), 0.85),
}


def make_scene(name: str, photo_px: int, margin_px: int = 16, pad_px: int = 16, seed: int = 0,
               smooth_px: float = 0.0) -> tuple[Scene, float]:
    """A named scene (``SCENES``) for a ``photo_px`` photo with ``margin_px`` of known scene around it;
    returns the scene and its focus (m). ``smooth_px``: a Gaussian blur of the textures (sensor
    pixels; 0 = as resized), to study how the scene's power above the sensor's Nyquist frequency
    (aliasing of the sharp image) affects a fit."""
    textures, depths, focus = SCENES[name]
    rng = np.random.default_rng(seed)
    wide = photo_px + 2 * margin_px
    n_fine = (wide + 2 * pad_px) * FINE
    tex = np.stack([_texture(t, n_fine, rng) for t in textures])
    if smooth_px > 0:
        tex = ndimage.gaussian_filter(tex, (0, smooth_px * FINE, smooth_px * FINE, 0), mode="reflect")
    c = wide / 2
    if name == "shelf":
        outlines = [lambda x, y: np.ones_like(x, bool),
                    lambda x, y: (np.abs(x - 0.62 * wide) < 0.22 * wide) & (np.abs(y - 0.4 * wide) < 0.2 * wide),
                    lambda x, y: ~((np.abs(x - 0.55 * wide) < 0.3 * wide) & (np.abs(y - 0.45 * wide) < 0.28 * wide))]
    else:
        outlines = [lambda x, y: np.ones_like(x, bool),
                    lambda x, y: ((x - 0.42 * wide) / (0.25 * wide)) ** 2 + ((y - c) / (0.18 * wide)) ** 2 < 1,
                    lambda x, y: (x > 0.6 * wide) & (y > 0.55 * wide)]
    return Scene(name, tex, outlines, np.asarray(depths, np.float64), wide, pad_px), focus


# --- the eye's image, per ray with exact occlusion ---------------------------------------------------
@jax.jit
def _accumulate(planes, shifts):
    """Mean over rays of the front-to-back composite of ``planes`` [P, Hf, Wf, 4] (RGB + alpha), each
    shifted per ray by ``shifts`` [R, P, 2] fine pixels (cols, rows; bilinear), cropped to the render
    region (the planes' centre, less ``pad`` = the largest shift)."""
    p, hf, wf, _ = planes.shape
    pad = MAX_SHIFT_PX * FINE  # the largest shift allowed (fine px); checked on the host
    h, w = hf - 2 * pad, wf - 2 * pad

    def one_ray(acc, s):
        out = jnp.zeros((h, w, 3))
        transmit = jnp.ones((h, w, 1))
        for k in range(p - 1, -1, -1):  # near to far
            dc, dr = s[k, 0], s[k, 1]
            ic, ir = jnp.floor(dc), jnp.floor(dr)
            fc, fr = dc - ic, dr - ir
            # shifted(y, x) = plane(y − dr, x − dc)
            r0, c0 = (pad - ir).astype(jnp.int32), (pad - ic).astype(jnp.int32)
            sl = lambda dr_, dc_: jax.lax.dynamic_slice(planes[k], (r0 - dr_, c0 - dc_, 0), (h, w, 4))  # noqa: E731
            img = ((1 - fr) * ((1 - fc) * sl(0, 0) + fc * sl(0, 1)) + fr * ((1 - fc) * sl(1, 0) + fc * sl(1, 1)))
            a = img[..., 3:]
            out = out + transmit * a * img[..., :3]
            transmit = transmit * (1 - a)
        return acc + out, None

    total, _ = jax.lax.scan(one_ray, jnp.zeros((h, w, 3)), shifts)
    return total / shifts.shape[0]


def ray_shifts(scene: Scene, zernike_um, *, focus_m: float, pupil_diameter_mm: float, pixel_arcmin: float,
               n_rays: int = 1024, seed: int = 0) -> np.ndarray:
    """[R, P, 2] each ray's shift of each plane on the fine grid (columns, rows; fine pixels): the ray
    through pupil point u lands at ∇W(u) + (1/focus − 1/depth)·u (mrad), drawn in the subject's frame."""
    rng = np.random.default_rng(seed)
    radius = pupil_diameter_mm / 2
    x, y = pupil_points(n_rays, radius, rng)
    gx, gy = wavefront_gradient_mrad(zernike_um, x, y, radius)
    fine_mrad = pixel_arcmin * ARCMIN_MRAD / FINE
    shifts = []
    for depth in scene.depths_m:
        d = 1.0 / focus_m - 1.0 / depth
        ax, ay = gx + d * x, gy + d * y  # mrad
        shifts.append(np.stack([-ax / fine_mrad, -ay / fine_mrad], axis=-1))  # subject frame (−x); rows down (−y)
    return np.stack(shifts, axis=1)


def render_eye_image(scene: Scene, zernike_um, *, focus_m: float, pupil_diameter_mm: float,
                     pixel_arcmin: float, n_rays: int = 1024, seed: int = 0) -> np.ndarray:
    """The eye's image of ``scene`` on the fine grid (linear, [Hr, Wr, 3]): the wide scene less 8
    sensor pixels per side, mean over ``n_rays`` pupil rays, exact occlusion."""
    shifts = ray_shifts(scene, zernike_um, focus_m=focus_m, pupil_diameter_mm=pupil_diameter_mm,
                        pixel_arcmin=pixel_arcmin, n_rays=n_rays, seed=seed)
    big = float(np.abs(shifts).max())
    if big + 1 > MAX_SHIFT_PX * FINE:
        raise ValueError(f"ray shifts of {big / FINE:.1f} px exceed the generator's {MAX_SHIFT_PX}-px allowance")
    planes = np.concatenate([scene.textures, scene.alpha_fine()[..., None]], axis=-1)
    # Trim the planes so that the render region is the wide scene less 8 px per side.
    trim = (scene.pad_px + 8 - MAX_SHIFT_PX) * FINE
    if trim < 0:
        raise ValueError(f"pad_px too small for the generator's {MAX_SHIFT_PX}-px shift allowance")
    if trim:
        planes = planes[:, trim:-trim, trim:-trim]
    return np.asarray(_accumulate(jnp.asarray(planes, jnp.float32), jnp.asarray(shifts, jnp.float32)), np.float64)


def airy_kernel(pupil_diameter_mm: float, wavelength_nm: float, pixel_arcmin: float, size_fine: int = 33) -> np.ndarray:
    """The Airy pattern of a circular pupil on the fine grid, each fine pixel integrated by 5×5
    sub-samples, normalised to 1: I(θ) ∝ (2 J1(v)/v)², v = π D θ / λ."""
    fine_rad = pixel_arcmin * ARCMIN_MRAD * 1e-3 / FINE
    sub = 5
    t = ((np.arange(size_fine * sub) + 0.5) / sub - size_fine / 2) * fine_rad
    tx, ty = np.meshgrid(t, t)
    v = math.pi * pupil_diameter_mm * 1e-3 * np.hypot(tx, ty) / (wavelength_nm * 1e-9)
    v = np.where(v == 0, 1e-12, v)
    inten = (2 * special.j1(v) / v) ** 2
    k = inten.reshape(size_fine, sub, size_fine, sub).mean(axis=(1, 3))
    return k / k.sum()


@dataclasses.dataclass
class Photo:
    observed: np.ndarray  # [N, N, 3] linear (decoded if 8-bit)
    sharp_wide: np.ndarray  # [N + 2m, N + 2m, 3]
    depth_wide_m: np.ndarray  # [N + 2m, N + 2m]
    noise_sigma: float  # Gaussian σ (or the Poisson/read-noise level at mean intensity), linear


def sharp_and_depth(scene: Scene, per_px: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The camera's pinhole image of the wide scene (fine, composited, box-averaged) and the depth of
    the front-most plane at each pixel's centre; ``per_px`` (a divisor of ``FINE``) pixels per sensor
    pixel and axis (a target known finer than the sensor samples it)."""
    if FINE % per_px:
        raise ValueError(f"per_px must divide FINE = {FINE}, got {per_px}")
    alpha = scene.alpha_fine()
    p = scene.pad_px * FINE
    n = scene.wide_px * FINE
    out = np.zeros((n, n, 3))
    for k in range(len(scene.depths_m)):  # far to near: "over"
        a = alpha[k, p:p + n, p:p + n, None]
        out = a * scene.textures[k, p:p + n, p:p + n] + (1 - a) * out
    m, step = scene.wide_px * per_px, FINE // per_px
    sharp = out.reshape(m, step, m, step, 3).mean(axis=(1, 3))
    centres = (np.arange(m) + 0.5) / per_px
    col, row = np.meshgrid(centres, centres)
    depth = np.full((m, m), scene.depths_m[0])
    for k in range(1, len(scene.depths_m)):
        depth = np.where(scene.outlines[k](col, row), scene.depths_m[k], depth)
    return sharp, depth


def take_photo(eye_image_fine: np.ndarray, scene: Scene, photo_px: int, *, diffraction: bool = True,
               pupil_diameter_mm: float = 6.0, wavelength_nm: float = 550.0, pixel_arcmin: float = 3.75,
               camera_sigma_px: float = 0.0, crosstalk_var_px2: float = 0.0, shift_fine=(0, 0), noise_sigma: float = 0.01,
               photons: float | None = None, read_noise_e: float = 3.0, bits: int | None = None,
               seed: int = 0) -> Photo:
    """A camera's photo of the eye's image (module docstring, "Camera")."""
    rng = np.random.default_rng(seed)
    img = eye_image_fine
    if diffraction:
        k = airy_kernel(pupil_diameter_mm, wavelength_nm, pixel_arcmin)
        img = np.stack([ndimage.convolve(img[..., c], k, mode="nearest") for c in range(3)], axis=-1)
    img = np.roll(img, (int(shift_fine[1]), int(shift_fine[0])), axis=(0, 1))
    n = img.shape[0] // FINE
    sensor = img[:n * FINE, :n * FINE].reshape(n, FINE, n, FINE, 3).mean(axis=(1, 3))
    if camera_sigma_px > 0:
        sensor = np.stack([ndimage.gaussian_filter(sensor[..., c], camera_sigma_px, mode="nearest")
                           for c in range(3)], axis=-1)
    if crosstalk_var_px2 > 0:  # the sensor's nearest-neighbour crosstalk: [c/2, 1 − c, c/2] on each axis
        taps = np.array([crosstalk_var_px2 / 2, 1 - crosstalk_var_px2, crosstalk_var_px2 / 2])
        for axis in (0, 1):
            sensor = ndimage.convolve1d(sensor, taps, axis=axis, mode="nearest")
    m = (n - photo_px) // 2
    photo = sensor[m:m + photo_px, m:m + photo_px]
    if photons is None:
        photo = photo + noise_sigma * rng.standard_normal(photo.shape)
        level = noise_sigma
    else:
        electrons = rng.poisson(np.clip(photo, 0, None) * photons) + read_noise_e * rng.standard_normal(photo.shape)
        photo = electrons / photons
        level = math.sqrt(float(np.mean(np.clip(photo, 0, None))) * photons + read_noise_e**2) / photons
    if bits is not None:
        top = 2**bits - 1
        photo = srgb_to_linear(np.round(linear_to_srgb(photo) * top) / top)
    sharp, depth = sharp_and_depth(scene)
    return Photo(photo.astype(np.float64), sharp, depth, level)
