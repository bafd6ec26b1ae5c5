"""The batched ``state`` observation (sim/observation.py ``state_observations``, used by the bag reader)
gives bit for bit the vectors of the per-step ``state_observation`` the sim and policy_node use, on
random and edge poses of several tracks and on the bundled bag; the batched track queries agree
with the scalar ones they stand beside."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

import sim.track
from nac_ros.bags.align_lossless import setpoint_before
from nac_ros.bags.reader import read_bags
from sim import actions
from sim.observation import (
    RAY_ANGLES_DEG,
    RAY_RANGE,
    STATE_FIELDS,
    state_observation,
    state_observations,
    yaw_from_quaternion,
)
from sim.track import Track, TrackConfig

BUNDLED = Path(__file__).resolve().parents[1] / "bags" / "demo_mixed"
TRACKS = [TrackConfig(), TrackConfig(seed=3, radius=4.0, straight_length=10.0), TrackConfig(seed=7, n_obstacles=0),
          TrackConfig(seed=11, lane_width=1.0, n_obstacles=3, shoulder=0.5)]


def poses(track: Track, n: int, seed: int) -> tuple[np.ndarray, ...]:
    """(x, y, yaw, speed, set-point) of n poses: on and off the road, beyond the walls, inside the oval,
    and on the seams where a branch changes (x = ±L/2, the start line, yaw = ±π)."""
    rng = np.random.default_rng(seed)
    L2, R = track.config.straight_length / 2, track.config.radius
    x0, y0, x1, y1 = track.ground_extent()
    k = n // 3
    xr, yr = rng.uniform(x0, x1, k), rng.uniform(y0, y1, k)  # anywhere on the ground
    xo, yo, road_yaw = track.pose_at_batch(rng.uniform(0, track.length, k), rng.uniform(-1.5, 1.5, k))
    m = n - 2 * k  # seams: exact branch boundaries and arc lengths near them
    s_seam = rng.choice([0.0, L2, L2 + math.pi * R, 3 * L2 + math.pi * R, 3 * L2 + 2 * math.pi * R,
                         track.length - 1e-9, track.length - 3.0], m) + rng.choice([0.0, 1e-12, -1e-12], m)
    xs, ys, _ = track.pose_at_batch(s_seam, rng.choice([0.0, 0.4, -0.4, 1.1], m))
    xs = np.where(rng.random(m) < 0.3, rng.choice([L2, -L2, np.nextafter(L2, 0), np.nextafter(-L2, 0)], m), xs)
    x, y = np.concatenate([xr, xo, xs]), np.concatenate([yr, yo, ys])
    yaw = np.concatenate([rng.uniform(-4, 4, k), road_yaw + rng.normal(0, 0.5, k),
                          rng.choice([0.0, math.pi, -math.pi, math.pi / 2, 2 * math.pi], m)])
    speed = rng.uniform(-1.0, 1.5 * actions.MAX_SPEED, n)
    setpoint = rng.choice(np.linspace(0, actions.MAX_SPEED, 7), n)
    return x, y, yaw, speed, setpoint



@pytest.mark.parametrize("config", TRACKS, ids=lambda c: f"seed{c.seed}")
def test_batched_states_equal_per_step_bit_for_bit(config):
    track = Track(config)
    x, y, yaw, speed, setpoint = poses(track, 1500, config.seed)
    batch = state_observations(track, x, y, yaw, speed, setpoint)
    assert batch.shape == (len(x), len(STATE_FIELDS)) and batch.dtype == np.float32
    per_step = np.stack([state_observation(track, *p) for p in zip(x, y, yaw, speed, setpoint)])
    assert per_step.tobytes() == batch.tobytes()
    # the curvature field saw both values, the rays both hits and misses: the poses cover the branches
    assert {0.0, 1.0} <= set(np.round(batch[:, 5], 6).tolist())
    assert (batch[:, 6:] == 1.0).any() and (batch[:, 6:] < 1.0).any()


def test_a_pose_gives_the_same_vector_in_any_batch(monkeypatch):
    """No pose's result depends on its neighbours: order, batch size or the ray blocks' boundaries."""
    track = Track(TRACKS[0])
    x, y, yaw, speed, setpoint = poses(track, 2000, 1)
    whole = state_observations(track, x, y, yaw, speed, setpoint)
    perm = np.random.default_rng(2).permutation(len(x))
    assert state_observations(track, x[perm], y[perm], yaw[perm], speed[perm], setpoint[perm]).tobytes() \
        == whole[perm].tobytes()
    monkeypatch.setattr(sim.track, "_RAY_CHUNK", 37)  # an odd block size: blocks end mid-array
    assert state_observations(track, x, y, yaw, speed, setpoint).tobytes() == whole.tobytes()
    assert state_observations(track, x[5], y[5], yaw[5], speed[5], setpoint[5]).tobytes() == whole[5:6].tobytes()


@pytest.mark.parametrize("config", TRACKS[:2], ids=lambda c: f"seed{c.seed}")
def test_batched_track_queries_agree_with_the_scalar_ones(config):
    track = Track(config)
    x, y, yaw, _, _ = poses(track, 600, 4)
    q = track.query_batch(x, y, yaw)
    for i in range(len(x)):
        want = track.query(x[i], y[i], yaw[i])
        assert (int(q.lane[i]), bool(q.on_road[i])) == (want.lane, want.on_road) or \
            abs(abs(want.offset) - config.lane_width) < 1e-9 or abs(want.offset) < 1e-9
        np.testing.assert_allclose([q.offset[i], q.lane_distance[i], q.lane_ratio[i]],
                                   [want.offset, want.lane_distance, want.lane_ratio], rtol=0, atol=1e-12)
        assert abs(sim.track.wrap_angle(q.heading_error[i] - want.heading_error)) < 1e-12
        assert abs(sim.track.wrap_angle(q.road_yaw[i] - want.road_yaw)) < 1e-12
        ds = abs(q.progress_s[i] - want.progress_s)
        assert min(ds, track.length - ds) < 1e-9
    s = np.random.default_rng(5).uniform(-track.length, 2 * track.length, 500)
    d = np.random.default_rng(6).uniform(-1, 1, 500)
    bx, by, byaw = track.pose_at_batch(s, d)
    for i in range(len(s)):
        wx, wy, wyaw = track.pose_at(s[i], d[i])
        np.testing.assert_allclose([bx[i], by[i]], [wx, wy], rtol=0, atol=1e-12)
        assert abs(sim.track.wrap_angle(byaw[i] - wyaw)) < 1e-12
    assert track.curvature_batch(x).tolist() == [track.frame(float(a), float(b)).curvature for a, b in zip(x, y)]
    angles = np.radians(RAY_ANGLES_DEG)
    rays = track.ray_distances_batch(x, y, yaw, angles, RAY_RANGE)
    for i in range(0, len(x), 7):  # the per-pose call is the batched one's one-pose case
        assert track.ray_distances(x[i], y[i], yaw[i], angles, RAY_RANGE).tobytes() == rays[i].tobytes()
    no_obstacles = track.ray_distances_batch(x, y, yaw, angles, RAY_RANGE, include_obstacles=False)
    assert (no_obstacles >= rays).all() and (no_obstacles > rays).any()


def test_bundled_bag_states_equal_per_step_from_its_odometry():
    """Every state the reader builds from bags/demo_mixed, in replay slot order, is what the per-step
    function gives for that slot's odometry and speed set-point (the reader's documented rule)."""
    data = read_bags([BUNDLED], obs="state")
    odom, records, track = {}, {}, None
    with AnyReader([BUNDLED], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/odom":
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                odom.setdefault(stamp, (p.x, p.y, yaw_from_quaternion(q.x, q.y, q.z, q.w), msg.twist.twist.linear.x))
            elif conn.topic == "/episode/step":
                r = json.loads(msg.data)
                records[(r["episode"], r["step"])] = r
            elif conn.topic == "/track/description":
                track = Track.from_description(json.loads(msg.data))
    n = 0
    for ep in data.episodes:
        steps = [records[tuple(k)] for k in ep.record_ids.tolist()]
        setpoints = [0.0 if steps[0]["step"] == 0 else setpoint_before(steps[0])]
        setpoints += [min(max(float(r["linear_x"]), 0.0), actions.MAX_SPEED) for r in steps]
        want = np.stack([state_observation(track, *odom[int(t)], sp) for t, sp in zip(ep.obs_stamps_ns, setpoints)])
        assert want.tobytes() == np.ascontiguousarray(ep.observations).tobytes()
        n += len(want)
    assert n == data.transitions + len(data.episodes) > 3000
