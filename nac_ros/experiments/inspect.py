"""nac-inspect's scoring: which demonstrated steps NAC's soft advantage calls bad, and how well it does.

NAC learns from rewards, so after training on a bag its soft advantage of a demonstrated step,
``A(s, a) = Q(s, a) − V_Q(s) = α log π_Q(a|s)`` (nac_ros/learning/targets.py), says how much worse the
demonstrated action was than what the policy would do: 0 where the policy would surely have done the
same, very negative where it would almost never have. A step is **flagged** where ``A`` is below
``flag_below`` (−3: the demonstrated action costs more than 3 units of return against the policy's
soft value; a threshold on ``π_Q(a|s)`` itself would be meaningless at α = 0.1, where ``π_Q`` is
nearly greedy and gives most good-but-not-best actions < 1e-4); runs of flagged steps are the
episode's flagged stretches, an episode's **quality** is the share of its steps not flagged.

Checked against the truth: bags from ``nac-demos --corrupt`` mark each step whose action was the
demonstrator's deliberate worst-action draw (``mistake`` in the step record). :func:`auroc` and
:func:`precision_at` score any "suspicion" (higher = more suspect) against those marks: NAC's ``−A``,
and two baselines on the same bag — behaviour cloning's ``−log π_BC(a|s)`` and the step's ``−reward``.

:func:`drop_flagged` is what ``nac-train --drop-flagged`` trains on: the demonstrations without the
most suspect fraction of steps, each episode split where a step was taken out (the reader's rule
for a step without its observations).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from torch import nn
from tqdm import tqdm

from nac_ros.bags.images import ImageFormatError, convert_image
from nac_ros.bags.reader import DemoDataset
from nac_ros.bags.schema import stamp_ns
from nac_ros.experiments.inspect_files import FLAG_BELOW, WORST_N
from nac_ros.learning.config import FRAME_NETWORKS, LearnerConfig
from nac_ros.learning.learner import Learner
from nac_ros.learning.policy import load_policy
from nac_ros.learning.replay import ReplayBuffer
from nac_ros.learning.targets import soft_log_policy
from sim import actions
from sim.episode import Episode, true_runs

TOP_FRACTION = 0.10  # precision is measured on this most-suspect share of the steps
FRAME_PX = 168  # camera frames in the report are shown at most this wide (nearest-neighbour scaling)
_BATCH = 2048


class InspectError(ValueError):
    """Input nac-inspect cannot use (a policy of another kind, a bag too short); one line, names the file."""


@dataclass
class EpisodeScores:
    """One episode of the bag, scored step by step."""

    index: int  # position among the dataset's episodes
    source: str  # the bag it came from
    record_episode: int | None  # the sim's episode index from the step records (None: read by arrival)
    steps: np.ndarray  # (T,) step index within the recorded episode (by arrival: 0..T-1)
    stamps_ns: np.ndarray  # (T+1,) header stamps of the observations s_0 .. s_T
    actions: np.ndarray  # (T,) demonstrated actions
    rewards: np.ndarray  # (T,)
    advantage: np.ndarray  # (T,) A(s, a) = α log π_Q(a|s) <= 0
    policy_actions: np.ndarray  # (T,) argmax_a Q(s, a): what the policy would have done
    taken_prob: np.ndarray  # (T,) π_Q(a|s) of the demonstrated action
    policy_prob: np.ndarray  # (T,) π_Q of the policy's own action
    mistakes: np.ndarray | None  # (T,) bool ground truth, None where the bag does not say
    takeovers: np.ndarray | None = None  # (T,) bool: a person drove the step (a coached bag), None if not coached
    bc_logp: np.ndarray | None = None  # (T,) log π_BC(a|s), the baseline, if one was trained
    flags: np.ndarray = field(init=False)  # (T,) bool

    def __len__(self) -> int:
        return int(len(self.actions))

    def flag(self, flag_below: float) -> None:
        self.flags = self.advantage < flag_below

    @property
    def quality(self) -> float:
        """Share of the episode's steps that are not flagged (1 = the policy agrees with every step)."""
        return float(1.0 - self.flags.mean()) if len(self) else 1.0


# ------------------------------------------------------------------ training the scorer


def observation_space(data: DemoDataset) -> gym.Space:
    if data.obs_dtype == np.uint8:
        return gym.spaces.Box(0, 255, data.obs_shape, np.uint8)
    return gym.spaces.Box(-np.inf, np.inf, data.obs_shape, data.obs_dtype)


