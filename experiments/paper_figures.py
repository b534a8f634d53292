"""The paper's figures: runs every ``configs/paper/*.yaml`` into ``experiments/results/paper/``.

Each config is one figure: the same scene through several eyes (or focus settings), one image
each and a contact sheet (``<name>/contact_sheet.png``). Run: ``python experiments/paper_figures.py``.
"""

from __future__ import annotations

import pathlib
import shutil
import time

from vrr_jax.config import load_config, run_config

from common import RESULTS

CONFIGS = sorted((pathlib.Path(__file__).resolve().parents[1] / "configs" / "paper").glob("*.yaml"))


def main():
    out = RESULTS / "paper"
    for path in CONFIGS:
        t0 = time.perf_counter()
        cfg = load_config(path, [f"output_dir={out}"])
        root = run_config(cfg, overwrite=True)
        for png in root.glob("*/image.exr"):
            png.unlink()  # keep the repository light: PNGs and the contact sheet only
        shutil.copy(root / "contact_sheet.png", out / f"{cfg.name}.png")
        print(f"{path.name}: {time.perf_counter() - t0:.1f} s -> {root}")


if __name__ == "__main__":
    main()
