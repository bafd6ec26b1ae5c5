"""One recorded episode, in the shape ``nac_ros.learning.replay.ReplayBuffer.add_episode`` takes."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Episode:
    observations: np.ndarray  # (T+1, *obs_shape): s_0 .. s_T
    actions: np.ndarray  # (T,) int64
    rewards: np.ndarray  # (T,) float32
    terminated: bool  # s_T is a true terminal (no future value)
    truncated: bool  # the episode stopped at a time limit or the end of the data (bootstrap from s_T)
    behaviour_probs: np.ndarray  # (T,) float32 μ(a_t|s_t), NaN where unknown
    source: str = ""  # where it came from (a bag path, a generator)

    def __len__(self) -> int:
        return int(len(self.actions))

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards, dtype=np.float64))
