"""sensor_msgs/Image <-> numpy: every supported encoding round-trips, every malformed message
is refused with its own message."""
import numpy as np
import pytest
from sensor_msgs.msg import Image

from quickseg_ros.image_conversion import (ENCODINGS, ImageConversionError, array_to_image_msg,
                                           image_msg_to_array, to_bgr, to_rgb)

rng = np.random.default_rng(0)


def sample(encoding, height=5, width=7):
    info = ENCODINGS[encoding]
    shape = (height, width) if info.channels == 1 else (height, width, info.channels)
    high = 256 if info.dtype == np.uint8 else 65536
    return rng.integers(0, high, shape).astype(info.dtype)


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
def test_round_trip_every_encoding(encoding):
    array = sample(encoding)
    msg = array_to_image_msg(array, encoding)
    assert (msg.encoding, msg.width, msg.height) == (encoding, 7, 5)
    assert msg.step == 7 * array.itemsize * (1 if array.ndim == 2 else 3)
    back = image_msg_to_array(msg)
    assert back.dtype == array.dtype and back.shape == array.shape
    np.testing.assert_array_equal(back, array)


def raw_msg(encoding, height, width, step, data, big_endian=0):
    msg = Image()
    msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian = encoding, height, width, step, big_endian
    msg.data = bytes(data)
    return msg


def test_padded_rows_are_cropped():
    array = sample("rgb8", 3, 4)
    padded = np.zeros((3, 16), np.uint8)  # 12 bytes of pixels + 4 of padding per row
    padded[:, :12] = array.reshape(3, 12)
    padded[:, 12:] = 99
    back = image_msg_to_array(raw_msg("rgb8", 3, 4, 16, padded.tobytes()))
    np.testing.assert_array_equal(back, array)


@pytest.mark.parametrize("encoding", ["mono16", "16UC1"])
def test_big_endian_16_bit_is_byte_swapped(encoding):
    array = np.array([[1, 258], [65535, 4096]], np.uint16)
    back = image_msg_to_array(raw_msg(encoding, 2, 2, 4, array.astype(">u2").tobytes(), big_endian=1))
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, array)


@pytest.mark.parametrize("msg, message", [
    (raw_msg("rgba8", 2, 2, 8, bytes(16)), "unsupported image encoding 'rgba8'"),
    (raw_msg("", 2, 2, 6, bytes(12)), "unsupported image encoding ''"),
    (raw_msg("64FC1", 2, 2, 16, bytes(32)), "unsupported image encoding '64FC1'"),
    (raw_msg("mono8", 0, 4, 4, b""), "image has no pixels"),
    (raw_msg("mono8", 3, 0, 0, b""), "image has no pixels"),
    (raw_msg("rgb8", 2, 4, 11, bytes(22)), "step 11 is smaller than one row"),
    (raw_msg("mono16", 2, 2, 5, bytes(10)), "not a multiple of the 2-byte"),
    (raw_msg("rgb8", 4, 4, 12, bytes(47)), "truncated"),
    (raw_msg("mono8", 4, 4, 4, bytes(17)), "too long"),
    (raw_msg("mono8", 4, 4, 4, b""), "data holds 0 bytes"),
    (raw_msg("mono8", 2, 2, 2, bytes(4), big_endian=7), "is_bigendian must be 0 or 1"),
])
def test_malformed_messages_are_refused_with_a_clear_reason(msg, message):
    with pytest.raises(ImageConversionError, match=message.replace("(", r"\(")):
        image_msg_to_array(msg)


def test_pixel_limit_is_checked_before_looking_at_data():
    # 100000 x 100000 claimed with 12 bytes of data: refused by the limit, not by a failed allocation.
    msg = raw_msg("rgb8", 100000, 100000, 300000, bytes(12))
    with pytest.raises(ImageConversionError, match="exceeds the limit"):
        image_msg_to_array(msg, max_pixels=10_000_000)


@pytest.mark.parametrize("array, encoding, message", [
    (np.zeros((4, 4), np.uint8), "rgb8", "does not fit rgb8"),
    (np.zeros((4, 4, 3), np.uint16), "rgb8", "dtype uint16 does not fit rgb8"),
    (np.zeros((4, 4), np.uint8), "mono16", "dtype uint8 does not fit mono16"),
    (np.zeros((0, 4), np.uint8), "mono8", "has no pixels"),
    (np.zeros((4, 4), np.uint8), "yuv422", "unsupported image encoding"),
])
def test_arrays_that_do_not_fit_the_encoding_are_refused(array, encoding, message):
    with pytest.raises(ImageConversionError, match=message):
        array_to_image_msg(array, encoding)


def test_colour_order_helpers():
    bgr = sample("bgr8")
    rgb = to_rgb(bgr, "bgr8")
    np.testing.assert_array_equal(rgb, bgr[:, :, ::-1])
    np.testing.assert_array_equal(to_bgr(rgb, "rgb8"), bgr)
    mono = sample("mono8")
    assert to_rgb(mono, "mono8").shape == mono.shape + (3,)
    with pytest.raises(ImageConversionError, match="cannot make an RGB image from 'mono16'"):
        to_rgb(sample("mono16"), "mono16")
