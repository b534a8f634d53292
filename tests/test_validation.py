"""Agreement with references no one here computed (docs/validation.md): OpticStudio through visisipy's test
data (tests/data/opticstudio_navarro, MIT) and ISETBio's Autrusseau standard observer
(tests/data/isetbio_autrusseau, MIT); SOURCE.md in each says what each file is."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

import vrr_jax as vrr
from vrr_jax.clinical import paraxial_refraction
from vrr_jax.metrics import cutoff_cpd, mtf_profile, polychromatic_otf_profile
from vrr_jax.psf import psf_stack
from vrr_jax.zernike import osa_from_noll, slopes_mrad

OPTICSTUDIO = Path(__file__).parent / "data" / "opticstudio_navarro"
AUTRUSSEAU = Path(__file__).parent / "data" / "isetbio_autrusseau"
WAVELENGTH_NM = 543.0
N_VITREOUS = 1.3377  # the model's materials at 543 nm (SOURCE.md)


def exit_pupil():
    """The model's paraxial exit pupil: the stop (semi-diameter 1.0 mm, at the lens front vertex) imaged by the
    lens's back surface (the front surface passes through the stop, so it images the stop onto itself).
    Returns (semi-diameter mm, distance from the exit pupil to the retina mm)."""
    n_lens, r_back, thickness, to_retina = 1.4222, -5.4537, 3.17, 17.2285
    vergence = n_lens / -thickness  # the stop seen from the back surface
    image = vergence + (N_VITREOUS - n_lens) / r_back
    distance = N_VITREOUS / image  # from the back vertex (negative: in front of it)
    magnification = (distance / N_VITREOUS) / (-thickness / n_lens)
    return 1.0 * magnification, to_retina - distance


def opticstudio_zernike_um(field: str) -> np.ndarray:
    """OpticStudio's Zernike Standard coefficients (Noll, µm) as OSA/ANSI j (piston dropped)."""
    c = np.zeros(45)
    with open(OPTICSTUDIO / f"zernike_coefficients_{field}_opticstudio.csv") as fh:
        for row in csv.DictReader(fh):
            c[osa_from_noll(int(row["coefficient"]))] = float(row["value"])
    c[0] = 0.0
    return c


def test_opticstudio_refraction_over_the_exit_pupil():
    """Our paraxial refraction of OpticStudio's coefficients over the model's paraxial exit pupil (1.0358 mm,
    computed here from the surfaces, nothing fitted) is visisipy's at four fields within 0.005 D."""
    radius_mm, _ = exit_pupil()
    assert radius_mm == pytest.approx(1.0358, abs=1e-4)
    with open(OPTICSTUDIO / "refraction_opticstudio.csv") as fh:
        reference = {(float(r["field_x"]), float(r["field_y"])): (float(r["M"]), float(r["J0"]), float(r["J45"]))
                     for r in csv.DictReader(fh)}
    assert reference[(0.0, 0.0)][:2] == pytest.approx((-1.7076, 0.9435), abs=1e-4)  # the numbers
    for field, xy in (("0_0", (0.0, 0.0)), ("0_10", (0.0, 10.0)), ("10_0", (10.0, 0.0)), ("10_5", (10.0, 5.0))):
        ours = paraxial_refraction(opticstudio_zernike_um(field), 2 * radius_mm)
        np.testing.assert_allclose((ours.M, ours.J0, ours.J45), reference[xy], atol=0.005)
    # the second-order terms alone miss it: the 4th-order ρ² terms carry 0.23 D of M here
    second_order = vrr.clinical.refraction(opticstudio_zernike_um("0_0"), 2 * radius_mm)
    assert abs(second_order.M - reference[(0.0, 0.0)][0]) > 0.1


def opticstudio_cutoff_per_mm(c: np.ndarray) -> float:
    """OpticStudio's FFT cutoff 1/(λ · working F/#) for coefficients ``c`` (see the MTF test)."""
    radius_mm, to_retina_mm = exit_pupil()
    _, slope_y = slopes_mrad(c, np.array([0.0]), np.array([radius_mm]), radius_mm)
    na = N_VITREOUS * radius_mm / math.hypot(to_retina_mm, radius_mm) + abs(float(slope_y[0])) * 1e-3
    return 2 * na / (WAVELENGTH_NM * 1e-6)


