"""The item store: every image the tutor annotated, kept on disk, indexed by SQLite.

Layout of a store folder (file names come from class and record ids only, never labels)::

    items.sqlite3                          index: classes (label -> id), records, forgotten classes
    files/<class_id:05d>/<record_id:08d>_image.jpg   the camera image (JPEG quality 95, RGB)
    files/<class_id:05d>/<record_id:08d>_mask.png    the fused mask (PNG, 0/255)

A record is written files first, each atomically (temp file, fsync, rename, fsync of the
folder), and its database row is committed only after both files are durable, so a process
killed at any instant leaves the whole record or none of it. Opening a store removes what
such a kill can leave behind: temp files and files without a row. Damage done afterwards
from outside (a deleted or altered file) is caught on load by the size and CRC-32 kept in
the row; such a record is skipped with a warning, never returned half-read.

An item taught wrongly is forgotten whole (``forget``): its class and records leave the index
in one transaction, its id is kept among the forgotten ones and never given again. An item
whose name was typed wrong is renamed (``rename``): its id and records stay.

Several threads may share one ItemStore, and several processes may open the same folder: a
writer and live readers polling ``new_records_since`` (SQLite in WAL mode).
"""
from __future__ import annotations

import contextlib
import dataclasses
import errno
import logging
import math
import numbers
import os
import re
import secrets
import sqlite3
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence

import cv2
import numpy as np

_log = logging.getLogger(__name__)

Box = tuple[int, int, int, int]  # x, y, width, height in pixels

MAX_LABEL_LENGTH = 64
_LABEL_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_.]{0,63}$")
FUSION_RULES = ("box_b", "intersection", "box_m")  # as in quickseg_msgs/AnnotatedImage
MAX_CLASS_ID = 65535  # Instance.class_id and AnnotatedImage.class_id are uint16
SCHEMA_VERSION = 1
DB_NAME = "items.sqlite3"
FILES_DIR = "files"
TEMP_SUFFIX = ".tmp"
_FILE_PATTERN = re.compile(r"^(\d{8,})_(image\.jpg|mask\.png)$")
_CLASS_DIR_PATTERN = re.compile(r"^\d{5,}$")
_RECORD_COLUMNS = ("class_id, camera, stamp, fusion_rule, mask_box, tutor_box, final_box, mask_score,"
                   " box_score, height, width, image_size, image_crc, mask_size, mask_crc")
# Images are JPEG quality 95, masks lossless PNG. Measured on a 640x480 frame with sensor
# noise (OpenCV 5.1, one core): PNG ~390 kB, decodes in 6 ms; JPEG q95 ~40 kB, 1 ms. Loading
# 4800 PNG records took 22-43 s on this 2-core machine, JPEG makes it seconds (clutter
# synthesis prefetches the whole store), and the cameras' frames were compressed before
# anyway. Masks stay exact: they are what synthesis cuts along. PNG level 1 writes fastest;
# higher levels save <10 % of disk and decode no faster.
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
_JPEG_PARAMS = [cv2.IMWRITE_JPEG_QUALITY, 95]
# OpenCV >= 4.10 decodes straight to RGB (one copy less); Jazzy's system OpenCV 4.6 does not.
_READ_RGB = getattr(cv2, "IMREAD_COLOR_RGB", cv2.IMREAD_COLOR)


class LabelError(ValueError):
    """A label that cannot name an item; the message says what is wrong."""


class RecordError(ValueError):
    """An annotated record with a missing or malformed field."""


class StoreError(RuntimeError):
    """The store cannot read or write its folder (full disk, permissions, newer schema)."""


@dataclass(eq=False)
class AnnotatedRecord:
    """One tutor-annotated view of an item, as stored and as loaded."""
    image: np.ndarray  # HxWx3 uint8, RGB
    mask: np.ndarray  # HxW uint8, 255 = item, 0 = background
    mask_box: Box  # box around the tutor's mask (box_m)
    tutor_box: Box  # box from the tutor's box head (box_b)
    final_box: Box  # box after fusion
    fusion_rule: str  # one of FUSION_RULES
    label: str
    camera: str
    stamp: float  # time of the camera frame, seconds
    mask_score: float
    box_score: float
    class_id: int = 0  # 0: assigned by the store from the label
    record_id: int = 0  # 0: not stored yet; assigned by the store


