"""The oval two-lane track: geometry, obstacles, analytic range rays and the ground texture.

One module owns the track. Every query is a pure function of the track description and a pose, so
rewards and ``state`` observations can be recomputed from recorded odometry.

Frame and units (metres, radians, REP-103): the world origin is the centre of the oval; the track is
a "stadium" — two straights of length ``straight_length`` parallel to x, joined by half circles of
radius ``radius`` (measured to the road centreline). Cars drive counter-clockwise (left turns). The
start line is the middle of the lower straight, ``(0, -radius)``, heading +x; arc length ``s`` runs
from there in the driving direction.

Lateral offset ``d`` is measured from the road centreline (the dashed lane divider), positive to the
left of the driving direction (towards the inside of the oval). Lane 0 is the inner lane
(centre ``d = +lane_width/2``), lane 1 the outer lane (``d = -lane_width/2``). The road edge lies at
``|d| = lane_width``, the walls at ``|d| = lane_width + shoulder``.

Descriptions are untrusted (a bag's, a latched topic's): every field of :class:`TrackConfig` and of an
obstacle is bounded — its type, finite, a physical range for this 1/10-scale world (``CONFIG_RANGES``,
at most ``MAX_OBSTACLES`` obstacles) — and a description outside them is refused by
:meth:`Track.from_description` with one ValueError line naming the field, before anything is
allocated. Within these bounds what a track costs stays small: the ground texture has at most
``MAX_TEXTURE_PIXELS`` pixels (coarser than asked on a track of more than ~12 times the default's
ground area) and is computed in bands of rows.
"""
from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
import struct
import tempfile
import zlib
from dataclasses import asdict, dataclass, fields
from typing import Any, NamedTuple

import numpy as np

DESCRIPTION_FORMAT = "nac_ros.track/1"
TEXTURE_VERSION = 2  # bump when ground_texture() changes, so cached PNGs are not reused (2: the pixel cap)
INNER_LANE, OUTER_LANE = 0, 1
_RAY_CHUNK = 256  # poses per block of Track.ray_distances_batch: its temporaries stay in cache (fastest)

# What a track may be (metres; the default track is a 15 m straight and 5 m turns): field -> (low, high,
# whether low itself is allowed). Far beyond any track this world drives, and small enough that nothing a
# track allocates grows without bound.
CONFIG_RANGES = {
    "straight_length": (0.0, 100.0, False),
    "radius": (0.0, 50.0, False),
    **dict.fromkeys(("lane_width", "wall_height", "wall_thickness", "obstacle_length", "obstacle_width",
                     "obstacle_height"), (0.0, 5.0, False)),
    "shoulder": (0.0, 5.0, True),
    **dict.fromkeys(("obstacle_free_start", "obstacle_free_end"), (0.0, 1000.0, True)),
    "min_obstacle_gap": (0.0, 1000.0, False),
}
MAX_OBSTACLES = 100  # the default has 5; each adds 4 segments to every range ray's test
MAX_SEED = 2**64 - 1  # numpy's seeding takes any non-negative int; a uint64 is the widest any caller sends
MAX_TEXTURE_PIXELS = 8_000_000  # the default track's ground is 0.68 M pixels at 0.025 m (24 MB at the cap)
_TEXTURE_BAND_PIXELS = 1 << 18  # pixels per band of ground_texture(): its float64 temporaries stay ~20 MB


def _shown(value) -> str:
    """A value as an error message shows it: one short line, whatever the input."""
    try:
        text = repr(value)
    except ValueError:  # an int beyond Python's 4300-digit str() limit
        return f"an integer of {value.bit_length()} bits"
    return text if len(text) <= 40 else f"{text[:32]}... ({len(text)} characters)"