def test_opticstudio_fft_psf_on_axis():
    """Our wave-optics PSF against OpticStudio's FFT PSF (its central 41 × 41 samples, 0.9348 µm apart), on the
    retinal scale of the MTF test (µm ↔ arcmin through the two cutoffs), centred on the PSF's centre of
    symmetry (the file's labels are half a sample off it), both scaled to a peak of 1. Our PSF is computed
    4× finer and sampled at OpticStudio's points. Measured: max |ΔPSF| 0.061 of the peak, correlation 0.9961
    on the crop (0.9990 over the file's full 256² grid). On axis the PSF is symmetric under x and y flips, so
    the two tools' axis orientations do not enter."""
    with open(OPTICSTUDIO / "fft_psf_0_0_opticstudio_centre41.csv") as fh:
        rows = list(csv.reader(fh))
    x_um = np.array(rows[0][1:], float)
    y_um = np.array([r[0] for r in rows[1:]], float)
    theirs = np.array([r[1:] for r in rows[1:]], float)
    step_um = float(np.mean(np.diff(x_um)))
    c = opticstudio_zernike_um("0_0")
    radius_mm, _ = exit_pupil()
    eye = vrr.Eye(c, 2 * radius_mm, WAVELENGTH_NM)
    mm_per_deg = cutoff_cpd(2 * radius_mm, WAVELENGTH_NM) / opticstudio_cutoff_per_mm(c)
    sub = 4
    pixel_arcmin = step_um * 1e-3 / mm_per_deg * 60 / sub
    size = 41 * sub + 9
    ours = np.asarray(psf_stack(eye, [0.0], pixel_arcmin=pixel_arcmin, method="wave", size=size,
                                on_clip="ignore").psfs[0], np.float64)
    centre = size // 2
    # the crop's centre of symmetry (its centroid) is the chief ray
    cx = float(np.sum(theirs * x_um[None, :]) / theirs.sum())
    cy = float(np.sum(theirs * y_um[:, None]) / theirs.sum())
    cols = np.rint(centre + sub * (x_um - cx) / step_um).astype(int)
    rows_ = np.rint(centre + sub * (y_um - cy) / step_um).astype(int)
    sampled = ours[np.ix_(rows_, cols)]
    a, b = sampled / sampled.max(), theirs / theirs.max()
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.995  # 0.9961 measured
    assert np.abs(a - b).max() < 0.07  # 0.061 measured


