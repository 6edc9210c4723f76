"""image_transport's compressed transport: camera images as JPEG or PNG in a
sensor_msgs/CompressedImage, a JPEG at quality 95 about a twentieth of the raw frame (18-23x
smaller, bench/results/compressed_images.md). Plain Python, no ROS:
the camera driver decodes a recorded one, the recorder encodes what it records.

The ``format`` field follows compressed_image_transport: "<the image's encoding>; <jpeg|png>
compressed <what the file holds>", for example "rgb8; jpeg compressed bgr8" (JPEG and PNG hold
colour as BGR). Older recorders wrote plain "jpeg"; the decoder reads the pixels from the data
itself, which says what it holds.
"""
from __future__ import annotations

import cv2
import numpy as np

from .camera_sources import decode_image_bytes, encoding_of

COMPRESSIONS = ("jpeg", "png")


def decode_compressed_image(format: str, data: bytes) -> tuple[np.ndarray, str]:
    """A CompressedImage's pixels and their encoding (bgr8, mono8 or mono16); ValueError with
    the reason for data that is empty, truncated or not a picture. A depth camera's
    compressedDepth transport is refused: its PNG carries a depth quantisation header."""
    if "compresseddepth" in format.lower().replace(" ", ""):
        raise ValueError(f"format '{format}' is image_transport's compressedDepth (a depth image), "
                         f"not a colour camera's compressed image")
    image = decode_image_bytes(data, "compressed image")
    return image, encoding_of(image)


def encode_compressed_image(image: np.ndarray, encoding: str, compression: str = "jpeg",
                            jpeg_quality: int = 95) -> tuple[str, bytes]:
    """The CompressedImage ``format`` and ``data`` of an image in ``encoding`` (rgb8, bgr8,
    mono8; mono16 / 16UC1 as PNG only), as compressed_image_transport writes them."""
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression '{compression}' is not one of {', '.join(COMPRESSIONS)}")
    if not 1 <= jpeg_quality <= 100:
        raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
    if encoding in ("rgb8", "bgr8"):
        pixels, held = (image[:, :, ::-1] if encoding == "rgb8" else image), "bgr8"
    elif encoding == "mono8" or (encoding in ("mono16", "16UC1") and compression == "png"):
        pixels, held = image, encoding
    else:
        raise ValueError(f"a {encoding} image cannot be {compression} compressed")
    # PNG at zlib level 1: lossless and the fastest (bench/results/compressed_images.md)
    params = ([cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if compression == "jpeg"
              else [cv2.IMWRITE_PNG_COMPRESSION, 1])
    ok, data = cv2.imencode(".jpg" if compression == "jpeg" else ".png", np.ascontiguousarray(pixels), params)
    if not ok:
        raise ValueError(f"OpenCV could not {compression} compress a {image.shape} {image.dtype} image")
    return f"{encoding}; {compression} compressed {held}", data.tobytes()
