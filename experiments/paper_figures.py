"""The paper's figures: runs every ``configs/paper/*.yaml`` (into ``runs/paper/``, git-ignored) and
copies each figure's contact sheet to ``experiments/results/paper/<name>.png``.

Each config is one figure: the same scene through several eyes (or focus settings), one image
each and a contact sheet. Run: ``python experiments/paper_figures.py``.
"""

from __future__ import annotations

import pathlib
import shutil
import time

from vrr_jax.config import load_config
from vrr_jax.runner import run_config

from common import RESULTS

CONFIGS = sorted((pathlib.Path(__file__).resolve().parents[1] / "configs" / "paper").glob("*.yaml"))


def main():
    out = RESULTS / "paper"
    out.mkdir(parents=True, exist_ok=True)
    runs = pathlib.Path(__file__).resolve().parents[1] / "runs" / "paper"
    for path in CONFIGS:
        t0 = time.perf_counter()
        cfg = load_config(path, [f"output_dir={runs}"])
        root = run_config(cfg, overwrite=True)
        shutil.copy(root / "contact_sheet.png", out / f"{cfg.name}.png")
        print(f"{path.name}: {time.perf_counter() - t0:.1f} s -> {root}")


if __name__ == "__main__":
    main()
