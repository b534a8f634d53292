r"""Inverse fitting: recover an eye's Zernike coefficients from a photo blurred by that eye.

Model. ``observed ≈ gain · camera_s,v(render(sharp, depth_m, eye(c))) + offset`` with

* ``c_j`` for j = 3 … J−1 (piston and tilt are invisible: tilt is a pure image shift, which the
  sub-pixel registration ``s = (s_col, s_row)`` in pixels absorbs instead);
* ``gain`` and ``offset`` (exposure and black level);
* the camera (:mod:`vrr_jax.camera`, one Fourier filter with the shift): the pixel convention of
  the sharp image (``sharp_pixels``: one pixel sinc divided out of the pixel-integrated PSFs) and the
  camera's own blur, the same at every depth — by default a Gaussian whose variance ``v`` (px²) is a
  fitted nuisance parameter (``camera_blur="fit"``; it may go slightly negative: the conventions
  differ by a pixel box, 1/12 px², and the exact kernel lies between them depending on the scene's
  power above Nyquist, ``tests/test_camera.py``), or a measured PSF / MTF (``camera_psf`` /
  ``camera_mtf``; then not fitted);
* noise: Gaussian with known ``noise_sigma`` or, when it is ``None``, fitted (σ̂² = RSS/(N − P);
  solutions are then compared by the profile likelihood ``N/2 (log(2π RSS/N) + 1)``); or Poisson
  (``noise_model="poisson"``, observed in counts).

Forward model. The layered renderer (:mod:`vrr_jax.render`; a stack of planes gets one layer per
plane) with differentiable PSFs: ``psf_method="auto"`` (default) uses wave optics — a real photo
has diffraction, and even where it changes pixels by < 0.1% it biases a geometric fit by several σ
(``FIT_WAVE_MAX_PUPIL_SAMPLES``) — and falls back to the splat, with a warning, when the scene's
blur would need too fine a pupil grid. ``"splat"`` / ``"wave"`` force one. The pupil grid of a wave
fit is fixed before the eye is known, from the scene's defocus plus ``aberration_mrad``
(:func:`wave_pupil_samples`).

Gaussian fits are solved with optimistix's Levenberg–Marquardt on the residuals (its damped-Newton
step with the Jacobian QR-factored once per accepted point, :class:`_FactoredDampedNewton`),
Poisson fits with BFGS on the negative log-likelihood. The model-based covariance of the fitted parameters is the
inverse of (the default, ``covariance="robust"``, widens it where the residuals say so: see
"Honest uncertainty" below)

* ``covariance="fisher"``: the Fisher information ``F = Jᵀ J / σ²`` (Gaussian) or
  ``Jᵀ diag(1/μ) J`` (Poisson), ``J = ∂ prediction / ∂θ`` by forward-mode ``jax.jacfwd`` — the
  expected Hessian of the negative log-likelihood. A Gaussian solve returns its residuals and their
  Jacobian at the solution (the last accepted point's, which its LM step factored anyway), and the
  covariance is summarised from those: no render and no Jacobian compiled for it (Poisson fits and
  ``"hessian"`` compile their own); or
* ``covariance="hessian"``: ``jax.hessian`` of the negative log-likelihood at the optimum (the
  observed information, the Laplace approximation proper). It differs from ``F`` by
  ``Σ rᵢ ∇²rᵢ / σ²``, which averages to zero; tests hold the two within a few per cent, but the
  forward-over-reverse program takes ~3× longer to compile than the whole fit (16 s at 256²).

The twin. At a single depth ``W(x)`` and ``−W(−x)`` give the same PSF (rotated by π), so every
even-order coefficient (defocus, astigmatism, spherical …) can flip sign unseen; under
``x → −x`` Zernike ``Z_n^m`` picks up ``(−1)^m = (−1)^n``, so the twin is
``c_j → −(−1)^n c_j`` — of the *total* wavefront, the layer's defocus included. Every fit is
restarted from the twin of its solution (about the scene's median dioptric error); when both reach
minima whose negative log-likelihoods differ by less than ``twin_tolerance`` (default 1, a
likelihood ratio of e) at clearly different coefficients, ``result.ambiguous`` is set and both
solutions are returned — the data cannot tell them apart. Depth diversity (several depths, so
defocus differs in sign across the scene) breaks the twin. There the twin's solve usually walks back
to the first minimum, and it stops once it is within half the distinct radius of it and not below
its loss (``RETURN_RADIUS_FRACTION``): the point would be dropped as not distinct anyway.

Every degenerate basin. With ``symmetry_starts`` (default) the solver also restarts from the point
reflection ``W(−u)`` (odd orders flipped: the PSFs rotated by π) and the x and y mirrors of the first
answer (:func:`point_reflection_coefficients`, :func:`mirror_coefficients`): a model that cannot
match the photo exactly can land in the mirror image of the true basin with a likelihood only a few
units apart. Every distinct minimum is kept in ``alternatives`` with its ``start``, its NLL and its
Laplace ``log_evidence``; ``ambiguous`` is set when one lies within ``twin_tolerance``. Starts
that come back to the first minimum stop early (below).

Geometric optics adds a second single-depth degeneracy (found by the inverse study, where a fit
landed on neither the truth nor its twin): the PSF of the second-order wavefront depends only on
the *magnitudes* of its two principal powers, so flipping one meridian's sign
(:func:`meridian_flip_coefficients`) is invisible too. Single-depth fits therefore also restart
from the meridian flip and its twin — four starts, up to four equally good minima.

A start from zero aberration can also settle in a wrong basin (a strongly aberrated eye, e.g.
lasik-post at 6 mm seen at three depths: 0.4 µm off with a reduced χ² of 3.4). So when the best
solve is flagged misfit (below), one more solve starts from a typical eye — the built-in
population's mean, :func:`vrr_jax.population.typical_eye_um` — and the lower NLL wins
(``restart_on_misfit``, default on). A model that truly cannot explain the photo stays flagged.

Where the model can be trusted. A real photo differs from the model where an image + depth map
cannot know the answer, so those pixels get weight 0 (``ImageFit.used_fraction`` reports what is
left); user ``weights`` ([H, W], ≥ 0) multiply in:

* ``sharp`` may be *larger* than ``observed`` (a margin of known scene around the photo, e.g. a
  displayed or printed target): the model renders the larger scene and compares the centre crop;
* ``sharp`` may be *finer* than ``observed`` (``sharp_supersample`` k: k × k sharp and depth pixels
  per photo pixel, e.g. a target known at a higher resolution than the camera samples it): the
  model renders at the fine pitch and each photo pixel integrates its k × k block
  (:func:`vrr_jax.camera.integrate_pixels`). At k = 1 the model has only the sharp image's samples:
  a scene with detail above the photo's Nyquist frequency aliases into the photo in a way that no
  PSF on that grid reproduces (the model misses a noise-free independent photo at the true eye by
  0.003–0.005 RMS, a third to a half of 1% noise); k = 2 cuts that miss about 5× at ≈ k² the work
  (``experiments/model_error_diagnosis.py``; BENCHMARKS);
* ``border="auto"``: pixels closer to the frame than the blur reach (the largest defocus blur
  radius of the scene plus ``aberration_mrad``, less the margin) are left out — light from beyond
  the frame reaches them;
* ``depth_edges="exclude"``: pixels within the blur reach of a depth discontinuity (neighbouring
  vergences differing by more than 3 layer spacings) are left out — what lies behind an occluder
  is unknown to the model. ``"keep"`` / ``border="keep"`` switch these off.

Honest uncertainty. Each fit reports its goodness: ``reduced_chi2`` = residual variance over the
noise variance (the known ``noise_sigma``, or the white-noise σ of the residual itself from its
finest-scale wavelet coefficients, :func:`white_noise_sigma`, which a smooth model error does not reach) and
``residual_correlation`` (lag-1 autocorrelation of the residual image: ~0 for white noise, large for
a smooth model error). Above ``MISFIT_CHI2`` or
``MISFIT_CORRELATION`` the fit is flagged (``misfit``, with a warning). The default covariance is
the cluster-robust sandwich ``S = A⁻¹ (Σ_tiles g gᵀ) A⁻¹`` (A the Fisher information, g the score
summed over ``tile_px``² tiles), used only to widen: ``A⁻¹ + (S − A⁻¹)₊`` (the positive part, by
eigen-decomposition). S matches the Fisher covariance when the residuals are the model's white
noise and exceeds it when they are not (spatially correlated misfit, under-parameterised eyes);
being estimated from a few hundred tiles it also scatters below it, which is not evidence of a
better fit. ``covariance="fisher"`` or ``"hessian"`` give the model-based ones.

Model discrepancy. The nuisance parameters (shift, gain, offset, camera blur) are in θ, so the
inverse information marginalises them (their correlations widen the coefficients' errors). The
photo can still differ from every member of the model family; with ``model_discrepancy="spread"``
(default) the covariance adds ``Σ_k Δθ_k Δθ_kᵀ``, Δθ_k the linear response of the answer to the
difference between this model's prediction and a plausible alternative forward model's at the
solution — the other pixel convention and the other PSF method (geometric rays against wave
optics) — each difference taken as ``discrepancy_scale`` σ (:meth:`ImageFitter._with_discrepancy`;
each Δθ_k's coefficients, by name, in ``ImageFit.discrepancy_shifts_um``).
The orders the fit leaves out (``unmodelled_orders`` = K: radial orders n_max + 1 … n_max + K) enter
as a linearised joint fit at the answer: h = L u with L the Cholesky factor of their second moment in
the built-in population (:func:`vrr_jax.population.unmodelled_orders_covariance`) and the prior
u ~ N(0, I); D = ∂r/∂u at h = 0 (forward tangents through the render), A = (J_rᵀ J_r)⁻¹ J_rᵀ D,
G = Dᵀ P⊥ D and b = Dᵀ P⊥ r (P⊥ = 1 − J_r (J_rᵀ J_r)⁻¹ J_rᵀ, residuals and Jacobians in units of the
fitted noise σ). The answer moves by A (I + G)⁻¹ b (``ImageFit.unmodelled_orders_correction_um``;
``theta`` stays the solve's minimum) and the covariance gains A (I + G)⁻¹ Aᵀ — the population's
A Aᵀ, shrunk where the photo sees the orders. Both hold for an eye whose orders are the population's;
the score ``bᵀ (G + G²)⁺ b`` (:func:`unmodelled_orders_score`, χ² for such an eye) tests that, and
a p-value below ``UNMODELLED_ORDERS_MISFIT_P`` flags the fit ``misfit`` (fit with a larger n_max).
That linear spread is a first-order estimate and, measured on photos that share no code with the
model, too small: the errors there are ~2× the reported σ with heavy tails. So the covariance is
then scaled by ``uncertainty_scale`` (λ), ``uncertainty_floor_um``² is added to each coefficient's
variance (a model error that does not shrink with the noise; 0 at the photo's pitch), and the intervals (:meth:`ImageFit.interval`) are a Student-t's
with ``uncertainty_tail_dof`` (ν) degrees of freedom whose standard deviation is the reported σ
(:mod:`vrr_jax.error_model`): λ and ν are the maximum-likelihood fit of the errors of the independent
camera generator's photos (``experiments/discrepancy_calibration.py``; BENCHMARKS), never of the
benchmark photos they are measured on (with a floor: the most likely (λ, ν, f) whose intervals
hold on every step of the generator) — one calibration per ``sharp_supersample`` and
``unmodelled_orders`` (:data:`~vrr_jax.settings.CALIBRATED_ERROR_MODEL`: a sharp image finer than
the photo leaves less model error to cover). The fit file's ``uncertainty`` says what the error bars include,
``error_distribution`` their family, ``interval_68_um`` / ``interval_95_um`` the intervals.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
import math
from pathlib import Path

import jax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import lineax as lx
import optimistix as optx
from jaxtyping import ArrayLike, PRNGKeyArray

try:  # optimistix 0.1.0's Gauss–Newton internals, for _LevenbergMarquardt's plain trial step
    from optimistix._misc import cauchy_termination, filter_cond, tree_full_like, tree_where
    from optimistix._solver.gauss_newton import _GaussNewtonState
except ImportError:  # another layout: optimistix's own step (the same iterates, a slower compilation)
    _GaussNewtonState = None

from .camera import apply_camera, fourier_shift, integrate_pixels, measured_transfer
from .messages import warn
from .clinical import defocus_um_from_diopters
from .compile_options import jit_fast_compile
from .error_model import MIN_TAIL_DOF, central_interval
from .eye import Eye
from .layers import vergence_D
from .population import BUILTIN_MAX_ORDER, BUILTIN_PUPIL_DIAMETER_MM, typical_eye_um, unmodelled_orders_covariance
from .psf import (PSFStack, default_pupil_samples, grid_size_for_angle, max_ray_angle_mrad, psf_grid_size, psf_stack,
                  splat_supersample_for, wave_samples_needed)
from .render import plan_render, render_planned
from .settings import AUTO, FitSettings, PSFSettings
from .units import ARCMIN_IN_MRAD, pixel_arcmin
from .zernike import n_modes, nm_from_osa

__all__ = ["ImageFit", "FitData", "ImageFitter", "fit_image", "FIT_FORMAT", "twin_coefficients",
           "meridian_flip_coefficients", "point_reflection_coefficients", "mirror_coefficients", "fourier_shift",
           "unmodelled_orders_score"]


class _FactoredState(eqx.Module):
    r: jax.Array  # R of J = QR at the last accepted point [P, P]
    qt_residual: jax.Array  # Qᵀ r there [P]
    jac: jax.Array  # J itself [N, P] (the fit's covariance summary reuses it at the solution)


class _FactoredDampedNewton(optx.AbstractDescent):
    """optimistix's damped Newton (Levenberg–Marquardt) descent with the Jacobian materialised and
    QR-factored once per accepted point (by ``jacobian(y)`` when given — a cheaper exact Jacobian
    than the linearisation's — else from optimistix's linearisation).

    The LM step solves ``min ‖J δ − r‖² + λ‖δ‖²``, i.e. ``[J; √λ I] δ = [r; 0]``. optimistix's
    :class:`~optimistix.DampedNewtonDescent` re-materialises ``J`` from the linearisation (P
    Jacobian–vector products through the renderer) for every trial ``λ``, rejected steps included;
    with ``J = QR`` the same least-squares problem is ``[R; √λ I] δ = [Qᵀr; 0]`` (``‖Jδ − r‖²``
    differs from ``‖Rδ − Qᵀr‖²`` by a constant), a 2P×P solve. Same iterates to rounding; a
    rejected step now costs one forward render instead of a Jacobian (measured in BENCHMARKS).
    Residuals and parameters are 1-D arrays.
    """

    jacobian: Callable | None = None  # y -> [N, P], the residuals' Jacobian

    def init(self, y, f_info_struct):
        p = y.size
        return _FactoredState(jnp.zeros((p, p), y.dtype), jnp.zeros(p, y.dtype),
                              jnp.zeros((f_info_struct.residual.size, p), y.dtype))

    def query(self, y, f_info, state):
        del state
        jac = f_info.jac.as_matrix() if self.jacobian is None else self.jacobian(y)
        q, r = jnp.linalg.qr(jac, mode="reduced")
        return _FactoredState(r, q.T @ f_info.residual, jac)

    def step(self, step_size, state):
        p = state.r.shape[0]
        dtype = state.r.dtype
        # optimistix's λ = 1/step_size (a vanishing step size: no move), capped so √λ² stays finite in float32.
        lm_param = jnp.where(step_size > jnp.finfo(dtype).eps, 1.0 / jnp.maximum(step_size, jnp.finfo(dtype).eps), 1e30)
        lm_param = jnp.minimum(lm_param, 1e30)
        a = jnp.concatenate([state.r, jnp.sqrt(lm_param) * jnp.eye(p, dtype=dtype)])
        b = jnp.concatenate([state.qt_residual, jnp.zeros(p, dtype)])
        q2, r2 = jnp.linalg.qr(a, mode="reduced")
        delta = jax.scipy.linalg.solve_triangular(r2, q2.T @ b, lower=False)
        return -delta, optx.RESULTS.successful


class _LevenbergMarquardt(optx.LevenbergMarquardt):
    """Levenberg–Marquardt (optimistix's, with the Jacobian factored once per accepted point:
    :class:`_FactoredDampedNewton`) that also stops when ``stall_steps`` steps in a row are rejected.

    In float32 the loss of a 256² image carries ~1e-5 relative rounding noise (the sum of 10⁵
    squared residuals), about ΔNLL ≈ 0.5 at 1% noise: once the minimum is reached to that precision,
    the trust region shrinks by 4× per rejected step and never accepts again. Four rejections in a
    row (a 256× smaller region) after the fit has moved mean the loss can no longer resolve the
    minimum: the fit is done. Before the first accepted move the rule waits three times as long:
    from a start far from the minimum the first Gauss–Newton steps can overshoot many times over
    (measured: an eye with small aberrations, started from zero, stopped there after four).

    ``options={"returning_to": (target, target_rss, radius)}`` also stops a solve that has come
    back to a minimum found before: once the accepted point's leading parameters lie within
    ``radius`` of ``target`` with ``‖r‖² ≥ target_rss`` (not below it). The fit's twin start uses it
    (:meth:`ImageFitter.fit`); a solve that gets lower than the known minimum runs on.
    """

    stall_steps: int = 4

    def __init__(self, rtol: float, atol: float, norm=optx.max_norm, stall_steps: int = 4,
                 jacobian: Callable | None = None):
        super().__init__(rtol=rtol, atol=atol, norm=norm)
        self.descent = _FactoredDampedNewton(jacobian)
        self.stall_steps = stall_steps

    # optimistix's Gauss–Newton step linearises the residuals (``jax.linearize``) at every trial point
    # and predicts each step's reduction by a tangent through that linearisation. With the Jacobian
    # materialised at each accepted point (the descent's state) neither is needed: the trial point is
    # one plain render, and the prediction ``½(‖Jδ + r‖² − ‖r‖²)`` uses that matrix. Same iterates
    # (to rounding); the 256² fit's solve compiled in 3.9 s instead of 6.6 s (BENCHMARKS). init and
    # step follow optimistix 0.1.0's AbstractGaussNewton, with that one change.
    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        if self.descent.jacobian is None or _GaussNewtonState is None:
            return super().init(fn, y, args, options, f_struct, aux_struct, tags)
        f_info = optx.FunctionInfo.ResidualJac(jnp.zeros(f_struct.shape, f_struct.dtype),
                                               lx.MatrixLinearOperator(jnp.zeros((f_struct.size, y.size), y.dtype)))
        zero = jnp.array(0)
        return _GaussNewtonState(first_step=jnp.array(True), y_eval=y, search_state=self.search.init(y, f_info),
                                 f_info=f_info, aux=tree_full_like(aux_struct, 0),
                                 descent_state=self.descent.init(y, f_info), terminate=jnp.array(False),
                                 result=optx.RESULTS.successful, num_steps=zero, num_accepted_steps=zero,
                                 num_steps_since_acceptance=zero)

    def step(self, fn, y, args, options, state, tags):
        if self.descent.jacobian is None or _GaussNewtonState is None:
            return super().step(fn, y, args, options, state, tags)
        f_eval, aux_eval = fn(state.y_eval, args)
        # The trial point's Jacobian is not known (nor needed) until it is accepted: keep the last one.
        f_eval_info = optx.FunctionInfo.ResidualJac(f_eval, state.f_info.jac)
        step_size, accept, search_result, search_state = self.search.step(
            state.first_step, y, state.y_eval, state.f_info, f_eval_info, state.search_state)

        def accepted(descent_state):
            descent_state = self.descent.query(state.y_eval, f_eval_info, descent_state)
            info = optx.FunctionInfo.ResidualJac(f_eval, lx.MatrixLinearOperator(descent_state.jac))
            terminate = cauchy_termination(self.rtol, self.atol, self.norm, state.y_eval, state.y_eval - y, f_eval,
                                           f_eval - state.f_info.residual)
            return state.y_eval, info, aux_eval, descent_state, terminate

        def rejected(descent_state):
            return y, state.f_info, state.aux, descent_state, jnp.array(False)

        y, f_info, aux, descent_state, terminate = filter_cond(accept, accepted, rejected, state.descent_state)
        y_descent, descent_result = self.descent.step(step_size, descent_state)
        result = optx.RESULTS.where(search_result == optx.RESULTS.successful, descent_result, search_result)
        new_state = _GaussNewtonState(
            first_step=jnp.array(False), y_eval=y + y_descent, search_state=search_state, f_info=f_info, aux=aux,
            descent_state=descent_state, terminate=terminate, result=result, num_steps=state.num_steps + 1,
            num_accepted_steps=state.num_accepted_steps + jnp.where(accept, 1, 0),
            num_steps_since_acceptance=jnp.where(accept, 0, state.num_steps_since_acceptance + 1))
        return y, new_state, tree_where(state.first_step, aux, state.aux)

    def terminate(self, fn, y, args, options, state, tags):
        done, result = super().terminate(fn, y, args, options, state, tags)
        moved = state.num_accepted_steps >= 2  # the first "accepted step" is the start itself
        limit = jnp.where(moved, self.stall_steps, 3 * self.stall_steps)
        done = done | (state.num_steps_since_acceptance >= limit)
        returning = (options or {}).get("returning_to")
        if returning is not None:  # (the leading parameters of a known minimum, its ‖r‖², a radius)
            target, target_rss, radius = returning
            near = jnp.linalg.norm(y[:target.size] - target) <= radius
            done = done | (moved & near & (jnp.sum(state.f_info.residual**2) >= target_rss))
        return done, result


# A twin's solve stops once this fraction of the distinct radius from the first minimum (not below it).
RETURN_RADIUS_FRACTION = 0.5


def _distinct_radius(best) -> float:
    """Two fits are distinct minima when their coefficients differ by more than this (µm): a quarter of
    the best fit's coefficient norm (at least 0.25 nm)."""
    return 0.25 * max(float(np.linalg.norm(best.zernike_um)), 1e-3)


