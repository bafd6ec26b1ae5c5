"""How long each command takes to refuse a mistyped path, run as a user runs it (the console script).

Target (issue 29): under 2 s, one line, no PyBullet banner. Prints one row per command: the median and
the worst of ``--repeats`` runs, and the lines it printed.

    python bench/bench_cli_refusal.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
COMMANDS = {
    "nac-train": ["--bag", "bags/mistyped", "--obs", "state", "--out", "runs/never"],
    "nac-inspect": ["--bag", "bags/mistyped"],
    "nac-loop drive": ["--checkpoint", "runs/mistyped/policy.pt"],
    "nac-export": ["--checkpoint", "runs/mistyped/policy.pt"],
    "nac-bag reindex": ["bags/mistyped"],
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    print("| command | median s | worst s | lines | first line |\n|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as cwd:
        for command, argv in COMMANDS.items():
            exe, *sub = command.split()
            times, out = [], ""
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                proc = subprocess.run([str(BIN / exe), *sub, *argv], cwd=cwd, capture_output=True, text=True)
                times.append(time.perf_counter() - t0)
                out = (proc.stdout + proc.stderr).strip()
            lines = out.splitlines()
            print(f"| {command} | {statistics.median(times):.2f} | {max(times):.2f} | {len(lines)} | "
                  f"{lines[0] if lines else ''} |")


if __name__ == "__main__":
    main()
