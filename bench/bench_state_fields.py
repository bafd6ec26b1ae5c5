"""What the state carries: behaviour cloning of the scripted expert with the state's first 13 fields (the
layout before the road-ahead ones) against all of them, on a track and seeds chosen for nothing else.

    .venv/bin/python bench/bench_state_fields.py [--transitions 10000] [--updates 20000] [--track-seed 3]

Same demonstrations (the scripted expert, p = 0, in-process), same network (MLP 256x256), same updates;
20 greedy episodes on held-out reset seeds. Prints return with its 95 % interval, crash share and mean
episode length for each layout (docs/LEARNING.md, "What the state carries").
"""
from __future__ import annotations

import argparse
import collections
import time

import numpy as np
import torch

from nac_ros.learning.evaluate import mean_ci
from sim.demonstrator import ScriptedExpert
from sim.env import TrackEnv
from sim.observation import STATE_FIELDS
from sim.track import TrackConfig

BASIC = 13  # offset .. ray_p90: the state before the road-ahead fields


def demonstrations(env: TrackEnv, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    expert, obs_list, acts, episode = ScriptedExpert(p=0.0, seed=seed), [], [], 0
    while len(acts) < n:
        obs, _ = env.reset(seed=1000 + episode)
        expert.reset(env, seed=seed + episode)
        episode += 1
        while True:
            a = expert.act(env)
            obs_list.append(obs)
            acts.append(a)
            obs, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                break
    return np.stack(obs_list), np.array(acts)


def clone_and_drive(env: TrackEnv, obs: np.ndarray, acts: np.ndarray, fields: int, updates: int, seed: int) -> dict:
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(fields, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(),
                              torch.nn.Linear(256, 9))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    x, y = torch.tensor(obs[:, :fields]), torch.tensor(acts)
    for _ in range(updates):
        idx = torch.randint(len(x), (64,), generator=gen)
        loss = torch.nn.functional.cross_entropy(net(x[idx]), y[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    returns, lengths, ends = [], [], collections.Counter()
    for e in range(20):
        o, _ = env.reset(seed=50_000 + e)
        total, steps = 0.0, 0
        while True:
            with torch.no_grad():
                a = int(net(torch.tensor(o[:fields])[None])[0].argmax())
            o, r, terminated, truncated, info = env.step(a)
            total, steps = total + r, steps + 1
            if terminated or truncated:
                break
        returns.append(total)
        lengths.append(steps)
        ends[info["termination_reason"]] += 1
    crashed = sum(n for reason, n in ends.items() if reason != "time_limit")
    return {"return": mean_ci(returns), "crash_share": crashed / 20, "length": float(np.mean(lengths)), "ends": dict(ends)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--transitions", type=int, default=10_000)
    p.add_argument("--updates", type=int, default=20_000)
    p.add_argument("--track-seed", type=int, default=3)
    p.add_argument("--seed", type=int, default=7)
    args = p.parse_args()
    torch.set_num_threads(1)
    env = TrackEnv(obs_mode="state", track_config=TrackConfig(seed=args.track_seed), reward="lane", time_limit=200)
    t0 = time.perf_counter()
    obs, acts = demonstrations(env, args.transitions, args.seed)
    print(f"{len(acts)} expert transitions on track {args.track_seed} (seed {args.seed}) in {time.perf_counter() - t0:.0f} s")
    for fields in (BASIC, len(STATE_FIELDS)):
        r = clone_and_drive(env, obs, acts, fields, args.updates, args.seed)
        (m, h) = r["return"]
        print(f"BC on {fields} state fields: return {m:.1f} ± {h:.1f}, crashed {r['crash_share']:.0%} of 20, "
              f"mean length {r['length']:.0f} steps, ends {r['ends']}", flush=True)


if __name__ == "__main__":
    main()