def _is_integer(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _interval(low: float, high: float, closed_low: bool) -> str:
    return f"{'[' if closed_low else '('}{low:g}, {high:g}]"


@dataclass(frozen=True)
class TrackConfig:
    """Everything that defines a track. Same config → identical track."""

    seed: int = 0  # obstacle placement
    n_obstacles: int = 5  # in alternating lanes: the default forces 5 lane changes a lap
    straight_length: float = 15.0  # m, each of the two straights
    radius: float = 5.0  # m, of the road centreline in the turns
    lane_width: float = 0.8  # m (the car is the 1/10-scale pybullet racecar, 0.46 m × 0.29 m)
    shoulder: float = 0.3  # m of run-off between road edge and wall
    wall_height: float = 0.25  # m
    wall_thickness: float = 0.1  # m
    obstacle_length: float = 0.4  # m along the road
    obstacle_width: float = 0.4  # m across the road (< lane_width: the other lane stays free)
    obstacle_height: float = 0.3  # m
    obstacle_free_start: float = 6.0  # m of road after the start line kept free of obstacles
    obstacle_free_end: float = 2.0  # m of road before the start line kept free of obstacles
    obstacle_jitter: float = 0.2  # fraction of the spacing by which each obstacle moves at random
    min_obstacle_gap: float = 4.0  # m between consecutive obstacles (room for a lane change)

    def __post_init__(self) -> None:
        # Types and ranges first, each compared as given (no float() of a 400-digit int, no isfinite):
        # NaN fails every comparison, so it is refused with the rest.
        if not (_is_integer(self.seed) and 0 <= self.seed <= MAX_SEED):
            raise ValueError(f"TrackConfig.seed must be an integer in 0..{MAX_SEED}, got {_shown(self.seed)}")
        if not (_is_integer(self.n_obstacles) and 0 <= self.n_obstacles <= MAX_OBSTACLES):
            raise ValueError(f"TrackConfig.n_obstacles must be an integer in 0..{MAX_OBSTACLES}, "
                             f"got {_shown(self.n_obstacles)}")
        for name, (low, high, closed_low) in CONFIG_RANGES.items():
            v = getattr(self, name)
            if not (_is_number(v) and (low <= v if closed_low else low < v) and v <= high):
                raise ValueError(f"TrackConfig.{name} must be a number in {_interval(low, high, closed_low)} m, "
                                 f"got {_shown(v)}")
        if not (_is_number(self.obstacle_jitter) and 0 <= self.obstacle_jitter < 0.5):
            raise ValueError(f"TrackConfig.obstacle_jitter must be in [0, 0.5), got {_shown(self.obstacle_jitter)}")
        if self.radius - self.lane_width - self.shoulder - self.wall_thickness <= 0:
            raise ValueError(
                f"TrackConfig.radius={self.radius} is too small for two lanes of lane_width={self.lane_width}"
                f", shoulder={self.shoulder} and wall_thickness={self.wall_thickness} on the inside")
        if self.obstacle_width >= self.lane_width:
            raise ValueError(f"TrackConfig.obstacle_width={self.obstacle_width} must be < lane_width="
                             f"{self.lane_width} so that the other lane stays passable")
        free = self.length - self.obstacle_free_start - self.obstacle_free_end
        if self.n_obstacles and free / self.n_obstacles * (1 - 2 * self.obstacle_jitter) < self.min_obstacle_gap:
            raise ValueError(
                f"TrackConfig.n_obstacles={self.n_obstacles} does not fit: {free:.1f} m of free road leaves "
                f"less than min_obstacle_gap={self.min_obstacle_gap} m between obstacles")

    @property
    def length(self) -> float:
        """Lap length along the road centreline (m)."""
        return 2 * self.straight_length + 2 * math.pi * self.radius


@dataclass(frozen=True)
class Obstacle:
    """A static box standing in a lane, aligned with the road at arc length ``s``."""

    s: float
    lane: int  # INNER_LANE or OUTER_LANE
    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float

    def corners(self) -> np.ndarray:
        """(4, 2) footprint corners, counter-clockwise."""
        c, s_ = math.cos(self.yaw), math.sin(self.yaw)
        hl, hw = self.length / 2, self.width / 2
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        return np.array([self.x, self.y]) + local @ np.array([[c, s_], [-s_, c]])


class TrackFrame(NamedTuple):
    """Road-aligned coordinates of a point (scalars, or arrays for array input)."""

    s: Any  # arc length along the centreline in [0, length)
    offset: Any  # signed lateral offset d from the centreline, + = left of driving direction
    road_yaw: Any  # direction of travel of the road at s (rad)
    curvature: Any  # signed curvature of the centreline at s (1/m, + = turning left)


class TrackPose(NamedTuple):
    """Everything the reward and the termination rules need to know about a pose."""

    progress_s: float  # arc length of the nearest centreline point, [0, length)
    offset: float  # signed lateral offset from the centreline (m)
    lane: int  # nearest lane: INNER_LANE or OUTER_LANE
    lane_distance: float  # distance to the nearest lane centre (m)
    lane_ratio: float  # lane_distance / lane_width
    road_yaw: float  # road direction (rad)
    heading_error: float  # θ = yaw − road_yaw wrapped to (−π, π], + = car points left of the road
    on_road: bool  # |offset| <= lane_width (between the two road edge lines)


def wrap_angle(a):
    """Wrap an angle (or array of angles) to (−π, π]."""
    if np.ndim(a):
        return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)
    return math.pi - (math.pi - float(a)) % (2 * math.pi)


