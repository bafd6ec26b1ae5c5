"""The by-arrival alignment rule: episodes from a bag without ``episode/step``, its messages taken in
bag order (nac_ros/bags/reader.py's docstring, "By arrival"): commands paired with their action
index, each command's observation before and after it, resets where the odometry jumps, rewards
from the bag's ``reward`` topic or recomputed."""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

from nac_ros.bags.bagfile import BagError
from nac_ros.bags.decode import Odom
from nac_ros.bags.episodes import ReadContext, bag_episode
from sim import actions
from sim.episode import Episode

RESET_JUMP_M = 1.0  # an odometry jump this large between commands is a reset: the episode ends
ACTION_MATCH_NS = 50_000_000  # a cmd_action this close to a Twist is its action index


def arrival_episodes(ctx: ReadContext, arrivals: list[tuple[int, str, object]]) -> list[Episode]:
    """``arrivals`` in bag order: (bag time, kind, value); positions in this list order events."""
    index = _ArrivalIndex(ctx, arrivals)
    _check_arrivals(ctx, index)
    commands = _pair_commands(arrivals, index)
    ep = _EpisodeBuilder(ctx)
    for k, (pos, twist, action) in enumerate(commands):
        hi = commands[k + 1][0] if k + 1 < len(commands) else None
        latest = index.last_before(index.obs_kind, pos)
        nxt = index.first_between(index.obs_kind, pos, hi)  # the observation this command produced
        if latest is None or nxt is None:
            ep.close()  # no observation before it, or none before the next command: skipped, the episode ends
            continue
        if ep.chain is not None and latest != ep.chain and _reset_between(index, ep.chain, latest):
            ep.close()  # the car jumped: the sim was reset between the two commands
        if ep.chain is None:
            ep.open(ctx.observation(arrivals[latest][2], 0.0), arrivals[latest][2])
        action, linear_x = _command_action(twist, action, ep.prev_linear)
        ep.prev_linear = linear_x
        next_obs = ctx.observation(arrivals[nxt][2], actions.clamp_speed_setpoint(linear_x))
        ep.add(nxt, next_obs, action, _arrival_reward(ctx, index, pos, hi, nxt), arrivals[nxt][2])
    ep.close()
    return ep.episodes


class _ArrivalIndex:
    """The positions (in bag order) of each kind of arrival, and the look-ups the by-arrival rule makes."""

    def __init__(self, ctx: ReadContext, arrivals: list[tuple[int, str, object]]) -> None:
        self.ctx, self.arrivals = ctx, arrivals
        self.obs_kind = "obs_image" if ctx.obs == "pixels" else "obs_odom"
        self.positions: dict[str, list[int]] = {}
        for i, (_, kind, _) in enumerate(arrivals):
            self.positions.setdefault(kind, []).append(i)
        self.odom_times = [arrivals[i][0] for i in self.of("obs_odom")]

    def of(self, kind: str) -> list[int]:
        return self.positions.get(kind, [])

    def last_before(self, kind: str, pos: int) -> int | None:
        positions = self.of(kind)
        k = bisect.bisect_left(positions, pos) - 1
        return positions[k] if k >= 0 else None

    def first_between(self, kind: str, lo: int, hi: int | None) -> int | None:
        """The first position of ``kind`` after ``lo`` and before ``hi`` (None: no upper bound)."""
        positions = self.of(kind)
        k = bisect.bisect_right(positions, lo)
        return positions[k] if k < len(positions) and (hi is None or positions[k] < hi) else None

    def odom_stamp_of(self, obs_position: int) -> int | None:
        """The stamp of an observation's odometry: the same header stamp, else the nearest in bag time."""
        stamp, t = self.arrivals[obs_position][2], self.arrivals[obs_position][0]
        if self.ctx.obs == "state" or stamp in self.ctx.odoms:
            return stamp
        odom_pos = self.of("obs_odom")
        if not odom_pos:
            return None
        k = bisect.bisect_left(self.odom_times, t)
        near = [i for i in (k - 1, k) if 0 <= i < len(odom_pos)]
        _, best = min((abs(self.odom_times[i] - t), i) for i in near)  # a tie keeps the earlier one
        return self.arrivals[odom_pos[best]][2]

    def pose_of(self, obs_position: int) -> Odom | None:
        stamp = self.odom_stamp_of(obs_position)
        return None if stamp is None else self.ctx.odoms[stamp]


