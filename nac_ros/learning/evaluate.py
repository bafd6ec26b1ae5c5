"""Greedy evaluation: mean return of argmax_a Q(s, a) over N episodes."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from nac_ros.learning.policy import FrameStacker, obs_tensor


@torch.no_grad()
def greedy_action(q_net: nn.Module, obs: np.ndarray, device: str | torch.device = "cpu") -> int:
    return int(q_net(obs_tensor(obs, device)).argmax(dim=1).item())


@dataclass
class EvalResult:
    returns: list[float]
    lengths: list[int]
    successes: list[bool] = field(default_factory=list)  # info["success"] at the episode end, if the env says

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths))

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else float("nan")


def evaluate(q_net: nn.Module, env, n_episodes: int, seed: int = 0, frame_stack: int = 1,
             max_steps: int | None = None, device: str | torch.device = "cpu") -> EvalResult:
    """Run the greedy policy for ``n_episodes`` episodes (reset seeds ``seed, seed+1, ...``)."""
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    was_training = q_net.training
    q_net.eval()
    stacker = FrameStacker(frame_stack)
    result = EvalResult([], [], [])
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
        if "success" in info:
            result.successes.append(bool(info["success"]))
    q_net.train(was_training)
    return result
