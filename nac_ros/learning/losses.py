"""One loss per method: ``loss(batch, q_net, target_net, cfg) -> {"loss": total, <named terms>...}``.

All targets come from :mod:`nac_ros.learning.targets`. Squared errors are ``1/2 (x - target)^2`` so that the
autograd gradient is exactly the paper's ``grad Q (Q - Q̂)``; the gradient clip (10) bounds big steps.
Which loss a method uses in each phase, how it explores and how it uses demonstrations after
pretraining is the :data:`METHODS` table at the bottom.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from nac_ros.learning import targets
from nac_ros.learning.batch import Batch, SequenceBatch
from nac_ros.learning.config import LearnerConfig

Terms = dict[str, torch.Tensor]


def _q_sa(q: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    return q.gather(-1, action.unsqueeze(-1)).squeeze(-1)


def nac_loss(batch: Batch, q_net: nn.Module, target_net: nn.Module, cfg: LearnerConfig,
             importance_weighted: bool = False) -> Terms:
    """NAC (paper eq. 8-9): actor (grad Q(s,a) - grad V_Q(s)) (Q(s,a) - Q̂) + critic grad 1/2 (V_Q(s) - V̂)^2."""
    q = q_net(batch.obs)
    q_sa = _q_sa(q, batch.action)
    v_q = targets.soft_value(q, cfg.alpha)
    if cfg.nac_n_step > 1:  # the batch was sampled with n-step fields (Learner: method n_step)
        q_hat = targets.nstep_q_hat(batch, target_net, cfg.alpha, "soft")
    else:
        q_hat = targets.q_hat(batch, target_net, cfg.gamma, cfg.alpha, "soft")
    v_hat = targets.v_hat(batch, q_hat, target_net, cfg.alpha, cfg.nac_v_hat, cfg.nac_v_hat_mix)
    td = (q_sa - q_hat).detach()
    # The one difference from soft Q: "- v_q" in the actor's first factor (the normalisation, sec. 3.2).
    # The appendix's derivation carries a factor 1/alpha on it (nac_actor_scale = "inv_alpha").
    actor_scale = 1.0 / cfg.alpha if cfg.nac_actor_scale == "inv_alpha" else 1.0
    actor = actor_scale * (q_sa - v_q) * td
    critic = 0.5 * (v_q - v_hat) ** 2
    weight = torch.ones_like(td)
    if importance_weighted:
        weight = targets.importance_weight(q.detach(), batch.action, batch.behaviour_prob, cfg.alpha, cfg.is_clip)
    actor_loss, critic_loss = (weight * actor).mean(), (weight * critic).mean()
    terms = {"loss": actor_loss + critic_loss, "actor_loss": actor_loss, "critic_loss": critic_loss,
             "td_error": td.abs().mean(), "entropy": targets.soft_entropy(q.detach(), cfg.alpha).mean()}
    if cfg.takeover_replaced == "lower":
        terms["takeover_loss"] = takeover_margin_loss(q, q_sa, batch.replaced_action, cfg.takeover_margin)
        terms["loss"] = terms["loss"] + terms["takeover_loss"]
    if importance_weighted:
        terms["is_weight"] = weight.mean()
    return terms


def takeover_margin_loss(q: torch.Tensor, q_sa: torch.Tensor, replaced: torch.Tensor, margin: float) -> torch.Tensor:
    """max(0, Q(s, a_replaced) + margin - Q(s, a_person)) on the steps of a takeover that replaced another
    action (``replaced >= 0``), 0 elsewhere; mean over the batch (DQfD's margin loss on one pair)."""
    has = (replaced >= 0) & (replaced < q.shape[1])  # an index past the actions (a hostile replay file): none
    q_replaced = _q_sa(q, replaced.clamp(0, q.shape[1] - 1))
    return (has.float() * torch.relu(q_replaced + margin - q_sa)).mean()


def nac_is_loss(batch: Batch, q_net: nn.Module, target_net: nn.Module, cfg: LearnerConfig) -> Terms:
    """NAC weighted by beta = min(pi_Q(a|s) / mu(a|s), c) on both terms (paper sec. 3.1)."""
    return nac_loss(batch, q_net, target_net, cfg, importance_weighted=True)


def soft_q_loss(batch: Batch, q_net: nn.Module, target_net: nn.Module, cfg: LearnerConfig) -> Terms:
    """Soft Q-learning (paper eq. 7): grad Q(s,a) (Q(s,a) - r - gamma V_Q'(s'))."""
    q_sa = _q_sa(q_net(batch.obs), batch.action)
    q_hat = targets.q_hat(batch, target_net, cfg.gamma, cfg.alpha, "soft")
    td_loss = (0.5 * (q_sa - q_hat) ** 2).mean()
    return {"loss": td_loss, "td_loss": td_loss, "td_error": (q_sa - q_hat).detach().abs().mean()}


def dqn_loss(batch: Batch, q_net: nn.Module, target_net: nn.Module, cfg: LearnerConfig) -> Terms:
    """DQN: grad Q(s,a) (Q(s,a) - r - gamma max_a' Q'(s',a'))."""
    q_sa = _q_sa(q_net(batch.obs), batch.action)
    q_hat = targets.q_hat(batch, target_net, cfg.gamma, cfg.alpha, "hard")
    td_loss = (0.5 * (q_sa - q_hat) ** 2).mean()
    return {"loss": td_loss, "td_loss": td_loss, "td_error": (q_sa - q_hat).detach().abs().mean()}


def dqfd_loss(batch: Batch, q_net: nn.Module, target_net: nn.Module, cfg: LearnerConfig) -> Terms:
    """DQfD (Hester et al. 2018): 1-step TD + lambda1 n-step TD + lambda2 margin loss on demos + lambda3 L2.

    Margin loss ``max_a [Q(s,a) + l(a_E, a)] - Q(s, a_E)`` with ``l = margin`` for ``a != a_E``, applied to
    demonstration samples only (averaged over the whole batch, zero for online samples).
    """
    q = q_net(batch.obs)
    q_sa = _q_sa(q, batch.action)
    td_loss = (0.5 * (q_sa - targets.q_hat(batch, target_net, cfg.gamma, cfg.alpha, "hard")) ** 2).mean()
    nstep_loss = (0.5 * (q_sa - targets.nstep_q_hat(batch, target_net, cfg.alpha, "hard")) ** 2).mean()
    margins = torch.full_like(q, cfg.dqfd_margin).scatter(1, batch.action[:, None], 0.0)
    supervised_loss = (batch.is_demo * ((q + margins).max(dim=1).values - q_sa)).mean()
    l2_loss = sum((p ** 2).sum() for p in q_net.parameters())
    loss = (td_loss + cfg.dqfd_nstep_weight * nstep_loss + cfg.dqfd_supervised_weight * supervised_loss
            + cfg.dqfd_l2 * l2_loss)
    return {"loss": loss, "td_loss": td_loss, "nstep_td_loss": nstep_loss, "supervised_loss": supervised_loss,
            "l2_loss": l2_loss}


def bc_loss(batch: Batch, q_net: nn.Module, target_net: nn.Module, cfg: LearnerConfig) -> Terms:
    """Behaviour cloning: cross-entropy of softmax(Q(s, .)) against the demonstrated action."""
    ce = F.cross_entropy(q_net(batch.obs), batch.action)
    return {"loss": ce, "bc_loss": ce}


def pcl_loss(batch: SequenceBatch, q_net: nn.Module, target_net: nn.Module | None, cfg: LearnerConfig) -> Terms:
    """Soft path consistency (Nachum et al. 2017) on sub-trajectories s_0..s_d, Q-parametrised:

      C = -V_Q(s_0) + gamma^d V(s_d) + sum_{t<d} gamma^t (r_t - alpha log pi_Q(a_t|s_t)),
      alpha log pi_Q(a|s) = Q(s,a) - V_Q(s);   loss = 1/2 C^2.

    ``V(s_d)`` comes from the target network (PCL) or the online one with gradient (``target_net=None``:
    PCL-R); it is 0 if the sub-trajectory ends in a true terminal.
    """
    b, length = batch.action.shape
    obs_flat = batch.obs.reshape(b * (length + 1), *batch.obs.shape[2:])
    q = q_net(obs_flat).reshape(b, length + 1, -1)
    v = targets.soft_value(q, cfg.alpha)  # (B, L+1)
    q_sa = _q_sa(q[:, :length], batch.action)  # (B, L)
    discounts = cfg.gamma ** torch.arange(length, dtype=v.dtype, device=v.device)
    path = (batch.mask * discounts * (batch.reward - (q_sa - v[:, :length]))).sum(dim=1)
    if target_net is None:
        v_end = v.gather(1, batch.last_index[:, None]).squeeze(1)
    else:
        with torch.no_grad():
            last_obs = batch.obs[torch.arange(b, device=batch.obs.device), batch.last_index]
            v_end = targets.soft_value(target_net(last_obs), cfg.alpha)
    d = batch.mask.sum(dim=1)
    consistency = -v[:, 0] + (cfg.gamma ** d) * (1.0 - batch.terminated) * v_end + path
    pcl = (0.5 * consistency ** 2).mean()
    return {"loss": pcl, "pcl_loss": pcl, "consistency_error": consistency.detach().abs().mean()}


def pcl_r_loss(batch: SequenceBatch, q_net: nn.Module, target_net: nn.Module | None, cfg: LearnerConfig) -> Terms:
    """PCL-R: path consistency without a target network (Nachum et al.'s original)."""
    return pcl_loss(batch, q_net, None, cfg)


@dataclass(frozen=True)
class Method:
    """How a method learns. ``exploration``: "softmax" samples pi_Q, "epsilon" is epsilon-greedy."""

    pretrain_loss: Callable
    online_loss: Callable
    exploration: str
    sequences: bool  # loss takes SequenceBatch (PCL) instead of Batch
    demo_fraction_online: float  # share of each finetuning batch drawn from the demo buffer
    n_step: int | str = 1  # >1: sample n-step fields; a str names the config field that holds n


# Demonstrations after pretraining: every method except DQfD follows Alg. 1 and learns from its own
# replay M only (demo_fraction_online = 0). DQfD keeps its demos for good (Hester et al.: they are never
# overwritten and keep the margin loss); without prioritised replay we mix a fixed 25% demo share per batch,
# as Ape-X DQfD does (Pohlen et al. 2018).
METHODS: dict[str, Method] = {
    "nac": Method(nac_loss, nac_loss, "softmax", False, 0.0, n_step="nac_n_step"),
    "nac_is": Method(nac_is_loss, nac_is_loss, "softmax", False, 0.0, n_step="nac_n_step"),
    "soft_q": Method(soft_q_loss, soft_q_loss, "softmax", False, 0.0),
    "dqn": Method(dqn_loss, dqn_loss, "epsilon", False, 0.0),
    "dqfd": Method(dqfd_loss, dqfd_loss, "epsilon", False, 0.25, n_step="dqfd_n_step"),
    "bc": Method(bc_loss, dqn_loss, "epsilon", False, 0.0),
    "pcl": Method(pcl_loss, pcl_loss, "softmax", True, 0.0),
    "pcl_r": Method(pcl_r_loss, pcl_r_loss, "softmax", True, 0.0),
}


def method_spec(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; known: {sorted(METHODS)}")
    return METHODS[name]