def train_on_bag(data: DemoDataset, cfg: LearnerConfig, out_dir: Path, env: gym.Env | None) -> nn.Module:
    """Train ``cfg.method`` on the demonstrations (then online in ``env`` if given and the config asks);
    ``out_dir`` gets the run's policy.pt, config.json, metrics.csv. Returns the trained Q network."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if env is None:
        cfg = replace(cfg, online_steps=0)
    cfg = replace(cfg, eval_interval=0)  # no greedy evaluations here: the scores are what is wanted
    learner = Learner(cfg, observation_space(data), actions.NUM_ACTIONS, out_dir=out_dir)
    demos = ReplayBuffer.from_episodes(data.episodes, data.obs_shape, data.obs_dtype, learner.frame_stack,
                                       is_demo=True)  # the episodes are kept: they are scored next
    learner.fit(demos)
    if env is not None and cfg.online_steps:
        learner.fit_online(env, demos=demos)
    learner.close()
    return learner.q_net.eval()


def load_scorer(path: Path, data: DemoDataset) -> tuple[nn.Module, LearnerConfig]:
    """A policy.pt / checkpoint.pt that can score ``data``: its network must take the bag's observations."""
    from nac_ros.learning.checkpoint import CheckpointError

    try:
        q_net, cfg = load_policy(path)
    except (CheckpointError, OSError) as exc:
        raise InspectError(f"--policy {path}: {exc}") from exc
    want = "mlp" if data.obs_mode == "state" else "cnn"
    if cfg.network != want and not (want == "cnn" and cfg.network in FRAME_NETWORKS):
        raise InspectError(f"--policy {path}: a {cfg.network!r} network cannot score {data.obs_mode} observations "
                           f"(needs {want!r}; pass --obs to match the policy)")
    if want == "mlp" and int(q_net.obs_dim) != int(np.prod(data.obs_shape)):
        raise InspectError(f"--policy {path}: takes {q_net.obs_dim}-dim states, the bag gives {data.obs_shape}")
    if want == "cnn" and int(q_net.size) != int(data.obs_shape[0]):
        raise InspectError(f"--policy {path}: takes {q_net.size}x{q_net.size} images, the bag gives {data.obs_shape}")
    return q_net, cfg


# ------------------------------------------------------------------ scoring


def _network_inputs(observations: np.ndarray, frame_stack: int) -> np.ndarray:
    """The network input of each step's observation s_0 .. s_{T-1}, stacked as the replay buffer does
    (an episode's first frame repeated at its start)."""
    obs = observations[:-1]
    if frame_stack == 1:
        return obs if obs.ndim == 2 else obs[:, None]  # state vectors as they are; one frame per image
    t = np.arange(len(obs))[:, None] + np.arange(-frame_stack + 1, 1)[None, :]
    return observations[np.clip(t, 0, None)]


@torch.no_grad()
def log_policy(q_net: nn.Module, episode: Episode, temperature: float, frame_stack: int) -> np.ndarray:
    """(T, 9) log softmax(Q(s_t, ·) / temperature) for the episode's steps: ``log π_Q`` with
    temperature α, behaviour cloning's log-probabilities with temperature 1 (its logits)."""
    inputs = _network_inputs(episode.observations, frame_stack)
    device = next(q_net.parameters()).device
    out = []
    for lo in range(0, len(inputs), _BATCH):
        q = q_net(torch.as_tensor(np.ascontiguousarray(inputs[lo:lo + _BATCH]), device=device))
        out.append(soft_log_policy(q.double(), temperature).cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, actions.NUM_ACTIONS))


def frame_stack_of(q_net: nn.Module) -> int:
    return int(getattr(q_net, "n_frames", 1))


