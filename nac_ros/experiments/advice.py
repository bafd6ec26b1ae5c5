"""What nac-train tells a user about their recording and about the policy it trained from it.

A policy learned from a recording can only be as varied as the recording. Each rule below looks for
one way a recording falls short, with a threshold fixed here (not tuned on any result), and says what
to record instead. The rules read only the episodes' actions, lengths and ends, so they hold for bags
of any observation kind.

Rules (one line each when they fire)
    short       fewer than ``SHORT_STEPS`` transitions (5 minutes at 5 Hz is 1500).
    narrow      one action takes more than ``DOMINANT_SHARE`` of the steps.
    no speed-up the accelerate actions are under ``ACCELERATE_SHARE`` of the steps: a greedy policy,
                which picks the most frequent action of a state, may never leave the start.
    steady      the speed set-point never changes after each episode's first ``SETTLE_STEPS`` steps: no
                example of slowing for a turn or an obstacle.
    no ends     no episode ends terminated (crash, off the road, wrong way, stuck): the recording holds
                no example of what a crash costs; the critic learns it only while fine-tuning.
    crashes     (after training) the policy's greedy episodes end terminated in more than
                ``CRASH_SHARE`` of the evaluation episodes and last less than ``SHORT_LIFE`` of the
                demonstrations' mean episode length.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from sim import actions
from sim.episode import Episode

SHORT_STEPS = 1000
DOMINANT_SHARE = 0.8
ACCELERATE_SHARE = 0.02
SETTLE_STEPS = 20
CRASH_SHARE = 0.2
SHORT_LIFE = 0.5


def _setpoints(acts: np.ndarray) -> np.ndarray:
    """The speed set-point after each action of an episode (it starts at 0 at a reset)."""
    out, sp = np.empty(len(acts)), 0.0
    for i, a in enumerate(acts):
        sp = out[i] = actions.next_speed_setpoint(int(a), sp)
    return out


@dataclass(frozen=True)
class Recording:
    """What the rules read of a recording's episodes (kept small: the episodes themselves are handed to
    the replay buffer, which empties their list)."""

    actions: tuple[np.ndarray, ...]  # per episode
    terminated: tuple[bool, ...]

    @classmethod
    def of(cls, episodes: list[Episode]) -> "Recording":
        return cls(tuple(np.asarray(ep.actions) for ep in episodes), tuple(bool(ep.terminated) for ep in episodes))

    @property
    def mean_length(self) -> float:
        return float(np.mean([len(a) for a in self.actions])) if self.actions else 0.0


def recording_advice(rec: Recording) -> list[str]:
    """The rules of the module docstring that a recording breaks, one line each."""
    acts = np.concatenate(rec.actions) if rec.actions else np.zeros(0, np.int64)
    n = len(acts)
    if n == 0:
        return []
    lines = []
    if n < SHORT_STEPS:
        lines.append(f"short: {n} steps ({n / 300:.1f} min at 5 Hz); record at least {SHORT_STEPS} "
                     f"({SHORT_STEPS / 300:.1f} min), better 1500 or more, for a policy that generalises")
    action, count = Counter(acts.tolist()).most_common(1)[0]
    if count / n > DOMINANT_SHARE:
        lines.append(f"narrow: {actions.ACTION_NAMES[action]} is {count / n:.0%} of the steps; the policy sees "
                     f"little else (steer through turns and around obstacles, change the speed)")
    accelerate = np.isin(acts, [actions.action_index(s, 0) for s in range(3)]).mean()
    if accelerate < ACCELERATE_SHARE:
        lines.append(f"no speed-up: accelerate is {accelerate:.1%} of the steps; a greedy policy may never leave "
                     f"the start line: speed up and slow down now and then while you drive")
    varied = [len(a) > SETTLE_STEPS and np.ptp(_setpoints(a)[SETTLE_STEPS:]) > 0 for a in rec.actions]
    if not any(varied):
        lines.append(f"steady: the speed set-point never changes after the first {SETTLE_STEPS} steps of an "
                     f"episode: no example of slowing for turns or obstacles (brake before them, speed up after)")
    if not any(rec.terminated):
        lines.append("no ends: no episode ends in a crash or off the road: nothing in it shows what a crash "
                     "costs (fine-tuning learns it; recording a few near-misses and recoveries helps)")
    return lines


def policy_advice(crash_share: float, mean_length: float, rec: Recording) -> list[str]:
    """One line if the trained policy crashes far earlier than the demonstrations' episodes last."""
    demo_length = rec.mean_length
    if crash_share > CRASH_SHARE and mean_length < SHORT_LIFE * demo_length:
        return [f"crashes: the policy crashed in {crash_share:.0%} of its evaluation episodes, after "
                f"{mean_length:.0f} steps on average, where the demonstrations' episodes last {demo_length:.0f}: "
                f"record more driving where it fails (the turns and obstacles of its first {mean_length:.0f} "
                f"steps), or fine-tune longer (--online-steps)"]
    return []
