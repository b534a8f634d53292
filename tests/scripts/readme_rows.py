"""Run the README's command table as written, top to bottom, in one empty folder.

Each row writes what a later row reads (``vrr scene`` → ``in.exr``, ``vrr fit-slopes`` → ``eye.json``,
``vrr render`` → ``out.png``, ``vrr fit-image`` → ``fit.json`` …). ``rows()`` gives the commands
(optional ``[...]`` parts dropped); the test suite runs the quick ones in-process
(tests/test_cli.py), and this script runs them all, each as a subprocess from the repository's
``.venv``, and prints a table of exit codes and seconds:

    .venv/bin/python tests/scripts/readme_rows.py [--only demo,scene,...] [--workdir DIR]

Rows run verbatim — nothing rewritten — with the repository's ``.venv/bin`` first on the ``PATH``:
in the empty folder, or from the repository root where the row says "from the repository root".
Exit code 0 when every row exits 0, or 3 where its row documents "exits 3" (a fit the tool flags as
untrustworthy, as the table says it will be).
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def commands(readme: Path = ROOT / "README.md") -> list[str]:
    """The README table's commands, in order, as written (optional ``[...]`` parts included)."""
    lines = [line for line in readme.read_text().splitlines() if line.startswith("| `")]
    return [re.match(r"\| `([^`]+)`", line).group(1).replace("\\|", "|") for line in lines]


def rows(readme: Path = ROOT / "README.md") -> list[str]:
    """The README table's commands, in order, without their optional ``[...]`` parts."""
    return [re.sub(r"\s*\[[^\]]*\]", "", c).replace(" ...", "") for c in commands(readme)]


def descriptions(readme: Path = ROOT / "README.md") -> list[str]:
    """Each row's description (the second cell)."""
    lines = [line for line in readme.read_text().splitlines() if line.startswith("| `")]
    return [line.split("` |", 1)[-1] if "` |" in line else line.split(") |", 1)[-1] for line in lines]


def expected_codes(description: str) -> set[int]:
    """0, and 3 where the row says it exits 3."""
    return {0, 3} if "exits 3" in description else {0}


def cwd_for(description: str, work: Path) -> Path:
    """The repository root for rows that say so, else the empty folder."""
    return ROOT if "from the repository root" in description else work


def subcommand(command: str) -> str:
    words = shlex.split(command)
    return words[1] if words[0] == "vrr" else Path(words[1]).stem


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="comma-separated subcommands to run (default: every row)")
    ap.add_argument("--workdir", type=Path, help="folder to run in (default: a new temporary one)")
    args = ap.parse_args(argv)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="vrr-readme-"))
    work.mkdir(parents=True, exist_ok=True)
    only = set(args.only.split(",")) if args.only else None
    failed = 0
    env = dict(os.environ, PATH=f"{ROOT / '.venv' / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}")
    print(f"| row | exit | seconds |  (in {work})\n|---|---|---|")
    for command, description in zip(rows(), descriptions()):
        if only is not None and subcommand(command) not in only:
            continue
        t0 = time.perf_counter()
        code = subprocess.run(command, shell=True, cwd=cwd_for(description, work), env=env, capture_output=True,
                              text=True).returncode
        ok = code in expected_codes(description)
        failed += not ok
        note = " (flagged untrustworthy, as documented)" if code == 3 and ok else "" if ok else " FAILED"
        print(f"| `{command}` | {code}{note} | {time.perf_counter() - t0:.1f} |", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
