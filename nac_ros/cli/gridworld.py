"""``nac-gridworld``: the toy-Minecraft experiment (paper sec. 5.4).

Tabular NAC and DQfD learn from demonstrations of the long path, then finetune in the grid; the
greedy path after each phase is printed as a table over seeds, and written with a PNG chart, the
per-run configs and logs under ``--out``. Expected (paper): both follow the long path from the demos;
after finetuning NAC takes the short path and DQfD keeps the long one (docs/LEARNING.md explains the
grid world's alpha, gamma, reward and time limit). The experiment itself is
nac_ros/experiments/gridworld.py.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from nac_ros.experiments.gridworld import run_experiment, write_results
from sim import gridworld as G


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nac-gridworld", description=__doc__.splitlines()[0])
    p.add_argument("--map", type=Path, default=None, help="map text file (default: sim/maps/minecraft.txt)")
    p.add_argument("--seeds", type=int, default=5, help="number of seeds (0..N-1)")
    p.add_argument("--out", type=Path, default=Path("runs/gridworld"), help="results directory")
    p.add_argument("--online-steps", type=int, default=None, help="finetuning env steps per run")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="parallel processes")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.jobs < 1:
        p.error(f"--jobs must be >= 1, got {args.jobs}")
    try:
        grid = G.load_map(args.map) if args.map is not None else G.default_map()
    except ValueError as e:
        p.error(str(e))
    overrides = {} if args.online_steps is None else {"online_steps": args.online_steps}
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = run_experiment(grid, list(range(args.seeds)), args.out, jobs=args.jobs, **overrides)
    table = write_results(grid, results, args.out, overrides)
    print(grid.text)
    print()
    print(table)
    print(f"\nwrote {args.out}/results.txt, results.json, gridworld.png and per-run config.json/metrics.csv "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
