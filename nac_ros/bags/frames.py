"""Where one read's observations are stored as they are decoded, and their gathering in replay slot
order without a second copy (nac_ros/bags/reader.py's docstring, "Memory")."""
from __future__ import annotations

from array import array
from typing import TYPE_CHECKING

import numpy as np

from sim.observation import state_observations

if TYPE_CHECKING:
    from nac_ros.bags.decode import Odom
    from sim.track import Track


class ObservationStore:
    """Where one read's observations go as they are decoded, each once: camera frames into one
    preallocated (rows, size, size) uint8 array; state vectors as the poses they are computed from,
    turned into vectors a bag at a time (:meth:`compute_states`: one batched call costs 20-40x less a
    pose than a call per pose); an episode holds their row numbers until :meth:`in_slot_order` turns
    the rows into one array in replay slot order."""

    def __init__(self, frame_rows: int, image_size: int) -> None:
        # np.zeros is lazily backed: rows of re-sent frames (one stamp, several messages) cost nothing
        self.frames = np.zeros((max(frame_rows, 1), image_size, image_size), dtype=np.uint8)
        self.frames_used = 0
        self.states: list[np.ndarray] = []  # (n, D) blocks of computed state rows, one per bag
        self.state_rows = 0  # rows handed out: computed + pending
        self.pending = array("d")  # (x, y, yaw, speed, set-point) of each pending row, flat: 40 bytes a row

    def add_frame(self, frame: np.ndarray) -> int:
        if self.frames_used == len(self.frames):  # more frames than the metadata counted: grow (a copy)
            self.frames = np.concatenate([self.frames, np.zeros_like(self.frames[: len(self.frames) // 2 + 1])])
        self.frames[self.frames_used] = frame
        self.frames_used += 1
        return self.frames_used - 1

    def add_state(self, odom: Odom, setpoint: float) -> int:
        """The row of the state at this pose; it is computed by the next :meth:`compute_states`."""
        self.pending.extend((odom.x, odom.y, odom.yaw, odom.speed, setpoint))
        self.state_rows += 1
        return self.state_rows - 1

    def compute_states(self, track: Track) -> None:
        """The pending rows' state vectors, all at once, on ``track`` (that of the bag they came from)."""
        if self.pending:
            self.states.append(state_observations(track, *np.frombuffer(self.pending, dtype=float).reshape(-1, 5).T))
            self.pending = array("d")

    def in_slot_order(self, obs: str, order: np.ndarray) -> np.ndarray:
        """The observations of rows ``order`` (one per replay slot), as one array."""
        if obs == "state":
            return np.concatenate(self.states)[order]
        return gather_in_place(self.frames, order)


_MOVE_ROWS = 1024  # frames moved per block by gather_in_place (7 MB of 84x84 frames)


def gather_in_place(frames: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``frames[order]`` without a second copy of the frames. Frames are decoded in bag order and the
    slots follow it episode by episode, so a slot's frame lies at or after the slot (order[i] >= i):
    moving the rows front to back, a block at a time, never overwrites a row a later slot still needs.
    Otherwise (episodes out of bag order, a frame reused by the by-arrival rule) a gathered copy."""
    n = len(order)
    if n > len(frames) or np.any(order < np.arange(n)):
        return frames[order]
    for lo in range(0, n, _MOVE_ROWS):
        src = order[lo:lo + _MOVE_ROWS]
        if not np.array_equal(src, np.arange(lo, lo + len(src))):  # rows already in place stay
            frames[lo:lo + len(src)] = frames[src]  # fancy indexing reads the block before writing it
    return frames[:n]
