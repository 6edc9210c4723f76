"""rosbag2 bags (format version 9, sqlite3 or mcap) through the pure-Python rosbags library.

Messages are written and read as serialized CDR bytes, so recording and replaying is
bit-exact. Every connection carries its full message definition and RIHS01 type hash, so
`ros2 bag info` and `ros2 bag play` on a Jazzy machine can read the bags. The type store
knows the Jazzy standard messages and quickseg_msgs (read from its installed .msg files).
"""
from __future__ import annotations

import contextlib
import functools
import os
import shutil
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator, Optional, Sequence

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
    """Write serialized messages into a new bag; close() (or the context manager) finalises it.

    A failed write (a full disk) raises BagError and leaves the bag holding what ``counts``
    says. On sqlite3 the writer goes on once there is room again; SQLite may roll back the
    transaction a failed write was in, and the messages written since the last ``flush`` that
    went with it are taken off ``counts`` and added to ``lost``. On mcap a failed write may
    tear the file's end, so the bag stops there: the chunks before it stay for recover_bag
    (``counts`` then a floor of what it finds)."""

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
        self.lost: dict[str, int] = {}  # written, then rolled back by SQLite with a failed write
        self._unflushed: dict[str, int] = {}  # per topic, written since the last commit
        self._stopped = ""  # why an mcap bag takes no more messages

    def add_topic(self, topic: str, msgtype: str, offered_qos_profiles: Sequence = ()) -> None:
        if topic in self._connections:
            return
        try:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=typestore(), offered_qos_profiles=offered_qos_profiles)
        except KeyError:
            raise BagError(f"no message definition known for {msgtype} (topic {topic})") from None
        self.counts[topic] = 0
        if self.storage == "sqlite3":
            self.flush()  # the topic's row never goes with a rolled-back transaction: its messages need it

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        if topic not in self._connections:
            raise BagError(f"topic {topic} was not added to bag '{self.path}'")
        if self._stopped:
            raise BagError(self._stopped)
        try:
            self._writer.write(self._connections[topic], int(timestamp_ns), data)
        except sqlite3.Error as error:
            raise BagError(f"cannot write to bag '{self.path}': {error}{self._count_rollback()}") from None
        except OSError as error:  # mcap: a chunk that reached the file part way
            raise BagError(self._stop(error)) from None
        self.counts[topic] += 1
        self._unflushed[topic] = self._unflushed.get(topic, 0) + 1

    def _count_rollback(self) -> str:
        """After a failed SQLite statement: if SQLite rolled back the open transaction, take the
        messages it held off the counts (rosbags' too: they go into metadata.yaml); what to add
        to the error."""
        if self._writer.storage.conn.in_transaction or not self._unflushed:
            return ""
        for topic, count in self._unflushed.items():
            self._count_lost(topic, count)
        lost, self._unflushed = sum(self._unflushed.values()), {}
        return f"; SQLite rolled back the {lost} messages written since the last flush"

    def flush(self) -> None:
        """Put what has been written on disk, so that a writer killed later keeps it
        (``recover_bag`` reads it back): rosbags' sqlite3 storage commits only at close (a killed
        recorder left a 60 MB file holding no message), its mcap storage holds up to 1 MB of
        messages in memory until its chunk is full."""
        storage = getattr(self._writer, "storage", None)
        if storage is None or self._stopped:
            return
        if self.storage == "sqlite3":
            try:
                storage.conn.commit()
            except sqlite3.Error as error:
                raise BagError(f"cannot flush bag '{self.path}': {error}{self._count_rollback()}") from None
            self._unflushed = {}
            return
        try:
            if storage.chunk.msgs:  # a chunk only with messages: an empty one has no time range
                storage.close_chunk()
            storage.bio.flush()
            os.fsync(storage.bio.fileno())
        except OSError as error:
            raise BagError(self._stop(error)) from None

    def _count_lost(self, topic: str, count: int) -> None:
        """``count`` messages of ``topic`` counted as written that the bag does not hold: off our
        counts and rosbags' (they go into metadata.yaml), onto ``lost``."""
        self.counts[topic] -= count
        self._writer.counts[self._connections[topic].id] -= count
        self.lost[topic] = self.lost.get(topic, 0) + count

    def _stop(self, error: OSError) -> str:
        """Stop an mcap bag at a failed write: the messages of the chunk being written are taken
        off the counts (rosbags' too) and added to ``lost``. The counts are then a floor: that
        chunk may have reached the disk whole before what followed it failed."""
        by_id = {connection.id: topic for topic, connection in self._connections.items()}
        for channel, messages in self._writer.storage.chunk.msgs.items():
            self._count_lost(by_id[channel], len(messages))
        self._writer.storage.chunk.msgs.clear()
        self._stopped = (f"bag '{self.path}' stopped at a failed write ({error}); the chunks before it are kept: "
                         f"`bag_recover {self.path}` copies them into a complete bag")
        return self._stopped

    def close(self) -> None:
        """Finish the bag (metadata.yaml); BagError if it cannot be: its storage file keeps
        what was flushed, for recover_bag."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        if self._stopped:  # its summary would be written after a torn record: left for recover_bag
            with contextlib.suppress(OSError):
                writer.storage.bio.close()
            raise BagError(self._stopped)
        try:
            writer.close()
        except (sqlite3.Error, OSError, WriterError) as error:
            raise BagError(f"cannot finish bag '{self.path}': {error}; what was flushed before stays in it: "
                           f"`bag_recover {self.path} -o <a folder with room>` copies it into a complete bag") from None

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def per_topic(counts: dict[str, int]) -> str:
    """'topic: n, ...' in topic order ("" for none), as the bag tools print their counts."""
    return ", ".join(f"{topic}: {n}" for topic, n in sorted(counts.items()))


def unclosed_bag_hint(path: Path) -> str:
    """What to say of a bag folder that has its storage file but no metadata.yaml (its writer
    was killed), or "" for any other."""
    if path.is_dir() and not (path / "metadata.yaml").exists() and _storage_file(path) is not None:
        return (f"; it was never closed (no metadata.yaml: its recorder was killed?): `bag_recover {path}` "
                f"copies what it holds into a new bag")
    return ""


def open_reader(path: str | Path) -> Reader:
    path = Path(path).expanduser()
    if not path.exists():
        raise BagError(f"bag '{path}' does not exist")
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, OSError, ValueError) as error:
        raise BagError(f"cannot open bag '{path}': {error}{unclosed_bag_hint(path)}") from None
    return reader


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """topic -> (message type, message count)."""
    reader = open_reader(path)
    try:
        return {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    finally:
        reader.close()


def bag_summary(path: str | Path) -> str:
    """What `ros2 bag info` says of a bag (there is no ros2 CLI on PyPI): its storage, time span,
    message count, and each topic's type and count."""
    import datetime

    path = Path(path).expanduser()
    reader = open_reader(path)
    try:
        count = reader.message_count

        def when(ns: int) -> str:
            return datetime.datetime.fromtimestamp(ns * 1e-9, datetime.timezone.utc).isoformat(timespec="milliseconds")
        span = (f"{(reader.duration - 1) * 1e-9:.3f} s, {when(reader.start_time)} to {when(reader.end_time - 1)}"
                if count else "0 s (no message)")  # rosbags' end and duration are one past the last stamp
        lines = [f"bag:      {path}", f"storage:  {_storage_of(_storage_file(path))}",
                 f"duration: {span}", f"messages: {count}", "topics:"]
        width = max((len(c.topic) for c in reader.connections), default=0)
        for c in sorted(reader.connections, key=lambda c: c.topic):
            lines.append(f"  {c.topic:<{width}}  {c.msgtype}  {c.msgcount} messages")
        return "\n".join(lines)
    finally:
        reader.close()