def twin_coefficients(zernike_um, defocus_um: float = 0.0):
    """The eye whose total wavefront at a layer with defocus c(2,0) = ``defocus_um`` is ``−W_total(−x)``.

    Even radial orders change sign, odd ones do not; the layer's own defocus is flipped with the rest,
    so the eye's c(2,0) becomes ``−c20 − 2·defocus_um``.
    """
    c = np.array(zernike_um, dtype=np.float64)
    sign = np.array([1.0 if nm_from_osa(j)[0] % 2 else -1.0 for j in range(c.shape[-1])])
    c[..., 4] += defocus_um
    c = c * sign
    c[..., 4] -= defocus_um
    return c


def meridian_flip_coefficients(zernike_um, defocus_um: float = 0.0):
    """The eye whose total second-order wavefront has one principal meridian's power sign-flipped.

    With ``W₂ = a(x²+y²) + b(x²−y²) + 2c·xy`` (a = 2√3 c(2,0), b = √6 c(2,2), c = √6 c(2,−2), the
    layer's defocus included in a) the principal powers are ``a ± s``, ``s = √(b²+c²)``. A geometric
    PSF is the ray-angle histogram of the linear map ``u ↦ ∇W₂``: it depends on ``|a + s|`` and
    ``|a − s|`` only, so ``(a, s) → (s, a)`` (same axes) gives the same PSF at one depth — a second
    pair of single-depth solutions next to the W(x)/−W(−x) twin. Higher orders are kept.
    """
    c = np.array(zernike_um, dtype=np.float64)
    if c.shape[-1] < 6:
        return c
    a = 2 * math.sqrt(3) * (c[4] + defocus_um)
    b, cc = math.sqrt(6) * c[5], math.sqrt(6) * c[3]
    s = math.hypot(b, cc)
    if s < 1e-12:  # no astigmatism: the flip is a pure astigmat of power a along x
        b, cc, s = 1e-12, 0.0, 1e-12
    c[4] = s / (2 * math.sqrt(3)) - defocus_um
    c[5], c[3] = c[5] * a / s, c[3] * a / s
    return c


def point_reflection_coefficients(zernike_um):
    """The eye with wavefront ``W(−u)``: ``Z_n^m(−u) = (−1)^n Z_n^m(u)``, so odd radial orders (coma,
    trefoil, tilt) change sign. Its PSF at every depth is the first's rotated by π."""
    c = np.array(zernike_um, dtype=np.float64)
    return c * np.array([-1.0 if nm_from_osa(j)[0] % 2 else 1.0 for j in range(c.shape[-1])])


def mirror_coefficients(zernike_um, axis: str):
    """The eye with wavefront ``W(−x, y)`` (``axis="x"``) or ``W(x, −y)`` (``"y"``): under ``y → −y``
    the sine terms (m < 0) change sign; under ``x → −x`` a term picks up ``(−1)^m`` (cosines, m ≥ 0)
    or ``−(−1)^m`` (sines). Its PSFs are the first's mirrored."""
    c = np.array(zernike_um, dtype=np.float64)
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")
    sign = []
    for j in range(c.shape[-1]):
        m = nm_from_osa(j)[1]
        if axis == "y":
            sign.append(-1.0 if m < 0 else 1.0)
        else:
            sign.append(float((-1) ** abs(m)) * (-1.0 if m < 0 else 1.0))
    return c * np.array(sign)


FIT_FORMAT = "vrr_jax.image_fit/3"


