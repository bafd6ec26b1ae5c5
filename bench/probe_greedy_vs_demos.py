"""What a greedy policy does with the states it was shown, and on its own: the probe behind docs/LEARNING.md's
"After the demonstrations on a person's recording".

    .venv/bin/python bench/probe_greedy_vs_demos.py --bag runs/driving/bags/drv_person_normal_d1_t0 \
        runs/a/policy.pt runs/b/policy.pt [--episodes 10]

For each policy.pt (a nac-train run's): the share of the bag's steps where argmax_a Q(s, a) is the action
the driver took, the greedy actions' histogram on those states beside the driver's, and greedy episodes on
the bag's track (reset seeds 1000+, not the evaluations'): length, how they ended, the actions taken and
the top speed, beside the recording's top speed.
"""
from __future__ import annotations

import argparse
import collections
from pathlib import Path

import numpy as np
import torch

from nac_ros.bags.reader import read_bags
from nac_ros.learning.policy import load_policy
from sim import actions
from sim.env import TrackEnv

SPEED = 3  # the state's speed field (/ MAX_SPEED)


def histogram(acts: np.ndarray) -> str:
    shares = np.bincount(acts, minlength=actions.NUM_ACTIONS) / max(len(acts), 1)
    return "  ".join(f"{actions.action_name(a)} {shares[a]:.0%}" for a in range(actions.NUM_ACTIONS) if shares[a] >= 0.005)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bag", type=Path, required=True)
    p.add_argument("policies", type=Path, nargs="+")
    p.add_argument("--episodes", type=int, default=10)
    args = p.parse_args()
    data = read_bags([args.bag], obs="state")
    obs = np.concatenate([ep.observations[:-1] for ep in data.episodes])
    acts = np.concatenate([ep.actions for ep in data.episodes])
    top = float(obs[:, SPEED].max()) * actions.MAX_SPEED
    print(f"{args.bag}: {len(acts)} steps; the driver: {histogram(acts)}; top speed {top:.2f} m/s")
    env = TrackEnv.from_description(data.track_description, "state", "lane")
    for path in args.policies:
        net, _ = load_policy(path)
        net.eval()
        with torch.no_grad():
            greedy = net(torch.as_tensor(obs, dtype=torch.float32)).argmax(1).numpy()
        print(f"\n{path}: greedy = the driver's action on {np.mean(greedy == acts):.0%} of the bag's states; "
              f"greedy there: {histogram(greedy)}")
        ends, lengths, speeds, taken = collections.Counter(), [], [], []
        for ep in range(args.episodes):
            o, _ = env.reset(seed=1000 + ep)
            for t in range(env.time_limit):
                with torch.no_grad():
                    a = int(net(torch.as_tensor(o[None], dtype=torch.float32)).argmax())
                o, _, terminated, truncated, info = env.step(a)
                taken.append(a)
                speeds.append(float(o[SPEED]) * actions.MAX_SPEED)
                if terminated or truncated:
                    break
            ends[info["termination_reason"]] += 1
            lengths.append(t + 1)
        print(f"  {args.episodes} greedy episodes: mean length {np.mean(lengths):.0f} steps, ends {dict(ends)}, "
              f"top speed {max(speeds):.2f} m/s; actions: {histogram(np.array(taken))}")


if __name__ == "__main__":
    main()
