"""The online-learning graph on a real ROS 2 graph: camera drivers replay frames, the tutor
annotator labels them while items are taught through TeachItem, the clutter generator and the
child trainer (its own process, so it can be killed) learn, and the detection server answers
DetectInstances. Tiny sizes (320x240 frames, 160x120 training) keep it to a few minutes.

The tests run in file order on one graph: each step builds on the one before.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.time import Time
from std_msgs.msg import UInt32

from conftest import RosGraph, call_service, wait_until
from learning_scenes import scene_image, write_mini_recording
from quickseg_msgs.msg import AnnotatedImage, ItemTable, TrainerStatus
from quickseg_msgs.srv import DetectInstances, ForgetItem, ListItems, RenameItem, TeachItem
from quickseg_ros.checkpoint_choice import summarise
from quickseg_ros.child import ChildModel, checkpoint_files, checkpoint_name
from quickseg_ros.fusion import box_iou
from quickseg_ros.image_conversion import array_to_image_msg, image_msg_to_array
from quickseg_ros.item_store import ItemStore
from quickseg_ros.nodes.camera_driver import CameraDriver
from quickseg_ros.nodes.clutter_generator import ClutterGenerator
from quickseg_ros.nodes.detection_server import DetectionServer
from quickseg_ros.nodes.tutor_annotator import TutorAnnotator
from quickseg_ros.ros_helpers import latched_qos, reliable_qos

BIN = Path(sys.executable).parent
CAMERAS = ("cam0", "cam1")
ITEMS = ["composition_book", "windex", "crayons"]  # crayons is taught later, while training runs


class Cell:
    def __init__(self, root: Path):
        self.root = root
        self.store_dir, self.checkpoints = root / "store", root / "checkpoints"
        self.frames_per_item = write_mini_recording(root / "recording", ITEMS, CAMERAS)
        self.ros = RosGraph()
        ctx = self.ros.context
        self.drivers = [self.ros.add(CameraDriver(f"{c}_driver", context=ctx, parameter_overrides=[
            Parameter("camera_name", value=c), Parameter("source_type", value="folder"),
            Parameter("source", value=str(root / "recording" / c)), Parameter("trigger", value="platform_step")]))
            for c in CAMERAS]
        self.annotator = self.ros.add(TutorAnnotator(context=ctx, parameter_overrides=[
            Parameter("cameras", value=list(CAMERAS)), Parameter("store_dir", value=str(self.store_dir))]))
        self.generator = self.ros.add(ClutterGenerator(context=ctx, parameter_overrides=[
            Parameter("store_dir", value=str(self.store_dir)), Parameter("width", value=160),
            Parameter("height", value=120), Parameter("rate_hz", value=20.0)]))
        self.server = self.ros.add(DetectionServer(context=ctx, parameter_overrides=[
            Parameter("checkpoint_dir", value=str(self.checkpoints)), Parameter("camera", value="cam0"),
            # the paper's split, the tutor's boxes, end to end (the default splits by connected components)
            Parameter("instance_split", value="tutor_boxes")]))
        self.client = self.ros.node("grasp_planner")
        self.teach = self.client.create_client(TeachItem, "/teach_item")
        self.list_items = self.client.create_client(ListItems, "/list_items")
        self.detect = self.client.create_client(DetectInstances, "/detect_instances")
        self.step_pub = self.client.create_publisher(UInt32, "/platform/step", reliable_qos(20))
        self.lock = threading.Lock()
        self.annotated: list[AnnotatedImage] = []
        self.status: list[TrainerStatus] = []
        self.checkpoint_msgs: list[TrainerStatus] = []
        self.client.create_subscription(AnnotatedImage, "/annotated_images", self._keep(self.annotated),
                                        reliable_qos(100))
        self.client.create_subscription(TrainerStatus, "/child_trainer/status", self._keep(self.status),
                                        reliable_qos(10))
        self.client.create_subscription(TrainerStatus, "/child_trainer/checkpoint", self._keep(self.checkpoint_msgs),
                                        latched_qos())
        self.trainer = None
        self.trainer_log = root / "trainer.log"
        self.bag = root / "live_bag"  # the cameras' frames as the live run saw them
        self.recorder = subprocess.Popen([str(BIN / "bag_record"), "-o", str(self.bag),
                                          *[f"/{c}/image_raw" for c in CAMERAS]],
                                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.steps_done = 0

    def _keep(self, into):
        def keep(msg):
            with self.lock:
                into.append(msg)
        return keep

    def start_trainer(self) -> subprocess.Popen:
        log = open(self.trainer_log, "a")
        self.trainer = subprocess.Popen(
            [str(BIN / "child_trainer"), "--ros-args", "-p", f"checkpoint_dir:={self.checkpoints}",
             "-p", f"store_dir:={self.store_dir}", "-p", "width:=160", "-p", "height:=120",
             "-p", "checkpoint_interval_s:=6.0", "-p", "validation_interval_s:=10.0", "-p", "torch_threads:=1",
             # a validation pool full long before the third item comes
             "-p", "validation_scenes:=4", "-p", "validation_every:=2"],
            stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy())
        return self.trainer

    def teach_item(self, label: str) -> TeachItem.Response:
        reply = call_service(self.teach, TeachItem.Request(label=label, start=True))
        assert reply.success, reply.message
        before = self.count_annotated(label)
        for _ in range(self.frames_per_item[label]):
            self.step_pub.publish(UInt32(data=self.steps_done))
            self.steps_done += 1
            time.sleep(0.25)
        # every camera's frames of this turn annotated (or rejected), then stop
        wait_until(lambda: self.count_annotated(label) - before >= 0.8 * len(CAMERAS) * self.frames_per_item[label],
                   timeout=30)
        time.sleep(1.0)
        stop = call_service(self.teach, TeachItem.Request(label=label, start=False))
        assert stop.success, stop.message
        return stop

    def count_annotated(self, label: str) -> int:
        with self.lock:
            return sum(1 for m in self.annotated if m.label == label)

    def latest_status(self):
        with self.lock:
            return self.status[-1] if self.status else None

    def request(self, image: np.ndarray, targets=(), timeout=60.0) -> DetectInstances.Response:
        return call_service(self.detect, DetectInstances.Request(image=array_to_image_msg(image, "rgb8"),
                                                                 target_labels=list(targets)), timeout)

    def trainer_output(self) -> str:
        return self.trainer_log.read_text() if self.trainer_log.exists() else ""

    def close(self):
        for process in (self.trainer, self.recorder):
            if process is not None and process.poll() is None:
                process.kill()
                process.communicate() if process is self.recorder else process.wait()
        self.ros.close()


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    graph = Cell(tmp_path_factory.mktemp("cell"))
    assert wait_until(lambda: graph.step_pub.get_subscription_count() >= len(CAMERAS), timeout=20)
    # the annotator, the recorder and this node on every camera; the server also on cam0
    assert wait_until(lambda: all(graph.client.count_subscribers(f"/{c}/image_raw") >= 2 for c in CAMERAS), 20)
    time.sleep(1.0)
    yield graph
    graph.close()


def found_labels(reply) -> dict[str, tuple]:
    best = {}
    for instance in reply.result.instances:
        if instance.label not in best:
            best[instance.label] = (instance.x, instance.y, instance.width, instance.height)
    return best


def detects(cell: Cell, labels: list[str], min_box_iou: float = 0.3, timeout: float = 240.0):
    """Ask until every label is found at its true place (the trainer keeps learning and the
    server keeps swapping checkpoints meanwhile); returns the last reply."""
    image, truth = scene_image(labels)
    deadline = time.monotonic() + timeout
    reply = None
    while time.monotonic() < deadline:
        assert cell.trainer.poll() is None, cell.trainer_output()
        reply = cell.request(image)
        if reply.success:
            found = found_labels(reply)
            if all(label in found and box_iou(found[label], truth[label]) >= min_box_iou for label in labels):
                return reply
        time.sleep(3.0)
    raise AssertionError(f"{labels} not all found within {timeout:g} s; last reply: {reply.message} "
                         f"{found_labels(reply) if reply and reply.success else ''}; truth {truth}")


def test_detect_before_any_model_is_a_clear_refusal(cell):
    image, _ = scene_image(["windex"])
    reply = cell.request(image)
    assert not reply.success and "no child model yet" in reply.message


def test_two_items_taught_from_replayed_frames_are_learnt_and_detected(cell):
    cell.start_trainer()
    replies = [cell.teach_item(label) for label in ITEMS[:2]]
    assert [r.class_id for r in replies] == [1, 2]
    assert all(r.images_collected >= 0.8 * len(CAMERAS) * cell.frames_per_item[ITEMS[0]] for r in replies), replies
    listed = call_service(cell.list_items, ListItems.Request())
    assert list(listed.labels) == ITEMS[:2] and list(listed.class_ids) == [1, 2]
    with ItemStore(cell.store_dir) as store:
        assert store.labels() == {1: "composition_book", 2: "windex"}
    reply = detects(cell, ITEMS[:2])
    assert cell.server.tutor is not None and cell.server.model.detector.split == "tutor_boxes"
    assert reply.result.model_version >= 1 and reply.result.inference_ms > 0
    assert {i.label for i in reply.result.instances} <= set(ITEMS[:2])
    class_map = image_msg_to_array(reply.result.class_labels)
    assert class_map.shape == (240, 320) and set(np.unique(class_map)) <= {0, 1, 2}
    instance_map = image_msg_to_array(reply.result.instance_labels)
    for instance in reply.result.instances:  # each pick point on its own instance's pixels
        assert instance_map[instance.pick_y, instance.pick_x] == instance.instance_id
        assert 1.0 <= instance.pick_clearance_px <= max(instance.width, instance.height)


def test_an_item_taught_while_training_runs_is_learnt_without_a_restart(cell):
    pid = cell.trainer.pid
    with cell.lock:
        version_before = cell.checkpoint_msgs[-1].model_version
    cell.teach_item(ITEMS[2])
    assert wait_until(lambda: cell.checkpoint_msgs[-1].model_version > version_before
                      and "crayons" in cell.checkpoint_msgs[-1].class_labels, timeout=60), cell.trainer_output()
    assert list(cell.checkpoint_msgs[-1].class_ids) == [1, 2, 3]
    detects(cell, ["crayons", "windex"])
    assert cell.trainer.pid == pid and cell.trainer.poll() is None
    assert "learning new item(s): crayons" in cell.trainer_output()

    # the validation scenes (4, full within seconds) take the new item in, so the operator
    # sees it being learnt: its IoU in the trainer's status, and in list_items at a checkpoint
    def validated(msg) -> bool:
        ious = dict(zip(msg.class_labels, msg.validation_class_iou))
        return all(math.isfinite(ious.get(label, math.nan)) for label in ITEMS[:3])
    assert wait_until(lambda: (status := cell.latest_status()) is not None and validated(status), timeout=90), \
        cell.trainer_output()
    assert wait_until(lambda: validated(cell.checkpoint_msgs[-1]), timeout=30), cell.trainer_output()
    # the checkpoint file carries the validation it was announced with, for quickseg_models list
    announced = cell.checkpoint_msgs[-1]
    written = summarise(cell.checkpoints / checkpoint_name(announced.model_version))
    assert written.version == announced.model_version and written.error == ""
    assert written.validation_miou == pytest.approx(announced.validation_miou, abs=1e-3)
    def listed_validated() -> bool:  # the annotator hears the same checkpoint a moment later, or sooner
        listed = call_service(cell.list_items, ListItems.Request())
        return len(listed.validation_iou) == 3 and all(0.0 <= iou <= 100.0 for iou in listed.validation_iou)
    assert wait_until(listed_validated, timeout=10, interval=0.5)


def test_a_killed_trainer_resumes_with_its_class_table_while_detection_keeps_answering(cell):
    image, _ = scene_image(["windex"])
    answers, stop = [], threading.Event()

    def ask():
        while not stop.is_set():
            answers.append(cell.request(image).success)
            time.sleep(0.2)
    asker = threading.Thread(target=ask)
    asker.start()
    try:
        with cell.lock:
            table = list(cell.checkpoint_msgs[-1].class_labels)
        cell.trainer.send_signal(signal.SIGKILL)
        cell.trainer.wait()
        restarted_ns = cell.client.get_clock().now().nanoseconds
        cell.start_trainer()
        assert wait_until(lambda: "resumed from" in cell.trainer_output(), timeout=60), cell.trainer_output()

        def training_again() -> bool:  # a status of the new process: the killed one's last stays in the list
            status = cell.latest_status()
            return (status is not None and Time.from_msg(status.header.stamp).nanoseconds > restarted_ns
                    and list(status.class_labels) == table and status.images_per_second > 0)
        assert wait_until(training_again, timeout=60)
    finally:
        stop.set()
        asker.join()
    assert len(answers) >= 5 and all(answers), f"{answers.count(False)} of {len(answers)} requests failed"


def test_an_item_forgotten_is_out_of_the_store_the_bank_the_child_and_the_answers_and_can_be_taught_again(cell):
    forget = cell.client.create_client(ForgetItem, "/forget_item")
    # from a shell, as an operator would (quickseg_items: the annotator's services, no ros2 CLI needed)
    refused = subprocess.run([str(BIN / "quickseg_items"), "forget", "glue"], capture_output=True, text=True,
                             timeout=60)
    assert (refused.returncode, refused.stdout) == (1, "no item 'glue' (items: composition_book, windex, crayons)\n")
    bad = call_service(forget, ForgetItem.Request(label="../crayons"))
    assert not bad.success and bad.message.startswith("refused label: label is path-like"), bad.message
    image, _ = scene_image(["crayons", "windex"])
    with cell.lock:
        version_before = cell.checkpoint_msgs[-1].model_version
    reply = call_service(forget, ForgetItem.Request(label="Crayons"))
    assert reply.success and reply.class_id == 3, reply.message
    assert reply.images_removed >= 0.8 * len(CAMERAS) * cell.frames_per_item["crayons"], reply.message
    # the server takes it out of the model it serves at once, before any new checkpoint
    assert wait_until(lambda: 3 not in cell.server.model.child.labels, timeout=10)
    answer = cell.request(image, targets=["crayons", "windex"])
    assert answer.success and "not learnt: crayons" in answer.message
    assert "crayons" not in found_labels(cell.request(image))
    assert 3 not in np.unique(image_msg_to_array(cell.request(image).result.class_labels))
    listed = subprocess.run([str(BIN / "quickseg_items"), "list"], capture_output=True, text=True, timeout=60)
    assert listed.returncode == 0 and [line.split()[:2] for line in listed.stdout.splitlines()] == [
        ["class", "label"], ["1", "composition_book"], ["2", "windex"]], listed.stdout
    with ItemStore(cell.store_dir) as store:
        assert store.forgotten() == {3: "crayons"} and set(store.count_by_class()) == {1, 2}
    assert wait_until(lambda: 3 not in cell.generator.views_by_class, timeout=10)
    # the trainer: out of its class table, and a checkpoint without it follows
    assert wait_until(lambda: cell.checkpoint_msgs[-1].model_version > version_before
                      and list(cell.checkpoint_msgs[-1].class_ids) == [1, 2], timeout=60), cell.trainer_output()
    assert "forgot item(s) crayons" in cell.trainer_output()
    newest = ChildModel.load(checkpoint_files(cell.checkpoints)[-1])
    assert newest.labels == {1: "composition_book", 2: "windex"} and newest.forgotten == {3}
    # taught again under the same name: a new class (the recording has no more frames to show it)
    again = call_service(cell.teach, TeachItem.Request(label="crayons", start=True))
    assert (again.success, again.class_id, again.images_collected) == (True, 4, 0), again.message
    busy = call_service(forget, ForgetItem.Request(label="crayons"))
    assert (busy.success, busy.message) == (False, "'crayons' is being taught: stop teaching it first")
    assert call_service(cell.teach, TeachItem.Request(label="crayons", start=False)).success
    # a node that starts later has the item table, what was forgotten included (transient-local)
    late = []
    cell.ros.node("late_planner").create_subscription(ItemTable, "/items", late.append, latched_qos())
    assert wait_until(lambda: late, timeout=10)
    assert (list(late[-1].class_ids), list(late[-1].labels)) == ([1, 2, 4], [*ITEMS[:2], "crayons"])
    assert (list(late[-1].forgotten_class_ids), list(late[-1].forgotten_labels)) == ([3], ["crayons"])


def test_an_item_renamed_keeps_its_class_and_what_was_learnt_and_is_answered_under_its_new_name(cell):
    rename = cell.client.create_client(RenameItem, "/rename_item")
    taken = call_service(rename, RenameItem.Request(label="windex", new_label="Composition Book"))
    assert (taken.success, taken.message) == (False, "refused label: 'composition_book' is already an item (class 1)")
    image, _ = scene_image(["windex"])
    with cell.lock:
        version_before = cell.checkpoint_msgs[-1].model_version
    reply = call_service(rename, RenameItem.Request(label="windex", new_label="Glass Cleaner"))
    assert (reply.success, reply.class_id) == (True, 2), reply.message
    # the server answers under the new name at once, from the same child
    assert wait_until(lambda: cell.server.model.child.labels.get(2) == "glass_cleaner", timeout=10)
    answer = cell.request(image, targets=["Glass Cleaner", "windex"])
    assert answer.success and "not learnt: windex" in answer.message
    assert {i.label for i in answer.result.instances} <= {"glass_cleaner"}
    assert wait_until(lambda: cell.checkpoint_msgs[-1].model_version > version_before
                      and list(cell.checkpoint_msgs[-1].class_labels)[:2] == ["composition_book", "glass_cleaner"],
                      timeout=60), cell.trainer_output()
    assert "renamed 'windex' to 'glass_cleaner' (class 2)" in cell.trainer_output()
    with ItemStore(cell.store_dir) as store:
        assert store.labels()[2] == "glass_cleaner" and store.count_by_class()[2] > 0
    # and back, from a shell: the tests below know it as windex
    back = subprocess.run([str(BIN / "quickseg_items"), "rename", "glass_cleaner", "windex"], capture_output=True,
                          text=True, timeout=60)
    assert (back.returncode, back.stdout) == (0, "renamed 'glass_cleaner' (class 2) to 'windex'\n"), back.stderr
    assert wait_until(lambda: list(cell.checkpoint_msgs[-1].class_labels)[:2] == ITEMS[:2], timeout=60)
    assert wait_until(lambda: cell.server.model.child.labels.get(2) == "windex", timeout=10)
    listed = call_service(cell.list_items, ListItems.Request())
    assert list(listed.labels) == [*ITEMS[:2], "crayons"] and list(listed.class_ids) == [1, 2, 4]


def test_several_clients_at_once_get_their_own_answers(cell):
    cell.trainer.send_signal(signal.SIGINT)  # a fixed model, so answers can be compared
    assert cell.trainer.wait(timeout=30) == 0, cell.trainer_output()
    time.sleep(1.0)
    images = [scene_image(labels)[0] for labels in (["windex"], ["crayons"], ["composition_book", "windex"])]
    expected = [[(i.label, i.x, i.y, i.width, i.height) for i in cell.request(image).result.instances]
                for image in images]
    clients = [cell.ros.node(f"planner_{k}").create_client(DetectInstances, "/detect_instances") for k in range(4)]
    results = {}

    def work(k):
        for n in range(3):
            which = (k + n) % len(images)
            reply = call_service(clients[k], DetectInstances.Request(image=array_to_image_msg(images[which], "rgb8")))
            results[(k, n)] = (which, reply.success,
                               [(i.label, i.x, i.y, i.width, i.height) for i in reply.result.instances])
    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert len(results) == 12
    for (k, n), (which, success, instances) in results.items():
        assert success and instances == expected[which], (k, n, which)
    assert len({tuple(e) for e in expected}) == 3, "the three images have different answers"


def test_the_target_filter_and_the_camera_frame_request(cell):
    image, _ = scene_image(["composition_book", "windex"])
    reply = cell.request(image, targets=["windex", "no_such_item"])
    assert reply.success and {i.label for i in reply.result.instances} <= {"windex"}
    assert "not learnt: no_such_item" in reply.message
    cell.step_pub.publish(UInt32(data=cell.steps_done))  # a fresh frame from cam0
    time.sleep(0.5)
    reply = call_service(cell.detect, DetectInstances.Request())  # no image: the camera's latest frame
    assert reply.success or "stale" in reply.message or "no frame" in reply.message, reply.message


def test_a_bag_of_the_live_frames_replayed_through_the_graph_gives_the_same_annotations(cell):
    cell.recorder.send_signal(signal.SIGINT)
    output, _ = cell.recorder.communicate(timeout=30)
    assert cell.recorder.returncode == 0, output
    replay = RosGraph()
    try:
        ctx = replay.context
        for camera in CAMERAS:  # the same nodes in the /replay namespace, frames from the bag
            replay.add(CameraDriver(f"{camera}_driver", namespace="replay", context=ctx, parameter_overrides=[
                Parameter("camera_name", value=camera), Parameter("source_type", value="bag"),
                Parameter("source", value=str(cell.bag)), Parameter("bag_topic", value=f"/{camera}/image_raw"),
                Parameter("restamp", value=False), Parameter("trigger", value="platform_step"),
                Parameter("platform_step_topic", value="/replay/platform/step")]))
        replay.add(TutorAnnotator(namespace="replay", context=ctx, parameter_overrides=[
            Parameter("cameras", value=list(CAMERAS)), Parameter("store_dir", value=str(cell.root / "replay_store"))]))
        node = replay.node("replay_cell")
        teach = node.create_client(TeachItem, "/replay/teach_item")
        steps = node.create_publisher(UInt32, "/replay/platform/step", reliable_qos(20))
        annotated = []
        node.create_subscription(AnnotatedImage, "/replay/annotated_images", annotated.append, reliable_qos(100))
        assert wait_until(lambda: steps.get_subscription_count() >= len(CAMERAS), 20)
        assert wait_until(lambda: all(node.count_subscribers(f"/replay/{c}/image_raw") >= 1 for c in CAMERAS), 20)
        time.sleep(1.0)
        for label in ITEMS[:2]:
            assert call_service(teach, TeachItem.Request(label=label, start=True)).success
            for _ in range(cell.frames_per_item[label]):
                steps.publish(UInt32(data=0))
                time.sleep(0.25)
            time.sleep(3.0)
            assert call_service(teach, TeachItem.Request(label=label, start=False)).success
    finally:
        replay.close()
    with ItemStore(cell.store_dir) as live_store, ItemStore(cell.root / "replay_store") as replay_store:
        live = {(r.camera, r.stamp): r for r in live_store.load_all() if r.label in ITEMS[:2]}
        replayed = {(r.camera, r.stamp): r for r in replay_store.load_all()}
    common = [k for k in live if k in replayed and replayed[k].label == live[k].label]
    assert len(common) >= 0.8 * len(live), f"{len(common)} of {len(live)} live annotations replayed"
    for key in common:
        assert replayed[key].final_box == live[key].final_box, key
        assert np.array_equal(replayed[key].mask, live[key].mask), key
