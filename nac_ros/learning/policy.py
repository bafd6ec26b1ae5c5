"""A trained Q network as a driving policy: ``policy.pt`` files, frame stacking, greedy or π_Q-sampled actions.

The acting side of learning, kept light (torch and the network only: no gymnasium, tqdm or replay)
so that policy_node loads fast; the learner and the evaluator act through the same pieces.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from nac_ros.learning import checkpoint as ckpt
from nac_ros.learning.config import FRAME_NETWORKS, LearnerConfig, config_from_dict
from nac_ros.learning.nets import q_network_from_kwargs
from nac_ros.learning.targets import soft_policy
from sim.observation import STATE_FIELDS

CHECKPOINT_FORMAT = 1  # of policy.pt and the learner's checkpoint.pt


def save_policy(path: str | Path, q_net: nn.Module, net_kwargs: dict, cfg: LearnerConfig) -> None:
    """The network alone (what policy_node needs): weights, how to build it, and the run's config."""
    ckpt.save_checkpoint(path, {"format": CHECKPOINT_FORMAT, "net_kwargs": net_kwargs,
                                "q_net": q_net.state_dict(), "config": cfg.to_dict()})


def load_policy(path: str | Path, device: str = "cpu") -> tuple[nn.Module, LearnerConfig]:
    """(Q network in eval mode, its LearnerConfig) from a ``policy.pt`` or ``checkpoint.pt``."""
    state = ckpt.load_checkpoint(path, map_location=device)
    missing = {"net_kwargs", "q_net", "config"} - set(state)
    if missing:
        raise ckpt.CheckpointError(f"{path} is not a nac_ros policy (lacks {sorted(missing)})")
    try:
        net = q_network_from_kwargs(state["net_kwargs"]).to(device)
        net.load_state_dict(state["q_net"])
        cfg = config_from_dict(state["config"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:  # RuntimeError: weights of other shapes
        raise ckpt.CheckpointError(f"{path} is not a usable nac_ros policy: {ckpt.one_line(exc)}") from exc
    return net.eval(), cfg


def check_state_dim(path, state_dim: int) -> None:
    """A state policy reads the state vector this version computes (sim.observation.STATE_FIELDS); one
    trained on another layout (13 fields before the road-ahead ones) is refused in one line."""
    if state_dim != len(STATE_FIELDS):
        raise ckpt.CheckpointError(
            f"{path} was trained on a {state_dim}-field state vector; this nac_ros computes {len(STATE_FIELDS)} "
            f"fields (sim/observation.py STATE_FIELDS, the road ahead added): retrain it with nac-train")


class FrameStacker:
    """The last ``k`` observations for acting, stacked like the replay buffer does (the first frame of
    an episode repeated at its start). With ``k == 1`` observations pass through unchanged."""

    def __init__(self, k: int):
        if k < 1:
            raise ValueError(f"frame stack k must be >= 1, got {k}")
        self.k = k
        self._frames: deque = deque(maxlen=k)

    def reset(self, obs) -> np.ndarray:
        self._frames.clear()
        for _ in range(self.k):
            self._frames.append(np.asarray(obs))
        return self.current()

    def step(self, obs) -> np.ndarray:
        self._frames.append(np.asarray(obs))
        return self.current()

    def current(self) -> np.ndarray:
        return self._frames[-1] if self.k == 1 else np.stack(self._frames)


def obs_tensor(obs: np.ndarray, device: str | torch.device = "cpu", batched: bool = False) -> torch.Tensor:
    """One observation -> a batch of one (``batched``: already a batch), keeping its dtype (int cells
    become int64)."""
    arr = np.asarray(obs)
    if arr.dtype.kind in "iu" and arr.ndim == int(batched):
        arr = arr.astype(np.int64)
    t = torch.as_tensor(arr, device=device)
    return t if batched else t.unsqueeze(0)


@dataclass(frozen=True)
class ObservationSpec:
    mode: str  # "pixels" (stacked mono8 frames) or "state" (sim.observation.STATE_FIELDS vector)
    frame_stack: int
    image_size: int | None  # pixels only
    state_dim: int | None  # state only
    image_fit: str | None = None  # pixels: the crop/resize rule training's frames were made by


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
        """Load ``policy.pt`` (save_policy); errors name the file."""
        q_net, cfg = load_policy(path)
        if cfg.network in FRAME_NETWORKS:
            spec = ObservationSpec("pixels", int(q_net.n_frames), int(q_net.size), None, cfg.image_fit)
        elif cfg.network == "mlp":
            spec = ObservationSpec("state", int(getattr(q_net, "n_frames", 1)), None, int(q_net.obs_dim))
            check_state_dim(path, spec.state_dim)
        else:
            raise ValueError(f"{path}: a {cfg.network!r} policy cannot drive the car (needs one of {(*FRAME_NETWORKS, 'mlp')})")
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
        return self.decide(obs, sample).action

    def decide(self, obs: np.ndarray, sample: bool = False) -> "Decision":
        """:meth:`act` with what the policy thinks of it (shown to a coach)."""
        q = self.q_values(self.observe(obs))
        probs = soft_policy(q[None], self.alpha)[0].double().numpy()
        if sample:
            action = int(self.rng.choice(len(probs), p=probs / probs.sum()))
        else:
            action = int(torch.argmax(q))
        top2 = torch.topk(q, 2).values
        return Decision(action, float(probs[action]), float(top2[0] - top2[1]))


@dataclass(frozen=True)
class Decision:
    """An action and how sure the policy is of it."""

    action: int
    prob: float  # π_Q(a|s) = softmax(Q/α) of the action
    gap: float  # Q of the best action minus Q of the second best: near 0, the policy hesitates
