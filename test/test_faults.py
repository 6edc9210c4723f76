"""Faults a cell sees, injected into the real nodes: SIGKILL mid-write (scripted, 20 times
each), a full disk (a small tmpfs made for the test), a camera that stalls and comes back."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image
from std_srvs.srv import Trigger

from conftest import RosGraph, call_service, wait_until
from quickseg_msgs.msg import AnnotatedImage, TrainerStatus
from quickseg_msgs.srv import ListItems, TeachItem
from quickseg_ros.child import SHIPPED_STARTS, START_FORMAT, ChildConfig, ChildModel, ChildTrainer, checkpoint_files
from quickseg_ros.image_conversion import array_to_image_msg
from quickseg_ros.item_store import AnnotatedRecord, ItemStore
from quickseg_ros.nodes.child_trainer import ChildTrainerNode
from quickseg_ros.nodes.tutor_annotator import TutorAnnotator
from quickseg_ros.recording import SAMPLE_RECORDING, load_recording
from quickseg_ros.ros_helpers import latched_qos, reliable_qos
from quickseg_ros.tutor import CheckpointError, load_checkpoint

BIN = Path(sys.executable).parent
KILLS = int(os.environ.get("QUICKSEG_KILLS", "20"))  # more for a stress run


def sample_frames(label: str = "windex", camera: str = "cam0", size=(320, 240)):
    recording = load_recording(SAMPLE_RECORDING)
    turn = next(t for t in recording.items if t.label == label)
    frames = []
    for path in recording.images(camera, turn):
        image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        mask = cv2.imread(str(recording.mask(camera, turn, path)), cv2.IMREAD_GRAYSCALE)
        frames.append((cv2.resize(image, size, interpolation=cv2.INTER_AREA),
                       cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)))
    return frames


def fill_store(store_dir: Path, labels=("windex", "crayons")) -> None:
    with ItemStore(store_dir) as store:
        for label in labels:
            for k, (image, mask) in enumerate(sample_frames(label)[:6]):
                ys, xs = np.nonzero(mask)
                box = (int(xs.min()), int(ys.min()), int(np.ptp(xs) + 1), int(np.ptp(ys) + 1))
                store.add(AnnotatedRecord(image, (mask > 127).astype(np.uint8) * 255, box, box, box, "box_m",
                                          label, "cam0", 1000.0 + k, 0.9, 0.9))


def small_trainer(context, checkpoints: Path, store: Path, **parameters) -> ChildTrainerNode:
    """An in-process child trainer at 96x72 on ``store``, writing to ``checkpoints``; any other
    trainer parameters as keywords."""
    return ChildTrainerNode(context=context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("store_dir", value=str(store)),
        Parameter("width", value=96), Parameter("height", value=72),
        *(Parameter(name, value=value) for name, value in parameters.items())])


def read_log(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


def test_trainer_killed_at_random_instants_while_checkpointing_never_loads_a_corrupt_checkpoint(tmp_path):
    store, checkpoints, log_path = tmp_path / "store", tmp_path / "checkpoints", tmp_path / "trainer.log"
    fill_store(store)
    rng = random.Random(7)
    versions = []
    for cycle in range(KILLS):
        with open(log_path, "w") as log:
            trainer = subprocess.Popen(
                [str(BIN / "child_trainer"), "--ros-args", "-p", f"checkpoint_dir:={checkpoints}",
                 "-p", f"store_dir:={store}", "-p", "width:=96", "-p", "height:=72", "-p", "batch_size:=2",
                 "-p", "checkpoint_interval_s:=0.2", "-p", "validation_every:=0", "-p", "torch_threads:=1"],
                stdout=log, stderr=subprocess.STDOUT)
        try:
            # killed at a random instant once it is checkpointing: inside a write a fifth to a third of
            # the time (a write of the default child, 23 MB with fsync, took 40-100 ms here against
            # the 0.2 s of training between writes), elsewhere in the training loop otherwise
            # (a resumed trainer first announces the checkpoint it resumed from: one line more)
            assert wait_until(lambda: read_log(log_path).count("checkpoint version") >= 2,
                              timeout=120, interval=0.05), read_log(log_path)
            time.sleep(rng.uniform(0.0, 0.8))
        finally:
            trainer.send_signal(signal.SIGKILL)
            trainer.wait()
        log = read_log(log_path)
        assert "skipping damaged checkpoint" not in log, log
        if cycle:
            assert "resumed from" in log, log
        # whatever is on disk under the checkpoint name loads, with the store's class table
        # (the newest each time, where a write killed half-way would show; all of them at the end)
        on_disk = sorted(checkpoints.glob("child_*.pt"))
        for path in on_disk if cycle == KILLS - 1 else on_disk[-1:]:
            try:
                resumed = ChildTrainer.resume(path)
            except CheckpointError as error:
                raise AssertionError(f"cycle {cycle}: a corrupt checkpoint is visible: {error}")
            assert resumed.state.labels == {1: "windex", 2: "crayons"}
        versions.append(max(int(p.stem.split("_")[1]) for p in checkpoints.glob("child_*.pt")))
    assert versions == sorted(versions) and versions[-1] > versions[0], versions  # it went on each time
    print(f"\ntrainer: {KILLS} SIGKILLs while checkpointing, checkpoint versions {versions[0]}..{versions[-1]}, "
          "no corrupt checkpoint visible or loaded")


def test_annotator_killed_at_random_instants_keeps_whole_records_and_everything_acknowledged(tmp_path):
    store_dir, log_path = tmp_path / "store", tmp_path / "annotator.log"
    frames = [image for image, _ in sample_frames("windex")]
    graph = RosGraph()
    acknowledged: list[tuple[str, float]] = []
    lock = threading.Lock()

    def keep(msg):
        with lock:
            acknowledged.append((msg.camera, msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9))
    try:
        node = graph.node("camera_and_teacher")
        publisher = node.create_publisher(Image, "/cam0/image_raw", qos_profile_sensor_data)  # as a camera
        node.create_subscription(AnnotatedImage, "/annotated_images", keep, reliable_qos(200))
        teach = node.create_client(TeachItem, "/teach_item")
        stop_frames = threading.Event()

        def stream():
            k = 0
            while not stop_frames.is_set():
                msg = array_to_image_msg(frames[k % len(frames)], "rgb8")
                msg.header.stamp = node.get_clock().now().to_msg()
                publisher.publish(msg)
                k += 1
                time.sleep(0.1)
        streamer = threading.Thread(target=stream)
        streamer.start()
        rng = random.Random(11)
        deaf: list[str] = []  # restarts that never received a frame
        try:
            for cycle in range(KILLS):
                with open(log_path, "a") as log:
                    annotator = subprocess.Popen(
                        [str(BIN / "tutor_annotator"), "--ros-args", "-p", f"store_dir:={store_dir}",
                         "-p", "cameras:=[cam0]", "-p", "torch_threads:=1"], stdout=log, stderr=subprocess.STDOUT)
                try:
                    if cycle == 0:
                        assert call_service(teach, TeachItem.Request(label="windex", start=True), 60).success
                    with lock:
                        before = len(acknowledged)
                    # teaching resumes by itself after each restart (the store is the truth). Twice in
                    # CI, after many kills, a restarted annotator heard no frame at all (for 60 s, then
                    # 150 s: a wedge, not a slow discovery; never reproduced in 120 kills here). Such a
                    # restart is counted and killed like the others; more than two fail the test.
                    if not wait_until(lambda: len(acknowledged) > before, timeout=60):
                        deaf.append(f"cycle {cycle}: the frames publisher matched "
                                    f"{publisher.get_subscription_count()} subscription(s), "
                                    f"{node.count_publishers('/annotated_images')} annotations publisher(s) seen")
                        assert len(deaf) <= 2, "\n".join(deaf) + "\n" + read_log(log_path)[-3000:]
                        continue
                    time.sleep(rng.uniform(0.0, 1.5))
                finally:
                    annotator.send_signal(signal.SIGKILL)
                    annotator.wait()
        finally:
            stop_frames.set()
            streamer.join()
    finally:
        graph.close()
    with ItemStore(store_dir) as store:  # opening removes the files of a record killed half-way
        records = store.load_all()
        assert len(records) == len(store), "a damaged record is indexed"
        stored = {(r.camera, round(r.stamp, 6)) for r in records}
        files = {p.name for p in store_dir.rglob("*") if p.is_file() and p.parent.name.isdigit()}
        assert len(files) == 2 * len(records), "files without a record (or records without files) remain"
    lost = [k for k in acknowledged if (k[0], round(k[1], 6)) not in stored]
    assert not lost, f"{len(lost)} of {len(acknowledged)} published annotations are not in the store"
    assert len(acknowledged) >= KILLS - len(deaf)
    if deaf:
        print("\nrestarts that heard no frame:\n" + "\n".join(deaf))
    print(f"\nannotator: {KILLS} SIGKILLs while storing, {len(acknowledged)} annotations published, all of them "
          f"among the {len(records)} whole records in the store, no stray file")


@pytest.fixture
def small_disk(tmp_path):
    """A 4 MB filesystem of its own (tmpfs), so a full disk cannot hurt the machine."""
    mount_point = tmp_path / "small_disk"
    mount_point.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount_point)],
                            capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {result.stderr.strip()}")
    yield mount_point
    subprocess.run(["umount", "-l", str(mount_point)], check=False)


def test_a_full_disk_fails_writes_clearly_and_the_nodes_keep_serving(small_disk, tmp_path):
    graph = RosGraph()
    try:
        annotator = graph.add(TutorAnnotator(context=graph.context, parameter_overrides=[
            Parameter("cameras", value=["cam0"]), Parameter("store_dir", value=str(small_disk / "store"))]))
        node = graph.node("teacher")
        teach = node.create_client(TeachItem, "/teach_item")
        assert call_service(teach, TeachItem.Request(label="windex", start=True)).success
        frames = [image for image, _ in sample_frames("windex", size=(640, 480))]
        for k in range(200):  # 640x480 JPEGs + masks, about 60 kB a record: the 4 MB disk fills
            msg = array_to_image_msg(frames[k % len(frames)], "rgb8")
            msg.header.stamp.sec = 100 + k
            annotator._on_frame("cam0", msg)
            wait_until(lambda: not annotator._queue, timeout=10)
            if annotator.rejections["store write failed"] >= 3:
                break
        assert wait_until(lambda: annotator.rejections["store write failed"] > 0, timeout=30), \
            (annotator.rejections, annotator.counts, subprocess.run(["df", str(small_disk)], capture_output=True,
                                                                    text=True).stdout)
        stored = annotator.counts["stored"]
        assert stored > 0
        listed = call_service(node.create_client(ListItems, "/list_items"), ListItems.Request())
        assert list(listed.labels) == ["windex"] and listed.image_counts[0] == stored
        assert call_service(teach, TeachItem.Request(label="windex", start=False)).success
        with ItemStore(small_disk / "store") as store:  # what was stored before the disk filled is whole
            assert len(store.load_all()) == len(store) == stored
        print(f"\nfull disk: {stored} records stored, then {annotator.rejections['store write failed']} writes "
              "refused with an error; teach_item and list_items kept answering; stored records intact")

        # the trainer on a full disk: checkpoint writes fail, training and the older checkpoint stay
        fill_store(tmp_path / "store", labels=("windex",))
        checkpoints = small_disk / "checkpoints"
        trainer = graph.add(small_trainer(graph.context, checkpoints, tmp_path / "store", checkpoint_interval_s=3600.0))
        save = node.create_client(Trigger, "/child_trainer/save_checkpoint")
        assert wait_until(lambda: trainer.trainer.state.iteration > 2, timeout=60)
        reply = call_service(save, Trigger.Request(), timeout=90)
        assert not reply.success and "failed" in reply.message, reply.message
        assert trainer.counts["checkpoint writes failed"] == 1
        iteration = trainer.trainer.state.iteration
        assert wait_until(lambda: trainer.trainer.state.iteration > iteration + 2, timeout=60), "training stopped"
        assert not list(checkpoints.glob("child_*.pt")) and not list(checkpoints.glob("*.tmp"))
        assert trainer._health()[0] == 2  # ERROR in diagnostics
    finally:
        graph.close()


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_full_disk_costs_the_recorder_what_it_cannot_write_and_its_counts_say_what_the_bag_holds(
        ros, processes, small_disk, tmp_path, storage):
    # a full disk ended the recorder with a traceback from its subscription callback; and SQLite
    # rolls back the transaction a failed commit was in, so the bag held fewer messages than its
    # metadata.yaml said
    import re

    from quickseg_ros.bag_io import bag_topics, read_messages, recover_bag

    filler = small_disk / "filler"
    filler.write_bytes(bytes(3_600_000 if storage == "sqlite3" else 2_000_000))  # of the 4 MB
    bag = small_disk / "bag"
    recorder = processes.start("bag_record", "-o", str(bag), "-s", storage, "/cam0/image_raw")
    camera = ros.node("camera").create_publisher(Image, "/cam0/image_raw", reliable_qos(20))
    assert wait_until(lambda: camera.get_subscription_count() > 0, timeout=20)
    time.sleep(1.0)  # discovery is two-way: let the recorder match this publisher too
    frame = array_to_image_msg(np.full((312, 320, 3), 7, np.uint8), "rgb8")  # 300 kB

    def publish(count):
        for _ in range(count):
            camera.publish(frame)
            time.sleep(0.25)
    publish(12)  # the disk fills: 3.6 MB, beyond what SQLite holds in memory
    time.sleep(1.5)
    filler.unlink()  # room again
    publish(4)
    time.sleep(1.5)
    output = processes.stop(recorder)
    failed, lost = (re.search(rf"bag_record: (\d+) messages {what}", output)
                    for what in ("could not be written", "were written, then lost"))
    failed, lost = (int(m.group(1)) if m else 0 for m in (failed, lost))
    if storage == "sqlite3":  # it goes on once there is room, and finishes the bag
        assert recorder.returncode == 0, output
        assert "database or disk is full" in output, output
        written = int(re.search(r"bag_record: wrote (\d+) messages to", output).group(1))
        assert written >= 4, output  # at least the 4 that came after the room
    else:  # the file's end may be torn: the bag stops there, and what is on disk is recovered whole
        assert recorder.returncode == 1, output
        assert "stopped at a failed write ([Errno 28] No space left on device)" in output, output
        written = int(re.search(r"bag_record: at least (\d+) messages are on disk in", output).group(1))
    assert failed + lost + written == 16, output  # each frame is written, or said not to be
    if storage == "mcap":
        bag, counts = recover_bag(bag, tmp_path / "recovered")
        # the chunk being written when the disk filled may have reached it whole: counted lost, found
        assert written <= counts["/cam0/image_raw"] <= written + lost, (counts, output)
        written = counts["/cam0/image_raw"]
    assert len(list(read_messages(bag))) == written  # the bag holds what the recorder says
    assert bag_topics(bag)["/cam0/image_raw"] == ("sensor_msgs/msg/Image", written)  # its metadata too


def test_a_save_requested_during_a_periodic_checkpoint_gets_a_write_of_its_own(ros, tmp_path):
    # A checkpoint every step, so each request lands while one is being written; such a request
    # used to be taken as served by that write (started before it) and answered "no checkpoint"
    fill_store(tmp_path / "store", labels=("windex",))
    # a cell's own file in the folder, named like a checkpoint: neither loaded nor pruned
    (tmp_path / "checkpoints").mkdir()
    own_copy = tmp_path / "checkpoints" / "child_000001_before_upgrade.pt"  # sorts among the old ones
    own_copy.write_bytes(b"the cell's own copy")
    trainer = ros.add(small_trainer(ros.context, tmp_path / "checkpoints", tmp_path / "store",
                                    checkpoint_interval_s=0.01, keep_checkpoints=2))
    save = ros.node("cell").create_client(Trigger, "/child_trainer/save_checkpoint")
    assert wait_until(lambda: trainer.trainer.state.version >= 1, timeout=60)
    for _ in range(4):
        before = trainer.trainer.state.version
        reply = call_service(save, Trigger.Request(), timeout=90)
        assert reply.success, reply.message
        written = int(reply.message.split("wrote version ")[1].split(":")[0])
        assert written > before, (before, reply.message)
    assert own_copy.read_bytes() == b"the cell's own copy"
    assert checkpoint_files(tmp_path / "checkpoints")[0].name != "child_000001.pt", "the oldest was not pruned"


def test_while_a_checkpoint_is_written_the_trainer_names_the_last_one_written(ros, tmp_path):
    # the trainer's version count goes up when a write starts; its status and the save reply
    # gave that count with the previous write's path: a version that was not on disk yet
    fill_store(tmp_path / "store", labels=("windex",))
    trainer = ros.add(small_trainer(ros.context, tmp_path / "checkpoints", tmp_path / "store",
                                    checkpoint_interval_s=3600.0))
    save = ros.node("cell").create_client(Trigger, "/child_trainer/save_checkpoint")
    assert wait_until(lambda: trainer.trainer.state.iteration > 0, timeout=60)
    first = call_service(save, Trigger.Request(), timeout=90)
    assert first.success and first.message.endswith("child_000001.pt"), first.message
    writing, finish = threading.Event(), threading.Event()
    write = trainer.trainer.save

    def slow_write(directory):  # the write in full, then held before the node learns of it
        path = write(directory)
        writing.set()
        finish.wait(60)
        return path
    trainer.trainer.save = slow_write
    second = save.call_async(Trigger.Request())
    assert writing.wait(60)
    assert trainer.trainer.state.version == 2  # counted, not yet the node's
    status = trainer._status_msg()
    assert (status.model_version, Path(status.checkpoint_path).name) == (1, "child_000001.pt")
    finish.set()
    assert wait_until(second.done, timeout=60)
    assert second.result().message == f"wrote version 2: {tmp_path / 'checkpoints' / 'child_000002.pt'}"
    status = trainer._status_msg()
    assert (status.model_version, Path(status.checkpoint_path).name) == (2, "child_000002.pt")


def test_items_forgotten_or_renamed_while_the_trainer_was_down_are_so_in_the_child_it_resumes(ros, tmp_path):
    store, checkpoints = tmp_path / "store", tmp_path / "checkpoints"
    fill_store(store)  # windex 1, crayons 2
    before = ChildTrainer(ChildConfig(train_size=(96, 72)), {1: "windex", 2: "crayons"},
                          start_checkpoint=SHIPPED_STARTS[("resnet18_half", 64)])
    with ItemStore(store) as opened:
        records = opened.load_all(max_size=96)
        images = np.stack([cv2.resize(r.image, (96, 72)) for r in records[:4]])
        labels = np.stack([np.where(cv2.resize(r.mask, (96, 72), interpolation=cv2.INTER_NEAREST) > 0, r.class_id, 0)
                           for r in records[:4]])
        before.train_step(images, labels)
        before.save(checkpoints)
        assert opened.forget("crayons") == (2, 6)  # while no trainer runs
        assert opened.rename("windex", "glass cleaner") == 1
    trainer = ros.add(small_trainer(ros.context, checkpoints, store, checkpoint_interval_s=3600.0))
    assert trainer.last_checkpoint_version == 1
    assert wait_until(lambda: trainer.trainer.state.labels == {1: "glass_cleaner"}, timeout=60)
    assert trainer.trainer.state.forgotten_classes == {2} and len(trainer.mixer) == 6
    # a checkpoint without it is written at once, not at the next interval
    assert wait_until(lambda: trainer.last_checkpoint_version >= 2, timeout=60)
    assert ChildModel.load(checkpoint_files(checkpoints)[-1]).labels == {1: "glass_cleaner"}
    status = trainer._status_msg()
    assert (list(status.class_ids), list(status.class_labels)) == ([1], ["glass_cleaner"])


def test_a_stalled_camera_turns_stale_pauses_teaching_and_teaching_resumes(ros, tmp_path):
    annotator = ros.add(TutorAnnotator(context=ros.context, parameter_overrides=[
        Parameter("cameras", value=["cam0"]), Parameter("store_dir", value=str(tmp_path / "store")),
        Parameter("stale_after_s", value=1.0)]))
    node = ros.node("camera")
    publisher = node.create_publisher(Image, "/cam0/image_raw", 10)
    statuses = []
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: statuses.extend((time.monotonic(), s) for s in m.status
                                                       if s.name.startswith("tutor_annotator")), 50)
    assert call_service(node.create_client(TeachItem, "/teach_item"), TeachItem.Request(label="windex",
                                                                                      start=True)).success
    frames = [image for image, _ in sample_frames("windex")]

    def publish_for(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            publisher.publish(array_to_image_msg(frames[0], "rgb8"))
            time.sleep(0.1)
    publish_for(2.0)
    assert wait_until(lambda: statuses and statuses[-1][1].level == b"\x00", timeout=5), statuses[-1:]
    stalled_at = time.monotonic()
    assert wait_until(lambda: statuses[-1][0] > stalled_at and "paused" in statuses[-1][1].message, timeout=8)
    # from the last frame the node took in: on 2 loaded cores its callbacks may run a second or
    # more after the test stopped publishing, and that backlog is not what is tested here
    stale_after = statuses[-1][0] - annotator._last_frame["cam0"]
    assert stale_after >= 1.0, stale_after  # never before stale_after_s of silence
    # stale_after_s, at most two diagnostic periods, and 1.5 s for the loaded machine to run them
    assert stale_after <= 1.0 + 2.0 + 1.5, stale_after
    stored = annotator.counts["stored"]
    publish_for(2.0)
    assert wait_until(lambda: statuses[-1][1].level == b"\x00", timeout=5), statuses[-1][1].message
    assert wait_until(lambda: annotator.counts["stored"] > stored, timeout=20), "teaching did not resume"
    # the pause is lifted by the annotator's 1 s camera watch, a timer of its own beside the
    # diagnostics' (a fresh-clone CI run read it between the two): within a few of its periods
    assert wait_until(lambda: annotator._paused_warned is False, timeout=5)


def test_a_camera_is_not_stale_before_stale_after_s_has_passed_since_start(ros, tmp_path):
    # a restarted annotator must not warn "no frame for 3 s" one second after it started
    annotator = ros.add(TutorAnnotator(context=ros.context, parameter_overrides=[
        Parameter("cameras", value=["cam0"]), Parameter("store_dir", value=str(tmp_path / "store")),
        Parameter("stale_after_s", value=5.0)]))
    assert annotator.stale_cameras() == []
    assert wait_until(lambda: annotator.stale_cameras() == ["cam0"], timeout=15)


def make_segment(directory: Path, name: str, size: int, age_s: float) -> None:
    for path in (directory / name, directory / f"{name}_el"):
        path.write_bytes(b"\0" * size if path.name == name else b"")
        os.utime(path, (time.time() - age_s, time.time() - age_s))


def test_shared_memory_of_dead_participants_is_freed_and_live_or_young_segments_are_kept(tmp_path):
    import fcntl

    from quickseg_ros.ros_helpers import remove_zombie_shm_segments

    make_segment(tmp_path, "fastrtps_00000000000000aa", 1000, age_s=120)  # dead owner
    make_segment(tmp_path, "fastrtps_00000000000000bb", 2000, age_s=120)  # live owner: locked below
    make_segment(tmp_path, "fastrtps_00000000000000cc", 3000, age_s=1)  # being created right now
    make_segment(tmp_path, "fastrtps_port7000", 10, age_s=120)  # ports are shared: never touched
    (tmp_path / "other_el").write_bytes(b"")
    with open(tmp_path / "fastrtps_00000000000000bb_el", "rb") as live:
        fcntl.flock(live, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert remove_zombie_shm_segments(str(tmp_path)) == (1, 1000)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "fastrtps_00000000000000bb", "fastrtps_00000000000000bb_el", "fastrtps_00000000000000cc",
        "fastrtps_00000000000000cc_el", "fastrtps_port7000", "fastrtps_port7000_el", "other_el"]
    assert remove_zombie_shm_segments(str(tmp_path / "missing")) == (0, 0)


def start_participant() -> tuple[subprocess.Popen, set[str]]:
    """A node in its own process, and the shared-memory files it created."""
    shm = Path("/dev/shm")
    before = {p.name for p in shm.glob("fastrtps_*")}
    child = subprocess.Popen([sys.executable, "-c", (
        "from quickseg_ros.ros_helpers import use_shipped_dds_profile; use_shipped_dds_profile(); import rclpy; "
        "rclpy.init(); node = rclpy.create_node('participant'); print('up', flush=True); rclpy.spin(node)")],
        stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "up"
    return child, {p.name for p in shm.glob("fastrtps_*")} - before


def test_a_killed_nodes_shared_memory_segments_are_freed_and_a_live_ones_kept():
    from quickseg_ros.ros_helpers import remove_zombie_shm_segments

    shm = Path("/dev/shm")
    segment = lambda name: len(name) == len("fastrtps_") + 16  # noqa: E731
    doomed, doomed_files = start_participant()
    alive, alive_files = start_participant()
    try:
        doomed.send_signal(signal.SIGKILL)
        doomed.wait()
        dead = [n for n in doomed_files if segment(n)]
        assert dead, f"the node mapped no segment: {sorted(doomed_files)}"
        assert all((shm / n).exists() for n in dead), "killed, and yet its segment is gone already"
        removed, freed = remove_zombie_shm_segments(min_age_s=0)
        assert not any((shm / n).exists() or (shm / f"{n}_el").exists() for n in dead)
        assert removed >= len(dead) and freed >= 32 * 2**20  # the shipped profile's 32 MB segment among them
        assert all((shm / n).exists() for n in alive_files if segment(n)), "a live node's segment was removed"
        assert alive.poll() is None
    finally:
        for child in (doomed, alive):
            child.kill()
            child.wait()


def test_a_save_that_times_out_says_so_and_the_write_still_comes(ros, tmp_path):
    # no step and write of a child can end within a millisecond: the request times out, and the
    # loop's next write still serves it (the request stays counted)
    fill_store(tmp_path / "store", labels=("windex",))
    trainer = ros.add(small_trainer(ros.context, tmp_path / "checkpoints", tmp_path / "store",
                                    checkpoint_interval_s=3600.0, save_timeout_s=0.001))
    checkpoints = []
    ros.node("cell").create_subscription(TrainerStatus, "/child_trainer/checkpoint", checkpoints.append,
                                         latched_qos())
    save = ros.node("cell").create_client(Trigger, "/child_trainer/save_checkpoint")
    assert wait_until(lambda: trainer.trainer.state.iteration >= 1, timeout=60)
    reply = call_service(save, Trigger.Request(), timeout=30)
    assert not reply.success
    assert "no checkpoint written within 0.001 s (save_timeout_s)" in reply.message, reply.message
    assert wait_until(lambda: checkpoints and checkpoints[-1].model_version >= 1, timeout=60), \
        "the timed-out request was never written"
    assert list((tmp_path / "checkpoints").glob("child_*.pt"))


def test_a_new_child_takes_the_shipped_start_of_its_shape_and_a_shape_with_none_is_refused(ros, tmp_path):
    common = [Parameter("store_dir", value="none"), Parameter("width", value=64), Parameter("height", value=48)]
    resnet18 = ros.add(ChildTrainerNode(context=ros.context, parameter_overrides=[
        *common, Parameter("checkpoint_dir", value=str(tmp_path / "resnet18")),
        Parameter("backbone", value="resnet18"), Parameter("head_channels", value=128)]))
    started = load_checkpoint(SHIPPED_STARTS[("resnet18", 128)], START_FORMAT)["state_dict"]
    weight = "backbone.stem.0.weight"
    assert torch.equal(resnet18.trainer.model.state_dict()[weight].float(), started[weight].float())
    with pytest.raises(CheckpointError, match="no child start ships for a resnet18 child with 64 head channels"):
        ChildTrainerNode(context=ros.context, namespace="none_ships", parameter_overrides=[
            *common, Parameter("checkpoint_dir", value=str(tmp_path / "none")),
            Parameter("backbone", value="resnet18"), Parameter("head_channels", value=64)])


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), 7200.0])
def test_a_bad_save_timeout_is_refused_at_start(ros, tmp_path, value):
    with pytest.raises(ValueError, match="save_timeout_s must be in"):
        ChildTrainerNode(context=ros.context, parameter_overrides=[
            Parameter("checkpoint_dir", value=str(tmp_path / "checkpoints")),
            Parameter("store_dir", value="none"), Parameter("save_timeout_s", value=value)])
