"""Track geometry at hand-computed poses, obstacle placement, description round trip, analytic rays."""
import json
import math

import numpy as np
import pytest

from sim.track import INNER_LANE, OUTER_LANE, Track, TrackConfig

# default geometry: straights 15 m (L2 = 7.5), radius 5, lanes 0.8 m, shoulder 0.3
L2, R = 7.5, 5.0


def test_defaults_and_length():
    cfg = TrackConfig()
    assert cfg.length == pytest.approx(30 + 10 * math.pi)
    assert Track(cfg).length == pytest.approx(61.4159265, abs=1e-6)


def test_start_line_outer_lane():
    q = Track().query(0.0, -5.4, 0.0)
    assert q.progress_s == pytest.approx(0.0, abs=1e-9)
    assert q.offset == pytest.approx(-0.4)
    assert q.lane == OUTER_LANE
    assert q.lane_distance == pytest.approx(0.0, abs=1e-9)
    assert q.lane_ratio == pytest.approx(0.0, abs=1e-9)
    assert q.heading_error == pytest.approx(0.0, abs=1e-9)
    assert q.on_road


def test_right_turn_apex():
    # (L2 + R + 0.2, 0): right half circle at φ = 0, 0.2 m outside the centreline
    q = Track().query(L2 + R + 0.2, 0.0, math.pi / 2 + 0.3)
    assert q.progress_s == pytest.approx(L2 + R * math.pi / 2)
    assert q.road_yaw == pytest.approx(math.pi / 2)
    assert q.offset == pytest.approx(-0.2)
    assert q.lane_distance == pytest.approx(0.2)  # to the outer lane centre at −0.4
    assert q.lane_ratio == pytest.approx(0.25)
    assert q.heading_error == pytest.approx(0.3)


def test_top_straight_and_left_turn():
    t = Track()
    q = t.query(0.0, 5.3, math.pi - 0.1)
    assert q.progress_s == pytest.approx(2 * L2 + math.pi * R)
    assert q.offset == pytest.approx(-0.3)
    assert q.lane_ratio == pytest.approx(0.1 / 0.8)
    assert q.heading_error == pytest.approx(-0.1)
    # left turn apex (−L2 − R + 0.4, 0): inner lane centre, road heading −π/2
    q = t.query(-L2 - R + 0.4, 0.0, -math.pi / 2)
    assert q.progress_s == pytest.approx(3 * L2 + 1.5 * math.pi * R)
    assert q.offset == pytest.approx(0.4)
    assert q.lane == INNER_LANE and q.lane_distance == pytest.approx(0.0, abs=1e-9)
    assert q.heading_error == pytest.approx(0.0, abs=1e-9)


def test_heading_error_wraps():
    q = Track().query(0.0, -5.4, 3 * math.pi / 2 + 2 * math.pi)  # pointing −y
    assert q.heading_error == pytest.approx(-math.pi / 2)


def test_on_road_edges():
    t = Track()
    assert t.on_road(0.0, -5.79)  # offset −0.79: inside the edge line at −0.8
    assert not t.on_road(0.0, -5.81)
    assert not t.on_road(0.0, -3.9)  # the inner wall face at offset +1.1


def test_pose_at_inverts_frame():
    t = Track()
    for s in np.linspace(0, t.length, 37, endpoint=False):
        for d in (-0.6, 0.0, 0.4):
            x, y, yaw = t.pose_at(s, d)
            f = t.frame(x, y)
            assert f.s == pytest.approx(s, abs=1e-9)
            assert f.offset == pytest.approx(d, abs=1e-9)
            assert math.cos(f.road_yaw - yaw) == pytest.approx(1.0)


def test_arc_delta_wraps_across_start_line():
    t = Track()
    assert t.arc_delta(t.length - 0.5, 0.25) == pytest.approx(0.75)
    assert t.arc_delta(0.25, t.length - 0.5) == pytest.approx(-0.75)