@dataclasses.dataclass(frozen=True)
class ImageFit:
    """Result of :func:`fit_image`. Parameter vector: ``c_3 … c_{J-1}``, shift (2), gain, offset and,
    when the camera's blur is fitted, its variance ``camera_blur_var_px2`` (:mod:`vrr_jax.camera`).

    Self-contained: it holds the settings (resolved: the PSF method ``auto`` chose, the PSF and
    pupil grids), the viewing geometry, the PRNG key and the data it was fitted to, so
    :meth:`save` / :meth:`load` round-trip it and :meth:`model` rebuilds the compiled fitter
    (what :func:`vrr_jax.posterior.sample_posterior` needs) without refitting.
    """

    eye: Eye
    zernike_um: np.ndarray
    shift_px: np.ndarray
    gain: float
    offset: float
    noise_sigma: float
    neg_log_likelihood: float
    iterations: int
    converged: bool
    covariance: np.ndarray
    parameter_names: tuple[str, ...]
    ambiguous: bool = False
    alternatives: tuple["ImageFit", ...] = ()
    theta: np.ndarray = dataclasses.field(default=None, repr=False)
    fisher_covariance: np.ndarray = dataclasses.field(default=None, repr=False)
    used_fraction: float = 1.0  # of the photo's pixels (border, depth-edge and user masks)
    reduced_chi2: float = float("nan")  # residual variance / noise variance (known σ, or estimated from the photo)
    residual_correlation: float = float("nan")  # lag-1 autocorrelation of the residual image (white noise: ~0)
    noise_sigma_estimate: float = float("nan")  # white-noise σ of the residual (finest Haar wavelet RMS)
    # reduced_chi2 > MISFIT_CHI2, residual_correlation > MISFIT_CORRELATION, or the unmodelled orders'
    # p-value < UNMODELLED_ORDERS_MISFIT_P
    misfit: bool = False
    residual: np.ndarray = dataclasses.field(default=None, repr=False)  # prediction − observed, 0 where unused
    psf_method: str = ""  # the forward model's PSFs ("wave" or "splat"; what "auto" chose)
    psf_size: int = 0  # the forward model's PSF grid (pixels)
    psf_lost_fraction: float = float("nan")  # largest energy fraction outside that grid, at the solution
    settings: FitSettings | None = None  # resolved (method, PSF size and pupil grid concrete)
    geometry: dict = dataclasses.field(default_factory=dict)  # fov_deg, focus_m, pupil_diameter_mm, key_data
    data: "FitData | None" = dataclasses.field(default=None, repr=False, compare=False)
    fitter: "ImageFitter | None" = dataclasses.field(default=None, repr=False, compare=False)
    camera_blur_var_px2: float = float("nan")  # the fitted Gaussian camera blur's variance (px²; NaN: not fitted)
    start: str = "zero"  # where this solve started: zero, twin, point reflection, x / y mirror, meridian flip …
    log_evidence: float = float("nan")  # Laplace: −NLL + ½ log det(2π Σ_Fisher), comparable between minima
    discrepancy_covariance: np.ndarray | None = dataclasses.field(default=None, repr=False)  # in ``covariance``
    uncertainty: str = ""  # what ``covariance`` includes, in words (written to the fit file)
    tail_dof: float | None = None  # ν of the Student-t intervals (:mod:`vrr_jax.error_model`); None: Gaussian
    # c_3 … added to the solve's minimum (theta) for the unmodelled orders (FitSettings.unmodelled_orders):
    # zernike_um = theta's coefficients + this; None where no such step was applied
    unmodelled_orders_correction_um: np.ndarray | None = None
    # What the photo says of those orders in units of their population prior (unmodelled_orders_score):
    # χ² with unmodelled_orders_dof degrees of freedom for an eye of the population; NaN / 0 where not applied.
    # Above its 1 − UNMODELLED_ORDERS_MISFIT_P quantile the fit is flagged misfit.
    unmodelled_orders_score: float = float("nan")
    unmodelled_orders_dof: int = 0
    # The linear response of c_3 … to each alternative forward model whose spread is in ``covariance``
    # (model discrepancy; by name), in µm at discrepancy_scale 1 and before uncertainty_scale: what each
    # would move the answer by. The unmodelled orders' part is not among them (it is a prior, not a model).
    discrepancy_shifts_um: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def unmodelled_orders_p_value(self) -> float:
        """P(χ²_dof ≥ ``unmodelled_orders_score``): how often an eye of the built-in population would show
        this much of the orders the fit leaves out; NaN where the step was not applied."""
        return chi2_survival(self.unmodelled_orders_score, self.unmodelled_orders_dof)

    @property
    def unmodelled_orders_flagged(self) -> bool:
        """Whether the photo shows more of the unmodelled orders than the built-in population has
        (p-value below ``UNMODELLED_ORDERS_MISFIT_P``; False where the step was not applied)."""
        return self.unmodelled_orders_p_value < UNMODELLED_ORDERS_MISFIT_P

    @property
    def camera_blur_px(self) -> float:
        """The fitted camera blur's σ (px): √max(variance, 0); NaN when not fitted."""
        v = self.camera_blur_var_px2
        return float("nan") if not math.isfinite(v) else math.sqrt(max(v, 0.0))

    def _parameter_error(self, name: str) -> float:
        """1-σ error of the parameter ``name`` from ``covariance``; NaN when it was not fitted."""
        if name not in self.parameter_names:
            return float("nan")
        i = self.parameter_names.index(name)
        return float(np.sqrt(max(self.covariance[i, i], 0.0)))

    @property
    def camera_blur_var_error_px2(self) -> float:
        """1-σ error of the camera blur's variance (px²); NaN when not fitted."""
        return self._parameter_error("camera_blur_var_px2")

    @property
    def camera_crosstalk_var_px2(self) -> float:
        """The fitted crosstalk of the sensor's pixels, as its kernel's variance (px², per axis;
        :func:`vrr_jax.camera.crosstalk_transfer`); NaN when not fitted."""
        if "camera_crosstalk_var_px2" not in self.parameter_names:
            return float("nan")
        return float(self.theta[self.parameter_names.index("camera_crosstalk_var_px2")])

    @property
    def camera_crosstalk_var_error_px2(self) -> float:
        """1-σ error of the crosstalk's variance (px²); NaN when not fitted."""
        return self._parameter_error("camera_crosstalk_var_px2")

    @property
    def standard_error_um(self) -> np.ndarray:
        """1-σ errors of c_3 … c_{J-1} (µm) from ``covariance`` (Fisher, or Laplace with covariance="hessian")."""
        n = len(self.zernike_um) - 3
        return np.sqrt(np.clip(np.diag(self.covariance)[:n], 0.0, None))

    def interval(self, level: float = 0.68) -> np.ndarray:
        """Central intervals ``[J−3, 2]`` (µm) of c_3 … c_{J-1} holding probability ``level``: a
        Student-t with :attr:`tail_dof` degrees of freedom and standard deviation
        :attr:`standard_error_um` (Gaussian when ``tail_dof`` is None; :mod:`vrr_jax.error_model`)."""
        return central_interval(self.zernike_um[3:], self.standard_error_um, level, self.tail_dof)

    # --- the model behind the fit ------------------------------------------------------------
    def model(self) -> "ImageFitter":
        """The compiled fitter of this fit's scene and settings (rebuilt from the saved data if needed)."""
        if self.fitter is not None:
            return self.fitter
        if self.data is None or not self.geometry:
            raise ValueError("this ImageFit carries neither its fitter nor its data; refit with fit_image")
        g = self.geometry
        key = jax.random.wrap_key_data(jnp.asarray(g["key_data"], jnp.uint32))
        fitter = ImageFitter(self.data.sharp, self.data.depth_m, fov_deg=g["fov_deg"], focus_m=g["focus_m"],
                             pupil_diameter_mm=g["pupil_diameter_mm"], key=key, settings=self.settings,
                             weights=self.data.weights, observed_shape=self.data.observed.shape,
                             camera_psf=self.data.camera_psf, camera_mtf=self.data.camera_mtf)
        object.__setattr__(self, "fitter", fitter)  # a cache: the fit's value is unchanged
        return fitter

    def neg_log_likelihood_at(self, theta) -> jax.Array:
        """NLL of the fit's photo at parameter vector(s) ``theta`` (same noise σ as the fit; traceable)."""
        return self.model().neg_log_likelihood(theta, self.data.observed, self.noise_sigma)

    # --- files ---------------------------------------------------------------------------------
    def _summary(self) -> dict:
        return {"zernike_um": self.zernike_um.tolist(), "standard_error_um": self.standard_error_um.tolist(),
                "theta": np.asarray(self.theta).tolist(), "parameter_names": list(self.parameter_names),
                "covariance": np.asarray(self.covariance).tolist(),
                "fisher_covariance": np.asarray(self.fisher_covariance).tolist(),
                "shift_px": np.asarray(self.shift_px).tolist(), "gain": self.gain, "offset": self.offset,
                "noise_sigma": self.noise_sigma, "neg_log_likelihood": self.neg_log_likelihood,
                "iterations": self.iterations, "converged": self.converged,
                "goodness": {"reduced_chi2": self.reduced_chi2, "residual_correlation": self.residual_correlation,
                             "noise_sigma_estimate": self.noise_sigma_estimate, "used_fraction": self.used_fraction,
                             "misfit": self.misfit},
                "psf": {"method": self.psf_method, "size": self.psf_size, "lost_fraction": self.psf_lost_fraction},
                "camera": {"blur_var_px2": self.camera_blur_var_px2, "blur_var_error_px2": self.camera_blur_var_error_px2,
                           "blur_px": self.camera_blur_px, "crosstalk_var_px2": self.camera_crosstalk_var_px2,
                           "crosstalk_var_error_px2": self.camera_crosstalk_var_error_px2},
                "start": self.start, "log_evidence": self.log_evidence, "uncertainty": self.uncertainty,
                "error_distribution": ({"family": "gaussian"} if self.tail_dof is None
                                       else {"family": "student-t", "dof": self.tail_dof}),
                "interval_68_um": self.interval(0.68).tolist(), "interval_95_um": self.interval(0.95).tolist(),
                "discrepancy_covariance": None if self.discrepancy_covariance is None
                else np.asarray(self.discrepancy_covariance).tolist(),
                "unmodelled_orders_correction_um": None if self.unmodelled_orders_correction_um is None
                else np.asarray(self.unmodelled_orders_correction_um).tolist(),
                "discrepancy_shifts_um": {k: np.asarray(v).tolist() for k, v in self.discrepancy_shifts_um.items()},
                "unmodelled_orders_score": {"score": self.unmodelled_orders_score, "dof": self.unmodelled_orders_dof,
                                            "p_value": self.unmodelled_orders_p_value}}

    def to_dict(self) -> dict:
        """The JSON form (without the arrays of :attr:`data`, which :meth:`save` writes beside it)."""
        g = dict(self.geometry)
        if "focus_m" in g and math.isinf(g["focus_m"]):
            g["focus_m"] = "inf"
        return {"format": FIT_FORMAT, "eye": self.eye.to_dict(), **self._summary(), "ambiguous": self.ambiguous,
                "alternatives": [a._summary() for a in self.alternatives],
                "settings": None if self.settings is None else self.settings.to_dict(), "geometry": g}

    def save(self, path: str | Path, *, extra: dict | None = None) -> Path:
        """Write ``path`` (JSON, format ``vrr_jax.image_fit/3``) and its data ``<stem>.data.npz`` (the
        sharp scene, depth, photo, user weights and residual), each atomically, data first. Both carry
        one new ``fit_id`` (a UUID), which :meth:`load` compares: a kill between the two renames, or a
        data file of another save, is refused instead of mixing two fits. ``extra``: more keys for the
        JSON (provenance: input paths, labels), kept on load in :attr:`geometry`'s sibling."""
        import uuid

        from .io import atomic_output, write_json

        path = Path(path)
        data_path = path.with_name(path.stem + ".data.npz")
        out = self.to_dict()
        fit_id = uuid.uuid4().hex
        if self.data is not None:
            with atomic_output(data_path) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez_compressed(fh, sharp=self.data.sharp, depth_m=self.data.depth_m,
                                        observed=self.data.observed,
                                        weights=np.zeros(0) if self.data.weights is None else self.data.weights,
                                        residual=np.zeros(0) if self.residual is None else self.residual,
                                        camera_psf=_or_empty(self.data.camera_psf),
                                        camera_mtf=_or_empty(self.data.camera_mtf), fit_id=np.array(fit_id))
            out["data"] = data_path.name
        out.update(extra or {})
        out["fit_id"] = fit_id
        return write_json(path, out)

    @classmethod
    def load(cls, path: str | Path) -> "ImageFit":
        """Read a fit written by :meth:`save` (``vrr fit-image`` and ``vrr run`` both write this format)."""
        from .io import read_json_object

        path = Path(path)
        saved = read_json_object(path, "fit")
        if saved.get("format") != FIT_FORMAT:
            raise ValueError(f"{path}: not a vrr fit (format {FIT_FORMAT!r}, got {saved.get('format')!r}); "
                             f"fits from before format 3 (the camera model) cannot be sampled: re-run the fit")
        missing = [k for k in ("eye", "zernike_um", "theta", "covariance", "settings", "geometry", "data")
                   if k not in saved]
        if missing:
            raise ValueError(f"{path}: missing {', '.join(missing)} (a truncated or hand-edited fit file?)")
        data_path = path.with_name(Path(str(saved["data"])).name)  # beside the JSON, never elsewhere
        if not data_path.is_file():
            raise FileNotFoundError(f"{path}: its data file {data_path} does not exist")
        try:
            with np.load(data_path, allow_pickle=False) as z:
                arrays = {k: np.asarray(z[k]) for k in ("sharp", "depth_m", "observed", "weights", "residual")}
                for k in ("camera_psf", "camera_mtf"):
                    arrays[k] = np.asarray(z[k]) if k in z.files else np.zeros(0)
                data_id = str(z["fit_id"]) if "fit_id" in z.files else None
        except Exception as err:  # zipfile, zlib, EOF, pickle and key errors of a damaged or foreign file
            raise ValueError(f"{data_path}: not the data of a vrr fit ({type(err).__name__}: {err})") from None
        if saved.get("fit_id") is not None or data_id is not None:
            if saved.get("fit_id") != data_id:
                raise ValueError(f"{path} and {data_path.name} are from different saves (fit ids "
                                 f"{saved.get('fit_id')} and {data_id}: a save interrupted between its two files, or "
                                 f"a file copied from another fit); refit, or restore the pair")
        try:
            g = dict(saved["geometry"])
            g["focus_m"] = float(g["focus_m"])
            settings = FitSettings.from_dict(saved["settings"])
            eye = Eye.from_dict(saved["eye"], source=str(path))
        except (TypeError, KeyError) as err:
            raise ValueError(f"{path}: damaged geometry, settings or eye ({type(err).__name__}: {err})") from None
        _check_saved_fit(path, saved, arrays, settings, g)
        data = FitData(arrays["sharp"].astype(np.float64), arrays["depth_m"].astype(np.float64),
                       arrays["observed"].astype(np.float64),
                       arrays["weights"].astype(np.float64) if arrays["weights"].size else None,
                       *(arrays[k].astype(np.float64) if arrays[k].size else None for k in ("camera_psf", "camera_mtf")))

        def build(s: dict, residual=None, alternatives=()) -> ImageFit:
            good, psf, orders_score = s["goodness"], s["psf"], s.get("unmodelled_orders_score", {})
            return cls(eye.with_zernike(jnp.asarray(s["zernike_um"], jnp.result_type(float))),
                       np.asarray(s["zernike_um"]), np.asarray(s["shift_px"]), s["gain"], s["offset"],
                       s["noise_sigma"], s["neg_log_likelihood"], s["iterations"], s["converged"],
                       np.asarray(s["covariance"]), tuple(s["parameter_names"]), saved.get("ambiguous", False),
                       alternatives, np.asarray(s["theta"]), np.asarray(s["fisher_covariance"]),
                       good["used_fraction"], good["reduced_chi2"], good["residual_correlation"],
                       good["noise_sigma_estimate"], good["misfit"], residual, psf["method"], psf["size"],
                       psf["lost_fraction"], settings, g, data,
                       camera_blur_var_px2=float(s["camera"]["blur_var_px2"]), start=s["start"],
                       log_evidence=float(s["log_evidence"]), uncertainty=s["uncertainty"],
                       discrepancy_covariance=None if s["discrepancy_covariance"] is None
                       else np.asarray(s["discrepancy_covariance"]),
                       tail_dof=_saved_tail_dof(path, s.get("error_distribution")),
                       unmodelled_orders_correction_um=None if s.get("unmodelled_orders_correction_um") is None
                       else np.asarray(s["unmodelled_orders_correction_um"], np.float64),
                       unmodelled_orders_score=float(orders_score.get("score", float("nan"))),
                       unmodelled_orders_dof=int(orders_score.get("dof", 0)),
                       discrepancy_shifts_um={k: np.asarray(v, np.float64)
                                              for k, v in s.get("discrepancy_shifts_um", {}).items()})

        alternatives = tuple(build(a) for a in saved.get("alternatives", []))
        return build(saved, arrays["residual"] if arrays["residual"].size else None, alternatives)


