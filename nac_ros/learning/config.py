"""One config dataclass per run, with the paper's defaults (appendix "Experiment Details"), plus presets.

The config is saved as ``config.json`` next to a run's results; :func:`config_from_dict` reads it back.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

# nac: the paper's method; nac_is: with truncated importance weights; soft_q / dqn: Q-learning with a soft /
# hard target; dqfd: Hester et al. 2018; bc: behaviour cloning, then its logits as the initial Q for DQN;
# pcl / pcl_r: path consistency learning with / without a target network.
METHODS = ("nac", "nac_is", "soft_q", "dqn", "dqfd", "bc", "pcl", "pcl_r")
NETWORKS = ("cnn", "cnn_small", "mlp", "table")
FRAME_NETWORKS = ("cnn", "cnn_small")  # networks of stacked camera frames (nac_ros/learning/nets.py)
# Augmentation of sampled frames (nac_ros/learning/augment.py): "shift" is DrQ's random shift (Kostrikov et al.
# 2020): pad by augment_pad pixels (edge copies), crop back at a random offset, per sample, s and s' apart.
AUGMENTS = ("none", "shift")
OPTIMIZERS = ("adam", "sgd")
# NAC's critic target V̂(s) (nac_ros/learning/targets.py; docs/LEARNING.md, the estimator study):
# one_sample: Q̂(s,a) + alpha H(pi_Q'(.|s)), the paper's eq. 11 with the sampled action standing in for the
#   expectation; target_soft: V_Q'(s), that expectation taken exactly through the target network;
# mix: (1 - w) one_sample + w target_soft, w = nac_v_hat_mix.
V_HAT_ESTIMATORS = ("one_sample", "target_soft", "mix")
# What NAC does with the policy's action a person's takeover replaced (coached bags, nac-loop coach): nothing
# (HG-DAgger: the takeover is a demonstration like any other) or "lower": a margin loss puts its Q value below
# the person's action's by takeover_margin (PVP's proxy values, Peng et al. 2023, in NAC's own value scale).
TAKEOVER_REPLACED = ("none", "lower")
ACTOR_SCALES = ("one", "inv_alpha")  # NAC's actor term as in eq. 9 (1) or in the appendix's derivation (1/alpha)


@dataclass
class LearnerConfig:
    method: str = "nac"
    seed: int = 0
    # --- soft optimality (paper: alpha = 0.1 for every method with an entropy term, gamma = 0.99)
    alpha: float = 0.1
    gamma: float = 0.99
    # --- network
    network: str = "cnn"  # Nature CNN on 4 stacked 84x84 frames; "cnn_small" the CPU-sized one; "mlp" for
    # state vectors; "table" for grids
    mlp_hidden: tuple[int, ...] = (256, 256)
    frame_stack: int = 4  # camera frames stacked (cnn, cnn_small)
    state_history: int = 1  # mlp: the last k state vectors stacked, oldest first (a driver who taps keys
    # acts on what the car did over the last steps, not on one state: docs/LEARNING.md, the driving study)
    # --- optimisation (paper appendix): lr 1e-4 annealed linearly to 5e-5 over the first tenth, clip 10
    optimizer: str = "adam"  # the paper does not name one; "sgd" for tables (docs/ARCHITECTURE.md, Adam-on-a-table pitfall)
    lr_start: float = 1e-4
    lr_end: float = 5e-5
    lr_anneal_fraction: float = 0.1  # of all updates (pretraining + finetuning)
    grad_clip: float = 10.0  # max global gradient norm
    batch_size: int = 32
    target_update_interval: int = 10_000  # T, in updates (a hard copy every T updates, the paper's)
    target_tau: float = 0.0  # > 0: Polyak averaging theta' <- (1 - tau) theta' + tau theta after every update instead
    augment: str = "none"  # frames of every sampled batch: "none" or "shift" (AUGMENTS)
    augment_pad: int = 4  # "shift": pixels of padding, so offsets of -pad..pad (DrQ: 4 for 84x84)
    # --- data
    replay_capacity: int = 1_000_000
    image_fit: str = "center_crop"  # pixels: how camera frames were made square (nac_ros/bags/images.py);
    # policy_node and nac-export apply the run's own rule, so acting sees the pixels training saw
    # --- phases (paper Alg. 1): k updates on demonstrations, then one update per environment step
    pretrain_updates: int = 100_000  # k
    online_steps: int = 1_000_000
    updates_per_step: float = 1.0  # updates per environment step while finetuning (Alg. 1: one)
    num_envs: int = 1  # environments collecting in parallel processes while finetuning (and evaluating)
    learning_starts: int = 1_000  # online transitions collected before finetuning updates start
    demo_fraction_online: float | None = None  # share of each finetuning batch from the demos; None = method default
    epsilon: float = 0.01  # epsilon-greedy for Q methods while finetuning (paper: constant 0.01)
    # --- method-specific
    nac_v_hat: str = "one_sample"  # NAC / NAC+IS critic target, one of V_HAT_ESTIMATORS
    nac_v_hat_mix: float = 0.5  # nac_v_hat "mix": the weight of target_soft (1 - it: of one_sample)
    nac_n_step: int = 1  # NAC / NAC+IS: Q̂ (and the V̂ built on it) from n-step returns of the stored trajectory
    nac_actor_scale: str = "one"  # one of ACTOR_SCALES
    is_clip: float = 10.0  # c in beta = min(pi_Q/mu, c) (NAC+IS)
    takeover_replaced: str = "none"  # NAC: one of TAKEOVER_REPLACED
    takeover_margin: float = 0.8  # "lower": Q(s, replaced) <= Q(s, person's) - this (DQfD's margin)
    dqfd_margin: float = 0.8
    dqfd_n_step: int = 10
    dqfd_nstep_weight: float = 1.0  # lambda_1 (Hester et al.)
    dqfd_supervised_weight: float = 1.0  # lambda_2
    dqfd_l2: float = 1e-5  # lambda_3
    pcl_rollout: int = 10  # sub-trajectory length d
    # --- evaluation, logging, checkpoints
    eval_interval: int = 10_000  # updates (pretraining) / environment steps (finetuning); 0 = off
    eval_episodes: int = 10
    eval_max_steps: int | None = None  # cap on an evaluation episode's length (None: the env's own limit)
    log_interval: int = 100  # updates between loss log rows
    checkpoint_interval: int = 10_000  # updates (pretraining) / env steps, at an episode end (finetuning); 0 = off
    device: str = "cpu"
    torch_threads: int = 0  # torch's CPU threads; 0: one for the MLP and the table (more only contend), all cores for the CNN
    progress: bool = True  # tqdm progress bar
    tensorboard: bool = True

    def __post_init__(self) -> None:
        self.mlp_hidden = tuple(int(h) for h in self.mlp_hidden)
        self.validate()

    def validate(self) -> None:
        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"LearnerConfig.{name} {what}, got {getattr(self, name)!r}")

        need(self.method in METHODS, "method", f"must be one of {METHODS}")
        need(self.network in NETWORKS, "network", f"must be one of {NETWORKS}")
        need(self.augment in AUGMENTS, "augment", f"must be one of {AUGMENTS}")
        need(self.augment == "none" or self.network in FRAME_NETWORKS, "augment",
             f"shifts camera frames: needs a network of frames {FRAME_NETWORKS}")
        need(0 <= self.augment_pad <= 16, "augment_pad", "must be in 0..16")
        need(self.optimizer in OPTIMIZERS, "optimizer", f"must be one of {OPTIMIZERS}")
        need(self.nac_v_hat in V_HAT_ESTIMATORS, "nac_v_hat", f"must be one of {V_HAT_ESTIMATORS}")
        need(0 <= self.nac_v_hat_mix <= 1, "nac_v_hat_mix", "must be in [0, 1]")
        need(self.nac_actor_scale in ACTOR_SCALES, "nac_actor_scale", f"must be one of {ACTOR_SCALES}")
        need(0 <= self.target_tau <= 1, "target_tau", "must be in [0, 1] (0: hard copies every target_update_interval)")
        need(self.alpha > 0, "alpha", "must be > 0")
        need(0 <= self.gamma <= 1, "gamma", "must be in [0, 1]")
        need(self.lr_start > 0 and self.lr_end > 0, "lr_start", "and lr_end must be > 0")
        need(0 <= self.lr_anneal_fraction <= 1, "lr_anneal_fraction", "must be in [0, 1]")
        need(self.grad_clip > 0, "grad_clip", "must be > 0")
        for name in ("batch_size", "target_update_interval", "replay_capacity", "frame_stack", "num_envs",
                     "dqfd_n_step", "nac_n_step", "pcl_rollout", "eval_episodes", "log_interval"):
            need(getattr(self, name) >= 1, name, "must be >= 1")
        for name in ("pretrain_updates", "online_steps", "learning_starts", "eval_interval", "checkpoint_interval",
                     "torch_threads"):
            need(getattr(self, name) >= 0, name, "must be >= 0")
        need(1 <= self.state_history <= 8, "state_history", "must be 1..8 state vectors")
        need(self.demo_fraction_online is None or 0 <= self.demo_fraction_online <= 1,
             "demo_fraction_online", "must be None or in [0, 1]")
        need(self.updates_per_step > 0, "updates_per_step", "must be > 0")
        need(0 <= self.epsilon <= 1, "epsilon", "must be in [0, 1]")
        need(self.is_clip > 0, "is_clip", "must be > 0")
        need(self.takeover_replaced in TAKEOVER_REPLACED, "takeover_replaced", f"must be one of {TAKEOVER_REPLACED}")
        need(0 <= self.takeover_margin <= 100, "takeover_margin", "must be in [0, 100]")
        need(self.dqfd_margin >= 0 and self.dqfd_l2 >= 0, "dqfd_margin", "and dqfd_l2 must be >= 0")
        need(self.eval_max_steps is None or self.eval_max_steps >= 1, "eval_max_steps", "must be None or >= 1")

    @property
    def cpu_threads(self) -> int:
        """The torch CPU threads this run uses (``torch_threads``, or its default rule)."""
        import os

        if self.torch_threads > 0:
            return self.torch_threads
        return max(1, os.cpu_count() or 1) if self.network in FRAME_NETWORKS else 1

    @property
    def total_updates(self) -> int:
        """Updates over both phases (the lr schedule's horizon)."""
        return self.pretrain_updates + int(max(0, self.online_steps - self.learning_starts) * self.updates_per_step)

    def to_dict(self) -> dict:
        return asdict(self)

    def save_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")


def config_from_dict(d: dict) -> LearnerConfig:
    d = dict(d)
    if "train_freq" in d:  # runs from before updates_per_step: one update every train_freq steps
        d["updates_per_step"] = 1.0 / d.pop("train_freq")
    known = {f.name for f in fields(LearnerConfig)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown LearnerConfig fields {sorted(unknown)}")
    return LearnerConfig(**d)


def _fits(value, type_name: str):
    """``value`` (parsed JSON) as the field type ``type_name`` (its annotation), or raise TypeError."""
    base, _, optional = type_name.partition(" | ")
    if value is None and optional == "None":
        return None
    if base == "bool" and isinstance(value, bool):
        return value
    if not isinstance(value, bool):
        if base == "int" and isinstance(value, int):
            return value
        if base == "float" and isinstance(value, (int, float)):
            return float(value)
        if base == "str" and isinstance(value, str):
            return value
        if base.startswith("tuple") and isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool)
                                                                        for v in value):
            return tuple(value)
    raise TypeError(type_name)


