"""Augmentation of sampled camera frames: DrQ's random shift (Kostrikov, Yarats & Fergus 2020, "Image
Augmentation Is All You Need"), the standard for pixel RL from few samples.

Rule
    Each stacked frame block (k, H, W) of a batch is padded by ``pad`` pixels on every side with copies of
    its edge, then cropped back to (H, W) at an offset drawn uniformly from 0..2·pad in each axis: the
    same shift for the k frames of one sample, another for every sample, and independent shifts for
    s and s' (DrQ's K = M = 1). Offsets come from the learner's numpy generator, so a run and its resume
    draw the same ones.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from nac_ros.learning.batch import Batch


def random_shift(frames: torch.Tensor, pad: int, rng: np.random.Generator) -> torch.Tensor:
    """``frames`` (B, k, H, W), each sample shifted by up to ``pad`` pixels (module docstring). Edge
    padding and the crop are one index look-up per axis (rows and columns clamped to the frame), so
    nothing larger than the batch is built."""
    if pad == 0 or frames.shape[0] == 0:
        return frames
    b, _, h, w = frames.shape
    dy, dx = (rng.integers(0, 2 * pad + 1, size=b) for _ in range(2))
    out = torch.empty_like(frames)
    for i in range(b):
        rows = torch.arange(h).add_(int(dy[i]) - pad).clamp_(0, h - 1)
        cols = torch.arange(w).add_(int(dx[i]) - pad).clamp_(0, w - 1)
        out[i] = frames[i].index_select(1, rows).index_select(2, cols)
    return out


def shift_batch(batch: Batch, pad: int, rng: np.random.Generator) -> Batch:
    """A batch of frame stacks with s, s' and the n-step s' each shifted on their own (a 1-step batch's
    n-step s' is its s', and stays so)."""
    next_obs = random_shift(batch.next_obs, pad, rng)
    one_step = batch.nstep_next_obs is batch.next_obs or torch.equal(batch.nstep_next_obs, batch.next_obs)
    nstep_next = next_obs if one_step else random_shift(batch.nstep_next_obs, pad, rng)
    return replace(batch, obs=random_shift(batch.obs, pad, rng), next_obs=next_obs, nstep_next_obs=nstep_next)
