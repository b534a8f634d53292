"""Calibrate the fit's model-error terms on the independent camera generator's fits
(``inverse_camera.py`` at 96² and 128², fitted at λ = 1 with no floor; never on camera-photos-v1,
which is only measured).

Part 1 — the candidate terms, on the 96² fits: the coverage of the 68% / 95% intervals, pooled over
every coefficient of every fit, and the share of fits with every coefficient within 3σ, when each
coefficient's variance σ²_total (the fit's, noise + discrepancy at κ = 1) becomes

* κ: ``σ²_total + (κ² − 1) σ²_disc`` (``FitSettings.discrepancy_scale``),
* λ: ``λ² σ²_total`` (``uncertainty_scale``),
* floor f: ``σ²_total + f²`` (``uncertainty_floor_um``).

Part 2 — the error distribution (:mod:`vrr_jax.error_model`): maximum-likelihood Gaussian and
Student-t fits of z = error / σ_total, pooled over both sizes (the defaults ``uncertainty_scale`` and
``uncertainty_tail_dof``) and cross-validated (calibrated on one size, scored on the other), with
the per-step coverage of each calibration's own intervals.

    .venv/bin/python experiments/discrepancy_calibration.py [SIZE=CSV ...] [--sharp-supersample 2 [--unmodelled-orders 0]]

Default: 96=results/inverse_camera.csv 128=results/inverse_camera_128.csv; with
``--sharp-supersample 2`` (fits given a sharp image 2× finer than the photo, ``unmodelled_orders``
its AUTO 2) the ``_k2_orders2`` CSVs, and with ``--unmodelled-orders 0`` too the ``_k2`` ones. With
``--sharp-supersample 4``: the fits given a sharp image 4× finer (96²: ``_k4_step1``, ``_k4``; 128²: steps 2 and 3,
``_128_k4_step2``, ``_128_k4_step3``; so for the record only: k ≥ 3 takes k = 2's calibration).
Output: experiments/results/discrepancy_calibration{,_k2,_k2_orders2,_k4}.{md,csv}.
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import COMMITTED_RESULTS, RESULTS, machine, write_csv  # noqa: E402

from vrr_jax.error_model import calibrate_student_t, interval_factor, sigma_multiplier  # noqa: E402

KAPPAS = (0.0, 1.0, 2.0, 4.0, 6.0, 8.0)
LAMBDAS = (1.0, 1.5, 2.0, 2.25, 2.5, 3.0)
FLOORS_UM = (0.0, 0.005, 0.01, 0.015, 0.02)


def load(path) -> dict:
    """Per fit: errors, σ_total, the discrepancy part, the step and the misfit flag."""
    err, sig, disc, steps, misfit = [], [], [], [], []
    for r in csv.DictReader(Path(path).open()):
        js = sorted(int(k[5:]) for k in r if k.startswith("err_c"))
        if not js or f"disc_c{js[0]}" not in r:
            continue
        err.append([float(r[f"err_c{j}"]) for j in js])
        sig.append([float(r[f"sigma_c{j}"]) for j in js])
        disc.append([float(r[f"disc_c{j}"]) for j in js])
        steps.append(r.get("step", r.get("id", "")))
        misfit.append(r["misfit"] == "True")
    return dict(err=np.array(err), sig=np.array(sig), disc=np.array(disc), steps=steps, misfit=np.array(misfit))


def pool(parts: list[dict]) -> dict:
    """Several :func:`load` results as one (fits concatenated in order)."""
    return {k: (np.concatenate([d[k] for d in parts]) if k != "steps" else sum((d[k] for d in parts), []))
            for k in parts[0]}


def coverage(err, sig, disc, kappa=1.0, lam=1.0, floor=0.0):
    s = lam * np.sqrt(np.clip(sig**2 + (kappa**2 - 1.0) * disc**2, 1e-30, None))
    z = np.abs(err) / np.sqrt(s**2 + floor**2)
    return float(np.mean(z <= 1.0)), float(np.mean(z <= 1.96)), float(np.mean(np.all(z <= 3.0, axis=1)))


def calibrate(z: np.ndarray, family: str) -> tuple[float, float | None]:
    """``(σ multiplier λ, ν)``: the maximum-likelihood Gaussian (ν None) or Student-t of ``z``."""
    if family == "gaussian":
        return float(np.sqrt(np.mean(z**2))), None
    scale, nu = calibrate_student_t(z)
    return sigma_multiplier(scale, nu), nu


def scored(data: dict, lam: float, nu: float | None) -> list[dict]:
    """Per step (and all): coverage of the calibrated 68% / 95% intervals and the share of fits with
    every coefficient within 3 reported σ or flagged misfit."""
    z = np.abs(data["err"] / data["sig"]) / lam  # in reported σ
    h68, h95 = interval_factor(0.68, nu), interval_factor(0.95, nu)
    out = []
    for step in list(dict.fromkeys(data["steps"])) + ["all"]:
        m = np.array([s == step or step == "all" for s in data["steps"]])
        out.append(dict(step=step, fits=int(m.sum()), inside_68=float(np.mean(z[m] <= h68)),
                        inside_95=float(np.mean(z[m] <= h95)),
                        within_3_sigma_or_flagged=float(np.mean(np.all(z[m] <= 3, axis=1) | data["misfit"][m]))))
    return out


TAGS = {(1, 0): "", (2, 0): "_k2", (2, 2): "_k2_orders2"}  # (sharp_supersample, unmodelled_orders) -> files
# Fits without a full 128² ladder, calibrated for the record but not a default (k ≥ 3 takes k = 2's):
# the photos given a sharp image 4× finer, 96² step 1, 96² steps 2–3, 128² step 2 and 128² step 3 in four files
# (cross-validated against each other as the sizes are).
RECORD_ONLY = {(4, 2): ("_k4", {"96² step 1": "inverse_camera_k4_step1.csv", "96² steps 2–3": "inverse_camera_k4.csv",
                                "128² step 2": "inverse_camera_128_k4_step2.csv", "128² step 3": "inverse_camera_128_k4_step3.csv"})}


def committed_sets(key: tuple[int, int]) -> tuple[str, dict]:
    """``(tag, {label: CSV name})`` of the committed fits for ``(sharp_supersample, unmodelled_orders)``."""
    if key in RECORD_ONLY:
        return RECORD_ONLY[key]
    tag = TAGS[key]
    return tag, {"96²": f"inverse_camera{tag}.csv", "128²": f"inverse_camera_128{tag}.csv"}


def main() -> None:
    import argparse

    from vrr_jax.settings import FitSettings

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sets", nargs="*", metavar="SIZE=CSV")
    p.add_argument("--sharp-supersample", type=int, choices=sorted({k for k, _ in TAGS | RECORD_ONLY}), default=1,
                   help="calibrate on the fits made with this sharp_supersample (default: 1)")
    p.add_argument("--unmodelled-orders", type=int, metavar="K",
                   help="... and this FitSettings.unmodelled_orders (default: its AUTO for the sharp_supersample)")
    a = p.parse_args()
    orders = (FitSettings(sharp_supersample=a.sharp_supersample).resolved_unmodelled_orders()
              if a.unmodelled_orders is None else a.unmodelled_orders)
    key = (a.sharp_supersample, orders)
    if key not in TAGS and key not in RECORD_ONLY:
        p.error(f"no committed fits for sharp_supersample={a.sharp_supersample} with unmodelled_orders={orders}")
    tag, files = committed_sets(key)
    if a.sets:
        sets = {f"{size}²": load(path) for size, path in (arg.split("=", 1) for arg in a.sets)}
    else:
        sets = {label: load(COMMITTED_RESULTS / name) for label, name in files.items()}
    first = next(iter(sets.values()))
    lines = [f"Machine: {machine()}", "", f"Part 1 — candidate terms on the {next(iter(sets))} fits "
             f"({len(first['err'])} fits, pooled)", "",
             "| term | value | inside 68% | inside 95% | every coefficient within 3σ |", "|---|---|---|---|---|"]
    for name, values, key in (("κ", KAPPAS, "kappa"), ("λ", LAMBDAS, "lam"), ("floor (µm)", FLOORS_UM, "floor")):
        for v in values:
            c68, c95, all3 = coverage(first["err"], first["sig"], first["disc"], **{key: v})
            lines.append(f"| {name} | {v:g} | {c68:.0%} | {c95:.0%} | {all3:.0%} |")

    pooled = {"all sizes": pool(list(sets.values()))}
    rows = []
    lines += ["", "Part 2 — maximum-likelihood error distributions of z = error / σ_total, and the per-step coverage "
              "of their own intervals (68%, 95%: central intervals of the family; 3σ: 3 reported standard deviations)", "",
              "| calibrated on | family | λ (σ multiplier) | ν | log-likelihood | scored on | step | fits | inside 68% | "
              "inside 95% | within 3σ or flagged |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    calibrations = [("all sizes", "all sizes")] + [(a, b) for a in sets for b in sets if a != b]
    for train, test in calibrations:
        source = pooled[train] if train == "all sizes" else sets[train]
        z = (source["err"] / source["sig"]).ravel()
        for family in ("gaussian", "student-t"):
            lam, nu = calibrate(z, family)
            loglik = _loglik(z, lam, nu)
            targets = sets if test == "all sizes" else {test: sets[test]}
            for test_name, data in targets.items():
                for r in scored(data, lam, nu):
                    rows.append(dict(calibrated_on=train, family=family, lam=lam, dof=nu if nu else math.inf,
                                     loglik=loglik, scored_on=test_name, **r))
                    lines.append(f"| {train} | {family} | {lam:.2f} | {'∞' if nu is None else f'{nu:.2f}'} | {loglik:.0f} | "
                                 f"{test_name} | {r['step']} | {r['fits']} | {r['inside_68']:.0%} | {r['inside_95']:.0%} | "
                                 f"{r['within_3_sigma_or_flagged']:.0%} |")
    write_csv(RESULTS / f"discrepancy_calibration{tag}.csv", rows)
    (RESULTS / f"discrepancy_calibration{tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _loglik(z: np.ndarray, lam: float, nu: float | None) -> float:
    from scipy import stats

    if nu is None:
        return float(np.sum(stats.norm.logpdf(z, scale=lam)))
    return float(np.sum(stats.t.logpdf(z, df=nu, scale=lam * math.sqrt((nu - 2) / nu))))


if __name__ == "__main__":
    main()
