"""``TrackEnv``: the Gymnasium env of the PyBullet track world (5 Hz control, physics ≥ 100 Hz).

Actions: ``Discrete(9)`` from sim/actions.py (``a = 3*steer + throttle``); ``step(a)`` converts the
action into a Twist set-point and calls :meth:`TrackEnv.step_twist`, which ROS users may call with any
Twist. Observations: ``pixels`` (the forward camera, uint8 (H, W) mono8 or (H, W, 3) rgb8) or
``state`` (float32 vector, fields in sim/observation.py's :data:`STATE_FIELDS`, computed by
:func:`state_observation`, a pure function of the track and the odometry). Frame stacking is the learner's
(nac_ros/learning/policy.py ``FrameStacker``, the replay buffer), not the env's.

Episode ends (TORCS practice, checked in this order after every step):
  terminated ``crash``      the car touched a wall or an obstacle during the step (damage = 1);
  terminated ``off_road``   base_link beyond a road edge line (|offset| > lane_width);
  terminated ``wrong_way``  net arc-length progress over the last ``wrong_way_steps`` < −``wrong_way_distance``;
  terminated ``stuck``      progress over the last ``stuck_steps`` < ``stuck_distance``;
  truncated  ``time_limit`` after ``time_limit`` steps (only if not terminated that step).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim import actions
from sim.camera import Camera, CameraConfig
from sim.car import CarWorld, DriveConfig
from sim.observation import STATE_HIGH, STATE_LOW, state_observation


def episode_seed(seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` of a run seeded ``seed``: nac-train's fine-tuning, its
    resumed runs and sim_node all reset episode k the same way (so ROS and in-process runs match)."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])
from sim.reward import DAMAGE_PENALTY, REWARD_KINDS, compute_reward
from sim.track import INNER_LANE, OUTER_LANE, Track, TrackConfig

CONTROL_HZ = 5
CONTROL_DT = 1.0 / CONTROL_HZ

TERMINATION_REASONS = (None, "crash", "off_road", "wrong_way", "stuck", "time_limit")


@dataclass(frozen=True)
class TerminationConfig:
    crash_on_damage: bool = True
    off_road: bool = True
    wrong_way_steps: int = 5  # 1 s
    wrong_way_distance: float = 0.5  # m of backwards progress over that window
    stuck_steps: int = 25  # 5 s
    stuck_distance: float = 0.5  # m of progress needed over that window

    def __post_init__(self) -> None:
        for name in ("wrong_way_steps", "stuck_steps"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"TerminationConfig.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        for name in ("wrong_way_distance", "stuck_distance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TerminationConfig.{name} must be > 0, got {getattr(self, name)!r}")


class TrackEnv(gym.Env):
    """Drive the racecar round the oval; see the module docstring for the rules."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, obs_mode: str = "state", track_config: TrackConfig | None = None, reward: str = "lane",
                 image_size: int = 84, image_encoding: str = "mono8", time_limit: int = 1000,
                 render_mode: str | None = None, drive: DriveConfig | None = None,
                 termination: TerminationConfig | None = None, camera: CameraConfig | None = None,
                 random_start: bool = True):
        if obs_mode not in ("state", "pixels"):
            raise ValueError(f"obs_mode must be 'state' or 'pixels', got {obs_mode!r}")
        if reward not in REWARD_KINDS:
            raise ValueError(f"reward must be one of {REWARD_KINDS}, got {reward!r}")
        if int(time_limit) != time_limit or time_limit < 1:
            raise ValueError(f"time_limit must be a positive integer number of steps, got {time_limit!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if camera is None:
            camera = CameraConfig(width=image_size, height=image_size, encoding=image_encoding)
        self.obs_mode = obs_mode
        self.reward_kind = reward
        self.time_limit = int(time_limit)
        self.render_mode = render_mode
        self.termination = termination if termination is not None else TerminationConfig()
        self.random_start = random_start
        drive = drive if drive is not None else DriveConfig()
        if drive.physics_hz % CONTROL_HZ:
            raise ValueError(f"DriveConfig.physics_hz must be a multiple of {CONTROL_HZ}, got {drive.physics_hz}")
        self.track = Track(track_config)
        self.world = CarWorld(self.track, drive)
        self.physics_substeps = drive.physics_hz // CONTROL_HZ
        self.camera_config = camera
        self.camera = Camera(camera, self.world.client)
        self._chase_camera: Camera | None = None

        self.action_space = spaces.Discrete(actions.NUM_ACTIONS)
        if obs_mode == "pixels":
            self.observation_space = spaces.Box(0, 255, shape=camera.shape, dtype=np.uint8)
        else:
            self.observation_space = spaces.Box(STATE_LOW, STATE_HIGH, dtype=np.float32)

        self.speed_setpoint = 0.0
        self.yaw_rate_setpoint = 0.0
        self.sim_time = 0.0
        self.steps = 0
        self.progress = 0.0
        self._last_s = 0.0
        self._progress_history: deque[float] = deque(maxlen=max(self.termination.stuck_steps,
                                                                 self.termination.wrong_way_steps) + 1)
        self._built = False

    @classmethod
    def from_description(cls, description: dict, obs_mode: str, reward: str) -> TrackEnv:
        """The track a :meth:`description` (a bag's ``track/description``) was made on, with its time limit
        and camera size, observed as ``obs_mode`` and rewarded by ``reward``. ValueError if its obstacles
        are not the ones its track config generates (the env rebuilds them from the config); KeyError or
        TypeError if the description lacks or garbles a field."""
        recorded = Track.from_description(description)
        config = TrackConfig(**description["config"])
        if Track(config).description()["obstacles"] != recorded.description()["obstacles"]:
            raise ValueError("the bag's obstacles differ from those its track config generates")
        camera = description.get("camera", {})
        time_limit = int(description.get("termination", {}).get("time_limit", 1000))
        return cls(obs_mode=obs_mode, track_config=config, reward=reward, time_limit=time_limit,
                   image_size=int(camera.get("width", 84)))

    # ----- Gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start at the start line; ``options`` may set ``lane`` (0 inner, 1 outer), ``s`` (m),
        ``offset`` (m, overrides lane), ``yaw_offset`` (rad, against the road), ``speed`` (m/s), or a full
        ``pose`` (x, y, yaw). Without options the lane is drawn at random and the pose jittered a little."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"lane", "s", "offset", "yaw_offset", "speed", "pose"}
        if unknown:
            raise ValueError(f"reset options: unknown keys {sorted(unknown)}")
        rng = self.np_random
        lane = options.get("lane", int(rng.integers(2)) if self.random_start else OUTER_LANE)
        if lane not in (INNER_LANE, OUTER_LANE):
            raise ValueError(f"reset option lane must be 0 (inner) or 1 (outer), got {lane!r}")
        jitter = self.random_start and "pose" not in options
        s = float(options.get("s", 0.0))
        jitter_d = rng.uniform(-0.05, 0.05) if jitter else 0.0
        offset = float(options.get("offset", self.track.lane_offset(lane) + jitter_d))
        if "pose" in options:
            x, y, yaw = (float(v) for v in options["pose"])
        else:
            x, y, road_yaw = self.track.pose_at(s, offset)
            yaw = road_yaw + float(options.get("yaw_offset", rng.uniform(-0.05, 0.05) if jitter else 0.0))
        speed = float(options.get("speed", 0.0))
        if not 0.0 <= speed <= actions.MAX_SPEED:
            raise ValueError(f"reset option speed must be in [0, {actions.MAX_SPEED}], got {speed!r}")
        self.world.build(x, y, yaw, speed)
        self._built = True
        self.speed_setpoint = speed
        self.yaw_rate_setpoint = 0.0
        self.sim_time = 0.0
        self.steps = 0
        self.progress = 0.0
        self._last_s = self.track.progress(x, y)
        self._progress_history.clear()
        self._progress_history.append(0.0)
        info = self._info(None, {}, 0.0, None)
        return self._observation(), info

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in 0..{actions.NUM_ACTIONS - 1}, got {action!r}")
        twist = actions.action_to_twist(int(action), self.speed_setpoint)
        return self.step_twist(twist.linear_x, twist.angular_z, _action=int(action))

    def step_twist(self, linear_x: float, angular_z: float, _action: int | None = None, observe: bool = True):
        """One 0.2 s control step towards an arbitrary Twist set-point (REP-103 units). ``observe=False``
        returns None for the observation (sim_node publishes odometry and renders its camera itself).

        ``linear_x`` is clamped to [0, MAX_SPEED] (the car does not reverse); the drive controller caps
        the yaw rate at what the tyres can hold (sim/car.py)."""
        if not self._built:
            raise RuntimeError("call reset() before step()")
        if not (math.isfinite(linear_x) and math.isfinite(angular_z)):
            raise ValueError(f"Twist must be finite, got linear_x={linear_x!r}, angular_z={angular_z!r}")
        self.speed_setpoint = actions.clamp_speed_setpoint(linear_x)
        self.yaw_rate_setpoint = float(angular_z)
        damage = 0.0
        for _ in range(self.physics_substeps):
            self.world.apply_command(self.speed_setpoint, self.yaw_rate_setpoint)
            if self.world.step_physics():
                damage = 1.0
        self.steps += 1
        self.sim_time = self.steps * CONTROL_DT
        x, y, yaw = self.world.pose()
        speed, _, _ = self.world.velocity()
        s = self.track.progress(x, y)
        self.progress += self.track.arc_delta(self._last_s, s)
        self._last_s = s
        self._progress_history.append(self.progress)
        reward, terms = compute_reward(self.reward_kind, self.track, x, y, yaw, speed, damage)
        reason = self._termination_reason(damage, x, y)
        terminated = reason is not None
        truncated = not terminated and self.steps >= self.time_limit
        if truncated:
            reason = "time_limit"
        info = self._info(_action, terms, damage, reason)
        return self._observation() if observe else None, float(reward), terminated, truncated, info

    def render(self):
        """``rgb_array``: a 240×320 chase view from behind and above the car."""
        if self.render_mode != "rgb_array":
            return None
        if self._chase_camera is None:
            self._chase_camera = Camera(CameraConfig(width=320, height=240, encoding="rgb8", forward=-1.2,
                                                     mount_height=0.9, pitch_deg=25.0, fov_deg=60.0),
                                        self.world.client)
        self.world.set_car_visible(True)
        try:
            return self._chase_camera.render(*self.world.pose())
        finally:
            self.world.set_car_visible(False)

    def close(self) -> None:
        self.world.close()

    # ----- accessors for the ROS node and the demonstrators -------------------------------------
    def camera_image(self) -> np.ndarray:
        """The current forward camera image in the configured encoding."""
        return self.camera.render(*self.world.pose())

    def car_pose(self) -> tuple[float, float, float]:
        """base_link ``(x, y, yaw)`` in the odom (= world) frame."""
        return self.world.pose()

    def car_velocity(self) -> tuple[float, float, float]:
        """``(forward m/s, lateral m/s, yaw rate rad/s)`` in base_link (nav_msgs/Odometry twist)."""
        return self.world.velocity()

    def car_pose_3d(self):
        """base_link position (x, y, z) and quaternion (x, y, z, w), for odometry."""
        return self.world.full_pose()

    def state_observation(self) -> np.ndarray:
        x, y, yaw = self.world.pose()
        return state_observation(self.track, x, y, yaw, self.world.velocity()[0], self.speed_setpoint)

    def description(self) -> dict:
        """Track description plus the reward, termination and control settings (what a bag needs)."""
        d = self.track.description()
        d["reward"] = {"kind": self.reward_kind, "damage_penalty": DAMAGE_PENALTY}
        d["termination"] = asdict(self.termination) | {"time_limit": self.time_limit}
        d["control"] = {"control_hz": CONTROL_HZ, "physics_hz": self.world.drive.physics_hz,
                        "speed_step": actions.SPEED_STEP, "max_speed": actions.MAX_SPEED,
                        "yaw_rate": actions.YAW_RATE}
        d["camera"] = asdict(self.camera_config)
        return d

    # ----- internals --------------------------------------------------------------------------------
    def _observation(self) -> np.ndarray:
        return self.camera_image() if self.obs_mode == "pixels" else self.state_observation()

    def _termination_reason(self, damage: float, x: float, y: float) -> str | None:
        cfg = self.termination
        if cfg.crash_on_damage and damage > 0:
            return "crash"
        if cfg.off_road and not self.track.on_road(x, y):
            return "off_road"
        hist = self._progress_history
        if len(hist) > cfg.wrong_way_steps and hist[-1] - hist[-1 - cfg.wrong_way_steps] < -cfg.wrong_way_distance:
            return "wrong_way"
        if len(hist) > cfg.stuck_steps and hist[-1] - hist[-1 - cfg.stuck_steps] < cfg.stuck_distance:
            return "stuck"
        return None

    def _info(self, action: int | None, terms: dict, damage: float, reason: str | None) -> dict:
        x, y, yaw = self.world.pose()
        v, _, yaw_rate = self.world.velocity()
        return {
            "reward_terms": terms,
            "damage": float(damage),
            "progress": self.progress,
            "lap_fraction": self.progress / self.track.length,
            "laps": int(max(self.progress, 0.0) // self.track.length),
            "speed": v,
            "yaw_rate": yaw_rate,
            "speed_setpoint": self.speed_setpoint,
            "yaw_rate_setpoint": self.yaw_rate_setpoint,
            "pose": (x, y, yaw),
            "sim_time": self.sim_time,
            "step": self.steps,
            "action": action,
            "termination_reason": reason,
        }


ENV_ID = "nac_ros/Track-v0"
if ENV_ID not in gym.registry:  # gymnasium.make(ENV_ID, obs_mode="pixels", ...) works after `import sim.env`
    gym.register(id=ENV_ID, entry_point="sim.env:TrackEnv")