class Track:
    """An oval track built deterministically from a :class:`TrackConfig`."""

    def __init__(self, config: TrackConfig | None = None, obstacles: list[Obstacle] | None = None):
        self.config = config if config is not None else TrackConfig()
        if not isinstance(self.config, TrackConfig):
            raise ValueError(f"config must be a TrackConfig, got {type(self.config).__name__}")
        self.length = self.config.length
        self.obstacles: tuple[Obstacle, ...] = tuple(obstacles) if obstacles is not None else self._place_obstacles()
        self._obstacle_edges = self._edges_of_obstacles()
        # what the range rays test against, built once (the track never changes after construction)
        self._wall_segments, self._wall_arcs = self._wall_primitives()
        self._ray_segments = (np.concatenate([self._wall_segments, self._obstacle_edges])
                              if len(self._obstacle_edges) else self._wall_segments)

    # ----- construction -------------------------------------------------------------------------
    def _place_obstacles(self) -> tuple[Obstacle, ...]:
        """Evenly spaced over the free stretch with jitter, lanes alternating from a random first lane."""
        cfg = self.config
        rng = np.random.default_rng(cfg.seed)
        n = cfg.n_obstacles
        if n == 0:
            return ()
        start = cfg.obstacle_free_start
        spacing = (self.length - cfg.obstacle_free_start - cfg.obstacle_free_end) / n
        first_lane = int(rng.integers(2))
        jitter = rng.uniform(-cfg.obstacle_jitter, cfg.obstacle_jitter, size=n)
        out = []
        for i in range(n):
            s = start + spacing * (i + 0.5 + jitter[i])
            lane = (first_lane + i) % 2
            out.append(self.obstacle_at(float(s), lane))
        return tuple(out)

    def obstacle_at(self, s: float, lane: int) -> Obstacle:
        """The obstacle box of this config centred in ``lane`` at arc length ``s``."""
        if lane not in (INNER_LANE, OUTER_LANE):
            raise ValueError(f"lane must be {INNER_LANE} (inner) or {OUTER_LANE} (outer), got {lane!r}")
        cfg = self.config
        d = self.lane_offset(lane)
        x, y, yaw = self.pose_at(s, d)
        return Obstacle(float(s) % self.length, lane, x, y, yaw, cfg.obstacle_length, cfg.obstacle_width,
                        cfg.obstacle_height)

    def lane_offset(self, lane: int) -> float:
        """Lateral offset of a lane centre."""
        return self.config.lane_width / 2 if lane == INNER_LANE else -self.config.lane_width / 2

    def _edges_of_obstacles(self) -> np.ndarray:
        """(4·n, 4) segments (x0, y0, x1, y1) of all obstacle footprints."""
        segs = []
        for ob in self.obstacles:
            c = ob.corners()
            for i in range(4):
                segs.append([*c[i], *c[(i + 1) % 4]])
        return np.array(segs, dtype=float).reshape(-1, 4)

    # ----- description (what the ROS sim publishes, latched) ------------------------------------
    def description(self) -> dict:
        """JSON-serialisable description from which :meth:`from_description` rebuilds this track."""
        return {
            "format": DESCRIPTION_FORMAT,
            "config": asdict(self.config),
            "length": self.length,
            "obstacles": [asdict(ob) for ob in self.obstacles],
        }

    @classmethod
    def from_description(cls, d: dict) -> "Track":
        """The track of a :meth:`description`, which is untrusted: ValueError (one line naming the field)
        unless every field has its type and lies in its bounds (module docstring), checked before any
        obstacle is built. The description's ``length`` is recomputed, its other keys are ignored."""
        if not isinstance(d, dict):
            raise ValueError(f"track description must be a dict, got {type(d).__name__}")
        if d.get("format") != DESCRIPTION_FORMAT:
            raise ValueError(f"track description format must be {DESCRIPTION_FORMAT!r}, got {_shown(d.get('format'))}")
        for key, kind in (("config", dict), ("obstacles", list)):
            if not isinstance(d.get(key), kind):
                raise ValueError(f"track description field {key!r} must be a JSON "
                                 f"{'object' if kind is dict else 'array'}, got {_shown(d.get(key))}")
        unknown = set(d["config"]) - {f.name for f in fields(TrackConfig)}
        if unknown:
            raise ValueError(f"track description config has unknown keys {_shown(sorted(unknown))}")
        if len(d["obstacles"]) > MAX_OBSTACLES:
            raise ValueError(f"track description has {len(d['obstacles'])} obstacles, more than {MAX_OBSTACLES}")
        config = TrackConfig(**d["config"])  # ValueError naming the field
        track = cls(config, ())
        return cls(config, [track._obstacle_from_description(i, ob) for i, ob in enumerate(d["obstacles"])])

    def _obstacle_from_description(self, i: int, ob) -> Obstacle:
        """Obstacle ``i`` of a description, bounded: on this track's ground, sizes as a config's, a lane."""
        where = f"track description obstacle {i}"
        names = [f.name for f in fields(Obstacle)]
        if not isinstance(ob, dict):
            raise ValueError(f"{where} must be a JSON object, got {_shown(ob)}")
        if set(ob) != set(names):
            missing, unknown = sorted(set(names) - set(ob)), sorted(set(ob) - set(names))
            raise ValueError(f"{where} " + (f"lacks {_shown(missing)}" if missing else f"has unknown keys {_shown(unknown)}"))
        x0, y0, x1, y1 = self.ground_extent()
        size_high = CONFIG_RANGES["obstacle_length"][1]
        bounds = {"s": (0.0, self.length), "x": (x0, x1), "y": (y0, y1), "yaw": (-2 * math.pi, 2 * math.pi),
                  "length": (0.0, size_high), "width": (0.0, size_high), "height": (0.0, size_high)}
        for name, (low, high) in bounds.items():
            v = ob[name]
            if not (_is_number(v) and low <= v <= high) or (name in ("length", "width", "height") and v == 0):
                raise ValueError(f"{where}: {name!r} must be a number in [{low:g}, {high:g}], got {_shown(ob[name])}")
        if not (_is_integer(ob["lane"]) and ob["lane"] in (INNER_LANE, OUTER_LANE)):
            raise ValueError(f"{where}: 'lane' must be {INNER_LANE} or {OUTER_LANE}, got {_shown(ob['lane'])}")
        return Obstacle(**{name: int(ob[name]) if name == "lane" else float(ob[name]) for name in names})

    def digest(self) -> str:
        """Short content hash of the description (cache key for the ground texture)."""
        return hashlib.sha256(json.dumps(self.description(), sort_keys=True).encode()).hexdigest()[:16]

    # ----- geometry -------------------------------------------------------------------------------
    def frame(self, x, y) -> TrackFrame:
        """Nearest-centreline coordinates of point(s) ``(x, y)``; vectorised over arrays."""
        if np.ndim(x) == 0 and np.ndim(y) == 0:
            return self._frame_scalar(float(x), float(y))
        cfg = self.config
        L2, R = cfg.straight_length / 2, cfg.radius
        x, y = np.broadcast_arrays(np.atleast_1d(np.asarray(x, dtype=float)),
                                   np.atleast_1d(np.asarray(y, dtype=float)))
        right = x > L2
        left = x < -L2
        bottom = ~(right | left) & (y < 0)
        top = ~(right | left) & (y >= 0)
        # lower straight (start line at x = 0): heading +x, left = +y
        s = np.where(bottom, x, 0.0)
        d = np.where(bottom, y + R, 0.0)
        yaw = np.zeros_like(x)
        # upper straight: heading −x, left = −y
        s = np.where(top, L2 + np.pi * R + (L2 - x), s)
        d = np.where(top, R - y, d)
        yaw = np.where(top, np.pi, yaw)
        # half circles, driven counter-clockwise: left = towards the centre
        phi_r = np.arctan2(y, x - L2)  # in (−π/2, π/2) on the right half
        s = np.where(right, L2 + R * (phi_r + np.pi / 2), s)
        d = np.where(right, R - np.hypot(x - L2, y), d)
        yaw = np.where(right, phi_r + np.pi / 2, yaw)
        phi_l = np.mod(np.arctan2(y, x + L2), 2 * np.pi)  # in (π/2, 3π/2) on the left half
        s = np.where(left, 2 * L2 + np.pi * R + L2 + R * (phi_l - np.pi / 2), s)
        d = np.where(left, R - np.hypot(x + L2, y), d)
        yaw = np.where(left, phi_l + np.pi / 2, yaw)
        curv = self.curvature_batch(x)
        s = np.mod(s, self.length)
        yaw = wrap_angle(yaw)
        return TrackFrame(s, d, yaw, curv)

    def curvature_batch(self, x) -> np.ndarray:
        """``frame(x, y).curvature`` for arrays: it depends on x alone (the turns lie beyond x = ±L/2)."""
        L2 = self.config.straight_length / 2
        x = np.asarray(x, dtype=float)
        return np.where((x > L2) | (x < -L2), 1.0 / self.config.radius, 0.0)

    def _frame_scalar(self, x: float, y: float) -> TrackFrame:
        """:meth:`frame` for one point with ``math`` (the per-step path; 10× faster than 1-element arrays)."""
        L2, R = self.config.straight_length / 2, self.config.radius
        if x > L2:
            phi = math.atan2(y, x - L2)
            s, d, yaw, curv = L2 + R * (phi + math.pi / 2), R - math.hypot(x - L2, y), phi + math.pi / 2, 1.0 / R
        elif x < -L2:
            phi = math.atan2(y, x + L2) % (2 * math.pi)
            s, d, yaw, curv = 3 * L2 + math.pi * R + R * (phi - math.pi / 2), R - math.hypot(x + L2, y), \
                phi + math.pi / 2, 1.0 / R
        elif y < 0:
            s, d, yaw, curv = x, y + R, 0.0, 0.0
        else:
            s, d, yaw, curv = L2 + math.pi * R + (L2 - x), R - y, math.pi, 0.0
        return TrackFrame(s % self.length, d, wrap_angle(yaw), curv)

    def pose_at(self, s: float, offset: float = 0.0) -> tuple[float, float, float]:
        """World pose ``(x, y, yaw)`` of the point at arc length ``s`` and lateral ``offset``."""
        cfg = self.config
        L2, R = cfg.straight_length / 2, cfg.radius
        s = float(s) % self.length
        a1, a2, a3, a4 = L2, L2 + math.pi * R, L2 + math.pi * R + 2 * L2, L2 + 2 * math.pi * R + 2 * L2
        if s < a1:  # lower straight, first half
            return s, -R + offset, 0.0
        if s < a2:
            phi = (s - a1) / R - math.pi / 2
            r = R - offset
            return L2 + r * math.cos(phi), r * math.sin(phi), float(wrap_angle(phi + math.pi / 2))
        if s < a3:
            return L2 - (s - a2), R - offset, math.pi
        if s < a4:
            phi = (s - a3) / R + math.pi / 2
            r = R - offset
            return -L2 + r * math.cos(phi), r * math.sin(phi), float(wrap_angle(phi + math.pi / 2))
        return -L2 + (s - a4), -R + offset, 0.0

    def query(self, x: float, y: float, yaw: float) -> TrackPose:
        """All geometric quantities of a car pose (the reward's and termination rules' inputs)."""
        f = self.frame(float(x), float(y))
        w = self.config.lane_width
        d_inner = abs(f.offset - w / 2)
        d_outer = abs(f.offset + w / 2)
        lane = INNER_LANE if d_inner <= d_outer else OUTER_LANE
        lane_distance = min(d_inner, d_outer)
        theta = float(wrap_angle(float(yaw) - f.road_yaw))
        return TrackPose(f.s, f.offset, lane, lane_distance, lane_distance / w, f.road_yaw, theta,
                         abs(f.offset) <= w)

    def pose_at_batch(self, s, offset=0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`pose_at` for arrays of arc lengths (and offsets): the same formulas in numpy."""
        cfg = self.config
        L2, R = cfg.straight_length / 2, cfg.radius
        s = np.mod(np.atleast_1d(np.asarray(s, dtype=float)), self.length)
        offset = np.broadcast_to(np.asarray(offset, dtype=float), s.shape)
        a1, a2, a3, a4 = L2, L2 + math.pi * R, L2 + math.pi * R + 2 * L2, L2 + 2 * math.pi * R + 2 * L2
        phi1, phi2 = (s - a1) / R - math.pi / 2, (s - a3) / R + math.pi / 2
        r = R - offset
        arc1, arc2 = (s >= a1) & (s < a2), (s >= a3) & (s < a4)
        first, top = s < a1, (s >= a2) & (s < a3)
        x = np.where(first, s, np.where(arc1, L2 + r * np.cos(phi1), np.where(
            top, L2 - (s - a2), np.where(arc2, -L2 + r * np.cos(phi2), -L2 + (s - a4)))))
        y = np.where(arc1, r * np.sin(phi1), np.where(arc2, r * np.sin(phi2), np.where(top, R - offset, -R + offset)))
        yaw = np.where(arc1, wrap_angle(phi1 + math.pi / 2), np.where(
            arc2, wrap_angle(phi2 + math.pi / 2), np.where(top, math.pi, 0.0)))
        return x, y, yaw

    def query_batch(self, x, y, yaw) -> TrackPose:
        """:meth:`query` for arrays of poses (fields are arrays), through the array path of :meth:`frame`."""
        x, y, yaw = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, dtype=float)) for v in (x, y, yaw)))
        f = self.frame(x, y)
        w = self.config.lane_width
        d_inner = np.abs(f.offset - w / 2)
        d_outer = np.abs(f.offset + w / 2)
        lane = np.where(d_inner <= d_outer, INNER_LANE, OUTER_LANE)
        lane_distance = np.minimum(d_inner, d_outer)
        return TrackPose(f.s, f.offset, lane, lane_distance, lane_distance / w, f.road_yaw,
                         wrap_angle(yaw - f.road_yaw), np.abs(f.offset) <= w)

    def lane_distance(self, x: float, y: float) -> float:
        return self.query(x, y, 0.0).lane_distance

    def lane_ratio(self, x: float, y: float) -> float:
        return self.query(x, y, 0.0).lane_ratio

    def heading_error(self, x: float, y: float, yaw: float) -> float:
        return self.query(x, y, yaw).heading_error

    def progress(self, x: float, y: float) -> float:
        """Arc length of the nearest centreline point in [0, length)."""
        return self.frame(float(x), float(y)).s

    def on_road(self, x: float, y: float) -> bool:
        return self.query(x, y, 0.0).on_road

    def distance_to_turn(self, s) -> np.ndarray:
        """Arc length from ``s`` to the start of the next turn (0 inside a turn); vectorised."""
        cfg = self.config
        L2, R = cfg.straight_length / 2, cfg.radius
        s = np.mod(np.asarray(s, dtype=float), self.length)
        t1, t2 = L2, 3 * L2 + math.pi * R  # the turns start here ...
        e1, e2 = L2 + math.pi * R, 3 * L2 + 2 * math.pi * R  # ... and end here
        in_turn = ((s >= t1) & (s < e1)) | ((s >= t2) & (s < e2))
        ahead = np.where(s < t1, t1 - s, np.where(s < t2, t2 - s, self.length - s + t1))
        return np.where(in_turn, 0.0, ahead)

    def obstacle_ahead(self, s, lane, within: float) -> np.ndarray:
        """Arc length from ``s`` to the nearest obstacle of ``lane`` ahead (0 while the car is still
        alongside one), ``within`` if none is closer; vectorised over ``s`` and ``lane``."""
        s, lane = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(lane))
        out = np.full(s.shape, float(within))
        for ob in self.obstacles:
            ds = np.mod(ob.s - s + self.length / 2, self.length) - self.length / 2  # arc_delta(s, ob.s)
            near = (lane == ob.lane) & (ds >= -(ob.length / 2 + 0.1)) & (ds < out)
            out = np.where(near, np.maximum(ds, 0.0), out)
        return out

    def arc_delta(self, s_from: float, s_to: float) -> float:
        """Signed arc-length change from ``s_from`` to ``s_to``, wrapped to (−length/2, length/2]."""
        ds = (s_to - s_from) % self.length
        return ds - self.length if ds > self.length / 2 else ds

    # ----- walls and range rays ---------------------------------------------------------------
    @property
    def wall_offset(self) -> float:
        """|d| of the wall faces that look at the road."""
        return self.config.lane_width + self.config.shoulder

    def _wall_primitives(self) -> tuple[np.ndarray, np.ndarray]:
        """Road-facing wall faces: straight segments (n, 4) and half-circle arcs (m, 4: cx, cy, r, side)."""
        cfg = self.config
        L2, R, dw = cfg.straight_length / 2, cfg.radius, self.wall_offset
        segs = []
        arcs = []
        for r in (R - dw, R + dw):  # inner wall, outer wall
            segs.append([-L2, -r, L2, -r])
            segs.append([-L2, r, L2, r])
            arcs.append([L2, 0.0, r, +1.0])  # right half (x >= L2)
            arcs.append([-L2, 0.0, r, -1.0])  # left half (x <= -L2)
        return np.array(segs), np.array(arcs)

    def ray_distances(self, x: float, y: float, yaw: float, angles: np.ndarray, max_range: float,
                      include_obstacles: bool = True) -> np.ndarray:
        """Distance along each ray (car yaw + angle) to the first wall face or obstacle edge.

        Analytic (ray vs. segments and circles), so it is a pure function of the description and
        the pose. Rays that hit nothing within ``max_range`` return ``max_range``. The one-pose case
        of :meth:`ray_distances_batch` (one formula for the sim and the bag reader).
        """
        return self.ray_distances_batch([x], [y], [yaw], angles, max_range, include_obstacles)[0]

    def ray_distances_batch(self, x, y, yaw, angles, max_range: float, include_obstacles: bool = True) -> np.ndarray:
        """(N, K) :meth:`ray_distances` of N poses (arrays ``x``, ``y``, ``yaw``) along K ray ``angles``."""
        x, y, yaw = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, dtype=float)) for v in (x, y, yaw)))
        angles = np.atleast_1d(np.asarray(angles, dtype=float))
        segs = self._ray_segments if include_obstacles else self._wall_segments
        out = np.empty((len(x), len(angles)))
        for lo in range(0, len(x), _RAY_CHUNK):  # in blocks: the (n, K, segments) temporaries stay small
            hi = lo + _RAY_CHUNK
            out[lo:hi] = self._rays(x[lo:hi], y[lo:hi], yaw[lo:hi], angles, float(max_range), segs)
        return out

    def _rays(self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, angles: np.ndarray, max_range: float,
              segs: np.ndarray) -> np.ndarray:
        """Ray casting of n poses: axes (pose, ray, primitive). Plain elementwise numpy (no matmul, whose
        BLAS kernel may fuse multiply-adds), so a pose's result does not depend on the batch it is in."""
        heading = yaw[:, None] + angles[None, :]  # (n, K)
        dx, dy = np.cos(heading)[:, :, None], np.sin(heading)[:, :, None]  # (n, K, 1)
        # ray o + t·dir vs segment a + u·(b − a): solve with 2-D cross products
        ax, ay = segs[:, 0], segs[:, 1]
        ex, ey = segs[:, 2] - ax, segs[:, 3] - ay  # (M,)
        aox, aoy = (ax[None, :] - x[:, None])[:, None, :], (ay[None, :] - y[:, None])[:, None, :]  # (n, 1, M)
        denom = dx * ey - dy * ex  # (n, K, M)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (aox * ey - aoy * ex) / denom
            u = (aox * dy - aoy * dx) / denom
        ok = (np.abs(denom) > 1e-12) & (t >= 0) & (u >= 0) & (u <= 1)
        best = np.minimum(max_range, np.where(ok, t, np.inf).min(axis=2))
        # ray vs half circles: |o + t·dir − c|² = r², keep hits on the arc's half plane
        cx, cy, r, side = self._wall_arcs.T  # (m,) each
        ocx, ocy = (x[:, None] - cx[None, :])[:, None, :], (y[:, None] - cy[None, :])[:, None, :]  # (n, 1, m)
        b = dx * ocx + dy * ocy  # (n, K, m)
        disc = b * b - (ocx * ocx + ocy * ocy - r * r)
        sq = np.sqrt(np.maximum(disc, 0.0))
        for t_c in (-b - sq, -b + sq):
            on_half = (x[:, None, None] + t_c * dx - cx) * side >= 0
            okc = (disc >= 0) & (t_c >= 0) & on_half
            best = np.minimum(best, np.where(okc, t_c, np.inf).min(axis=2))
        return best

    # ----- ground texture -------------------------------------------------------------------------
    def ground_extent(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the textured ground quad: the outer wall plus a margin."""
        cfg = self.config
        half_y = cfg.radius + self.wall_offset + cfg.wall_thickness + 1.0
        half_x = cfg.straight_length / 2 + half_y
        return -half_x, -half_y, half_x, half_y

    def ground_texture_size(self, metres_per_pixel: float = 0.025) -> tuple[int, int]:
        """(width, height) in pixels of :meth:`ground_texture`: ``metres_per_pixel``, or coarser so that
        there are at most MAX_TEXTURE_PIXELS."""
        x0, y0, x1, y1 = self.ground_extent()
        if not 0 < metres_per_pixel <= 1:
            raise ValueError(f"metres_per_pixel must be in (0, 1], got {metres_per_pixel!r}")
        metres_per_pixel = max(metres_per_pixel, math.sqrt((x1 - x0) * (y1 - y0) / MAX_TEXTURE_PIXELS))
        while True:  # rounding may add a row or a column: step up until it fits
            w_px, h_px = (max(1, int(round(extent / metres_per_pixel))) for extent in (x1 - x0, y1 - y0))
            if w_px * h_px <= MAX_TEXTURE_PIXELS:
                return w_px, h_px
            metres_per_pixel *= 1.001

    def ground_texture(self, metres_per_pixel: float = 0.025) -> np.ndarray:
        """(H, W, 3) uint8 top-down image of road, markings and shoulders; row 0 = y_max. Computed in
        bands of rows (each pixel on its own, so the bands give the very pixels of one pass)."""
        x0, y0, x1, y1 = self.ground_extent()
        w_px, h_px = self.ground_texture_size(metres_per_pixel)
        xs = x0 + (np.arange(w_px) + 0.5) * (x1 - x0) / w_px
        ys = y1 - (np.arange(h_px) + 0.5) * (y1 - y0) / h_px
        img = np.empty((h_px, w_px, 3), dtype=np.uint8)
        rows = max(1, _TEXTURE_BAND_PIXELS // w_px)
        for top in range(0, h_px, rows):
            self._paint_ground(img[top:top + rows], *np.meshgrid(xs, ys[top:top + rows]))
        return img

    def _paint_ground(self, img: np.ndarray, X: np.ndarray, Y: np.ndarray) -> None:
        f = self.frame(X, Y)
        lw = self.config.lane_width
        ad = np.abs(f.offset)
        line = 0.06  # m, marking width
        img[:] = (96, 128, 80)  # grass outside the walls / inside the oval
        img[ad <= self.wall_offset] = (150, 140, 120)  # shoulder (gravel)
        img[ad <= lw] = (60, 60, 64)  # asphalt
        edge = (ad <= lw) & (ad >= lw - line)  # solid edge lines
        dash = (ad <= line / 2) & (np.mod(f.s, 1.0) < 0.5)  # dashed divider: 0.5 m dash, 0.5 m gap
        img[edge | dash] = (245, 245, 245)
        start = (ad <= lw) & ((f.s < 0.15) | (f.s > self.length - 0.15)) & (Y < 0)  # start/finish line
        img[start] = (200, 40, 40)

    def ground_texture_file(self, metres_per_pixel: float = 0.025) -> str:
        """Path of a cached PNG of :meth:`ground_texture` (written once per track digest)."""
        cache = os.path.join(tempfile.gettempdir(), "nac_ros_sim")
        os.makedirs(cache, exist_ok=True)
        path = os.path.join(cache, f"ground_v{TEXTURE_VERSION}_{self.digest()}_{metres_per_pixel:g}.png")
        if not os.path.exists(path):
            tmp = f"{path}.{os.getpid()}.tmp"
            write_png(tmp, self.ground_texture(metres_per_pixel))
            os.replace(tmp, path)  # atomic: parallel processes never read a half-written file
        return path


def write_png(path: str, rgb: np.ndarray) -> None:
    """Minimal PNG writer (8-bit RGB), so sim/ needs no imaging library."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"write_png needs an (H, W, 3) uint8 array, got {rgb.dtype} {rgb.shape}")
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[i].tobytes() for i in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) \
        + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    with open(path, "wb") as fh:
        fh.write(png)
