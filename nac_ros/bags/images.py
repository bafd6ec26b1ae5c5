"""Camera images → the frame a policy sees: decoding, crop/resize rule and colour conversion, in one place.

Shared by policy_node (live images) and the bag reader (recorded images), so training and acting see
the same pixels. Takes ``sensor_msgs/Image`` (mono8, rgb8, bgr8, rgba8, bgra8) and
``sensor_msgs/CompressedImage`` (JPEG or PNG, whatever its ``format`` string says: the bytes are
sniffed), as the fields of either rclpy or rosbags messages (duck-typed; no ROS import here).

The pipeline, the same for every input (OpenCV does the decoding and the resizing):

1. decode to (H, W) grey or (H, W, C) colour — JPEG/PNG through ``cv2.imdecode`` (16-bit PNGs are
   scaled to 8 bits);
2. fit the aspect ratio to a square by the ``image_fit`` rule (:data:`IMAGE_FITS`):
   ``center_crop`` (the default) keeps the central H×H (or W×W) square; ``stretch`` keeps everything
   and distorts; ``pad`` adds black bars to a square. Square images are the same under all three;
3. resize to ``size``×``size`` with area interpolation (``cv2.INTER_AREA``: the mean of the source
   pixels each target pixel covers);
4. convert the colour at the small size: channels to RGB, then grey by the sim camera's own rule
   (``sim.observation.rgb_to_mono8``, BT.601 luma), so an 84×84 rgb8 sim image gives exactly the
   sim's mono8 frame.

Why ``center_crop`` by default: it neither distorts (a policy trained on the square sim camera sees
a round obstacle round) nor shows black bars the sim never renders; a 4:3 camera with the sim
camera's vertical field of view (75°) gives, cropped, the sim camera's view. It drops the outer
eighth of each side of a 640×480 frame.
"""
from __future__ import annotations

import struct

import cv2
import numpy as np

from sim.observation import rgb_to_mono8

CHANNELS = {"mono8": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}
IMAGE_FITS = ("center_crop", "stretch", "pad")
DEFAULT_IMAGE_FIT = "center_crop"
TARGETS = ("mono8", "rgb8")
MAX_IMAGE_PIXELS = 3840 * 2160  # a 4K camera; larger frames are refused before any decoding
MAX_COMPRESSED_BYTES = 64 * 1024 * 1024

# the channel order of each encoding → cv2 conversion to RGB (None: already RGB / grey)
_TO_RGB = {"mono8": None, "rgb8": None, "bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB,
           "bgra8": cv2.COLOR_BGRA2RGB}
_JPEG_MAGIC, _PNG_MAGIC = b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n"


class ImageFormatError(ValueError):
    """An image that cannot be decoded or sensibly converted."""


def check_fit(fit: str) -> str:
    if fit not in IMAGE_FITS:
        raise ImageFormatError(f"image_fit must be one of {', '.join(IMAGE_FITS)}, got {fit!r}")
    return fit


