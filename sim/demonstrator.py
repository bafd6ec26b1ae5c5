"""Scripted demonstrators that drive with privileged state, with the paper's imperfection knob.

``ScriptedExpert`` scores all 9 actions at the current state by a short model-predictive rollout
(take the action for one 0.2 s step, then follow its own lane-keeping feedback law for the rest of
the horizon) on a kinematic model of the car that knows the drive controller's grip cap, the target
lane (the one whose next obstacle is farther away when the current one is blocked) and the target
speed (slower before and in the turns). The score is the discounted lane reward against the target
lane, with a crash (predicted overlap with an obstacle or leaving the road) costing
``CRASH_PENALTY`` per remaining step. The best action maximises the score, the worst minimises it —
the analogue of the paper's ``argmax``/``argmin Q``.

Behaviour policy μ(·|s) (exact, see :meth:`ScriptedExpert.action_probs`): with probability ``1 − ε``
the expert acts on purpose, with ``ε`` uniformly at random; acting on purpose it takes the worst
action with probability ``p``, else its best. The human-like style ("human-like") additionally
hesitates: with probability ``h`` (drawn per episode) it goes straight instead of turning, and draws
per episode whether it is conservative (slow, brakes early, changes lanes early) or aggressive.
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from sim import actions
from sim.track import INNER_LANE, OUTER_LANE, Track

CRASH_PENALTY = 10.0
EDGE_MARGIN = 0.12  # m inside the edge line that the scoring already counts as off the road
HESITATION_TOLERANCE = 3.0  # score units a hesitant straight may cost against the best action
OVERSPEED_COST = 3.0  # per (m/s)² above the expert's target speed, per step
PLANNED_BRAKE = 2.0  # m/s², the deceleration the expert plans with (the car brakes at up to 3)
_STEER_SIGN = np.array([+1.0, 0.0, -1.0])  # steer index → sign of yaw rate (left +)


class ScriptedExpert:
    """Privileged-state driver; ``p`` = probability of its worst action, ``epsilon`` of a random one."""

    HORIZON = 8  # control steps (1.6 s) per scoring rollout
    MODEL_DT = 0.1  # s, Euler step of the kinematic model (2 per control step)
    DISCOUNT = 0.95

    def __init__(self, p: float = 0.0, epsilon: float = 0.01, style: str = "expert", seed: int = 0):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p (probability of the worst action) must be in [0, 1], got {p!r}")
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
        if style not in ("expert", "human-like"):
            raise ValueError(f"style must be 'expert' or 'human-like', got {style!r}")
        self.p = float(p)
        self.epsilon = float(epsilon)
        self.style = style
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.episode_style: dict[str, Any] = {}
        self._set_style("expert")

    # ----- per-episode style --------------------------------------------------------------------
    def _set_style(self, kind: str, hesitation: float = 0.0, speed_scale: float = 1.0,
                   lateral_accel: float = 1.1, lookahead_time: float = 2.0) -> None:
        self.episode_style = {"kind": kind, "hesitation": hesitation, "speed_scale": speed_scale,
                              "lateral_accel": lateral_accel, "lookahead_time": lookahead_time}

    def reset(self, env, seed: int | None = None) -> None:
        """Start of an episode: optionally reseed; the human-like style draws its style here."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        if self.style == "expert":
            self._set_style("expert")
        elif self.rng.random() < 0.5:
            self._set_style("conservative", hesitation=float(self.rng.uniform(0.1, 0.3)),
                            speed_scale=float(self.rng.uniform(0.55, 0.75)),
                            lateral_accel=float(self.rng.uniform(1.0, 1.3)),
                            lookahead_time=float(self.rng.uniform(2.2, 3.0)))
        else:
            self._set_style("aggressive", hesitation=float(self.rng.uniform(0.05, 0.2)),
                            speed_scale=float(self.rng.uniform(0.9, 1.0)),
                            lateral_accel=float(self.rng.uniform(1.3, 1.6)),
                            lookahead_time=float(self.rng.uniform(1.4, 1.9)))

    # ----- scoring ------------------------------------------------------------------------------
    def target_lane(self, track: Track, x: float, y: float, speed: float) -> int:
        """Stay in the nearest lane unless an obstacle blocks it within the lookahead and the other is freer."""
        return target_lane(track, x, y, speed, self.episode_style["lookahead_time"])

    def _target_speed(self, track: Track, s: np.ndarray, offset_target: float) -> np.ndarray:
        """Fastest set-point the expert accepts at arc lengths ``s``: its top speed, capped by a
        braking envelope down to its turn speed (``v² = v_turn² + 2·b·distance to the next turn``)."""
        cfg = track.config
        v_max = actions.MAX_SPEED * self.episode_style["speed_scale"]
        v_turn = min(v_max, math.sqrt(self.episode_style["lateral_accel"] * (cfg.radius - offset_target)))
        dist = np.maximum(track.distance_to_turn(s) - 0.5, 0.0)
        return np.minimum(v_max, np.sqrt(v_turn ** 2 + 2 * PLANNED_BRAKE * dist))

    def scores(self, env) -> np.ndarray:
        """Own score of each of the 9 actions at the env's current state (higher = better)."""
        env = env.unwrapped  # accessors live on the TrackEnv itself, under any wrapper
        track: Track = env.track
        x, y, yaw = env.car_pose()
        v = env.car_velocity()[0]
        sp = env.speed_setpoint
        d_target = track.lane_offset(self.target_lane(track, x, y, v))
        n = actions.NUM_ACTIONS
        steer = np.array([actions.decompose(a)[0] for a in range(n)])
        X, Y, YAW = np.full(n, x), np.full(n, y), np.full(n, yaw)
        V = np.full(n, v)
        SP = np.array([actions.next_speed_setpoint(a, sp) for a in range(n)])
        W = _STEER_SIGN[steer] * actions.YAW_RATE
        drive = env.world.drive
        lw = track.config.lane_width
        alive = np.ones(n, dtype=bool)
        score = np.zeros(n)
        for k in range(self.HORIZON):
            if k > 0:  # continuation: the expert's own feedback law
                W = lane_keeping_yaw_rate(track, X, Y, YAW, V, d_target)
                v_tgt = self._target_speed(track, track.frame(X, Y).s, d_target)
                SP = np.clip(np.where(SP < v_tgt - 1e-9, SP + actions.SPEED_STEP,
                                      np.where(SP > v_tgt + actions.SPEED_STEP / 2, SP - actions.SPEED_STEP, SP)),
                             0.0, actions.MAX_SPEED)
            for _ in range(round(0.2 / self.MODEL_DT)):
                dt = self.MODEL_DT
                V = V + np.clip(SP - V, -drive.max_brake * dt, drive.max_accel * dt)
                v_floor = np.maximum(np.abs(V), drive.min_steer_speed)
                cap = np.minimum(drive.max_lateral_accel / v_floor,
                                 np.abs(V) * math.tan(drive.max_steer) / drive.wheelbase)
                w_eff = np.clip(W, -cap, cap)
                YAW = YAW + w_eff * dt
                X = X + V * np.cos(YAW) * dt
                Y = Y + V * np.sin(YAW) * dt
            f = track.frame(X, Y)
            theta = YAW - f.road_yaw
            r = (np.cos(theta) - np.abs(np.sin(theta)) - np.abs(f.offset - d_target) / lw) * V
            # speed discipline: the lane reward pays for speed, grip does not forgive it in the turns
            r -= OVERSPEED_COST * np.maximum(V - self._target_speed(track, f.s, d_target), 0.0) ** 2
            crashed = (np.abs(f.offset) > lw - EDGE_MARGIN) | _hits_obstacle(track, X, Y, YAW)
            newly = alive & crashed
            remaining = sum(self.DISCOUNT ** j for j in range(k, self.HORIZON))
            score = np.where(newly, score - CRASH_PENALTY * remaining, score)
            score = np.where(alive & ~crashed, score + self.DISCOUNT ** k * r, score)
            alive &= ~crashed
        return score

    # ----- behaviour policy -----------------------------------------------------------------------
    def _choices(self, sc: np.ndarray) -> tuple[int, int, int, float]:
        """(best, worst, hesitant action, hesitation probability) at scores ``sc``."""
        best = int(np.argmax(sc))  # ties → lowest index (deterministic)
        worst = int(np.argmin(sc))
        hesitant = actions.action_index(1, actions.decompose(best)[1])  # same throttle, no turn
        h = self.episode_style["hesitation"]
        if sc[hesitant] < sc[best] - HESITATION_TOLERANCE:
            h = 0.0  # hesitant, not suicidal: no hesitation where going straight is much worse
        return best, worst, hesitant, h

    def action_probs(self, env, scores: np.ndarray | None = None) -> np.ndarray:
        """μ(·|s): the exact distribution :meth:`act` samples from at this state."""
        sc = self.scores(env) if scores is None else scores
        best, worst, hesitant, h = self._choices(sc)
        eps, p = self.epsilon, self.p
        probs = np.full(actions.NUM_ACTIONS, eps / actions.NUM_ACTIONS)
        probs[best] += (1 - eps) * (1 - p) * (1 - h)
        probs[hesitant] += (1 - eps) * (1 - p) * h
        probs[worst] += (1 - eps) * p
        return probs

    def act_labelled(self, env, scores: np.ndarray | None = None) -> tuple[int, bool, np.ndarray]:
        """(action, mistake, μ(·|s)): one draw from μ made the way μ is composed (ε random, else the
        worst action with probability ``p``, else hesitant or best), so it is known whether the action
        was the deliberate mistake — the worst-action draw, where the worst differs from the best. The
        ground truth that nac-inspect is checked against; the action has the distribution of :meth:`act`."""
        sc = self.scores(env) if scores is None else scores
        best, worst, hesitant, h = self._choices(sc)
        probs = self.action_probs(env, sc)
        if self.rng.random() < self.epsilon:
            return int(self.rng.integers(actions.NUM_ACTIONS)), False, probs
        if self.rng.random() < self.p:
            return worst, worst != best, probs
        return (hesitant if self.rng.random() < h else best), False, probs

    def act(self, env, probs: np.ndarray | None = None) -> int:
        """Sample an action from μ(·|s); pass ``probs`` from :meth:`action_probs` to avoid re-scoring."""
        probs = self.action_probs(env) if probs is None else np.asarray(probs, dtype=float)
        if probs.shape != (actions.NUM_ACTIONS,) or not np.isclose(probs.sum(), 1.0) or (probs < 0).any():
            raise ValueError(f"probs must be a distribution over {actions.NUM_ACTIONS} actions, got {probs!r}")
        return int(self.rng.choice(actions.NUM_ACTIONS, p=probs / probs.sum()))


