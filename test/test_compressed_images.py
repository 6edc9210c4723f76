"""image_transport's compressed images without ROS: what the driver decodes from a bag and
the recorder encodes into one."""
import cv2
import numpy as np
import pytest

from conftest import numbered_image
from quickseg_ros.compressed_images import decode_compressed_image, encode_compressed_image


def test_compressed_images_decode_to_their_pixels_and_bad_ones_are_refused_by_name():
    colour = numbered_image(7)
    grey = numbered_image(3)[:, :, 0].copy()
    image, encoding = decode_compressed_image("bgr8; png compressed bgr8", cv2.imencode(".png", colour)[1].tobytes())
    assert encoding == "bgr8"
    np.testing.assert_array_equal(image, colour)
    image, encoding = decode_compressed_image("mono8; png compressed mono8", cv2.imencode(".png", grey)[1].tobytes())
    assert encoding == "mono8"
    np.testing.assert_array_equal(image, grey)
    jpeg = cv2.imencode(".jpg", colour, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    image, encoding = decode_compressed_image("jpeg", jpeg)  # the format string of older image_transport
    assert encoding == "bgr8" and image.shape == colour.shape
    assert np.abs(image.astype(int) - colour).mean() < 3  # lossy, but the same picture
    with pytest.raises(ValueError, match="JPEG is truncated"):
        decode_compressed_image("rgb8; jpeg compressed bgr8", jpeg[: len(jpeg) // 2])
    with pytest.raises(ValueError, match="not a decodable image"):
        decode_compressed_image("rgb8; jpeg compressed bgr8", b"not a picture at all")
    with pytest.raises(ValueError, match="compressed image is empty"):
        decode_compressed_image("rgb8; jpeg compressed bgr8", b"")
    depth = cv2.imencode(".png", np.full((4, 4), 1000, np.uint16))[1].tobytes()
    with pytest.raises(ValueError, match="compressedDepth \\(a depth image\\)"):
        decode_compressed_image("16UC1; compressedDepth png", depth)


def test_encoded_images_carry_image_transports_format_and_decode_to_the_same_pixels():
    bgr = numbered_image(4)
    rgb = bgr[:, :, ::-1].copy()
    grey = bgr[:, :, 0].copy()
    deep = (np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) * 13)
    for image, encoding, expected_format, decoded in (
            (rgb, "rgb8", "rgb8; png compressed bgr8", bgr), (bgr, "bgr8", "bgr8; png compressed bgr8", bgr),
            (grey, "mono8", "mono8; png compressed mono8", grey),
            (deep, "mono16", "mono16; png compressed mono16", deep)):
        format, data = encode_compressed_image(image, encoding, "png")
        assert format == expected_format
        pixels, _ = decode_compressed_image(format, data)
        np.testing.assert_array_equal(pixels, decoded)  # PNG: lossless, colour held as BGR
    format, data = encode_compressed_image(rgb, "rgb8", "jpeg", jpeg_quality=90)
    assert format == "rgb8; jpeg compressed bgr8" and data[:2] == b"\xff\xd8"
    pixels, encoding = decode_compressed_image(format, data)
    assert encoding == "bgr8" and np.abs(pixels.astype(int) - bgr).mean() < 3
    assert len(encode_compressed_image(rgb, "rgb8", "jpeg", jpeg_quality=20)[1]) < len(data)
    with pytest.raises(ValueError, match="a mono16 image cannot be jpeg compressed"):
        encode_compressed_image(deep, "mono16", "jpeg")
    with pytest.raises(ValueError, match="compression 'webp' is not one of jpeg, png"):
        encode_compressed_image(rgb, "rgb8", "webp")
    with pytest.raises(ValueError, match="jpeg_quality must be in 1..100, got 0"):
        encode_compressed_image(rgb, "rgb8", "jpeg", jpeg_quality=0)