def _saved_tail_dof(path, dist: dict | None) -> float | None:
    """A fit file's ``error_distribution`` as ν (None: Gaussian; files written before it had Gaussian
    intervals)."""
    if dist is None or dist.get("family") == "gaussian":
        return None
    if (dist.get("family") != "student-t" or not isinstance(dist.get("dof"), (int, float))
            or dist["dof"] <= MIN_TAIL_DOF):
        raise ValueError(f"{path}: error_distribution {dist!r}: expected gaussian, or student-t with dof > "
                         f"{MIN_TAIL_DOF:g}")
    return float(dist["dof"])


def _or_empty(a) -> np.ndarray:
    return np.zeros(0) if a is None else np.asarray(a)


def _check_saved_fit(path: Path, saved: dict, arrays: dict, settings: FitSettings, geometry: dict) -> None:
    """A loaded fit validated as a fresh fit would be, before anything samples it: real, finite
    arrays of matching shapes and channels, a parameter vector and covariances of the model's size,
    a symmetric positive semi-definite covariance, a positive noise σ and a usable geometry."""
    def bad(what: str):
        raise ValueError(f"{path}: {what} (a damaged or hand-edited fit file?)")

    for name in ("sharp", "depth_m", "observed", "weights", "residual", "camera_psf", "camera_mtf"):
        a = arrays[name]
        if a.dtype.kind not in "fiu" or a.dtype == bool:
            bad(f"its data {name!r} has dtype {a.dtype}; expected real numbers")
    sharp, depth, observed = arrays["sharp"], arrays["depth_m"], arrays["observed"]
    if sharp.ndim != 3 or sharp.shape[-1] < 1 or min(sharp.shape[:2]) < 1:
        bad(f"its sharp scene has shape {sharp.shape}; expected H x W x C")
    if depth.shape != sharp.shape[:2]:
        bad(f"its depth {depth.shape} does not match the scene {sharp.shape[:2]}")
    if observed.ndim != 3 or observed.shape[-1] != sharp.shape[-1]:
        bad(f"its photo has shape {observed.shape} against a scene of {sharp.shape[-1]} channels")
    if any(o > s_ for o, s_ in zip(observed.shape[:2], sharp.shape[:2])):
        bad(f"its photo {observed.shape[:2]} is larger than its scene {sharp.shape[:2]}")
    if not (np.all(np.isfinite(sharp)) and np.all(np.isfinite(observed))):
        bad("its scene or photo holds NaN/inf")
    if np.any(sharp < 0):
        bad("its scene holds negative light")
    if np.any(np.isnan(depth)) or np.any(depth <= 0):
        bad("its depth holds NaN or non-positive values")
    w = arrays["weights"]
    if w.size and (w.shape != observed.shape[:2] or not np.all(np.isfinite(w)) or np.any(w < 0)):
        bad(f"its weights ({w.shape}) are not a finite, non-negative map of the photo's {observed.shape[:2]}")
    r = arrays["residual"]
    if r.size and r.shape != observed.shape:
        bad(f"its residual {r.shape} does not match the photo {observed.shape}")
    n_par = n_modes(settings.n_max) - 3 + len(camera_parameter_names(settings))
    try:
        theta = np.asarray(saved["theta"], np.float64)
        z = np.asarray(saved["zernike_um"], np.float64)
        cov = np.asarray(saved["covariance"], np.float64)
        fisher = np.asarray(saved.get("fisher_covariance", saved["covariance"]), np.float64)
        sigma = float(saved["noise_sigma"])
        names = list(saved["parameter_names"])
    except (TypeError, ValueError, KeyError) as err:
        bad(f"its numbers do not parse ({type(err).__name__}: {err})")
    if theta.shape != (n_par,) or z.shape != (n_modes(settings.n_max),) or len(names) != n_par:
        bad(f"theta {theta.shape}, zernike_um {z.shape} and {len(names)} names do not match n_max="
            f"{settings.n_max} ({n_par} parameters)")
    for name, m in (("covariance", cov), ("fisher_covariance", fisher)):
        if m.shape != (n_par, n_par):
            bad(f"its {name} has shape {m.shape}; expected {n_par} x {n_par}")
        if not np.all(np.isfinite(m)):
            bad(f"its {name} holds NaN/inf")
        scale = max(float(np.max(np.abs(m))), 1e-300)
        if np.max(np.abs(m - m.T)) > 1e-6 * scale:
            bad(f"its {name} is not symmetric")
    low = float(np.linalg.eigvalsh(cov)[0])
    if low < -1e-9 * max(float(np.max(np.abs(cov))), 1e-300) or np.any(np.diag(cov) <= 0):
        bad(f"its covariance is not positive definite (smallest eigenvalue {low:.3g})")
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(z))):
        bad("its coefficients hold NaN/inf")
    if not (math.isfinite(sigma) and sigma > 0):
        bad(f"its noise_sigma is {sigma}; expected a positive number")
    for key in ("fov_deg", "pupil_diameter_mm"):
        v = geometry.get(key)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not (math.isfinite(v) and v > 0):
            bad(f"its geometry {key} is {v!r}")
    if not (0 < geometry["fov_deg"] < 180) or not (geometry["focus_m"] > 0):
        bad(f"its geometry (fov_deg {geometry['fov_deg']}, focus_m {geometry['focus_m']}) is out of range")
    kd = np.asarray(geometry.get("key_data", []))
    if kd.dtype.kind not in "iu" or kd.size == 0:
        bad("its geometry key_data is not a PRNG key")


@dataclasses.dataclass(frozen=True)
class FitData:
    """What a fit was fitted to: the sharp scene [H', W', C] and its depth (m), the photo [H, W, C]
    (linear), the user's per-pixel weights [H, W] (or None) and a measured camera PSF [k, k] or MTF
    [n, 2] (or None; :func:`vrr_jax.camera.measured_transfer`)."""

    sharp: np.ndarray
    depth_m: np.ndarray
    observed: np.ndarray
    weights: np.ndarray | None = None
    camera_psf: np.ndarray | None = None
    camera_mtf: np.ndarray | None = None


COVARIANCES = ("robust", "fisher", "hessian")
START_NUDGE_UM = 0.005  # added to every fitted coefficient of the first start (see ImageFitter.fit)
# "auto" fits with wave optics whenever its pupil grid stays this small (else splat, with a warning).
# Measured (inverse study, 128² at 3.75′, 5 mm, 1% noise): diffraction changes those photos by only
# 0.08% RMS, yet splat fits of diffraction-true photos were biased by 3–13 σ; wave fits by ≤ 0.7 σ.
FIT_WAVE_MAX_PUPIL_SAMPLES = 512
MISFIT_CHI2 = 1.25  # residual variance above 1.25x the noise variance: the model does not explain the photo
MISFIT_CORRELATION = 0.1  # white noise has lag-1 autocorrelation ~ 1/sqrt(N); model misfit is smooth
# The unmodelled orders' score beyond the χ² quantile 1 − p: more of them than the population prior allows.
UNMODELLED_ORDERS_MISFIT_P = 0.01


def camera_parameter_names(settings: FitSettings) -> tuple[str, ...]:
    """The camera's parameters in θ, after the coefficients, in order: registration, exposure, and the
    blur and the crosstalk where ``settings`` fits them (``camera_blur`` resolved)."""
    return (("shift_col_px", "shift_row_px", "gain", "offset")
            + (("camera_blur_var_px2",) if settings.camera_blur == "fit" else ())
            + (("camera_crosstalk_var_px2",) if settings.camera_crosstalk == "fit" else ()))