def info_main(argv=None) -> None:
    """bag_info BAG: a bag's storage, time span and topics (as `ros2 bag info`)."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog="bag_info", description=info_main.__doc__)
    parser.add_argument("bag")
    options = parser.parse_args(argv)
    try:
        print(bag_summary(options.bag))
    except BagError as error:
        print(f"bag_info: {error}", file=sys.stderr)
        sys.exit(2)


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


# ---------------------------------------------------------------------------- recovery
def _storage_file(folder: Path) -> Optional[Path]:
    files = sorted(folder.glob("*.db3")) + sorted(folder.glob("*.mcap"))
    return files[0] if files else None


def _storage_of(storage_file: Path) -> str:
    return "sqlite3" if storage_file.suffix == ".db3" else "mcap"


def _sqlite_messages(path: Path) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, type, timestamp, data) of what a killed sqlite3 writer committed, in time order.
    Opening it rolls back the transaction it had open (its hot journal): what was committed stays."""
    try:
        db = sqlite3.connect(f"file:{path}?mode=rw", uri=True)
        try:
            topics = {i: (name, msgtype) for i, name, msgtype in db.execute("SELECT id, name, type FROM topics")}
            for topic_id, timestamp, data in db.execute(
                    "SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id"):
                if topic_id in topics:
                    yield (*topics[topic_id], int(timestamp), bytes(data))
        finally:
            db.close()
    except sqlite3.Error as error:
        raise BagError(f"cannot read '{path}': {error}") from None


def _records(bio: BinaryIO, end: int) -> Iterator[tuple[int, bytes]]:
    """The (opcode, content) of an MCAP stream's records up to byte ``end``, up to the first
    incomplete one (the end of a file its writer did not finish)."""
    while bio.tell() + 9 <= end:
        opcode, length = struct.unpack("<BQ", bio.read(9))
        if bio.tell() + length > end:  # cut short (a length is never read past the end)
            return
        yield opcode, bio.read(length)


