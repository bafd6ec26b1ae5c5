"""Fine-tuning benchmark: environment steps per second of NAC's online phase (the quick state preset:
MLP, one update per step), one environment in the learner's process against ``num_envs`` environments in
processes of their own (Gymnasium AsyncVectorEnv, stepping while the updates run), side by side; then the
greedy evaluation's episodes per second both ways, and what a quick-preset cell costs at those rates.

Each variant runs ``--steps`` environment steps after ``learning_starts`` on the default track (the
track of bags/demo_mixed), interleaved for ``--repeats`` rounds; medians and ratios are printed.

    python bench/bench_finetune.py                  # 2 cores: 1 env vs 2 envs
    python bench/bench_finetune.py --envs 2,4 --steps 2000
"""
from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from functools import partial

from nac_ros.learning.config import train_preset
from nac_ros.learning.evaluate import evaluate
from nac_ros.learning.learner import Learner
from nac_ros.learning.vector import make_vector_env
from sim.env import TrackEnv


def make_env(time_limit: int) -> TrackEnv:
    return TrackEnv(obs_mode="state", time_limit=time_limit)


def fine_tune_sps(num_envs: int, steps: int, seed: int, time_limit: int) -> float:
    """Environment steps per second of ``fit_online`` (learning_starts excluded: the timer starts there)."""
    cfg = replace(train_preset("quick", "state"), seed=seed, pretrain_updates=0, eval_interval=0,
                  checkpoint_interval=0, progress=False, tensorboard=False, num_envs=num_envs)
    env = make_env(time_limit) if num_envs == 1 else make_vector_env(partial(make_env, time_limit), num_envs)
    space = env.observation_space if num_envs == 1 else env.single_observation_space
    try:
        learner = Learner(replace(cfg, online_steps=cfg.learning_starts * 2), space, 9)
        learner.fit_online(env)  # fill learning_starts (a vector env stores pieces of 100 steps per env)
        learner.cfg = replace(cfg, online_steps=learner.env_steps + steps)
        t0, s0, u0 = time.perf_counter(), learner.env_steps, learner.updates
        learner.fit_online(env)
        elapsed = time.perf_counter() - t0
        steps = learner.env_steps - s0
        print(f"  {num_envs} env(s): {steps} steps, {learner.updates - u0} updates in {elapsed:.1f} s", flush=True)
        return steps / elapsed
    finally:
        env.close()


def eval_steps_per_second(num_envs: int, episodes: int, time_limit: int) -> float:
    import torch

    from nac_ros.learning.nets import q_network_from_kwargs

    torch.manual_seed(0)
    single = make_env(time_limit)
    net = q_network_from_kwargs(dict(network="mlp", obs_shape=list(single.observation_space.shape), n_actions=9,
                                     n_states=None, frame_stack=1, mlp_hidden=[128, 128]))
    env = single if num_envs == 1 else make_vector_env(partial(make_env, time_limit), num_envs)
    try:
        t0 = time.perf_counter()
        res = evaluate(net, env, episodes, seed=0)
        return sum(res.lengths) / (time.perf_counter() - t0)
    finally:
        env.close()
        single.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", default="2", help="comma list of num_envs to compare with 1")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--eval-episodes", type=int, default=6)
    p.add_argument("--time-limit", type=int, default=200, help="steps per episode (the grid's bags use 200)")
    args = p.parse_args()
    variants = [1] + [int(n) for n in args.envs.split(",") if int(n) != 1]
    sps: dict[int, list[float]] = {n: [] for n in variants}
    eps: dict[int, list[float]] = {n: [] for n in variants}
    for r in range(args.repeats):
        for n in variants:
            sps[n].append(fine_tune_sps(n, args.steps, seed=r, time_limit=args.time_limit))
            eps[n].append(eval_steps_per_second(n, args.eval_episodes, args.time_limit))
            print(f"round {r + 1}: {n} env(s): fine-tuning {sps[n][-1]:7.1f} steps/s, evaluation {eps[n][-1]:7.1f} steps/s",
                  flush=True)
    base_f, base_e = statistics.median(sps[1]), statistics.median(eps[1])
    print(f"\nmedians over {args.repeats} rounds ({args.steps} fine-tuning steps, 1 update each; "
          f"{args.eval_episodes} greedy episodes of <= {args.time_limit} steps):")
    print(f"{'envs':>5}{'fine-tune steps/s':>19}{'ratio':>7}{'eval steps/s':>14}{'ratio':>7}")
    for n in variants:
        f, e = statistics.median(sps[n]), statistics.median(eps[n])
        print(f"{n:>5}{f:>19.1f}{f / base_f:>7.2f}{e:>14.1f}{e / base_e:>7.2f}")
    cfg = train_preset("quick", "state")
    for n in variants:
        f, e = statistics.median(sps[n]), statistics.median(eps[n])
        evals = (1 if cfg.eval_interval else 0) * (cfg.pretrain_updates // max(cfg.eval_interval, 1)
                                                    + cfg.online_steps // max(cfg.eval_interval, 1)) + 1
        seconds = cfg.online_steps / f + evals * cfg.eval_episodes * args.time_limit / e
        print(f"quick preset cell with {n} env(s): ~{seconds / 60:.1f} min of fine-tuning and evaluation "
              f"({cfg.online_steps} steps, {evals} evaluations x {cfg.eval_episodes} episodes at most "
              f"{args.time_limit} steps), plus {cfg.pretrain_updates} updates on the demonstrations")


if __name__ == "__main__":
    main()
