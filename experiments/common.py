"""Helpers shared by the experiment scripts: results folder, machine description, timing, tables."""

from __future__ import annotations

import csv
import os
import platform
import time
from pathlib import Path

import jax

# Scripts write into experiments/out/ (untracked) unless asked to refresh the committed results that
# BENCHMARKS.md cites: VRR_REFRESH_RESULTS=1 .venv/bin/python experiments/<script>.py
COMMITTED_RESULTS = Path(__file__).resolve().parent / "results"
RESULTS = COMMITTED_RESULTS if os.environ.get("VRR_REFRESH_RESULTS") == "1" else Path(__file__).resolve().parent / "out"
RESULTS.mkdir(exist_ok=True)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, JAX {jax.__version__} on {jax.devices()[0].platform}"


def best_time(fn, *, repeats: int = 5) -> float:
    """Best wall time (s) of ``fn()`` over ``repeats`` calls, after one warm-up call (compilation)."""
    jax.block_until_ready(fn())
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def best_times_interleaved(fns: list, *, rounds: int = 7) -> list[float]:
    """Best wall time (s) of each of ``fns`` over ``rounds`` round-robin passes (one call of each per
    pass, after a warm-up call of each): a slow spell of the machine then costs every candidate alike,
    not the few that happened to run in it."""
    for fn in fns:
        jax.block_until_ready(fn())
    best = [float("inf")] * len(fns)
    for _ in range(rounds):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            jax.block_until_ready(fn())
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def write_csv(path: Path, rows: list[dict]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


def markdown_table(rows: list[dict], fmt: dict[str, str] | None = None) -> str:
    fmt = fmt or {}
    keys = list(rows[0])
    out = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        out.append("| " + " | ".join(format(r[k], fmt.get(k, "")) if not isinstance(r[k], str) else r[k]
                                     for k in keys) + " |")
    return "\n".join(out)


def save_chart_and_table(fig, rows: list[dict], name: str, fmt: dict[str, str] | None = None, *,
                         title: str | None = None) -> str:
    """``results/<name>.png`` (titled with the machine) and ``results/<name>.md``; prints and returns the table."""
    fig.suptitle(title or machine(), fontsize=8)
    fig.savefig(RESULTS / f"{name}.png", dpi=110)
    table = markdown_table(rows, fmt)
    (RESULTS / f"{name}.md").write_text(f"Machine: {machine()}\n\n{table}\n")
    print(table)
    return table
