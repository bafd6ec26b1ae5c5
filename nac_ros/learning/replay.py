"""Replay buffer: a ring of observations stored once, frame stacking and n-step returns by index.

Layout. The buffer is a ring of ``capacity`` *slots*. A slot holds one observation (one 84×84 frame
for pixels) plus the step taken from it: action, reward, ``terminated``, ``truncated`` and the
behaviour probability μ(a|s). Step ``p`` goes from the observation in slot ``p`` to the one in slot
``p + 1``; an episode of T steps therefore occupies T + 1 consecutive slots (its reset observation,
then one slot per step), and its last slot carries no step. So ``capacity`` counts stored
observations: a full buffer holds ``capacity`` minus (episodes in it) transitions, and ``len()``
says exactly how many. Each slot also records the absolute position of its episode's first slot,
which is all that frame stacking needs: the stack for slot ``p`` is the frames at
``max(p - k + 1 + j, episode_start)`` for j = 0..k-1, i.e. the first frame is repeated at an
episode's start and a stack never crosses an episode boundary.

Ring semantics. Positions are absolute (monotonic) counters; slot = position % capacity. When full,
the oldest slot is overwritten. A transition is sampled only if every frame it needs is still
stored: an episode that lost its start keeps its transitions whose k-frame stacks are intact and
drops the (at most k - 1) others.

Terminated vs truncated are separate flags (terminated: no future value; truncated: bootstrap from
next_obs). n-step returns and PCL sequences stop at the first episode end, and at the newest stored
step of a still-running episode (a shorter window, which ``nstep_discount = γ^m`` accounts for).

Demonstrations live in their own ``ReplayBuffer(..., is_demo=True)`` instance that online data is
never added to; every sample from it has ``is_demo = 1``, and it refuses to overwrite (adding more
than ``capacity`` slots raises), so demonstrations are never lost.

Hot paths (``sample``, ``sample_sequences``) are vectorised numpy index arithmetic: no Python loop
per sampled element.
"""
from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import torch

from nac_ros.learning.batch import Batch, SequenceBatch
from nac_ros.learning.checkpoint import atomic_write

_FORMAT_VERSION = 1
MAX_FRAME_STACK = 64  # far beyond the paper's 4; frame stacks are gathered per sample
MAX_POSITION = 1 << 62  # absolute slot counter: beyond, position arithmetic in int64 overflows
MAX_OBS_DIMS, MAX_OBS_SIDE = 4, 4096  # an observation's shape: a 4K frame's side, a stack of channels
_STEP_BYTES = 4 + 4 + 4 + 1 + 1 + 1 + 8 + 2  # action, reward, mu, terminated, truncated, has_step, episode_start,
# replaced action
# Rejection sampling draws uniform slots and keeps sampleable ones; after this many rounds
# (only reachable when most slots are unusable, e.g. tiny buffers of 1-step episodes) it falls back
# to enumerating the sampleable positions, which is exact but O(capacity).
_REJECTION_ROUNDS = 4
# mu(a|s) is stored as float32: a positive probability below float32's range would become 0 and
# break importance weights (pi/mu), so it is kept at the smallest normal float32 instead.
_MIN_PROB = float(np.finfo(np.float32).tiny)


def _rows_of_one_array(episodes, capacity: int, obs_shape: tuple, obs_dtype: np.dtype) -> np.ndarray | None:
    """The episodes' observations as one (capacity, *obs_shape) array when they share one
    ``sim.episode.SlotRows`` in order (each episode's rows right after the one before's) of the buffer's
    shape and dtype, C-contiguous and writable: a view of it, no copy; else None."""
    first = episodes[0]
    shared = getattr(first, "slot_rows", None)
    if shared is None:
        return None
    rows = shared.array
    if not rows.flags.c_contiguous or not rows.flags.writeable or rows.dtype != obs_dtype or rows.shape[1:] != obs_shape:
        return None
    row = first.first_row
    for ep in episodes:
        if getattr(ep, "slot_rows", None) is not shared or ep.first_row != row:
            return None
        row += len(ep.observations)
    rows = rows[first.first_row:first.first_row + capacity]
    return rows if len(rows) == capacity else None


