"""Calibrate the fit's model-error terms on the independent camera generator's fits
(``inverse_camera.csv``, fitted at κ = λ = 1 with no floor; never on camera-photos-v1,
which is only measured): the coverage of the 68% / 95% intervals, pooled over every coefficient of
every fit, and the share of fits with every coefficient within 3σ, when each coefficient's variance
σ²_total (the fit's, noise + discrepancy at κ = 1) becomes

* κ: ``σ²_total + (κ² − 1) σ²_disc`` (``FitSettings.discrepancy_scale``),
* λ: ``λ² σ²_total`` (``uncertainty_scale``),
* floor f: ``σ²_total + f²`` (``uncertainty_floor_um``).

    .venv/bin/python experiments/discrepancy_calibration.py [CSV ...]

Output: experiments/results/discrepancy_calibration.md.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import RESULTS  # noqa: E402

KAPPAS = (0.0, 1.0, 2.0, 4.0, 6.0, 8.0)
LAMBDAS = (1.0, 1.5, 2.0, 2.25, 2.5, 3.0)
FLOORS_UM = (0.0, 0.005, 0.01, 0.015, 0.02)


def load(paths) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    err, sig, disc, steps = [], [], [], []
    for path in paths:
        for r in csv.DictReader(Path(path).open()):
            js = sorted(int(k[5:]) for k in r if k.startswith("err_c"))
            if not js or f"disc_c{js[0]}" not in r:
                continue
            err.append([float(r[f"err_c{j}"]) for j in js])
            sig.append([float(r[f"sigma_c{j}"]) for j in js])
            disc.append([float(r[f"disc_c{j}"]) for j in js])
            steps.append(r.get("step", r.get("id", "")))
    return np.array(err), np.array(sig), np.array(disc), steps


def coverage(err, sig, disc, kappa=1.0, lam=1.0, floor=0.0):
    s = lam * np.sqrt(np.clip(sig**2 + (kappa**2 - 1.0) * disc**2, 1e-30, None))
    z = np.abs(err) / np.sqrt(s**2 + floor**2)
    return float(np.mean(z <= 1.0)), float(np.mean(z <= 1.96)), float(np.mean(np.all(z <= 3.0, axis=1)))


def main() -> None:
    paths = sys.argv[1:] or [RESULTS / "inverse_camera.csv"]
    err, sig, disc, steps = load(paths)
    lines = [f"Fits: {len(err)} ({', '.join(Path(p).name for p in paths)})", "",
             "| term | value | inside 68% | inside 95% | every coefficient within 3σ |", "|---|---|---|---|---|"]
    for name, values, key in (("κ", KAPPAS, "kappa"), ("λ", LAMBDAS, "lam"), ("floor (µm)", FLOORS_UM, "floor")):
        for v in values:
            c68, c95, all3 = coverage(err, sig, disc, **{key: v})
            lines.append(f"| {name} | {v:g} | {c68:.0%} | {c95:.0%} | {all3:.0%} |")
    (RESULTS / "discrepancy_calibration.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