def lane_keeping_yaw_rate(track: Track, x, y, yaw, speed, target_offset: float):
    """The yaw rate (rad/s, clipped to ±YAW_RATE) that steers toward the lane at ``target_offset``:
    heading error to a desired approach angle, plus the road's curvature feed-forward. Vectorised."""
    f = track.frame(x, y)
    theta = np.arctan2(np.sin(yaw - f.road_yaw), np.cos(yaw - f.road_yaw))
    psi_des = -np.clip(0.8 * (f.offset - target_offset), -0.3, 0.3)
    return np.clip(2.5 * (psi_des - theta) + speed * f.curvature, -actions.YAW_RATE, actions.YAW_RATE)


def target_lane(track: Track, x: float, y: float, speed: float, lookahead_time: float) -> int:
    """Stay in the nearest lane unless an obstacle blocks it within the look-ahead (``4 m + lookahead_time ·
    speed``) and the other is freer."""
    q = track.query(x, y, 0.0)
    lookahead = 4.0 + lookahead_time * max(speed, 0.0)
    nearest_block = {INNER_LANE: math.inf, OUTER_LANE: math.inf}
    for ob in track.obstacles:
        ds = track.arc_delta(q.progress_s, ob.s)
        if -(ob.length / 2 + 0.6) <= ds <= lookahead:  # ahead, or still alongside the car
            nearest_block[ob.lane] = min(nearest_block[ob.lane], ds)
    other = OUTER_LANE if q.lane == INNER_LANE else INNER_LANE
    if nearest_block[q.lane] < math.inf and nearest_block[other] > nearest_block[q.lane]:
        return other
    return q.lane