def parse_overrides(items: list[str]) -> dict:
    """``["alpha=1", "nac_v_hat=target_soft", "mlp_hidden=[64,64]"]`` -> typed ``LearnerConfig`` overrides.

    A value is read as JSON (numbers, ``true``, ``null``, lists) and otherwise kept as a string; the field
    must exist and the value must fit its type. ValueError names the item that is wrong (the config's own
    validation then checks ranges)."""
    types = {f.name: str(f.type) for f in fields(LearnerConfig)}
    out: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE")
        if key not in types:
            raise ValueError(f"--set {item!r}: LearnerConfig has no field {key!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        try:
            out[key] = _fits(value, types[key])
        except TypeError:
            raise ValueError(f"--set {item!r}: {key} must be {types[key]}") from None
    return out


def load_config_json(path: str | Path) -> LearnerConfig:
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"config file {str(p)!r} is not readable JSON: {e}") from e
    return config_from_dict(d)


# ---------------------------------------------------------------- presets


def paper_config(method: str = "nac", **overrides) -> LearnerConfig:
    """The paper's TORCS settings (Nature CNN, 1M replay, T = 10k): for a GPU, not these 2 CPU cores."""
    return replace(LearnerConfig(method=method), **overrides)


def track_state_config(method: str = "nac", **overrides) -> LearnerConfig:
    """A CPU-sized preset for the track with state observations (MLP): minutes, not days."""
    base = LearnerConfig(method=method, network="mlp", mlp_hidden=(128, 128), frame_stack=1, lr_start=1e-3,
                         lr_end=5e-4, replay_capacity=100_000, target_update_interval=500, pretrain_updates=3_000,
                         online_steps=0, learning_starts=500, eval_interval=0, eval_episodes=3,
                         checkpoint_interval=0)
    return replace(base, **overrides)