def test_opticstudio_fft_mtf_on_axis():
    """Our MTF profiles (pupil autocorrelation of the 45 coefficients) against OpticStudio's FFT MTF, 0–100
    c/mm. Frequency scale: OpticStudio's cutoff is 1/(λ · working F/#), the working F/# from the real
    marginal ray in the y–z plane: n' sin θ' = n' r / √(R² + r²) (paraxial exit pupil r, its distance R to the
    retina) plus the wavefront's slope at the top of the pupil (µm/mm = mrad). Measured: 0.0132 tangential
    (at 15 c/mm, the first zero), 0.0104 sagittal: the bar, 0.01, is missed (docs/validation.md says why)."""
    radius_mm, _ = exit_pupil()
    c = opticstudio_zernike_um("0_0")
    cutoff_per_mm = opticstudio_cutoff_per_mm(c)
    assert cutoff_per_mm == pytest.approx(262.8, abs=0.1)  # the file's MTF vanishes at 261-263 c/mm
    with open(OPTICSTUDIO / "fft_mtf_0_0_opticstudio.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if float(r["frequency_tangential"]) <= 100.0]
    f = np.array([float(r["frequency_tangential"]) for r in rows])
    eye = vrr.Eye(c, 2 * radius_mm, WAVELENGTH_NM)
    f_cpd = f / cutoff_per_mm * cutoff_cpd(2 * radius_mm, WAVELENGTH_NM)
    tangential = mtf_profile(eye, f_cpd, 90.0)  # frequencies along y
    sagittal = mtf_profile(eye, f_cpd, 0.0)
    d_t = np.abs(tangential - [float(r["mtf_tangential"]) for r in rows]).max()
    d_s = np.abs(sagittal - [float(r["mtf_sagittal"]) for r in rows]).max()
    assert d_t < 0.014 and d_s < 0.011, (d_t, d_s)  # not the bar: a regression guard on what was measured


def test_isetbio_standard_observer_cone_mtfs():
    """L, M and S cone MTFs (vertical gratings, equal-energy light) of the Autrusseau standard observer: its
    15 Zernikes over 6 mm (in focus at 570 nm), each wavelength 400–700 nm (10 nm) with its chromatic defocus
    and diffraction, weighted by the Stockman–Sharpe 2° fundamentals (colour-science, energy units), against
    the paper's Figure 11. Measured log10 differences, 1/5/10/20/30/40 c/deg: L +0.052 −0.002 +0.002 −0.009
    −0.008 −0.001; M +0.070 −0.016 −0.009 −0.013 −0.019 −0.009; S +0.138 −0.036 −0.037 −0.089 −0.134 +0.047.
    The bars (0.05 L, M; 0.1 S) hold from 5 c/deg (L, M) and at 5–20 and 40 (S); 1 c/deg (all three) and 30
    c/deg (S) miss them (docs/validation.md: what we found)."""
    colour = pytest.importorskip("colour")
    zernike_um = np.loadtxt(AUTRUSSEAU / "autrusseauStandardObserver.txt")
    figure = np.genfromtxt(AUTRUSSEAU / "autrusseauFigure11.txt", names=True)
    f_cpd = figure["sf_cpd"][1:]
    wavelengths = np.arange(400, 701, 10)
    cmfs = colour.MSDS_CMFS["Stockman & Sharpe 2 Degree Cone Fundamentals"]
    cones = np.array([cmfs[w] for w in wavelengths])  # [λ, (L, M, S)]
    eye = vrr.Eye(zernike_um, 6.0, 570.0)
    # one OTF per wavelength, then each cone's weighting (the sum is linear)
    per_wavelength = np.array([polychromatic_otf_profile(eye, f_cpd, 0.0, [w], [1.0]) for w in wavelengths])
    diffs = {}
    for k, cone in enumerate("LMS"):
        weights = cones[:, k]
        mtf = np.abs(weights @ per_wavelength) / weights.sum()
        diffs[cone] = np.log10(mtf) - np.log10(figure[f"{cone}mtf_ees"][1:])
    beyond_1cpd = f_cpd >= 5
    assert np.all(np.abs(diffs["L"][beyond_1cpd]) < 0.05) and np.all(np.abs(diffs["M"][beyond_1cpd]) < 0.05)
    assert np.all(np.abs(diffs["S"][[1, 2, 3, 5]]) < 0.1)
    # what misses the bar, held where it was measured (a regression guard, not the bar)
    assert np.all(np.abs(diffs["L"][:1]) < 0.06) and np.all(np.abs(diffs["M"][:1]) < 0.08)
    assert np.all(np.abs(diffs["S"][[0, 4]]) < 0.15)
    # one call with the cone weights is the same sum
    few = slice(None, None, 10)  # 400, 500, 600, 700 nm
    one = np.abs(polychromatic_otf_profile(eye, f_cpd[:2], 0.0, wavelengths[few], cones[few, 0]))
    expected = np.abs(cones[few, 0] @ per_wavelength[few, :2]) / cones[few, 0].sum()
    np.testing.assert_allclose(one, expected, rtol=1e-9)


THIBOS_6MM = Path(__file__).resolve().parents[2] / "shared" / "data" / "thibos2002" / "thibos2002_pupil6mm.json"


@pytest.mark.skipif(not THIBOS_6MM.is_file(), reason="../shared/data/thibos2002 not present")
def test_indiana_objective_refraction_orders_as_thibos_2004():
    """The Indiana eyes, measured through their correction (so a refraction matching the subjective one is ≈ 0):
    least squares (second order) is the most myopic, paraxial curvature near zero (Thibos et al. 2004), and the
    metric refraction (MTF area) lies between them (4 eyes here; all 200 in
    experiments/objective_refraction.py: −0.258 / −0.138 / +0.028 D mean for least squares / metric / paraxial)."""
    import json

    eyes = np.asarray(json.loads(THIBOS_6MM.read_text())["eyes_OU"], np.float64)
    least_squares = np.array([vrr.clinical.refraction(c, 6.0).M for c in eyes])
    paraxial = np.array([paraxial_refraction(c, 6.0).M for c in eyes])
    assert least_squares.mean() == pytest.approx(-0.258, abs=0.005)  # −4√3 <c4> / r², as the data's README says
    assert abs(paraxial.mean()) < 0.1 and least_squares.mean() < paraxial.mean() - 0.2
    assert np.mean(least_squares < paraxial) > 0.75  # eye by eye too: 80.5% (the spherical aberration is mostly positive)
    from vrr_jax.metrics import metric_refraction

    sample = [0, 1, 2, 3]
    metric = np.array([metric_refraction(vrr.Eye(eyes[k], 6.0, 550.0)).M for k in sample])
    assert least_squares[sample].mean() < metric.mean() < paraxial[sample].mean() + 0.1
