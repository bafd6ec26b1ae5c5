"""Environments in parallel processes for fine-tuning and evaluation (Gymnasium's ``AsyncVectorEnv``).

The learner resets each sub-environment itself (``autoreset_mode=DISABLED`` with a reset mask), so that
every episode gets its own reset seed whatever environment runs it: a vector evaluation returns exactly
the returns of the same episodes run one after another.
"""
from __future__ import annotations

from typing import Callable

import gymnasium as gym
from gymnasium.vector import AutoresetMode


def make_vector_env(env_fn: Callable[[], gym.Env], num_envs: int) -> gym.vector.AsyncVectorEnv:
    """``num_envs`` copies of ``env_fn()`` in their own processes. They are forked ("spawn" would re-run
    the caller's main script, which a user's script without a ``__main__`` guard does not survive); each
    builds its own physics client after the fork and never touches torch."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    return gym.vector.AsyncVectorEnv([env_fn] * num_envs, context="fork", autoreset_mode=AutoresetMode.DISABLED)