GRIDWORLD_GAMMA = 0.6
DEFAULT_MAP_DEMO_STEPS = 12  # sim/maps/minecraft.txt: the demonstrated route round the lake


def gridworld_alpha(demo_steps: int, gamma: float = GRIDWORLD_GAMMA, demo_return: float = 1.0,
                    n_actions: int = 4) -> float:
    """The grid world's entropy weight, from the demonstrations alone: ``alpha * ln(k) = R * gamma^(L-1)``.

    ``R * gamma^(L-1)`` is the discounted return of the demonstrations (reward ``R`` after ``L`` steps) and so
    the value a table learns for the demonstrated action at the start; ``alpha * ln k`` is the soft value of
    acting uniformly at random for one step. Equal, they give the demonstrated action the same pull at the start
    (in units of alpha) however long the demonstrated route is; at gamma = 0.6 they make never-visited grass next
    to the start look gamma / (1 - gamma) = 1.5 times as good as the demonstrations (so pi_Q leaves them) and keep
    the entropy of wandering, ``alpha ln k / (1 - gamma)``, below the return of any shorter route (2 steps
    shorter at least: gamma^2 / (1 - gamma) = 0.9 < 1). Chosen before the generated evaluation maps were run;
    docs/LEARNING.md has what it achieves and where it fails."""
    if demo_steps < 1:
        raise ValueError(f"demo_steps must be >= 1, got {demo_steps}")
    if not 0 < gamma <= 1 or demo_return <= 0 or n_actions < 2:
        raise ValueError(f"need 0 < gamma <= 1, demo_return > 0 and n_actions >= 2, got {gamma}, {demo_return}, "
                         f"{n_actions}")
    return float(demo_return * gamma ** (demo_steps - 1) / math.log(n_actions))


