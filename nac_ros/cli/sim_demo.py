"""``nac-sim-demo``: drive the scripted expert on the track and save what it looks like.

    nac-sim-demo --out runs/demo [--seed 0] [--episodes 2] [--p 0 0.3]

Prints a table of expert returns per imperfection level ``p``, and writes into ``--out``:
``camera_frames.png`` (a strip of 84×84 mono8 camera frames), ``track_topdown.png`` (walls, lane
markings, obstacles and the driven trajectory), ``returns.json`` (per-episode stats) and
``sim_demo_config.json`` (the arguments and the full env description).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from nac_ros.experiments.figures import plot_topdown, save_frames
from sim.demonstrator import ScriptedExpert, rollout
from sim.env import TrackEnv
from sim.track import Track, TrackConfig


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="nac-sim-demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output directory (created if missing)")
    ap.add_argument("--seed", type=int, default=0, help="track seed and episode seed base")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per p")
    ap.add_argument("--p", type=float, nargs="+", default=[0.0, 0.3],
                    help="imperfection levels: probability of the expert's worst action")
    ap.add_argument("--time-limit", type=int, default=150, help="steps per episode (5 Hz)")
    ap.add_argument("--frames", type=int, default=8, help="camera frames in the strip")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    if any(not 0.0 <= p <= 1.0 for p in args.p):
        ap.error(f"--p values must be in [0, 1], got {args.p}")
    if args.time_limit < 1 or args.frames < 1:
        ap.error("--time-limit and --frames must be >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    track_config = TrackConfig(seed=args.seed)
    env = TrackEnv(obs_mode="state", track_config=track_config, time_limit=args.time_limit)

    results: dict[str, list[dict]] = {}
    trajectories: dict[str, list] = {}
    print(f"{'p':>5} {'episode':>7} {'return':>9} {'steps':>6} {'laps':>5} {'damage':>6}  end")
    for p in args.p:
        stats = rollout(env, ScriptedExpert(p=p, seed=args.seed), args.episodes, seed=args.seed, record_poses=True)
        for st in stats:
            print(f"{p:5.2f} {st['episode']:7d} {st['return']:9.1f} {st['length']:6d} {st['laps']:5.2f} "
                  f"{st['damage']:6d}  {st['termination_reason']}")
        trajectories[f"p={p:g}, episode 0"] = stats[0]["poses"]
        results[f"{p:g}"] = [{k: v for k, v in st.items() if k != "poses"} for st in stats]
        rets = [st["return"] for st in stats]
        print(f"{p:5.2f} {'mean':>7} {np.mean(rets):9.1f}  (± {np.std(rets):.1f} over {len(rets)} episodes)")
    description = env.description()
    env.close()

    # camera frames along the p = 0 expert's drive, in the pixels mode
    pix = TrackEnv(obs_mode="pixels", track_config=track_config, time_limit=args.time_limit)
    obs, _ = pix.reset(seed=args.seed)
    expert = ScriptedExpert(p=0.0, seed=args.seed)
    expert.reset(pix)
    every = max(1, min(args.time_limit, 80) // args.frames)
    frames, steps = [obs], [0]
    for k in range(1, every * (args.frames - 1) + 1):
        obs, _, terminated, truncated, _ = pix.step(expert.act(pix))
        if k % every == 0:
            frames.append(obs)
            steps.append(k)
        if terminated or truncated:
            break
    pix.close()

    save_frames(frames, steps, os.path.join(args.out, "camera_frames.png"))
    plot_topdown(Track(track_config), trajectories, os.path.join(args.out, "track_topdown.png"))
    with open(os.path.join(args.out, "returns.json"), "w") as fh:
        json.dump(results, fh, indent=2)
    with open(os.path.join(args.out, "sim_demo_config.json"), "w") as fh:
        json.dump({"args": vars(args), "env": description}, fh, indent=2)
    print(f"wrote camera_frames.png, track_topdown.png, returns.json, sim_demo_config.json to {args.out} "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