def score_episodes(q_net: nn.Module, alpha: float, data: DemoDataset, flag_below: float = FLAG_BELOW,
                   progress: bool = True) -> list[EpisodeScores]:
    """Every demonstrated step's soft advantage under ``q_net`` (α its training α), flagged below
    ``flag_below``."""
    k = frame_stack_of(q_net)
    scored = []
    for i, ep in enumerate(tqdm(data.episodes, desc="nac-inspect score", unit="ep", disable=not progress,
                                dynamic_ncols=True)):
        logp = log_policy(q_net, ep, alpha, k)
        t = np.arange(len(ep))
        taken = logp[t, ep.actions]
        greedy = logp.argmax(axis=1)
        stamps = getattr(ep, "obs_stamps_ns", None)
        ids = getattr(ep, "record_ids", None)
        s = EpisodeScores(
            index=i, source=ep.source,
            record_episode=None if ids is None else int(ids[0, 0]),
            steps=t.copy() if ids is None else ids[:, 1].copy(),
            stamps_ns=np.arange(len(ep) + 1, dtype=np.int64) if stamps is None else np.asarray(stamps),
            actions=ep.actions.copy(), rewards=ep.rewards.astype(np.float64),
            advantage=alpha * taken, policy_actions=greedy, taken_prob=np.exp(taken),
            policy_prob=np.exp(logp[t, greedy]), mistakes=getattr(ep, "mistakes", None),
            takeovers=getattr(ep, "takeovers", None))
        s.flag(flag_below)
        scored.append(s)
    return scored


def add_bc_baseline(scored: list[EpisodeScores], bc_net: nn.Module, data: DemoDataset) -> None:
    k = frame_stack_of(bc_net)
    for s, ep in zip(scored, data.episodes):
        s.bc_logp = log_policy(bc_net, ep, 1.0, k)[np.arange(len(ep)), ep.actions]


# ------------------------------------------------------------------ against the truth


