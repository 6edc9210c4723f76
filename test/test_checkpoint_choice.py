"""Choosing the checkpoint a cell serves, as files: a user's choice read as a version or a plain
file name (never a path), pins and kept copies written whole and out of the trainer's reach,
and the folder's table with each checkpoint's validation."""
from __future__ import annotations

import errno
import math
import os
import re

import pytest

from quickseg_ros import item_store
from quickseg_ros.checkpoint_choice import (ChoiceError, checkpoint_table, chosen_file, keep, pin, pinned_file,
                                            pinned_source, summarise, unpin)
from quickseg_ros.child import ChildConfig, ChildTrainer, checkpoint_files


@pytest.fixture
def folder(tmp_path):
    """Three checkpoints of one trainer, validated at 40.0 / 55.5 / 61.25 before each."""
    trainer = ChildTrainer(ChildConfig(train_size=(64, 48)), {1: "windex", 2: "duct_tape"})
    for step, miou in enumerate((40.0, 55.5, 61.25)):
        trainer.state.images_seen = 100 * (step + 1)
        trainer.state.validation = {"miou": miou, "class_iou": {1: miou, 2: miou}, "iteration": step}
        trainer.save(tmp_path)
    return tmp_path


def test_a_choice_is_a_version_or_a_plain_file_name_in_the_folder(folder):
    for choice in ("2", "v2", " 2 ", "000002"):
        assert chosen_file(folder, choice) == folder / "child_000002.pt"
    (folder / "before_xmas.pt").write_bytes((folder / "child_000001.pt").read_bytes())
    assert chosen_file(folder, "before_xmas.pt") == folder / "before_xmas.pt"
    for choice in ("../child_000001.pt", "/etc/passwd.pt", "sub/child_000001.pt", "..\\x.pt", ".hidden.pt",
                   "before_xmas", "", "C:\\x.pt", "x" * 200 + ".pt", "a..b.pt"):
        with pytest.raises(ChoiceError, match="neither a version number nor the name of a .pt file"):
            chosen_file(folder, choice)
    with pytest.raises(ChoiceError) as missing:
        chosen_file(folder, "9")
    assert str(missing.value) == (f"no checkpoint 'child_000009.pt' in '{folder}' (there: child_000001.pt, "
                                  f"child_000002.pt, child_000003.pt, before_xmas.pt)")


def test_a_pin_is_a_whole_copy_that_the_trainer_neither_prunes_nor_resumes_from(folder):
    first = pin(folder / "child_000001.pt")
    assert first == folder / "pinned_child_000001.pt" and pinned_source(first) == "child_000001.pt"
    assert first.read_bytes() == (folder / "child_000001.pt").read_bytes()
    assert pinned_file(folder) == first
    # what the trainer prunes by and resumes from: its own files only
    assert [p.name for p in checkpoint_files(folder)] == ["child_000001.pt", "child_000002.pt", "child_000003.pt"]
    second = pin(folder / "child_000002.pt")  # a new pin replaces the old
    assert pinned_file(folder) == second and not first.exists()
    assert pin(second) == second and second.exists(), "the pin given again stays as it is"
    # a kill between a pin's copy and the old one's removal leaves two: the newer is the pin
    older = folder / "pinned_child_000003.pt"
    older.write_bytes(second.read_bytes())
    os.utime(older, ns=(1, 1))
    assert pinned_file(folder) == second
    assert sorted(p.name for p in unpin(folder)) == ["pinned_child_000002.pt", "pinned_child_000003.pt"]
    assert pinned_file(folder) is None and unpin(folder) == []


def test_a_pin_that_finds_the_disk_full_leaves_the_old_pin_and_no_half_file(folder, monkeypatch):
    old = pin(folder / "child_000001.pt")
    before = sorted(p.name for p in folder.iterdir())

    def full(fd, data):
        os.write(fd, data[:len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(item_store, "_write_all", full)
    with pytest.raises(OSError, match="No space left"):
        pin(folder / "child_000003.pt")
    with pytest.raises(OSError, match="No space left"):
        keep(folder, "3", "good")
    assert sorted(p.name for p in folder.iterdir()) == before, "no half copy, no temporary file"
    assert pinned_file(folder) == old and old.read_bytes() == (folder / "child_000001.pt").read_bytes()


def test_a_kept_copy_gets_a_name_of_its_own_never_the_trainers_or_a_pins(folder):
    copy = keep(folder, "2", "before_xmas")
    assert copy == folder / "before_xmas.pt" and copy.read_bytes() == (folder / "child_000002.pt").read_bytes()
    assert keep(folder, "before_xmas.pt", "again.pt") == folder / "again.pt"
    for name, reason in (("child_000007", "a name the trainer or a pin uses"),
                         ("pinned_child_000002.pt", "a name the trainer or a pin uses"),
                         ("../outside", "not a plain file name"), ("sub/x", "not a plain file name"),
                         ("", "not a plain file name"), ("before_xmas", "exists")):
        with pytest.raises(ChoiceError, match=re.escape(reason)):
            keep(folder, "2", name)
    assert not (folder.parent / "outside.pt").exists()
    with pytest.raises(ChoiceError, match="no checkpoint 'child_000009.pt'"):
        keep(folder, "9", "other")


def test_the_table_gives_each_checkpoint_its_validation_and_marks_the_served_the_newest_and_the_pin(folder):
    pin(folder / "child_000002.pt")
    (folder / "broken.pt").write_bytes(b"not a checkpoint")
    summary = summarise(folder / "child_000003.pt")
    assert (summary.version, summary.images_seen, summary.labels) == (3, 300, {1: "windex", 2: "duct_tape"})
    assert summary.validation_miou == 61.25 and summary.error == ""
    assert "cannot be loaded safely" in summarise(folder / "broken.pt").error
    lines = checkpoint_table(folder, served="child_000002.pt").splitlines()
    assert lines[0].split() == ["file", "version", "written", "images", "items", "validation", "mIoU", "note"]
    rows = {line.split()[0]: line for line in lines[1:]}
    assert list(rows) == ["child_000001.pt", "child_000002.pt", "child_000003.pt", "broken.pt",
                          "pinned_child_000002.pt"]
    assert rows["child_000001.pt"].split()[-3:] == ["100", "2", "40.0"]
    assert rows["child_000002.pt"].endswith("55.5  served")
    assert rows["child_000003.pt"].endswith("61.2  newest")
    assert rows["pinned_child_000002.pt"].endswith("55.5  pin of child_000002.pt")
    assert rows["broken.pt"].startswith("broken.pt") and "does not load: " in rows["broken.pt"]
    assert checkpoint_table(folder / "none") == f"no checkpoints in '{folder / 'none'}'"


def test_a_checkpoint_carries_its_validation_and_a_resumed_trainer_keeps_it(folder):
    resumed = ChildTrainer.resume(folder / "child_000003.pt")
    assert resumed.state.validation == {"miou": 61.25, "class_iou": {1: 61.25, 2: 61.25}, "iteration": 2}
    old = ChildTrainer(ChildConfig(train_size=(64, 48)), {1: "windex"})
    path = old.save(folder / "old")
    assert math.isnan(summarise(path).validation_miou), "no validation yet: none claimed"
