"""TrackEnv: Gymnasium compliance, determinism, damage, episode ends, the pure state observation."""
import json
import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sim import actions as A
from sim.env import TrackEnv
from sim.observation import STATE_FIELDS, state_observation
from sim.reward import compute_reward
from sim.track import OUTER_LANE, Track

STRAIGHT_ACCEL = A.action_index(1, 0)
STRAIGHT_HOLD = A.action_index(1, 1)


@pytest.fixture(scope="module")
def state_env():
    env = TrackEnv(obs_mode="state")
    yield env
    env.close()


@pytest.mark.parametrize("obs_mode", ["state", "pixels"])
def test_check_env(obs_mode):
    env = TrackEnv(obs_mode=obs_mode)
    check_env(env, skip_render_check=True)
    env.close()


def test_spaces_and_shapes():
    env = TrackEnv(obs_mode="pixels", image_size=64, image_encoding="rgb8")
    obs, _ = env.reset(seed=0)
    assert env.action_space.n == 9
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    env.close()
    env = TrackEnv(obs_mode="pixels")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (84, 84) and obs.dtype == np.uint8
    assert obs.std() > 20  # road, markings, sky: not a blank frame
    env.close()
    env = TrackEnv(obs_mode="state")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (len(STATE_FIELDS),) and obs.dtype == np.float32
    env.close()


@pytest.mark.parametrize("lane", [0, 1])
def test_lane_markings_visible_in_mono8(lane):
    env = TrackEnv(obs_mode="pixels")
    obs, _ = env.reset(seed=0, options={"lane": lane})
    road = obs[30:]  # below the horizon
    assert (road > 200).sum() >= 50  # white edge / divider lines (asphalt is ≈ 56)
    assert (np.abs(road.astype(int) - 56) <= 4).mean() > 0.5
    env.close()


def test_same_seed_identical_image_bytes():
    actions = [STRAIGHT_ACCEL, STRAIGHT_ACCEL, A.action_index(0, 0), STRAIGHT_HOLD, A.action_index(2, 1)]

    def run(env):
        frames = [env.reset(seed=5)[0].tobytes()]
        for a in actions:
            frames.append(env.step(a)[0].tobytes())
        return frames

    e1, e2 = TrackEnv(obs_mode="pixels"), TrackEnv(obs_mode="pixels")
    f1 = run(e1)
    assert f1 == run(e2)
    assert f1 == run(e1)  # a reset rebuilds the world: repeating on the same env is identical too
    assert len(set(f1)) > 3  # the car moved: the frames differ from each other
    e1.close()
    e2.close()


def test_damage_when_driven_into_wall(state_env):
    # outer lane at the start line, pointing straight at the outer wall (0.7 m away, front overhang 0.41 m)
    state_env.reset(seed=0, options={"lane": OUTER_LANE, "yaw_offset": -math.pi / 2})
    for _ in range(10):
        obs, r, terminated, truncated, info = state_env.step(STRAIGHT_ACCEL)
        if terminated:
            break
    assert info["damage"] == 1.0 and info["termination_reason"] == "crash"
    assert r == pytest.approx(-10.0) and not truncated
    assert info["reward_terms"]["damage"] == 1.0


def test_off_road(state_env):
    x, y, yaw = state_env.track.pose_at(0.0, -0.95)  # on the shoulder between edge line and wall
    state_env.reset(seed=0, options={"pose": (x, y, yaw)})
    _, _, terminated, truncated, info = state_env.step(STRAIGHT_HOLD)
    assert terminated and not truncated and info["termination_reason"] == "off_road" and info["damage"] == 0.0


def test_stuck_after_five_seconds_without_progress(state_env):
    state_env.reset(seed=0)
    for k in range(1, 26):
        _, _, terminated, _, info = state_env.step(STRAIGHT_HOLD)  # never accelerates
        assert terminated == (k == 25), k
    assert info["termination_reason"] == "stuck" and info["sim_time"] == pytest.approx(5.0)


def test_wrong_way(state_env):
    state_env.reset(seed=0, options={"s": 4.0, "lane": OUTER_LANE, "yaw_offset": math.pi, "speed": 2.0})
    for k in range(1, 8):
        obs, r, terminated, _, info = state_env.step(STRAIGHT_HOLD)
        if terminated:
            break
    assert info["termination_reason"] == "wrong_way" and k == 5
    assert info["progress"] < -0.5 and r < 0  # paid negatively: cos θ ≈ −1


def test_time_limit_truncates():
    env = TrackEnv(obs_mode="state", time_limit=3)
    env.reset(seed=0)
    ends = [env.step(STRAIGHT_ACCEL)[2:4] for _ in range(3)]
    assert ends == [(False, False), (False, False), (False, True)]
    env.close()


