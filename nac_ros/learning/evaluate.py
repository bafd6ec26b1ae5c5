"""Greedy evaluation: mean return of argmax_a Q(s, a) over N episodes, with its 95 % interval."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from nac_ros.learning.policy import FrameStacker, obs_tensor

# Two-sided 95 % quantiles of Student's t by degrees of freedom; 1.96 beyond the table.
_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
        12: 2.179, 15: 2.131, 20: 2.086, 30: 2.042}


def t95(df: int) -> float:
    if df < 1:
        return math.nan
    keys = [k for k in _T95 if k <= df]
    return _T95[max(keys)] if df <= 30 else 1.96  # the next smaller tabulated df: a slightly wider interval


def mean_ci(values: list[float]) -> tuple[float, float]:
    """(mean, half-width of the 95 % Student-t confidence interval of the mean); the half-width is nan for
    one value. The one place intervals of returns are computed (evaluations, reports)."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    return float(v.mean()), float(t95(v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))


@torch.no_grad()
def greedy_action(q_net: nn.Module, obs: np.ndarray, device: str | torch.device = "cpu") -> int:
    return int(q_net(obs_tensor(obs, device)).argmax(dim=1).item())


@dataclass
class EvalResult:
    returns: list[float]
    lengths: list[int]
    successes: list[bool] = field(default_factory=list)  # info["success"] at the episode end, if the env says
    terminated: list[bool] = field(default_factory=list)  # ended by the env's termination (a crash, off the
    # road, wrong way, stuck), not by its time limit or the max_steps cap

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))

    @property
    def ci95_return(self) -> float:
        """Half-width of the 95 % interval of the mean return over these episodes."""
        return mean_ci(self.returns)[1]

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths))

    @property
    def crash_share(self) -> float:
        """Share of the episodes that ended terminated (crashed, off the road, wrong way or stuck)."""
        return float(np.mean(self.terminated)) if self.terminated else float("nan")

    def line(self) -> str:
        """Return with its 95 % interval, crash share and mean episode length, as every report shows them."""
        return (f"{self.mean_return:.2f} ± {self.ci95_return:.2f} (crashed {self.crash_share:.0%} of "
                f"{len(self.returns)}, mean length {self.mean_length:.0f} steps)")

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else float("nan")


def evaluate(q_net: nn.Module, env, n_episodes: int, seed: int = 0, frame_stack: int = 1,
             max_steps: int | None = None, device: str | torch.device = "cpu") -> EvalResult:
    """Run the greedy policy for ``n_episodes`` episodes (reset seeds ``seed, seed+1, ...``). ``env`` may be
    a vector env (:mod:`nac_ros.learning.vector`): the same episodes then run in parallel, same results."""
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    was_training = q_net.training
    q_net.eval()
    if isinstance(env, gym.vector.VectorEnv):
        try:
            return _evaluate_vector(q_net, env, n_episodes, seed, frame_stack, max_steps, device)
        finally:
            q_net.train(was_training)
    stacker = FrameStacker(frame_stack)
    result = EvalResult([], [], [], [])
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        state = stacker.reset(obs)
        total, steps, info = 0.0, 0, {}
        while True:
            obs, reward, terminated, truncated, info = env.step(greedy_action(q_net, state, device))
            state = stacker.step(obs)
            total += float(reward)
            steps += 1
            if terminated or truncated or (max_steps is not None and steps >= max_steps):
                break
        result.returns.append(total)
        result.lengths.append(steps)
        result.terminated.append(bool(terminated))
        if "success" in info:
            result.successes.append(bool(info["success"]))
    q_net.train(was_training)
    return result


def _evaluate_vector(q_net: nn.Module, venv: gym.vector.VectorEnv, n_episodes: int, seed: int, frame_stack: int,
                     max_steps: int | None, device) -> EvalResult:
    """Episode k (seed ``seed + k``) on whichever environment is free; results in episode order. An
    environment with no episode left is reset once more and its steps ignored (all of them step together)."""
    n = venv.num_envs
    returns, lengths, ended = [0.0] * n_episodes, [0] * n_episodes, [False] * n_episodes
    success: dict[int, bool] = {}
    stackers = [FrameStacker(frame_stack) for _ in range(n)]
    episode = [-1] * n  # the episode each environment runs, -1: none
    states: list = [None] * n
    started = 0

    def start(mask: np.ndarray) -> None:
        nonlocal started
        seeds: list[int | None] = []
        for i, m in enumerate(mask):
            if m and started < n_episodes:
                episode[i], started = started, started + 1
                seeds.append(seed + episode[i])
            else:
                seeds.append(seed if m else None)  # a spare reset, ignored
                if m:
                    episode[i] = -1
        obs, _ = venv.reset(seed=seeds, options={"reset_mask": mask})
        for i in np.flatnonzero(mask):
            states[i] = stackers[i].reset(obs[i])

    start(np.ones(n, dtype=bool))
    while any(e >= 0 for e in episode):
        with torch.no_grad():
            actions = q_net(obs_tensor(np.stack(states), device, batched=True)).argmax(dim=1).cpu().numpy()
        obs, rewards, terminated, truncated, infos = venv.step(actions)
        done = np.zeros(n, dtype=bool)
        for i in range(n):
            k = episode[i]
            states[i] = stackers[i].step(obs[i])
            if k < 0:
                done[i] = bool(terminated[i] or truncated[i])
                continue
            returns[k] += float(rewards[i])
            lengths[k] += 1
            if terminated[i] or truncated[i] or (max_steps is not None and lengths[k] >= max_steps):
                done[i] = True
                ended[k] = bool(terminated[i])
                if "success" in infos and infos.get("_success", np.ones(n, bool))[i]:
                    success[k] = bool(infos["success"][i])
        if done.any() and any(e >= 0 for e in episode):
            finished_all = all(episode[i] < 0 or done[i] for i in range(n)) and started >= n_episodes
            if finished_all:
                break
            start(done)
    return EvalResult(returns, lengths, [success[k] for k in sorted(success)] if success else [], ended)
