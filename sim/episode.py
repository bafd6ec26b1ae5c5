"""One recorded episode, in the shape ``nac_ros.learning.replay.ReplayBuffer.add_episode`` takes, and the
one array that several episodes' observations may share (``SlotRows``)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(eq=False)
class SlotRows:
    """The observations of a list of episodes as one array in replay slot order: each episode's rows
    follow the one before's (``Episode.slot_rows`` and ``first_row`` say where). The bag reader lays its
    episodes out so, and ``ReplayBuffer.from_episodes(..., release=True)`` then adopts the array as its
    observation store instead of copying it: the contract between the two, written as a type."""

    array: np.ndarray  # (N, *obs_shape)


@dataclass
class Episode:
    observations: np.ndarray  # (T+1, *obs_shape): s_0 .. s_T
    actions: np.ndarray  # (T,) int64
    rewards: np.ndarray  # (T,) float32
    terminated: bool  # s_T is a true terminal (no future value)
    truncated: bool  # the episode stopped at a time limit or the end of the data (bootstrap from s_T)
    behaviour_probs: np.ndarray  # (T,) float32 μ(a_t|s_t), NaN where unknown
    source: str = ""  # where it came from (a bag path, a generator)
    slot_rows: SlotRows | None = None  # set when observations is slot_rows.array[first_row:first_row + T + 1]
    first_row: int = 0
    # (T,) int64: during a person's takeover (a coached recording), the action the policy would have taken
    # where it differs from the person's (replaced_action); -1 elsewhere. None: no step of it was coached.
    replaced_actions: np.ndarray | None = None

    def __len__(self) -> int:
        return int(len(self.actions))

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards, dtype=np.float64))

    def pieces(self, keep: np.ndarray) -> list[Episode]:
        """The runs of steps where ``keep`` (T,) is true, each an episode of its own: a piece ends
        terminated only if it holds the episode's terminal step, the others truncated (bootstrapped)."""
        out = []
        for t, u in true_runs(keep):
            ends = self.terminated and u == len(self) - 1
            replaced = None if self.replaced_actions is None else self.replaced_actions[t:u + 1]
            out.append(Episode(self.observations[t:u + 2], self.actions[t:u + 1], self.rewards[t:u + 1], ends,
                               not ends, self.behaviour_probs[t:u + 1], self.source, replaced_actions=replaced))
        return out


def true_runs(mask) -> list[tuple[int, int]]:
    """``(first, last)`` index of each run of true values in ``mask``, in order."""
    m = np.asarray(mask, dtype=bool)
    edges = np.flatnonzero(np.diff(np.concatenate(([False], m, [False])).astype(np.int8)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


def replaced_action(record: dict) -> int:
    """The policy's action a person's takeover replaced at this step (a checked step record of a coached
    recording: the person acted and the policy wanted another action), -1 where none was."""
    wanted = record.get("policy_action")
    return int(wanted) if record.get("actor") == "person" and wanted is not None and wanted != record["action"] else -1
