"""nac-d3rlpy: d3rlpy's DiscreteCQL or DiscreteBC on the demonstrations of a bag, scored like nac-train.

    nac-d3rlpy --bag bags/demo_mixed --algo d3rlpy_cql --out runs/cql

The peer of ``nac-train --online-steps 0`` (nac_ros/experiments/d3rlpy_peer.py says what is matched):
the same bag reading, preset and number of updates; the same greedy evaluations (seeds 10000 + seed
at the end of training into metrics.csv, 20000 + seed into results.json). d3rlpy is an optional extra.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from nac_ros.bags.reader import BagError, read_bags
from nac_ros.cli.common import fail
from nac_ros.experiments.d3rlpy_peer import INSTALL_HINT, PEER_METHODS, have_d3rlpy
from nac_ros.learning.config import TRAIN_PRESETS, train_preset
from nac_ros.learning.runlog import RunLogger

PROG = "nac-d3rlpy"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--bag", action="append", required=True, type=Path, help="demonstration bag (repeatable)")
    p.add_argument("--algo", choices=sorted(PEER_METHODS), default="d3rlpy_cql")
    p.add_argument("--obs", choices=("state",), default="state", help="state observations (the MLP presets)")
    p.add_argument("--preset", choices=TRAIN_PRESETS, default="quick")
    p.add_argument("--pretrain-steps", type=int, default=None, help="updates on the demonstrations")
    p.add_argument("--eval-episodes", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not have_d3rlpy():
        return fail(PROG, INSTALL_HINT)
    if (args.out / "results.json").exists():
        return fail(PROG, f"{args.out} already holds a finished run; choose another --out")
    try:
        data = read_bags(args.bag, obs=args.obs)
    except (BagError, ValueError) as exc:
        return fail(PROG, str(exc))
    if data.track_description is None:
        return fail(PROG, f"{args.bag[0]}: no track description: the track to evaluate on is unknown")
    from nac_ros.experiments import training  # torch and PyBullet after the argument and bag checks

    try:
        reward_kind = training.reward_kind(data)
        eval_env = training.track_env(data, args.obs, reward_kind)
    except (KeyError, TypeError, ValueError) as exc:
        return fail(PROG, f"{args.bag[0]}: track description cannot be used: {exc}")
    cfg = train_preset(args.preset, args.obs, "nac")
    overrides = {"seed": args.seed, "online_steps": 0, "progress": not args.no_progress}
    if args.pretrain_steps is not None:
        overrides["pretrain_updates"] = args.pretrain_steps
    if args.eval_episodes is not None:
        overrides["eval_episodes"] = args.eval_episodes
    cfg = replace(cfg, **overrides)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "command.json").write_text(json.dumps({"argv": sys.argv if argv is None else [PROG, *argv],
                                                       "bags": [str(b) for b in args.bag]}, indent=2) + "\n")
    (args.out / "config.json").write_text(json.dumps({"method": args.algo, "d3rlpy": PEER_METHODS[args.algo],
                                                      "matched": cfg.to_dict()}, indent=2, sort_keys=True) + "\n")
    demo_returns = list(data.returns)
    from nac_ros.experiments.d3rlpy_peer import fit_peer  # torch and d3rlpy after the checks
    from nac_ros.learning.evaluate import evaluate

    run = fit_peer(args.algo, cfg, data.episodes, eval_env.action_space.n, progress=cfg.progress)
    logger = RunLogger(args.out, tensorboard=False)
    after = evaluate(run.policy, eval_env, cfg.eval_episodes, seed=10_000 + cfg.seed)
    logger.log("pretrain", cfg.pretrain_updates, 0, "charts/eval_return", after.mean_return)
    logger.close()
    final = evaluate(run.policy, eval_env, cfg.eval_episodes, seed=20_000 + cfg.seed)
    eval_env.close()
    results = training.results_record(args.algo, cfg, data, args.obs, reward_kind, final, online_steps=0)
    (args.out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print(f"{args.algo}: greedy return after {cfg.pretrain_updates} updates: {final.mean_return:.2f} ± "
          f"{final.ci95_return:.2f} over {cfg.eval_episodes} episodes (demonstrations {np.mean(demo_returns):.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