def chi2_survival(x: float, dof: int) -> float:
    """P(χ²_dof ≥ x) for an integer ``dof`` in closed form (h = x/2): ``e^{−h} Σ_{i<dof/2} hⁱ/i!`` for
    even dof, ``erfc(√h) + e^{−h} Σ_{i=1}^{(dof−1)/2} h^{i−½}/Γ(i+½)`` for odd; NaN for dof < 1 or x NaN."""
    if dof < 1 or not math.isfinite(x):
        return float("nan")
    h = max(float(x), 0.0) / 2
    if dof % 2 == 0:
        return math.exp(-h) * sum(h**i / math.factorial(i) for i in range(dof // 2))
    return math.erfc(math.sqrt(h)) + math.exp(-h) * sum(h ** (i - 0.5) / math.gamma(i + 0.5)
                                                          for i in range(1, (dof - 1) // 2 + 1))


def unmodelled_orders_score(gram, proj) -> tuple[float, int]:
    """The score test of the unmodelled orders' prior: ``s = b′ᵀ (G′ + G′²)⁺ b′`` and its degrees of
    freedom (the rank kept), from G′ = DᵀP⊥D and b′ = DᵀP⊥r in units of the fitted noise σ (the module
    docstring's model discrepancy). If the photo is r = D u + ε with u ~ N(0, I) (the eye's orders drawn
    from the prior) and ε white unit noise, then b′ = G′u + DᵀP⊥ε has covariance G′² + G′, so s is χ²
    with rank(G′) degrees of freedom; where the photo sees the orders well (G′ ≫ 1) s ≈ |E[u]|², their
    size in units of the population's. Directions the photo cannot see (eigenvalues of G′ below 10⁻⁹
    of its largest) are left out."""
    gram = np.asarray(gram, np.float64)
    g, v = np.linalg.eigh(0.5 * (gram + gram.T))
    keep = g > 1e-9 * max(float(g.max()), 1e-300)
    b = v[:, keep].T @ np.asarray(proj, np.float64)
    return float(np.sum(b**2 / (g[keep] + g[keep] ** 2))), int(keep.sum())


def white_noise_sigma(image, used=None) -> float:
    """σ of the white noise in ``image`` (e.g. a fit's residual): the RMS of the finest diagonal Haar
    wavelet coefficients ``d = (a − b − c + e)/2`` of the 2×2 blocks wholly inside ``used``, averaged
    over channels. ``var d`` is the mean variance of the block's four pixels, so this is right for
    heteroscedastic (Poisson) noise too, where the median rule (Donoho & Johnstone's MAD/0.6745)
    sees the dark pixels' smaller noise and flagged half the Poisson photos of the inverse study as
    misfits. A smooth model error has almost nothing at that scale, so this sees the noise (and
    quantisation) only."""
    x = np.asarray(image, np.float64)
    x = x[..., None] if x.ndim == 2 else x
    h, w = (x.shape[0] // 2) * 2, (x.shape[1] // 2) * 2
    x = x[:h, :w]
    u = np.ones((h, w), bool) if used is None else np.asarray(used, bool)[:h, :w]
    block = u[0::2, 0::2] & u[0::2, 1::2] & u[1::2, 0::2] & u[1::2, 1::2]
    if not block.any():
        return float("nan")
    d = 0.5 * (x[0::2, 0::2] - x[0::2, 1::2] - x[1::2, 0::2] + x[1::2, 1::2])[block]
    return float(np.mean(np.sqrt(np.mean(d**2, axis=0))))


def _goodness(resid, w, rss, dof, noise_sigma, noise_model) -> dict:
    """Reduced χ², residual autocorrelation and the misfit flag of a fit (see the module docstring)."""
    used = w > 0
    r = resid * used[..., None]
    pairs = [(r[1:] * r[:-1], used[1:] & used[:-1]), (r[:, 1:] * r[:, :-1], used[:, 1:] & used[:, :-1])]
    num = sum(float((p * m[..., None]).sum()) for p, m in pairs)
    den_n = sum(int(m.sum()) for _, m in pairs) * r.shape[-1]
    variance = float((r**2).sum()) / max(int(used.sum()) * r.shape[-1], 1)
    rho = num / max(den_n, 1) / max(variance, 1e-300)
    sigma_photo = white_noise_sigma(resid, used) if noise_model == "gaussian" else float("nan")
    if noise_model == "poisson":
        chi2 = float("nan")
    else:
        reference = noise_sigma if noise_sigma is not None else sigma_photo
        chi2 = rss / dof / max(reference, 1e-12) ** 2
    misfit = bool((np.isfinite(chi2) and chi2 > MISFIT_CHI2) or rho > MISFIT_CORRELATION)
    return dict(reduced_chi2=float(chi2), residual_correlation=float(rho), noise_sigma_estimate=sigma_photo,
                misfit=misfit)


def wave_pupil_samples(defocus_D, pupil_diameter_mm: float, wavelength_nm: float, aberration_mrad: float,
                       grid_mrad: float) -> int:
    """Pupil samples for a fit's wave PSFs, fixed before the eye is known: the rule of
    :func:`vrr_jax.psf.psf_stack` (:func:`~vrr_jax.psf.wave_samples_needed`) with the largest defocus
    slope plus ``aberration_mrad`` in place of the eye's own ray angles."""
    slope_mrad = float(np.max(np.abs(defocus_D))) * pupil_diameter_mm / 2 + aberration_mrad
    return default_pupil_samples(wave_samples_needed(pupil_diameter_mm, slope_mrad, grid_mrad, wavelength_nm))


def _as_image(x) -> np.ndarray:
    """``x`` as float64 [H, W, C] (a grey [H, W] image gets one channel)."""
    x = np.asarray(x, dtype=np.float64)
    return x[..., None] if x.ndim == 2 else x


class ImageFitter:
    """The forward model and solver of one scene, compiled once: fit many photos without recompiling.

    ``ImageFitter(sharp, depth_m, fov_deg=..., focus_m=..., pupil_diameter_mm=..., key=...,
    settings=FitSettings(...)).fit(observed)`` is :func:`fit_image` (flat keywords of
    :class:`~vrr_jax.settings.FitSettings` change a copy of ``settings``). The scene and the photo
    are arguments of the compiled programs, so a study over many eyes of the same scene compiles
    once. Built in steps: the frame (:meth:`_frame`), the layers, the PSFs (:meth:`_choose_psf`),
    the model and solvers (:meth:`_compile`), the trust weights (:meth:`_trust_weights`).
    """

    def __init__(self, sharp, depth_m, *, fov_deg: float, focus_m: float, pupil_diameter_mm: float,
                 key: PRNGKeyArray, settings: FitSettings | None = None, weights=None, observed_shape=None,
                 camera_psf=None, camera_mtf=None, **changes):
        s = FitSettings.of(settings, **changes)
        sharp = _as_image(sharp)
        k = self.supersample = s.sharp_supersample
        if sharp.shape[0] % k or sharp.shape[1] % k:
            raise ValueError(f"sharp_supersample={k}: the sharp image's sides {sharp.shape[:2]} must be multiples of "
                             f"{k} (whole {k}x{k} blocks per photo pixel)")
        photo_frame = (sharp.shape[0] // k, sharp.shape[1] // k) + sharp.shape[2:]  # the rendered frame, photo pixels
        measured = camera_psf is not None or camera_mtf is not None
        s = s.replace(camera_blur=("off" if measured else "fit") if s.camera_blur == "auto" else s.camera_blur)
        lam, nu, floor = s.error_model()  # resolved: what the fit file records
        s = s.replace(uncertainty_scale=lam, uncertainty_tail_dof=nu, uncertainty_floor_um=floor,
                      unmodelled_orders=s.resolved_unmodelled_orders())
        self.camera_psf = None if camera_psf is None else np.asarray(camera_psf, np.float64)
        self.camera_mtf = None if camera_mtf is None else np.asarray(camera_mtf, np.float64)
        self.transfer = (measured_transfer(photo_frame, psf=self.camera_psf, mtf=self.camera_mtf)
                         if measured else None)
        self.camera_names = camera_parameter_names(s)
        self.n_camera = len(self.camera_names)
        depth_np = np.asarray(depth_m, dtype=np.float64)
        if depth_np.shape != sharp.shape[:2]:
            raise ValueError(f"depth_m {depth_np.shape} does not match the images {sharp.shape[:2]}")
        self.vergence = vergence_D(depth_np)
        self.single_depth = bool(np.ptp(self.vergence) < 1e-9)
        self.margin, self.shape = self._frame(photo_frame, observed_shape)
        self.n_coef = n_modes(s.n_max)
        self.n_fit = self.n_coef - 3
        self.fov_deg, self.focus_m, self.pupil_diameter_mm, self.key = float(fov_deg), focus_m, pupil_diameter_mm, key
        self.pixel_arcmin = pixel_arcmin(fov_deg, sharp.shape[1])  # the model's render pitch
        self.photo_pixel_arcmin = k * self.pixel_arcmin
        self.dtype = jnp.result_type(float)
        self.base = Eye(jnp.zeros(self.n_coef, self.dtype), float(pupil_diameter_mm), float(s.wavelength_nm))
        self.setup = plan_render(depth_np, fov_deg=fov_deg, width_px=sharp.shape[1],
                                 pupil_diameter_mm=pupil_diameter_mm, focus_m=focus_m, settings=s.render)
        psf = self._choose_psf(s)
        self.psf_method, self.psf_size = psf.method, psf.size
        self.settings = s.replace(render=s.render.replace(psf=psf))  # resolved: what a saved fit rebuilds
        self.user_weights = None if weights is None else np.asarray(weights, dtype=np.float64)
        self.sharp, self.depth_m = sharp, depth_np
        # The scene enters the compiled functions as arguments, not as constants baked into the program
        # (XLA would otherwise constant-fold the layer FFTs at compile time).
        self._scene = (jnp.asarray(sharp, self.dtype), jnp.asarray(self.vergence, self.dtype))
        self._compile()
        self.weights = self._trust_weights(self.user_weights)
        self._w = jnp.asarray(self.weights, self.dtype)

    # --- construction steps ------------------------------------------------------------------
    @staticmethod
    def _frame(sharp_shape, observed_shape):
        """The photo's margin inside ``sharp`` (rows, cols) and its shape."""
        obs_hw = sharp_shape[:2] if observed_shape is None else tuple(int(v) for v in observed_shape[:2])
        margin = ((sharp_shape[0] - obs_hw[0]) // 2, (sharp_shape[1] - obs_hw[1]) // 2)
        if min(margin) < 0 or any(2 * m != sz - o for m, sz, o in zip(margin, sharp_shape, obs_hw)):
            raise ValueError(f"observed {obs_hw} and sharp {sharp_shape[:2]} differ in size: the photo must be the "
                             f"centre crop of sharp (equal, or sharp larger by the same margin on both sides)")
        return margin, obs_hw + tuple(sharp_shape[2:])

    def _reach_mrad(self, vergence, s: FitSettings):
        """Geometric blur radius (mrad) of a point at ``vergence``: defocus plus the aberration allowance."""
        return np.abs(1.0 / self.focus_m - np.asarray(vergence)) * 0.5 * self.pupil_diameter_mm + s.aberration_mrad

    def _choose_psf(self, s: FitSettings) -> PSFSettings:
        """The concrete PSF settings of the model: the grid for the scene's largest blur (the rule of
        :func:`~vrr_jax.psf.psf_stack`'s ``size=None``), the wave pupil grid, and the method ``AUTO``
        picks (module docstring)."""
        psf = s.render.psf
        reach = float(self._reach_mrad([self.vergence.min(), self.vergence.max()], s).max())
        size = psf.size or grid_size_for_angle(reach, self.pixel_arcmin)
        samples = psf.pupil_samples or wave_pupil_samples(self.setup.defocus_D, self.pupil_diameter_mm,
                                                          s.wavelength_nm, s.aberration_mrad,
                                                          size * self.pixel_arcmin * ARCMIN_IN_MRAD)
        method = psf.method
        if method is AUTO:
            method = "wave" if samples <= FIT_WAVE_MAX_PUPIL_SAMPLES else "splat"
            if method == "splat":
                warn(f"fitting with geometric (splat) PSFs: wave optics would need {samples} pupil samples "
                     f"(> {FIT_WAVE_MAX_PUPIL_SAMPLES}) for this scene's blur; diffraction in the photo is "
                     f"not modelled and can bias the fit")
        return psf.replace(method=method, size=int(size), pupil_samples=int(samples) if method == "wave" else None)

    def _compile(self) -> None:
        """The jitted model, NLL, solvers and fit summary (closures over the static setup)."""
        s, setup, base, n_fit = self.settings, self.setup, self.base, self.n_fit
        (m_r, m_c), (h_o, w_o) = self.margin, self.shape[:2]
        noise_model, key = s.noise_model, self.key
        sigma = 1.0 if s.noise_sigma is None else float(s.noise_sigma)

        fit_blur = s.camera_blur == "fit"
        i_crosstalk = (self.camera_names.index("camera_crosstalk_var_px2") if s.camera_crosstalk == "fit"
                       else None)  # its index in the camera's parameters
        transfer = None if self.transfer is None else jnp.asarray(self.transfer)

        k = self.supersample

        def camera_filter(img, cam, sharp_pixels=s.sharp_pixels):
            """The camera's linear optics on a rendered frame (:mod:`vrr_jax.camera`: sub-pixel shift,
            the pixel convention, its blur) and the photo's crop. With ``sharp_supersample`` k > 1 the
            frame is k× finer than the photo: shift and blur act there (in photo pixels: ×k, ×k²),
            then each photo pixel integrates its k × k block, then a measured camera transfer (given
            in photo pixels) acts on the photo's grid."""
            crosstalk = 0.0 if i_crosstalk is None else cam[i_crosstalk]
            if k == 1:
                out = apply_camera(img, cam[:2], blur_var_px2=cam[4] if fit_blur else 0.0, crosstalk_var_px2=crosstalk,
                                   sharp_pixels=sharp_pixels, transfer=transfer)
            else:
                out = integrate_pixels(apply_camera(img, k * cam[:2], blur_var_px2=k * k * cam[4] if fit_blur else 0.0,
                                                    sharp_pixels=sharp_pixels), k)
                if transfer is not None or i_crosstalk is not None:
                    out = apply_camera(out, jnp.zeros(2, out.dtype), crosstalk_var_px2=crosstalk, transfer=transfer)
            return out[m_r:m_r + h_o, m_c:m_c + w_o]

        def camera(img, cam, sharp_pixels=s.sharp_pixels):
            """The photo of a rendered frame: the camera's optics, then gain and offset."""
            return cam[2] * camera_filter(img, cam, sharp_pixels) + cam[3]

        def make_render_eye(render_settings):
            def render_eye(c_fit, scene):
                """The rendered frame of the eye c_3, c_4, … (any length: the fitted ones, or more)."""
                c = jnp.concatenate([jnp.zeros(3, c_fit.dtype), c_fit])
                return render_planned(scene[0], scene[1], base.with_zernike(c), setup, settings=render_settings,
                                      key=key, check_inputs=False)[0]  # checked once in __init__ / fit

            return render_eye

        def photo_tangents(d_img, cam, sharp_pixels=s.sharp_pixels):
            """Tangents of a rendered frame [..., T] as tangents of the photo: the camera is linear in
            the frame, so its optics and gain act on each."""
            return cam[2] * jax.vmap(lambda d: camera_filter(d, cam, sharp_pixels), in_axes=-1, out_axes=-1)(d_img)

        def make_predict(render_settings, sharp_pixels=s.sharp_pixels):
            render_eye = make_render_eye(render_settings)

            def predict(theta, scene):
                return camera(render_eye(theta[:n_fit], scene), theta[n_fit:], sharp_pixels)

            def jacobian(theta, scene):
                """∂predict/∂theta [h, w, C, P]: forward tangents through the render for the n_fit
                coefficients only (the camera's 4 parameters act after it: their columns come from
                the rendered frame, without pushing zero tangents through the PSFs and layers)."""
                c_fit, cam = theta[:n_fit], theta[n_fit:]
                img, d_img = jax.vmap(lambda t: jax.jvp(lambda c: render_eye(c, scene), (c_fit,), (t,)),
                                      out_axes=(None, -1))(jnp.eye(n_fit, dtype=theta.dtype))
                return jnp.concatenate([photo_tangents(d_img, cam, sharp_pixels),
                                        jax.jacfwd(lambda k: camera(img, k, sharp_pixels))(cam)], axis=-1)

            return predict, jacobian

        # Splat PSFs: a smooth (1-pixel tent) model finds the minimum from far away; the refined model
        # (deposits on a refine_supersample× finer grid, default splat_supersample_for: L1 ≤ 0.01 against
        # converged rays) polishes it. Wave PSFs are smooth in the coefficients: one stage.
        psf = s.render.psf
        refine_sub = splat_supersample_for(psf.size) if s.refine_supersample is None else s.refine_supersample
        refine = psf.method == "splat" and refine_sub > 1
        splat = psf.method == "splat"
        fit_render = s.render.replace(psf=psf.replace(splat_supersample=refine_sub)) if splat else s.render
        predict, jacobian = make_predict(fit_render)
        coarse = make_predict(s.render.replace(psf=psf.replace(splat_supersample=1))) if refine else (predict, jacobian)

        def nll_of_prediction(pred, obs, sigma_value, w):
            if noise_model == "poisson":
                pred = jnp.maximum(pred, 1e-9)
                return jnp.sum(w[..., None] * (pred - obs * jnp.log(pred)))
            return 0.5 * jnp.sum(w[..., None] * (pred - obs) ** 2) / sigma_value**2

        def neg_log_likelihood(theta, obs, sigma_value, scene, w):
            return nll_of_prediction(predict(theta, scene), obs, sigma_value, w)

        def make_solve(model_and_jacobian):
            model, model_jacobian = model_and_jacobian

            @jit_fast_compile
            def solve(theta0, obs, scene, w, returning_to):
                if noise_model == "gaussian":
                    root_w = jnp.sqrt(w)[..., None]

                    def jacobian(t):  # of the residuals below
                        jac = model_jacobian(t, scene) * (root_w / sigma)[..., None]
                        return jac.reshape(-1, t.size)

                    sol = optx.least_squares(lambda t, a: ((model(t, a[1]) - a[0]) * a[2]).ravel() / sigma,
                                             _LevenbergMarquardt(rtol=s.rtol, atol=s.atol, norm=optx.rms_norm,
                                                                 jacobian=jacobian),
                                             theta0, args=(obs, scene, root_w), max_steps=s.max_steps, throw=False,
                                             options={"returning_to": returning_to})
                    # The residuals and their Jacobian at the solution (the last accepted point's):
                    # the covariance summary needs nothing else (summary_at_solution).
                    at_solution = (sol.state.f_info.residual, sol.state.descent_state.jac)
                else:
                    sol = optx.minimise(lambda t, a: nll_of_prediction(model(t, a[1]), a[0], 1.0, a[2]),
                                        optx.BFGS(rtol=s.rtol, atol=s.atol), theta0, args=(obs, scene, w),
                                        max_steps=s.max_steps, throw=False)
                    at_solution = None
                return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"], at_solution

            return solve

        coarse_solve = make_solve(coarse)
        fine_solve = make_solve((predict, jacobian)) if refine else None

        nowhere = (np.full(n_fit, np.nan, self.dtype), np.zeros((), self.dtype), np.zeros((), self.dtype))  # host arrays

        def solve(theta0, obs, scene, w, returning_to=None):
            """``(theta, converged, steps, at_solution)``: ``at_solution`` the weighted residuals and their
            Jacobian at ``theta`` (Gaussian noise; None for Poisson). ``returning_to``: a known minimum's
            coefficients, its Σ r² and a radius (:class:`_LevenbergMarquardt`); the last stage stops
            once back there. None: the solver's own stopping rules alone (NaN coefficients, never near)."""
            last = nowhere if returning_to is None else tuple(np.asarray(v, self.dtype) for v in returning_to)
            theta, ok, steps, at_solution = coarse_solve(theta0, obs, scene, w, nowhere if fine_solve else last)
            if fine_solve is None:
                return theta, ok, steps, at_solution
            theta, ok, more, at_solution = fine_solve(theta, obs, scene, w, last)
            return theta, ok, steps + more, at_solution

        tile, covariance = s.tile_px, s.covariance

        def rss_and_nll(pred, obs, sigma_value, w):
            return jnp.sum(w[..., None] * (pred - obs) ** 2), nll_of_prediction(pred, obs, sigma_value, w)

        @jit_fast_compile
        def losses(theta, obs, sigma_value, scene, w):
            """Weighted RSS and NLL at ``theta`` (one forward render)."""
            return rss_and_nll(predict(theta, scene), obs, sigma_value, w)

        @jit_fast_compile
        def summary(theta, obs, sigma_value, scene, w):
            """Weighted RSS, NLL, the information matrix (Fisher or Hessian), the tile-summed scores
            (the sandwich's meat) and the residual image at ``theta``, in one program."""
            pred = predict(theta, scene)
            resid = pred - obs
            rss, nll = rss_and_nll(pred, obs, sigma_value, w)
            if covariance == "hessian":  # the observed information; no sandwich
                info = jax.hessian(neg_log_likelihood)(theta, obs, 1.0, scene, w)
                return rss, nll, info, jnp.zeros_like(info), resid
            jac = jacobian(theta, scene).reshape(-1, theta.size)  # [N, P]
            # Fisher weight per datum: w/σ² (Gaussian) or w/μ (Poisson); score per datum ∝ J·w·r (/μ).
            pixel_w = jnp.broadcast_to(w[..., None], pred.shape).ravel()[:, None]
            inv_var = 1.0 / jnp.maximum(pred.ravel(), 1e-9)[:, None] if noise_model == "poisson" else 1.0
            info = jac.T @ (jac * pixel_w * inv_var)
            scores = (jac * pixel_w * inv_var * resid.ravel()[:, None]).reshape(pred.shape + (-1,))
            return rss, nll, info, tile_meat(scores), resid

        def tile_meat(scores):
            """Σ_tiles g gᵀ of the per-datum scores [h, w, C, P] summed over tile_px² tiles (the sandwich's meat)."""
            h, w_ = scores.shape[:2]
            hp, wp = -(-h // tile) * tile, -(-w_ // tile) * tile
            scores = jnp.pad(scores, ((0, hp - h), (0, wp - w_), (0, 0), (0, 0)))
            g = scores.reshape(hp // tile, tile, wp // tile, tile, -1, scores.shape[-1]).sum(axis=(1, 3, 4))
            g = g.reshape(-1, g.shape[-1])
            return g.T @ g

        @jit_fast_compile
        def summary_at_solution(residual, jac_r, w):
            """:func:`summary`'s values (σ = 1, Gaussian noise, Fisher information) from a solve's weighted
            residuals ``r = √w (pred − obs)/σ_s`` and their Jacobian ``J_r = √w J/σ_s`` at its solution
            (``σ_s`` the solve's scale): RSS = σ_s² Σ r², NLL = RSS/2, information Σ w J Jᵀ = σ_s² J_rᵀ J_r,
            scores w J (pred − obs) = σ_s² J_r r, the residual image r σ_s/√w where w > 0 (0 elsewhere) —
            no render and no Jacobian of its own (one fewer program to compile)."""
            shape = (h_o, w_o, residual.size // (h_o * w_o))
            s2 = sigma**2
            rss = s2 * jnp.sum(residual**2)
            root_w = jnp.sqrt(w)[..., None]
            resid = jnp.where(root_w > 0, residual.reshape(shape) * sigma / jnp.where(root_w > 0, root_w, 1.0), 0.0)
            scores = (s2 * jac_r * residual[:, None]).reshape(shape + (-1,))
            return rss, 0.5 * rss, s2 * (jac_r.T @ jac_r), tile_meat(scores), resid

        alternatives = self._alternative_models(make_predict, refine_sub)
        # The unmodelled orders' tangents: the columns of the Cholesky factor of their second moment.
        orders_root = None
        if alternatives and s.unmodelled_orders > 0:
            moment = unmodelled_orders_covariance(s.n_max, s.unmodelled_orders, float(self.pupil_diameter_mm))
            if moment.size:
                orders_root = jnp.asarray(np.linalg.cholesky(moment + 1e-12 * np.eye(len(moment))).T, self.dtype)

        render_fit_eye = make_render_eye(fit_render)

        def orders_response(theta, scene):
            """∂predict/∂h · (M's Cholesky columns) at h = 0 [h, w, C, n_h]: how the photo would change
            had the eye the unmodelled orders at their population size (the fit's own render settings)."""
            c_fit, cam = theta[:n_fit], theta[n_fit:]
            zero = jnp.zeros(orders_root.shape[1], theta.dtype)
            _, d_img = jax.vmap(lambda v: jax.jvp(lambda h: render_fit_eye(jnp.concatenate([c_fit, h]), scene),
                                                  (zero,), (v,)), out_axes=(None, -1))(orders_root)
            return photo_tangents(d_img, cam)

        @jit_fast_compile
        def discrepancy_shifts(theta, obs, scene, w, residual, jac_r):
            """Linear response of the fitted θ to each plausible alternative forward model (the
            module docstring's model discrepancy): ``Δθ_k = (J_rᵀ J_r)⁻¹ J_rᵀ √w (μ_k − μ) / σ_s``,
            ``μ`` this model's prediction, from the solve's own weighted residuals ``r = √w (μ − obs)/σ_s``
            (so ``√w μ = σ_s r + √w obs``: no render of μ) and Jacobian ``J_r``: ``(shifts, seen)``,
            ``shifts`` [K + n_h, P] (the unmodelled orders' rows last: A's columns) and ``seen`` their
            ``(G, b)`` (None without them)."""
            root_w = jnp.sqrt(w)[..., None]
            weighted_pred = sigma * residual + (root_w * obs).ravel()
            scores = [jac_r.T @ ((alt(theta, scene) * root_w).ravel() - weighted_pred) / sigma
                      for alt in alternatives.values()]
            info = jac_r.T @ jac_r
            if orders_root is None:
                return jnp.linalg.solve(info, jnp.stack(scores).T).T, None
            # The unmodelled orders, whitened (u ~ N(0, I), h = Lu): their response D = ∂r/∂u, its part
            # the fitted parameters cannot absorb P⊥D (P⊥ = 1 − J_r (J_rᵀJ_r)⁻¹ J_rᵀ), G = DᵀP⊥D and
            # b = DᵀP⊥r — what the photo says about them (_with_discrepancy).
            d_r = (orders_response(theta, scene) * root_w[..., None]).reshape(-1, orders_root.shape[1]) / sigma
            scores += list((jac_r.T @ d_r).T)
            shifts = jnp.linalg.solve(info, jnp.stack(scores).T).T
            a = shifts[len(alternatives):].T  # [P, n_h]: (J_rᵀJ_r)⁻¹ J_rᵀ D
            perp_d = d_r - jac_r @ a
            perp_r = residual - jac_r @ jnp.linalg.solve(info, jac_r.T @ residual)
            return shifts, (perp_d.T @ perp_d, perp_d.T @ perp_r)

        self._solve_sigma = sigma
        self.alternative_names = tuple(alternatives)
        self.unmodelled_modes = 0 if orders_root is None else int(orders_root.shape[1])
        self._discrepancy_shifts = discrepancy_shifts if alternatives else None
        self._solve, self._summary, self._losses = solve, summary, losses
        self._summary_at_solution = summary_at_solution
        self._predict = jax.jit(predict)  # plain jit: called under a user's own jit (the posterior's)
        self._nll = jax.jit(neg_log_likelihood)

    def _alternative_models(self, make_predict, refine_sub) -> dict:
        """The plausible forward models the answer's spread is taken over (``model_discrepancy``):
        the other pixel convention of the sharp image (:mod:`vrr_jax.camera`) and the other PSF
        method (geometric rays against wave optics: diffraction modelled or not), each a function
        ``theta, scene → prediction``. Empty for ``"off"`` and for Poisson fits."""
        s = self.settings
        if s.model_discrepancy == "off" or s.noise_model != "gaussian":
            return {}
        other = "point" if s.sharp_pixels == "integrated" else "integrated"
        out = {f"sharp pixels {other}": make_predict(s.render, sharp_pixels=other)[0]}
        psf = s.render.psf
        self._alternative_wave_samples = None
        if psf.method == "wave":
            alt_psf = psf.replace(method="splat", pupil_samples=None, splat_supersample=refine_sub)
        else:
            samples = wave_pupil_samples(self.setup.defocus_D, self.pupil_diameter_mm, s.wavelength_nm,
                                         s.aberration_mrad, psf.size * self.pixel_arcmin * ARCMIN_IN_MRAD)
            alt_psf = psf.replace(method="wave", pupil_samples=samples) if samples <= FIT_WAVE_MAX_PUPIL_SAMPLES else None
            self._alternative_wave_samples = samples if alt_psf is not None else None
        if alt_psf is not None:
            out[f"psf {alt_psf.method}"] = make_predict(s.render.replace(psf=alt_psf))[0]
        return out

    def _trust_weights(self, weights) -> np.ndarray:
        """Per-pixel weights of the photo: the user's, times 0 where the model cannot be trusted
        (see the module docstring: the frame border within the blur reach, depth-edge bands)."""
        s = self.settings
        h_o, w_o = self.shape[:2]
        w = np.ones((h_o, w_o))
        if weights is not None:
            user = np.asarray(weights, dtype=np.float64)
            if user.shape != (h_o, w_o) or not np.all(np.isfinite(user)) or np.any(user < 0):
                raise ValueError(f"weights must be a finite, non-negative {h_o}x{w_o} map (the photo's size), got "
                                 f"shape {user.shape}")
            w = w * user
        pixel_mrad = self.photo_pixel_arcmin * ARCMIN_IN_MRAD
        k = self.supersample

        def reach_px(vergence):  # geometric blur radius (defocus + the aberration allowance), pixels
            return self._reach_mrad(vergence, s) / pixel_mrad + 1.0

        if s.border == "auto":
            b = int(math.ceil(reach_px(np.array([self.vergence.min(), self.vergence.max()])).max())) - min(self.margin)
            if b > 0:
                if 2 * b >= min(h_o, w_o):
                    raise ValueError(f"the blur reach ({b} px) covers the whole {h_o}x{w_o} photo from its border: "
                                     f"give a sharp scene larger than the photo, or border='keep'")
                w[:b], w[-b:], w[:, :b], w[:, -b:] = 0.0, 0.0, 0.0, 0.0
        if s.depth_edges == "exclude" and not self.single_depth:
            v = self.vergence
            threshold = 3.0 * float(self.setup.plan.spacing_D)
            edge = np.zeros(v.shape, dtype=bool)
            for axis in (0, 1):
                jump = np.abs(np.diff(v, axis=axis)) > threshold
                lo = [slice(None)] * 2
                hi = [slice(None)] * 2
                lo[axis], hi[axis] = slice(None, -1), slice(1, None)
                edge[tuple(lo)] |= jump
                edge[tuple(hi)] |= jump
            if edge.any():
                from scipy.ndimage import distance_transform_edt

                radius = float(reach_px(v[edge]).max())
                band = distance_transform_edt(~edge) <= k * radius  # on the sharp image's grid
                band = integrate_pixels(band.astype(np.float64), k) > 0  # any of its block: photo pixels
                m_r, m_c = self.margin
                w = w * ~band[m_r:m_r + h_o, m_c:m_c + w_o]
        if w.sum() <= 0 or (w > 0).sum() < 4 * (self.n_fit + self.n_camera):
            raise ValueError(f"only {(w > 0).sum()} of {h_o * w_o} photo pixels are left after the border, depth-edge "
                             f"and user masks: too few to fit {self.n_fit + self.n_camera} parameters (use a larger photo or scene, "
                             f"or border='keep' / depth_edges='keep')")
        return w

    # --- the model ---------------------------------------------------------------------------
    def predict(self, theta) -> jax.Array:
        """The model image for a parameter vector (c_3 … c_{J−1}, shift, gain, offset), in the photo's frame."""
        return self._predict(jnp.asarray(theta, self.dtype), self._scene)

    def neg_log_likelihood(self, theta, observed, noise_sigma: float = 1.0) -> jax.Array:
        """NLL of ``observed`` at ``theta`` (Gaussian with σ = ``noise_sigma``, or Poisson); traceable."""
        theta = jnp.asarray(theta)
        dt = theta.dtype
        obs = jnp.asarray(_as_image(observed), dt)
        return self._nll(theta, obs, jnp.asarray(noise_sigma, dt), (self._scene[0].astype(dt),
                                                                     self._scene[1].astype(dt)), self._w.astype(dt))

    def _eye(self, zernike_um) -> Eye:
        """The model's eye for a coefficient vector (OSA j from 0, µm; cut to the fitted modes; cast on
        the host, concrete values only)."""
        return self.base.with_zernike(np.asarray(zernike_um, self.dtype)[: self.n_coef])

    def psf_diagnostics(self, zernike_um, *, on_clip: str | None = None) -> PSFStack:
        """The model's PSF stack for an eye, concrete (its clipping is reported by ``psf_stack``, as
        the model's ``on_clip`` says unless ``on_clip`` is given)."""
        psf = self.settings.render.psf
        return psf_stack(self._eye(zernike_um), self.setup.defocus_D, pixel_arcmin=self.pixel_arcmin, key=self.key,
                         frame="subject", settings=psf if on_clip is None else psf.replace(on_clip=on_clip))

    def _grid_loss(self, zernike_um) -> float:
        """The largest energy fraction the model's PSF grid loses for an eye (over the layers), warned
        in the fit's own terms (``psf_size``, ``--psf-size``) above the grid's ``clip_tolerance``."""
        psf = self.settings.render.psf
        lost = np.asarray(self.psf_diagnostics(zernike_um, on_clip="ignore").lost_fraction, dtype=np.float64)
        worst = int(np.argmax(lost))
        if lost[worst] > psf.clip_tolerance and psf.on_clip != "ignore":
            needed = psf_grid_size(self._eye(zernike_um), self.setup.defocus_D, pixel_arcmin=self.pixel_arcmin, method=psf.method,
                                   lost_fraction=0.9 * psf.clip_tolerance)
            needed = max(needed, self.psf_size + 2)
            tail = " (its diffraction tail)" if psf.method == "wave" else ""
            msg = (f"the fit's {self.psf_size}-pixel PSF grid loses {lost[worst]:.2%} of the fitted eye's light"
                   f"{tail} at defocus {float(self.setup.defocus_D[worst]):+.3f} D (tolerance {psf.clip_tolerance:.2%});"
                   f" the model renormalises what the grid holds. psf_size={needed} (vrr fit-image --psf-size "
                   f"{needed}) holds it, at the cost of a larger model")
            if psf.on_clip == "raise":
                raise ValueError(msg)
            warn(msg)
        return float(lost[worst])

    # --- fitting -----------------------------------------------------------------------------
    def _n_data(self, obs) -> int:
        """The data that enter the likelihood: weighted pixels × channels."""
        return int((self.weights > 0).sum()) * int(obs.shape[-1])

    def _reported_nll(self, rss: float, nll_at_unit_sigma: float, n_used: int, dof: int) -> tuple[float, float]:
        """The NLL a fit reports, and σ: Poisson as computed (σ = 1); Gaussian at the given σ, or with σ
        fitted (√(RSS/dof)) the profile (concentrated) likelihood, comparable between fits."""
        s = self.settings
        if s.noise_model == "poisson":
            return nll_at_unit_sigma, 1.0
        if s.noise_sigma is not None:
            sig = float(s.noise_sigma)
            return nll_at_unit_sigma / sig**2, sig
        return 0.5 * n_used * (math.log(2 * math.pi * max(rss, 1e-300) / n_used) + 1.0), math.sqrt(rss / dof)

    def _finish(self, theta, ok, steps, at_solution, obs, start: str = "zero") -> ImageFit:
        s = self.settings
        theta = np.asarray(theta, dtype=np.float64)  # indexed on the host: no small programs to compile
        w = self.weights
        n_used = self._n_data(obs)
        n_par = theta.size
        # Evaluated at σ = 1; the Gaussian NLL and information scale as 1/σ².
        if at_solution is not None and s.covariance != "hessian":  # from the solve's own residuals and Jacobian
            rss, nll, info, meat, resid = self._summary_at_solution(*at_solution, self._w)
        else:
            rss, nll, info, meat, resid = self._summary(jnp.asarray(theta, self.dtype), obs, jnp.asarray(1.0, self.dtype),
                                                        self._scene, self._w)
        rss = float(rss)
        info, meat = np.asarray(info, dtype=np.float64), np.asarray(meat, dtype=np.float64)
        dof = max(n_used - n_par, 1)
        nll, sig = self._reported_nll(rss, float(nll), n_used, dof)
        info, meat = info / sig**2, meat / sig**4
        fisher_cov = np.linalg.pinv(0.5 * (info + info.T))
        if s.covariance == "robust":
            # Cluster-robust sandwich A⁻¹ (Σ_tiles g gᵀ) A⁻¹ (tiles of tile_px², CR1 small-sample factor):
            # right when the residuals are not the model's white noise (model misfit is spatially correlated).
            n_tiles = -(-obs.shape[0] // s.tile_px) * -(-obs.shape[1] // s.tile_px)
            factor = n_tiles / max(n_tiles - 1, 1) * (n_used - 1) / dof
            sandwich = factor * fisher_cov @ meat @ fisher_cov
            # Only ever widen: the sandwich is itself estimated from a few hundred tiles and scatters
            # around the Fisher covariance when the model fits (measured: 30% low on a 48×64 photo
            # with 48 tiles); keep the Fisher covariance plus the positive part of the difference.
            vals, vecs = np.linalg.eigh(0.5 * (sandwich + sandwich.T) - fisher_cov)
            cov = fisher_cov + (vecs * np.clip(vals, 0.0, None)) @ vecs.T
            cov = 0.5 * (cov + cov.T)
        else:
            cov = fisher_cov
        goodness = _goodness(np.asarray(resid, np.float64), w, rss, dof,
                             s.noise_sigma if s.noise_model == "gaussian" else None, s.noise_model)
        n_fit = self.n_fit
        c = np.concatenate([np.zeros(3), theta[:n_fit]])
        names = tuple(f"c{j}" for j in range(3, self.n_coef)) + self.camera_names
        geometry = {"fov_deg": self.fov_deg, "focus_m": float(self.focus_m),
                    "pupil_diameter_mm": float(self.pupil_diameter_mm),
                    "key_data": np.asarray(jax.random.key_data(self.key)).ravel().tolist()}
        sign, logdet = np.linalg.slogdet(2 * np.pi * fisher_cov)
        return ImageFit(self._eye(c), c, np.asarray(theta[n_fit:n_fit + 2]),
                        float(theta[n_fit + 2]), float(theta[n_fit + 3]), sig, nll, int(steps), bool(ok), cov, names,
                        theta=theta, fisher_covariance=fisher_cov,
                        used_fraction=float((w > 0).mean()),
                        residual=np.asarray(resid, np.float64) * (w > 0)[..., None], psf_method=self.psf_method,
                        psf_size=int(self.psf_size), settings=s, geometry=geometry,
                        data=FitData(self.sharp, self.depth_m, np.asarray(obs, np.float64), self.user_weights,
                                     self.camera_psf, self.camera_mtf),
                        fitter=self, camera_blur_var_px2=float(theta[names.index("camera_blur_var_px2")]) if s.camera_blur == "fit"
                        else float("nan"),
                        start=start, log_evidence=float(-nll + 0.5 * logdet) if sign > 0 else float("nan"),
                        uncertainty=self._uncertainty_words(None), **goodness)

    def _uncertainty_words(self, discrepancy: list[str] | None) -> str:
        """What a fit's covariance includes, in words (the fit file's ``uncertainty``): ``discrepancy``
        the alternative models whose spread it includes, None when no model-error step was applied."""
        s = self.settings
        parts = [{"robust": "noise (Fisher information, widened by the cluster-robust sandwich where the residuals "
                            f"are not white, {s.tile_px}-px tiles)",
                  "fisher": "noise (Fisher information)", "hessian": "noise (Laplace: Hessian of the NLL)"}[s.covariance],
                 "marginalised over registration, gain, offset" + (" and the camera blur" if s.camera_blur == "fit"
                                                                   else "")
                 + (" and the sensor's crosstalk" if s.camera_crosstalk == "fit" else "")]
        if s.camera_blur != "fit":
            parts.append("the camera blur taken as known" + (" (measured)" if self.transfer is not None else " (none)"))
        if discrepancy is not None:
            parts.append("model discrepancy: the spread of the answer across the forward models "
                         + ", ".join(discrepancy) + f" (linear response, each difference {s.discrepancy_scale:g} σ)"
                         if discrepancy else "model discrepancy: no alternative forward model applies at this solution")
            if s.uncertainty_scale != 1.0 or s.uncertainty_floor_um > 0:
                parts.append(f"then scaled by {s.uncertainty_scale:g}" + (f" with a floor of {s.uncertainty_floor_um:g} µm "
                             "per coefficient added in quadrature" if s.uncertainty_floor_um > 0 else "")
                             + " (calibrated on independent photos)")
            parts.append("intervals: " + ("Gaussian" if s.uncertainty_tail_dof is None else
                                          f"Student-t with {s.uncertainty_tail_dof:g} degrees of freedom (heavy tails "
                                          "measured on independent photos), its standard deviation the reported σ"))
        else:
            parts.append("no model-discrepancy term")
        return "; ".join(parts)

    def _with_discrepancy(self, fit: ImageFit, at_solution) -> ImageFit:
        """``fit`` with the model-discrepancy covariance added (``model_discrepancy="spread"``):
        ``Σ_model = Σ_k Δθ_k Δθ_kᵀ``, Δθ_k the shift of the answer had the photo been the alternative
        model k's image at the solution (:meth:`_alternative_models`)."""
        if self._discrepancy_shifts is None or at_solution is None:
            return fit
        theta = jnp.asarray(fit.theta, self.dtype)
        obs = jnp.asarray(fit.data.observed, self.dtype)
        shifts, seen = self._discrepancy_shifts(theta, obs, self._scene, self._w, *at_solution)
        shifts = np.asarray(shifts, np.float64)
        used = [bool(np.all(np.isfinite(row))) for row in shifts]
        if self._alternative_wave_samples is not None:  # the wave alternative's pupil grid must hold the answer
            needed = self._pupil_samples_needed(fit.zernike_um)[1]
            used[self.alternative_names.index("psf wave")] &= needed <= self._alternative_wave_samples
        n_alt = len(self.alternative_names)
        if self.unmodelled_modes:  # one group: all of its modes or none
            used[n_alt:] = [all(used[n_alt:])] * self.unmodelled_modes
        orders_used = bool(self.unmodelled_modes) and used[-1]
        s = self.settings
        correction, score, score_dof = None, float("nan"), 0
        if orders_used:
            # Linearised joint fit of θ and the unmodelled orders u under their population prior
            # u ~ N(0, I) (module docstring): posterior E[u] = −(I + G′)⁻¹ b′, the answer moves by
            # −A E[u], and A (I + G′)⁻¹ Aᵀ (≤ the prior's A Aᵀ where the photo sees the orders) enters
            # the covariance; G′, b′ = G, b in units of the fitted noise σ (c = σ_solve/σ).
            c2 = (self._solve_sigma / fit.noise_sigma) ** 2
            gram, proj = (np.asarray(v, np.float64) for v in seen)
            post = np.linalg.inv(np.eye(self.unmodelled_modes) + c2 * gram)
            post = 0.5 * (post + post.T)
            a = shifts[n_alt:].T
            correction = (a @ (post @ (c2 * proj)))[:self.n_fit]
            score, score_dof = unmodelled_orders_score(c2 * gram, c2 * proj)
            shifts[n_alt:] = (a @ np.linalg.cholesky(post)).T
        per_model = {n: shifts[i, :self.n_fit].copy() for i, n in enumerate(self.alternative_names) if used[i]}
        shifts = shifts[np.asarray(used, bool)] * s.discrepancy_scale
        disc = shifts.T @ shifts
        names = [n for n, u in zip(self.alternative_names, used) if u]
        if orders_used:
            lo, top = s.n_max + 1, min(s.n_max + s.unmodelled_orders, BUILTIN_MAX_ORDER)
            orders = f"radial order {lo}" if top == lo else f"radial orders {lo}–{top}"
            larger = self.pupil_diameter_mm > BUILTIN_PUPIL_DIAMETER_MM
            names.append(f"an eye with the unmodelled {orders} at the built-in population's size "
                         f"({self.unmodelled_modes} modes" + (f", its {BUILTIN_PUPIL_DIAMETER_MM:g} mm table kept "
                                                               "over this larger pupil)" if larger else ")"))
        cov = s.uncertainty_scale**2 * (fit.covariance + disc)
        cov[:self.n_fit, :self.n_fit] += s.uncertainty_floor_um**2 * np.eye(self.n_fit)
        z = fit.zernike_um.copy()
        if correction is not None:
            z[3:] += correction
        fit = dataclasses.replace(fit, covariance=cov, discrepancy_covariance=cov - fit.covariance,
                                  unmodelled_orders_score=score, unmodelled_orders_dof=score_dof,
                                  uncertainty=self._uncertainty_words(names), tail_dof=s.uncertainty_tail_dof,
                                  zernike_um=z, eye=fit.eye.with_zernike(jnp.asarray(z, fit.eye.zernike_um.dtype)),
                                  unmodelled_orders_correction_um=correction, discrepancy_shifts_um=per_model)
        return dataclasses.replace(fit, misfit=fit.misfit or fit.unmodelled_orders_flagged)

    def _returns_to(self, first: ImageFit, theta, at_solution, obs) -> bool:
        """Whether the solve from the twin ended at ``first``'s minimum, no lower: then :meth:`fit`
        would drop it (not distinct, not the best), and its covariance summary is not needed."""
        if at_solution is not None:  # Gaussian: from the solve's residuals, no render
            rss, nll = self._summary_at_solution(*at_solution, self._w)[:2]
        else:
            rss, nll = self._losses(theta, obs, jnp.asarray(1.0, self.dtype), self._scene, self._w)
        n_used = self._n_data(obs)
        nll, _ = self._reported_nll(float(rss), float(nll), n_used, max(n_used - int(theta.size), 1))
        z = np.asarray(theta, dtype=np.float64)[:self.n_fit]
        return nll >= first.neg_log_likelihood and np.linalg.norm(z - first.zernike_um[3:]) <= _distinct_radius(first)

    def fit(self, observed, *, start_um=None, progress: bool = False) -> ImageFit:
        """Fit one observation (same size as the scene), from ``start_um`` and from the twin of that fit
        (single depth: also from its meridian flip and the flip's twin); ``progress`` shows a bar over
        these solves on stderr (the first includes the compilation)."""
        from tqdm.auto import tqdm

        observed = _as_image(observed)
        if observed.shape != self.shape:
            raise ValueError(f"observed {observed.shape} and sharp {self.shape} images differ in size")
        if not np.all(np.isfinite(observed)):
            raise ValueError("observed image has NaN/inf pixels")
        if self.single_depth:
            warn("the scene has a single depth: even-order terms (defocus, astigmatism, spherical) can "
                 "flip sign undetectably (the W(x) / -W(-x) twin), and so can one principal meridian of "
                 "the second-order terms; expect result.ambiguous with up to four solutions")
        obs = jnp.asarray(observed, self.dtype)
        start = np.zeros(self.n_coef) if start_um is None else np.asarray(start_um, dtype=np.float64)
        start = np.pad(start, (0, max(0, self.n_coef - start.size)))[: self.n_coef]
        # Nudged off the start: at zero aberration every ray of an in-focus layer meets one point and
        # a geometric PSF is not differentiable there (a kink, |c|-like); the solver could not leave it.
        start[3:] = start[3:] + START_NUDGE_UM
        # Exposure guess from the pixels the fit uses: the photo's light over the sharp image's there
        # (a blur moves light, it does not make or lose it; no render, on the host: nothing to compile).
        (m_r, m_c), (h_o, w_o) = self.margin, self.shape[:2]
        used = (np.asarray(self._w) > 0)[..., None]
        sharp = integrate_pixels(np.asarray(self._scene[0], np.float64), self.supersample)[m_r:m_r + h_o, m_c:m_c + w_o]
        gain0 = float(np.sum(np.where(used, np.asarray(obs, np.float64), 0.0)) / max(np.sum(np.where(used, sharp, 0.0)), 1e-12))
        camera0 = [0.0, 0.0, gain0, 0.0] + [0.0] * (self.n_camera - 4)
        theta0 = jnp.asarray(np.concatenate([start[3:], camera0]).astype(self.dtype))
        bar = tqdm(total=1, desc="fit: starts", unit="solve", disable=not progress)
        solved = self._solve(theta0, obs, self._scene, self._w)
        first = self._finish(*solved, obs)
        found = [(first, solved[3])]
        bar.update(1)
        starts = self._symmetry_starts(first)
        bar.total += len(starts)
        # A symmetry start that is no minimum of its own comes back to the first's: its solve stops once
        # well inside that minimum's distinct radius and not below its loss (it would be dropped as not
        # distinct; 1-2 of its ~14 steps at 256², BENCHMARKS).
        returning_to = None if solved[3] is None else (
            first.zernike_um[3:], float(np.sum(np.asarray(solved[3][0], np.float64) ** 2)),
            RETURN_RADIUS_FRACTION * _distinct_radius(first))
        for label, start in starts:
            theta = np.concatenate([start[3:], first.theta[self.n_fit:]])
            solved = self._solve(jnp.asarray(theta, self.dtype), obs, self._scene, self._w, returning_to)
            if not self._returns_to(first, solved[0], solved[3], obs):
                found.append((self._finish(*solved, obs, start=label), solved[3]))
            bar.update(1)
        found.sort(key=lambda f: f[0].neg_log_likelihood)
        if found[0][0].misfit and self.settings.restart_on_misfit:
            # From zero aberration the solver can settle in a wrong basin (a lasik-post eye at 6 mm:
            # 0.4 µm off, every start from a typical or random eye found the truth; BENCHMARKS).
            bar.total += 1
            typical = typical_eye_um(self.n_coef, self.pupil_diameter_mm)
            theta = np.concatenate([typical[3:], first.theta[self.n_fit:]])
            solved = self._solve(jnp.asarray(theta, self.dtype), obs, self._scene, self._w)
            found.append((self._finish(*solved, obs, start="typical eye"), solved[3]))
            found.sort(key=lambda f: f[0].neg_log_likelihood)
            bar.update(1)
        bar.close()
        best = found[0][0]
        finer = self._finer_pupil_grid(best.zernike_um)
        if finer is not None:
            return finer.fit(observed, start_um=best.zernike_um, progress=progress)
        scale = _distinct_radius(best)
        distinct: list[tuple[ImageFit, object]] = []
        for f, at in found[1:]:  # one representative per distinct minimum
            if all(np.linalg.norm(f.zernike_um - g.zernike_um) > scale for g in [best] + [d for d, _ in distinct]):
                distinct.append((f, at))
        ambiguous = any(f.neg_log_likelihood - best.neg_log_likelihood < self.settings.twin_tolerance
                        for f, _ in distinct)
        if best.misfit:
            warn(f"the model does not fit this photo to its noise (reduced chi-square {best.reduced_chi2:.2f}, "
                 f"residual correlation {best.residual_correlation:.2f}): the eye may have more aberration than "
                 f"n_max models, or the scene/photo differ from the model; the covariance is the robust "
                 f"(sandwich) one — check the residual image")
        lost = self._grid_loss(best.zernike_um)
        best = self._with_discrepancy(best, found[0][1])
        if best.unmodelled_orders_flagged:
            warn(f"the photo shows more of the radial orders beyond n_max = {self.settings.n_max} than the built-in "
                 f"population has (score {best.unmodelled_orders_score:.1f}, χ² with {best.unmodelled_orders_dof} "
                 f"degrees of freedom, p = {best.unmodelled_orders_p_value:.1e} < {UNMODELLED_ORDERS_MISFIT_P:g}): "
                 f"the error bars assume a typical eye there — flagged misfit; fit with a larger n_max")
        alternatives = tuple(self._with_discrepancy(f, at) for f, at in distinct)
        return dataclasses.replace(best, ambiguous=ambiguous, alternatives=alternatives, psf_lost_fraction=lost)

    def _symmetry_starts(self, first: ImageFit) -> list[tuple[str, np.ndarray]]:
        """Where the solver restarts after its first answer ``z`` (module docstring, "The twin" and
        "Every degenerate basin"): the twin of ``z`` about the scene's median dioptric error; at a
        single depth the meridian flip and its twin; with ``symmetry_starts`` the point reflection
        ``W(−u)`` and the x and y mirrors. Starts within the distinct radius of ``z`` or of an
        earlier start (an eye without the terms a symmetry flips) are left out."""
        median_defocus_D = 1.0 / self.focus_m - float(np.median(self.vergence))
        c20 = defocus_um_from_diopters(median_defocus_D, self.pupil_diameter_mm)
        z = first.zernike_um
        starts = [("twin", twin_coefficients(z, c20))]
        if self.single_depth and self.n_coef >= 6:  # the meridian-flip pair: degenerate at one depth only
            flip = meridian_flip_coefficients(z, c20)
            starts += [("meridian flip", flip), ("meridian flip twin", twin_coefficients(flip, c20))]
        if self.settings.symmetry_starts:
            starts += [("point reflection", point_reflection_coefficients(z)), ("x mirror", mirror_coefficients(z, "x")),
                       ("y mirror", mirror_coefficients(z, "y"))]
        radius = _distinct_radius(first)
        kept: list[tuple[str, np.ndarray]] = []
        for label, c in starts:
            if all(np.linalg.norm(c[3:] - other[3:]) > radius for other in [z] + [k for _, k in kept]):
                kept.append((label, c))
        return kept

    def _pupil_samples_needed(self, zernike_um) -> tuple[float, int]:
        """The answer's largest ray angle over the model's depths (mrad) and the pupil samples a wave
        PSF on the model's grid needs for it (:func:`~vrr_jax.psf.wave_samples_needed`)."""
        slope = max_ray_angle_mrad(self._eye(zernike_um), np.asarray(self.setup.defocus_D))
        return slope, wave_samples_needed(self.pupil_diameter_mm, slope,
                                          self.psf_size * self.pixel_arcmin * ARCMIN_IN_MRAD, self.settings.wavelength_nm)

    def _finer_pupil_grid(self, zernike_um) -> "ImageFitter | None":
        """A fitter with a finer wave-optics pupil grid when the answer's wavefront is steeper than the
        compiled grid samples (the grid is fixed before the eye is known, from ``aberration_mrad``), or
        with geometric PSFs when no grid up to ``FIT_WAVE_MAX_PUPIL_SAMPLES`` would do; warned. None
        when the compiled grid holds the answer."""
        psf = self.settings.render.psf
        if psf.method != "wave":
            return None
        slope, needed = self._pupil_samples_needed(zernike_um)
        if needed <= psf.pupil_samples:
            return None
        samples = int(math.ceil(needed / 64) * 64)  # coarse steps: fewer compilations
        if samples <= FIT_WAVE_MAX_PUPIL_SAMPLES:
            warn(f"the fitted wavefront (max |∇W| = {slope:.2f} mrad) on the {psf.size}-pixel PSF grid needs {needed} "
                 f"pupil samples, more than the {psf.pupil_samples} compiled: refitting with {samples} samples")
            new_psf = psf.replace(pupil_samples=samples)
        else:
            warn(f"the fitted wavefront (max |∇W| = {slope:.2f} mrad) needs {default_pupil_samples(needed)} pupil samples "
                 f"for wave optics "
                 f"(> {FIT_WAVE_MAX_PUPIL_SAMPLES}): refitting with geometric (splat) PSFs; diffraction in the photo "
                 f"is not modelled")
            new_psf = psf.replace(method="splat", pupil_samples=None)
        settings = self.settings.replace(render=self.settings.render.replace(psf=new_psf))
        cache = self.__dict__.setdefault("_finer", {})
        if new_psf in cache:
            return cache[new_psf]
        cache[new_psf] = ImageFitter(self.sharp, self.depth_m, fov_deg=self.fov_deg, focus_m=self.focus_m,
                           pupil_diameter_mm=self.pupil_diameter_mm, key=self.key, settings=settings,
                           weights=self.user_weights, observed_shape=self.shape, camera_psf=self.camera_psf,
                           camera_mtf=self.camera_mtf)
        return cache[new_psf]  # kept: the next photo of this scene that needs it does not compile again


def fit_image(sharp: ArrayLike, depth_m: ArrayLike, observed: ArrayLike, *, fov_deg: float, focus_m: float,
              pupil_diameter_mm: float, key: PRNGKeyArray, start_um: ArrayLike | None = None,
              settings: FitSettings | None = None, weights=None, progress: bool = False, camera_psf=None,
              camera_mtf=None, **changes) -> ImageFit:
    """Fit c_3 … c_{J−1} (plus shift, gain, offset) so that ``render(sharp)`` matches ``observed``.

    ``start_um`` (full OSA vector) is the first start, e.g. a population mean; default zeros.
    ``settings`` (:class:`~vrr_jax.settings.FitSettings`) or its flat names as keywords: ``n_max``,
    ``psf_method`` (``AUTO`` | "wave" | "splat"), ``n_rays``, ``psf_size`` (default: the scene's largest
    defocus blur plus ``aberration_mrad``), ``noise_sigma`` (None = fitted), ``noise_model``
    ("gaussian" | "poisson"), ``max_steps``, ``twin_tolerance``, ``border``, ``depth_edges``, layer
    settings … ``weights``: per-pixel weights of the photo [H, W]. ``progress``: a bar over the solves.
    ``camera_psf`` [k, k] or ``camera_mtf`` [n, 2]: a measured camera blur instead of the fitted one
    (:func:`vrr_jax.camera.measured_transfer`).
    """
    observed = np.asarray(observed)
    fitter = ImageFitter(sharp, depth_m, fov_deg=fov_deg, focus_m=focus_m, pupil_diameter_mm=pupil_diameter_mm,
                         key=key, settings=settings, weights=weights,
                         observed_shape=observed.shape[:2] if observed.ndim >= 2 else None, camera_psf=camera_psf,
                         camera_mtf=camera_mtf, **changes)
    return fitter.fit(observed, start_um=start_um, progress=progress)
