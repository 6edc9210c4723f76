"""Frame sources for the camera drivers: a folder of images, a rosbag2 bag, a live OpenCV camera.

Plain Python, no ROS: the driver node asks a source for its next frame and publishes it.
Sources never raise in the middle of a replay for one bad file: they skip it, report it
through ``on_warning`` and go on. They raise SourceError only when nothing can be produced
at all (a missing folder, a folder with no readable image, a bag without the topic).
"""
from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence

import cv2
import numpy as np

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
IMAGE_MSGTYPE = "sensor_msgs/msg/Image"
# image_transport's compressed transport (JPEG or PNG), what a cell's recorder usually keeps
COMPRESSED_MSGTYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_MSGTYPES = (IMAGE_MSGTYPE, COMPRESSED_MSGTYPE)

_log = logging.getLogger(__name__)
WarningCallback = Callable[[str], None]


class SourceError(RuntimeError):
    """A source that cannot produce frames; the message says why and what to change."""


@dataclass
class Frame:
    """One decoded camera frame: ``image`` has the channel order named by ``encoding``."""

    image: np.ndarray
    encoding: str
    origin: str  # file path, bag entry or device: where the frame came from, for logs
    index: int  # position in the source's sequence, 0-based


@dataclass
class RawFrame:
    """One serialized message from a bag, kept as bytes: a sensor_msgs/Image replays
    bit-exact; a CompressedImage (``msgtype``) is decoded by whoever publishes it."""

    data: bytes
    timestamp_ns: int
    origin: str
    index: int
    msgtype: str = IMAGE_MSGTYPE


def _natural_key(path: Path) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", str(path))]


def encoding_of(image: np.ndarray) -> Optional[str]:
    """The sensor_msgs encoding an OpenCV-decoded array corresponds to, None if none."""
    if image.ndim == 2:
        return {np.uint8: "mono8", np.uint16: "mono16"}.get(image.dtype.type)
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return "bgr8"
    return None


def decode_image_file(path: Path) -> np.ndarray:
    """Decode an image file, raising ValueError for unreadable or truncated files."""
    return decode_image_bytes(path.read_bytes(), "file")


def decode_image_bytes(data: bytes, what: str = "image") -> np.ndarray:
    """Decode an encoded image (JPEG, PNG, ...), raising ValueError for undecodable or
    truncated data.

    OpenCV decodes a truncated JPEG into a picture with a grey bottom and only prints a
    warning, so JPEGs must also end with their end-of-image marker.
    """
    data = bytes(data)
    if not data:
        raise ValueError(f"{what} is empty")
    if data[:2] == b"\xff\xd8" and data.rstrip(b"\x00")[-2:] != b"\xff\xd9":
        raise ValueError("JPEG is truncated (no end-of-image marker)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError("not a decodable image")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if encoding_of(image) is None:
        raise ValueError(f"unsupported pixel layout {image.shape} {image.dtype}")
    return image


def list_images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()),
                  key=lambda p: _natural_key(p.relative_to(folder)))


class FolderSource:
    """Images of a folder and its subfolders in natural sort order, once or looping."""

    def __init__(self, folder: str | Path, loop: bool = False, on_warning: WarningCallback = _log.warning):
        self.folder = Path(folder).expanduser()
        if not self.folder.exists():
            raise SourceError(f"image folder '{self.folder}' does not exist")
        if not self.folder.is_dir():
            raise SourceError(f"'{self.folder}' is not a folder")
        self.paths = list_images(self.folder)
        if not self.paths:
            raise SourceError(f"image folder '{self.folder}' holds no images ({', '.join(IMAGE_EXTENSIONS)})")
        self.loop = loop
        self.on_warning = on_warning
        self.skipped: list[str] = []
        self._position = 0
        self._emitted = 0
        self.ended = False

    def __len__(self) -> int:
        return len(self.paths)

    def next_frame(self) -> Optional[Frame]:
        """The next readable image, or None once a non-looping replay has ended (``ended``)."""
        failures_in_a_row = 0
        while True:
            if self._position >= len(self.paths):
                if not self.loop:
                    self.ended = True
                    return None
                self._position = 0
            path = self.paths[self._position]
            self._position += 1
            try:
                image = decode_image_file(path)
            except (OSError, ValueError) as error:
                self.skipped.append(str(path))
                self.on_warning(f"skipping image '{path}': {error}")
                failures_in_a_row += 1
                if failures_in_a_row >= len(self.paths):
                    raise SourceError(f"no image in '{self.folder}' could be read") from None
                continue
            frame = Frame(image, encoding_of(image), str(path), self._emitted)
            self._emitted += 1
            return frame