class ReplayBuffer:
    """Ring replay buffer with index-based frame stacking (module docstring has the layout)."""

    def __init__(
        self,
        capacity: int,
        obs_shape: tuple,
        obs_dtype: np.dtype,
        frame_stack: int = 1,
        is_demo: bool = False,
    ) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 2:
            raise ValueError(f"capacity must be an int >= 2 (slots), got {capacity!r}")
        if isinstance(frame_stack, bool) or not isinstance(frame_stack, (int, np.integer)) or frame_stack < 1:
            raise ValueError(f"frame_stack must be an int >= 1, got {frame_stack!r}")
        try:
            shape = tuple(int(d) for d in obs_shape)
        except TypeError:
            raise ValueError(f"obs_shape must be a tuple of ints, got {obs_shape!r}") from None
        if any(d <= 0 for d in shape):
            raise ValueError(f"obs_shape must have positive dimensions, got {obs_shape!r}")
        try:
            dtype = np.dtype(obs_dtype)
        except TypeError:
            raise ValueError(f"obs_dtype must be a numpy dtype, got {obs_dtype!r}") from None
        if dtype.kind not in "biuf":
            raise ValueError(f"obs_dtype must be a bool/int/uint/float dtype, got {dtype}")

        self.capacity = int(capacity)
        self.obs_shape = shape
        self.obs_dtype = dtype
        self.frame_stack = int(frame_stack)
        self.is_demo = bool(is_demo)

        n = self.capacity
        # np.zeros is lazily backed by the OS: untouched slots cost no physical memory.
        self._obs = np.zeros((n, *shape), dtype=dtype)
        self._action = np.zeros(n, dtype=np.int32)
        self._reward = np.zeros(n, dtype=np.float32)
        self._behaviour_prob = np.full(n, np.nan, dtype=np.float32)
        # the policy's action a person's takeover replaced (-1: none): coached bags, and coaching online
        self._replaced = np.full(n, -1, dtype=np.int16)
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)
        self._has_step = np.zeros(n, dtype=bool)  # slot p carries a step to slot p + 1
        self._episode_start = np.zeros(n, dtype=np.int64)  # absolute position of the episode's first slot

        self._next_pos = 0  # absolute position of the next slot to write
        self._episode_open = False  # the newest slot is the current observation of a running episode
        self._num_steps = 0  # slots with _has_step set (all of them are still stored)

    @classmethod
    def from_episodes(cls, episodes, obs_shape: tuple, obs_dtype: np.dtype, frame_stack: int = 1,
                      is_demo: bool = True, release: bool = False) -> "ReplayBuffer":
        """A buffer sized exactly for ``episodes`` (one slot per observation) holding all of them —
        the one way episodes (of a bag, the grid world's demonstrator, ...) become a replay buffer.

        Each episode needs ``observations, actions, rewards, terminated, truncated`` and optionally
        ``behaviour_probs`` attributes (e.g. ``sim.episode.Episode``). Default: a demo buffer.
        ``release=True`` empties the list ``episodes`` while it fills the buffer, so a large bag is not
        held twice in memory; and if the episodes share one ``sim.episode.SlotRows`` in order (as
        ``nac_ros.bags.reader.read_bags`` gives them) the buffer adopts that array as its observation
        store instead of copying it (the caller gave the episodes up, so the buffer may own their rows).
        """
        if not release:
            episodes = list(episodes)
        elif not isinstance(episodes, list):
            raise TypeError(f"release=True needs the list of episodes to empty, got {type(episodes).__name__}")
        if not episodes:
            raise ValueError("episodes is empty: a buffer needs at least one episode")
        capacity = sum(len(ep.observations) for ep in episodes)
        buf = cls(max(capacity, 2), obs_shape, obs_dtype, frame_stack, is_demo=is_demo)
        rows = _rows_of_one_array(episodes, buf.capacity, buf.obs_shape, buf.obs_dtype) if release else None
        if rows is not None:
            buf._obs = rows  # slot p = row p: each add_episode below finds its frames already in place
        for k in range(len(episodes)):
            ep = episodes.pop(0) if release else episodes[k]  # a copied episode is freed once it is in
            buf._add_episode(ep.observations, ep.actions, ep.rewards, bool(ep.terminated), bool(ep.truncated),
                             getattr(ep, "behaviour_probs", None), obs_in_place=rows is not None,
                             replaced_actions=getattr(ep, "replaced_actions", None))
        return buf

    # ------------------------------------------------------------------ writing

    def start_episode(self, obs) -> None:
        """Begin an episode at its reset observation.

        If the previous episode is still open it is closed as truncated (it stopped without a
        terminal, so its last step bootstraps); an open episode with no step yet is replaced.
        """
        frame = self._check_obs(obs, "obs")
        if self._open_without_step():  # no step yet: reuse its slot
            self._next_pos -= 1
        else:
            self._check_demo_room(1)
            if self._episode_open:
                self._truncated[(self._next_pos - 2) % self.capacity] = True
        start = self._next_pos
        self._write_slot(frame, start)
        self._episode_open = True

    def add(
        self,
        action: int,
        reward: float,
        next_obs,
        terminated: bool,
        truncated: bool,
        behaviour_prob: float = float("nan"),
        replaced_action: int = -1,
    ) -> None:
        """Record one step from the last observation; after an episode end call ``start_episode``.
        ``replaced_action``: the policy's action a person's takeover replaced at this step (-1: none)."""
        if not self._episode_open:
            raise ValueError("add() needs an open episode: call start_episode(obs) first "
                             "(also after a step with terminated or truncated)")
        a = self._check_action(action, "action")
        r = float(reward)
        if not np.isfinite(r):
            raise ValueError(f"reward must be finite, got {reward!r}")
        mu = self._check_prob(behaviour_prob, "behaviour_prob")
        replaced = self._checked_replaced(np.array([replaced_action]), np.array([a]))[0]
        frame = self._check_obs(next_obs, "next_obs")
        self._check_demo_room(1)
        p = self._next_pos - 1
        s = p % self.capacity
        self._action[s] = a
        self._reward[s] = r
        self._behaviour_prob[s] = mu
        self._replaced[s] = replaced
        self._terminated[s] = bool(terminated)
        self._truncated[s] = bool(truncated)
        self._has_step[s] = True
        self._num_steps += 1
        self._write_slot(frame, self._episode_start[s])
        if terminated or truncated:
            self._episode_open = False

    def add_episode(self, observations, actions, rewards, terminated: bool, truncated: bool,
                    behaviour_probs=None) -> None:
        """Record a whole episode (``len(observations) == len(actions) + 1``) in one vectorised write.

        ``terminated``/``truncated`` describe how it ended; with both False it is stored as a
        finished-but-open-ended episode (its last step bootstraps like a truncation, but is not
        flagged as one). Any open episode is closed first, as in ``start_episode``.
        """
        self._add_episode(observations, actions, rewards, terminated, truncated, behaviour_probs, False)

    def _add_episode(self, observations, actions, rewards, terminated: bool, truncated: bool, behaviour_probs,
                     obs_in_place: bool, replaced_actions=None) -> None:
        """:meth:`add_episode`; ``obs_in_place``: the observations already are the slots' rows (adopted);
        ``replaced_actions`` (T,): the policy's actions takeovers replaced (``sim.episode.Episode``), -1 none."""
        obs, act, rew, mu = self._checked_episode(observations, actions, rewards, behaviour_probs)
        replaced = self._checked_replaced(replaced_actions, act)
        num_slots = obs.shape[0]
        self._check_demo_room(num_slots - int(self._open_without_step()))
        self.start_episode(obs[0])  # closes an open episode, writes the reset observation
        start = self._next_pos - 1
        t = act.shape[0]
        # Only the newest `capacity` slots survive an episode longer than the ring.
        first_kept = max(0, num_slots - self.capacity)
        pos = start + np.arange(first_kept, num_slots)
        slots = pos % self.capacity
        self._num_steps -= int(self._has_step[slots].sum())
        if not obs_in_place:
            self._obs[slots] = obs[first_kept:]
        self._episode_start[slots] = start
        step_idx = np.arange(first_kept, t)
        step_slots = slots[:-1]
        self._action[step_slots] = act[step_idx]
        self._reward[step_slots] = rew[step_idx]
        self._behaviour_prob[step_slots] = mu[step_idx]
        self._replaced[step_slots] = replaced[step_idx]
        self._terminated[step_slots] = False
        self._truncated[step_slots] = False
        self._has_step[step_slots] = True
        last = slots[-1]
        self._has_step[last] = False
        self._behaviour_prob[last] = np.nan
        self._replaced[last] = -1
        self._terminated[last] = self._truncated[last] = False
        self._terminated[step_slots[-1]] = bool(terminated)
        self._truncated[step_slots[-1]] = bool(truncated)
        self._num_steps += len(step_slots)
        self._next_pos = start + num_slots
        self._episode_open = False

    def _checked_episode(self, observations, actions, rewards, behaviour_probs):
        """An episode's arrays in the buffer's dtypes, or a ValueError naming what is wrong."""
        obs = np.asarray(observations)
        if obs.shape[1:] != self.obs_shape:
            raise ValueError(f"observations must have shape (T+1, {', '.join(map(str, self.obs_shape))}) "
                             f"for obs_shape {self.obs_shape}, got {obs.shape}")
        obs = self._cast_obs(obs, "observations")
        act = np.asarray(actions)
        if act.ndim != 1 or act.shape[0] + 1 != obs.shape[0]:
            raise ValueError(f"actions must be 1-D with len(observations) - 1 = {obs.shape[0] - 1} "
                             f"entries, got shape {act.shape}")
        if act.shape[0] == 0:
            raise ValueError("an episode needs at least one step (got 1 observation, 0 actions)")
        if act.dtype.kind == "f":
            if not np.all(np.isfinite(act)) or np.any(act != np.round(act)):
                raise ValueError("actions must be integers")
        elif act.dtype.kind not in "iub":
            raise ValueError(f"actions must be integers, got dtype {act.dtype}")
        if np.any(act < 0):
            raise ValueError(f"actions must be >= 0, got min {act.min()}")
        rew = np.asarray(rewards, dtype=np.float64)
        if rew.shape != act.shape:
            raise ValueError(f"rewards must have shape {act.shape} like actions, got {rew.shape}")
        if not np.all(np.isfinite(rew)):
            raise ValueError("rewards must be finite")
        if behaviour_probs is None:
            mu = np.full(act.shape, np.nan, dtype=np.float32)
        else:
            mu = np.asarray(behaviour_probs, dtype=np.float64)
            if mu.shape != act.shape:
                raise ValueError(f"behaviour_probs must have shape {act.shape} like actions, got {mu.shape}")
            ok = np.isnan(mu) | ((mu > 0) & (mu <= 1))
            if not np.all(ok):
                raise ValueError("behaviour_probs must be in (0, 1] or NaN")
            mu = np.where(mu > 0, np.maximum(mu, _MIN_PROB), mu)
        return obs, act, rew, mu

    @staticmethod
    def _checked_replaced(replaced_actions, act: np.ndarray) -> np.ndarray:
        if replaced_actions is None:
            return np.full(act.shape, -1, dtype=np.int16)
        rep = np.asarray(replaced_actions)
        if rep.shape != act.shape or rep.dtype.kind not in "iu":
            raise ValueError(f"replaced_actions must be integers of shape {act.shape} like actions, got "
                             f"{rep.dtype} {rep.shape}")
        if rep.size and (rep.min() < -1 or rep.max() > np.iinfo(np.int16).max):
            raise ValueError("replaced_actions must be -1 (none) or an action index")
        return rep.astype(np.int16)

    def _open_without_step(self) -> bool:
        last = self._next_pos - 1
        return self._episode_open and int(self._episode_start[last % self.capacity]) == last

    def _check_demo_room(self, new_slots: int) -> None:
        if self.is_demo and self._next_pos + new_slots > self.capacity:
            raise ValueError(f"demo buffer is full (capacity {self.capacity} slots, {self._next_pos} used, "
                             f"{new_slots} more needed): demonstrations are never overwritten; "
                             f"construct it with a larger capacity")

    def _write_slot(self, frame: np.ndarray, episode_start: int) -> None:
        s = self._next_pos % self.capacity
        if self._has_step[s]:  # evict the oldest step
            self._num_steps -= 1
        self._obs[s] = frame
        self._episode_start[s] = episode_start
        self._has_step[s] = False
        self._terminated[s] = self._truncated[s] = False
        self._behaviour_prob[s] = np.nan
        self._next_pos += 1

    # ------------------------------------------------------------------ validation

    def _cast_obs(self, arr: np.ndarray, name: str) -> np.ndarray:
        if not np.can_cast(arr.dtype, self.obs_dtype, casting="same_kind"):
            raise ValueError(f"{name} has dtype {arr.dtype}, which does not convert safely to the "
                             f"buffer's obs_dtype {self.obs_dtype}")
        if arr.dtype != self.obs_dtype:
            if self.obs_dtype.kind in "iu" and arr.size:
                info = np.iinfo(self.obs_dtype)
                if arr.min() < info.min or arr.max() > info.max:
                    raise ValueError(f"{name} has values outside the range of obs_dtype {self.obs_dtype}")
            arr = arr.astype(self.obs_dtype)
        return arr

    def _check_obs(self, obs, name: str) -> np.ndarray:
        arr = np.asarray(obs)
        if arr.shape != self.obs_shape:
            raise ValueError(f"{name} must have shape {self.obs_shape}, got {arr.shape}")
        return self._cast_obs(arr, name)

    @staticmethod
    def _check_action(action, name: str) -> int:
        try:
            a = int(action)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be an int >= 0, got {action!r}") from None
        if a != action or a < 0:
            raise ValueError(f"{name} must be an int >= 0, got {action!r}")
        return a

    @staticmethod
    def _check_prob(p, name: str) -> float:
        mu = float(p)
        if not (np.isnan(mu) or 0.0 < mu <= 1.0):
            raise ValueError(f"{name} must be in (0, 1] or NaN (unknown), got {p!r}")
        return max(mu, _MIN_PROB) if mu > 0 else mu

    # ------------------------------------------------------------------ indexing

    @property
    def _oldest(self) -> int:
        """Absolute position of the oldest stored slot."""
        return max(0, self._next_pos - self.capacity)

    def _sampleable(self, pos: np.ndarray) -> np.ndarray:
        """Which absolute positions start a transition whose every frame is still stored."""
        oldest = self._oldest
        s = pos % self.capacity
        stack_start = np.maximum(pos - (self.frame_stack - 1), self._episode_start[s])
        return (pos >= oldest) & (pos <= self._next_pos - 2) & self._has_step[s] & (stack_start >= oldest)

    def _sampleable_positions(self) -> np.ndarray:
        pos = np.arange(self._oldest, self._next_pos, dtype=np.int64)
        return pos[self._sampleable(pos)]

    @property
    def next_position(self) -> int:
        """Absolute position of the next slot to write (how many were ever written)."""
        return self._next_pos

    def __len__(self) -> int:
        """Number of sampleable transitions."""
        # Every slot with a step is stored; only the first k - 1 stored slots can have lost part of
        # their frame stack (their episode started before the oldest stored slot).
        oldest = self._oldest
        head = np.arange(oldest, min(oldest + self.frame_stack - 1, self._next_pos), dtype=np.int64)
        s = head % self.capacity
        lost = self._has_step[s] & (np.maximum(head - (self.frame_stack - 1), self._episode_start[s]) < oldest)
        return self._num_steps - int(lost.sum())

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffer's arrays (allocated size; the OS backs untouched pages lazily)."""
        return sum(a.nbytes for a in self._arrays().values())

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"obs": self._obs, "action": self._action, "reward": self._reward,
                "behaviour_prob": self._behaviour_prob, "terminated": self._terminated,
                "truncated": self._truncated, "has_step": self._has_step,
                "episode_start": self._episode_start, "replaced_action": self._replaced}

    def _draw_positions(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if self._num_steps == 0 or len(self) == 0:
            raise ValueError("cannot sample from an empty replay buffer (no complete transition stored)")
        lo, hi = self._oldest, self._next_pos - 1  # candidate step positions lo..hi-1
        out = np.empty(0, dtype=np.int64)
        for _ in range(_REJECTION_ROUNDS):
            cand = rng.integers(lo, hi, size=2 * batch_size, dtype=np.int64)
            out = np.concatenate([out, cand[self._sampleable(cand)]])
            if out.shape[0] >= batch_size:
                return out[:batch_size]
        valid = self._sampleable_positions()
        return valid[rng.integers(0, valid.shape[0], size=batch_size)]

    def _stacked(self, pos: np.ndarray) -> np.ndarray:
        """Observations at absolute positions ``pos`` (any shape), frame-stacked when k > 1."""
        k = self.frame_stack
        if k == 1:
            return self._obs[pos % self.capacity]
        start = self._episode_start[pos % self.capacity]
        idx = np.maximum(pos[..., None] + np.arange(1 - k, 1), start[..., None])  # (..., k)
        return self._obs[idx % self.capacity]

    def _window(self, pos: np.ndarray, length: int):
        """Steps pos..pos+length-1, cut at the first episode end or the newest stored step.

        Returns (step positions (B, L), alive mask (B, L) bool, steps m (B,)).
        """
        steps = pos[:, None] + np.arange(length)
        s = steps % self.capacity
        written = (steps <= self._next_pos - 2) & self._has_step[s]
        ended = self._terminated[s] | self._truncated[s]
        cont = written.copy()
        cont[:, 1:] &= ~ended[:, :-1]
        alive = np.logical_and.accumulate(cont, axis=1)
        return steps, alive, alive.sum(axis=1)

    # ------------------------------------------------------------------ sampling

    def _batch(self, pos: np.ndarray, n_step: int, gamma: float, is_demo: bool) -> Batch:
        if isinstance(n_step, bool) or not isinstance(n_step, (int, np.integer)) or n_step < 1:
            raise ValueError(f"n_step must be an int >= 1, got {n_step!r}")
        if not 0.0 <= float(gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        g = float(gamma)
        s = pos % self.capacity
        obs = torch.from_numpy(self._stacked(pos))
        next_obs = torch.from_numpy(self._stacked(pos + 1))
        terminated = self._terminated[s].astype(np.float32)
        reward = self._reward[s]
        if n_step == 1:
            nstep_return = torch.from_numpy(reward.copy())
            nstep_next_obs = next_obs
            nstep_discount = g * (1.0 - terminated)
        else:
            steps, alive, m = self._window(pos, n_step)
            ss = steps % self.capacity
            discounts = g ** np.arange(n_step, dtype=np.float64)
            nstep_return = torch.from_numpy(
                (np.where(alive, self._reward[ss], 0.0) * discounts).sum(axis=1).astype(np.float32))
            nstep_next_obs = torch.from_numpy(self._stacked(pos + m))
            term_within = (alive & self._terminated[ss]).any(axis=1)
            nstep_discount = np.where(term_within, 0.0, g ** m.astype(np.float64))
        demo = float(self.is_demo or is_demo)
        b = pos.shape[0]
        return Batch(
            obs=obs,
            action=torch.from_numpy(self._action[s].astype(np.int64)),
            reward=torch.from_numpy(reward.copy()),
            next_obs=next_obs,
            terminated=torch.from_numpy(terminated),
            truncated=torch.from_numpy(self._truncated[s].astype(np.float32)),
            behaviour_prob=torch.from_numpy(self._behaviour_prob[s].copy()),
            is_demo=torch.full((b,), demo, dtype=torch.float32),
            replaced_action=torch.from_numpy(self._replaced[s].astype(np.int64)),
            nstep_return=nstep_return,
            nstep_next_obs=nstep_next_obs,
            nstep_discount=torch.from_numpy(np.asarray(nstep_discount, dtype=np.float32)),
        )

    def sample(self, batch_size: int, rng: np.random.Generator, n_step: int = 1, gamma: float = 0.99,
               is_demo: bool = False) -> Batch:
        """Uniform sample of transitions. ``is_demo`` (or a demo buffer) sets ``Batch.is_demo = 1``."""
        return self._batch(self._draw_positions(batch_size, rng), n_step, gamma, is_demo)

    def all_transitions(self, n_step: int = 1, gamma: float = 0.99, is_demo: bool = False) -> Batch:
        """Every sampleable transition, oldest first (for small buffers / full-batch training)."""
        pos = self._sampleable_positions()
        if pos.shape[0] == 0:
            raise ValueError("the replay buffer holds no complete transition")
        return self._batch(pos, n_step, gamma, is_demo)

    def sample_sequences(self, batch_size: int, length: int, rng: np.random.Generator,
                         is_demo: bool = False) -> SequenceBatch:
        """Sub-trajectories of up to ``length`` steps from uniform start transitions (for PCL).

        A window stops at its episode's end (or the newest stored step); after the last real step
        actions/rewards are 0, mask 0, and observations repeat the one after the last real step.
        """
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 1:
            raise ValueError(f"length must be an int >= 1, got {length!r}")
        pos = self._draw_positions(batch_size, rng)
        steps, alive, m = self._window(pos, int(length))
        ss = steps % self.capacity
        obs_pos = pos[:, None] + np.minimum(np.arange(length + 1), m[:, None])
        term = (alive & self._terminated[ss]).any(axis=1)
        demo = float(self.is_demo or is_demo)
        return SequenceBatch(
            obs=torch.from_numpy(self._stacked(obs_pos)),
            action=torch.from_numpy(np.where(alive, self._action[ss], 0).astype(np.int64)),
            reward=torch.from_numpy(np.where(alive, self._reward[ss], 0.0).astype(np.float32)),
            mask=torch.from_numpy(alive.astype(np.float32)),
            terminated=torch.from_numpy(term.astype(np.float32)),
            last_index=torch.from_numpy(m.astype(np.int64)),
            is_demo=torch.full((pos.shape[0],), demo, dtype=torch.float32),
        )

    # ------------------------------------------------------------------ persistence

    def save(self, path, token: str | None = None) -> None:
        """Write the buffer to ``path`` (an .npz, no pickle), atomically (tmp file + rename). ``token``
        (a short string) is stored with it: the learner's checkpoint records the same one, tying the
        pair by content (Learner.save_checkpoint)."""
        path = Path(path)
        meta = np.array([_FORMAT_VERSION, self.capacity, self.frame_stack, int(self.is_demo),
                         self._next_pos, int(self._episode_open), self._num_steps], dtype=np.int64)
        used = min(self._next_pos, self.capacity)  # slots past it were never written: not saved
        arrays = {k: a[:used] for k, a in self._arrays().items()}
        if token is not None:
            arrays["pair_token"] = np.array(str(token))
        atomic_write(path, lambda f: np.savez(f, meta=meta, obs_shape=np.array(self.obs_shape, dtype=np.int64),
                                              obs_dtype=np.array(self.obs_dtype.str), **arrays))

    @classmethod
    def load(cls, path, capacity: int | None = None) -> "ReplayBuffer":
        """Read a buffer written by :meth:`save`; ``capacity``, if given, is the one it must have (the
        run's config). Every size the file declares is checked against the arrays it really holds and
        against this machine's memory before anything is allocated (ValueError, one line)."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"replay file {path} does not exist")
        try:
            _check_members(path)
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except ReplayFileError:
            raise
        except Exception as e:  # truncated zip, bad header, pickled content ...
            raise ValueError(f"replay file {path} is not a readable replay buffer: {e}") from e
        required = {"meta", "obs_shape", "obs_dtype", "obs", "action", "reward", "behaviour_prob",
                    "terminated", "truncated", "has_step", "episode_start"}
        missing = required - set(arrays)
        if missing:
            raise ValueError(f"replay file {path} lacks arrays {sorted(missing)}")
        meta = arrays["meta"]
        if meta.shape != (7,) or meta.dtype != np.int64 or int(meta[0]) != _FORMAT_VERSION:
            raise ValueError(f"replay file {path} has an unknown format (meta {meta.ravel()[:8].tolist()})")
        _, declared, frame_stack, is_demo, next_pos, episode_open, _ = (int(x) for x in meta)
        obs_shape, obs_dtype = _saved_obs_spec(path, arrays)
        if capacity is not None and declared != capacity:
            raise ValueError(f"replay file {path} has a capacity of {declared} slots, its run's config says {capacity}")
        if not (2 <= declared and 1 <= frame_stack <= MAX_FRAME_STACK and 0 <= next_pos <= MAX_POSITION):
            raise ValueError(f"replay file {path} declares capacity {declared}, frame_stack {frame_stack}, write "
                             f"position {next_pos}: not 2.., 1..{MAX_FRAME_STACK}, 0..{MAX_POSITION}")
        slot_bytes = int(np.prod(obs_shape, dtype=np.int64)) * obs_dtype.itemsize + _STEP_BYTES
        if declared * slot_bytes > _memory_bytes():
            raise ValueError(f"replay file {path} declares {declared} slots of {slot_bytes} bytes, more than this "
                             f"machine's {_memory_bytes()} bytes of memory")
        used = min(next_pos, declared)  # files hold the written slots only (older ones: all of them)
        _check_slot_arrays(path, arrays, used, declared, obs_shape, obs_dtype)
        buf = cls(declared, obs_shape, obs_dtype, frame_stack, is_demo=bool(is_demo))
        for name, arr in buf._arrays().items():
            got = arrays[name]
            if got.shape[0] == declared:
                # Adopt the loaded array instead of copying it: no second multi-GB frame array in memory
                # (the constructor's np.zeros pages were never touched).
                setattr(buf, f"_{name}", got)
            else:
                arr[:used] = got  # the rest of the lazily allocated zeros stays untouched
        buf._next_pos, buf._episode_open = next_pos, bool(episode_open)
        buf._num_steps = int(buf._has_step.sum())
        token = arrays.get("pair_token")
        if token is not None and (token.dtype.kind != "U" or token.shape != () or len(str(token)) > 64):
            raise ValueError(f"replay file {path}: its pair_token is not a short string")
        buf.pair_token = None if token is None else str(token)
        return buf

    pair_token: str | None = None  # what save() stored with the buffer (None: a buffer not loaded, or an old file)

    def __repr__(self) -> str:
        return (f"ReplayBuffer(capacity={self.capacity}, obs_shape={self.obs_shape}, "
                f"obs_dtype={self.obs_dtype}, frame_stack={self.frame_stack}, is_demo={self.is_demo}, "
                f"len={len(self)})")


def _memory_bytes() -> int:
    """This machine's physical memory: a replay buffer declaring more could never be used here."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # no sysconf: bound by the address space instead
        return 1 << 47


class ReplayFileError(ValueError):
    """A replay file whose declared sizes are refused before numpy reads it; names the file."""


def _check_slot_arrays(path: Path, arrays: dict, used: int, declared: int, obs_shape: tuple, obs_dtype) -> None:
    """Before allocating: every per-slot array of a replay file is the size its metadata says (``used`` or
    ``declared`` slots) and of the buffer's dtype. A file from before coaching gets its replaced_action (none)."""
    trailing = {"obs": obs_shape}
    dtypes = {"obs": obs_dtype, "action": np.int32, "reward": np.float32, "behaviour_prob": np.float32,
              "terminated": bool, "truncated": bool, "has_step": bool, "episode_start": np.int64,
              "replaced_action": np.int16}
    if "replaced_action" not in arrays:  # no step of it replaced anything
        arrays["replaced_action"] = np.full(used, -1, dtype=np.int16)
    for name, dtype in dtypes.items():
        got = arrays[name]
        if got.shape[:1] not in ((used,), (declared,)) or got.shape[1:] != trailing.get(name, ()) \
                or got.dtype != np.dtype(dtype):
            raise ValueError(f"replay file {path}: array {name} has shape {got.shape} dtype {got.dtype}, "
                             f"expected ({used} or {declared}, ...) {trailing.get(name, ())} {np.dtype(dtype)}")
    if arrays["replaced_action"].size and arrays["replaced_action"].min() < -1:
        raise ValueError(f"replay file {path}: array replaced_action holds values below -1 (none)")


def _check_members(path: Path) -> None:
    """The .npz's arrays as :meth:`ReplayBuffer.save` writes them: stored (not compressed) members, no
    larger than the file, each .npy header declaring no more bytes than its member holds and no
    Python objects (checked on the headers, before numpy allocates the arrays they declare)."""
    size = path.stat().st_size
    with zipfile.ZipFile(path) as z:
        for info in z.infolist():
            if info.compress_type != zipfile.ZIP_STORED or info.file_size > size:
                raise ReplayFileError(f"replay file {path}: member {info.filename} is compressed or larger than the file "
                                 f"({info.file_size} bytes); not written by ReplayBuffer.save")
            with z.open(info) as f:
                version = np.lib.format.read_magic(f)
                if version not in ((1, 0), (2, 0)):
                    raise ReplayFileError(f"replay file {path}: member {info.filename} has .npy version {version}")
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = read(f)
            if dtype.hasobject or len(shape) > MAX_OBS_DIMS + 1:
                raise ReplayFileError(f"replay file {path}: member {info.filename} holds {dtype} of {len(shape)} dimensions")
            declared = int(np.prod(shape, dtype=object)) * dtype.itemsize  # Python ints: no overflow
            if declared > info.file_size:
                raise ReplayFileError(f"replay file {path}: member {info.filename} declares {declared} bytes of data, "
                                 f"its member holds {info.file_size}")


def _saved_obs_spec(path: Path, arrays: dict) -> tuple[tuple[int, ...], np.dtype]:
    """The (obs_shape, obs_dtype) a replay file declares, bounded (MAX_OBS_DIMS, MAX_OBS_SIDE, numeric)."""
    shape, kind = arrays["obs_shape"], arrays["obs_dtype"]
    if shape.dtype != np.int64 or shape.ndim != 1 or len(shape) > MAX_OBS_DIMS \
            or not all(1 <= int(d) <= MAX_OBS_SIDE for d in shape):
        raise ValueError(f"replay file {path}: obs_shape {shape.ravel()[:8].tolist()} is not up to {MAX_OBS_DIMS} "
                         f"sides of 1..{MAX_OBS_SIDE}")
    try:
        dtype = np.dtype(str(kind)) if kind.dtype.kind == "U" and kind.shape == () else None
    except Exception:  # TypeError, SyntaxError, ...: not a dtype numpy knows
        dtype = None
    if dtype is None or dtype.kind not in "biuf" or dtype.itemsize > 8:
        raise ValueError(f"replay file {path}: obs_dtype {str(kind)[:40]!r} is not a numeric dtype")
    return tuple(int(d) for d in shape), dtype
