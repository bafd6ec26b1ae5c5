"""The batch types that replay produces and every loss consumes (the contract between them).

All fields are torch tensors with leading batch dimension B. Observations keep their stored dtype
(uint8 frames for pixels, float32 for state vectors, int64 cell index for the grid world); the
network owns the conversion (pixels / 255).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch


class _Tensors:
    """What both batch types do with their tensor fields."""

    def to(self, device: torch.device | str):
        return type(self)(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def __len__(self) -> int:
        return int(self.action.shape[0])

    @classmethod
    def cat(cls, batches: list):
        """Concatenate batches (e.g. a demo sample and an online sample)."""
        return cls(**{f.name: torch.cat([getattr(b, f.name) for b in batches]) for f in fields(cls)})


@dataclass
class Batch(_Tensors):
    """One-step transitions ``(s, a, r, s', terminated, truncated)`` plus what some losses need."""

    obs: torch.Tensor  # (B, *obs_shape) — stacked frames (B, k, H, W) for pixels
    action: torch.Tensor  # (B,) int64
    reward: torch.Tensor  # (B,) float32
    next_obs: torch.Tensor  # (B, *obs_shape)
    terminated: torch.Tensor  # (B,) float32 1.0 = true terminal: no future value
    truncated: torch.Tensor  # (B,) float32 1.0 = time limit: bootstrap from next_obs
    behaviour_prob: torch.Tensor  # (B,) float32 μ(a|s) if known, NaN otherwise
    is_demo: torch.Tensor  # (B,) float32 1.0 = from the demonstration buffer
    replaced_action: torch.Tensor  # (B,) int64 the policy's action a person's takeover replaced; -1: none
    # n-step fields (DQfD); filled when sampled with n_step > 1, else equal to the 1-step ones.
    nstep_return: torch.Tensor  # (B,) Σ_{k<m} γ^k r_{t+k}, m = steps until n or episode end
    nstep_next_obs: torch.Tensor  # (B, *obs_shape) observation after those m steps
    nstep_discount: torch.Tensor  # (B,) γ^m, or 0.0 if the episode terminated within the m steps


@dataclass
class SequenceBatch(_Tensors):
    """Sub-trajectories of length up to L for path-consistency learning (PCL).

    ``mask[b, t] = 1`` for real steps; a sub-trajectory that hits an episode end is padded after it.
    ``obs[:, t]`` is the state before ``action[:, t]``; ``obs[:, L]`` the state after the last step.
    """

    obs: torch.Tensor  # (B, L+1, *obs_shape)
    action: torch.Tensor  # (B, L) int64
    reward: torch.Tensor  # (B, L) float32
    mask: torch.Tensor  # (B, L) float32
    terminated: torch.Tensor  # (B,) float32 1.0 = the sub-trajectory ends in a true terminal
    last_index: torch.Tensor  # (B,) int64 index t of obs[:, t] after the last real step
    is_demo: torch.Tensor  # (B,) float32
