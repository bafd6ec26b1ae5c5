"""sensor_msgs/Image fields ↔ numpy, and conversion to the size and encoding a policy was trained on.

Shared by policy_node (live images) and the bag reader (recorded images), so both see the same pixels.
Grey conversion is the sim camera's own (``sim.observation.rgb_to_mono8``, BT.601 luma).
"""
from __future__ import annotations

import numpy as np

from sim.observation import rgb_to_mono8

CHANNELS = {"mono8": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}


class ImageFormatError(ValueError):
    """An image that cannot be decoded or sensibly converted."""


def decode_image(height: int, width: int, encoding: str, step: int, data) -> np.ndarray:
    """The pixels of a sensor_msgs/Image as (H, W) for mono8 or (H, W, C) for colour encodings."""
    if encoding not in CHANNELS:
        raise ImageFormatError(f"unsupported image encoding {encoding!r}; supported: {sorted(CHANNELS)}")
    channels = CHANNELS[encoding]
    if height <= 0 or width <= 0:
        raise ImageFormatError(f"image has no pixels ({width}x{height})")
    row = width * channels
    if step < row:
        raise ImageFormatError(f"image step {step} is shorter than a row of {width} {encoding} pixels ({row} bytes)")
    buf = np.frombuffer(bytes(data) if not isinstance(data, (bytes, np.ndarray)) else data, dtype=np.uint8)
    if buf.size < step * height:
        raise ImageFormatError(f"image data has {buf.size} bytes, expected {step * height} ({height} rows of {step})")
    pixels = buf[: step * height].reshape(height, step)[:, :row]
    return pixels.reshape(height, width) if channels == 1 else pixels.reshape(height, width, channels)


def _to_rgb(pixels: np.ndarray, encoding: str) -> np.ndarray:
    if encoding == "mono8":
        return np.repeat(pixels[..., None], 3, axis=-1)
    if encoding in ("rgb8", "rgba8"):
        return pixels[..., :3]
    return pixels[..., 2::-1]  # bgr8 / bgra8 -> r, g, b


def _to_encoding(pixels: np.ndarray, encoding: str, target: str) -> np.ndarray:
    if encoding == target:
        return pixels
    rgb = np.ascontiguousarray(_to_rgb(pixels, encoding))
    return rgb_to_mono8(rgb) if target == "mono8" else rgb


def resize(pixels: np.ndarray, size: int) -> np.ndarray:
    """Square ``size``×``size``: block mean for integer down-scaling, nearest neighbour otherwise."""
    h, w = pixels.shape[:2]
    if (h, w) == (size, size):
        return pixels
    if h != w:
        raise ImageFormatError(f"image is {w}x{h}, not square; refusing to distort it to {size}x{size}")
    if h % size == 0:
        k = h // size
        blocks = pixels.reshape(size, k, size, k, *pixels.shape[2:]).astype(np.float32)
        return np.round(blocks.mean(axis=(1, 3))).astype(np.uint8)
    idx = (np.arange(size) * h // size).astype(np.int64)
    return pixels[idx][:, idx]


def convert_image(height: int, width: int, encoding: str, step: int, data, *, size: int, target: str) -> np.ndarray:
    """Decode and convert to ``size``×``size`` ``target`` ("mono8" → (H, W), "rgb8" → (H, W, 3))."""
    if target not in ("mono8", "rgb8"):
        raise ImageFormatError(f"target encoding must be mono8 or rgb8, got {target!r}")
    pixels = decode_image(height, width, encoding, step, data)
    return np.ascontiguousarray(resize(_to_encoding(pixels, encoding, target), size))
