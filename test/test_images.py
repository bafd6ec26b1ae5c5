"""nac_ros/bags/images.py: decoding, the crop/resize rule, colour, compressed images, bad input."""
import array

import cv2
import numpy as np
import pytest

from nac_ros.bags.images import (
    IMAGE_FITS,
    MAX_IMAGE_PIXELS,
    ImageFormatError,
    compressed_kind_and_size,
    convert_compressed,
    convert_image,
    decode_image,
    encode_compressed,
)
from sim.observation import rgb_to_mono8

RNG = np.random.default_rng(0)


def test_decode_respects_row_padding():
    data = bytes([1, 2, 0, 0, 3, 4, 0, 0])  # 2x2 mono8, step 4 (2 bytes padding per row)
    assert decode_image(2, 2, "mono8", 4, data).tolist() == [[1, 2], [3, 4]]


def test_rclpy_style_array_data_is_read_without_copy_errors():
    img = RNG.integers(0, 256, (6, 6), dtype=np.uint8)
    out = convert_image(6, 6, "mono8", 6, array.array("B", img.tobytes()), size=6, target="mono8")
    assert np.array_equal(out, img)


def test_bgr_to_mono_matches_sim_camera():
    rgb = RNG.integers(0, 256, (84, 84, 3), dtype=np.uint8)
    for encoding, data in (("bgr8", rgb[..., ::-1]), ("rgb8", rgb),
                           ("bgra8", np.dstack([rgb[..., ::-1], np.full((84, 84), 7, np.uint8)])),
                           ("rgba8", np.dstack([rgb, np.full((84, 84), 7, np.uint8)]))):
        step = 84 * data.shape[2]
        out = convert_image(84, 84, encoding, step, np.ascontiguousarray(data).tobytes(), size=84, target="mono8")
        assert np.array_equal(out, rgb_to_mono8(rgb)), encoding


def test_integer_downscale_is_block_mean():
    img = np.arange(16, dtype=np.uint8).reshape(4, 4)
    out = convert_image(4, 4, "mono8", 4, img.tobytes(), size=2, target="mono8")
    assert out.tolist() == [[3, 5], [11, 13]]  # means 2.5, 4.5, 10.5, 12.5, rounded half up (cv2.INTER_AREA)


def test_area_resize_of_a_non_integer_ratio_averages():
    """A 640x480 frame half black, half white (left/right) stays half and half at 84x84, with one
    grey column of mixed pixels at the seam: area interpolation, not nearest neighbour."""
    img = np.zeros((480, 640), np.uint8)
    img[:, 320:] = 255
    out = convert_image(480, 640, "mono8", 640, img.tobytes(), size=84, target="mono8", fit="stretch")
    cols = out[0]
    assert (cols[:41] == 0).all() and (cols[43:] == 255).all() and 0 < cols[41:43].max()


@pytest.mark.parametrize("fit", IMAGE_FITS)
def test_fit_rules_on_a_4_3_frame(fit):
    """A 640x480 frame with a white border 80 px wide on the left and right: center_crop drops the
    border, stretch keeps it (squeezed), pad keeps it and adds black bars above and below."""
    img = np.full((480, 640), 128, np.uint8)
    img[:, :80] = img[:, 560:] = 255
    out = convert_image(480, 640, "mono8", 640, img.tobytes(), size=84, target="mono8", fit=fit)
    assert out.shape == (84, 84)
    if fit == "center_crop":
        assert (out == 128).all()
    elif fit == "stretch":
        assert (out[:, 0] == 255).all() and (out[:, 42] == 128).all() and (out[0] == out[-1]).all()
    else:  # pad: 640x640 with 80 black rows above and below -> 10.5 rows of 84
        assert (out[:10] == 0).all() and (out[-10:] == 0).all() and (out[42, 0] == 255) and out[42, 42] == 128


def test_square_images_are_the_same_under_every_fit():
    img = RNG.integers(0, 256, (168, 168, 3), dtype=np.uint8)
    outs = [convert_image(168, 168, "rgb8", 504, img.tobytes(), size=84, target="mono8", fit=f) for f in IMAGE_FITS]
    assert all(np.array_equal(outs[0], o) for o in outs[1:])


def test_colour_is_converted_after_resizing_the_same_way_for_every_encoding():
    """rgb8 and bgr8 of one 640x480 scene give identical 84x84 frames (the channel swap is exact)."""
    rgb = RNG.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    a = convert_image(480, 640, "rgb8", 640 * 3, rgb.tobytes(), size=84, target="mono8")
    b = convert_image(480, 640, "bgr8", 640 * 3, rgb[..., ::-1].copy().tobytes(), size=84, target="mono8")
    assert np.array_equal(a, b)
    c = convert_image(480, 640, "rgb8", 640 * 3, rgb.tobytes(), size=84, target="rgb8")
    assert c.shape == (84, 84, 3) and np.array_equal(rgb_to_mono8(c), a)


