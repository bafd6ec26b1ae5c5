"""What both alignment rules build episodes with: one bag's read (``ReadContext``: its settings, its
decoded observations by header stamp, its track) and the episodes they make (``BagEpisode``)."""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nac_ros.bags.bagfile import BagError
from nac_ros.bags.decode import Odom
from nac_ros.bags.frames import ObservationStore
from sim.episode import Episode, replaced_action
from sim.reward import compute_reward
from sim.track import Track


@dataclass
class BagEpisode(Episode):
    """An episode read from a bag, with where it is in the bag (for nac-inspect's timelines and frames)."""

    obs_stamps_ns: np.ndarray | None = None  # (T+1,) int64 header stamps of s_0 .. s_T
    mistakes: np.ndarray | None = None  # (T,) bool: the step record's optional ``mistake`` flag; None if absent
    record_ids: np.ndarray | None = None  # (T, 2) int64 (episode, step) of each step record; None by arrival
    takeovers: np.ndarray | None = None  # (T,) bool: the person acted (step record "actor"); None if no record says
    policy_actions: np.ndarray | None = None  # (T,) int64: what the policy wanted while coaching, -1 unknown
    store_rows: np.ndarray | None = None  # (T+1,) int64 rows in the read's ObservationStore, until read_bags
    # gathers them into one SlotRows (observations is empty until then)


@dataclass
class ReadContext:
    """One bag's read: its settings, its decoded observations by header stamp, its track, and the step
    records dropped so far; the look-ups both alignment rules make."""

    path: Path
    obs: str
    reward: str
    images: dict[int, int]  # stamp -> row in store.frames
    odoms: dict[int, Odom]
    track: Track | None
    store: ObservationStore
    dropped: Counter = field(default_factory=Counter)  # step records dropped, by reason

    def has_observation(self, stamp: int, after_step: bool) -> bool:
        """Whether the bag holds what a step needs at ``stamp``: the image or odometry it observes, and
        after the step the odometry a recomputed reward is computed from."""
        if (stamp not in self.images) if self.obs == "pixels" else (stamp not in self.odoms):
            return False
        return not (after_step and self.reward != "bag" and stamp not in self.odoms)

    def observation(self, stamp: int, setpoint: float) -> int:
        """The row in ``store`` of the observation at ``stamp`` (a state vector is computed here)."""
        if self.obs == "pixels":
            if stamp not in self.images:
                raise BagError(f"{self.path}: no camera image with stamp {stamp} ns (a step refers to it)")
            return self.images[stamp]
        return self.store.add_state(self.odom(stamp), setpoint)

    def odom(self, stamp: int) -> Odom:
        if stamp not in self.odoms:
            raise BagError(f"{self.path}: no odometry with stamp {stamp} ns (a step refers to it)")
        return self.odoms[stamp]

    def recomputed_reward(self, next_stamp: int, damage: float) -> float:
        o = self.odom(next_stamp)
        r, _ = compute_reward(self.reward, self.track, o.x, o.y, o.yaw, o.speed, damage)
        return float(r)


def bag_episode(ctx: ReadContext, obs: list, acts: list, rews: list, mus: list, terminated: bool, truncated: bool,
                stamps: list[int], steps: list[dict] | None = None) -> BagEpisode:
    mistakes = record_ids = takeovers = policy_actions = replaced = None
    if steps is not None:
        record_ids = np.array([(int(r["episode"]), int(r["step"])) for r in steps], dtype=np.int64)
        if any("mistake" in r for r in steps):
            mistakes = np.array([bool(r.get("mistake", False)) for r in steps], dtype=bool)
        if any("actor" in r for r in steps):  # a coached recording (nac-loop coach)
            takeovers = np.array([r.get("actor") == "person" for r in steps], dtype=bool)
            policy_actions = np.array([-1 if r.get("policy_action") is None else int(r["policy_action"])
                                       for r in steps], dtype=np.int64)
            replaced = np.array([replaced_action(r) for r in steps], dtype=np.int64)
    # observations: rows in ctx.store until read_bags gathers them (reader.py's docstring, "Memory")
    return BagEpisode(np.empty((0,), dtype=np.uint8), np.asarray(acts, dtype=np.int64),
                      np.asarray(rews, dtype=np.float32), terminated, truncated, np.asarray(mus, dtype=np.float32),
                      str(ctx.path), obs_stamps_ns=np.asarray(stamps, dtype=np.int64), mistakes=mistakes,
                      record_ids=record_ids, store_rows=np.asarray(obs, dtype=np.int64), takeovers=takeovers,
                      policy_actions=policy_actions, replaced_actions=replaced)
