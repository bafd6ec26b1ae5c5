"""Wrappers around TrackEnv. Frame stacking is Gymnasium's own ``FrameStackObservation``.

The stacked pixels observation is ``(k, H, W)`` uint8 for mono8 (what nac_ros/batch.py expects:
``(B, k, H, W)``), the first frame of an episode repeated to fill the stack at reset.
Accessors such as ``env.track`` live on ``wrapped.unwrapped``.
"""
from __future__ import annotations

import gymnasium as gym
from gymnasium.wrappers import FrameStackObservation

DEFAULT_STACK = 4  # the paper's 4 stacked frames


def stack_frames(env: gym.Env, k: int = DEFAULT_STACK) -> gym.Env:
    """``env`` with its last ``k`` observations stacked on a new leading axis."""
    if int(k) != k or k < 1:
        raise ValueError(f"frame stack size k must be a positive integer, got {k!r}")
    return FrameStackObservation(env, int(k), padding_type="reset")