def auroc(suspicion: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of ``suspicion`` (higher = more suspect) for the boolean ``labels``: the
    probability that a random mistake is more suspect than a random good step (ties count half)."""
    suspicion, labels = np.asarray(suspicion, float), np.asarray(labels, bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(suspicion, kind="mergesort")
    ranks = np.empty(len(suspicion))
    sorted_s = suspicion[order]
    i = 0
    while i < len(sorted_s):  # average ranks over ties
        j = i
        while j + 1 < len(sorted_s) and sorted_s[j + 1] == sorted_s[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def precision_at(suspicion: np.ndarray, labels: np.ndarray, fraction: float = TOP_FRACTION) -> float:
    """Share of mistakes among the ``fraction`` most suspect steps (ties broken by step order)."""
    suspicion, labels = np.asarray(suspicion, float), np.asarray(labels, bool)
    n = max(1, int(math.ceil(fraction * len(suspicion))))
    top = np.argsort(-suspicion, kind="mergesort")[:n]
    return float(labels[top].mean())


def suspicions(scored: list[EpisodeScores]) -> dict[str, np.ndarray]:
    """Each scorer's suspicion of every step (higher = more suspect), concatenated over the episodes."""
    out = {"NAC −A(s,a)": np.concatenate([-s.advantage for s in scored]),
           "reward −r": np.concatenate([-s.rewards for s in scored])}
    if all(s.bc_logp is not None for s in scored):
        out["BC −log π_BC(a|s)"] = np.concatenate([-s.bc_logp for s in scored])
    return out


def truth_check(scored: list[EpisodeScores], fraction: float = TOP_FRACTION) -> dict | None:
    """AUROC and precision at the top ``fraction`` of each scorer against the ``mistake`` marks; None if
    the bag has no marks (a recording, a foreign bag) or marks no or every step."""
    if not scored or any(s.mistakes is None for s in scored):
        return None
    labels = np.concatenate([s.mistakes for s in scored])
    if labels.all() or not labels.any():
        return None
    return {"mistakes": int(labels.sum()), "steps": int(len(labels)), "base_rate": float(labels.mean()),
            "top_fraction": fraction,
            "scorers": {name: {"auroc": auroc(v, labels), "precision_at_top": precision_at(v, labels, fraction)}
                        for name, v in suspicions(scored).items()}}


# ------------------------------------------------------------------ what the report shows


def stretches(s: EpisodeScores) -> list[dict]:
    """Runs of flagged steps: first and last step, their stamps (start: the observation the first step
    acted on; end: the one after the last step), the lowest advantage, the mistakes inside."""
    return [{"first_step": int(s.steps[t]), "last_step": int(s.steps[u]),
             "start_ns": int(s.stamps_ns[t]), "end_ns": int(s.stamps_ns[u + 1]), "steps": u - t + 1,
             "min_advantage": float(s.advantage[t:u + 1].min()),
             **({"mistakes": int(s.mistakes[t:u + 1].sum())} if s.mistakes is not None else {})}
            for t, u in true_runs(s.flags)]


@dataclass
class Moment:
    """One of the worst demonstrated steps."""

    episode: int  # position among the scored episodes
    t: int  # step position within it
    frames: dict[str, np.ndarray] = field(default_factory=dict)  # label -> camera frame (before / after)


def worst_moments(scored: list[EpisodeScores], n: int = WORST_N, spacing: int = 3) -> list[Moment]:
    """The ``n`` steps with the lowest advantage, at least ``spacing`` steps apart within an episode (so
    one long mistake does not fill the list)."""
    cand = sorted(((float(s.advantage[t]), i, t) for i, s in enumerate(scored) for t in range(len(s))))
    chosen: list[Moment] = []
    for _, i, t in cand:
        if len(chosen) >= n:
            break
        if all(m.episode != i or abs(m.t - t) >= spacing for m in chosen):
            chosen.append(Moment(i, t))
    return chosen


def camera_frames(paths: list[Path], topic: str, stamps: set[int]) -> dict[int, np.ndarray]:
    """The camera images with the given header stamps (rgb8, at most ``FRAME_PX`` wide), one pass over the
    bags' image topic; stamps without an image are left out."""
    found: dict[int, np.ndarray] = {}
    store = get_typestore(Stores.ROS2_JAZZY)
    for path in paths:
        with AnyReader([Path(path)], default_typestore=store) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            for conn, _, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                stamp = stamp_ns(msg.header)
                if stamp in stamps and stamp not in found:
                    try:
                        found[stamp] = _display_frame(msg)
                    except ImageFormatError:
                        continue  # the reader accepted the bag, so this cannot happen for a square frame
    return found


def _display_frame(msg) -> np.ndarray:
    """A camera frame for the report: square as the policy sees it (the reader's default fit), rgb8, at
    most ``FRAME_PX`` wide; small frames are enlarged by whole pixels."""
    size = min(int(msg.height), int(msg.width), FRAME_PX)
    rgb = convert_image(msg.height, msg.width, msg.encoding, msg.step, msg.data, size=size, target="rgb8")
    scale = max(1, FRAME_PX // size)
    return np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)


def attach_frames(moments: list[Moment], scored: list[EpisodeScores], topic: str) -> None:
    """Each moment's camera frames, from the bag it came from (stamps of two bags may coincide): the
    observation the step acted on, the one before it and the one after the step."""
    for source in dict.fromkeys(scored[m.episode].source for m in moments):
        mine = [m for m in moments if scored[m.episode].source == source]
        want = {}
        for m in mine:
            st = scored[m.episode].stamps_ns
            want[id(m)] = {label: int(st[k]) for label, k in (("t−1", m.t - 1), ("t", m.t), ("t+1", m.t + 1))
                           if 0 <= k < len(st)}
        frames = camera_frames([Path(source)], topic, {v for w in want.values() for v in w.values()})
        for m in mine:
            m.frames = {label: frames[stamp] for label, stamp in want[id(m)].items() if stamp in frames}


# ------------------------------------------------------------------ cleaning for nac-train


def drop_flagged(episodes: list[Episode], advantages: list[np.ndarray], fraction: float) -> tuple[list[Episode], int]:
    """The episodes without the ``fraction`` of all steps with the lowest advantage: each episode split
    where a step is taken out; a piece ends terminated only if it holds the original terminal step, the
    others truncated (bootstrapped). Returns the pieces and how many steps were dropped."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"fraction to drop must be in [0, 1), got {fraction!r}")
    flat = np.concatenate(advantages)
    n_drop = int(math.floor(fraction * len(flat)))
    drop = np.zeros(len(flat), bool)
    drop[np.argsort(flat, kind="mergesort")[:n_drop]] = True
    pieces, offset = [], 0
    for ep in episodes:
        pieces += ep.pieces(~drop[offset:offset + len(ep)])
        offset += len(ep)
    return pieces, n_drop


def clean_dataset(data: DemoDataset, q_net: nn.Module, alpha: float, fraction: float) -> tuple[DemoDataset, int]:
    """``data`` without the ``fraction`` of its steps that ``q_net`` gives the lowest soft advantage
    (``nac-train --drop-flagged``); the number of steps dropped."""
    scored = score_episodes(q_net, alpha, data, progress=False)
    pieces, dropped = drop_flagged(data.episodes, [s.advantage for s in scored], fraction)
    cleaned = DemoDataset(pieces, data.obs_mode, data.obs_shape, data.obs_dtype, data.reward, data.track_description,
                          list(data.sources), dict(data.dropped))
    cleaned.returns = data.returns  # "the demonstrations' return" stays that of the recorded episodes, not the pieces'
    return cleaned, dropped
