"""Peak memory of `vrr render` on a 3840×2160 frame spanning 24 layers (the reliability issue's case).

Writes a 4K RGB + depth EXR (a photo texture over a left-to-right depth ramp from 0.4 to 6 m,
so the layer plan is capped at max_layers = 24), then runs the `vrr render` command in a fresh
process for each layer-chunk setting and records its peak resident set size (getrusage of the
child) and wall time. `default` is the chunk chosen from the frame size
(`vrr_jax.render.default_layer_chunk`). Output: experiments/results/memory.{csv,md}.

    .venv/bin/python experiments/bench_memory.py [--chunks default,4,24]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, machine, write_csv  # noqa: E402


def make_scene(path: Path, shape=(2160, 3840)) -> None:
    import skimage.data
    import skimage.transform

    from vrr_jax import io

    h, w = shape
    photo = skimage.transform.resize(skimage.data.astronaut() / 255.0, (h, w), order=1, anti_aliasing=False)
    image = io.srgb_to_linear(photo)
    depth = np.broadcast_to(1.0 / np.linspace(1 / 0.4, 1 / 6.0, w), (h, w)).copy()
    io.write_exr(path, image, depth)


_MEASURE = ("import resource, subprocess, sys\n"
            "rc = subprocess.run(sys.argv[1:]).returncode\n"
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, rc)")


def run(exr: Path, out: Path, chunk: str) -> dict:
    """One `vrr render` in a fresh measuring parent (getrusage of children is a running maximum)."""
    cmd = [sys.executable, "-m", "vrr_jax.cli", "render", "--image", str(exr), "--eye", "lasik-post",
           "--fov-deg", "64", "--focus-m", "1.0", "--n-rays", "200000", "-o", str(out)]
    if chunk != "default":
        cmd += ["--layer-chunk", chunk]
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _MEASURE, *cmd], capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    peak_kb, rc = (int(v) for v in proc.stdout.strip().splitlines()[-1].split())
    if rc != 0:
        raise RuntimeError(proc.stderr[-2000:])
    said = [line for line in proc.stdout.splitlines() if line.startswith("wrote")]
    return {"layer_chunk": chunk, "peak_rss_GB": peak_kb / 1e6, "seconds": seconds,
            "vrr_render_says": said[-1] if said else ""}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--chunks", default="default", help="comma-separated: default or integers (one process each)")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        exr = Path(tmp) / "scene_4k.exr"
        make_scene(exr)
        for chunk in args.chunks.split(","):
            rows.append(run(exr, Path(tmp) / f"out_{chunk}.exr", chunk))
            print(rows[-1], flush=True)
    path = RESULTS / "memory.csv"
    write_csv(path, rows)
    lines = [f"Machine: {machine()}", "", "3840×2160 RGB + depth, 24 layers, `vrr render` (histogram, 2·10⁵ rays)", "",
             "| layer chunk | peak RSS (GB) | wall (s) |", "|---|---|---|"]
    lines += [f"| {r['layer_chunk']} | {r['peak_rss_GB']:.2f} | {r['seconds']:.1f} |" for r in rows]
    (RESULTS / "memory.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
