"""What the car observes, as pure functions — no PyBullet, no Gymnasium — so the env, the bag reader
and policy_node compute it the same way from whatever gives them a pose or an image: the ``state``
vector from the track description and odometry (x, y, yaw, speed), the heading of an odometry
quaternion, and the camera's mono8 grey conversion. ``state_observations`` computes the states of
many poses at once (the bag reader: 20-40x cheaper a pose than a call each); ``state_observation`` is
its one-pose case, so both give the same float32 bits.
"""
from __future__ import annotations

import math

import numpy as np

from sim import actions
from sim.track import INNER_LANE, OUTER_LANE, Track

RAY_ANGLES_DEG = (-90.0, -45.0, -20.0, 0.0, 20.0, 45.0, 90.0)  # relative to the car heading, + = left
RAY_RANGE = 10.0  # m; a ray that hits nothing reads 1.0
CURVATURE_LOOKAHEAD = 3.0  # m of road ahead at which the curvature field is read
STATE_FIELDS = (
    "offset",  # lateral offset from the road centreline / lane_width (+ = left; lane centres ±0.5, edges ±1)
    "sin_theta",  # heading error θ against the road direction
    "cos_theta",
    "speed",  # forward speed / MAX_SPEED
    "speed_setpoint",  # current Twist linear.x set-point / MAX_SPEED
    "curvature_ahead",  # road curvature × radius, CURVATURE_LOOKAHEAD m ahead (0 straight, 1 turn)
    *(f"ray_{'m' if a < 0 else 'p' if a > 0 else ''}{abs(int(a))}" for a in RAY_ANGLES_DEG),  # range / RAY_RANGE
    # the road ahead, from the track description as a driver who knows the track sees it (rays see little
    # of an obstacle beyond a turn or in the other lane; a behaviour-cloned policy crashed in 19 of 20
    # episodes without these and in 0 of 20 with them: docs/LEARNING.md, "What the state carries")
    "obstacle_own_lane",  # road distance to the next obstacle in the car's nearest lane / ROAD_AHEAD (1: none)
    "obstacle_other_lane",  # ... in the other lane
    "turn_ahead",  # road distance to the start of the next turn / ROAD_AHEAD (0 in a turn, 1: farther)
    "inner_lane",  # +1 when the nearest lane is the inner one, -1 the outer
)
ROAD_AHEAD = 15.0  # m of road ahead that the last four fields see
STATE_LOW = np.array([-2, -1, -1, -1, 0, -2] + [0] * len(RAY_ANGLES_DEG) + [0, 0, 0, -1], dtype=np.float32)
STATE_HIGH = np.array([2, 1, 1, 2, 1, 2] + [1] * len(RAY_ANGLES_DEG) + [1, 1, 1, 1], dtype=np.float32)


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading (rotation about z, ZYX convention) of an orientation quaternion (x, y, z, w)."""
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def state_observation(track: Track, x: float, y: float, yaw: float, speed: float,
                      speed_setpoint: float = 0.0) -> np.ndarray:
    """The ``state`` observation: a pure function of the track description and the odometry (the
    one-pose case of :func:`state_observations`, so the sim and the bag reader agree bit for bit)."""
    return state_observations(track, x, y, yaw, speed, speed_setpoint)[0]


_RAY_ANGLES = np.radians(RAY_ANGLES_DEG)


def state_observations(track: Track, x, y, yaw, speed, speed_setpoint=0.0) -> np.ndarray:
    """(N, len(STATE_FIELDS)) float32 ``state`` observations of N poses (arrays, or scalars broadcast)."""
    x, y, yaw, speed, speed_setpoint = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(v, dtype=float)) for v in (x, y, yaw, speed, speed_setpoint)))
    q = track.query_batch(x, y, yaw)
    s_ahead = np.mod(q.progress_s + CURVATURE_LOOKAHEAD, track.length)
    x_ahead = track.pose_at_batch(s_ahead)[0]
    v = np.empty((len(x), len(STATE_FIELDS)), dtype=np.float32)  # each float64 column rounds once to float32
    v[:, 0] = q.offset / track.config.lane_width
    v[:, 1] = np.sin(q.heading_error)
    v[:, 2] = np.cos(q.heading_error)
    v[:, 3] = speed / actions.MAX_SPEED
    v[:, 4] = speed_setpoint / actions.MAX_SPEED
    v[:, 5] = track.curvature_batch(x_ahead) * track.config.radius  # frame(pose_at(s_ahead)).curvature
    rays = 6 + len(RAY_ANGLES_DEG)
    v[:, 6:rays] = track.ray_distances_batch(x, y, yaw, _RAY_ANGLES, RAY_RANGE) / RAY_RANGE
    lane = np.asarray(q.lane)
    v[:, rays] = track.obstacle_ahead(q.progress_s, lane, ROAD_AHEAD) / ROAD_AHEAD
    v[:, rays + 1] = track.obstacle_ahead(q.progress_s, np.where(lane == INNER_LANE, OUTER_LANE, INNER_LANE),
                                          ROAD_AHEAD) / ROAD_AHEAD
    v[:, rays + 2] = np.minimum(track.distance_to_turn(q.progress_s), ROAD_AHEAD) / ROAD_AHEAD
    v[:, rays + 3] = np.where(lane == INNER_LANE, 1.0, -1.0)
    return np.clip(v, STATE_LOW, STATE_HIGH, out=v)


def rgb_to_mono8(rgb: np.ndarray) -> np.ndarray:
    """ITU-R BT.601 luma, rounded, as uint8 (what ROS image_proc calls mono8)."""
    y = rgb[..., 0].astype(np.uint16) * 77 + rgb[..., 1].astype(np.uint16) * 150 + rgb[..., 2].astype(np.uint16) * 29
    return ((y + 128) >> 8).astype(np.uint8)  # weights /256: 0.301, 0.586, 0.113
