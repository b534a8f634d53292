"""Fits of ``../shared/data/camera-photos-v1`` (24 photos made without any vrr_jax code; README
there): error, error in units of the reported σ, and interval coverage. A benchmark: measured on,
never tuned to.

    .venv/bin/python experiments/camera_photos_v1.py [--data PATH] [--limit N] [--tag NAME] [-- fit keywords]

Each photo is fitted as its README says: the wider sharp scene given, fov 10°, the photo's focus,
6 mm pupil, n_max = 4, defaults otherwise (``--set key=value`` changes a FitSettings field).
Output: experiments/results/camera_photos_v1[_TAG].{csv,md}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import RESULTS, machine, write_csv  # noqa: E402

from vrr_jax.inverse import ImageFitter  # noqa: E402

DATA = HERE.parents[1] / "shared" / "data" / "camera-photos-v1"
N_MAX = 4


def inside(fit, truth: np.ndarray, level: float) -> float:
    """Share of c_3 … c_{J-1} whose truth lies inside the fit's central ``level`` interval
    (:meth:`ImageFit.interval`: Student-t or Gaussian, as the fit reports)."""
    lo, hi = fit.interval(level).T
    t = truth[3:fit.zernike_um.size]
    return float(np.mean((t >= lo) & (t <= hi)))


def score(fit, truth: np.ndarray) -> dict:
    """Error of c_3 … c_14 against the truth, in µm and in units of the reported σ; coverage of the
    fit's own 68% / 95% intervals."""
    n = fit.zernike_um.size
    err = fit.zernike_um[3:] - truth[3:n]
    z = err / np.maximum(fit.standard_error_um, 1e-12)
    alts = [a.zernike_um[3:] - truth[3:n] for a in fit.alternatives]
    disc = (np.zeros(n - 3) if fit.discrepancy_covariance is None
            else np.sqrt(np.clip(np.diag(fit.discrepancy_covariance)[:n - 3], 0, None)))
    per = {**{f"err_c{j}": float(e) for j, e in enumerate(err, start=3)},
           **{f"sigma_c{j}": float(v) for j, v in enumerate(fit.standard_error_um, start=3)},
           **{f"disc_c{j}": float(v) for j, v in enumerate(disc, start=3)}}
    return dict(rms_error_um=float(np.sqrt(np.mean(err**2))), worst_error_um=float(np.abs(err).max()),
                max_abs_z=float(np.abs(z).max()), inside_68=inside(fit, truth, 0.68), inside_95=inside(fit, truth, 0.95),
                within_3_sigma=bool(np.all(np.abs(z) <= 3)),
                misfit=bool(fit.misfit), ambiguous=bool(fit.ambiguous), reduced_chi2=float(fit.reduced_chi2),
                best_alternative_rms_um=float(min((np.sqrt(np.mean(a**2)) for a in alts), default=np.nan)),
                median_sigma_um=float(np.median(fit.standard_error_um)), **per,
                orders_score=float(fit.unmodelled_orders_score), orders_p_value=float(fit.unmodelled_orders_p_value))


def summary_lines(rows: list[dict], label: str) -> list[str]:
    def line(sel, name):
        med = lambda k: float(np.median([r[k] for r in sel]))  # noqa: E731
        ok = np.mean([r["within_3_sigma"] or r["misfit"] for r in sel])
        return (f"| {label} | {name} | {len(sel)} | {med('rms_error_um'):.4f} | {max(r['rms_error_um'] for r in sel):.4f} | "
                f"{med('max_abs_z'):.1f} | {ok:.0%} | {np.mean([r['inside_68'] for r in sel]):.0%} | "
                f"{np.mean([r['inside_95'] for r in sel]):.0%} | {np.mean([r['misfit'] for r in sel]):.0%} | "
                f"{np.mean([r['ambiguous'] for r in sel]):.0%} | {med('seconds'):.1f} |")
    out = []
    for cam in sorted({r["camera_sigma_px"] for r in rows}):
        out.append(line([r for r in rows if r["camera_sigma_px"] == cam], f"camera σ {cam:g} px"))
    out.append(line(rows, "all"))
    return out


HEADER = ["| photos | subset | n | RMS error (µm, median) | RMS error (µm, worst) | max abs z (median) | "
          "within 3σ or misfit | inside 68% | inside 95% | misfit | ambiguous | fit (s, median) |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DATA)
    p.add_argument("--limit", type=int, default=0, help="fit only the first N photos")
    p.add_argument("--tag", default="", help="suffix of the output files")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a FitSettings field")
    args = p.parse_args()
    index = json.loads((args.data / "index.json").read_text())
    changes = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        changes[k] = json.loads(v) if v[:1] in "0123456789-[{tfn\"" else v
    fitters, rows = {}, []
    photos = index["photos"][: args.limit or None]
    for photo in photos:
        key = (photo["scene"], photo["focus_m"])
        if key not in fitters:
            with np.load(args.data / "scenes" / f"{photo['scene']}.npz") as z:
                sharp, depth = z["sharp_wide"], z["depth_wide_m"]
            fitters[key] = ImageFitter(sharp, depth, fov_deg=index["fov_wide_deg"], focus_m=photo["focus_m"],
                                       pupil_diameter_mm=index["pupil_diameter_mm"], n_max=N_MAX,
                                       key=jax.random.key(0), observed_shape=tuple(index["photo_shape"]), **changes)
        with np.load(args.data / "photos" / f"{photo['id']}.npz") as z:
            observed = z["observed"]
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = fitters[key].fit(observed)
        row = dict(id=photo["id"], scene=photo["scene"], camera_sigma_px=photo["camera_sigma_px"],
                   **score(fit, np.asarray(photo["zernike_um"])), seconds=time.perf_counter() - t0)
        camera = getattr(fit, "camera_blur_px", None)
        if camera is not None:
            row["camera_blur_px"] = float(camera)
        rows.append(row)
        print(row, flush=True)
    tag = f"_{args.tag}" if args.tag else ""
    write_csv(RESULTS / f"camera_photos_v1{tag}.csv", rows)
    lines = [f"Machine: {machine()}; settings changed: {changes or 'none'}", "", *HEADER,
             *summary_lines(rows, "camera-photos-v1")]
    (RESULTS / f"camera_photos_v1{tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
