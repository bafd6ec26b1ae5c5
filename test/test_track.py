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


def _described(change):
    d = json.loads(json.dumps(Track().description()))
    change(d)
    return d


@pytest.mark.parametrize("change, why", [
    (lambda d: d["config"].update(straight_length=10**400), "TrackConfig.straight_length must be a number in (0, 100]"),
    (lambda d: d["obstacles"][0].update(yaw=10**400), "obstacle 0: 'yaw' must be a number in"),
    (lambda d: d["config"].update(radius=1e308), "TrackConfig.radius must be a number in (0, 50]"),
    (lambda d: d["config"].update(n_obstacles=20_000_000, straight_length=1e9), "TrackConfig.n_obstacles must be"),
    (lambda d: d.update(obstacles=d["obstacles"] * 1000), "5000 obstacles, more than 100"),
    (lambda d: d["config"].update(lane_width=float("nan")), "TrackConfig.lane_width must be"),
    (lambda d: d["config"].update(shoulder="0.3"), "TrackConfig.shoulder must be a number"),
    (lambda d: d["config"].update(wall_height=True), "TrackConfig.wall_height must be a number"),
    (lambda d: d["config"].update(seed=-1), "TrackConfig.seed must be an integer in 0.."),
    (lambda d: d["config"].update(seed=2.5), "TrackConfig.seed must be an integer"),
    (lambda d: d["config"].update(obstacle_jitter=1e308), "TrackConfig.obstacle_jitter must be in [0, 0.5)"),
    (lambda d: d["config"].update(n_obstacles=100), "n_obstacles=100 does not fit"),
    (lambda d: d["config"].update(min_obstacle_gap=0), "TrackConfig.min_obstacle_gap must be a number in (0, 1000]"),
    (lambda d: d.update(config=[1]), "field 'config' must be a JSON object"),
    (lambda d: d.update(obstacles={"a": 1}), "field 'obstacles' must be a JSON array"),
    (lambda d: d["obstacles"][1].update(x=1e6), "obstacle 1: 'x' must be a number in"),
    (lambda d: d["obstacles"][1].update(s=-1.0), "obstacle 1: 's' must be a number in [0, 61.4159]"),
    (lambda d: d["obstacles"][2].update(height=0), "obstacle 2: 'height' must be a number in [0, 5]"),
    (lambda d: d["obstacles"][2].update(lane=2), "obstacle 2: 'lane' must be 0 or 1"),
    (lambda d: d["obstacles"][2].pop("y"), "obstacle 2 lacks ['y']"),
    (lambda d: d["obstacles"].append("box"), "obstacle 5 must be a JSON object"),
])
def test_a_hostile_description_is_refused_in_one_line_naming_the_field(change, why):
    """Every field of a description is bounded (type, finite, a physical range) and a refusal is one short
    line, whatever the value (issue 24 items 6 and 8: a 400-digit length killed every policy_node)."""
    with pytest.raises(ValueError) as err:
        Track.from_description(_described(change))
    text = str(err.value)
    assert why in text and "\n" not in text and len(text) < 300, text


def test_a_description_declaring_20_million_obstacles_is_refused_before_any_allocation():
    """Item 8: a small description declaring 20 million obstacles on a 1e9 m straight made nac-train use
    5.9 GB; it is refused (the same ValueError nac-train's reader turns into one line) having allocated ~nothing."""
    import tracemalloc

    d = _described(lambda d: d["config"].update(n_obstacles=20_000_000, straight_length=1e9, obstacle_free_start=0))
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="n_obstacles must be an integer in 0..100"):
            Track.from_description(d)
        with pytest.raises(ValueError, match="straight_length"):
            TrackConfig(straight_length=1e9)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, f"{peak} bytes allocated to refuse it"


def test_the_largest_track_allowed_keeps_its_ground_texture_small_and_the_default_unchanged(monkeypatch):
    """Within the bounds what a track allocates stays small: the ground texture (the one allocation that
    grows with the ground's area) has at most MAX_TEXTURE_PIXELS and is computed in bands; the default
    track's texture is the very image of one pass."""
    import tracemalloc

    from sim import track as track_module

    big = Track(TrackConfig(straight_length=100, radius=50, lane_width=4.9, obstacle_width=4.0, shoulder=5,
                            wall_thickness=5, n_obstacles=track_module.MAX_OBSTACLES, min_obstacle_gap=1.0))
    w, h = big.ground_texture_size()
    assert w * h <= track_module.MAX_TEXTURE_PIXELS
    tracemalloc.start()
    try:
        img = big.ground_texture()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert img.shape == (h, w, 3)
    assert peak < 4 * img.nbytes, f"{peak / 1e6:.0f} MB peak for a {img.nbytes / 1e6:.0f} MB texture"
    assert Track().ground_texture_size() == (1176, 576)  # the default keeps 0.025 m a pixel
    banded = Track().ground_texture()
    monkeypatch.setattr(track_module, "_TEXTURE_BAND_PIXELS", 1 << 40)
    assert np.array_equal(banded, Track().ground_texture())
