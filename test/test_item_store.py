"""Item store: exact round trips, stable class ids, safe labels, live readers, SIGKILL at any
instant, a full disk and damaged files, several threads and processes on one folder."""
import errno
import logging
import os
import random
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from quickseg_ros import item_store
from quickseg_ros.item_store import (AnnotatedRecord, ItemStore, LabelError, RecordError, StoreError,
                                     normalise_label)

TEST_DIR = Path(__file__).resolve().parent
LABELS = ("duct_tape", "crayons", "composition_book")

# A writer in its own interpreter: adds records first..first+count-1, then exits.
WRITER = f"""
import sys, time
sys.path.insert(0, {str(TEST_DIR)!r})
from test_item_store import make_record
from quickseg_ros.item_store import ItemStore
root, first, count, pause = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
with ItemStore(root) as store:
    print("ready", flush=True)
    for index in range(first, first + count):
        store.add(make_record(index))
        time.sleep(pause)
"""


def make_record(index: int, height: int = 48, width: int = 64, label: str = "") -> AnnotatedRecord:
    """A record whose every field follows from its index (stamp = index + 0.25)."""
    # Smooth colours that follow from the index: stored as JPEG, they come back within a grey level or two.
    ys, xs = np.mgrid[0:height, 0:width]
    image = np.stack([(xs * 255 // max(1, width - 1) + 17 * index) % 256, ys * 255 // max(1, height - 1),
                      np.full_like(xs, (53 * index) % 256)], axis=2).astype(np.uint8)
    mask = np.zeros((height, width), np.uint8)
    x, y = index % (width // 2), index % (height // 2)
    mask[y:y + height // 2, x:x + width // 2] = 255
    box = (x, y, width // 2, height // 2)
    return AnnotatedRecord(image=image, mask=mask, mask_box=box, tutor_box=(x + 1, y, width // 2, height // 2 - 1),
                           final_box=box, fusion_rule=("box_b", "intersection", "box_m")[index % 3],
                           label=label or LABELS[index % len(LABELS)], camera=f"cam{index % 5}",
                           stamp=index + 0.25, mask_score=(index % 100) / 100, box_score=(index % 7) / 7)


def assert_is_record(loaded: AnnotatedRecord, index: int) -> None:
    expected = make_record(index, *loaded.mask.shape)
    assert loaded.image.shape == expected.image.shape
    difference = np.abs(loaded.image.astype(int) - expected.image.astype(int))
    assert difference.mean() < 4.0, "the image is JPEG quality 95: close to, not equal to, what was stored"
    np.testing.assert_array_equal(loaded.mask, expected.mask)  # masks are lossless
    assert loaded.image.dtype == np.uint8 and loaded.mask.dtype == np.uint8
    for field in ("mask_box", "tutor_box", "final_box", "fusion_rule", "label", "camera", "stamp",
                  "mask_score", "box_score"):
        assert getattr(loaded, field) == getattr(expected, field), field
    assert loaded.record_id > 0 and loaded.class_id > 0


def index_of(record: AnnotatedRecord) -> int:
    return int(record.stamp)


def store_files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in (root / "files").rglob("*") if p.is_file())


@pytest.fixture
def store(tmp_path):
    with ItemStore(tmp_path / "store") as opened:
        yield opened


# ------------------------------------------------------------------------- labels

@pytest.mark.parametrize("text, expected", [
    ("Duct Tape", "duct_tape"), ("  crayons-box \n", "crayons_box"), ("item.v2", "item.v2"),
    ("3M_Tape", "3m_tape"), ("a" * 64, "a" * 64)])
def test_labels_are_normalised(text, expected):
    assert normalise_label(text) == expected


@pytest.mark.parametrize("text, message", [
    ("../../x", "path-like"), ("/etc/passwd", "path-like"), ("a/b", "path-like"), ("a\\b", "path-like"),
    ("..", "path-like"), ("", "empty label"), (" \t\n ", "only whitespace"),
    ("x" * 10240, "too long: 10240 characters, at most 64"), ("a" * 65, "too long: 65 characters"),
    ("tape\x00.png", "NUL byte"), ("café", "non-ASCII characters 'é'"), ("tape 📦", "non-ASCII"),
    ("\u212aelvin", "non-ASCII"),  # KELVIN SIGN, which lower() would turn into an ASCII 'k'
    ("tape!", "characters other than a-z, 0-9"), ("tape\tbox", "characters other than"),
    (".hidden", "start with a letter or digit"), ("_tape", "start with a letter or digit"),
    (42, "must be a string")])
def test_bad_labels_are_refused_with_their_reason(text, message):
    with pytest.raises(LabelError, match="label") as caught:
        normalise_label(text)
    assert message in str(caught.value)
    assert isinstance(caught.value, ValueError)
    assert len(str(caught.value)) < 200  # a 10 kB label is not echoed back


def test_store_refuses_bad_labels_and_never_uses_labels_in_paths(store):
    with pytest.raises(LabelError, match="path-like"):
        store.add(make_record(0, label="../../etc/x"))
    with pytest.raises(LabelError):
        store.class_id_for("/etc/passwd")
    stored = store.add(make_record(1, label="Duct Tape"))
    assert stored.label == "duct_tape"
    assert store.labels() == {1: "duct_tape"}
    assert store_files(store.root) == ["files/00001/00000001_image.jpg", "files/00001/00000001_mask.png"]


# ------------------------------------------------------------------------- records

def test_records_round_trip(store):
    stored = [store.add(make_record(index)) for index in range(5)]
    assert [r.record_id for r in stored] == [1, 2, 3, 4, 5]
    assert [r.class_id for r in stored] == [1, 2, 3, 1, 2]  # in order of first teaching
    loaded = store.load_all()
    assert [r.record_id for r in loaded] == [1, 2, 3, 4, 5]
    for record in loaded:
        assert_is_record(record, index_of(record))
    assert store.count_by_class() == {1: 2, 2: 2, 3: 1}
    assert store.labels() == {1: "duct_tape", 2: "crayons", 3: "composition_book"}
    assert len(store) == 5
    with sqlite3.connect(store.db_path) as db:  # WAL is a property of the database file
        assert db.execute("PRAGMA journal_mode").fetchone() == ("wal",)


def test_class_and_record_ids_are_stable_across_restarts(tmp_path):
    with ItemStore(tmp_path) as store:
        assert store.class_id_for("Crayons") == 1
        assert store.class_id_for("duct tape") == 2
        store.add(make_record(0, label="crayons"))
        with pytest.raises(KeyError, match="no class for label 'glue'"):
            store.class_id_for("glue", create=False)
        assert store.count_by_class() == {1: 1, 2: 0}
    with ItemStore(tmp_path) as store:
        assert store.class_id_for("duct_tape", create=False) == 2
        assert store.class_id_for("glue") == 3
        assert store.add(make_record(1, label="glue")).record_id == 2
        assert store.labels() == {1: "crayons", 2: "duct_tape", 3: "glue"}


def test_load_all_scales_down_to_max_size(store):
    store.add(make_record(4, height=96, width=128))
    [small] = store.load_all(max_size=64)
    assert small.image.shape == (48, 64, 3) and small.mask.shape == (48, 64)
    assert set(np.unique(small.mask)) <= {0, 255}
    assert small.mask_box == (2, 2, 32, 24)  # (4, 4, 64, 48) halved
    [full] = store.load_all(max_size=1000)
    assert_is_record(full, 4)
    with pytest.raises(ValueError, match="max_size"):
        store.load_all(max_size=0)
    with pytest.raises(ValueError, match="last_record_id"):
        store.new_records_since(-1)


def _with(**changes):
    record = make_record(0)
    for name, value in changes.items():
        setattr(record, name, value)
    return record


@pytest.mark.parametrize("record, message", [
    (_with(image=np.zeros((48, 64, 3), np.float32)), "image must be an HxWx3 uint8"),
    (_with(image=np.zeros((48, 64), np.uint8)), "image must be an HxWx3 uint8"),
    (_with(mask=np.zeros((48, 63), np.uint8)), "mask must be an HxW uint8 array of the image's size 48x64"),
    (_with(mask=np.full((48, 64), 7, np.uint8)), "mask values must be 0 or 255, found 7"),
    (_with(mask_box=(1, 2, 3)), "mask_box must be 4 integers"),
    (_with(final_box=(1.5, 2, 3, 4)), "final_box must be 4 integers"),
    (_with(tutor_box=(0, 0, -1, 4)), "tutor_box width and height must not be negative"),
    (_with(fusion_rule="union"), "fusion_rule must be one of box_b, intersection, box_m"),
    (_with(mask_score=float("nan")), "mask_score must be a finite number"),
    (_with(box_score=1.5), "box_score must be in [0, 1]"),
    (_with(camera=""), "camera must be a non-empty name"),
    (_with(class_id=7), "class_id 7 does not match label 'duct_tape', which has class id 1"),
    ("not a record", "expected an AnnotatedRecord")])
def test_malformed_records_are_refused_and_nothing_is_kept(store, record, message):
    with pytest.raises(RecordError) as caught:
        store.add(record)
    assert message in str(caught.value)
    assert len(store) == 0 and store.labels() == {}
    assert store_files(store.root) == []


# ------------------------------------------------------------------------- live readers

def test_second_instance_sees_new_records_without_reopening(tmp_path):
    with ItemStore(tmp_path) as writer, ItemStore(tmp_path) as reader:
        assert reader.new_records_since(0) == []
        writer.add(make_record(0))
        writer.add(make_record(1))
        first = reader.new_records_since(0)
        assert [r.record_id for r in first] == [1, 2]
        writer.add(make_record(2))
        [third] = reader.new_records_since(first[-1].record_id)
        assert third.record_id == 3
        assert_is_record(third, 2)
        assert reader.labels() == {1: "duct_tape", 2: "crayons", 3: "composition_book"}
        assert reader.new_records_since(3) == []


def test_a_live_reader_marks_the_newest_record_and_skips_frames_it_has_without_reading_them(tmp_path, monkeypatch):
    with ItemStore(tmp_path) as writer, ItemStore(tmp_path) as reader:
        assert reader.last_record_id() == 0
        for k in range(4):
            writer.add(make_record(k))
        newest = reader.last_record_id()
        writer.add(make_record(4))  # lands after the mark: the next poll's
        decoded = []
        real_read = item_store._read_file
        monkeypatch.setattr(item_store, "_read_file", lambda path, *a: decoded.append(path.name) or real_read(path, *a))
        had = {("cam1", 1.25), ("cam3", 3.25)}  # frames 1 and 3 came as messages already
        polled = reader.new_records_since(0, through=newest, skip=lambda camera, stamp: (camera, stamp) in had)
        assert [index_of(r) for r in polled] == [0, 2]
        assert sorted(decoded) == ["00000001_image.jpg", "00000001_mask.png", "00000003_image.jpg", "00000003_mask.png"]
        assert [index_of(r) for r in reader.new_records_since(newest)] == [4]
        # the poll's mark passes the skipped records: the next poll reads only what is new
        polled, mark = reader.poll_new_records(0, skip=lambda camera, stamp: (camera, stamp) in had)
        assert [index_of(r) for r in polled] == [0, 2, 4] and mark == 5
        assert reader.poll_new_records(mark) == ([], 5)
        with pytest.raises(ValueError, match="through must be a non-negative integer"):
            reader.new_records_since(0, through=-1)


def test_forgotten_items_restored_from_another_store_keep_their_ids_out_of_use(tmp_path):
    with ItemStore(tmp_path) as store:
        store.restore_forgotten([(7, "crayons", 1.5e9, 60)])
        assert store.forgotten() == {7: "crayons"} and not store.is_empty()
        assert store.class_id_for("windex") == 8, "never a forgotten id"
        with pytest.raises(RecordError, match=r"class id 8 \('glue'\) is 'windex' here"):
            store.restore_forgotten([(8, "glue", 1.5e9, 3)])
        assert store.forgotten() == {7: "crayons"}


def test_reader_polls_a_writer_process(tmp_path):
    count = 15
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path), "100", str(count), "0.02"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "ready"
        with ItemStore(tmp_path) as reader:
            seen: list[AnnotatedRecord] = []
            deadline = time.monotonic() + 20
            while len(seen) < count and time.monotonic() < deadline:
                seen += reader.new_records_since(seen[-1].record_id if seen else 0)
                time.sleep(0.01)
        assert writer.wait(timeout=20) == 0, writer.stderr.read()
    finally:
        writer.kill()
        writer.wait()
    assert [r.record_id for r in seen] == list(range(1, count + 1))  # each once, in order
    for record in seen:
        assert_is_record(record, index_of(record))


# ------------------------------------------------------------------------- crashes and damage

def test_sigkill_at_random_instants_leaves_only_whole_records(tmp_path):
    chooser = random.Random(20170728)
    had_leftovers = 0
    for kill in range(10):
        writer = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path), str(kill * 1000), "1000", "0"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert writer.stdout.readline().strip() == "ready", writer.stderr.read()
        time.sleep(chooser.uniform(0.0, 0.15))
        writer.send_signal(signal.SIGKILL)
        writer.communicate()
        assert writer.returncode == -signal.SIGKILL
        had_leftovers += any(p.name.endswith(".tmp") for p in (tmp_path / "files").rglob("*"))
        with ItemStore(tmp_path) as store:
            assert not [p for p in (tmp_path / "files").rglob("*.tmp")]
            records = store.load_all()
            assert len(records) == len(store)  # no row without its whole files
            expected_files = {f"files/{r.class_id:05d}/{r.record_id:08d}_{kind}"
                              for r in records for kind in ("image.jpg", "mask.png")}
            assert set(store_files(tmp_path)) == expected_files  # no file without its row
            for record in records:
                assert_is_record(record, index_of(record))
            assert sum(store.count_by_class().values()) == len(records)
    assert len(records) >= 10
    print(f"{len(records)} records survived 10 kills; {had_leftovers} kills left temp files to clean up")


def test_open_removes_leftovers_of_interrupted_writes(tmp_path):
    with ItemStore(tmp_path) as store:
        store.add(make_record(0))
        store.add(make_record(3))
    class_dir = tmp_path / "files" / "00001"
    leftovers = [class_dir / ".00000003_image.jpg.1234-abcd.tmp", class_dir / "00000003_image.jpg",
                 class_dir / "00000003_mask.png", tmp_path / "files" / "00007" / "00000004_mask.png"]
    leftovers[-1].parent.mkdir()
    for path in leftovers:
        path.write_bytes(b"partial")
    unrelated = class_dir / "notes.txt"
    unrelated.write_text("not the store's")
    with ItemStore(tmp_path) as store:
        assert not any(path.exists() for path in leftovers)
        assert unrelated.exists()
        assert [index_of(r) for r in store.load_all()] == [0, 3]


def test_damaged_files_are_skipped_with_one_warning(store, caplog):
    for index in range(4):
        store.add(make_record(index, label="crayons"))
    class_dir = store.root / "files" / "00001"
    image_1 = class_dir / "00000001_image.jpg"
    image_1.write_bytes(image_1.read_bytes()[:-100])  # truncated
    (class_dir / "00000002_mask.png").unlink()  # missing
    image_3 = class_dir / "00000003_image.jpg"
    data = bytearray(image_3.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte, same size
    image_3.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="quickseg_ros.item_store"):
        assert [r.record_id for r in store.load_all()] == [4]
        assert [r.record_id for r in store.new_records_since(0)] == [4]
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 3  # once per damaged record, not once per load
    assert all("skipping damaged record" in w for w in warnings)
    assert any("00000002_mask.png" in w for w in warnings)


class _FullDiskAtInsert:
    """Stands in for the store's sqlite3 connection; the record's INSERT finds the disk full."""

    def __init__(self, db):
        self._db = db

    def __getattr__(self, name):
        return getattr(self._db, name)

    def execute(self, sql, *args):
        if sql.startswith("INSERT INTO records"):
            error = sqlite3.OperationalError("database or disk is full")
            error.sqlite_errorcode = sqlite3.SQLITE_FULL
            raise error
        return self._db.execute(sql, *args)


@pytest.mark.parametrize("full_at", ["image", "mask", "database"])
def test_full_disk_fails_clearly_and_keeps_the_store_whole(store, monkeypatch, full_at):
    store.add(make_record(0))
    before = store_files(store.root)
    real_write_all = item_store._write_all
    calls = []

    def write_until_the_disk_is_full(fd, data):
        calls.append(fd)
        if len(calls) == ("image", "mask").index(full_at) + 1:
            os.write(fd, data[:len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")
        real_write_all(fd, data)

    if full_at == "database":
        monkeypatch.setattr(store, "_db", _FullDiskAtInsert(store._db))
    else:
        monkeypatch.setattr(item_store, "_write_all", write_until_the_disk_is_full)
    with pytest.raises(StoreError) as caught:
        store.add(make_record(1))  # also a new label: its class must not be kept either
    message = str(caught.value)
    assert "no space left on the disk" in message
    expected_path = store.db_path if full_at == "database" else store.root / "files" / "00002"
    assert str(expected_path) in message
    assert store_files(store.root) == before  # no partial or temp file
    monkeypatch.undo()
    assert len(store) == 1 and store.labels() == {1: "duct_tape"}
    assert store.add(make_record(1)).record_id == 2  # works again once there is space
    for record in store.load_all():
        assert_is_record(record, index_of(record))


def test_lost_database_does_not_cost_the_images(tmp_path):
    with ItemStore(tmp_path) as store:
        store.add(make_record(0))
    files = store_files(tmp_path)
    for path in tmp_path.glob("items.sqlite3*"):
        path.unlink()
    with pytest.raises(StoreError, match="holds records but .*items.sqlite3 is new"):
        ItemStore(tmp_path)
    assert store_files(tmp_path) == files


def test_unusable_folder_gives_store_error(tmp_path):
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(StoreError, match="a_file"):
        ItemStore(tmp_path / "a_file")


# ------------------------------------------------------------------------- threads

def test_threads_and_two_instances_write_at_once(tmp_path):
    stores = [ItemStore(tmp_path), ItemStore(tmp_path)]
    errors: list[BaseException] = []

    def write(worker: int):
        try:
            for index in range(worker * 100, worker * 100 + 8):
                stored = stores[worker % 2].add(make_record(index))
                assert stored.class_id == stores[worker % 2].class_id_for(LABELS[index % 3])
        except BaseException as error:  # reported by the main thread
            errors.append(error)

    threads = [threading.Thread(target=write, args=(worker,)) for worker in range(4)]
    for thread in threads:
        thread.start()
    polled: list[AnnotatedRecord] = []
    while any(thread.is_alive() for thread in threads):
        polled += stores[0].new_records_since(polled[-1].record_id if polled else 0)
        time.sleep(0.005)
    for thread in threads:
        thread.join()
    polled += stores[0].new_records_since(polled[-1].record_id if polled else 0)
    assert not errors, errors
    assert [r.record_id for r in polled] == list(range(1, 33))
    assert sorted(index_of(r) for r in stores[1].load_all()) == sorted(
        i for worker in range(4) for i in range(worker * 100, worker * 100 + 8))
    assert sorted(stores[0].labels().values()) == sorted(LABELS)
    assert sum(stores[1].count_by_class().values()) == 32
    for opened in stores:
        opened.close()


# ------------------------------------------------------------------------- forgetting

def test_a_forgotten_item_leaves_the_index_and_the_disk_and_its_id_is_never_given_again(tmp_path):
    with ItemStore(tmp_path) as store, ItemStore(tmp_path) as reader:  # a live reader: the clutter generator
        for index in range(6):
            store.add(make_record(index))
        assert store.forget("Crayons") == (2, 2)
        assert store.labels() == {1: "duct_tape", 3: "composition_book"}
        assert store.forgotten() == reader.forgotten() == {2: "crayons"}
        assert [index_of(r) for r in reader.load_all()] == [0, 2, 3, 5]
        assert store.count_by_class() == {1: 2, 3: 2} and len(store) == 4
        assert not (tmp_path / "files" / "00002").exists()
        assert all(not name.startswith("files/00002") for name in store_files(tmp_path))
    with ItemStore(tmp_path) as store:
        assert store.forgotten() == {2: "crayons"}
        assert store.class_id_for("crayons") == 4  # taught again: a new class
        assert store.add(make_record(7, label="crayons")).class_id == 4
        assert store.labels() == {1: "duct_tape", 3: "composition_book", 4: "crayons"}


def test_forgetting_an_unknown_or_bad_label_is_refused_and_changes_nothing(store):
    store.add(make_record(0))
    store.add(make_record(1))
    with pytest.raises(KeyError, match=r"no item 'glue' \(items: duct_tape, crayons\)"):
        store.forget("glue")
    with pytest.raises(LabelError, match="path-like"):
        store.forget("../crayons")
    assert store.forget("crayons") == (2, 1)
    with pytest.raises(KeyError, match=r"no item 'crayons' \(items: duct_tape\)"):
        store.forget("crayons")
    assert store.forgotten() == {2: "crayons"} and store.labels() == {1: "duct_tape"}


def test_a_frame_of_a_forgotten_item_still_being_annotated_is_refused_and_leaves_nothing(store, tmp_path):
    store.add(make_record(1))  # crayons, class 1
    store.forget("crayons")
    late = make_record(4, label="crayons")
    late.class_id = 1
    with pytest.raises(RecordError, match=r"class 1 \('crayons'\) was forgotten"):
        store.add(late)
    assert len(store) == 0 and store.labels() == {} and store_files(store.root) == []


class _Killed(BaseException):
    """A process killed outright: nothing after it runs."""


def test_a_forget_killed_after_its_commit_is_finished_by_the_next_opening(tmp_path, monkeypatch):
    with ItemStore(tmp_path) as store:
        for index in range(4):
            store.add(make_record(index))
        before = store_files(tmp_path)

        def killed(self, missing_ok=False):
            raise _Killed()
        monkeypatch.setattr(Path, "unlink", killed)
        with pytest.raises(_Killed):
            store.forget("duct_tape")
        monkeypatch.undo()
        assert store_files(tmp_path) == before  # the files are still there: the kill came first
    with ItemStore(tmp_path) as store:
        assert store.forgotten() == {1: "duct_tape"}
        assert all(not name.startswith("files/00001/") for name in store_files(tmp_path))
        assert [index_of(r) for r in store.load_all()] == [1, 2]


def test_a_renamed_item_keeps_its_class_id_and_records_and_another_items_label_is_refused(tmp_path):
    with ItemStore(tmp_path) as store, ItemStore(tmp_path) as reader:
        for index in range(4):
            store.add(make_record(index))
        assert store.rename("crayons", "Crayon Box") == 2
        assert reader.labels() == {1: "duct_tape", 2: "crayon_box", 3: "composition_book"}
        assert [(r.label, index_of(r)) for r in reader.load_class(2)] == [("crayon_box", 1)]
        with pytest.raises(LabelError, match=r"'duct_tape' is already an item \(class 1\)"):
            store.rename("crayon_box", "duct tape")
        with pytest.raises(LabelError, match="'crayon_box' has that label already"):
            store.rename("crayon_box", "crayon_box")
        with pytest.raises(KeyError, match="no item 'crayons'"):
            store.rename("crayons", "anything")
        with pytest.raises(LabelError, match="path-like"):
            store.rename("crayon_box", "../x")
        # the old name is free again: a new class
        assert store.class_id_for("crayons") == 4
        assert store.add(make_record(8, label="crayon_box")).class_id == 2
    with ItemStore(tmp_path) as store:
        assert store.labels() == {1: "duct_tape", 2: "crayon_box", 3: "composition_book", 4: "crayons"}
        assert store.count_by_class() == {1: 2, 2: 2, 3: 1, 4: 0}
