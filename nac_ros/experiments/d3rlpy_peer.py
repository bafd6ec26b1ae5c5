"""d3rlpy (an optional extra, requirements-d3rlpy.txt) as a peer: DiscreteCQL and DiscreteBC trained on the
demonstrations a ``nac-train`` cell reads, with the settings of our quick preset where d3rlpy has them
(MLP layers, batch, gamma, target period, Adam with gradient clip 10, the same number of updates), scored
by our own greedy evaluator on the same episodes. Offline only: d3rlpy's methods are not fine-tuned here.

The demonstrations go in as d3rlpy episodes with explicit terminals and timeouts; d3rlpy keeps
``s_0..s_{T-1}`` of each episode, so the last step of an episode that was cut off at its time limit
bootstraps from a zero observation there (d3rlpy's rule), where our learner bootstraps from ``s_T``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from nac_ros.learning.config import LearnerConfig

PEER_METHODS = {"d3rlpy_cql": "DiscreteCQL", "d3rlpy_bc": "DiscreteBC"}
INSTALL_HINT = ("d3rlpy is an optional extra: pip install --no-deps -r requirements-d3rlpy.txt "
                "(--no-deps keeps this gymnasium; see the file)")


def have_d3rlpy() -> bool:
    """Whether the extra is installed (without importing it: d3rlpy imports gym, which warns on import)."""
    import importlib.util

    return importlib.util.find_spec("d3rlpy") is not None


def mdp_dataset(episodes):
    """Our episodes (``observations`` s_0..s_T, ``actions``, ``rewards``, ``terminated``, ``truncated``) as a
    d3rlpy ``MDPDataset`` with a terminal or a timeout on each episode's last step."""
    import d3rlpy

    obs, act, rew, term, timeout = [], [], [], [], []
    for ep in episodes:
        t = len(ep.actions)
        obs.append(np.asarray(ep.observations[:t], dtype=np.float32))
        act.append(np.asarray(ep.actions, dtype=np.int64))
        rew.append(np.asarray(ep.rewards, dtype=np.float32))
        flags = np.zeros(t, dtype=np.float32)
        done = flags.copy()
        if ep.terminated:
            flags[-1] = 1.0
        else:
            done[-1] = 1.0  # a time limit or the end of the recording
        term.append(flags)
        timeout.append(done)
    return d3rlpy.dataset.MDPDataset(np.concatenate(obs), np.concatenate(act), np.concatenate(rew)[:, None],
                                     np.concatenate(term), timeouts=np.concatenate(timeout),
                                     action_space=d3rlpy.constants.ActionSpace.DISCRETE)


def build_algo(method: str, cfg: LearnerConfig, n_actions: int):
    """The d3rlpy algorithm with our config's matching settings."""
    import d3rlpy

    encoder = d3rlpy.models.VectorEncoderFactory(hidden_units=list(cfg.mlp_hidden))
    optim = d3rlpy.optimizers.AdamFactory(clip_grad_norm=cfg.grad_clip)
    device = "cuda:0" if cfg.device.startswith("cuda") else False
    if method == "d3rlpy_cql":
        conf = d3rlpy.algos.DiscreteCQLConfig(learning_rate=cfg.lr_start, batch_size=cfg.batch_size, gamma=cfg.gamma,
                                              target_update_interval=cfg.target_update_interval,
                                              encoder_factory=encoder, optim_factory=optim)
    elif method == "d3rlpy_bc":
        conf = d3rlpy.algos.DiscreteBCConfig(learning_rate=cfg.lr_start, batch_size=cfg.batch_size,
                                             encoder_factory=encoder, optim_factory=optim)
    else:
        raise ValueError(f"unknown d3rlpy method {method!r}; known: {sorted(PEER_METHODS)}")
    return conf.create(device=device)


class GreedyActions(nn.Module):
    """A d3rlpy algorithm as the ``q_net`` our evaluator calls: one-hot of its greedy action (argmax is
    all the evaluator takes)."""

    def __init__(self, algo, n_actions: int):
        super().__init__()
        self.algo, self.n_actions = algo, n_actions

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        actions = self.algo.predict(obs.detach().cpu().numpy().astype(np.float32))
        return torch.nn.functional.one_hot(torch.as_tensor(actions, dtype=torch.int64), self.n_actions).float()


@dataclass
class PeerRun:
    algo: object
    policy: GreedyActions


def fit_peer(method: str, cfg: LearnerConfig, episodes, n_actions: int, progress: bool = True) -> PeerRun:
    """Train ``method`` for ``cfg.pretrain_updates`` updates on ``episodes`` (seeded by ``cfg.seed``)."""
    import d3rlpy

    d3rlpy.seed(cfg.seed)
    torch.set_num_threads(cfg.cpu_threads)  # as our learner does
    torch.manual_seed(cfg.seed)
    dataset = mdp_dataset(episodes)
    algo = build_algo(method, cfg, n_actions)
    algo.fit(dataset, n_steps=cfg.pretrain_updates, n_steps_per_epoch=cfg.pretrain_updates,
             logger_adapter=d3rlpy.logging.NoopAdapterFactory(), show_progress=progress, save_interval=10 ** 9)
    return PeerRun(algo, GreedyActions(algo, n_actions))
