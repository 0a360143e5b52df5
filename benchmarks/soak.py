"""Run the soak test (tests/soak/test_soak.py) and print its peak-memory table as Markdown.

    .venv/bin/python benchmarks/soak.py                  # runs the test (about a minute)
    .venv/bin/python benchmarks/soak.py --report F.json  # only prints a saved report

The test samples VmHWM (peak resident set) of every process of the run from /proc every
0.5 s, for the first part (until agent_1 is SIGKILLed at about iteration 20) and the resumed
part, while an injector forges messages with agent_1's credentials.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.soak.memory import format_table  # noqa: E402 - after the path is set


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--report", type=Path, default=None, help="a saved peak_memory.json")
    args = p.parse_args()
    report = args.report
    if report is None:
        report = Path(tempfile.mkdtemp(prefix="soak-")) / "peak_memory.json"
        cmd = [sys.executable, "-m", "pytest", "-m", "slow", "tests/soak", "-q"]
        done = subprocess.run(cmd, cwd=ROOT, env=dict(os.environ, SOAK_REPORT=str(report)))
        if done.returncode != 0:
            print(f"soak test failed (exit {done.returncode})", file=sys.stderr)
            return done.returncode
    summary = json.loads(report.read_text())
    first, resumed = summary["forger"]["first"], summary["forger"]["resumed"]
    print(f"run {summary['run_s']:.0f} s, resumed at iteration {summary['resumed_at']}; "
          f"forger rounds {first['rounds']} + {resumed['rounds']}; receivers' drops "
          f"{summary['drops_first']} then {summary['drops_resumed']}\n")  # fmt: skip
    print(format_table(summary["peak_memory"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