def _hits_obstacle(track: Track, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Predicted overlap of the car (two circles along its body) with any obstacle box."""
    hit = np.zeros(np.shape(x), dtype=bool)
    radius = 0.18  # m: half the car's width plus a small safety margin
    for along in (0.05, 0.3):  # rear and front circle centres ahead of base_link
        px = x + along * np.cos(yaw)
        py = y + along * np.sin(yaw)
        for ob in track.obstacles:
            c, s = math.cos(ob.yaw), math.sin(ob.yaw)
            lx = (px - ob.x) * c + (py - ob.y) * s
            ly = -(px - ob.x) * s + (py - ob.y) * c
            dx = np.maximum(np.abs(lx) - ob.length / 2, 0.0)
            dy = np.maximum(np.abs(ly) - ob.width / 2, 0.0)
            hit |= dx * dx + dy * dy < radius * radius
    return hit


def rollout(env, policy: "ScriptedExpert | Callable[[np.ndarray], int]", n_episodes: int, seed: int = 0,
            max_steps: int | None = None, record_poses: bool = False) -> list[dict]:
    """Run ``n_episodes`` episodes (env reset with ``seed + i``) and return per-episode stats.

    ``policy`` is a :class:`ScriptedExpert` (reset per episode with a seed derived from ``seed`` and
    the episode index, so the whole rollout is reproducible) or any callable ``obs -> action``.
    Each stat: return, length, damage (steps with damage), progress (m), laps, termination_reason,
    style; plus ``poses`` [(x, y, yaw), ...] with ``record_poses``.
    """
    if int(n_episodes) != n_episodes or n_episodes < 1:
        raise ValueError(f"n_episodes must be a positive integer, got {n_episodes!r}")
    is_expert = isinstance(policy, ScriptedExpert)
    if not is_expert and not callable(policy):
        raise ValueError(f"policy must be a ScriptedExpert or a callable obs -> action, got {type(policy).__name__}")
    stats = []
    for i in range(int(n_episodes)):
        obs, info = env.reset(seed=seed + i)
        if is_expert:
            policy.reset(env, seed=int(np.random.SeedSequence([policy.seed, seed, i]).generate_state(1)[0]))
        ret, length, damage = 0.0, 0, 0
        poses = [info["pose"]]
        while True:
            a = policy.act(env) if is_expert else int(policy(obs))
            obs, r, terminated, truncated, info = env.step(a)
            ret += r
            length += 1
            damage += int(info["damage"] > 0)
            if record_poses:
                poses.append(info["pose"])
            if terminated or truncated or (max_steps is not None and length >= max_steps):
                reason = info["termination_reason"]
                break
        st = {"episode": i, "return": ret, "length": length, "damage": damage,
              "progress": info["progress"], "laps": info["progress"] / env.unwrapped.track.length,
              "termination_reason": reason, "style": policy.episode_style.get("kind") if is_expert else None}
        if record_poses:
            st["poses"] = poses
        stats.append(st)
    return stats
