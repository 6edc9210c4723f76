"""Item archives: a backup restored exactly (class ids, forgotten items, the views' bytes), items
given to another cell's store (new ids, a name it has refused or merged, an import run twice
adding nothing), damaged and hostile archives refused with nothing written, a full disk and a kill
leaving whole items and no half archive, the shell tool's exit status, a running trainer taking
an imported item's views from the store, and a running annotator publishing the item table anew."""
import io
import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from test_faults import small_disk  # noqa: F401 (a fixture)
from test_item_store import make_record, store_files
from quickseg_ros.item_archive import MANIFEST, Archive, ArchiveError, ArchiveMismatch, export_items, import_items
from quickseg_ros.item_store import ItemStore, StoreError

TEST_DIR = Path(__file__).resolve().parent
BIN = Path(sys.executable).parent


def taught_store(root: Path, views_per_item: int = 6, size=(48, 64)) -> ItemStore:
    """duct_tape (class 1), crayons (2, then forgotten), composition_book (3), windex (4)."""
    store = ItemStore(root)
    for label in ("duct_tape", "crayons", "composition_book", "windex"):
        for k in range(views_per_item):
            store.add(make_record(len(store) + k * 3, *size, label=label))
    store.forget("crayons")
    return store


def contents(store: ItemStore) -> dict:
    """Each item's views as the store holds them: fields and bytes, in record order."""
    return {label: store.encoded_records(class_id)[0] for class_id, label in store.labels().items()}


def test_a_backup_restores_the_store_as_it_was(tmp_path):
    with taught_store(tmp_path / "cell") as cell:
        report = export_items(cell, tmp_path / "backup.tar")
        assert report.items == [("duct_tape", 1, 6), ("composition_book", 3, 6), ("windex", 4, 6)]
        assert report.damaged == 0 and report.size_bytes == (tmp_path / "backup.tar").stat().st_size
        expected, forgotten = contents(cell), cell.forgotten_entries()
    with Archive(tmp_path / "backup.tar") as archive, ItemStore(tmp_path / "restored") as restored:
        imported = import_items(restored, archive, restore=True)
        assert [(i.label, i.class_id, i.added, i.already_there) for i in imported] == [
            ("duct_tape", 1, 6, 0), ("composition_book", 3, 6, 0), ("windex", 4, 6, 0)]
        assert restored.labels() == {1: "duct_tape", 3: "composition_book", 4: "windex"}
        assert restored.forgotten_entries() == forgotten
        assert contents(restored) == expected, "the same fields and the same bytes: no second JPEG encoding"
        # a restore run again (one cut short is) adds nothing; the ids stay never given again
        assert [i.added for i in import_items(restored, archive, restore=True)] == [0, 0, 0]
        assert restored.class_id_for("expo_eraser") == 5
        restored.add(make_record(99, label="crayons"))  # taught again after the forget: a new class
        assert restored.taught_class("crayons") == 6
    with ItemStore(tmp_path / "restored") as reopened:  # and all of it durable
        assert len(reopened) == 19 and reopened.labels()[4] == "windex"


def test_another_cell_takes_the_items_under_its_own_ids_and_refuses_or_merges_a_name_it_has(tmp_path):
    with taught_store(tmp_path / "a") as a:
        export_items(a, tmp_path / "a.tar")
        a_windex = contents(a)["windex"]
    with ItemStore(tmp_path / "b") as b, Archive(tmp_path / "a.tar") as archive:
        for k in range(3):
            b.add(make_record(200 + k, label="windex"))
        before_files, before = store_files(b.root), contents(b)
        with pytest.raises(ArchiveMismatch, match=r"this store has 'windex' \(class 1\) already: import the others "
                                                  r"only, add these views to them \(merge\), or forget them here"):
            import_items(b, archive)
        with pytest.raises(ArchiveMismatch, match="'windex' is class 1 here, 4 in the archive.*empty store"):
            import_items(b, archive, restore=True)
        with pytest.raises(KeyError, match=r"no item 'expo_eraser' in .*a.tar' \(items: duct_tape, "
                                           r"composition_book, windex\)"):
            import_items(b, archive, ["expo_eraser"])
        assert store_files(b.root) == before_files and contents(b) == before, "refused: nothing written"
        imported = import_items(b, archive, ["Duct Tape", "composition_book", "duct_tape"])  # each once
        assert [(i.label, i.class_id, i.added) for i in imported] == [("duct_tape", 2, 6), ("composition_book", 3, 6)]
        merged = import_items(b, archive, ["windex"], merge=True)
        assert [(i.class_id, i.added, i.already_there) for i in merged] == [(1, 6, 0)]
        assert contents(b)["windex"] == before["windex"] + a_windex
        again = import_items(b, archive, merge=True)  # everything there already
        assert [(i.added, i.already_there) for i in again] == [(0, 6)] * 3
        assert len(b) == 21 and b.forgotten() == {}, "a plain import does not take the other cell's forgotten ids"
        records = b.load_class(2)  # the views read back as records of this store
        assert [r.label for r in records] == ["duct_tape"] * 6 and records[0].image.shape == (48, 64, 3)