def test_compressed_png_equals_raw_and_jpeg_is_close():
    yy, xx = np.mgrid[0:480, 0:640]
    rgb = np.dstack([(xx * 255 // 639), (yy * 255 // 479), ((xx + yy) % 256)]).astype(np.uint8)  # smooth, like a scene
    raw = convert_image(480, 640, "rgb8", 640 * 3, rgb.tobytes(), size=84, target="mono8")
    png = encode_compressed(rgb, "png")
    jpeg = encode_compressed(rgb, "jpeg", quality=90)
    assert compressed_kind_and_size(png) == ("png", 640, 480) and compressed_kind_and_size(jpeg) == ("jpeg", 640, 480)
    assert np.array_equal(convert_compressed(png, size=84, target="mono8"), raw)
    err = np.abs(convert_compressed(jpeg, size=84, target="mono8").astype(int) - raw)
    assert err.mean() < 1.0 and err.max() <= 8
    grey = rgb_to_mono8(rgb)  # a grey JPEG decodes as grey
    out = convert_compressed(encode_compressed(grey, "png"), size=84, target="mono8")
    assert np.array_equal(out, convert_image(480, 640, "mono8", 640, grey.tobytes(), size=84, target="mono8"))


def test_png_with_alpha_and_16_bit_png_decode():
    rgba = RNG.integers(0, 256, (32, 48, 4), dtype=np.uint8)
    ok, png = cv2.imencode(".png", rgba)  # OpenCV writes BGRA
    out = convert_compressed(png.tobytes(), size=32, target="rgb8")
    expected = convert_image(32, 48, "bgra8", 48 * 4, rgba.tobytes(), size=32, target="rgb8")
    assert np.array_equal(out, expected)
    deep = (np.arange(32 * 32, dtype=np.uint16) * 60).reshape(32, 32)
    ok, png16 = cv2.imencode(".png", deep)
    assert convert_compressed(png16.tobytes(), size=32, target="mono8").dtype == np.uint8


@pytest.mark.parametrize(
    "args,match",
    [
        ((2, 2, "yuv422", 4, b"\0" * 8), "unsupported image encoding"),
        ((2, 2, "mono8", 2, b"\0" * 3), "expected 4"),
        ((2, 2, "rgb8", 4, b"\0" * 8), "shorter than a row"),
        ((0, 4, "mono8", 4, b""), "no pixels"),
        ((3000, 3000, "mono8", 3000, b""), f"more than {MAX_IMAGE_PIXELS} pixels"),
    ],
)
def test_bad_images(args, match):
    with pytest.raises(ImageFormatError, match=match):
        convert_image(*args, size=84, target="mono8")


def test_bad_fit_and_target_are_refused():
    img = bytes(16)
    with pytest.raises(ImageFormatError, match="image_fit must be one of center_crop, stretch, pad"):
        convert_image(4, 4, "mono8", 4, img, size=2, target="mono8", fit="zoom")
    with pytest.raises(ImageFormatError, match="target encoding"):
        convert_image(4, 4, "mono8", 4, img, size=2, target="bgr8")


def _png_header(width, height):
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


@pytest.mark.parametrize("data,match", [
    (b"GIF89a....", "neither JPEG nor PNG"),
    (b"", "neither JPEG nor PNG"),
    (_png_header(100000, 100000), "not 1..8294400 pixels"),  # a decompression bomb: refused before decoding
    (_png_header(64, 64) + b"\0" * 20, "cannot be decoded"),
    (b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + b"\0" * 40, "JPEG without a readable frame header"),
])
def test_bad_compressed_images(data, match):
    with pytest.raises(ImageFormatError, match=match):
        convert_compressed(data, size=84, target="mono8")


def test_jpeg_header_size_is_read_without_decoding():
    jpeg = encode_compressed(RNG.integers(0, 256, (37, 53, 3), dtype=np.uint8), "jpeg")
    assert compressed_kind_and_size(jpeg) == ("jpeg", 53, 37)
    bomb = bytearray(jpeg)
    sof = bomb.index(b"\xff\xc0")
    bomb[sof + 5:sof + 9] = (60000).to_bytes(2, "big") * 2
    with pytest.raises(ImageFormatError, match="60000x60000"):
        convert_compressed(bytes(bomb), size=84, target="mono8")
