"""Record a scripted driver straight to a bag, in-process, exactly as the ROS graph would.

Two drivers: the scripted expert (``sim/demonstrator.py``, with the paper's imperfection knob
``corrupt``) and the person-like keyboard driver (``sim/person.py``: taps, a held set-point, reaction
delay, slips, stops; ``driver="person"``, ``person_style``). A person's behaviour policy is unknown,
so its step records carry no ``behaviour_prob``, as a real person's recording does not.

The episode loop mirrors sim_node in lock-step mode (reset seeds ``seed + episode``, sim time that
runs on across episodes with one control period per reset, the observation after the last step
published too) with the demonstrator in the place of teleop_node, so the bag matches one that
recorder_node writes from ``sim_node`` + a driver. The rollout's own transitions are returned for
checking (the round-trip test reads the bag back and compares).

The person-like and coach drivers stand for a person at the real-time sim (``nac-loop teleop`` /
``coach``), which does not step while the car stands still and the command keeps it so
(``sim.actions.waits_standing``): their decisions there are made (a reaction delay runs out, a stop
ends) but no step is taken or recorded, so their bags hold no idle time, as a cockpit recording does.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from nac_ros.bags import schema
from nac_ros.bags.writer import DemoBagWriter
from sim import actions
from sim.demonstrator import ScriptedExpert
from sim.env import TrackEnv
from sim.episode import Episode
from sim.person import STYLES as PERSON_STYLES
from sim.person import PersonDriver
from sim.track import TrackConfig

STYLES = ("expert", "human-like")
DRIVERS = ("scripted", "person", "coach")
PEOPLE = ("person", "coach")  # drivers that stand for a person at the real-time sim (its waiting rule applies)
MAX_WAIT_DECISIONS = 1000  # a person who never drives off is a bug, not a recording  # coach: a policy driving with a scripted coach (passed in as ``driver``)


@dataclass
class DemoConfig:
    transitions: int = 3000  # stop after the episode in which this many transitions are reached
    corrupt: tuple[float, ...] = (0.0,)  # p: probability of the demonstrator's worst action (its own
    # scoring); several values make a mixed-quality bag, episode i driven with corrupt[i % len(corrupt)]
    epsilon: float = 0.01  # uniform random actions on top
    style: str = "expert"  # or "human-like": style drawn per episode (scripted driver)
    driver: str = "scripted"  # or "person": the keyboard driver of sim/person.py; "coach": see ``checkpoint``
    person_style: tuple[str, ...] = ("normal",)  # person: careful / normal / fast; several alternate by episode
    seed: int = 0  # demonstrator and reset seeds
    track_seed: int = 0
    n_obstacles: int | None = None  # None = the track's default
    reward: str = "lane"
    time_limit: int = 500  # steps per episode
    image_size: int = 84
    storage: str = "mcap"
    checkpoint: str | None = None  # coach: the policy that drives while sim/coach.py's coach watches

    def validate(self) -> None:
        if self.transitions < 1:
            raise ValueError(f"transitions must be >= 1, got {self.transitions}")
        self.corrupt = tuple(float(p) for p in (self.corrupt if isinstance(self.corrupt, (tuple, list)) else [self.corrupt]))
        if not self.corrupt or not all(0.0 <= p <= 1.0 for p in self.corrupt):
            raise ValueError(f"corrupt must be one or more probabilities in [0, 1], got {self.corrupt}")
        if self.style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {self.style!r}")
        if self.driver not in DRIVERS:
            raise ValueError(f"driver must be one of {DRIVERS}, got {self.driver!r}")
        self.person_style = tuple([self.person_style] if isinstance(self.person_style, str) else self.person_style)
        if not self.person_style or any(s not in PERSON_STYLES for s in self.person_style):
            raise ValueError(f"person_style must be one or more of {tuple(PERSON_STYLES)}, got {self.person_style}")
        if self.driver != "scripted" and self.corrupt != (0.0,):
            raise ValueError("corrupt is the scripted driver's knob; the person driver makes its own slips")
        if (self.driver == "coach") != (self.checkpoint is not None):
            raise ValueError("the coach driver needs the checkpoint of the policy it coaches, and only it takes one")


@dataclass
class Rollout:
    """What the demonstrator did: per episode, pixel frames, state vectors and the transitions."""

    pixel_episodes: list[Episode]
    state_episodes: list[Episode]
    mistakes: list[np.ndarray]  # per episode, (T,) bool: the step's action was the deliberate worst-action draw


def record_demonstrations(path: str | Path, cfg: DemoConfig, progress: bool = True, driver=None) -> Rollout:
    """``driver`` (``cfg.driver == "coach"``): an object with ``reset(env, seed)`` and ``act_labelled(env)``
    whose ``actor`` after each step is the step record's ``cmd_actor`` message (schema.actor_record)."""
    cfg.validate()
    if (driver is None) == (cfg.driver == "coach"):
        raise ValueError("record_demonstrations: a coach driver is passed as driver=, and only for driver 'coach'")
    track_kwargs = {"seed": cfg.track_seed}
    if cfg.n_obstacles is not None:
        track_kwargs["n_obstacles"] = cfg.n_obstacles
    env = TrackEnv(obs_mode="pixels", track_config=TrackConfig(**track_kwargs), reward=cfg.reward,
                   image_size=cfg.image_size, time_limit=cfg.time_limit)
    experts = [driver] if driver is not None else _drivers(cfg)
    rollout = Rollout([], [], [])
    total, episode, offset_ns = 0, 0, 0
    bar = tqdm(total=cfg.transitions, desc="nac-demos", unit="tr", disable=not progress, dynamic_ncols=True)
    with DemoBagWriter(path, storage=cfg.storage) as bag:
        description = env.description()
        description["demonstrator"] = asdict(cfg)
        bag.write_track(description, 0)
        while total < cfg.transitions:
            expert = experts[episode % len(experts)]
            steps, offset_ns = _record_episode(bag, env, expert, cfg, episode, offset_ns, rollout, str(path), bar)
            total += steps
            episode += 1
    bar.close()
    env.close()
    return rollout


