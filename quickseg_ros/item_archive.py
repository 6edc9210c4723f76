"""Item archives: a store's items in one file, to back a cell up and restore it, or to give
another cell the items taught here without turning them on the platform again. Plain Python.

An archive is an uncompressed tar (its views are JPEG and PNG already)::

    views/<item:05d>/<view:06d>_image.jpg, _mask.png   each view's files, byte for byte as the store holds them
    manifest.json                                      format and version, when and where from, every item
                                                       with its class id and its views' fields, sizes and CRC-32,
                                                       and the items the store had forgotten

Exporting writes the whole archive under a temporary name, syncs it and renames it into place,
so a full disk or a kill leaves no half archive. Importing checks every view of the items asked
for (the manifest, the tar member, its size and CRC-32, that it decodes to what the manifest
says, the fields a store checks) before it writes anything, never turns a name from the archive
into a path, and stores each item in one transaction: a kill or a full disk keeps whole items.
"""
from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import re
import secrets
import tarfile
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

from .item_store import EncodedRecord, ItemStore, LabelError, RecordError, fsync_directory, normalise_label
from .progress import Progress

FORMAT = "quickseg_item_archive"
VERSION = 1
MANIFEST = "manifest.json"
_MEMBER_PATTERN = re.compile(r"^views/\d{5}/\d{6}_(image\.jpg|mask\.png)$")
MAX_MANIFEST_BYTES = 256 * 1024 * 1024  # 4800 views take about 3 MB
MAX_VIEW_BYTES = 64 * 1024 * 1024  # a 4096x4096 frame's JPEG or PNG stays well under it
_RECORD_FIELDS = ("camera", "stamp", "fusion_rule", "mask_box", "tutor_box", "final_box", "mask_score",
                  "box_score", "height", "width")


class ArchiveError(ValueError):
    """A file that is not a whole item archive, or one that cannot be written; the message says
    what and where. Nothing was written when it is raised."""


class ArchiveMismatch(ArchiveError):
    """A whole archive whose items the store cannot take as asked (a label it has, a class id it
    uses otherwise); nothing was written."""


@dataclass
class ArchivedView:
    fields: dict  # EncodedRecord's fields but the bytes
    image: str  # tar member names, checked against _MEMBER_PATTERN
    mask: str
    image_size: int
    image_crc: int
    mask_size: int
    mask_crc: int


@dataclass
class ArchivedItem:
    label: str
    class_id: int  # in the store it came from
    views: list[ArchivedView] = field(default_factory=list)


@dataclass
class ExportReport:
    path: Path
    items: list[tuple[str, int, int]]  # label, class id, views
    damaged: int  # views left out: their files no longer match the store's checksums
    size_bytes: int


@dataclass
class ImportedItem:
    label: str
    class_id: int  # in this store
    added: int
    already_there: int  # the same view (camera, time, files) was in the class already


# ---------------------------------------------------------------------------------- export

def export_items(store: ItemStore, path: Path, labels: Optional[Sequence[str]] = None, overwrite: bool = False,
                 show_progress: bool = False) -> ExportReport:
    """Write the store's items (all, or those ``labels`` name) as an archive at ``path``; with
    ``show_progress``, progress lines (views, rate, ETA) on stdout.
    Raises KeyError naming the store's items for a label it does not have, LabelError for a bad
    label, ArchiveError for an existing ``path`` without ``overwrite`` or a disk that refuses
    (no file is left at ``path`` then, and an archive there before is untouched)."""
    path = Path(path)
    if labels:
        chosen = dict(sorted({store.taught_class(label): normalise_label(label) for label in labels}.items()))
    else:
        chosen = store.labels()
    if path.exists() and not overwrite:
        raise ArchiveError(f"'{path}' exists: give another name, or replace it (overwrite)")
    counts = store.count_by_class()
    progress = Progress("exporting", sum(counts.get(c, 0) for c in chosen), unit="views") if show_progress else None
    manifest = {"format": FORMAT, "version": VERSION, "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "source": str(Path(store.root).resolve()), "items": [],
                "forgotten": [{"class_id": c, "label": label, "forgotten_at": at, "images": images}
                              for c, label, at, images in store.forgotten_entries()]}
    report = ExportReport(path, [], 0, 0)
    temp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    done = 0
    try:
        with open(temp, "xb") as file:
            with tarfile.open(fileobj=file, mode="w", format=tarfile.PAX_FORMAT) as tar:
                for item_number, (class_id, label) in enumerate(chosen.items(), start=1):
                    records, damaged = store.encoded_records(class_id)
                    report.damaged += damaged
                    entry = {"label": label, "class_id": class_id, "records": []}
                    for view_number, record in enumerate(records, start=1):
                        stem = f"views/{item_number:05d}/{view_number:06d}"
                        for suffix, data in (("image.jpg", record.image_jpeg), ("mask.png", record.mask_png)):
                            _add_member(tar, f"{stem}_{suffix}", data)
                        entry["records"].append({
                            **{name: getattr(record, name) for name in _RECORD_FIELDS},
                            "image": f"{stem}_image.jpg", "image_size": len(record.image_jpeg),
                            "image_crc": zlib.crc32(record.image_jpeg), "mask": f"{stem}_mask.png",
                            "mask_size": len(record.mask_png), "mask_crc": zlib.crc32(record.mask_png)})
                        done += 1
                        if progress is not None:
                            progress.update(done, extra=label)
                    manifest["items"].append(entry)
                    report.items.append((label, class_id, len(records)))
                _add_member(tar, MANIFEST, json.dumps(manifest, indent=1).encode())
            file.flush()
            os.fsync(file.fileno())
        if overwrite:
            os.replace(temp, path)
        else:  # a link fails where a file appeared meanwhile: never replaced unasked
            os.link(temp, path)
            temp.unlink()
        fsync_directory(path.parent)
    except BaseException as error:
        with contextlib.suppress(OSError):
            temp.unlink(missing_ok=True)
        if isinstance(error, FileExistsError):
            raise ArchiveError(f"'{path}' exists: give another name, or replace it (overwrite)") from None
        if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT):
            raise ArchiveError(f"no space left on the disk for '{path}': no archive was written ({error})") from error
        if isinstance(error, OSError):
            raise ArchiveError(f"cannot write '{path}': {error}") from error
        raise
    report.size_bytes = path.stat().st_size
    if progress is not None:
        progress.update(done, force=True)
    return report


