"""Conversion between sensor_msgs/Image and numpy arrays.

Supports rgb8, bgr8, mono8, mono16, 16UC1 and 32FC1 (depth in metres) and rejects everything else by name. Every
field of an incoming message is checked before its data is touched, so a malformed image
gives an ImageConversionError that says what is wrong, never a reshape traceback and never
a silently wrong picture. The pixel limit is checked before any allocation, so a message
claiming huge dimensions costs nothing.
"""
from __future__ import annotations

import sys
from array import array as pyarray
from dataclasses import dataclass

import numpy as np


class ImageConversionError(ValueError):
    """A sensor_msgs/Image that cannot be converted; the message says why."""


@dataclass(frozen=True)
class EncodingInfo:
    channels: int
    dtype: np.dtype


ENCODINGS: dict[str, EncodingInfo] = {
    "rgb8": EncodingInfo(3, np.dtype(np.uint8)),
    "bgr8": EncodingInfo(3, np.dtype(np.uint8)),
    "mono8": EncodingInfo(1, np.dtype(np.uint8)),
    "mono16": EncodingInfo(1, np.dtype(np.uint16)),
    "16UC1": EncodingInfo(1, np.dtype(np.uint16)),
    "32FC1": EncodingInfo(1, np.dtype(np.float32)),
}

# 64 megapixels: far above any camera of the cell, far below what would exhaust memory.
DEFAULT_MAX_PIXELS = 64 * 1024 * 1024

_HOST_IS_BIG_ENDIAN = sys.byteorder == "big"


def encoding_info(encoding: str) -> EncodingInfo:
    try:
        return ENCODINGS[encoding]
    except (KeyError, TypeError):
        raise ImageConversionError(
            f"unsupported image encoding {encoding!r}; supported: {', '.join(ENCODINGS)}") from None


def image_msg_to_array(msg, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Return the pixels of a sensor_msgs/Image as a new (H, W) or (H, W, 3) array.

    The array has the message's own channel order (rgb8 stays RGB, bgr8 stays BGR); use
    ``to_rgb`` or ``to_bgr`` to normalise colour images.
    """
    info = encoding_info(msg.encoding)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise ImageConversionError(f"image has no pixels: width={width}, height={height}")
    if height * width > max_pixels:
        raise ImageConversionError(
            f"image of {width}x{height} = {width * height} pixels exceeds the limit of {max_pixels} pixels")
    if msg.is_bigendian not in (0, 1, False, True):
        raise ImageConversionError(f"is_bigendian must be 0 or 1, got {msg.is_bigendian!r}")
    row_bytes = width * info.channels * info.dtype.itemsize
    if step < row_bytes:
        raise ImageConversionError(
            f"step {step} is smaller than one row of {width} {msg.encoding} pixels ({row_bytes} bytes)")
    if step % info.dtype.itemsize:
        raise ImageConversionError(
            f"step {step} is not a multiple of the {info.dtype.itemsize}-byte {msg.encoding} sample size")
    expected = step * height
    data = msg.data
    size = len(data)
    if size != expected:
        raise ImageConversionError(
            f"data holds {size} bytes but step x height = {step} x {height} = {expected} bytes "
            f"({'truncated' if size < expected else 'too long'})")
    buffer = np.frombuffer(data, dtype=np.uint8)
    rows = buffer.reshape(height, step)[:, :row_bytes]
    dtype = info.dtype
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">" if msg.is_bigendian else "<")
    pixels = rows.view(dtype) if rows.flags.c_contiguous else np.ascontiguousarray(rows).view(dtype)
    shape = (height, width) if info.channels == 1 else (height, width, info.channels)
    return pixels.reshape(shape).astype(info.dtype, copy=True)


def array_to_image_msg(array: np.ndarray, encoding: str, header=None):
    """Build a sensor_msgs/Image from an array whose shape and dtype match ``encoding``."""
    from sensor_msgs.msg import Image

    info = encoding_info(encoding)
    array = np.asarray(array)
    expected_ndim = 2 if info.channels == 1 else 3
    if array.ndim != expected_ndim or (info.channels > 1 and array.shape[2] != info.channels):
        raise ImageConversionError(
            f"array of shape {array.shape} does not fit {encoding} ({info.channels} channel(s))")
    if array.dtype != info.dtype:
        raise ImageConversionError(f"array of dtype {array.dtype} does not fit {encoding} ({info.dtype})")
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise ImageConversionError(f"array of shape {array.shape} has no pixels")
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(array.shape[0]), int(array.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = int(_HOST_IS_BIG_ENDIAN and info.dtype.itemsize > 1)
    msg.step = msg.width * info.channels * info.dtype.itemsize
    # An array.array is taken as is; bytes would be checked element by element in Python.
    msg.data = pyarray("B", np.ascontiguousarray(array).tobytes())
    return msg


def to_rgb(array: np.ndarray, encoding: str) -> np.ndarray:
    """Colour image in RGB order from an rgb8, bgr8 or mono8 array."""
    if encoding == "rgb8":
        return array
    if encoding == "bgr8":
        return np.ascontiguousarray(array[:, :, ::-1])
    if encoding == "mono8":
        return np.repeat(array[:, :, None], 3, axis=2)
    raise ImageConversionError(f"cannot make an RGB image from {encoding!r}; expected rgb8, bgr8 or mono8")


def to_bgr(array: np.ndarray, encoding: str) -> np.ndarray:
    """Colour image in BGR order (OpenCV's) from an rgb8, bgr8 or mono8 array."""
    if encoding == "bgr8":
        return array
    if encoding == "rgb8":
        return np.ascontiguousarray(array[:, :, ::-1])
    return to_rgb(array, encoding)  # mono8: the three channels are equal
