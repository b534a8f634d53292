"""A trial model-discrepancy term for a sharp image finer than the photo, measured and not taken:
the sharp image's own resolution, on the independent camera generator's fits given a sharp image 2×
finer than the photo (96², fitted at λ = 1; never on camera-photos-v1).

The fits (``experiments/results/inverse_camera_k2_halfres.csv``) were made at commit 0a25bd6, whose
fitter had one more alternative forward model: the same model given the sharp image without its top
octave (each 2 × 2 block averaged and repeated). Each fit recorded ``halfres_c*``, the linear response
Δ of its answer to that model, outside its covariance; the answers equal ``inverse_camera_k2_orders2.csv``'s:

    git checkout 0a25bd6 && VRR_REFRESH_RESULTS=1 .venv/bin/python experiments/inverse_camera.py --eyes 30 \
        --size 96 --sharp-supersample 2 --tag _k2_halfres

With a weight a each coefficient's variance at λ = 1 becomes ``σ² + (a·Δ)²`` (σ the fit's own: noise,
the other alternatives, the unmodelled orders). If the sharp image's resolution error falls as the
p-th power of its pitch, Richardson's estimate of the error left at pitch k is the k/2 → k difference
over 2^p − 1: a = 1/3 for p = 2, 1 for p = 1; and, read as a bias, the error ≈ −Δ / (2^p − 1).

For each a on a grid, the maximum-likelihood Student-t (λ, ν) of z = error / σ(a) pooled over the
fits, its log-likelihood *of the errors* (``Σ log t(z) − Σ log σ(a)``, so values of a compare), the
per-step coverage of its 68% / 95% intervals and the share of fits with every coefficient within 3
reported σ or flagged misfit; then Δ as a correction: the correlation of error and Δ, the
least-squares b, and the median RMS error of e + bΔ; last, Δ against the move it should predict, the
answer's change from k = 2 to k = 4 on the same photos (``inverse_camera_k4{_step1,}.csv``).

    .venv/bin/python experiments/resolution_discrepancy.py [SIZE=CSV ...]

Default: results/inverse_camera_k2_halfres.csv. Output: experiments/results/resolution_discrepancy.{md,csv}.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import COMMITTED_RESULTS, RESULTS, machine, write_csv  # noqa: E402
from discrepancy_calibration import load as calibration_load  # noqa: E402
from discrepancy_calibration import pool, scored  # noqa: E402

from vrr_jax.error_model import calibrate_student_t, sigma_multiplier  # noqa: E402

WEIGHTS = (0.0, 0.1, 0.2, 1 / 3, 0.5, 1.0)
CORRECTIONS = (0.0, 0.1, 1 / 3, -0.1)
DEFAULT_SETS = {"96²": "inverse_camera_k2_halfres.csv"}  # no 128² ladder: the 96² one decided it
FINER_SETS = ("inverse_camera_k4_step1.csv", "inverse_camera_k4.csv")  # the same photos, sharp image 4× finer


def load(path) -> dict:
    """:func:`discrepancy_calibration.load` of the fits, with their half-resolution response Δ (µm) as ``half``."""
    data = calibration_load(path)
    rows = list(csv.DictReader(Path(path).open()))
    js = sorted(int(k[5:]) for k in rows[0] if k.startswith("err_c"))
    if f"halfres_c{js[0]}" not in rows[0]:
        raise ValueError(f"{path}: fits without the half-resolution response (halfres_c*): made before it was recorded")
    data["half"] = np.array([[float(r[f"halfres_c{j}"]) for j in js] for r in rows])
    data["photo"] = [(r["eye"], r["step"]) for r in rows]
    data["js"] = js
    return data


def finer_move(data: dict, finer: list[Path]) -> list[str]:
    """Δ against what a finer sharp image really does: the same photos fitted with a sharp image 4× finer
    (``finer``: their CSVs). Richardson's premise is that the move k/2 → k predicts the move k → 2k; per
    step, the correlation of Δ with the k = 2 → 4 move of the answer, both RMS, and the RMS errors."""
    rows = {(r["eye"], r["step"]): r for path in finer for r in csv.DictReader(path.open())}
    missing = [p for p in data["photo"] if p not in rows]
    if missing:
        raise ValueError(f"{len(missing)} photos have no fit with the finer sharp image, e.g. {missing[0]}")
    err4 = np.array([[float(rows[p][f"err_c{j}"]) for j in data["js"]] for p in data["photo"]])
    move = data["err"] - err4  # the answer at k = 2 less the one at k = 4 (the same photo)
    lines = ["", "Δ against the move it should predict: the same photos fitted with a sharp image 4× finer "
             "(" + ", ".join(p.name for p in finer) + "); the move is the answer at k = 2 less the one at k = 4 "
             "(µm, j = 3…14, pooled coefficients)", "",
             "| step | fits | corr(Δ, move) | RMS Δ | RMS move | RMS error, k = 2 | RMS error, k = 4 | corr(error k = 2, k = 4) |",
             "|---|---|---|---|---|---|---|---|"]
    rms = lambda v: float(np.sqrt(np.mean(v**2)))  # noqa: E731
    for step in list(dict.fromkeys(data["steps"])) + ["all"]:
        m = np.array([s == step or step == "all" for s in data["steps"]])
        d, mv, e2, e4 = data["half"][m], move[m], data["err"][m], err4[m]
        lines.append(f"| {step} | {int(m.sum())} | {float(np.corrcoef(d.ravel(), mv.ravel())[0, 1]):+.2f} | {rms(d):.4f} | "
                     f"{rms(mv):.4f} | {rms(e2):.4f} | {rms(e4):.4f} | {float(np.corrcoef(e2.ravel(), e4.ravel())[0, 1]):+.2f} |")
    return lines


def sigma_at(data: dict, weight: float) -> np.ndarray:
    return np.sqrt(data["sig"] ** 2 + (weight * data["half"]) ** 2)


def calibrated(data: dict, weight: float) -> tuple[float, float, float]:
    """``(λ, ν, log-likelihood of the errors)``: the maximum-likelihood Student-t at this weight."""
    from scipy import stats

    sigma = sigma_at(data, weight)
    z = (data["err"] / sigma).ravel()
    scale, nu = calibrate_student_t(z)
    loglik = float(np.sum(stats.t.logpdf(z, df=nu, scale=scale)) - np.sum(np.log(sigma)))
    return sigma_multiplier(scale, nu), nu, loglik


def main() -> None:
    args = sys.argv[1:]
    if args:
        sets = {f"{size}²": load(path) for size, path in (a.split("=", 1) for a in args)}
    else:
        sets = {label: load(COMMITTED_RESULTS / name) for label, name in DEFAULT_SETS.items()}
    pooled = pool(list(sets.values()))
    lines = [f"Machine: {machine()}", "",
             "Fits: " + ", ".join(f"{k} {len(v['err'])}" for k, v in sets.items()) + "; "
             f"median |Δ| / σ (the half-resolution response over the fit's σ at λ = 1): "
             f"{float(np.median(np.abs(pooled['half']) / pooled['sig'])):.2f}; correlation of error and Δ "
             f"(pooled coefficients): {float(np.corrcoef(pooled['err'].ravel(), pooled['half'].ravel())[0, 1]):+.2f}", "",
             "| a | calibrated on | λ | ν | log-likelihood of the errors | scored on | step | fits | inside 68% | "
             "inside 95% | within 3σ or flagged |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    rows = []
    for weight in WEIGHTS:
        for train in ["all fits", *sets]:
            lam, nu, loglik = calibrated(pooled if train == "all fits" else sets[train], weight)
            targets = sets if train == "all fits" else {k: v for k, v in sets.items() if k != train}
            for test, data in targets.items():
                for r in scored({**data, "sig": sigma_at(data, weight)}, lam, nu):
                    rows.append(dict(weight=weight, calibrated_on=train, lam=lam, dof=nu, loglik=loglik, scored_on=test, **r))
                    lines.append(f"| {weight:.3g} | {train} | {lam:.2f} | {nu:.2f} | {loglik:.0f} | {test} | {r['step']} | "
                                 f"{r['fits']} | {r['inside_68']:.0%} | {r['inside_95']:.0%} | "
                                 f"{r['within_3_sigma_or_flagged']:.0%} |")
    lines += ["", "As a correction (Richardson: the error left at pitch k ≈ −Δ / (2^p − 1), so e + bΔ with b = 1/3 "
              "for p = 2): the least-squares b* = −Σ eΔ / Σ Δ², the correlation of e and Δ, and the median RMS error "
              "(µm, j = 3…14) at b", "",
              "| scored on | step | fits | corr(e, Δ) | b* | " + " | ".join(f"RMS at b = {b:.2g}" for b in CORRECTIONS) + " |",
              "|---|---|---|---|---|" + "---|" * len(CORRECTIONS)]
    for name, data in sets.items():
        for step in list(dict.fromkeys(data["steps"])) + ["all"]:
            m = np.array([s == step or step == "all" for s in data["steps"]])
            e, d = data["err"][m], data["half"][m]
            rms = [float(np.median(np.sqrt(np.mean((e + b * d) ** 2, axis=1)))) for b in CORRECTIONS]
            lines.append(f"| {name} | {step} | {int(m.sum())} | {float(np.corrcoef(e.ravel(), d.ravel())[0, 1]):+.2f} | "
                         f"{float(-np.sum(e * d) / np.sum(d * d)):+.3f} | " + " | ".join(f"{v:.4f}" for v in rms) + " |")
    if not args:
        lines += finer_move(sets["96²"], [COMMITTED_RESULTS / name for name in FINER_SETS])
    write_csv(RESULTS / "resolution_discrepancy.csv", rows)
    (RESULTS / "resolution_discrepancy.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