@dataclass(frozen=True)
class EncodedRecord:
    """A record as its files hold it: the JPEG and PNG bytes unchanged, and its row's fields. What
    an item archive carries from one store to another (``item_archive``): moved as bytes, a view
    loses nothing to a second JPEG encoding."""
    camera: str
    stamp: float
    fusion_rule: str
    mask_box: Box
    tutor_box: Box
    final_box: Box
    mask_score: float
    box_score: float
    height: int
    width: int
    image_jpeg: bytes
    mask_png: bytes

    def decoded(self, label: str) -> AnnotatedRecord:
        """The record its bytes hold, checked as ``ItemStore.add`` checks a record; RecordError
        names what is wrong (bytes that do not decode, to another size, a mask not 0/255...)."""
        image = cv2.imdecode(np.frombuffer(self.image_jpeg, np.uint8), _READ_RGB)
        mask = cv2.imdecode(np.frombuffer(self.mask_png, np.uint8), cv2.IMREAD_UNCHANGED)
        size = (self.height, self.width)
        if image is None or image.shape != (*size, 3) or image.dtype != np.uint8:
            raise RecordError(f"the image does not decode to a {self.width}x{self.height} colour image")
        if mask is None or mask.shape != size or mask.dtype != np.uint8:
            raise RecordError(f"the mask does not decode to a {self.width}x{self.height} one-channel image")
        if _READ_RGB == cv2.IMREAD_COLOR:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        return _validated(AnnotatedRecord(image, mask, self.mask_box, self.tutor_box, self.final_box,
                                          self.fusion_rule, label, self.camera, self.stamp, self.mask_score,
                                          self.box_score))

    @property
    def identity(self) -> tuple:
        """The same view in two stores: its camera, its frame's time and its files' checksums."""
        return self.camera, self.stamp, zlib.crc32(self.image_jpeg), zlib.crc32(self.mask_png)


def normalise_label(text: str) -> str:
    """'  Duct Tape ' -> 'duct_tape'; raises LabelError saying why a label is refused."""
    if not isinstance(text, str):
        raise LabelError(f"label must be a string, got {type(text).__name__}")
    stripped = text.strip()
    if not stripped:
        raise LabelError("empty label" if not text else "empty label (only whitespace)")
    if len(stripped) > MAX_LABEL_LENGTH:
        raise LabelError(f"label too long: {len(stripped)} characters, at most {MAX_LABEL_LENGTH}")
    if "\x00" in stripped:
        raise LabelError(f"label contains a NUL byte: {stripped!r}")
    if "/" in stripped or "\\" in stripped or ".." in stripped:
        raise LabelError(f"label is path-like ('/', '\\' or '..'), labels are names: {stripped!r}")
    # Checked before lower(): some non-ASCII letters lowercase to ASCII (KELVIN SIGN -> 'k').
    non_ascii = sorted({c for c in stripped if ord(c) > 127})
    if non_ascii:
        raise LabelError(f"label contains non-ASCII characters {''.join(non_ascii)!r}: {stripped!r}; "
                         "use a-z, 0-9, '_' and '.'")
    label = re.sub(r"[ \-]", "_", stripped.lower())
    bad = sorted(set(re.sub(r"[a-z0-9_.]", "", label)))
    if bad:
        raise LabelError(f"label contains characters other than a-z, 0-9, '_', '.', space and '-': "
                         f"{''.join(bad)!r} in {stripped!r}")
    if not _LABEL_PATTERN.match(label):
        raise LabelError(f"label must start with a letter or digit: {stripped!r}")
    return label