def _check_arrivals(ctx: ReadContext, index: _ArrivalIndex) -> None:
    if not index.of("cmd_vel") and not index.of("cmd_action"):
        raise BagError(f"{ctx.path}: no commands (cmd_vel / cmd_action messages) in the bag")
    if ctx.reward == "bag" and not index.of("reward"):
        raise BagError(f"{ctx.path}: no reward messages; pass a reward kind (lane|speed2) to recompute rewards")
    if (ctx.reward != "bag" or ctx.obs == "state") and ctx.track is None:
        raise BagError(f"{ctx.path}: the track description topic is missing (needed for rewards / state)")


def _pair_commands(arrivals: list[tuple[int, str, object]],
                   index: _ArrivalIndex) -> list[tuple[int, tuple[float, float] | None, int | None]]:
    """The commands as (position, twist, action index): each Twist with the nearest index sent within
    ACTION_MATCH_NS of it and not taken by an earlier Twist (else None); lone indices if no Twist."""
    twists, free = index.of("cmd_vel"), list(index.of("cmd_action"))
    if not twists:
        return [(i, None, arrivals[i][2]) for i in free]
    commands = []
    for i in twists:
        t = arrivals[i][0]
        near = [(abs(arrivals[j][0] - t), j) for j in free if abs(arrivals[j][0] - t) <= ACTION_MATCH_NS]
        j = min(near)[1] if near else None  # free is in bag order: a tie keeps the earlier index
        if j is not None:
            free.remove(j)
        commands.append((i, arrivals[i][2], None if j is None else arrivals[j][2]))
    return commands


def _reset_between(index: _ArrivalIndex, a_pos: int, b_pos: int) -> bool:
    """Whether the car's odometry moved more than RESET_JUMP_M between two observations."""
    a, b = index.pose_of(a_pos), index.pose_of(b_pos)
    return a is not None and b is not None and math.hypot(b.x - a.x, b.y - a.y) > RESET_JUMP_M


def _command_action(twist: tuple[float, float] | None, action: int | None, prev_linear: float) -> tuple[int, float]:
    """A command's action index (sent with it, else decoded from the Twist) and its linear speed (the
    Twist's, else what the index commands from the previous set-point)."""
    if action is None:
        action = actions.twist_to_action(twist[0], twist[1], prev_linear)
    linear_x = twist[0] if twist is not None else actions.action_to_twist(action, prev_linear).linear_x
    return action, linear_x


def _arrival_reward(ctx: ReadContext, index: _ArrivalIndex, pos: int, hi: int | None, nxt: int) -> float:
    """The reward of the command at ``pos``: the first reward message before the next command
    (``hi``), or recomputed from the odometry of its next observation (damage unknown: 0)."""
    if ctx.reward != "bag":
        return ctx.recomputed_reward(index.odom_stamp_of(nxt), 0.0)
    r = index.first_between("reward", pos, hi)
    if r is None:
        raise BagError(f"{ctx.path}: no reward message between the command at {index.arrivals[pos][0]} ns and the next")
    return index.arrivals[r][2]


@dataclass
class _EpisodeBuilder:
    """The episode being read by arrival and those already closed. ``chain`` is the position of the
    last step's next observation (the next step's observation); None while no episode is open."""

    ctx: ReadContext
    episodes: list[Episode] = field(default_factory=list)
    obs: list = field(default_factory=list)
    acts: list = field(default_factory=list)
    rews: list = field(default_factory=list)
    mus: list = field(default_factory=list)
    stamps: list = field(default_factory=list)  # header stamps of the observations
    chain: int | None = None
    prev_linear: float = 0.0  # the previous command's speed, for decoding Twists and set-points

    def open(self, first_obs: int, stamp: int) -> None:
        self.prev_linear = 0.0
        self.obs.append(first_obs)
        self.stamps.append(int(stamp))

    def add(self, next_position: int, next_obs: int, action: int, reward: float, stamp: int) -> None:
        self.obs.append(next_obs)
        self.stamps.append(int(stamp))
        self.acts.append(int(action))
        self.rews.append(reward)
        self.mus.append(float("nan"))  # no behaviour probabilities without episode/step
        self.chain = next_position

    def close(self) -> None:
        if self.acts:  # the bag cannot tell a terminal: every episode ends truncated
            self.episodes.append(bag_episode(self.ctx, self.obs, self.acts, self.rews, self.mus, False, True, self.stamps))
        self.obs, self.acts, self.rews, self.mus, self.stamps, self.chain = [], [], [], [], [], None
