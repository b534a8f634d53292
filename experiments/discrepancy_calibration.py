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
``--sharp-supersample 4``: the fits given a sharp image 4× finer (96²: ``_k4_step1``, ``_k4``; 128²:
``_128_k4_step1``, ``_128_k4_step2``, ``_128_k4_step3``). Part 3: the floored error model (:func:`calibrate_with_floor`).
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


def reported_sigma(sig, lam, floor_um):
    """The reported σ of fits whose stored σ (at λ = 1, no floor) is ``sig``: ``√(λ² sig² + f²)``."""
    return np.sqrt(lam**2 * sig**2 + floor_um**2)


def scored(data: dict, lam: float, nu: float | None, floor_um: float = 0.0) -> list[dict]:
    """Per step (and all): coverage of the calibrated 68% / 95% intervals and the share of fits with
    every coefficient within 3 reported σ (:func:`reported_sigma`) or flagged misfit."""
    groups = [(step, np.array([s == step or step == "all" for s in data["steps"]]))
              for step in list(dict.fromkeys(data["steps"])) + ["all"]]
    return [dict(step=step, fits=int(m.sum()), inside_68=c68, inside_95=c95, within_3_sigma_or_flagged=c3)
            for (step, m), (c68, c95, c3) in zip(groups, floored_scores(data, groups, lam, floor_um, nu))]


# The camera-photo issue's targets, per step of the generator: the 68% / 95% intervals' coverage and
# the share of fits with every coefficient within 3 reported σ or flagged misfit.
TARGET_INSIDE_68 = (0.61, 0.75)
TARGET_INSIDE_95 = (0.91, 0.99)
TARGET_WITHIN_3_SIGMA = 0.95
# Part 3's grid of the floored error model σ² = λ² σ²_total + f², Student-t ν.
GRID_LAMBDA = tuple(round(0.5 + 0.05 * i, 2) for i in range(51))  # 0.50 … 3.00
GRID_FLOOR_UM = tuple(round(0.0005 * i, 4) for i in range(25))  # 0 … 0.012 µm
GRID_DOF = (2.5, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0, 12.0, 15.0, 20.0, 30.0)


def step_groups(sets: dict) -> tuple[dict, list[tuple[str, np.ndarray]]]:
    """The sets pooled, and one ``(label, mask)`` per (set, step) of the pool: the units the targets
    are held to."""
    pooled = pool(list(sets.values()))
    groups, start = [], 0
    for label, data in sets.items():
        n = len(data["err"])
        for step in dict.fromkeys(data["steps"]):
            m = np.zeros(len(pooled["err"]), bool)
            m[start:start + n] = [s == step for s in data["steps"]]
            groups.append((f"{label} {step}", m))
        start += n
    return pooled, groups


def floored_scores(data: dict, groups, lam: float, floor_um: float, nu: float | None) -> list[tuple[float, float, float]]:
    """Per group: (inside 68%, inside 95%, within 3σ or flagged) of the error model whose reported σ is
    ``√(λ² σ²_total + f²)`` and whose intervals are a Student-t's with ν (None: Gaussian)."""
    z = np.abs(data["err"]) / reported_sigma(data["sig"], lam, floor_um)
    h68, h95 = interval_factor(0.68, nu), interval_factor(0.95, nu)
    return [(float(np.mean(z[m] <= h68)), float(np.mean(z[m] <= h95)),
             float(np.mean(np.all(z[m] <= 3, axis=1) | data["misfit"][m]))) for _, m in groups]


def _within_targets(c68, c95, c3):
    """Whether (inside 68%, inside 95%, within 3σ or flagged) meet the targets (arrays: elementwise)."""
    return ((TARGET_INSIDE_68[0] <= c68) & (c68 <= TARGET_INSIDE_68[1]) & (TARGET_INSIDE_95[0] <= c95)
            & (c95 <= TARGET_INSIDE_95[1]) & (c3 >= TARGET_WITHIN_3_SIGMA))


def meets_targets(scores) -> bool:
    return all(bool(_within_targets(*score)) for score in scores)


def floored_loglik(data: dict, lam, floor_um, nu: float) -> np.ndarray:
    """Log-likelihood of the errors under the Student-t whose standard deviation is √(λ² σ²_total + f²);
    ``lam`` and ``floor_um`` broadcast against each other (one value per grid point)."""
    lam, floor = np.broadcast_arrays(np.asarray(lam, np.float64), np.asarray(floor_um, np.float64))
    scale = reported_sigma(data["sig"].ravel(), lam[..., None], floor[..., None]) * math.sqrt((nu - 2) / nu)
    const = math.lgamma((nu + 1) / 2) - math.lgamma(nu / 2) - 0.5 * math.log(nu * math.pi)
    u = data["err"].ravel() / scale
    return np.sum(const - np.log(scale) - 0.5 * (nu + 1) * np.log1p(u**2 / nu), axis=-1)