def _drivers(cfg: DemoConfig) -> list:
    """The drivers of the episodes in turn: one person per style, or one scripted expert per ``corrupt``."""
    if cfg.driver == "person":
        return [PersonDriver(style, seed=cfg.seed + k) for k, style in enumerate(cfg.person_style)]
    return [ScriptedExpert(p=p, epsilon=cfg.epsilon, style=cfg.style, seed=cfg.seed + k)
            for k, p in enumerate(cfg.corrupt)]


def _record_episode(bag: DemoBagWriter, env: TrackEnv, expert, cfg: DemoConfig, episode: int, offset_ns: int,
                    rollout: Rollout, source: str, bar) -> tuple[int, int]:
    """One episode into ``bag`` and ``rollout``; (its steps, the sim time the next episode starts at)."""
    people = cfg.driver in PEOPLE  # they drive the real-time sim, which waits while the car stands
    frame, _ = env.reset(seed=cfg.seed + episode)
    expert.reset(env, seed=int(np.random.SeedSequence([cfg.seed, episode]).generate_state(1)[0]))
    frames, states = [frame], [env.state_observation()]
    acts, rews, mus, slips = [], [], [], []
    obs_stamp = offset_ns
    bag.write_observation(env, obs_stamp, frame)
    setpoint = 0.0
    terminated = truncated = False
    step = waited = 0
    while not (terminated or truncated):
        a, mistake, mu = expert.act_labelled(env)
        twist = actions.action_to_twist(a, setpoint)  # what env.step(a) commands
        if people and actions.waits_standing(float(env.car_velocity()[0]), setpoint, twist.linear_x):
            waited += 1  # the real-time sim waits: a person's recording has no idle step
            if waited > MAX_WAIT_DECISIONS:
                raise RuntimeError(f"the {cfg.driver} driver stood still for {waited} decisions")
            continue
        waited = 0
        bag.write_command(a, twist.linear_x, twist.angular_z, obs_stamp)
        frame, reward, terminated, truncated, info = env.step(a)
        setpoint = info["speed_setpoint"]
        next_stamp = offset_ns + int(round(env.sim_time * 1e9))
        record = schema.step_record(
            episode=episode, step=step, obs_stamp_ns=obs_stamp, next_obs_stamp_ns=next_stamp, action=a,
            linear_x=twist.linear_x, angular_z=twist.angular_z, reward=reward, reward_kind=cfg.reward,
            info=info, terminated=terminated, truncated=truncated,
            behaviour_prob=None if mu is None else float(mu[a]),
            mistake=mistake, actor=getattr(expert, "actor", None),
        )
        bag.write_step(record, next_stamp)
        bag.write_observation(env, next_stamp, frame)
        frames.append(frame)
        states.append(env.state_observation())
        acts.append(a)
        rews.append(reward)
        mus.append(np.nan if mu is None else mu[a])
        slips.append(mistake)
        obs_stamp = next_stamp
        step += 1
        bar.update(1)
    for store, obs in ((rollout.pixel_episodes, frames), (rollout.state_episodes, states)):
        store.append(Episode(np.stack(obs), np.asarray(acts, np.int64), np.asarray(rews, np.float32),
                             bool(terminated), bool(truncated), np.asarray(mus, np.float32), source))
    rollout.mistakes.append(np.asarray(slips, dtype=bool))
    return step, obs_stamp + schema.CONTROL_PERIOD_NS  # a reset takes one control period
