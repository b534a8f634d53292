"""Reliability table: the fuzzed public entry points (tests/test_fuzz.py's strategies, a larger
budget) and the hand-written bad-input cases of tests/test_reliability.py, each call classified as
ok (finite result), clear error, crash or silent wrong result; and the fault-injection cases of
tests/test_data_races.py and tests/test_data_safety.py (real SIGKILLs, two racing processes, a full
and a read-only tmpfs, fake markers, damaged fit files), each ok or a defect.

    .venv/bin/python experiments/reliability.py [--examples 300]

Output: experiments/results/reliability.{json,md}.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from common import RESULTS, machine  # noqa: E402


def fuzz(examples: int) -> dict:
    from hypothesis import HealthCheck, given, settings

    import test_fuzz

    table = {}
    for name, strategy in test_fuzz.ENTRY_POINTS.items():
        counts, samples = collections.Counter(), {}

        @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(strategy)
        def run(call):
            outcome, detail = test_fuzz.classify(call)
            counts[outcome] += 1
            if outcome != "ok":
                samples.setdefault(outcome, collections.Counter())[detail[:90]] += 1

        run()
        table[name] = {"counts": dict(counts), "top_messages": {k: v.most_common(3) for k, v in samples.items()}}
        print(name, dict(counts), flush=True)
    return table


def cli_cases() -> dict:
    """The hand-written CLI cases: each must exit 2 with one line (tests/test_reliability.py)."""
    import contextlib
    import io as stdio
    import tempfile

    import test_reliability as tr

    counts = collections.Counter()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        files = tr.make_bad_inputs(d)
        for _, args, says in tr.CLI_CASES:
            err = stdio.StringIO()
            try:
                with contextlib.redirect_stderr(err):
                    code = tr.main([a.format(d=files) for a in args])
            except SystemExit as stop:
                code = stop.code
            except Exception:  # noqa: BLE001
                code = None
            lines = err.getvalue().strip().splitlines()
            ok = code == 2 and len(lines) == 1 and says in lines[0]
            counts["clear error" if ok else ("crash" if code is None else "unclear")] += 1
    return {"counts": dict(counts)}


def fault_cases() -> dict:
    """The data-safety and fault-injection tests, run by pytest: a pass is a case handled, a failure a
    defect (its test id listed)."""
    import pytest

    class Tally:
        def __init__(self):
            self.counts, self.defects = collections.Counter(), []

        def pytest_runtest_logreport(self, report):
            if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
                outcome = {"passed": "ok", "failed": "defect"}.get(report.outcome, report.outcome)
                self.counts[outcome] += 1
                if outcome == "defect":
                    self.defects.append(report.nodeid)

    tally = Tally()
    tests = HERE.parent / "tests"
    pytest.main(["-q", "-p", "no:cacheprovider", str(tests / "test_data_races.py"), str(tests / "test_data_safety.py")],
                plugins=[tally])
    return {"counts": dict(tally.counts), "defects": tally.defects}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--examples", type=int, default=300)
    args = p.parse_args()
    table = fuzz(args.examples)
    table["CLI bad-input cases"] = cli_cases()
    faults = fault_cases()
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "reliability.json").write_text(json.dumps(table, indent=2))
    lines = [f"Machine: {machine()}", "", f"hypothesis, {args.examples} examples per entry point (derandomized)", "",
             "| entry point | calls | finite result | clear error | crash | silent wrong |", "|---|---|---|---|---|---|"]
    for name, row in table.items():
        c = row["counts"]
        total = sum(c.values())
        lines.append(f"| {name} | {total} | {c.get('ok', 0)} | {c.get('clear error', 0)} | {c.get('crash', 0)} | "
                     f"{c.get('silent wrong', 0) + c.get('unclear', 0)} |")
    c = faults["counts"]
    lines += ["", "Fault injection and data safety (tests/test_data_races.py, tests/test_data_safety.py)", "",
              "| cases | ok | defects | skipped |", "|---|---|---|---|",
              f"| {sum(c.values())} | {c.get('ok', 0)} | {c.get('defect', 0)} | {c.get('skipped', 0)} |"]
    lines += [f"- defect: {d}" for d in faults["defects"]]
    table["fault injection"] = faults
    (RESULTS / "reliability.json").write_text(json.dumps(table, indent=2))
    (RESULTS / "reliability.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
