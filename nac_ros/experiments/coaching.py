"""A trained policy driving with the scripted coach beside it (sim/coach.py): the driver behind
``nac-demos --driver coach --checkpoint P``, whose bags hold takeovers as a coached recording does."""
from __future__ import annotations

from collections import Counter

from nac_ros.bags import schema
from nac_ros.learning.policy import Policy
from sim.coach import ScriptedCoach
from sim.person import PersonDriver


class CoachedDriver:
    """The policy acts on every step (its frame stack and set-point follow the car); the coach decides
    who drives. After each :meth:`act_labelled`, ``actor`` is that step's ``cmd_actor`` message."""

    def __init__(self, policy: Policy, coach: ScriptedCoach):
        if policy.spec.mode != "state":
            raise ValueError("the scripted coach drives with state policies (nac-train --obs state)")
        self.policy, self.coach = policy, coach
        self.actor: dict | None = None
        self.steps: Counter = Counter()  # steps by actor
        self.takeovers = 0

    @classmethod
    def of(cls, checkpoint: str, person_style: str, seed: int) -> CoachedDriver:
        person = PersonDriver(person_style, seed=seed, stop_probability=0.0)  # a coach does not stop for fun
        return cls(Policy.from_checkpoint(checkpoint, seed=seed), ScriptedCoach(person))

    def reset(self, env=None, seed: int | None = None) -> None:
        self.coach.reset(env, seed=seed)
        self.policy.start_episode()

    def act_labelled(self, env) -> tuple[int, None, None]:
        wanted = self.policy.act(env.unwrapped.state_observation())
        before = self.coach.driving
        actor, action = self.coach.act(env, wanted)
        self.takeovers += int(self.coach.driving and not before)
        self.steps[actor] += 1
        self.actor = schema.actor_record(actor, action, wanted)
        return action, None, None