def _buffer(data) -> np.ndarray:
    """The bytes of a message's ``data`` (bytes, numpy array, array.array, list) without a copy where possible."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1) if data.dtype == np.uint8 else np.frombuffer(data.tobytes(), np.uint8)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:  # a list of ints
        return np.frombuffer(bytes(data), dtype=np.uint8)


def decode_image(height: int, width: int, encoding: str, step: int, data) -> np.ndarray:
    """The pixels of a sensor_msgs/Image as (H, W) for mono8 or (H, W, C) for colour encodings."""
    if encoding not in CHANNELS:
        raise ImageFormatError(f"unsupported image encoding {encoding!r}; supported: {sorted(CHANNELS)}")
    channels = CHANNELS[encoding]
    if height <= 0 or width <= 0:
        raise ImageFormatError(f"image has no pixels ({width}x{height})")
    if width * height > MAX_IMAGE_PIXELS:
        raise ImageFormatError(f"image is {width}x{height}: more than {MAX_IMAGE_PIXELS} pixels")
    row = width * channels
    if step < row:
        raise ImageFormatError(f"image step {step} is shorter than a row of {width} {encoding} pixels ({row} bytes)")
    buf = _buffer(data)
    if buf.size < step * height:
        raise ImageFormatError(f"image data has {buf.size} bytes, expected {step * height} ({height} rows of {step})")
    pixels = buf[: step * height].reshape(height, step)[:, :row]
    return pixels.reshape(height, width) if channels == 1 else pixels.reshape(height, width, channels)


def compressed_kind_and_size(data) -> tuple[str, int, int]:
    """("jpeg" | "png", width, height) read from a compressed image's header, without decoding it."""
    buf = bytes(_buffer(data)[:65536])  # JPEG frame headers come before the scan data
    if buf.startswith(_PNG_MAGIC) and len(buf) >= 24 and buf[12:16] == b"IHDR":
        width, height = struct.unpack(">II", buf[16:24])
        return "png", width, height
    if buf.startswith(_JPEG_MAGIC):
        i = 2
        while i + 9 <= len(buf):
            if buf[i] != 0xFF:
                break
            marker = buf[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start-of-frame segment
                height, width = struct.unpack(">HH", buf[i + 5:i + 9])
                return "jpeg", width, height
            if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # markers without a length
                i += 2
                continue
            i += 2 + struct.unpack(">H", buf[i + 2:i + 4])[0]
        raise ImageFormatError("compressed image: a JPEG without a readable frame header")
    raise ImageFormatError("compressed image is neither JPEG nor PNG (unknown signature)")


def decode_compressed(data) -> tuple[np.ndarray, str]:
    """A JPEG/PNG as (pixels, encoding): (H, W) "mono8" for grey files, (H, W, 3) "bgr8" otherwise
    (OpenCV's channel order; an alpha channel is dropped)."""
    buf = _buffer(data)
    if buf.size > MAX_COMPRESSED_BYTES:
        raise ImageFormatError(f"compressed image has {buf.size} bytes, more than {MAX_COMPRESSED_BYTES}")
    kind, width, height = compressed_kind_and_size(buf)
    if width <= 0 or height <= 0 or width * height > MAX_IMAGE_PIXELS:
        raise ImageFormatError(f"compressed {kind} image is {width}x{height}: not 1..{MAX_IMAGE_PIXELS} pixels")
    pixels = cv2.imdecode(buf, cv2.IMREAD_ANYCOLOR)  # 8-bit, grey stays grey
    if pixels is None:
        raise ImageFormatError(f"compressed {kind} image ({width}x{height}) cannot be decoded")
    if pixels.ndim == 3 and pixels.shape[2] == 4:
        pixels = cv2.cvtColor(pixels, cv2.COLOR_BGRA2BGR)
    return pixels, ("mono8" if pixels.ndim == 2 else "bgr8")


def fit_square(pixels: np.ndarray, fit: str) -> np.ndarray:
    """The image made square by ``fit`` (see the module docstring); a square image is returned as is."""
    h, w = pixels.shape[:2]
    if h == w or fit == "stretch":
        return pixels
    if fit == "center_crop":
        side = min(h, w)
        top, left = (h - side) // 2, (w - side) // 2
        return pixels[top:top + side, left:left + side]
    if fit == "pad":
        side = max(h, w)
        if side * side > 4 * MAX_IMAGE_PIXELS:  # a 1x8294400 frame would pad to 69 TB (a cv2.error, not a refusal)
            raise ImageFormatError(f"image is {w}x{h}: padded to a {side}x{side} square, more than "
                                   f"{4 * MAX_IMAGE_PIXELS} pixels")
        top, left = (side - h) // 2, (side - w) // 2
        return cv2.copyMakeBorder(pixels, top, side - h - top, left, side - w - left, cv2.BORDER_CONSTANT, value=0)
    raise ImageFormatError(f"image_fit must be one of {', '.join(IMAGE_FITS)}, got {fit!r}")


def resize(pixels: np.ndarray, size: int) -> np.ndarray:
    """``size``×``size`` by area interpolation (a square input keeps its aspect ratio)."""
    if pixels.shape[:2] == (size, size):
        return pixels
    return cv2.resize(np.ascontiguousarray(pixels), (size, size), interpolation=cv2.INTER_AREA)


def to_target(pixels: np.ndarray, encoding: str, target: str) -> np.ndarray:
    """``pixels`` of ``encoding`` as ``target``: "mono8" → (H, W) sim-camera grey, "rgb8" → (H, W, 3)."""
    if encoding == "mono8":
        return pixels if target == "mono8" else cv2.cvtColor(pixels, cv2.COLOR_GRAY2RGB)
    code = _TO_RGB[encoding]
    rgb = pixels if code is None else cv2.cvtColor(np.ascontiguousarray(pixels), code)
    return rgb_to_mono8(np.ascontiguousarray(rgb)) if target == "mono8" else rgb


def frame_from_pixels(pixels: np.ndarray, encoding: str, *, size: int, target: str = "mono8",
                      fit: str = DEFAULT_IMAGE_FIT) -> np.ndarray:
    """Decoded pixels → the ``size``×``size`` ``target`` frame (fit, area resize, colour; see above)."""
    if target not in TARGETS:
        raise ImageFormatError(f"target encoding must be mono8 or rgb8, got {target!r}")
    square = resize(fit_square(pixels, check_fit(fit)), size)
    return np.ascontiguousarray(to_target(square, encoding, target))


def convert_image(height: int, width: int, encoding: str, step: int, data, *, size: int, target: str,
                  fit: str = DEFAULT_IMAGE_FIT) -> np.ndarray:
    """A sensor_msgs/Image's fields → ``size``×``size`` ``target`` ("mono8" → (H, W), "rgb8" → (H, W, 3))."""
    pixels = decode_image(height, width, encoding, step, data)
    return frame_from_pixels(pixels, encoding, size=size, target=target, fit=fit)


def convert_compressed(data, *, size: int, target: str, fit: str = DEFAULT_IMAGE_FIT) -> np.ndarray:
    """A sensor_msgs/CompressedImage's ``data`` (JPEG/PNG) → ``size``×``size`` ``target``."""
    pixels, encoding = decode_compressed(data)
    return frame_from_pixels(pixels, encoding, size=size, target=target, fit=fit)


def is_compressed(msg) -> bool:
    """Whether a message (rclpy or rosbags) is a sensor_msgs/CompressedImage rather than an Image."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def image_format(msg) -> tuple[int, int, str]:
    """(width, height, encoding or "jpeg"/"png") of an Image or CompressedImage message."""
    if is_compressed(msg):
        kind, width, height = compressed_kind_and_size(msg.data)
        return width, height, kind
    return int(msg.width), int(msg.height), str(msg.encoding)


def convert_message(msg, *, size: int, target: str = "mono8", fit: str = DEFAULT_IMAGE_FIT) -> np.ndarray:
    """An Image or CompressedImage message (rclpy or rosbags) → the ``size``×``size`` ``target`` frame."""
    if is_compressed(msg):
        return convert_compressed(msg.data, size=size, target=target, fit=fit)
    return convert_image(msg.height, msg.width, msg.encoding, msg.step, msg.data, size=size, target=target, fit=fit)


def encode_compressed(rgb_or_grey: np.ndarray, kind: str = "jpeg", quality: int = 90) -> bytes:
    """A frame ((H, W) grey or (H, W, 3) RGB) as JPEG/PNG bytes, as a camera's compressed transport sends."""
    pixels = rgb_or_grey if rgb_or_grey.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(rgb_or_grey), cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if kind == "jpeg" else []
    ok, out = cv2.imencode(".jpg" if kind == "jpeg" else ".png", pixels, params)
    if not ok:
        raise ImageFormatError(f"cannot encode a {pixels.shape} frame as {kind}")
    return out.tobytes()
