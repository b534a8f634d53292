"""The predictive error distribution (vrr_jax.error_model): its intervals against closed forms and
Monte Carlo, its calibration against samples of known parameters, and the fit's defaults against
the calibration data they were measured on."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from vrr_jax.error_model import calibrate_student_t, central_interval, interval_factor, sigma_multiplier
from vrr_jax.settings import FitSettings, SettingsError

RESULTS = Path(__file__).resolve().parents[1] / "experiments" / "results"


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


@pytest.mark.parametrize("k, orders, tag", [(1, 0, ""), (2, 0, "_k2"), (2, 2, "_k2_orders2")])
def test_the_fits_defaults_are_the_calibration_of_the_generator_photos(k, orders, tag):
    """λ and ν of FitSettings (AUTO: CALIBRATED_ERROR_MODEL for its sharp_supersample k and
    unmodelled_orders) are the maximum-likelihood Student-t of the committed independent-camera fits
    (experiments/inverse_camera.py at λ = 1, 96² and 128², 30 eyes × 3 steps each, given a sharp image
    at the photo's pitch or 2× finer): a re-run of the study that moves them makes this fail until the
    defaults follow. measured: (2.90, 4.50), (2.19, 3.49) and the k = 2 default's (CALIBRATED_ERROR_MODEL)."""
    z = []
    for name in (f"inverse_camera{tag}.csv", f"inverse_camera_128{tag}.csv"):
        for row in csv.DictReader((RESULTS / name).open()):
            js = sorted(int(k_[5:]) for k_ in row if k_.startswith("err_c"))
            z += [float(row[f"err_c{j}"]) / float(row[f"sigma_c{j}"]) for j in js]
    assert len(z) == 2 * 90 * 12
    scale, nu = calibrate_student_t(z)
    settings = FitSettings(sharp_supersample=k, unmodelled_orders=orders)
    lam, dof = settings.error_model()
    assert dof == pytest.approx(nu, abs=0.25)
    assert lam == pytest.approx(sigma_multiplier(scale, nu), abs=0.05)
    assert settings.replace(sharp_supersample=k + 2).error_model() == settings.replace(sharp_supersample=2).error_model()
    assert FitSettings(uncertainty_scale=1.0, uncertainty_tail_dof=None).error_model() == (1.0, None)


def test_the_unmodelled_orders_default_follows_the_sharp_image_and_needs_a_calibration():
    """unmodelled_orders AUTO: 2 given a finer sharp image (where it is calibrated), 0 at the photo's
    pitch; a pair without a calibration has no AUTO error model (refused by name), unless the error
    bars are noise-only or given."""
    assert FitSettings().resolved_unmodelled_orders() == 0
    assert FitSettings(sharp_supersample=2).resolved_unmodelled_orders() == 2
    assert FitSettings(sharp_supersample=4).resolved_unmodelled_orders() == 2
    assert FitSettings(sharp_supersample=2).error_model() == FitSettings(sharp_supersample=2,
                                                                         unmodelled_orders=2).error_model()
    with pytest.raises(SettingsError, match="no calibration for sharp_supersample=1 with unmodelled_orders=2"):
        FitSettings(unmodelled_orders=2).error_model()
    assert FitSettings(unmodelled_orders=2, model_discrepancy="off").error_model() == FitSettings().error_model()
    assert FitSettings(unmodelled_orders=2, uncertainty_scale=1.5, uncertainty_tail_dof=None).error_model() == (1.5, None)
    with pytest.raises(SettingsError, match="unmodelled_orders: expected an integer in \\[0, 4\\]"):
        FitSettings(unmodelled_orders=5)