def test_export_of_some_items_and_its_refusals(tmp_path):
    with taught_store(tmp_path / "a") as a:
        report = export_items(a, tmp_path / "two.tar", ["windex", "Duct Tape"])
        assert report.items == [("duct_tape", 1, 6), ("windex", 4, 6)]
        with pytest.raises(ArchiveError, match="two.tar' exists: give another name, or replace it"):
            export_items(a, tmp_path / "two.tar")
        with pytest.raises(KeyError, match=r"no item 'crayons' \(items: duct_tape, composition_book, windex\)"):
            export_items(a, tmp_path / "three.tar", ["crayons"])  # forgotten
        assert not (tmp_path / "three.tar").exists()
        export_items(a, tmp_path / "two.tar", ["composition_book"], overwrite=True)
    with Archive(tmp_path / "two.tar") as archive:
        assert [i.label for i in archive.items] == ["composition_book"] and archive.forgotten[0][:2] == (2, "crayons")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "two.tar"], "no temp file left"


def test_an_export_leaves_out_damaged_views_and_says_so_and_an_unwritable_place_is_refused(tmp_path):
    with taught_store(tmp_path / "a") as a:
        damaged_file = sorted((a.root / "files" / "00004").glob("*_image.jpg"))[2]
        damaged_file.write_bytes(damaged_file.read_bytes()[:-10])  # altered from outside: its CRC tells
        report = export_items(a, tmp_path / "a.tar")
        assert report.damaged == 1 and report.items[-1] == ("windex", 4, 5)
        with pytest.raises(ArchiveError, match="cannot write '.*no_such_folder/a.tar'"):
            export_items(a, tmp_path / "no_such_folder" / "a.tar")
    with Archive(tmp_path / "a.tar") as archive:
        assert len(archive.checked_records(archive.item("windex"))) == 5
    told = items_tool("export", "--store", tmp_path / "a", "-o", tmp_path / "b.tar")
    assert told.returncode == 0 and "1 damaged view(s) left out" in told.stdout, told.stdout


# ------------------------------------------------------------------------ damaged archives

def members(path: Path) -> dict[str, bytes]:
    with tarfile.open(path) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers()}


def write_tar(path: Path, files: dict, manifest: dict | None = None, extra=()) -> Path:
    with tarfile.open(path, "w") as tar:
        for name, data in files.items():
            if name == MANIFEST and manifest is not None:
                data = json.dumps(manifest).encode()
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        for info in extra:
            tar.addfile(info)
    return path


