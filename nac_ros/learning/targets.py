"""The one shared place for soft-optimality quantities and bootstrapped targets (paper sec. 2.2, 3.1).

  V_Q(s)    = alpha * logsumexp(Q(s, .) / alpha)
  pi_Q(a|s) = exp((Q(s, a) - V_Q(s)) / alpha)
  Q̂(s, a)  = r + gamma * V_Q'(s')            (target network Q'; no future on a true terminal,
                                              bootstrap on a time-limit truncation)
  V̂(s)     = Q̂(s, a) + alpha * H(pi_Q'(.|s))  "one_sample": the sampled action's Q̂ is the one-sample
                                              estimate of E_{a~pi_Q}[r + gamma V_Q'(s')] (no importance
                                              weight, as in the paper's final NAC) and the entropy is
                                              computed exactly from the target network;
           = V_Q'(s)                          "target_soft": the same expectation plus entropy taken
                                              exactly, through the target network's Q'(s, .)
                                              (E_{pi_Q'}[Q'(s, a)] + alpha H(pi_Q') = V_Q'(s)).
           = (1 - w) one_sample + w target_soft  "mix": the critic learns the demonstrations' returns in
                                              part (one_sample) and the target's own value in part.
  n-step    Q̂(s, a) = sum_{k<m} gamma^k r_{t+k} + gamma^m V_Q'(s_{t+m})  (m = n, or fewer at an episode end)

Targets are computed without gradient: the losses treat them as constants.
"""
from __future__ import annotations

import torch
from torch import nn

from nac_ros.learning.batch import Batch


def soft_value(q: torch.Tensor, alpha: float) -> torch.Tensor:
    """V_Q(s) over the last dim."""
    return alpha * torch.logsumexp(q / alpha, dim=-1)


def soft_policy(q: torch.Tensor, alpha: float) -> torch.Tensor:
    """pi_Q(.|s) = softmax(Q / alpha)."""
    return torch.softmax(q / alpha, dim=-1)


def soft_log_policy(q: torch.Tensor, alpha: float) -> torch.Tensor:
    """log pi_Q(.|s) = (Q - V_Q) / alpha."""
    return torch.log_softmax(q / alpha, dim=-1)


def soft_entropy(q: torch.Tensor, alpha: float) -> torch.Tensor:
    """H(pi_Q(.|s))."""
    logp = soft_log_policy(q, alpha)
    return -(logp.exp() * logp).sum(dim=-1)


def state_value(q: torch.Tensor, alpha: float, kind: str) -> torch.Tensor:
    """V(s) for a bootstrap: the soft value (``"soft"``) or the greedy max (``"hard"``)."""
    if kind == "soft":
        return soft_value(q, alpha)
    if kind == "hard":
        return q.max(dim=-1).values
    raise ValueError(f"value kind must be 'soft' or 'hard', got {kind!r}")


@torch.no_grad()
def q_hat(batch: Batch, target_net: nn.Module, gamma: float, alpha: float, kind: str = "soft") -> torch.Tensor:
    """Q̂(s, a) = r + gamma * (1 - terminated) * V'(s')."""
    v_next = state_value(target_net(batch.next_obs), alpha, kind)
    return batch.reward + gamma * (1.0 - batch.terminated) * v_next


@torch.no_grad()
def nstep_q_hat(batch: Batch, target_net: nn.Module, alpha: float, kind: str = "hard") -> torch.Tensor:
    """n-step target sum_{k<m} gamma^k r_{t+k} + gamma^m V'(s_{t+m}); nstep_discount is 0 after a terminal."""
    v_next = state_value(target_net(batch.nstep_next_obs), alpha, kind)
    return batch.nstep_return + batch.nstep_discount * v_next


@torch.no_grad()
def v_hat(batch: Batch, q_hat_sa: torch.Tensor, target_net: nn.Module, alpha: float,
          estimator: str = "one_sample", mix: float = 0.5) -> torch.Tensor:
    """V̂(s), by ``estimator`` (see the module docstring): ``one_sample`` Q̂(s, a) + alpha H(pi_Q'(.|s)),
    ``target_soft`` V_Q'(s), ``mix`` (1 - mix) one_sample + mix target_soft."""
    q_target = target_net(batch.obs)
    if estimator == "target_soft":
        return soft_value(q_target, alpha)
    one_sample = q_hat_sa + alpha * soft_entropy(q_target, alpha)
    if estimator == "one_sample":
        return one_sample
    if estimator == "mix":
        return (1.0 - mix) * one_sample + mix * soft_value(q_target, alpha)
    raise ValueError(f"V̂ estimator must be 'one_sample', 'target_soft' or 'mix', got {estimator!r}")


@torch.no_grad()
def importance_weight(q_s: torch.Tensor, action: torch.Tensor, behaviour_prob: torch.Tensor, alpha: float,
                      clip: float) -> torch.Tensor:
    """beta = min(pi_Q(a|s) / mu(a|s), c); mu must be known (not NaN) and > 0."""
    if torch.isnan(behaviour_prob).any():
        raise ValueError("behaviour_prob is NaN in the batch: importance weights need mu(a|s) for every sample")
    if (behaviour_prob <= 0).any():
        raise ValueError("behaviour_prob must be > 0 for every sampled action")
    pi_a = soft_policy(q_s, alpha).gather(1, action[:, None]).squeeze(1)
    return torch.clamp(pi_a / behaviour_prob, max=clip)
