"""The PyBullet world: textured ground, walls, obstacles and the racecar with its drive controller.

Scale: the world is built around pybullet_data's ``racecar/racecar.urdf`` at its native size — a
1/10-scale RC car (0.46 m long, 0.29 m wide, wheelbase 0.325 m, wheel radius 0.05 m) — so all track
dimensions are real metres for that car (lanes 0.8 m wide) and no ``globalScaling`` is needed.

Drive controller (tracks a Twist set-point, docs/ARCHITECTURE.md): the commanded wheel speed ramps
towards ``linear_x`` with at most ``max_accel`` (speeding up) or ``max_brake`` (slowing down) m/s²
and is applied to the two rear wheel joints as velocity motors (rear-wheel drive; the front wheels
roll freely: braking them too would cost the steering its grip); the steering hinges get the bicycle-model
angle ``δ = atan(ω'·wheelbase / max(v, v_min))`` with a PI correction on the measured yaw rate
(``ω' = ω + kp·e + ki·∫e``; the tyres slip, so pure feed-forward understeers), clipped to
``±max_steer``. The yaw-rate set-point is first capped at ``max_lateral_accel / v``: a real car cannot
turn harder than its grip allows, so at speed the car must brake before a curve. Physics runs at
``physics_hz`` (≥ 100) with a fixed time step (deterministic in DIRECT mode). The static world
(ground, walls, obstacles) is built once and kept; each reset removes the car and loads a fresh one,
so no contact manifold or joint state survives an episode, and the episode is bit-identical to one in
a freshly built world. (Rebuilding everything with ``resetSimulation`` on every reset leaked ≈ 0.3 MB
per reset: PyBullet never frees the data of ``createVisualShape`` meshes.)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import pybullet_data

from sim.bullet import p
from sim.observation import yaw_from_quaternion
from sim.track import Track

DRIVE_JOINTS = (2, 3)  # rear wheels (rear-wheel drive; the front wheels roll freely)
FREE_WHEEL_JOINTS = (5, 7)
STEER_JOINTS = (4, 6)
CAR_URDF = "racecar/racecar.urdf"
_MAX_COMPOUND_CHILDREN = 16
# A reset removes the car and loads a new one; PyBullet keeps each load's URDF importer (≈ 18 kB) until
# resetSimulation, so the whole world is rebuilt once per this many loads (a rebuild itself strands
# ≈ 0.3 MB of mesh data): RSS stays within a few MB however many resets run. Both paths give
# bit-identical episodes (test_sim_node_hardening.py checks it).
CAR_LOADS_PER_WORLD = 200  # PyBullet's limit per createCollisionShapeArray


@dataclass(frozen=True)
class DriveConfig:
    physics_hz: int = 120  # physics steps per second (≥ 100)
    max_accel: float = 2.0  # m/s², bound on speeding up (rear-wheel traction allows ≈ 2.5)
    max_brake: float = 3.0  # m/s², bound on slowing down (rear-wheel braking; the tyres give ≈ 2.7)
    max_steer: float = 0.6  # rad, steering hinge limit we use (the URDF allows 1.0)
    min_steer_speed: float = 0.3  # m/s, speed floor in the bicycle-model steering law
    wheelbase: float = 0.325  # m (URDF: front axle at x = 0.325)
    wheel_radius: float = 0.05  # m
    wheel_force: float = 20.0  # N·m, motor force limit per wheel
    steer_force: float = 20.0  # N·m
    max_lateral_accel: float = 2.0  # m/s², yaw-rate set-points are capped at this / speed (no spins)
    yaw_kp: float = 0.5  # yaw-rate feedback on top of the bicycle-model feed-forward
    yaw_ki: float = 2.0  # 1/s
    yaw_i_limit: float = 0.5  # rad/s, clamp of the integral term
    tyre_friction: float = 0.5  # lateral friction of the wheels (ground: 1.0; Bullet multiplies them)
    wall_segments_per_turn: int = 36  # boxes per half-circle wall

    def __post_init__(self) -> None:
        if int(self.physics_hz) != self.physics_hz or self.physics_hz < 100:
            raise ValueError(f"DriveConfig.physics_hz must be an integer >= 100, got {self.physics_hz!r}")
        for name in ("max_accel", "max_brake", "max_steer", "min_steer_speed", "wheelbase", "wheel_radius",
                     "wheel_force", "steer_force"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DriveConfig.{name} must be > 0, got {getattr(self, name)!r}")


class CarWorld:
    """One PyBullet DIRECT client holding the track and the car."""

    def __init__(self, track: Track, drive: DriveConfig | None = None):
        self.track = track
        self.drive = drive if drive is not None else DriveConfig()
        self.client = p.connect(p.DIRECT)
        self._texture_path = track.ground_texture_file()
        self.car = -1
        self._car_loads = 0  # cars loaded into this world (see CAR_LOADS_PER_WORLD)
        self.walls: list[int] = []  # body ids
        self.obstacles: list[int] = []
        self._barriers: frozenset[int] = frozenset()
        self.wheel_speed_cmd = 0.0  # m/s, the ramped speed command the motors track
        self.yaw_integral = 0.0  # rad/s, integral term of the yaw-rate feedback

    def close(self) -> None:
        if self.client >= 0:
            p.disconnect(physicsClientId=self.client)
            self.client = -1

    # ----- building -------------------------------------------------------------------------------
    def build(self, x: float, y: float, yaw: float, speed: float = 0.0) -> None:
        """Put a fresh car at ``(x, y, yaw)`` rolling at ``speed`` m/s (the static world is built on the
        first call and kept: see the module docstring)."""
        cid = self.client
        if self.car < 0 or self._car_loads >= CAR_LOADS_PER_WORLD:
            self._car_loads = 0
            p.resetSimulation(physicsClientId=cid)
            p.setPhysicsEngineParameter(fixedTimeStep=1.0 / self.drive.physics_hz, numSubSteps=0,
                                        deterministicOverlappingPairs=1, physicsClientId=cid)
            p.setGravity(0, 0, -9.81, physicsClientId=cid)
            p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
            self._build_ground()
            self.walls = self._build_walls()
            self.obstacles = self._build_obstacles()
            self._barriers = frozenset(self.walls + self.obstacles)
        else:
            p.removeBody(self.car, physicsClientId=cid)
        self._load_car(x, y, yaw)
        vx, vy = speed * math.cos(yaw), speed * math.sin(yaw)
        p.resetBaseVelocity(self.car, (vx, vy, 0.0), (0, 0, 0), physicsClientId=cid)
        for j in DRIVE_JOINTS + FREE_WHEEL_JOINTS:
            p.resetJointState(self.car, j, 0.0, speed / self.drive.wheel_radius, physicsClientId=cid)
        self.wheel_speed_cmd = float(speed)
        self.yaw_integral = 0.0

    def _load_car(self, x: float, y: float, yaw: float) -> None:
        cid = self.client
        orn = p.getQuaternionFromEuler((0, 0, yaw))
        self.car = p.loadURDF(CAR_URDF, (x, y, 0.0), orn, physicsClientId=cid)
        self._car_loads += 1
        for j in range(-1, p.getNumJoints(self.car, physicsClientId=cid)):
            p.changeDynamics(self.car, j, lateralFriction=self.drive.tyre_friction, physicsClientId=cid)
        p.setJointMotorControlArray(self.car, FREE_WHEEL_JOINTS, p.VELOCITY_CONTROL, targetVelocities=[0, 0],
                                    forces=[0, 0], physicsClientId=cid)  # disable the default joint motors
        self._car_colours = [(v[1], v[7]) for v in p.getVisualShapeData(self.car, physicsClientId=cid)]
        # The forward camera sits ahead of the chassis and never sees it, but the CPU renderer would
        # still spend ~40 % of a frame on the car's meshes: hide them (alpha 0) except for chase views.
        self.set_car_visible(False)

    def _build_ground(self) -> None:
        cid = self.client
        x0, y0, x1, y1 = self.track.ground_extent()
        z = 0.0005  # just above the collision plane so the texture is never z-fighting
        verts = [[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]
        uvs = [[0, 0], [1, 0], [1, 1], [0, 1]]
        vis = p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=[0, 1, 2, 0, 2, 3], uvs=uvs,
                                  normals=[[0, 0, 1]] * 4, physicsClientId=cid)
        col = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        ground = p.createMultiBody(0, col, vis, physicsClientId=cid)
        p.changeDynamics(ground, -1, lateralFriction=1.0, physicsClientId=cid)
        tex = p.loadTexture(self._texture_path, physicsClientId=cid)
        p.changeVisualShape(ground, -1, textureUniqueId=tex, physicsClientId=cid)

    def _static_boxes(self, boxes: list[tuple[tuple[float, float, float], tuple[float, float, float], float]],
                      rgba: tuple[float, float, float, float],
                      mesh: tuple[list, list, list] | None = None) -> list[int]:
        """Static bodies made of boxes ``(half_extents, centre, yaw)``; returns their ids.

        PyBullet silently keeps only the first 16 children of a collision shape array (and crashes
        on visual arrays beyond 16), so collision goes in chunks of 16 boxes per body and the look
        of all boxes is one triangle mesh on the first body (``mesh``, default: the boxes' own faces).
        """
        cid = self.client
        verts, idx, normals = mesh if mesh is not None else _box_mesh(boxes)
        vis = p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=idx, normals=normals, rgbaColor=rgba,
                                  physicsClientId=cid)
        bodies = []
        for start in range(0, len(boxes), _MAX_COMPOUND_CHILDREN):
            chunk = boxes[start:start + _MAX_COMPOUND_CHILDREN]
            col = p.createCollisionShapeArray(
                [p.GEOM_BOX] * len(chunk), halfExtents=[b[0] for b in chunk],
                collisionFramePositions=[b[1] for b in chunk],
                collisionFrameOrientations=[p.getQuaternionFromEuler((0, 0, b[2])) for b in chunk],
                physicsClientId=cid)
            bodies.append(p.createMultiBody(0, col, vis if start == 0 else -1, physicsClientId=cid))
        return bodies

    def _build_walls(self) -> list[int]:
        cfg = self.track.config
        L2, R, dw = cfg.straight_length / 2, cfg.radius, self.track.wall_offset
        t, h = cfg.wall_thickness, cfg.wall_height
        boxes = []
        for side in (+1, -1):  # +1: inner wall (face at radius R − dw), −1: outer wall (R + dw)
            r_face = R - side * dw
            r_mid = r_face - side * t / 2  # the wall's body lies away from the road
            for y_sign in (+1, -1):
                boxes.append(((L2, t / 2, h / 2), (0.0, y_sign * r_mid, h / 2), 0.0))
            n = self.drive.wall_segments_per_turn
            dphi = math.pi / n
            # chord of the face circle; length so that neighbouring boxes close the outer corner
            seg_len = 2 * (r_face + t) * math.tan(dphi / 2) + 0.01
            for cx, phi0 in ((L2, -math.pi / 2), (-L2, math.pi / 2)):
                for i in range(n):
                    phi = phi0 + (i + 0.5) * dphi
                    rc = r_face * math.cos(dphi / 2) - side * t / 2
                    boxes.append(((seg_len / 2, t / 2, h / 2),
                                  (cx + rc * math.cos(phi), rc * math.sin(phi), h / 2), phi + math.pi / 2))
        return self._static_boxes(boxes, (0.85, 0.85, 0.9, 1.0), self._wall_mesh())

    def _wall_mesh(self) -> tuple[list, list, list]:
        """What the camera can see of the walls: the road-facing faces and the tops (a third of the
        triangles of the boxes, and the renderer's cost grows with triangles)."""
        cfg = self.track.config
        L2, R, n = cfg.straight_length / 2, cfg.radius, self.drive.wall_segments_per_turn
        turn = math.pi * R
        breaks = [0.0, L2] + [L2 + turn * k / n for k in range(1, n + 1)] \
            + [3 * L2 + turn + turn * k / n for k in range(n + 1)] + [self.track.length]
        verts, idx, normals = [], [], []
        h, t = cfg.wall_height, cfg.wall_thickness
        for side in (+1, -1):  # inner wall (offset +wall_offset), outer wall (−wall_offset)
            d_face = side * self.track.wall_offset
            for s0, s1 in zip(breaks[:-1], breaks[1:]):
                a, b = self.track.pose_at(s0, d_face), self.track.pose_at(s1, d_face)
                a_back = self.track.pose_at(s0, d_face + side * t)
                b_back = self.track.pose_at(s1, d_face + side * t)
                yaw = (a[2] + b[2]) / 2 if abs(a[2] - b[2]) < math.pi else a[2]
                nx, ny = side * math.sin(yaw), -side * math.cos(yaw)  # towards the road
                quads = (([a[0], a[1], 0.0], [b[0], b[1], 0.0], [b[0], b[1], h], [a[0], a[1], h]), (nx, ny, 0.0)), \
                    (([a[0], a[1], h], [b[0], b[1], h], [b_back[0], b_back[1], h], [a_back[0], a_back[1], h]),
                     (0.0, 0.0, 1.0))
                for corners, normal in quads:
                    base = len(verts)
                    verts += corners
                    normals += [list(normal)] * 4
                    idx += [base, base + 1, base + 2, base, base + 2, base + 3]
        return verts, idx, normals

    def _build_obstacles(self) -> list[int]:
        if not self.track.obstacles:
            return []
        boxes = [((ob.length / 2, ob.width / 2, ob.height / 2), (ob.x, ob.y, ob.height / 2), ob.yaw)
                 for ob in self.track.obstacles]
        return self._static_boxes(boxes, (0.95, 0.45, 0.05, 1.0))

    def set_car_visible(self, visible: bool) -> None:
        for link, rgba in self._car_colours:
            colour = list(rgba[:3]) + [rgba[3] if visible else 0.0]
            p.changeVisualShape(self.car, link, rgbaColor=colour, physicsClientId=self.client)

    # ----- driving --------------------------------------------------------------------------------
    def apply_command(self, linear_x: float, angular_z: float) -> None:
        """One physics tick of the drive controller towards the Twist set-point."""
        d = self.drive
        dt = 1.0 / d.physics_hz
        v, _, yaw_rate = self.velocity()
        if linear_x < self.wheel_speed_cmd and v < self.wheel_speed_cmd:
            # slowing down while the car still lags the ramp: brake from the actual speed, not the command
            self.wheel_speed_cmd = max(v, linear_x)
        err = linear_x - self.wheel_speed_cmd
        # forward driving only (the env clamps set-points to [0, MAX_SPEED]): up by max_accel, down by max_brake
        limit = (d.max_accel if err > 0 else d.max_brake) * dt
        self.wheel_speed_cmd += min(max(err, -limit), limit)
        v_floor = max(abs(v), d.min_steer_speed)
        cap = d.max_lateral_accel / v_floor
        omega = min(max(angular_z, -cap), cap)
        err_w = omega - yaw_rate
        self.yaw_integral = min(max(self.yaw_integral + d.yaw_ki * err_w * dt, -d.yaw_i_limit), d.yaw_i_limit)
        omega_eff = omega + d.yaw_kp * err_w + self.yaw_integral
        steer = math.atan(omega_eff * d.wheelbase / v_floor)
        steer = min(max(steer, -d.max_steer), d.max_steer)
        w = self.wheel_speed_cmd / d.wheel_radius
        p.setJointMotorControlArray(self.car, DRIVE_JOINTS, p.VELOCITY_CONTROL, targetVelocities=[w, w],
                                    forces=[d.wheel_force] * 2, physicsClientId=self.client)
        p.setJointMotorControlArray(self.car, STEER_JOINTS, p.POSITION_CONTROL, targetPositions=[steer] * 2,
                                    forces=[d.steer_force] * 2, physicsClientId=self.client)

    def step_physics(self) -> bool:
        """One physics step; returns whether the car touches a wall or an obstacle afterwards."""
        p.stepSimulation(physicsClientId=self.client)
        contacts = p.getContactPoints(bodyA=self.car, physicsClientId=self.client)
        return any(c[2] in self._barriers for c in contacts)

    # ----- state ------------------------------------------------------------------------------------
    def pose(self) -> tuple[float, float, float]:
        """base_link ``(x, y, yaw)``."""
        if self.car < 0:
            raise RuntimeError("the world has no car yet: call env.reset() (CarWorld.build) first")
        pos, orn = p.getBasePositionAndOrientation(self.car, physicsClientId=self.client)
        return pos[0], pos[1], yaw_from_quaternion(*orn)

    def velocity(self) -> tuple[float, float, float]:
        """``(forward speed m/s, lateral speed m/s, yaw rate rad/s)`` in the base_link frame."""
        lin, ang = p.getBaseVelocity(self.car, physicsClientId=self.client)
        _, _, yaw = self.pose()
        c, s = math.cos(yaw), math.sin(yaw)
        return lin[0] * c + lin[1] * s, -lin[0] * s + lin[1] * c, ang[2]

    def full_pose(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """3-D position and orientation quaternion (x, y, z, w) of base_link, for odometry."""
        pos, orn = p.getBasePositionAndOrientation(self.car, physicsClientId=self.client)
        return tuple(pos), tuple(orn)



# the 6 faces of a unit box: outward normal and 4 corners (counter-clockwise seen from outside)
_FACES = (
    ((1, 0, 0), ((1, -1, -1), (1, 1, -1), (1, 1, 1), (1, -1, 1))),
    ((-1, 0, 0), ((-1, 1, -1), (-1, -1, -1), (-1, -1, 1), (-1, 1, 1))),
    ((0, 1, 0), ((1, 1, -1), (-1, 1, -1), (-1, 1, 1), (1, 1, 1))),
    ((0, -1, 0), ((-1, -1, -1), (1, -1, -1), (1, -1, 1), (-1, -1, 1))),
    ((0, 0, 1), ((-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1))),
    ((0, 0, -1), ((-1, 1, -1), (1, 1, -1), (1, -1, -1), (-1, -1, -1))),
)


def _box_mesh(boxes) -> tuple[list, list, list]:
    """Vertices, triangle indices and normals of yawed boxes ``(half_extents, centre, yaw)``."""
    verts, idx, normals = [], [], []
    for (hx, hy, hz), (cx, cy, cz), yaw in boxes:
        c, s = math.cos(yaw), math.sin(yaw)
        for (nx, ny, nz), corners in _FACES:
            base = len(verts)
            for ux, uy, uz in corners:
                lx, ly = ux * hx, uy * hy
                verts.append([cx + c * lx - s * ly, cy + s * lx + c * ly, cz + uz * hz])
                normals.append([c * nx - s * ny, s * nx + c * ny, nz])
            idx += [base, base + 1, base + 2, base, base + 2, base + 3]
    return verts, idx, normals
