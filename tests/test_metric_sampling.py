"""Strehl ratio and MTF of every preset eye against an independent fine reference (issue 29): the
metrics come from the pupil function on a grid sized for the wavefront, so neither a coarse pixel
nor a grid too small for the blur can bias them (a coarsened PSF grid once reported keratoconus's
Strehl as 0.0166 against 0.0025).

The reference shares no code with :func:`vrr_jax.metrics.pupil_metrics` but the Zernike basis: its
PSF is a plain 4×-padded FFT of a 512² pupil whose highest samples are refined by a brute-force sum
over every pupil point, and its MTF is the autocorrelation integral evaluated directly — the pupil
against its own copy shifted by ``λ f`` — in 36 directions."""

import math

import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax import zernike as zk
from vrr_jax.eye import PRESETS
from vrr_jax.metrics import image_quality, pupil_metrics


def _pupil(eye, n):
    r = eye.pupil_radius_mm
    u = ((np.arange(n) + 0.5) / n * 2 - 1) * r
    x, y = np.meshgrid(u, -u)
    inside = x**2 + y**2 <= r * r
    w = np.asarray(zk.wavefront_um(np.asarray(eye.zernike_um, np.float64), x.ravel(), y.ravel(), r)).reshape(n, n)
    return inside, 2 * np.pi * w / (eye.wavelength_nm * 1e-3), x, y


def reference_strehl(eye, n=512, pad=4, candidates=3, zoom=6):
    inside, phase, _, _ = _pupil(eye, n)
    field = np.where(inside, np.exp(1j * phase), 0)
    m = n * pad
    psf = np.abs(np.fft.fft2(field, s=(m, m))) ** 2
    rows, cols = np.nonzero(inside)
    values = field[rows, cols]
    best = psf.max()
    for flat in np.argsort(psf.ravel())[-candidates:]:
        i, j = divmod(int(flat), m)
        for a in np.arange(-zoom, zoom + 1) / zoom:
            for b in np.arange(-zoom, zoom + 1) / zoom:  # the continuous PSF at (i + a, j + b), summed point by point
                e = np.sum(values * np.exp(-2j * np.pi * ((i + a) * rows + (j + b) * cols) / m))
                best = max(best, abs(e) ** 2)
    return best / inside.sum() ** 2


def reference_mtf(eye, f_cpd, n=384, directions=36):
    r = eye.pupil_radius_mm
    inside, phase, x, y = _pupil(eye, n)
    lam_mm = eye.wavelength_nm * 1e-6
    c = np.asarray(eye.zernike_um, np.float64)
    out = []
    for f in f_cpd:
        shift = lam_mm * f * 180 / math.pi  # mm: the lag of the autocorrelation at f cycles/degree
        values = []
        for t in np.arange(directions) * math.pi / directions:
            xs, ys = x - shift * math.cos(t), y - shift * math.sin(t)
            both = inside & (xs**2 + ys**2 <= r * r)
            ws = np.asarray(zk.wavefront_um(c, xs.ravel(), ys.ravel(), r)).reshape(n, n)
            shifted = 2 * np.pi * ws / (eye.wavelength_nm * 1e-3)
            values.append(abs(np.sum(np.exp(1j * (phase - shifted))[both])) / inside.sum())
        out.append(float(np.mean(values)))
    return np.array(out)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_strehl_and_mtf_of_every_preset_match_an_independent_fine_reference(name):
    eye = vrr.preset(name)
    pm = pupil_metrics(eye)
    assert pm.strehl == pytest.approx(reference_strehl(eye), rel=0.02)
    np.testing.assert_allclose(pm.mtf_at, reference_mtf(eye, pm.at_cpd), atol=0.01)
    assert pm.at_cpd == (5.0, 10.0, 20.0, 30.0)  # 30 c/deg is reported for every eye, keratoconus too
    assert pm.waves_per_sample <= 1 / 8 + 1e-9


def test_image_quality_reports_the_pupil_metrics_and_their_sampling():
    eye = vrr.preset("keratoconus")
    q = image_quality(eye)
    pm = pupil_metrics(eye)
    assert q.strehl == pm.strehl and q.mtf == pm.mtf_at and len(q.mtf) == 4
    assert q.metric_pupil_samples == pm.pupil_samples and q.cutoff_cpd == pytest.approx(190.4, abs=0.1)
    assert "samples across" in q.summary() and "Strehl 0.002499" in q.summary()