class ItemStore:
    """Annotated records of taught items in one folder; see the module docstring."""

    def __init__(self, root: str | os.PathLike, load_threads: Optional[int] = None):
        self.root = Path(root)
        self.files_dir = self.root / FILES_DIR
        self.db_path = self.root / DB_NAME
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        self.load_threads = load_threads or max(1, cpus or 1)
        self._lock = threading.RLock()  # one connection shared by all threads
        self._warned_damaged: set[int] = set()
        try:
            self.files_dir.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.db_path, timeout=30.0, isolation_level=None,
                                       check_same_thread=False)
        except (OSError, sqlite3.Error) as error:
            raise _store_error(error, self.root) from error
        try:
            self._open_database()
            self._remove_leftovers()
        except BaseException as error:
            self._db.close()
            if isinstance(error, (OSError, sqlite3.Error)):
                raise _store_error(error, self.root) from error
            raise

    # ---------------------------------------------------------------- opening and closing

    def _open_database(self) -> None:
        if self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0].lower() != "wal":
            raise StoreError(f"{self.db_path}: SQLite WAL mode is not available on this filesystem")
        # FULL: with WAL, NORMAL keeps the database consistent but may lose the last commits
        # on power loss. The files of a record already cost three fsyncs; one more for the
        # WAL makes "add() returned" mean "survives a power cut", worth it for a teaching run.
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        with self._write_transaction():
            version = self._db.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise StoreError(f"{self.db_path} has schema {version}; this code reads {SCHEMA_VERSION}")
            self._new_database = version == 0
            # AUTOINCREMENT: ids of classes and records are never reused.
            for statement in (
                    "CREATE TABLE IF NOT EXISTS classes (id INTEGER PRIMARY KEY AUTOINCREMENT,"
                    " label TEXT NOT NULL UNIQUE)",
                    "CREATE TABLE IF NOT EXISTS records (id INTEGER PRIMARY KEY AUTOINCREMENT,"
                    " class_id INTEGER NOT NULL REFERENCES classes(id), camera TEXT NOT NULL,"
                    " stamp REAL NOT NULL, fusion_rule TEXT NOT NULL,"
                    " mask_box TEXT NOT NULL, tutor_box TEXT NOT NULL, final_box TEXT NOT NULL,"
                    " mask_score REAL NOT NULL, box_score REAL NOT NULL,"
                    " height INTEGER NOT NULL, width INTEGER NOT NULL,"
                    " image_size INTEGER NOT NULL, image_crc INTEGER NOT NULL,"
                    " mask_size INTEGER NOT NULL, mask_crc INTEGER NOT NULL)",
                    "CREATE INDEX IF NOT EXISTS records_by_class ON records(class_id)",
                    # items forgotten (forget): their class rows and records are gone, their ids
                    # stay here so that no node learns them again (a store of code from before
                    # reads on without them)
                    "CREATE TABLE IF NOT EXISTS forgotten_classes (id INTEGER PRIMARY KEY, label TEXT NOT NULL,"
                    " forgotten_at REAL NOT NULL, images INTEGER NOT NULL)",
                    f"PRAGMA user_version={SCHEMA_VERSION}"):
                self._db.execute(statement)

    def _remove_leftovers(self) -> None:
        """Delete temp files and files without a committed row (a writer killed mid-record).

        Runs inside a write transaction: writers hold the write lock from the moment they
        pick a record id until their row is committed, so no live writer's files are taken.
        """
        removed = 0
        with self._write_transaction():
            stored = set(self._db.execute("SELECT class_id, id FROM records"))
            for class_dir in self.files_dir.iterdir():
                if not (class_dir.is_dir() and _CLASS_DIR_PATTERN.match(class_dir.name)):
                    continue
                for path in class_dir.iterdir():
                    match = _FILE_PATTERN.match(path.name)
                    orphan = match and (int(class_dir.name), int(match.group(1))) not in stored
                    if orphan and self._new_database:  # a lost index must not cost the images
                        raise StoreError(f"{self.files_dir} holds records but {self.db_path} is new: "
                                         "restore the database or move the files away")
                    if path.name.endswith(TEMP_SUFFIX) or orphan:
                        path.unlink(missing_ok=True)
                        removed += 1
        if removed:
            _log.info("item store %s: removed %d leftover file(s) of interrupted writes", self.root, removed)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> "ItemStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def _write_transaction(self) -> Iterator[None]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")  # takes SQLite's write lock now, across processes
            try:
                yield
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:  # SQLite may have rolled back already (full disk)
                    self._db.execute("ROLLBACK")
                raise

    # ---------------------------------------------------------------- classes

    def class_id_for(self, label: str, create: bool = True) -> int:
        """Stable class id of a label (1, 2, 3... in order of first teaching; 0 is background).

        Raises KeyError for an unknown label when create is False."""
        label = normalise_label(label)
        with self._lock:
            row = self._db.execute("SELECT id FROM classes WHERE label=?", (label,)).fetchone()
            if row or not create:
                if not row:
                    raise KeyError(f"no class for label {label!r}")
                return row[0]
            try:
                with self._write_transaction():
                    return self._class_id_locked(label)
            except sqlite3.Error as error:
                raise _store_error(error, self.db_path) from error

    def _class_id_locked(self, label: str) -> int:
        row = self._db.execute("SELECT id FROM classes WHERE label=?", (label,)).fetchone()
        if row:  # not INSERT OR IGNORE: an ignored insert still uses up an AUTOINCREMENT id
            return row[0]
        class_id = self._db.execute("INSERT INTO classes(label) VALUES (?)", (label,)).lastrowid
        if class_id > MAX_CLASS_ID:
            raise StoreError(f"too many classes: {label!r} would get id {class_id} > {MAX_CLASS_ID}")
        return class_id

    def labels(self) -> dict[int, str]:
        with self._lock:
            return dict(self._db.execute("SELECT id, label FROM classes ORDER BY id"))

    def forgotten(self) -> dict[int, str]:
        """Class id -> label of every forgotten item (``forget``), ascending."""
        with self._lock:
            return dict(self._db.execute("SELECT id, label FROM forgotten_classes ORDER BY id"))

    def rename(self, label: str, new_label: str) -> int:
        """Give an item another label (a name typed wrong); returns its class id, which stays,
        with its records. Raises KeyError for a label the store has no class for, LabelError for
        a bad new label or one another item has."""
        label, new_label = normalise_label(label), normalise_label(new_label)
        try:
            with self._write_transaction():
                class_id = self._taught_class_locked(label)
                taken = self._db.execute("SELECT id FROM classes WHERE label=?", (new_label,)).fetchone()
                if taken:
                    raise LabelError(f"'{new_label}' is already an item (class {taken[0]})" if taken[0] != class_id
                                     else f"'{label}' has that label already")
                self._db.execute("UPDATE classes SET label=? WHERE id=?", (new_label, class_id))
        except sqlite3.Error as error:
            raise _store_error(error, self.db_path) from error
        _log.info("item store %s: renamed '%s' (class %d) to '%s'", self.root, label, class_id, new_label)
        return class_id

    def taught_class(self, label: str) -> int:
        """The class id of a taught item; KeyError naming the items there are for a label the
        store has no class for (LabelError for a bad one)."""
        label = normalise_label(label)
        with self._lock:
            return self._taught_class_locked(label)

    def _taught_class_locked(self, label: str) -> int:
        row = self._db.execute("SELECT id FROM classes WHERE label=?", (label,)).fetchone()
        if row is None:
            known = [name for (name,) in self._db.execute("SELECT label FROM classes ORDER BY id")]
            raise KeyError(f"no item '{label}' (items: {', '.join(known) or 'none'})")
        return row[0]

    def forget(self, label: str) -> tuple[int, int]:
        """Forget an item: its class and records leave the index in one transaction, then its
        files are deleted. Returns (its class id, the records removed). The id is never given
        again: teaching the label again makes a new class. Raises KeyError for a label the
        store has no class for (the message names the ones it has), LabelError for a bad one.

        A process killed after the commit leaves files without a row, which the next opening
        removes (``_remove_leftovers``): the item is gone either way, never half gone."""
        label = normalise_label(label)
        try:
            with self._write_transaction():
                class_id = self._taught_class_locked(label)
                record_ids = [r for (r,) in self._db.execute("SELECT id FROM records WHERE class_id=?", (class_id,))]
                self._db.execute("DELETE FROM records WHERE class_id=?", (class_id,))
                self._db.execute("DELETE FROM classes WHERE id=?", (class_id,))
                self._db.execute("INSERT INTO forgotten_classes (id, label, forgotten_at, images) VALUES (?, ?, ?, ?)",
                                 (class_id, label, time.time(), len(record_ids)))
        except sqlite3.Error as error:
            raise _store_error(error, self.db_path) from error
        for record_id in record_ids:
            for path in self._paths(class_id, record_id):
                path.unlink(missing_ok=True)
        with contextlib.suppress(OSError):  # not empty: something not ours lies there, left alone
            (self.files_dir / f"{class_id:05d}").rmdir()
        _log.info("item store %s: forgot '%s' (class %d, %d records)", self.root, label, class_id, len(record_ids))
        return class_id, len(record_ids)

    def forgotten_entries(self) -> list[tuple[int, str, float, int]]:
        """(class id, label, when it was forgotten, images it had) of every forgotten item."""
        with self._lock:
            return [tuple(row) for row in self._db.execute(
                "SELECT id, label, forgotten_at, images FROM forgotten_classes ORDER BY id")]

    def restore_forgotten(self, entries: Sequence[tuple[int, str, float, int]]) -> None:
        """Take another store's forgotten items (``forgotten_entries``), as restoring its backup
        must: their ids are never given here either. Raises RecordError for an id in use here."""
        try:
            with self._write_transaction():
                for class_id, label, forgotten_at, images in entries:
                    used = self._class_id_owner_locked(class_id)
                    if used:
                        raise RecordError(f"class id {class_id} ('{label}') is '{used}' here")
                    self._db.execute("INSERT INTO forgotten_classes (id, label, forgotten_at, images)"
                                     " VALUES (?, ?, ?, ?)", (int(class_id), label, float(forgotten_at), int(images)))
                if entries:  # AUTOINCREMENT gives ids above its sequence (and the table's largest id)
                    highest = max(int(entry[0]) for entry in entries)
                    if not self._db.execute("UPDATE sqlite_sequence SET seq=MAX(seq, ?) WHERE name='classes'",
                                            (highest,)).rowcount:
                        self._db.execute("INSERT INTO sqlite_sequence(name, seq) VALUES ('classes', ?)", (highest,))
        except sqlite3.Error as error:
            raise _store_error(error, self.db_path) from error

    def is_empty(self) -> bool:
        """No item taught, none forgotten: a fresh store (what a backup is restored into)."""
        with self._lock:
            return not self._db.execute("SELECT 1 FROM classes UNION ALL SELECT 1 FROM forgotten_classes"
                                        " UNION ALL SELECT 1 FROM records LIMIT 1").fetchone()

    def last_record_id(self) -> int:
        """The newest record's id (0 for none): a live reader's mark for ``new_records_since``."""
        with self._lock:
            return self._db.execute("SELECT COALESCE(MAX(id), 0) FROM records").fetchone()[0]

    def count_by_class(self) -> dict[int, int]:
        """Stored records per class id, 0 for a class taught without any record yet."""
        with self._lock:
            return dict(self._db.execute(
                "SELECT classes.id, COUNT(records.id) FROM classes LEFT JOIN records"
                " ON records.class_id = classes.id GROUP BY classes.id ORDER BY classes.id"))

    def __len__(self) -> int:
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM records").fetchone()[0]

    # ---------------------------------------------------------------- writing

    def add(self, record: AnnotatedRecord) -> AnnotatedRecord:
        """Store a record durably; returns it with its label normalised and ids assigned.

        Raises RecordError for a malformed record, LabelError for a bad label and StoreError
        when the disk refuses (nothing of the record is left behind then)."""
        record = _validated(record)
        # Encoding is the slow part and needs no lock (cv2 releases the GIL).
        image_jpeg = _encode(cv2.cvtColor(record.image, cv2.COLOR_RGB2BGR), ".jpg", _JPEG_PARAMS)
        mask_png = _encode(record.mask, ".png", _PNG_PARAMS)
        height, width = record.mask.shape
        encoded = EncodedRecord(record.camera, record.stamp, record.fusion_rule, record.mask_box, record.tutor_box,
                                record.final_box, record.mask_score, record.box_score, height, width,
                                image_jpeg, mask_png)
        with self._writing() as write:
            with self._write_transaction():
                if record.class_id:
                    gone = self._db.execute("SELECT label FROM forgotten_classes WHERE id=?",
                                            (record.class_id,)).fetchone()
                    if gone:  # a frame of an item that was forgotten while it was being annotated
                        raise RecordError(f"class {record.class_id} ('{gone[0]}') was forgotten")
                class_id = self._class_id_locked(record.label)
                if record.class_id not in (0, class_id):
                    raise RecordError(f"class_id {record.class_id} does not match label "
                                      f"{record.label!r}, which has class id {class_id}")
                record_id = self._insert_locked(class_id, encoded, write)
        return dataclasses.replace(record, class_id=class_id, record_id=record_id)

    def add_encoded(self, label: str, records: Sequence[EncodedRecord], class_id: int = 0,
                    into_existing: bool = False) -> tuple[int, int, int]:
        """Store one item's records as their bytes are, all of them or none (one transaction): in
        a new class for the label, in the class the label has with ``into_existing``, or in the
        class id ``class_id`` (a restore: a free id, never forgotten). A view the class holds
        already (``EncodedRecord.identity``) is skipped, so importing twice adds nothing. Returns
        (class id, records added, records skipped).

        Every record is decoded and checked before anything is written (RecordError names the
        first that fails). LabelError for a bad label, or one the store has without
        ``into_existing``; StoreError when the disk refuses (nothing of the item is kept then)."""
        label = normalise_label(label)
        for index, record in enumerate(records):
            try:
                record.decoded(label)
            except RecordError as error:
                raise RecordError(f"record {index + 1} of '{label}': {error}") from None
        with self._writing() as write:
            with self._write_transaction():
                taken = self._db.execute("SELECT id FROM classes WHERE label=?", (label,)).fetchone()
                if taken and not into_existing:
                    raise LabelError(f"'{label}' is an item here already (class {taken[0]})")
                if taken and class_id not in (0, taken[0]):
                    raise RecordError(f"'{label}' has class id {taken[0]} here, not {class_id}")
                if taken:
                    class_id = taken[0]
                elif class_id:
                    self._claim_class_id_locked(class_id, label)
                else:
                    class_id = self._class_id_locked(label)
                held = set(self._db.execute("SELECT camera, stamp, image_crc, mask_crc FROM records"
                                            " WHERE class_id=?", (class_id,)))
                added = 0
                for record in records:
                    if record.identity in held:
                        continue
                    held.add(record.identity)
                    self._insert_locked(class_id, record, write)
                    added += 1
        return class_id, added, len(records) - added

    def _claim_class_id_locked(self, class_id: int, label: str) -> None:
        if not 0 < class_id <= MAX_CLASS_ID:
            raise RecordError(f"class id {class_id} is outside 1..{MAX_CLASS_ID}")
        owner = self._class_id_owner_locked(class_id)
        if owner:
            raise RecordError(f"class id {class_id} is '{owner}' here (or was, before it was forgotten)")
        self._db.execute("INSERT INTO classes(id, label) VALUES (?, ?)", (class_id, label))

    def _class_id_owner_locked(self, class_id: int) -> Optional[str]:
        """The label of the item, taught or forgotten, that holds ``class_id`` here; None if free."""
        row = self._db.execute("SELECT label FROM classes WHERE id=? UNION ALL SELECT label FROM forgotten_classes"
                               " WHERE id=?", (class_id, class_id)).fetchone()
        return row[0] if row else None

    @contextlib.contextmanager
    def _writing(self) -> Iterator["_Write"]:
        """The files a write makes, listed as it makes them: removed again if it fails, its error
        a StoreError naming the path the disk refused."""
        write = _Write([], self.root)
        try:
            yield write
        except BaseException as error:
            for path in write.files:
                with contextlib.suppress(OSError):
                    path.unlink(missing_ok=True)
            if isinstance(error, (OSError, sqlite3.Error)):
                raise _store_error(error, write.target) from error
            raise

    def _insert_locked(self, class_id: int, record: EncodedRecord, write: "_Write") -> int:
        """Write a record's files and its row, inside a write transaction; returns its id."""
        # Ids are picked and committed under one write lock, so they become visible
        # in increasing order and new_records_since never skips one.
        record_id = self._db.execute(
            "SELECT MAX(COALESCE((SELECT seq FROM sqlite_sequence WHERE name='records'), 0),"
            " COALESCE((SELECT MAX(id) FROM records), 0)) + 1").fetchone()[0]
        image_path, mask_path = self._paths(class_id, record_id)
        write.target = image_path.parent
        self._make_class_dir(image_path.parent)
        for path, data in ((image_path, record.image_jpeg), (mask_path, record.mask_png)):
            write.target = path
            write.files.append(path)
            write_file_atomically(path, data)
        write.target = self.db_path
        self._db.execute(
            f"INSERT INTO records (id, {_RECORD_COLUMNS}) VALUES ({', '.join('?' * 16)})",
            (record_id, class_id, record.camera, record.stamp, record.fusion_rule,
             _box_text(record.mask_box), _box_text(record.tutor_box), _box_text(record.final_box),
             record.mask_score, record.box_score, record.height, record.width,
             len(record.image_jpeg), zlib.crc32(record.image_jpeg), len(record.mask_png),
             zlib.crc32(record.mask_png)))
        return record_id

    def _make_class_dir(self, class_dir: Path) -> None:
        if not class_dir.is_dir():
            class_dir.mkdir(exist_ok=True)
            fsync_directory(self.files_dir)  # the new folder's entry must survive a power cut too

    def _paths(self, class_id: int, record_id: int) -> tuple[Path, Path]:
        class_dir = self.files_dir / f"{class_id:05d}"
        return class_dir / f"{record_id:08d}_image.jpg", class_dir / f"{record_id:08d}_mask.png"

    # ---------------------------------------------------------------- reading

    def load_all(self, max_size: Optional[int] = None) -> list[AnnotatedRecord]:
        """Every intact record, decoded, in record id order.

        max_size: longest image side in pixels; larger records are scaled down (mask with
        nearest neighbour, boxes scaled alike) to save RAM. None keeps the stored size."""
        return self._load_rows("", (), max_size)

    def load_class(self, class_id: int, max_size: Optional[int] = None) -> list[AnnotatedRecord]:
        """Every intact record of one class, in record id order (max_size as load_all's)."""
        return self._load_rows("WHERE records.class_id = ?", (int(class_id),), max_size)

    def new_records_since(self, last_record_id: int, max_size: Optional[int] = None, through: Optional[int] = None,
                          skip: Optional[Callable[[str, float], bool]] = None) -> list[AnnotatedRecord]:
        """Intact records with an id above last_record_id (and at most ``through``), in id order
        (for live readers). Records for which ``skip(camera, stamp)`` is true are not read: a
        reader that had the frame already by a message decodes it no second time."""
        for name, value in (("last_record_id", last_record_id), ("through", through)):
            if value is not None and (not isinstance(value, numbers.Integral) or value < 0):
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        where, args = "WHERE records.id > ?", (int(last_record_id),)
        if through is not None:
            where, args = where + " AND records.id <= ?", args + (int(through),)
        return self._load_rows(where, args, max_size, skip)

    def poll_new_records(self, last_record_id: int, max_size: Optional[int] = None,
                         skip: Optional[Callable[[str, float], bool]] = None) -> tuple[list[AnnotatedRecord], int]:
        """A live reader's poll: the records after its mark (``new_records_since``, ``skip`` as
        there) and its next mark, the newest record's id. The mark passes skipped records too:
        a reader that kept its mark at the last record returned would read them again each poll."""
        newest = self.last_record_id()
        if newest <= last_record_id:
            return [], last_record_id
        return self.new_records_since(last_record_id, max_size, through=newest, skip=skip), newest

    def encoded_records(self, class_id: int) -> tuple[list[EncodedRecord], int]:
        """One class's records as their files hold them (checked against the size and CRC-32 in
        their rows, not decoded), in record id order; and how many were damaged and left out."""
        with self._lock:
            rows = self._db.execute(f"SELECT records.id, {_RECORD_COLUMNS} FROM records WHERE class_id = ?"
                                    " ORDER BY records.id", (int(class_id),)).fetchall()
        encoded, damaged = [], 0
        for (record_id, class_id, camera, stamp, fusion_rule, mask_box, tutor_box, final_box, mask_score,
             box_score, height, width, image_size, image_crc, mask_size, mask_crc) in rows:
            image_path, mask_path = self._paths(class_id, record_id)
            try:
                files = [_checked_bytes(path, size, crc) for path, size, crc in
                         ((image_path, image_size, image_crc), (mask_path, mask_size, mask_crc))]
            except (OSError, _DamagedFile) as problem:
                _log.warning("item store %s: leaving out damaged record %d: %s", self.root, record_id, problem)
                damaged += 1
                continue
            encoded.append(EncodedRecord(camera, stamp, fusion_rule, *(_parse_box(t) for t in (mask_box, tutor_box,
                                                                                            final_box)),
                                         mask_score, box_score, height, width, *files))
        return encoded, damaged

    def _load_rows(self, where: str, args: tuple, max_size: Optional[int],
                   skip: Optional[Callable[[str, float], bool]] = None) -> list[AnnotatedRecord]:
        if max_size is not None and (not isinstance(max_size, numbers.Integral) or max_size < 1):
            raise ValueError(f"max_size must be a positive integer or None, got {max_size!r}")
        with self._lock:
            rows = self._db.execute(
                f"SELECT records.id, {_RECORD_COLUMNS}, label FROM records JOIN classes ON classes.id = records.class_id"
                f" {where} ORDER BY records.id", args).fetchall()
        if skip is not None:  # columns 2 and 3: camera and stamp
            rows = [row for row in rows if not skip(row[2], row[3])]
        if len(rows) <= 1:
            loaded = [self._load_row(row, max_size) for row in rows]
        else:  # file reads, CRC, PNG decoding and resizing all release the GIL
            with ThreadPoolExecutor(min(self.load_threads, len(rows))) as pool:
                loaded = list(pool.map(lambda row: self._load_row(row, max_size), rows))
        return [record for record in loaded if record is not None]

    def _load_row(self, row: tuple, max_size: Optional[int]) -> Optional[AnnotatedRecord]:
        (record_id, class_id, camera, stamp, fusion_rule, mask_box, tutor_box, final_box, mask_score,
         box_score, height, width, image_size, image_crc, mask_size, mask_crc, label) = row
        image_path, mask_path = self._paths(class_id, record_id)
        try:
            image = _read_file(image_path, image_size, image_crc, (height, width, 3), _READ_RGB)
            mask = _read_file(mask_path, mask_size, mask_crc, (height, width), cv2.IMREAD_UNCHANGED)
        except (OSError, _DamagedFile) as problem:
            if record_id not in self._warned_damaged:  # once per record, not on every poll
                self._warned_damaged.add(record_id)
                _log.warning("item store %s: skipping damaged record %d (%s): %s",
                             self.root, record_id, label, problem)
            return None
        boxes = [_parse_box(text) for text in (mask_box, tutor_box, final_box)]
        scale = 1.0 if max_size is None else min(1.0, max_size / max(height, width))
        if _READ_RGB == cv2.IMREAD_COLOR:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        if scale < 1.0:
            size = (max(1, round(width * scale)), max(1, round(height * scale)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
            boxes = [tuple(round(v * scale) for v in box) for box in boxes]
        return AnnotatedRecord(image, mask, *boxes, fusion_rule=fusion_rule, label=label, camera=camera,
                               stamp=stamp, mask_score=mask_score, box_score=box_score,
                               class_id=class_id, record_id=record_id)


# -------------------------------------------------------------------- helpers

class _DamagedFile(Exception):
    pass


@dataclass
class _Write:
    files: list  # written so far
    target: Path  # what the write is at: named if the disk refuses


def _validated(record: AnnotatedRecord) -> AnnotatedRecord:
    if not isinstance(record, AnnotatedRecord):
        raise RecordError(f"expected an AnnotatedRecord, got {type(record).__name__}")
    image, mask = record.image, record.mask
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3
            and image.shape[2] == 3 and image.shape[0] > 0 and image.shape[1] > 0):
        raise RecordError(f"image must be an HxWx3 uint8 RGB array, got {_describe(image)}")
    if not (isinstance(mask, np.ndarray) and mask.dtype == np.uint8 and mask.shape == image.shape[:2]):
        raise RecordError(f"mask must be an HxW uint8 array of the image's size "
                          f"{image.shape[0]}x{image.shape[1]}, got {_describe(mask)}")
    stray = mask[(mask != 0) & (mask != 255)]
    if stray.size:
        raise RecordError(f"mask values must be 0 or 255, found {int(stray[0])}")
    if record.fusion_rule not in FUSION_RULES:
        raise RecordError(f"fusion_rule must be one of {', '.join(FUSION_RULES)}, got {record.fusion_rule!r}")
    if not isinstance(record.camera, str) or not record.camera.strip():
        raise RecordError(f"camera must be a non-empty name, got {record.camera!r}")
    scalars = {name: getattr(record, name) for name in ("stamp", "mask_score", "box_score")}
    for name, value in scalars.items():
        if not isinstance(value, numbers.Real) or isinstance(value, bool) or not math.isfinite(value):
            raise RecordError(f"{name} must be a finite number, got {value!r}")
        if name != "stamp" and not 0.0 <= value <= 1.0:
            raise RecordError(f"{name} must be in [0, 1], got {value!r}")
    if not isinstance(record.class_id, numbers.Integral) or record.class_id < 0:
        raise RecordError(f"class_id must be a non-negative integer (0: assign), got {record.class_id!r}")
    return dataclasses.replace(
        record, label=normalise_label(record.label), image=np.ascontiguousarray(image),
        mask_box=_as_box("mask_box", record.mask_box), tutor_box=_as_box("tutor_box", record.tutor_box),
        final_box=_as_box("final_box", record.final_box), stamp=float(record.stamp),
        mask_score=float(record.mask_score), box_score=float(record.box_score), class_id=int(record.class_id))


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"shape {value.shape} dtype {value.dtype}"
    return type(value).__name__


def _as_box(name: str, value) -> Box:
    try:
        items = list(value)
    except TypeError:
        items = []
    if len(items) != 4 or not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in items):
        raise RecordError(f"{name} must be 4 integers (x, y, width, height), got {value!r}")
    if items[2] < 0 or items[3] < 0:
        raise RecordError(f"{name} width and height must not be negative, got {value!r}")
    return tuple(int(v) for v in items)