def _add_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), int(time.time()), 0o644
    tar.addfile(info, io.BytesIO(data))


# ---------------------------------------------------------------------------------- reading

class Archive:
    """An item archive opened for reading: its manifest checked, its views read on demand."""

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            self._tar = tarfile.open(self.path, mode="r:")  # uncompressed only: no decompression bomb
            self._members = {member.name: member for member in self._tar.getmembers()}
        except (OSError, EOFError, tarfile.TarError) as error:
            with contextlib.suppress(AttributeError):
                self._tar.close()
            raise ArchiveError(f"cannot read '{self.path}' as an item archive: {error}") from None
        try:
            manifest = self._manifest()
            self.exported_at = str(manifest.get("exported_at", ""))
            self.source = str(manifest.get("source", ""))
            try:
                self.items = _checked_items(manifest.get("items"))
                self.forgotten = _checked_forgotten(manifest.get("forgotten", []))
                both = sorted({i.class_id for i in self.items} & {entry[0] for entry in self.forgotten})
                if both:  # a store never has them so: a restore would stop half-way on them
                    raise ArchiveError(f"{MANIFEST}: class id(s) {both} are both an item's and a forgotten item's")
            except ArchiveError as error:
                raise ArchiveError(f"'{self.path}': {error}") from None
        except BaseException:
            self._tar.close()
            raise

    def __enter__(self) -> "Archive":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._tar.close()

    def _manifest(self) -> dict:
        member = self._members.get(MANIFEST)
        if member is None:
            raise ArchiveError(f"'{self.path}' has no {MANIFEST}: not an item archive, or cut short "
                               "(a copy that did not finish?)")
        data = self._read(member, MAX_MANIFEST_BYTES)
        try:
            manifest = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise ArchiveError(f"'{self.path}': {MANIFEST} is not JSON ({error})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise ArchiveError(f"'{self.path}' is not a {FORMAT} (its {MANIFEST} says otherwise)")
        version = manifest.get("version")
        if not isinstance(version, int) or not 1 <= version <= VERSION:
            raise ArchiveError(f"'{self.path}' is version {version!r} of the format; this code reads 1 to {VERSION}")
        return manifest

    def _read(self, member: tarfile.TarInfo, limit: int) -> bytes:
        if not member.isfile():  # links and devices are never followed
            raise ArchiveError(f"'{self.path}': {member.name} is not a plain file in the archive")
        if member.size > limit:
            raise ArchiveError(f"'{self.path}': {member.name} is {member.size} bytes, more than {limit}")
        try:
            data = self._tar.extractfile(member).read()
        except (OSError, EOFError, tarfile.TarError) as error:
            raise ArchiveError(f"'{self.path}': cannot read {member.name}: {error}") from None
        if len(data) != member.size:
            raise ArchiveError(f"'{self.path}': {member.name} is cut short ({len(data)} of {member.size} bytes)")
        return data

    def item(self, label: str) -> ArchivedItem:
        label = normalise_label(label)
        for item in self.items:
            if item.label == label:
                return item
        held = ", ".join(i.label for i in self.items) or "none"
        raise KeyError(f"no item '{label}' in '{self.path}' (items: {held})")

    def records(self, item: ArchivedItem) -> list[EncodedRecord]:
        """The item's views as the store takes them, each member's size and CRC-32 checked."""
        records = []
        for number, view in enumerate(item.views, start=1):
            files = []
            for name, size, crc in ((view.image, view.image_size, view.image_crc),
                                    (view.mask, view.mask_size, view.mask_crc)):
                member = self._members.get(name)
                if member is None:
                    raise ArchiveError(f"'{self.path}': '{item.label}' view {number}: {name} is missing")
                data = self._read(member, MAX_VIEW_BYTES)
                if len(data) != size or zlib.crc32(data) != crc:
                    raise ArchiveError(f"'{self.path}': '{item.label}' view {number}: {name} is damaged "
                                       "(its size or checksum is not the manifest's)")
                files.append(data)
            records.append(EncodedRecord(**view.fields, image_jpeg=files[0], mask_png=files[1]))
        return records

    def checked_records(self, item: ArchivedItem) -> list[EncodedRecord]:
        """``records``, each also decoded and checked as the store checks what it takes."""
        records = self.records(item)
        for number, record in enumerate(records, start=1):
            try:
                record.decoded(item.label)
            except RecordError as error:
                raise ArchiveError(f"'{self.path}': '{item.label}' view {number}: {error}") from None
        return records


def _checked_items(items) -> list[ArchivedItem]:
    if not isinstance(items, list):
        raise ArchiveError(f"{MANIFEST}: 'items' must be a list")
    checked, labels, ids, members = [], set(), set(), set()
    for number, item in enumerate(items, start=1):
        where = f"{MANIFEST}: item {number}"
        if not isinstance(item, dict) or not isinstance(item.get("records"), list):
            raise ArchiveError(f"{where} must have a label, a class id and a list of records")
        try:
            label = normalise_label(item.get("label"))
        except LabelError as error:
            raise ArchiveError(f"{where}: {error}") from None
        class_id = item.get("class_id")
        if not _is_int(class_id) or not 0 < class_id <= 65535:
            raise ArchiveError(f"{where} ('{label}'): class_id must be an integer in 1..65535, got {class_id!r}")
        if label in labels or class_id in ids:
            raise ArchiveError(f"{where} ('{label}'): its label or class id {class_id} is another item's too")
        labels.add(label)
        ids.add(class_id)
        archived = ArchivedItem(label, class_id)
        for view_number, entry in enumerate(item["records"], start=1):
            archived.views.append(_checked_view(entry, f"{where} ('{label}'), view {view_number}", members))
        checked.append(archived)
    return checked


def _checked_view(entry, where: str, members: set) -> ArchivedView:
    if not isinstance(entry, dict):
        raise ArchiveError(f"{where} must be an object")
    missing = [name for name in (*_RECORD_FIELDS, "image", "mask", "image_size", "image_crc", "mask_size",
                                 "mask_crc") if name not in entry]
    if missing:
        raise ArchiveError(f"{where} lacks {', '.join(missing)}")
    for name in ("image", "mask"):
        member = entry[name]
        # the names are only looked up in the tar, never made paths; still, only this archive's own
        if not isinstance(member, str) or not _MEMBER_PATTERN.match(member) or member in members:
            raise ArchiveError(f"{where}: {name} {member!r} is not a view file of an item archive, or is another's")
        members.add(member)
    for name in ("image_size", "image_crc", "mask_size", "mask_crc", "height", "width"):
        if not _is_int(entry[name]) or entry[name] < 0:
            raise ArchiveError(f"{where}: {name} must be a non-negative integer, got {entry[name]!r}")
    fields = {name: entry[name] for name in _RECORD_FIELDS}
    for name in ("mask_box", "tutor_box", "final_box"):
        if not isinstance(fields[name], list):
            raise ArchiveError(f"{where}: {name} must be a list of 4 integers, got {fields[name]!r}")
        fields[name] = tuple(fields[name])
    for name in ("stamp", "mask_score", "box_score"):
        if not isinstance(fields[name], (int, float)) or isinstance(fields[name], bool) or \
                not math.isfinite(fields[name]):
            raise ArchiveError(f"{where}: {name} must be a finite number, got {fields[name]!r}")
        fields[name] = float(fields[name])
    return ArchivedView(fields, entry["image"], entry["mask"], entry["image_size"], entry["image_crc"],
                        entry["mask_size"], entry["mask_crc"])


def _checked_forgotten(entries) -> list[tuple[int, str, float, int]]:
    if not isinstance(entries, list):
        raise ArchiveError(f"{MANIFEST}: 'forgotten' must be a list")
    checked = []
    for number, entry in enumerate(entries, start=1):
        try:
            values = (entry["class_id"], normalise_label(entry["label"]), float(entry["forgotten_at"]),
                      entry["images"])
        except (TypeError, KeyError, ValueError) as error:
            raise ArchiveError(f"{MANIFEST}: forgotten item {number} is malformed ({error})") from None
        if not _is_int(values[0]) or not 0 < values[0] <= 65535 or not _is_int(values[3]):
            raise ArchiveError(f"{MANIFEST}: forgotten item {number} needs an integer class id and image count")
        checked.append(values)
    return checked


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


# ---------------------------------------------------------------------------------- import

def import_items(store: ItemStore, archive: Archive, labels: Optional[Sequence[str]] = None, merge: bool = False,
                 restore: bool = False, show_progress: bool = False) -> list[ImportedItem]:
    """Take the archive's items (all, or those ``labels`` name) into the store.

    Plainly, each item becomes a new class of this store, with the id the store gives it; an
    item whose label the store has already is refused, or with ``merge`` its views are added to
    that class. With ``restore`` (a backup put back), the items keep the class ids they had and
    the archive's forgotten items stay forgotten here, so a trainer's checkpoints still fit; the
    store must be empty or hold part of the same backup (a restore cut short runs again).

    Everything is checked before anything is written (ArchiveError for a damaged archive,
    ArchiveMismatch for one that does not fit, KeyError for a label it does not hold);
    then each item is stored in one transaction. A view the class holds already is skipped, so
    an import run twice adds nothing the second time. StoreError for a disk that refuses: the
    items stored before it are whole, the one it refused is not there at all."""
    # each item once, however often it is named
    chosen = list({id(item): item for item in map(archive.item, labels)}.values()) if labels else list(archive.items)
    _check_fit(store, archive, chosen, merge, restore)
    total = sum(len(item.views) for item in chosen)
    progress = Progress("checking", total, unit="views") if show_progress else None
    checked = 0
    for item in chosen:  # every view decoded before the first write: a bad archive changes nothing
        archive.checked_records(item)
        checked += len(item.views)
        if progress is not None:
            progress.update(checked, extra=item.label)
    if restore:
        here = store.forgotten()
        store.restore_forgotten([entry for entry in archive.forgotten if here.get(entry[0]) != entry[1]])
    imported = []
    progress = Progress("importing", total, unit="views") if show_progress else None
    done = 0
    for item in chosen:
        class_id, added, skipped = store.add_encoded(item.label, archive.records(item),
                                                     class_id=item.class_id if restore else 0,
                                                     into_existing=merge or restore)
        imported.append(ImportedItem(item.label, class_id, added, skipped))
        done += len(item.views)
        if progress is not None:
            progress.update(done, extra=item.label, force=item is chosen[-1])
    return imported


def _check_fit(store: ItemStore, archive: Archive, chosen: Sequence[ArchivedItem], merge: bool,
               restore: bool) -> None:
    """ArchiveMismatch, before any write, for what the store cannot take as asked."""
    if merge and restore:
        raise ArchiveMismatch("merge and restore do not go together: a restore keeps the archive's class ids")
    here = store.labels()
    ids_here = {label: class_id for class_id, label in here.items()}
    forgotten_here = store.forgotten()
    if not restore:
        taken = [f"'{i.label}' (class {ids_here[i.label]})" for i in chosen if i.label in ids_here]
        if taken and not merge:
            raise ArchiveMismatch(f"this store has {', '.join(taken)} already: import the others only, add these "
                               "views to them (merge), or forget them here first")
        return
    clashes = []
    for item in chosen:
        if item.label in ids_here and ids_here[item.label] != item.class_id:
            clashes.append(f"'{item.label}' is class {ids_here[item.label]} here, {item.class_id} in the archive")
        elif item.label not in ids_here and (item.class_id in here or item.class_id in forgotten_here):
            owner = here.get(item.class_id) or f"{forgotten_here[item.class_id]}, forgotten"
            clashes.append(f"class {item.class_id} ('{item.label}' in the archive) is '{owner}' here")
    for class_id, label, _, _ in archive.forgotten:
        owner = here.get(class_id) or forgotten_here.get(class_id)
        if owner is not None and owner != label:
            clashes.append(f"class {class_id} (forgotten '{label}' in the archive) is '{owner}' here")
    if clashes:
        raise ArchiveMismatch("a restore keeps the archive's class ids, and this store uses them otherwise: "
                           + "; ".join(clashes) + ". Restore into an empty store, or import without restore")
