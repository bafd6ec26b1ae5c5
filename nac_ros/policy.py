"""A trained Q network as a driving policy: frame stacking, greedy or π_Q-sampled actions.

Used by policy_node (live) and by evaluations that run a saved policy; no rclpy here.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from nac_ros.evaluate import FrameStacker
from nac_ros.learner import load_policy
from nac_ros.targets import soft_policy


@dataclass(frozen=True)
class ObservationSpec:
    mode: str  # "pixels" (stacked mono8 frames) or "state" (sim.env.STATE_FIELDS vector)
    frame_stack: int
    image_size: int | None  # pixels only
    state_dim: int | None  # state only


class Policy:
    def __init__(self, q_net: torch.nn.Module, alpha: float, spec: ObservationSpec, seed: int = 0):
        self.q_net = q_net.eval()
        self.alpha = float(alpha)
        self.spec = spec
        self.rng = np.random.default_rng(seed)
        self._stacker = FrameStacker(spec.frame_stack)
        self._started = False

    @classmethod
    def from_checkpoint(cls, path: str | Path, seed: int = 0) -> "Policy":
        """Load ``policy.pt`` (nac_ros.learner.save_policy); errors name the file."""
        q_net, cfg = load_policy(path)
        if cfg.network == "cnn":
            spec = ObservationSpec("pixels", int(q_net.n_frames), int(q_net.size), None)
        elif cfg.network == "mlp":
            spec = ObservationSpec("state", 1, None, int(q_net.obs_dim))
        else:
            raise ValueError(f"{path}: a {cfg.network!r} policy cannot drive the car (needs 'cnn' or 'mlp')")
        return cls(q_net, cfg.alpha, spec, seed)

    def start_episode(self) -> None:
        """Forget the frames of the episode before (the next frame is repeated to fill the stack,
        as the replay buffer does at an episode start)."""
        self._started = False

    def observe(self, obs: np.ndarray) -> np.ndarray:
        """Add one observation (an (H, W) frame or a state vector); returns the network input."""
        if self.spec.mode == "state":
            obs = np.asarray(obs, dtype=np.float32)
        stacked = self._stacker.step(obs) if self._started else self._stacker.reset(obs)
        self._started = True
        return stacked[None]

    @torch.no_grad()
    def q_values(self, net_input: np.ndarray) -> torch.Tensor:
        return self.q_net(torch.from_numpy(net_input))[0]

    def act(self, obs: np.ndarray, sample: bool = False) -> int:
        """Greedy ``argmax Q`` or a sample of ``π_Q = softmax(Q/α)``."""
        q = self.q_values(self.observe(obs))
        if not sample:
            return int(torch.argmax(q))
        probs = soft_policy(q[None], self.alpha)[0].double().numpy()
        return int(self.rng.choice(len(probs), p=probs / probs.sum()))
