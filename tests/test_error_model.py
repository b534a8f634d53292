"""The predictive error distribution (vrr_jax.error_model): its intervals against closed forms and
Monte Carlo, its calibration against samples of known parameters, and the fit's defaults against
the calibration data they were measured on."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from vrr_jax.error_model import calibrate_student_t, central_interval, interval_factor, sigma_multiplier
from vrr_jax.settings import FitSettings, SettingsError

RESULTS = Path(__file__).resolve().parents[1] / "experiments" / "results"
sys.path.insert(0, str(RESULTS.parent))
import discrepancy_calibration as dc  # noqa: E402  (the calibration the defaults are held to)


def _t4_quantile(p: float) -> float:
    """Student-t quantile for ν = 4 in closed form (Shaw 2006, J. Comput. Finance 9(4), eq. 18)."""
    a = 4 * p * (1 - p)
    q = math.cos(math.acos(math.sqrt(a)) / 3) / math.sqrt(a)
    return math.copysign(2 * math.sqrt(q - 1), p - 0.5)


def test_interval_factors_match_closed_forms():
    assert interval_factor(0.95, None) == pytest.approx(1.959964, abs=1e-6)
    assert interval_factor(0.68, None) == pytest.approx(0.994458, abs=1e-6)
    for level in (0.5, 0.68, 0.95, 0.997):  # ν = 4: t quantile × √((ν−2)/ν), σ the t's standard deviation
        assert interval_factor(level, 4.0) == pytest.approx(_t4_quantile(0.5 + level / 2) * math.sqrt(0.5), rel=1e-9)
    # Heavy tails: narrower than the Gaussian at 68%, wider at 99%; ν → ∞ is the Gaussian.
    assert interval_factor(0.68, 4.5) < interval_factor(0.68, None) < 1.0
    assert interval_factor(0.99, 4.5) > interval_factor(0.99, None)
    assert interval_factor(0.95, 1e7) == pytest.approx(interval_factor(0.95, None), rel=1e-5)
    assert sigma_multiplier(2.0, 4.0) == pytest.approx(2 * math.sqrt(2)) and sigma_multiplier(2.0, None) == 2.0


def test_central_intervals_hold_their_probability_on_samples():
    rng = np.random.default_rng(0)
    nu, sigma = 4.5, 0.02
    e = rng.standard_t(nu, 200_000) * sigma * math.sqrt((nu - 2) / nu)  # standard deviation σ
    assert np.std(e) == pytest.approx(sigma, rel=0.03)
    for level in (0.68, 0.95):
        lo, hi = central_interval(np.zeros_like(e), np.full_like(e, sigma), level, nu).T
        assert np.mean((e >= lo) & (e <= hi)) == pytest.approx(level, abs=0.004)
    # ±1 σ (the Gaussian 68% interval) holds more than 68% of a heavy-tailed error: the core is narrower
    assert np.mean(np.abs(e) <= central_interval(0.0, sigma, 0.68, None)[1]) > 0.74


def test_calibration_recovers_known_parameters():
    rng = np.random.default_rng(1)
    z = 2.2 * rng.standard_t(5.0, 20_000)
    scale, nu = calibrate_student_t(z)
    assert scale == pytest.approx(2.2, rel=0.03) and nu == pytest.approx(5.0, rel=0.15)
    scale, nu = calibrate_student_t(rng.normal(0, 1.5, 20_000))  # Gaussian data: ν large, scale its σ
    assert nu > 30 and scale == pytest.approx(1.5, rel=0.03)


def test_bad_input_is_refused_by_name():
    with pytest.raises(ValueError, match="tail_dof"):
        interval_factor(0.68, 2.0)
    with pytest.raises(ValueError, match="level"):
        interval_factor(1.0, None)
    with pytest.raises(ValueError, match="sigma"):
        central_interval(0.0, -1.0, 0.68, None)
    with pytest.raises(ValueError, match="z: expected at least 10 finite"):
        calibrate_student_t([1.0, np.nan] * 10)
    with pytest.raises(SettingsError, match="uncertainty_tail_dof"):
        FitSettings(uncertainty_tail_dof=1.5)
    assert FitSettings(uncertainty_tail_dof=None).uncertainty_tail_dof is None


@pytest.mark.parametrize("k, orders", [(1, 0), (2, 0), (2, 2), (4, 2)])
def test_the_fits_defaults_are_the_calibration_of_the_generator_photos(k, orders):
    """λ, ν and the floor of FitSettings (AUTO: CALIBRATED_ERROR_MODEL for its sharp_supersample k and
    unmodelled_orders) are the calibration of the committed independent-camera fits
    (experiments/inverse_camera.py at λ = 1, 96² and 128², ≥ 30 eyes × 3 steps each, given a sharp image
    at the photo's pitch, 2× or 4× finer): the most likely floored Student-t whose intervals meet the
    targets on every step (experiments/discrepancy_calibration.py, part 3), or where none does the
    maximum-likelihood Student-t without a floor. A re-run of the study that moves them makes this fail
    until the defaults follow. measured: (2.90, 4.50, 0), (2.19, 3.49, 0), (1.35, 3, 0.007), (1.45, 4, 0.0015)."""
    sets = dc.load_committed((k, orders))
    assert sum(len(d["err"]) for d in sets.values()) >= 180
    settings = FitSettings(sharp_supersample=k, unmodelled_orders=orders)
    lam, dof, floor = settings.error_model()
    held = dc.calibrate_with_floor(sets)["held"]
    if held is not None:
        assert (lam, dof, floor) == (held["lam"], held["dof"], held["floor_um"])
        assert dc.meets_targets(held["scores"])
    else:
        scale, nu = calibrate_student_t(np.concatenate([(d["err"] / d["sig"]).ravel() for d in sets.values()]))
        assert floor == 0.0
        assert dof == pytest.approx(nu, abs=0.25)
        assert lam == pytest.approx(sigma_multiplier(scale, nu), abs=0.05)
    if k > 1:  # a sharp_supersample between two entries, or beyond the last, takes the coarser one's
        assert settings.replace(sharp_supersample=k + 1).error_model() == (lam, dof, floor)
    assert FitSettings(uncertainty_scale=1.0, uncertainty_tail_dof=None).error_model() == (1.0, None, 0.0)
    # the floor goes with the calibrated λ: a λ of one's own takes no calibrated floor
    assert settings.replace(uncertainty_scale=1.0).error_model() == (1.0, dof, 0.0)


def test_the_floored_calibration_is_the_likeliest_model_that_meets_the_targets():
    """Part 3 of experiments/discrepancy_calibration.py on synthetic errors of known law: Student-t
    errors with ν = 5 and σ² = 1.3² σ²_fit + 0.004² are recovered by the unconstrained grid optimum,
    which then also meets the coverage targets on each step; errors with a heavier tail than any
    interval at the targets allows (a tenth of the fits 6σ off) have no held model."""
    rng = np.random.default_rng(0)
    sig = rng.uniform(0.002, 0.01, (600, 12))
    truth_sd = np.sqrt(1.3**2 * sig**2 + 0.004**2)
    err = truth_sd * rng.standard_t(5, sig.shape) * math.sqrt(3 / 5)
    steps = ["a"] * 300 + ["b"] * 300

    def data(e):
        return dict(err=e, sig=sig, disc=0 * sig, steps=steps, misfit=np.zeros(600, bool))

    fit = dc.calibrate_with_floor({"s": data(err)})
    assert fit["ml"]["lam"] == pytest.approx(1.3, abs=0.1) and fit["ml"]["floor_um"] == pytest.approx(0.004, abs=0.0011)
    assert fit["ml"]["dof"] in (4.0, 5.0, 6.0, 7.0)
    assert fit["held"] is not None and dc.meets_targets(fit["held"]["scores"]) and len(fit["held"]["scores"]) == 2
    bad = err.copy()
    bad[::10] = 6 * truth_sd[::10] * rng.choice([-1, 1], (60, 12))
    assert dc.calibrate_with_floor({"s": data(bad)})["held"] is None


def test_the_unmodelled_orders_default_follows_the_sharp_image_and_needs_a_calibration():
    """unmodelled_orders AUTO: 2 given a finer sharp image (where it is calibrated), 0 at the photo's
    pitch; a pair without a calibration has no AUTO error model (refused by name), unless the error
    bars are noise-only or given."""
    assert FitSettings().resolved_unmodelled_orders() == 0
    assert FitSettings(sharp_supersample=2).resolved_unmodelled_orders() == 2
    assert FitSettings(sharp_supersample=4).resolved_unmodelled_orders() == 2
    assert FitSettings(sharp_supersample=2).error_model() == FitSettings(sharp_supersample=2,
                                                                         unmodelled_orders=2).error_model()
    # without the orders, a finer sharp image takes the finest calibration made without them (k = 2's)
    assert (FitSettings(sharp_supersample=4, unmodelled_orders=0).error_model()
            == FitSettings(sharp_supersample=2, unmodelled_orders=0).error_model())
    with pytest.raises(SettingsError, match="no calibration for sharp_supersample=1 with unmodelled_orders=2"):
        FitSettings(unmodelled_orders=2).error_model()
    assert FitSettings(unmodelled_orders=2, model_discrepancy="off").error_model() == FitSettings().error_model()
    assert FitSettings(unmodelled_orders=2, uncertainty_scale=1.5, uncertainty_tail_dof=None).error_model() == (1.5, None, 0.0)
    with pytest.raises(SettingsError, match="unmodelled_orders: expected an integer in \\[0, 4\\]"):
        FitSettings(unmodelled_orders=5)
