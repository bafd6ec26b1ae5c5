"""The forward camera on the car, rendered with PyBullet's CPU renderer (ER_TINY_RENDERER).

Placement (in the car's base_link frame, the rear-axle centre on the ground-parallel plane):
``forward`` m ahead, ``height`` m above the ground, pitched down by ``pitch_deg``. The defaults put it
above the front axle, high enough to see both road edges and the next ~6 m of road.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.bullet import p
from sim.observation import rgb_to_mono8

ENCODINGS = ("mono8", "rgb8")


@dataclass(frozen=True)
class CameraConfig:
    width: int = 84
    height: int = 84
    encoding: str = "mono8"  # "mono8" (grey, (H, W)) or "rgb8" ((H, W, 3))
    forward: float = 0.30  # m ahead of base_link
    mount_height: float = 0.35  # m above the ground
    pitch_deg: float = 20.0  # downwards
    fov_deg: float = 75.0  # vertical field of view
    near: float = 0.05  # m
    far: float = 20.0  # m

    def __post_init__(self) -> None:
        if self.encoding not in ENCODINGS:
            raise ValueError(f"camera encoding must be one of {ENCODINGS}, got {self.encoding!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or not 8 <= v <= 1024:
                raise ValueError(f"camera {name} must be an integer in 8..1024, got {v!r}")
        if not 0 < self.fov_deg < 170:
            raise ValueError(f"camera fov_deg must be in (0, 170), got {self.fov_deg!r}")
        if not 0 < self.near < self.far:
            raise ValueError(f"camera needs 0 < near < far, got near={self.near!r}, far={self.far!r}")

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.height, self.width) if self.encoding == "mono8" else (self.height, self.width, 3)


class Camera:
    """Renders the view from a pose with fixed intrinsics (the projection matrix is computed once)."""

    def __init__(self, config: CameraConfig, client: int):
        self.config = config
        self.client = client
        self._proj = p.computeProjectionMatrixFOV(config.fov_deg, config.width / config.height, config.near,
                                                  config.far)

    def view_matrix(self, x: float, y: float, yaw: float) -> list[float]:
        c = self.config
        cy, sy = math.cos(yaw), math.sin(yaw)
        eye = (x + c.forward * cy, y + c.forward * sy, c.mount_height)
        pitch = math.radians(c.pitch_deg)
        target = (eye[0] + cy * math.cos(pitch), eye[1] + sy * math.cos(pitch), eye[2] - math.sin(pitch))
        return p.computeViewMatrix(eye, target, (0.0, 0.0, 1.0))

    def render_rgb(self, x: float, y: float, yaw: float) -> np.ndarray:
        """(H, W, 3) uint8 RGB view from a car at ``(x, y, yaw)``."""
        c = self.config
        _, _, rgba, _, _ = p.getCameraImage(
            c.width, c.height, self.view_matrix(x, y, yaw), self._proj, shadow=0,
            renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=self.client)
        return np.asarray(rgba, dtype=np.uint8).reshape(c.height, c.width, 4)[..., :3]

    def render(self, x: float, y: float, yaw: float) -> np.ndarray:
        """The image in the configured encoding."""
        rgb = self.render_rgb(x, y, yaw)
        return rgb_to_mono8(rgb) if self.config.encoding == "mono8" else np.ascontiguousarray(rgb)