def test_obstacles_deterministic_alternating_and_spaced():
    a, b = Track(TrackConfig(seed=3)), Track(TrackConfig(seed=3))
    assert a.obstacles == b.obstacles
    assert a.obstacles != Track(TrackConfig(seed=4)).obstacles
    cfg = a.config
    lanes = [ob.lane for ob in a.obstacles]
    assert len(lanes) == cfg.n_obstacles == 5
    assert all(lanes[i] != lanes[i + 1] for i in range(len(lanes) - 1))  # forces a lane change each
    s = [ob.s for ob in a.obstacles]
    assert all(s[i + 1] - s[i] >= cfg.min_obstacle_gap for i in range(len(s) - 1))
    assert s[0] >= cfg.obstacle_free_start and s[-1] <= a.length - cfg.obstacle_free_end
    for ob in a.obstacles:  # centred in their lane
        assert a.query(ob.x, ob.y, ob.yaw).lane_distance == pytest.approx(0.0, abs=1e-9)


def test_description_round_trip_through_json():
    t = Track(TrackConfig(seed=7, n_obstacles=4))
    d = json.loads(json.dumps(t.description()))
    u = Track.from_description(d)
    assert u.obstacles == t.obstacles and u.config == t.config
    assert u.query(3.0, -5.2, 0.1) == t.query(3.0, -5.2, 0.1)


def test_bad_description_and_config():
    with pytest.raises(ValueError, match="format"):
        Track.from_description({"config": {}})
    with pytest.raises(ValueError, match="unknown keys"):
        Track.from_description({**Track().description(), "config": {"bogus": 1}})
    with pytest.raises(ValueError, match="lane_width"):
        TrackConfig(lane_width=-1.0)
    with pytest.raises(ValueError, match="n_obstacles"):
        TrackConfig(n_obstacles=40)
    with pytest.raises(ValueError, match="obstacle_width"):
        TrackConfig(obstacle_width=0.9)


def test_rays_against_walls_hand_computed():
    t = Track(TrackConfig(n_obstacles=0))
    d = t.ray_distances(0.0, -5.4, 0.0, np.radians([-90, -45, 90, 45]), 10.0)
    # outer wall face at y = −6.1 (0.7 m below), inner wall face at y = −3.9 (1.5 m above)
    np.testing.assert_allclose(d, [0.7, 0.7 * math.sqrt(2), 1.5, 1.5 * math.sqrt(2)], atol=1e-9)
    # straight ahead: the outer wall circle around (L2, 0) with radius 6.1
    ahead = t.ray_distances(0.0, -5.4, 0.0, np.array([0.0]), 20.0)[0]
    assert ahead == pytest.approx(L2 + math.sqrt(6.1 ** 2 - 5.4 ** 2))
    assert t.ray_distances(0.0, -5.4, 0.0, np.array([0.0]), 5.0)[0] == 5.0  # clipped at range


def test_ray_hits_obstacle_face():
    base = Track(TrackConfig(n_obstacles=0))
    t = Track(base.config, [base.obstacle_at(3.0, OUTER_LANE)])
    ahead = t.ray_distances(0.0, -5.4, 0.0, np.array([0.0]), 10.0)[0]
    assert ahead == pytest.approx(3.0 - 0.2)  # obstacle 0.4 m long centred at s = 3
    assert t.ray_distances(0.0, -5.4, 0.0, np.array([0.0]), 10.0, include_obstacles=False)[0] > 5


def test_ground_texture_has_markings():
    img = Track().ground_texture(0.05)
    assert img.dtype == np.uint8 and img.ndim == 3
    grey = img.mean(axis=2)
    assert (grey > 240).mean() > 0.005  # white lane markings present
    assert (np.abs(grey - 61) < 3).mean() > 0.05  # asphalt


def test_scalar_and_vectorised_frame_agree():
    t = Track()
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-14, 14, 500), rng.uniform(-7, 7, 500)
    f = t.frame(x, y)
    for i in range(0, 500, 7):
        g = t.frame(float(x[i]), float(y[i]))
        assert g.s == pytest.approx(f.s[i]) and g.offset == pytest.approx(f.offset[i])
        assert g.road_yaw == pytest.approx(f.road_yaw[i]) and g.curvature == f.curvature[i]