def _mcap_messages(path: Path) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, type, timestamp, data) of every message in the complete chunks of an MCAP file
    whose writer was killed (no summary, no footer), in file order."""
    from io import BytesIO

    from rosbags.rosbag2.storage_mcap import decompress

    def text(buffer: bytes, offset: int) -> tuple[str, int]:
        (size,) = struct.unpack_from("<I", buffer, offset)
        return buffer[offset + 4:offset + 4 + size].decode(), offset + 4 + size

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}

    def in_records(records) -> Iterator[tuple[str, str, int, bytes]]:
        for opcode, content in records:
            if opcode == 0x03:  # schema: id, name, ...
                (schema_id,) = struct.unpack_from("<H", content)
                schemas[schema_id] = text(content, 2)[0]
            elif opcode == 0x04:  # channel: id, schema id, topic, ...
                channel_id, schema_id = struct.unpack_from("<HH", content)
                channels[channel_id] = (text(content, 4)[0], schemas.get(schema_id, ""))
            elif opcode == 0x05:  # message: channel, sequence, log time, publish time, data
                channel_id, _, log_time, _ = struct.unpack_from("<HIQQ", content)
                if channel_id in channels:
                    yield (*channels[channel_id], int(log_time), content[22:])
            elif opcode == 0x06:  # chunk: start, end, size, crc, compression, records
                _, _, size, crc = struct.unpack_from("<QQQI", content)
                compression, offset = text(content, 28)
                (length,) = struct.unpack_from("<Q", content, offset)
                try:
                    raw = decompress(content[offset + 8:offset + 8 + length], compression, size, crc)
                except Exception as error:
                    raise BagError(f"a chunk of '{path}' cannot be read: {error}") from None
                yield from in_records(_records(BytesIO(raw), len(raw)))

    with open(path, "rb") as bio:
        magic = bio.read(8)
        if magic != b"\x89MCAP0\r\n":
            raise BagError(f"'{path}' is not an MCAP file" if len(magic) == 8 else
                           f"'{path}' holds nothing: its writer was killed before it wrote anything to disk")
        try:
            yield from in_records(_records(bio, os.fstat(bio.fileno()).st_size))
        except (struct.error, UnicodeDecodeError) as error:  # a record that is not what its opcode says
            raise BagError(f"'{path}' holds a malformed record: {error}") from None


def recover_bag(path: str | Path, output: Optional[str | Path] = None) -> tuple[Path, dict[str, int]]:
    """Copy what a bag whose writer was killed holds (its storage file, no metadata.yaml) into a
    new, complete bag of the same storage (default: ``<path>_recovered``); the bag itself is
    left as it is. Returns the new bag's path and its message count per topic.

    sqlite3 keeps what its writer committed (``BagWriter.flush``: the recorder's last second or
    so is lost), mcap every complete chunk."""
    path = Path(path).expanduser()
    if not path.is_dir():
        raise BagError(f"bag '{path}' does not exist" if not path.exists() else f"'{path}' is not a bag folder")
    if (path / "metadata.yaml").exists():
        raise BagError(f"bag '{path}' is complete (it has its metadata.yaml): nothing to recover")
    storage_file = _storage_file(path)
    if storage_file is None:
        raise BagError(f"'{path}' holds no bag storage file (*.db3 or *.mcap)")
    storage = _storage_of(storage_file)
    output = Path(output).expanduser() if output else path.with_name(f"{path.name}_recovered")
    messages = _sqlite_messages(storage_file) if storage == "sqlite3" else _mcap_messages(storage_file)
    writer = BagWriter(output, storage)
    try:
        for topic, msgtype, timestamp, data in messages:
            writer.add_topic(topic, msgtype)
            writer.write(topic, timestamp, data)
    except BaseException:
        writer.close()
        shutil.rmtree(output, ignore_errors=True)  # no half copy that looks whole
        raise
    writer.close()
    if not writer.counts:
        shutil.rmtree(output, ignore_errors=True)
        raise BagError(f"bag '{path}' holds no whole message: nothing to recover")
    return output, dict(writer.counts)


def recover_main(argv=None) -> None:
    """bag_recover BAG [-o OUTPUT]: a complete bag from one whose recorder was killed."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog="bag_recover", description=recover_bag.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", help="the bag folder its recorder left (no metadata.yaml)")
    parser.add_argument("-o", "--output", help="the new bag's folder (default: BAG_recovered)")
    options = parser.parse_args(argv)
    try:
        output, counts = recover_bag(options.bag, options.output)
    except BagError as error:
        print(f"bag_recover: {error}", file=sys.stderr)
        sys.exit(2)
    print(f"bag_recover: {sum(counts.values())} messages into {output} "
          f"({per_topic(counts) or 'no topics'})")