def damaged(kind: str, good: Path, out: Path) -> Path:
    files = members(good)
    manifest = json.loads(files[MANIFEST])
    view = manifest["items"][1]["records"][2]  # composition_book's third view
    if kind == "not a tar":
        out.write_bytes(os.urandom(5000))
    elif kind == "cut short":
        out.write_bytes(good.read_bytes()[:len(good.read_bytes()) // 2])
    elif kind == "no manifest":
        write_tar(out, {k: v for k, v in files.items() if k != MANIFEST})
    elif kind == "a flipped byte":
        data = bytearray(files[view["image"]])
        data[len(data) // 2] ^= 0x40
        files[view["image"]] = bytes(data)
        write_tar(out, files)
    elif kind == "a path-like label":
        manifest["items"][0]["label"] = "../../etc"
        write_tar(out, files, manifest)
    elif kind == "a path as a member name":
        view["mask"] = "../../store/items.sqlite3"
        write_tar(out, files, manifest)
    elif kind == "a link as a view":
        link = tarfile.TarInfo(view["image"])
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        write_tar(out, {k: v for k, v in files.items() if k != view["image"]}, extra=[link])
    elif kind == "a view of another size":  # a whole JPEG, its size and CRC in the manifest: decoding tells
        data = cv2.imencode(".jpg", np.zeros((20, 30, 3), np.uint8))[1].tobytes()
        files[view["image"]] = data
        view.update(image_size=len(data), image_crc=__import__("zlib").crc32(data))
        write_tar(out, files, manifest)
    elif kind == "a mask that is not 0/255":
        data = cv2.imencode(".png", np.full((48, 64), 7, np.uint8))[1].tobytes()
        files[view["mask"]] = data
        view.update(mask_size=len(data), mask_crc=__import__("zlib").crc32(data))
        write_tar(out, files, manifest)
    elif kind == "a score out of range":
        view["mask_score"] = 3.5
        write_tar(out, files, manifest)
    elif kind == "an item's id also forgotten":
        manifest["forgotten"][0]["class_id"] = manifest["items"][0]["class_id"]
        write_tar(out, files, manifest)
    elif kind == "a newer format":
        manifest["version"] = 2
        write_tar(out, files, manifest)
    return out


@pytest.mark.parametrize("kind, message", [
    ("not a tar", "cannot read .* as an item archive"),
    ("cut short", "cut short|cannot read|has no manifest.json"),
    ("no manifest", "has no manifest.json: not an item archive, or cut short"),
    ("a flipped byte", "'composition_book' view 3: views/00002/000003_image.jpg is damaged"),
    ("a path-like label", "item 1: label is path-like"),
    ("a path as a member name", "mask '../../store/items.sqlite3' is not a view file of an item archive"),
    ("a link as a view", "views/00002/000003_image.jpg is not a plain file in the archive"),
    ("a view of another size", "'composition_book' view 3: the image does not decode to a 64x48 colour image"),
    ("a mask that is not 0/255", "'composition_book' view 3: mask values must be 0 or 255, found 7"),
    ("a score out of range", r"'composition_book' view 3: mask_score must be in \[0, 1\], got 3.5"),
    ("a newer format", "is version 2 of the format; this code reads 1 to 1"),
    ("an item's id also forgotten", r"class id\(s\) \[1\] are both an item's and a forgotten item's"),
])
def test_a_damaged_or_hostile_archive_is_refused_and_nothing_is_written(tmp_path, kind, message):
    with taught_store(tmp_path / "a") as a:
        export_items(a, tmp_path / "good.tar")
    bad = damaged(kind, tmp_path / "good.tar", tmp_path / "bad.tar")
    with ItemStore(tmp_path / "b") as b:
        b.add(make_record(500, label="windex"))
        before_files, before = store_files(b.root), contents(b)
        with pytest.raises(ArchiveError, match=message):
            with Archive(bad) as archive:
                import_items(b, archive, merge=True)
        assert store_files(b.root) == before_files and contents(b) == before and b.forgotten() == {}
    assert not (tmp_path / "etc").exists() and sorted(p.name for p in tmp_path.iterdir()) == [
        "a", "b", "bad.tar", "good.tar"], "nothing written outside the store either"


# ------------------------------------------------------------------------ full disk, kill

def test_a_full_disk_leaves_no_half_archive_and_whole_items_only(tmp_path, small_disk):  # noqa: F811
    noise = np.random.default_rng(0)
    with ItemStore(tmp_path / "big") as big:  # noise does not compress: a 640x480 view is about 400 kB
        for k in range(20):
            record = make_record(k, 480, 640, label=f"item_{k // 5}")
            record.image = noise.integers(0, 256, record.image.shape, np.uint8)
            big.add(record)
        (small_disk / "old.tar").write_bytes(b"an archive written before")
        with pytest.raises(ArchiveError, match="no space left on the disk for .*full.tar': no archive was written"):
            export_items(big, small_disk / "full.tar")
        assert sorted(p.name for p in small_disk.iterdir()) == ["old.tar"], "no half archive, no temp file"
        assert (small_disk / "old.tar").read_bytes() == b"an archive written before"
        export_items(big, tmp_path / "big.tar")
        sizes = {label: len(records) for label, records in contents(big).items()}
    (small_disk / "old.tar").unlink()
    with Archive(tmp_path / "big.tar") as archive, ItemStore(small_disk / "store") as store:
        with pytest.raises(StoreError, match="no space left on the disk"):
            import_items(store, archive)
        kept = {label: len(records) for label, records in contents(store).items()}
        assert kept and all(kept[label] == sizes[label] for label in kept), kept
        assert len(kept) < len(sizes) and len(store) == sum(kept.values())
    assert not [p for p in small_disk.rglob("*") if p.name.endswith(".tmp")]


IMPORTER = """
import sys
from quickseg_ros.item_archive import Archive, import_items
from quickseg_ros.item_store import ItemStore
with Archive(sys.argv[1]) as archive, ItemStore(sys.argv[2]) as store:
    print("ready", flush=True)
    import_items(store, archive)
"""


def test_an_import_killed_at_any_instant_keeps_whole_items(tmp_path):
    with ItemStore(tmp_path / "a") as a:
        for k in range(120):
            a.add(make_record(k, 240, 320, label=f"item_{k // 20}"))
        export_items(a, tmp_path / "a.tar")
    rng = np.random.default_rng(1)
    outcomes = set()
    for trial in range(6):
        root = tmp_path / f"store_{trial}"
        child = subprocess.Popen([sys.executable, "-c", IMPORTER, str(tmp_path / "a.tar"), str(root)],
                                 stdout=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "ready"
        time.sleep(rng.uniform(0.0, 0.8))
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
        with ItemStore(root) as store:  # the opening removes what the kill left of an item
            counts = {label: len(records) for label, records in contents(store).items()}
            assert all(count == 20 for count in counts.values()), counts
            assert sorted(counts) == [f"item_{k}" for k in range(len(counts))], "in the archive's order"
            assert len(store_files(root)) == 2 * len(store)
            outcomes.add(len(counts))
    assert len(outcomes) > 1, f"the kills all came at the same point ({outcomes}): the test proves little"


# ------------------------------------------------------------------------ the shell tool

def items_tool(*words, cwd=None):
    return subprocess.run([str(BIN / "quickseg_items"), *map(str, words)], capture_output=True, text=True,
                          timeout=120, cwd=cwd)


def test_the_shell_tool_exports_and_imports_and_says_why_it_refuses(tmp_path):
    taught_store(tmp_path / "a").close()
    done = items_tool("export", "--store", tmp_path / "a", "-o", tmp_path / "a.tar")
    assert done.returncode == 0, done.stderr
    assert "wrote" in done.stdout and "3 items, 18 views" in done.stdout and "[exporting]" in done.stdout
    again = items_tool("export", "--store", tmp_path / "a", "-o", tmp_path / "a.tar")
    assert again.returncode == 1 and "a.tar' exists: give another name, or --force to replace it" in again.stderr
    assert items_tool("export", "--store", tmp_path / "a", "-o", tmp_path / "a.tar", "--force").returncode == 0
    unknown = items_tool("export", "crayons", "--store", tmp_path / "a", "-o", tmp_path / "c.tar")
    assert unknown.returncode == 1 and "no item 'crayons'" in unknown.stderr
    assert items_tool("export", "--store", tmp_path / "none", "-o", tmp_path / "c.tar").returncode == 2

    restored = items_tool("import", tmp_path / "a.tar", "--restore", "--store", tmp_path / "b")
    assert restored.returncode == 0, restored.stderr
    assert "class     4  windex  6 views added" in restored.stdout and "imported 3 items" in restored.stdout
    taken = items_tool("import", tmp_path / "a.tar", "windex", "--store", tmp_path / "b")
    assert taken.returncode == 1 and "refused, nothing imported: this store has 'windex' (class 4)" in taken.stderr
    merged = items_tool("import", tmp_path / "a.tar", "windex", "--merge", "--store", tmp_path / "b")
    assert merged.returncode == 0 and "0 views added, 6 there already" in merged.stdout
    (tmp_path / "junk.tar").write_bytes(b"not a tar at all" * 100)
    junk = items_tool("import", tmp_path / "junk.tar", "--store", tmp_path / "b")
    assert junk.returncode == 2 and "cannot read" in junk.stderr and "as an item archive" in junk.stderr
    for words, reason in ((["export"], "export needs -o FILE"), (["import"], "import needs the archive"),
                          (["export", "-o", "x.tar", "--merge"], "--merge and --restore go with import"),
                          (["import", "a.tar", "--merge", "--restore"], "--merge and --restore do not go together")):
        usage = items_tool(*words, cwd=tmp_path)
        assert usage.returncode == 2 and reason in usage.stderr, (words, usage.stderr)


# ------------------------------------------------------------------------ a running trainer

def test_a_running_trainer_takes_an_imported_items_views_from_the_store(ros, tmp_path, monkeypatch):
    from conftest import wait_until
    from rclpy.parameter import Parameter

    from quickseg_ros.nodes.child_trainer import ChildTrainerNode

    monkeypatch.setenv("QUICKSEG_BF16", "0")
    with taught_store(tmp_path / "a", size=(96, 128)) as a:
        export_items(a, tmp_path / "a.tar", ["windex"])
    with ItemStore(tmp_path / "cell") as cell:
        for k in range(4):
            cell.add(make_record(300 + k, 96, 128, label="duct_tape"))
    trainer = ros.add(ChildTrainerNode(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(tmp_path / "checkpoints")),
        Parameter("store_dir", value=str(tmp_path / "cell")), Parameter("store_poll_s", value=0.2),
        Parameter("width", value=64), Parameter("height", value=48), Parameter("batch_size", value=2)]))
    assert wait_until(lambda: len(trainer.mixer) == 4, timeout=30)
    with Archive(tmp_path / "a.tar") as archive, ItemStore(tmp_path / "cell") as cell:
        (windex,) = import_items(cell, archive)
    assert windex.class_id == 2 and windex.added == 6
    assert wait_until(lambda: len(trainer.mixer) == 10, timeout=30), len(trainer.mixer)
    assert wait_until(lambda: trainer.trainer.state.labels.get(2) == "windex", timeout=60), trainer.trainer.state.labels
    time.sleep(0.6)  # three more polls: nothing is read twice
    assert len(trainer.mixer) == 10
    with pytest.raises(ValueError, match="store_poll_s must be 0 or more"):
        ChildTrainerNode(context=ros.context, namespace="bad", parameter_overrides=[
            Parameter("checkpoint_dir", value=str(tmp_path / "c2")), Parameter("store_dir", value="none"),
            Parameter("store_poll_s", value=-1.0)])


def test_a_running_annotator_publishes_its_item_table_again_after_an_import(ros, tmp_path):
    from conftest import wait_until
    from rclpy.parameter import Parameter

    from quickseg_msgs.msg import ItemTable
    from quickseg_ros.nodes.tutor_annotator import TutorAnnotator
    from quickseg_ros.ros_helpers import latched_qos

    with taught_store(tmp_path / "a") as a:
        export_items(a, tmp_path / "a.tar", ["windex"])
    with ItemStore(tmp_path / "cell") as cell:
        cell.add(make_record(300, 48, 64, label="duct_tape"))
    ros.add(TutorAnnotator(context=ros.context, parameter_overrides=[
        Parameter("cameras", value=["cam0"]), Parameter("store_dir", value=str(tmp_path / "cell")),
        Parameter("store_poll_s", value=0.2)]))
    tables = []
    ros.node("planner").create_subscription(ItemTable, "/items", tables.append, latched_qos())
    assert wait_until(lambda: tables and list(tables[-1].labels) == ["duct_tape"], timeout=30)
    time.sleep(0.6)  # three looks at an unchanged store: nothing published again
    assert len(tables) == 1
    with Archive(tmp_path / "a.tar") as archive, ItemStore(tmp_path / "cell") as cell:
        import_items(cell, archive)
    assert wait_until(lambda: list(tables[-1].labels) == ["duct_tape", "windex"], timeout=30), tables[-1]
    assert list(tables[-1].class_ids) == [1, 2] and len(tables) == 2
    with pytest.raises(ValueError, match="store_poll_s must be 0 or more"):
        TutorAnnotator(context=ros.context, namespace="bad", parameter_overrides=[
            Parameter("cameras", value=["cam0"]), Parameter("store_dir", value=str(tmp_path / "other")),
            Parameter("store_poll_s", value=-1.0)])