class BagSource:
    """The image messages of one topic of a rosbag2 bag (sqlite3 or mcap): sensor_msgs/Image,
    or CompressedImage as image_transport records it. ``topic``: the topic, or several to
    take the first the bag has (a camera's raw topic, else its compressed one)."""

    def __init__(self, path: str | Path, topic: str | Sequence[str], loop: bool = False):
        from rosbags.rosbag2 import Reader, ReaderError

        self.path = Path(path).expanduser()
        if not self.path.exists():
            raise SourceError(f"bag '{self.path}' does not exist")
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except (ReaderError, OSError, ValueError) as error:
            from .bag_io import unclosed_bag_hint

            raise SourceError(f"cannot open bag '{self.path}': {error}{unclosed_bag_hint(self.path)}") from None
        wanted = [topic] if isinstance(topic, str) else list(topic)
        present = {c.topic for c in self._reader.connections}
        topic = next((t for t in wanted if t in present), None)
        if topic is None:
            images = sorted({c.topic for c in self._reader.connections if c.msgtype in IMAGE_MSGTYPES})
            self._reader.close()
            raise SourceError(f"bag '{self.path}' has no topic {' or '.join(repr(t) for t in wanted)}; its image "
                              f"topics: {', '.join(images) if images else 'none'}")
        connections = [c for c in self._reader.connections if c.topic == topic]
        if connections[0].msgtype not in IMAGE_MSGTYPES:
            self._reader.close()
            raise SourceError(f"topic '{topic}' in bag '{self.path}' carries {connections[0].msgtype}, "
                              f"not {' or '.join(IMAGE_MSGTYPES)}")
        self.msgtype = connections[0].msgtype
        self.topic = topic
        self.loop = loop
        self._connections = connections
        self._messages: Optional[Iterator] = None
        self._emitted = 0
        self.ended = False
        self.message_count = sum(c.msgcount for c in connections)

    def next_frame(self) -> Optional[RawFrame]:
        for _ in range(2):
            if self._messages is None:
                self._messages = self._reader.messages(connections=self._connections)
            try:
                _, timestamp, data = next(self._messages)
            except StopIteration:
                self._messages = None
                if not self.loop or self.message_count == 0:
                    self.ended = True
                    return None
                continue
            frame = RawFrame(bytes(data), int(timestamp), f"{self.path}:{self.topic}", self._emitted, self.msgtype)
            self._emitted += 1
            return frame
        self.ended = True
        return None

    def close(self) -> None:
        self._reader.close()


_STREAM_URL = re.compile(r"^(rtsp|rtsps|http|https|rtmp)://", re.IGNORECASE)
_VIDEO_DEVICE = re.compile(r"^/dev/video\d+$")


def parse_camera_uri(uri: str) -> int | str:
    """Check a live-camera URI: a device index, /dev/videoN, a stream URL or a video file."""
    uri = uri.strip()
    if uri.isdigit():
        return int(uri)
    if _VIDEO_DEVICE.match(uri) or _STREAM_URL.match(uri):
        return uri
    if Path(uri).expanduser().is_file():
        return str(Path(uri).expanduser())
    raise SourceError(f"camera '{uri}' is neither a device index, /dev/videoN, an rtsp/http URL nor a video file")


@dataclass
class OpenCVSource:
    """A live camera through OpenCV (V4L2 device, RTSP/HTTP stream such as a FOSCAM LAN
    camera, or a video file), reopened after a failure."""

    uri: str
    width: int = 0
    height: int = 0
    reconnect_s: float = 2.0
    loop: bool = False  # for video files: start again at the end
    on_warning: WarningCallback = _log.warning
    _capture: Optional[cv2.VideoCapture] = field(default=None, init=False, repr=False)
    _emitted: int = field(default=0, init=False)
    ended: bool = field(default=False, init=False)

    def __post_init__(self):
        self._target = parse_camera_uri(self.uri)
        self._is_file = isinstance(self._target, str) and Path(self._target).is_file()
        self._open()
        if self._capture is None:
            raise SourceError(f"cannot open camera '{self.uri}'")

    def _open(self) -> None:
        capture = cv2.VideoCapture(self._target)
        if not capture.isOpened():
            capture.release()
            self._capture = None
            return
        if self.width and self.height:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        self._capture = capture

    def next_frame(self) -> Optional[Frame]:
        if self.ended:
            return None
        if self._capture is None:
            time.sleep(self.reconnect_s)
            self._open()
            if self._capture is None:
                self.on_warning(f"camera '{self.uri}' is still unavailable; retrying in {self.reconnect_s} s")
                return None
        ok, image = self._capture.read()
        if not ok or image is None:
            if self._is_file:
                if self.loop and self._emitted:
                    self._capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    return self.next_frame()
                self.ended = True
                return None
            self.on_warning(f"camera '{self.uri}' returned no frame; reopening")
            self._capture.release()
            self._capture = None
            return None
        encoding = encoding_of(image)
        if encoding is None:
            self.on_warning(f"camera '{self.uri}' gave an unsupported frame {image.shape} {image.dtype}")
            return None
        frame = Frame(image, encoding, str(self.uri), self._emitted)
        self._emitted += 1
        return frame

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None