def calibrate_with_floor(sets: dict) -> dict:
    """Part 3: over the grid (:data:`GRID_LAMBDA` × :data:`GRID_FLOOR_UM` × :data:`GRID_DOF`), the
    maximum-likelihood floored error model (``"ml"``) and the maximum-likelihood one among those whose
    intervals meet the targets on every (set, step) of ``sets`` (``"held"``; None when none does).
    Each a dict of lam, floor_um, dof, loglik and per-group scores."""
    data, groups = step_groups(sets)
    lam, floor = np.meshgrid(np.array(GRID_LAMBDA), np.array(GRID_FLOOR_UM), indexing="ij")
    z = np.abs(data["err"]) / reported_sigma(data["sig"], lam[..., None, None], floor[..., None, None])  # [λ, f, fit, j]
    within3 = np.all(z <= 3, axis=-1) | data["misfit"]
    best, held = None, None
    for nu in GRID_DOF:
        ll = floored_loglik(data, lam, floor, nu)
        h68, h95 = interval_factor(0.68, nu), interval_factor(0.95, nu)
        ok = np.ones(lam.shape, bool)
        for _, m in groups:
            c68, c95 = np.mean(z[:, :, m] <= h68, axis=(-2, -1)), np.mean(z[:, :, m] <= h95, axis=(-2, -1))
            ok &= _within_targets(c68, c95, np.mean(within3[:, :, m], axis=-1))
        for pick, mask in (("ml", np.ones(lam.shape, bool)), ("held", ok)):
            if not mask.any():
                continue
            i = np.unravel_index(np.argmax(np.where(mask, ll, -np.inf)), lam.shape)
            current = best if pick == "ml" else held
            if current is None or ll[i] > current["loglik"]:
                c = dict(lam=float(lam[i]), floor_um=float(floor[i]), dof=nu, loglik=float(ll[i]))
                best, held = (c, held) if pick == "ml" else (best, c)
    for c in (best, held):
        if c is not None:
            c["scores"] = floored_scores(data, groups, c["lam"], c["floor_um"], c["dof"])
    return dict(ml=best, held=held, groups=[g for g, _ in groups])


# The committed fits per (sharp_supersample, unmodelled_orders), eyes 10–39: (output tag, {label: CSV
# name}). The defaults are calibrated on them.
COMMITTED_SETS = {
    (1, 0): ("", {"96²": "inverse_camera.csv", "128²": "inverse_camera_128.csv"}),
    (2, 0): ("_k2", {"96²": "inverse_camera_k2.csv", "128²": "inverse_camera_128_k2.csv"}),
    (2, 2): ("_k2_orders2", {"96²": "inverse_camera_k2_orders2.csv", "128²": "inverse_camera_128_k2_orders2.csv"}),
    # a sharp image 4× finer: each 128² step and 96² step 1 in files of their own
    (4, 2): ("_k4", {"96² step 1": "inverse_camera_k4_step1.csv", "96² steps 2–3": "inverse_camera_k4.csv",
                     "128² step 1": "inverse_camera_128_k4_step1.csv", "128² step 2": "inverse_camera_128_k4_step2.csv",
                     "128² step 3": "inverse_camera_128_k4_step3.csv"}),
}
# Fits of eyes 40–69 (inverse_camera.py --first-eye 40), which no calibration uses: the test of the
# calibrations made on eyes 10–39 (inverse_camera.py --held-out-table).
# (_k4_heldout: steps 2–3 only, and the eyes its run reached; the fits column says how many.)
HELD_OUT = {(2, 2): {"96²": "inverse_camera_k2_orders2_heldout.csv"}, (4, 2): {"96²": "inverse_camera_k4_heldout.csv"}}
# The (2, 2) calibration before the floor (the maximum-likelihood Student-t of eyes 10–39), at which
# the k = 2 studies written before 2026-12-25 were scored (ablations, crosstalk, orders flag).
K2_UNFLOORED = (1.52, 7.04)


def committed_sets(key: tuple[int, int]) -> tuple[str, dict]:
    """``(tag, {label: CSV name})`` of the committed fits for ``(sharp_supersample, unmodelled_orders)``."""
    return COMMITTED_SETS[key]


def load_committed(key: tuple[int, int]) -> dict:
    """``{label: fits}`` of :data:`COMMITTED_SETS`."""
    return {label: load(COMMITTED_RESULTS / name) for label, name in COMMITTED_SETS[key][1].items()}


