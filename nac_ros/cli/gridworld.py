"""``nac-gridworld``: the toy-Minecraft experiment (paper sec. 5.4).

Tabular NAC and DQfD learn from demonstrations of the long path, then finetune in the grid; the
greedy path after each phase is printed as a table over seeds, and written with a PNG chart, the
per-run configs and logs under ``--out``. Expected (paper): both follow the long path from the demos;
after finetuning NAC takes the short path and DQfD keeps the long one (docs/LEARNING.md explains the
grid world's alpha, gamma, reward and time limit). The experiment itself is
nac_ros/experiments/gridworld.py.

  nac-gridworld                                  the default map (sim/maps/minecraft.txt)
  nac-gridworld --map A.txt [B.txt ...]          one map, or several (then counted as below)
  nac-gridworld --generate 20 --seed 0           20 generated maps (written to OUT/maps/): the fraction
                                                 of (map, seed) runs where NAC / DQfD switch to the short
                                                 route, with 95 % Wilson intervals
  nac-gridworld --generate 5 --seed 7 --maps-only   only write the maps
  nac-gridworld --phase-diagram --default-map --map sim/maps/gen1000_000.txt sim/maps/gen1000_005.txt --seeds 1
                                                 gamma x alpha (x the rule's) x fine-tuning steps on those maps
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from nac_ros.experiments import gridworld as X
from sim import gridworld as G


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nac-gridworld", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__[__doc__.index("  nac-gridworld "):])
    p.add_argument("--map", type=Path, nargs="+", default=None,
                   help="map text file(s) (default: sim/maps/minecraft.txt)")
    p.add_argument("--generate", type=int, default=None, metavar="N",
                   help="generate N maps (sim/gridworld.py generate_maps) and run on them")
    p.add_argument("--seed", type=int, default=0, help="generator seed for --generate (map i: default_rng([seed, i]))")
    p.add_argument("--maps-only", action="store_true", help="with --generate: write the maps and stop")
    p.add_argument("--default-map", action="store_true",
                   help="also run the default map (with --map / --generate; always in a phase diagram without them)")
    p.add_argument("--seeds", type=int, default=5, help="number of seeds (0..N-1)")
    p.add_argument("--out", type=Path, default=Path("runs/gridworld"), help="results directory")
    p.add_argument("--online-steps", type=int, default=None, help="finetuning env steps per run")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="parallel processes")
    p.add_argument("--phase-diagram", action="store_true",
                   help="sweep --gammas x --alpha-scales x --steps instead of running the one setting")
    p.add_argument("--gammas", type=_floats, default=[0.5, 0.6, 0.7], help="phase diagram: gammas (comma list)")
    p.add_argument("--alpha-scales", type=_floats, default=[0.5, 1.0, 2.0],
                   help="phase diagram: alpha as multiples of the rule's alpha for each map and gamma (comma list)")
    p.add_argument("--steps", type=_ints, default=[2500, 5000, 10000],
                   help="phase diagram: fine-tuning steps at which the greedy route is read (comma list)")
    return p


def _maps(args: argparse.Namespace, p: argparse.ArgumentParser) -> list[tuple[str, G.GridMap]]:
    maps: list[tuple[str, G.GridMap]] = []
    try:
        if args.default_map or (args.map is None and args.generate is None):
            maps.append((G.DEFAULT_MAP_PATH.name, G.default_map()))
        for path in args.map or []:
            maps.append((path.name, G.load_map(path)))
        if args.generate is not None:
            generated = G.generate_maps(args.generate, args.seed)
            paths = G.write_maps(generated, args.out / "maps")
            maps += [(m.name, m.grid) for m in generated]
            print(f"wrote {len(paths)} maps to {args.out / 'maps'}/ ({paths[0].name} .. {paths[-1].name})")
    except ValueError as e:
        p.error(str(e))
    if len({n for n, _ in maps}) != len(maps):
        p.error("two maps have the same file name; rename one")
    return maps


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.jobs < 1:
        p.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.generate is not None and args.generate < 1:
        p.error(f"--generate must be >= 1, got {args.generate}")
    if args.maps_only and args.generate is None:
        p.error("--maps-only needs --generate N")
    if args.online_steps is not None and args.online_steps < 1:
        p.error(f"--online-steps must be >= 1, got {args.online_steps}")
    if args.phase_diagram and (not args.gammas or not args.alpha_scales or not args.steps
                               or min(args.steps) < 1 or min(args.alpha_scales) <= 0
                               or not all(0 < g < 1 for g in args.gammas)):
        p.error("--phase-diagram needs gammas in (0, 1), alpha scales > 0 and steps >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    maps = _maps(args, p)
    if args.maps_only:
        return 0
    seeds = list(range(args.seeds))
    overrides = {} if args.online_steps is None else {"online_steps": args.online_steps}
    t0 = time.perf_counter()
    if args.phase_diagram:
        rows = X.phase_diagram(maps, args.gammas, args.alpha_scales, args.steps, seeds, args.jobs)
        table = X.phase_table(rows)
        (args.out / "phase.json").write_text(json.dumps({
            "maps": [{"name": n, "map": g.text, "short_path": X.path_lengths(g)[0], "long_path": X.path_lengths(g)[1]}
                     for n, g in maps], "gammas": args.gammas, "alpha_scales": args.alpha_scales,
            "steps": args.steps, "seeds": seeds, "table": table, "rows": rows}, indent=2) + "\n")
        X.plot_phase_diagram(rows, maps, args.out / "phase.png")
        lines = [X.format_phase_table(table)]
        (args.out / "phase.txt").write_text("\n".join(lines) + "\n")
        print("\n".join(lines))
        print(f"\nwrote {args.out}/phase.txt, phase.json, phase.png ({time.perf_counter() - t0:.0f} s)")
        return 0
    if len(maps) == 1:
        grid = maps[0][1]
        results = X.run_experiment(grid, seeds, args.out, jobs=args.jobs, **overrides)
        table = X.write_results(grid, results, args.out, overrides)
        print(grid.text)
        print()
    else:
        results = X.run_maps(maps, seeds, args.out, jobs=args.jobs, **overrides)
        how = {"argv": ["nac-gridworld", *(argv if argv is not None else sys.argv[1:])],
               "generate": args.generate, "generator_seed": args.seed if args.generate is not None else None}
        table = X.write_multi_results(maps, results, args.out, overrides, how)
    print(table)
    print(f"\nwrote {args.out}/results.txt, results.json, gridworld.png and per-run config.json/metrics.csv "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
