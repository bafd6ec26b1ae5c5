"""Track sanity (state observations, small budget): NAC vs DQN pretrained on the same imperfect demos.

Demonstrations: ScriptedExpert(p=0.3) (30 % of its on-purpose actions are its worst), recorded in-process
with the exact mu. NAC and DQN (MLP Q, preset ``track_state_config``) are trained on them for the same
number of updates with the same seed, then driven greedily; a uniformly random policy and the
demonstrator itself are the references. Prints one table of mean greedy return over the eval episodes.

    python bench/bench_track_sanity.py [--transitions 2500] [--updates 2500] [--episodes 5] [--seeds 4]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from nac_ros.learning.config import track_state_config
from nac_ros.learning.evaluate import evaluate
from nac_ros.learning.learner import Learner
from nac_ros.learning.replay import ReplayBuffer
from sim.demonstrator import ScriptedExpert
from sim.env import TrackEnv

TIME_LIMIT = 200  # steps (40 s of driving) per episode


def record_expert(env: TrackEnv, expert: ScriptedExpert, transitions: int, seed: int) -> ReplayBuffer:
    """Whole expert episodes until ``transitions`` steps, with mu(a|s) stored (demo buffer)."""
    buf = ReplayBuffer(transitions + 2 * TIME_LIMIT + 10, env.observation_space.shape, np.float32, 1, is_demo=True)
    episode = 0
    while len(buf) < transitions:
        obs, _ = env.reset(seed=seed + episode)
        expert.reset(env, seed=seed + episode)
        buf.start_episode(obs)
        while True:
            probs = expert.action_probs(env)
            a = expert.act(env, probs)
            obs, r, terminated, truncated, _ = env.step(a)
            buf.add(a, r, obs, terminated, truncated, behaviour_prob=float(probs[a]))
            if terminated or truncated:
                break
        episode += 1
    return buf


class RandomPolicy(torch.nn.Module):
    """Uniform random actions through the greedy evaluator (random Q each call)."""

    def __init__(self, seed: int):
        super().__init__()
        self.gen = torch.Generator().manual_seed(seed)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.rand(obs.shape[0], 9, generator=self.gen)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--transitions", type=int, default=2500)
    p.add_argument("--updates", type=int, default=2500)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seeds", type=int, default=4)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    env = TrackEnv(obs_mode="state", time_limit=TIME_LIMIT)
    t0 = time.perf_counter()
    demos = record_expert(env, ScriptedExpert(p=0.3, seed=0), args.transitions, seed=0)
    print(f"recorded {len(demos)} expert (p=0.3) transitions in {time.perf_counter() - t0:.0f} s")
    rows: dict[str, list[float]] = {"random": [], "nac": [], "dqn": []}
    for seed in range(args.seeds):
        ev_seed = 1000 + 100 * seed
        rows["random"].append(evaluate(RandomPolicy(seed), env, args.episodes, seed=ev_seed).mean_return)
        for method in ("nac", "dqn"):
            t = time.perf_counter()
            cfg = track_state_config(method, seed=seed, pretrain_updates=args.updates, progress=False,
                                     tensorboard=False)
            lrn = Learner(cfg, env.observation_space, 9)
            lrn.fit(demos)
            res = evaluate(lrn.q_net, env, args.episodes, seed=ev_seed)
            rows[method].append(res.mean_return)
            print(f"seed {seed} {method}: greedy return {res.mean_return:7.1f} ± {res.std_return:5.1f} "
                  f"(mean length {res.mean_length:.0f}), {time.perf_counter() - t:.0f} s")
    expert_stats = []
    for i in range(args.episodes):  # the demonstrator itself on the eval seeds
        obs, _ = env.reset(seed=1000 + i)
        ex = ScriptedExpert(p=0.3, seed=99)
        ex.reset(env, seed=1000 + i)
        total = 0.0
        while True:
            obs, r, term, trunc, _ = env.step(ex.act(env))
            total += r
            if term or trunc:
                break
        expert_stats.append(total)
    print()
    print(f"{'policy':<22} {'mean greedy return':>20}   per seed")
    for name, vals in rows.items():
        print(f"{name:<22} {np.mean(vals):>20.1f}   {', '.join(f'{v:.1f}' for v in vals)}")
    print(f"{'demonstrator p=0.3':<22} {np.mean(expert_stats):>20.1f}")
    print(f"ratio NAC/DQN = {np.mean(rows['nac']) / max(abs(np.mean(rows['dqn'])), 1e-9):.2f} "
          f"(eval: {args.episodes} episodes x {args.seeds} seeds, time limit {TIME_LIMIT} steps, "
          f"{args.updates} updates on {len(demos)} transitions)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
