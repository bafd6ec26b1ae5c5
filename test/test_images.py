import numpy as np
import pytest

from nac_ros.bags.images import ImageFormatError, convert_image, decode_image
from sim.observation import rgb_to_mono8


def test_decode_respects_row_padding():
    data = bytes([1, 2, 0, 0, 3, 4, 0, 0])  # 2x2 mono8, step 4 (2 bytes padding per row)
    assert decode_image(2, 2, "mono8", 4, data).tolist() == [[1, 2], [3, 4]]


def test_bgr_to_mono_matches_sim_camera():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)
    bgr = rgb[..., ::-1].copy()
    out = convert_image(84, 84, "bgr8", 84 * 3, bgr.tobytes(), size=84, target="mono8")
    assert np.array_equal(out, rgb_to_mono8(rgb))


def test_integer_downscale_is_block_mean():
    img = np.arange(16, dtype=np.uint8).reshape(4, 4)
    out = convert_image(4, 4, "mono8", 4, img.tobytes(), size=2, target="mono8")
    assert out.tolist() == [[2, 4], [10, 12]]  # means 2.5→2 (banker's rounding), 4.5→4, 10.5→10, 12.5→12


@pytest.mark.parametrize(
    "args,match",
    [
        ((2, 2, "yuv422", 4, b"\0" * 8), "unsupported image encoding"),
        ((2, 2, "mono8", 2, b"\0" * 3), "expected 4"),
        ((2, 2, "rgb8", 4, b"\0" * 8), "shorter than a row"),
        ((2, 4, "mono8", 4, b"\0" * 8), "not square"),
    ],
)
def test_bad_images(args, match):
    with pytest.raises(ImageFormatError, match=match):
        convert_image(*args, size=84, target="mono8")