def test_info_and_reward_recomputable(state_env):
    state_env.reset(seed=1)
    for _ in range(6):
        obs, r, _, _, info = state_env.step(STRAIGHT_ACCEL)
    for key in ("reward_terms", "damage", "progress", "lap_fraction", "speed", "speed_setpoint", "pose",
                "sim_time", "termination_reason"):
        assert key in info
    assert info["sim_time"] == pytest.approx(1.2)
    assert info["speed_setpoint"] == pytest.approx(6 * A.SPEED_STEP)
    assert 1.0 < info["speed"] < 3.0 and info["progress"] > 1.0
    # the bag case: from the description, the pose and the speed alone
    track = Track.from_description(json.loads(json.dumps(state_env.description())))
    x, y, yaw = info["pose"]
    assert compute_reward("lane", track, x, y, yaw, info["speed"], info["damage"])[0] == pytest.approx(r)
    np.testing.assert_array_equal(state_observation(track, x, y, yaw, info["speed"], info["speed_setpoint"]), obs)


def test_state_observation_hand_values():
    t = Track()
    obs = state_observation(t, 0.0, -5.4, 0.0, 2.0, 2.5)
    f = dict(zip(STATE_FIELDS, obs))
    assert f["offset"] == pytest.approx(-0.5)
    assert f["sin_theta"] == pytest.approx(0.0) and f["cos_theta"] == pytest.approx(1.0)
    assert f["speed"] == pytest.approx(0.5) and f["speed_setpoint"] == pytest.approx(2.5 / A.MAX_SPEED)
    assert f["ray_m90"] == pytest.approx(0.07) and f["ray_p90"] == pytest.approx(0.15)
    assert f["curvature_ahead"] == 0.0
    assert state_observation(t, 6.0, -5.4, 0.0, 2.0)[STATE_FIELDS.index("curvature_ahead")] == pytest.approx(1.0)


def test_accessors_before_reset_fail_clearly():
    env = TrackEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.car_pose()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.close()


def test_step_twist_and_bad_input(state_env):
    state_env.reset(seed=0)
    _, _, _, _, info = state_env.step_twist(9.0, 0.0)  # clamped to MAX_SPEED
    assert info["speed_setpoint"] == A.MAX_SPEED and info["action"] is None
    with pytest.raises(ValueError, match="action"):
        state_env.step(9)
    with pytest.raises(ValueError, match="finite"):
        state_env.step_twist(float("nan"), 0.0)
    with pytest.raises(ValueError, match="obs_mode"):
        TrackEnv(obs_mode="lidar")
    with pytest.raises(ValueError, match="reset options"):
        state_env.reset(options={"lanes": 0})


def test_acting_frame_stack_matches_gymnasium_on_the_pixels_env():
    """The one acting-side frame stack (nac_ros.learning.policy.FrameStacker) against Gymnasium's
    FrameStackObservation(padding_type="reset") as the reference, on the real camera."""
    from gymnasium.wrappers import FrameStackObservation

    from nac_ros.learning.policy import FrameStacker

    reference = FrameStackObservation(TrackEnv(obs_mode="pixels", time_limit=4), 4, padding_type="reset")
    env, stacker = TrackEnv(obs_mode="pixels", time_limit=4), FrameStacker(4)
    want, _ = reference.reset(seed=0)
    obs, _ = env.reset(seed=0)
    got = stacker.reset(obs)
    assert got.shape == (4, 84, 84) and got.dtype == np.uint8
    assert all((got[i] == got[0]).all() for i in range(4))  # padded with the first frame
    assert (got == want).all()
    for _ in range(3):
        want, *_ = reference.step(STRAIGHT_ACCEL)
        obs, *_ = env.step(STRAIGHT_ACCEL)
        got = stacker.step(obs)
        assert (got == want).all()
    assert (got[-1] != got[0]).any()
    env.close()
    reference.close()
    with pytest.raises(ValueError, match="k must be"):
        FrameStacker(0)


def test_render_rgb_array_chase_view_shows_the_car():
    env = TrackEnv(obs_mode="pixels", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    # the chase view shows the (blue) car; the forward camera never does, and is unchanged by render()
    blue = (frame[..., 2] > 150) & (frame[..., 0] < 80) & (frame[..., 1] < 80)
    assert blue.sum() > 100
    np.testing.assert_array_equal(env.camera_image(), obs)
    env.close()


def test_registered_with_gymnasium():
    import gymnasium as gym

    from sim.env import ENV_ID

    env = gym.make(ENV_ID, obs_mode="state", time_limit=2)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (len(STATE_FIELDS),)
    assert env.step(STRAIGHT_ACCEL)[3] is False and env.step(STRAIGHT_ACCEL)[3] is True  # own time limit
    env.close()


def test_drive_controller_bounds_acceleration_and_braking(state_env):
    from sim.car import DriveConfig

    drive = DriveConfig()
    state_env.reset(seed=0, options={"lane": OUTER_LANE})
    speeds = [state_env.step_twist(A.MAX_SPEED, 0.0)[4]["speed"] for _ in range(3)]  # set-point jumps to 4
    for k, v in enumerate(speeds, start=1):  # ramps at ≤ 3 m/s² (tracking lags the ramp a little)
        assert 0.8 * drive.max_accel * 0.2 * k <= v <= drive.max_accel * 0.2 * k + 0.03, (k, v)
    before = speeds[-1]
    after = state_env.step_twist(0.0, 0.0)[4]["speed"]  # brakes at ≤ 6 m/s²
    assert 0.8 * drive.max_brake * 0.2 <= before - after <= drive.max_brake * 0.2 + 0.03, (before, after)
    with pytest.raises(ValueError, match="physics_hz"):
        DriveConfig(physics_hz=50)