def _box_text(box: Box) -> str:
    return " ".join(map(str, box))


def _parse_box(text: str) -> Box:
    return tuple(int(v) for v in text.split())


def _encode(pixels: np.ndarray, extension: str, params: list) -> bytes:
    ok, buffer = cv2.imencode(extension, pixels, params)
    if not ok:
        raise RecordError(f"OpenCV could not encode a {_describe(pixels)} array as {extension[1:].upper()}")
    return buffer.tobytes()


def _checked_bytes(path: Path, size: int, crc: int) -> bytes:
    data = path.read_bytes()
    if len(data) != size or zlib.crc32(data) != crc:
        raise _DamagedFile(f"{path} has {len(data)} bytes or a checksum other than stored ({size} bytes)")
    return data


def _read_file(path: Path, size: int, crc: int, shape: tuple, flags: int) -> np.ndarray:
    data = _checked_bytes(path, size, crc)
    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if pixels is None or pixels.shape != shape or pixels.dtype != np.uint8:
        raise _DamagedFile(f"{path} does not decode to a {shape} uint8 image")
    return pixels


def _write_all(fd: int, data: bytes) -> None:
    """Write every byte (os.write may write fewer); tests replace it to fake a full disk."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def write_file_atomically(path: Path, data: bytes) -> None:
    """path holds data or is untouched: temp file in the same folder, fsync, rename, fsync folder."""
    temp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}{TEMP_SUFFIX}")
    try:
        fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(temp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            temp.unlink(missing_ok=True)
        raise
    fsync_directory(path.parent)  # makes the rename itself durable


def fsync_directory(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _store_error(error: Exception, path: Path) -> StoreError:
    full_disk = (isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT)) or (
        getattr(error, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL)
    if full_disk:
        return StoreError(f"no space left on the disk for {path}: nothing of this record was kept ({error})")
    return StoreError(f"item store cannot use {path}: {error}")
