"""rosbag2 bags (format version 9, sqlite3 or mcap) through the pure-Python rosbags library.

Messages are written and read as serialized CDR bytes, so recording and replaying is
bit-exact. Every connection carries its full message definition and RIHS01 type hash, so
`ros2 bag info` and `ros2 bag play` on a Jazzy machine can read the bags. The type store
knows the Jazzy standard messages and quickseg_msgs (read from its installed .msg files).
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional, Sequence

from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}


class BagError(RuntimeError):
    pass


def interface_share_dirs() -> list[Path]:
    """Where installed interface packages keep their .msg files (the ament prefixes)."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    try:
        from ament_index_python.packages import get_package_share_directory

        prefixes.append(str(Path(get_package_share_directory("quickseg_msgs")).parents[1]))
    except Exception:  # quickseg_msgs not installed: the standard types still work
        pass
    return [Path(p) / "share" for p in dict.fromkeys(prefixes)]


@functools.lru_cache(maxsize=1)
def typestore():
    """Jazzy's standard types plus quickseg_msgs."""
    store = get_typestore(Stores.ROS2_JAZZY)
    for share in interface_share_dirs():
        definitions = sorted((share / "quickseg_msgs" / "msg").glob("*.msg"))
        if definitions:
            types = {}
            for path in definitions:
                types.update(get_types_from_msg(path.read_text(), f"quickseg_msgs/msg/{path.stem}"))
            store.register(types)
            break
    return store


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    timestamp_ns: int
    data: bytes


class BagWriter:
    """Write serialized messages into a new bag; close() (or the context manager) finalises it."""

    def __init__(self, path: str | Path, storage: str = "sqlite3"):
        if storage not in STORAGES:
            raise BagError(f"unknown bag storage {storage!r}; use one of {', '.join(STORAGES)}")
        self.path = Path(path).expanduser()
        if self.path.exists():
            raise BagError(f"bag '{self.path}' already exists; choose a new output path")
        self.storage = storage
        self._writer = Writer(self.path, version=9, storage_plugin=STORAGES[storage])
        try:
            self._writer.open()
        except (WriterError, OSError) as error:
            raise BagError(f"cannot create bag '{self.path}': {error}") from None
        self._connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    def add_topic(self, topic: str, msgtype: str, offered_qos_profiles: Sequence = ()) -> None:
        if topic in self._connections:
            return
        try:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=typestore(), offered_qos_profiles=offered_qos_profiles)
        except KeyError:
            raise BagError(f"no message definition known for {msgtype} (topic {topic})") from None
        self.counts[topic] = 0

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        if topic not in self._connections:
            raise BagError(f"topic {topic} was not added to bag '{self.path}'")
        self._writer.write(self._connections[topic], int(timestamp_ns), data)
        self.counts[topic] += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_reader(path: str | Path) -> Reader:
    path = Path(path).expanduser()
    if not path.exists():
        raise BagError(f"bag '{path}' does not exist")
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, OSError, ValueError) as error:
        raise BagError(f"cannot open bag '{path}': {error}") from None
    return reader


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """topic -> (message type, message count)."""
    reader = open_reader(path)
    try:
        return {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    finally:
        reader.close()


def read_messages(path: str | Path, topics: Optional[Sequence[str]] = None) -> Iterator[BagMessage]:
    """Messages in timestamp order, optionally only of ``topics`` (each must be in the bag)."""
    reader = open_reader(path)
    try:
        connections = reader.connections
        if topics:
            missing = sorted(set(topics) - {c.topic for c in connections})
            if missing:
                raise BagError(f"bag '{path}' has no topic {', '.join(missing)}; it has "
                               f"{', '.join(sorted({c.topic for c in connections})) or 'none'}")
            connections = [c for c in connections if c.topic in topics]
        for connection, timestamp, data in reader.messages(connections=connections):
            yield BagMessage(connection.topic, connection.msgtype, int(timestamp), bytes(data))
    finally:
        reader.close()