def main() -> None:
    import argparse

    from vrr_jax.settings import FitSettings

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sets", nargs="*", metavar="SIZE=CSV")
    p.add_argument("--sharp-supersample", type=int, choices=sorted({k for k, _ in COMMITTED_SETS}), default=1,
                   help="calibrate on the fits made with this sharp_supersample (default: 1)")
    p.add_argument("--unmodelled-orders", type=int, metavar="K",
                   help="... and this FitSettings.unmodelled_orders (default: its AUTO for the sharp_supersample)")
    a = p.parse_args()
    orders = (FitSettings(sharp_supersample=a.sharp_supersample).resolved_unmodelled_orders()
              if a.unmodelled_orders is None else a.unmodelled_orders)
    key = (a.sharp_supersample, orders)
    if key not in COMMITTED_SETS:
        p.error(f"no committed fits for sharp_supersample={a.sharp_supersample} with unmodelled_orders={orders}")
    tag, _ = committed_sets(key)
    if a.sets:
        sets = {f"{size}²": load(path) for size, path in (arg.split("=", 1) for arg in a.sets)}
    else:
        sets = load_committed(key)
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
                    rows.append(dict(calibrated_on=train, family=family, lam=lam, floor_um=0.0,
                                     dof=nu if nu else math.inf, loglik=loglik, scored_on=test_name, **r))
                    lines.append(f"| {train} | {family} | {lam:.2f} | {'∞' if nu is None else f'{nu:.2f}'} | {loglik:.0f} | "
                                 f"{test_name} | {r['step']} | {r['fits']} | {r['inside_68']:.0%} | {r['inside_95']:.0%} | "
                                 f"{r['within_3_sigma_or_flagged']:.0%} |")
    lines += floored_part(sets, rows)
    write_csv(RESULTS / f"discrepancy_calibration{tag}.csv", rows)
    (RESULTS / f"discrepancy_calibration{tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def floored_part(sets: dict, rows: list) -> list[str]:
    """Part 3's lines (and its rows appended to ``rows``): :func:`calibrate_with_floor` on all sizes
    (the defaults) and on each size alone, scored per step on the sizes it was not calibrated on."""
    lines = ["", "Part 3 — the floored error model σ² = λ² σ²_total + f², Student-t ν, on the grid λ "
             f"{GRID_LAMBDA[0]:g}–{GRID_LAMBDA[-1]:g}, f {GRID_FLOOR_UM[0]:g}–{GRID_FLOOR_UM[-1]:g} µm, ν "
             f"{', '.join(f'{v:g}' for v in GRID_DOF)}: the most likely (ml) and the most likely among those whose "
             f"intervals meet the targets on every step (held: {TARGET_INSIDE_68[0]:.0%}–{TARGET_INSIDE_68[1]:.0%} "
             f"inside 68%, {TARGET_INSIDE_95[0]:.0%}–{TARGET_INSIDE_95[1]:.0%} inside 95%, ≥ "
             f"{TARGET_WITHIN_3_SIGMA:.0%} within 3σ or flagged); the defaults take held where there is one", "",
             "| calibrated on | pick | λ | f (µm) | ν | log-likelihood | scored on | inside 68% | inside 95% | "
             "within 3σ or flagged |", "|---|---|---|---|---|---|---|---|---|---|"]
    sizes = list(dict.fromkeys(label.split()[0] for label in sets))
    trainings = [("all sizes", sets, sets)] + [
        (size, {k: v for k, v in sets.items() if k.split()[0] == size}, {k: v for k, v in sets.items() if k.split()[0] != size})
        for size in sizes if len(sizes) > 1]
    for train, train_sets, test_sets in trainings:
        fit = calibrate_with_floor(train_sets)
        data, groups = step_groups(test_sets)
        for pick in ("ml", "held"):
            c = fit[pick]
            if c is None:
                lines.append(f"| {train} | {pick} | — | — | — | — | none meets the targets | | | |")
                continue
            for (label, _), (c68, c95, c3) in zip(groups, floored_scores(data, groups, c["lam"], c["floor_um"], c["dof"])):
                rows.append(dict(calibrated_on=train, family=f"student-t + floor ({pick})", lam=c["lam"],
                                 floor_um=c["floor_um"], dof=c["dof"], loglik=c["loglik"], scored_on=label, step=label,
                                 fits=int(sum(m.sum() for lab, m in groups if lab == label)),
                                 inside_68=c68, inside_95=c95, within_3_sigma_or_flagged=c3))
                lines.append(f"| {train} | {pick} | {c['lam']:.2f} | {c['floor_um']:.4f} | {c['dof']:g} | {c['loglik']:.0f} | "
                             f"{label} | {c68:.0%} | {c95:.0%} | {c3:.0%} |")
    return lines


def _loglik(z: np.ndarray, lam: float, nu: float | None) -> float:
    from scipy import stats

    if nu is None:
        return float(np.sum(stats.norm.logpdf(z, scale=lam)))
    return float(np.sum(stats.t.logpdf(z, df=nu, scale=lam * math.sqrt((nu - 2) / nu))))


if __name__ == "__main__":
    main()
