"""Q networks: observation tensor -> Q(s, .) of shape (B, n_actions). The same losses run on all three.

* :class:`TableQ` — one entry per (cell, action), for the grid world; takes int64 cell indices (B,).
* :class:`MLPQ` — state vectors (B, D) float32.
* :class:`NatureCNNQ` — Mnih et al. 2015: stacked uint8 frames (B, k, 84, 84), divided by 255 here.
* :class:`SmallCNNQ` — the same input through three narrow strided convolutions and a 128-unit head:
  ~8x fewer multiply-adds, sized for a CPU that answers one camera frame at a time (issue: camera
  policies on a CPU budget; bench/bench_learner.py and bench/bench_policy_latency.py measure both).
"""
from __future__ import annotations

import torch
from torch import nn


class TableQ(nn.Module):
    def __init__(self, n_states: int, n_actions: int, init: float = 0.0):
        super().__init__()
        if n_states < 1 or n_actions < 1:
            raise ValueError(f"TableQ needs n_states >= 1 and n_actions >= 1, got {n_states}, {n_actions}")
        self.n_states, self.n_actions = n_states, n_actions
        self.table = nn.Parameter(torch.full((n_states, n_actions), float(init)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.dtype not in (torch.int64, torch.int32):
            raise ValueError(f"TableQ takes integer cell indices, got dtype {obs.dtype}")
        idx = obs.reshape(-1).long()
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= self.n_states):
            raise ValueError(f"TableQ cell index out of range 0..{self.n_states - 1}")
        return self.table[idx]


class MLPQ(nn.Module):
    """State vectors (B, D), or with ``n_frames`` k > 1 the last k of them (B, k, D), flattened."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...] = (256, 256), n_frames: int = 1):
        super().__init__()
        if obs_dim < 1 or n_actions < 1 or n_frames < 1:
            raise ValueError(f"MLPQ needs obs_dim, n_actions and n_frames >= 1, got {obs_dim}, {n_actions}, {n_frames}")
        layers: list[nn.Module] = []
        width = obs_dim * n_frames
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, n_actions))
        self.obs_dim, self.n_actions, self.n_frames = obs_dim, n_actions, n_frames
        self.body = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        want = (self.obs_dim,) if self.n_frames == 1 else (self.n_frames, self.obs_dim)
        if tuple(obs.shape[1:]) != want:
            raise ValueError(f"MLPQ takes (B, {', '.join(map(str, want))}) observations, got shape {tuple(obs.shape)}")
        return self.body(obs.float().flatten(1))


class _FramesQ(nn.Module):
    """Stacked frames (B, k, S, S), uint8 0-255 or float → conv layers ``CONV`` (out channels, kernel,
    stride; ReLU after each) → ``HIDDEN`` units → one Q value per action."""

    CONV: tuple[tuple[int, int, int], ...] = ()
    HIDDEN = 0

    def __init__(self, n_frames: int = 4, n_actions: int = 9, size: int = 84):
        super().__init__()
        self.n_frames, self.n_actions, self.size = n_frames, n_actions, size
        layers, width = [], n_frames
        for out, kernel, stride in self.CONV:
            layers += [nn.Conv2d(width, out, kernel, stride=stride), nn.ReLU()]
            width = out
        self.conv = nn.Sequential(*layers, nn.Flatten())
        with torch.no_grad():
            n_flat = self.conv(torch.zeros(1, n_frames, size, size)).shape[1]
        self.head = nn.Sequential(nn.Linear(n_flat, self.HIDDEN), nn.ReLU(), nn.Linear(self.HIDDEN, n_actions))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.ndim != 4 or tuple(obs.shape[1:]) != (self.n_frames, self.size, self.size):
            raise ValueError(f"{type(self).__name__} takes (B, {self.n_frames}, {self.size}, {self.size}) frames, "
                             f"got shape {tuple(obs.shape)}")
        x = obs.float() / 255.0 if obs.dtype == torch.uint8 else obs.float()
        return self.head(self.conv(x))


class NatureCNNQ(_FramesQ):
    """The paper's network (Mnih et al. 2015): conv 32@8x8/4 → 64@4x4/2 → 64@3x3/1 → 512 → Q."""

    CONV, HIDDEN = ((32, 8, 4), (64, 4, 2), (64, 3, 1)), 512


class SmallCNNQ(_FramesQ):
    """Frames (B, k, S, S) → conv 16@5x5/4 → conv 32@3x3/2 → conv 32@3x3/2 → 128 → Q: for S = 84 the
    maps are 20x20, 9x9 and 4x4 (1.2 M multiply-adds against the Nature CNN's 9.6 M)."""

    CONV, HIDDEN = ((16, 5, 4), (32, 3, 2), (32, 3, 2)), 128


FRAME_NETS = {"cnn": NatureCNNQ, "cnn_small": SmallCNNQ}  # networks of stacked camera frames


def make_q_network(network: str, obs_shape: tuple, n_actions: int, *, n_states: int | None = None,
                   frame_stack: int = 4, mlp_hidden: tuple[int, ...] = (256, 256)) -> nn.Module:
    """The network a config names, for one env observation of shape ``obs_shape``."""
    if network == "table":
        if n_states is None:
            raise ValueError("network 'table' needs n_states (a Discrete observation space)")
        return TableQ(n_states, n_actions)
    if network == "mlp":
        if len(obs_shape) != 1:
            raise ValueError(f"network 'mlp' needs (D,) observations, got obs_shape {obs_shape}")
        return MLPQ(int(obs_shape[0]), n_actions, mlp_hidden, n_frames=frame_stack)
    if network in FRAME_NETS:
        if len(obs_shape) != 2 or obs_shape[0] != obs_shape[1]:
            raise ValueError(f"network {network!r} needs square (H, W) frames, got obs_shape {obs_shape}")
        return FRAME_NETS[network](frame_stack, n_actions, int(obs_shape[0]))
    raise ValueError(f"network must be one of {(*FRAME_NETS, 'mlp', 'table')}, got {network!r}")


MAX_PARAMETERS = 200_000_000  # ~0.8 GB of float32: far above any network here, far below what a file can ask


def parameter_count(network: str, obs_shape: tuple, n_actions: int, n_states: int | None, frame_stack: int,
                    mlp_hidden: tuple[int, ...]) -> int:
    """How many parameters :func:`make_q_network` would allocate, computed without allocating them."""
    if network == "table":
        return int(n_states or 0) * int(n_actions)
    if network == "mlp":
        widths = [int(obs_shape[0]) * int(frame_stack) if obs_shape else 0, *map(int, mlp_hidden), int(n_actions)]
        return sum((a + 1) * b for a, b in zip(widths, widths[1:]))
    if network == "cnn":
        size = int(obs_shape[0]) if obs_shape else 0
        side = (((size - 8) // 4 + 1 - 4) // 2 + 1) - 2  # after the three convolutions
        conv = (8 * 8 * int(frame_stack) + 1) * 32 + (4 * 4 * 32 + 1) * 64 + (3 * 3 * 64 + 1) * 64
        return conv + (64 * max(side, 0) ** 2 + 1) * 512 + (512 + 1) * int(n_actions)
    if network == "cnn_small":
        size = int(obs_shape[0]) if obs_shape else 0
        side = (((size - 5) // 4 + 1 - 3) // 2 + 1 - 3) // 2 + 1  # after the three convolutions
        conv = (5 * 5 * int(frame_stack) + 1) * 16 + (3 * 3 * 16 + 1) * 32 + (3 * 3 * 32 + 1) * 32
        return conv + (32 * max(side, 0) ** 2 + 1) * 128 + (128 + 1) * int(n_actions)
    return 0


def q_network_from_kwargs(net_kwargs: dict) -> nn.Module:
    """The network of a checkpoint's ``net_kwargs`` (what :class:`nac_ros.learning.learner.Learner`
    records). A file that asks for more than MAX_PARAMETERS is refused before anything is allocated."""
    kw = dict(net_kwargs)
    count = parameter_count(kw["network"], tuple(kw["obs_shape"]), kw["n_actions"], kw["n_states"],
                            kw["frame_stack"], tuple(kw["mlp_hidden"]))
    if count > MAX_PARAMETERS:
        raise ValueError(f"the network asks for {count:.3g} parameters, more than the {MAX_PARAMETERS:.0e} allowed")
    return make_q_network(kw.pop("network"), tuple(kw.pop("obs_shape")), kw.pop("n_actions"),
                          n_states=kw.pop("n_states"), frame_stack=kw.pop("frame_stack"),
                          mlp_hidden=tuple(kw.pop("mlp_hidden")))