def gridworld_config(method: str = "nac", demo_steps: int = DEFAULT_MAP_DEMO_STEPS, demo_return: float = 1.0,
                     **overrides) -> LearnerConfig:
    """Tabular Q with plain SGD for toy Minecraft: gamma = 0.6 and alpha from :func:`gridworld_alpha` for
    demonstrations of ``demo_steps`` steps with return ``demo_return`` (the default map's: alpha = 0.00262),
    unless ``alpha`` is given. Not the paper's TORCS alpha = 0.1, gamma = 0.99: with a table, pi_Q-sampling
    only explores a route the demonstrations never took if the demonstrated action's value at the start is a
    few alpha, yet the entropy of wandering, alpha ln4 / (1 - gamma), must stay below the goal's discounted
    reward; with gamma = 0.99 no alpha does both (docs/LEARNING.md has the numbers)."""
    gamma = overrides.pop("gamma", GRIDWORLD_GAMMA)
    alpha = overrides.pop("alpha", None)
    if alpha is None:
        alpha = gridworld_alpha(demo_steps, gamma, demo_return)
    base = LearnerConfig(method=method, network="table", frame_stack=1, optimizer="sgd", alpha=alpha, gamma=gamma,
                         lr_start=0.5, lr_end=0.5, batch_size=32, target_update_interval=50,
                         replay_capacity=100_000, pretrain_updates=2_000, online_steps=10_000, learning_starts=32,
                         eval_interval=0, eval_episodes=1, checkpoint_interval=0, dqfd_n_step=10, pcl_rollout=10,
                         log_interval=50, progress=False, tensorboard=False)
    return replace(base, **overrides)


TRAIN_PRESETS = ("quick", "paper")
# NAC on state observations as the driving study's rule chose it on 2026-12-22 (docs/LEARNING.md, "The driving
# study": chosen on its choice bags and seeds, judged on others): V̂ half one-sample, half target-soft. The
# paper's literal NAC is `--set nac_v_hat=one_sample`.
QUICK_STATE_NAC = {"nac_v_hat": "mix"}
QUICK_ONLINE_STEPS = 20_000  # fine-tuning long enough to judge the paper's fine-tuning claims (docs/LEARNING.md)


def train_preset(preset: str, obs: str, method: str = "nac") -> LearnerConfig:
    """``nac-train --preset``. ``paper``: the paper's hyperparameters (Nature CNN, 1M replay, T = 10k; for
    a GPU). ``quick``: CPU-sized budgets — state: an MLP, 5000 updates on the demos, then 20 000
    environment steps (100 episodes of the bundled bag's 200 steps) in 2 environment processes, greedy
    evaluations of 20 episodes every 2500 updates / steps (~6 min on 2 cores), NAC as the driving study
    chose it (``QUICK_STATE_NAC``); pixels: the Nature CNN on 4
    stacked frames, 1500 + 500 (~20 updates/s on 2 cores)."""
    if preset not in TRAIN_PRESETS:
        raise ValueError(f"preset must be one of {TRAIN_PRESETS}, got {preset!r}")
    if obs not in ("pixels", "state"):
        raise ValueError(f"obs must be 'pixels' or 'state', got {obs!r}")
    if preset == "paper":
        return paper_config(method) if obs == "pixels" else paper_config(method, network="mlp", frame_stack=1)
    if obs == "state":
        chosen = QUICK_STATE_NAC if method == "nac" else {}
        return track_state_config(method, pretrain_updates=5000, online_steps=QUICK_ONLINE_STEPS, learning_starts=200,
                                  eval_interval=2500, eval_episodes=20, checkpoint_interval=2500, num_envs=2, **chosen)
    return paper_config(method, replay_capacity=50_000, target_update_interval=500, pretrain_updates=1500,
                        online_steps=500, learning_starts=200, eval_interval=500, eval_episodes=2,
                        checkpoint_interval=500, lr_start=2.5e-4, lr_end=1e-4)
