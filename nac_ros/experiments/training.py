"""The training pipeline on bags, below the CLIs: nac-train runs it whole; nac-inspect, nac-d3rlpy and
the inspector's measurement use its parts.

Steps
    reward_kind      the reward the track env computes: the bag's own (its track description names it)
                     or the one asked for
    track_envs       the training and evaluation envs on the track the bags were recorded on (in
                     processes of their own when ``LearnerConfig.num_envs`` > 1: ``vector_envs``)
    start_learner    a new learner on a config (``command.json`` written) or one resumed from its run
                     folder, and the demonstrations in a replay buffer
    train            pretrain on the demonstrations, then fine-tune online (paper Alg. 1)
    final_evaluation greedy episodes on seeds apart from the evaluations during training
    write_results    ``results.json`` (``results_record``) and ``learning_curve.png``

Seeds
    Greedy evaluations during training use seeds 10000 + seed (nac_ros/learning/learner.py); the final one
    20000 + seed, so the figure reported is never one the run saw.
"""
from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import numpy as np

from nac_ros.bags.reader import DemoDataset
from nac_ros.experiments.figures import plot_learning_curve
from nac_ros.learning.config import LearnerConfig
from nac_ros.learning.evaluate import EvalResult, evaluate
from nac_ros.learning.learner import Learner
from nac_ros.learning.replay import ReplayBuffer
from nac_ros.learning.runlog import read_csv
from sim.env import TrackEnv

FINAL_EVAL_SEED = 20_000  # + the run's seed


def reward_kind(data: DemoDataset, reward: str = "bag") -> str:
    """``reward`` unless it is "bag": then the kind the bag's track description names (lane by default)."""
    if reward != "bag":
        return reward
    return (data.track_description or {}).get("reward", {}).get("kind", "lane")


def track_env(data: DemoDataset, obs: str, kind: str) -> TrackEnv:
    """The env of the track the bag was recorded on; KeyError, TypeError or ValueError if its description
    cannot be used."""
    return TrackEnv.from_description(data.track_description, obs, kind)


def track_envs(data: DemoDataset, obs: str, kind: str) -> tuple[TrackEnv, TrackEnv]:
    """A training and an evaluation env (see :func:`track_env`)."""
    return track_env(data, obs, kind), track_env(data, obs, kind)


def vector_envs(data: DemoDataset, obs: str, kind: str, num_envs: int):
    """The training and evaluation envs as ``num_envs`` processes each (``LearnerConfig.num_envs``)."""
    from nac_ros.learning.vector import make_vector_env

    env_fn = partial(TrackEnv.from_description, data.track_description, obs, kind)
    return make_vector_env(env_fn, num_envs), make_vector_env(env_fn, num_envs)


def start_learner(out: Path, cfg: LearnerConfig | None, data: DemoDataset, env: TrackEnv, *, from_scratch: bool,
                  command: dict) -> tuple[Learner, ReplayBuffer | None]:
    """The learner resumed from ``out``'s checkpoint (``cfg`` None; CheckpointError if it cannot be) or new
    on ``cfg`` (``command`` written to ``command.json``), and the demonstrations in a replay buffer
    (None when training from scratch). The buffer takes the episodes' frames over (``release``)."""
    if cfg is None:
        learner = Learner.resume(out, env.observation_space, env.action_space.n)
        print(f"resuming {out} at update {learner.updates}, env step {learner.env_steps}")
    else:
        out.mkdir(parents=True, exist_ok=True)
        (out / "command.json").write_text(json.dumps(command, indent=2) + "\n")
        learner = Learner(cfg, env.observation_space, env.action_space.n, out_dir=out)
    demos = None if from_scratch else ReplayBuffer.from_episodes(
        data.episodes, data.obs_shape, data.obs_dtype, learner.frame_stack, is_demo=True, release=True)
    return learner, demos


def train(learner: Learner, demos: ReplayBuffer | None, env, eval_env) -> bool:
    """Pretrain on the demonstrations (if any), then fine-tune online (Alg. 1); False if Ctrl-C stopped it
    (the learner is closed then, its last checkpoint kept)."""
    learner.end_evaluation_follows = True  # final_evaluation gives the curve its last point
    try:
        if demos is not None:
            learner.fit(demos, eval_env=eval_env)
        learner.fit_online(env, eval_env=eval_env, demos=demos)
    except KeyboardInterrupt:
        learner.close()
        return False
    return True


def final_evaluation(learner: Learner, eval_env) -> EvalResult:
    """Greedy episodes on seeds apart from those of the evaluations during training; closes the learner.
    Where fine-tuning ended on an evaluation point, this evaluation is that point of the curve (one
    evaluation of the end policy, not two)."""
    cfg = learner.cfg
    final = evaluate(learner.q_net, eval_env, cfg.eval_episodes, seed=FINAL_EVAL_SEED + cfg.seed,
                     frame_stack=learner.frame_stack, max_steps=cfg.eval_max_steps, device=learner.device)
    if learner.end_evaluation_skipped is not None:
        learner.log_evaluation(final, learner.end_evaluation_skipped)
    learner.close()
    return final


def results_record(method: str, cfg: LearnerConfig, data: DemoDataset, obs: str, kind: str, final: EvalResult, *,
                   from_scratch: bool = False, online_steps: int | None = None) -> dict:
    """What ``results.json`` holds: the run, its demonstrations and the final evaluation (return with its
    interval, crash share and episode lengths beside it)."""
    return {
        "method": method, "obs": obs, "reward": kind, "seed": cfg.seed, "from_scratch": bool(from_scratch),
        "pretrain_updates": cfg.pretrain_updates,
        "online_steps": cfg.online_steps if online_steps is None else online_steps,
        "demonstrations": {"episodes": len(data.returns), "transitions": data.transitions,
                           "mean_return": float(np.mean(data.returns)), "std_return": float(np.std(data.returns))},
        "final_eval": {"episodes": len(final.returns), "mean_return": final.mean_return,
                       "ci95_return": final.ci95_return, "std_return": final.std_return,
                       "mean_length": final.mean_length, "crash_share": final.crash_share, "returns": final.returns,
                       "lengths": final.lengths},
    }


def write_results(out: Path, cfg: LearnerConfig, data: DemoDataset, obs: str, kind: str, final: EvalResult, *,
                  from_scratch: bool = False) -> list[dict]:
    """``learning_curve.png`` and ``results.json`` in ``out``; the rows of ``metrics.csv``."""
    metrics = read_csv(out / "metrics.csv")
    plot_learning_curve(metrics, cfg.pretrain_updates, float(np.mean(data.returns)),
                        f"{cfg.method} on {len(data.sources)} bag(s), {obs} observations", out / "learning_curve.png")
    record = results_record(cfg.method, cfg, data, obs, kind, final, from_scratch=from_scratch)
    (out / "results.json").write_text(json.dumps(record, indent=2) + "\n")
    return metrics
