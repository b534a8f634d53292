"""Strehl ratio and MTF of the preset eyes: vrr_jax.metrics (pupil_metrics, what image_quality
reports) against the independent reference of tests/test_metric_sampling.py (a 4×-padded FFT of a
512² pupil, its highest samples refined by a brute-force sum; the MTF by the autocorrelation
integral evaluated directly in 36 directions), with the seconds each takes.

    .venv/bin/python experiments/metric_accuracy.py

Output: metric_accuracy.{csv,md} in experiments/out/ (experiments/results/ with VRR_REFRESH_RESULTS=1).
"""

from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from common import RESULTS, machine  # noqa: E402

import numpy as np  # noqa: E402

import vrr_jax as vrr  # noqa: E402
from vrr_jax.eye import PRESETS  # noqa: E402
from vrr_jax.metrics import pupil_metrics  # noqa: E402
from test_metric_sampling import reference_mtf, reference_strehl  # noqa: E402


def main() -> None:
    rows = []
    for name in sorted(PRESETS):
        eye = vrr.preset(name)
        pupil_metrics(eye)  # warm
        t0 = time.perf_counter()
        pm = pupil_metrics(eye)
        seconds = time.perf_counter() - t0
        s_ref = reference_strehl(eye)
        m_ref = reference_mtf(eye, pm.at_cpd)
        rows.append({"eye": name, "strehl": f"{pm.strehl:.5g}", "strehl_reference": f"{s_ref:.5g}",
                     "strehl_rel_error": f"{pm.strehl / s_ref - 1:+.4f}",
                     "mtf_max_abs_error": f"{np.max(np.abs(np.array(pm.mtf_at) - m_ref)):.4f}",
                     "mtf_5_10_20_30": " / ".join(f"{v:.3f}" for v in pm.mtf_at),
                     "pupil_samples": pm.pupil_samples, "seconds": f"{seconds:.2f}"})
        print(rows[-1], flush=True)
    with open(RESULTS / "metric_accuracy.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [f"Machine: {machine()}", "", "| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    lines += ["| " + " | ".join(str(v) for v in r.values()) + " |" for r in rows]
    (RESULTS / "metric_accuracy.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
