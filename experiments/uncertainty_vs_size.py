"""Does the model error average down with the photo's pixel count? The independent camera generator's
fits (``inverse_camera.py``, fitted at λ = ``uncertainty_scale`` = 1) at two photo sizes, the same eyes
(Indiana right eyes 10–39), scenes and ladder: per size and step, the median RMS error, the median
reported σ at λ = 1 (noise + model-discrepancy spread), the coverage of the defaults' intervals (λ and the
Student-t's ν: ``discrepancy_calibration.py``), and the Gaussian λ that would make the pooled 68% and 95% intervals hold exactly (the 68th percentile of
|error|/σ, and the 95th over 1.96). If the error did not shrink with N while σ ∝ 1/√N, the needed λ
would grow as √N (×1.33 from 96² to 128²). A measurement on the generator, never on camera-photos-v1.

    .venv/bin/python experiments/uncertainty_vs_size.py [SIZE=CSV ...]

Default: 96=results/inverse_camera.csv 128=results/inverse_camera_128.csv.
Output: experiments/results/uncertainty_vs_size.{csv,md,png}.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import COMMITTED_RESULTS, RESULTS, save_chart_and_table, write_csv  # noqa: E402
from discrepancy_calibration import load, scored  # noqa: E402

from vrr_jax.settings import FitSettings  # noqa: E402

DEFAULT_LAMBDA, DEFAULT_DOF, _ = FitSettings().error_model()  # the fit's default λ and ν (sharp image at the photo's pitch; no floor)


def summary(size: int, data: dict) -> list[dict]:
    """Per step of one size's fits (:func:`discrepancy_calibration.load`): error, σ, the defaults' coverage
    (:func:`discrepancy_calibration.scored`) and the Gaussian λ each interval would need."""
    out = []
    for r in scored(data, DEFAULT_LAMBDA, DEFAULT_DOF)[:-1]:  # [:-1]: not the pooled row
        m = np.array([st == r["step"] for st in data["steps"]])
        err, sig = data["err"][m], data["sig"][m]
        z = np.abs(err / sig)
        out.append(dict(size_px=size, step=r["step"], eyes=r["fits"],
                        rms_error_um=float(np.median(np.sqrt(np.mean(err**2, axis=1)))),
                        sigma_at_lambda1_um=float(np.median(sig)),
                        inside_68_at_default=r["inside_68"], inside_95_at_default=r["inside_95"],
                        within_3_sigma_or_flagged_at_default=r["within_3_sigma_or_flagged"],
                        lambda_for_68=float(np.quantile(z, 0.68)), lambda_for_95=float(np.quantile(z, 0.95) / 1.96)))
    return out


def main() -> None:
    args = sys.argv[1:] or [f"96={COMMITTED_RESULTS / 'inverse_camera.csv'}",
                            f"128={COMMITTED_RESULTS / 'inverse_camera_128.csv'}"]
    table = []
    for arg in args:
        size, path = arg.split("=", 1)
        table += summary(int(size), load(path))
    write_csv(RESULTS / "uncertainty_vs_size.csv", table)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4), constrained_layout=True)
    sizes = sorted({r["size_px"] for r in table})
    for step in dict.fromkeys(r["step"] for r in table):
        sel = sorted((r for r in table if r["step"] == step), key=lambda r: r["size_px"])
        n = [r["size_px"] for r in sel]
        (line,) = axes[0].plot(n, [r["rms_error_um"] for r in sel], "o-", label=f"{step}: error")
        colour = line.get_color()
        axes[0].plot(n, [r["sigma_at_lambda1_um"] for r in sel], "s--", color=colour, label=f"{step}: σ (λ = 1)")
        axes[1].plot(n, [r["lambda_for_95"] for r in sel], "o-", color=colour, label=step)
        axes[2].plot(n, [r["inside_95_at_default"] for r in sel], "o-", color=colour, label=step)
    ref = sizes[0]
    lam0 = np.median([r["lambda_for_95"] for r in table if r["size_px"] == ref])
    axes[1].plot(sizes, [lam0 * s / ref for s in sizes], "k:", label="∝ √N (error does not average down)")
    axes[1].axhline(DEFAULT_LAMBDA, color="gray", lw=0.8)
    axes[2].axhspan(0.91, 0.99, color="0.9")
    for ax, label in zip(axes, ("µm (median)", "λ that 95% coverage needs", f"inside 95% at λ = {DEFAULT_LAMBDA:g}")):
        ax.set_xlabel("photo side (px)")
        ax.set_ylabel(label)
        ax.set_xticks(sizes)
        ax.legend(fontsize=6)
    shown = [{"photo": f"{r['size_px']}²", "step": r["step"], "eyes": r["eyes"],
              "RMS error (µm, median)": f"{r['rms_error_um']:.4f}",
              "σ at λ = 1 (µm, median)": f"{r['sigma_at_lambda1_um']:.4f}",
              f"inside 68% / 95% at λ = {DEFAULT_LAMBDA:g}, ν = {DEFAULT_DOF:g}": f"{r['inside_68_at_default']:.0%} / {r['inside_95_at_default']:.0%}",
              f"within 3σ or flagged at λ = {DEFAULT_LAMBDA:g}, ν = {DEFAULT_DOF:g}": f"{r['within_3_sigma_or_flagged_at_default']:.0%}",
              "λ for 68%": f"{r['lambda_for_68']:.2f}", "λ for 95%": f"{r['lambda_for_95']:.2f}"} for r in table]
    save_chart_and_table(fig, shown, "uncertainty_vs_size")


if __name__ == "__main__":
    main()
