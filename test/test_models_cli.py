"""Pinning the model a detection server serves, over the real graph: quickseg_models serve,
status, follow and list against a real server; a pin that survives the trainer's pruning and a
restart of the server; the trainer's checkpoints noted but not served while a pin holds; and
every refusal leaving the served model as it was."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter

from conftest import call_service, wait_until
from quickseg_msgs.msg import ItemTable, TrainerStatus
from quickseg_msgs.srv import DetectInstances, ServeCheckpoint
from quickseg_ros.child import ChildConfig, ChildTrainer
from quickseg_ros.image_conversion import array_to_image_msg
from quickseg_ros.nodes.detection_server import DetectionServer
from quickseg_ros.ros_helpers import latched_qos

BIN = Path(sys.executable).parent


def run(*words, timeout=90):
    return subprocess.run([str(BIN / "quickseg_models"), *map(str, words)], capture_output=True, text=True,
                          timeout=timeout)


def trainer_checkpoints(folder: Path, count: int) -> ChildTrainer:
    """``count`` checkpoints of one trainer, version 1 teaching windex, the later ones duct_tape too."""
    trainer = ChildTrainer(ChildConfig(train_size=(64, 48)), {1: "windex"})
    trainer.save(folder)
    trainer.set_labels({1: "windex", 2: "duct_tape"})
    for _ in range(count - 1):
        trainer.save(folder)
    return trainer


def server(ros, folder: Path, *overrides):
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(folder)), Parameter("camera", value=""), *overrides]))
    assert wait_until(lambda: node.model is not None, timeout=30)
    return node


def stop(ros, node) -> None:
    """Take a node out of the graph, as its process ending would."""
    ros.executor.remove_node(node)
    node.destroy_node()
    ros.nodes.remove(node)


def detect_message(client) -> str:
    image = array_to_image_msg(np.zeros((48, 64, 3), np.uint8), "rgb8")
    reply = call_service(client, DetectInstances.Request(image=image, target_labels=["duct_tape"]))
    assert reply.success, reply.message
    return reply.message


def test_a_pin_holds_through_new_checkpoints_pruning_and_a_restart_until_follow(ros, tmp_path):
    folder = tmp_path / "checkpoints"
    trainer = trainer_checkpoints(folder, 3)
    node = server(ros, folder)
    assert node.model.version == 3
    planner = ros.node("planner")
    detect = planner.create_client(DetectInstances, "/detect_instances")
    announce = planner.create_publisher(TrainerStatus, "/child_trainer/checkpoint", latched_qos())

    pinned = run("serve", "1")
    assert pinned.returncode == 0, pinned.stdout + pinned.stderr
    assert pinned.stdout.strip() == ("pinned: serving version 1 from 'child_000001.pt', pinned; the trainer's "
                                     "newest announced: none yet")
    assert node.model.version == 1 and (folder / "pinned_child_000001.pt").is_file()
    message = detect_message(detect)
    assert "by child version 1 (pinned)" in message and message.endswith("not learnt: duct_tape"), message

    # the trainer goes on: its checkpoint is noted, not served
    path = trainer.save(folder)
    announce.publish(TrainerStatus(model_version=4, checkpoint_path=str(path)))
    assert wait_until(lambda: node._newest_announced == 4, timeout=10)
    time.sleep(1.0)
    assert node.model.version == 1
    assert not node._load(path) and node.model.version == 1, "a load under way when the pin came is not swapped in"
    status = run("status")
    assert status.returncode == 0 and status.stdout.strip() == (
        "serving version 1 from 'child_000001.pt', pinned; the trainer's newest announced: 4")
    assert node._health()[:2] == (0, "serving pinned version 1")
    listed = run("list", "--dir", folder).stdout.splitlines()
    assert [line.split()[0] for line in listed[1:]] == ["child_000001.pt", "child_000002.pt", "child_000003.pt",
                                                         "child_000004.pt", "pinned_child_000001.pt"]
    assert listed[1].split()[-1] == "-", "no note: the pin's copy is what is served"
    assert listed[4].endswith("newest") and listed[5].endswith("served, pin of child_000001.pt")

    # pruned by the trainer (its newest kept), then the server restarts: the pin is served again
    for old in ("child_000001.pt", "child_000002.pt"):
        (folder / old).unlink()
    stop(ros, node)
    node = server(ros, folder)
    assert node.model.version == 1 and node._pinned == folder / "pinned_child_000001.pt"

    followed = run("follow")
    assert followed.returncode == 0, followed.stdout + followed.stderr
    assert followed.stdout.strip() == ("following the trainer's newest: serving version 4 from 'child_000004.pt'; "
                                       "the trainer's newest announced: 4")
    assert node.model.version == 4 and not list(folder.glob("pinned_*"))
    assert "(pinned)" not in detect_message(detect)
    path = trainer.save(folder)  # following again: the next checkpoint is served
    announce.publish(TrainerStatus(model_version=5, checkpoint_path=str(path)))
    assert wait_until(lambda: node.model.version == 5, timeout=20)
    again = run("follow")
    assert again.returncode == 0 and again.stdout.startswith("not pinned: serving version 5")


def test_refused_choices_leave_the_served_model_and_the_pin_as_they_were(ros, tmp_path):
    folder = tmp_path / "checkpoints"
    trainer_checkpoints(folder, 2)
    node = server(ros, folder)
    assert run("serve", "2").returncode == 0 and node.model.version == 2
    (folder / "broken.pt").write_bytes((folder / "child_000001.pt").read_bytes()[:4000])
    outside = tmp_path / "outside.pt"
    outside.write_bytes((folder / "child_000001.pt").read_bytes())
    for choice, reason in (("7", "no checkpoint 'child_000007.pt'"), ("broken.pt", "cannot be loaded safely"),
                           ("../outside.pt", "neither a version number nor the name"),
                           (str(outside), "neither a version number nor the name")):
        refused = run("serve", choice)
        assert refused.returncode == 1, refused.stdout + refused.stderr
        assert refused.stdout.startswith("refused: ") and reason in refused.stdout, refused.stdout
        assert refused.stdout.rstrip().endswith("serving version 2 from 'child_000002.pt', pinned; the trainer's "
                                                "newest announced: none yet")
        assert node.model.version == 2 and sorted(p.name for p in folder.glob("pinned_*")) == [
            "pinned_child_000002.pt"]
    # the service itself, as a planner's node would call it
    client = ros.node("cell").create_client(ServeCheckpoint, "/serve_checkpoint")
    reply = call_service(client, ServeCheckpoint.Request(query_only=True, checkpoint="1"))
    assert reply.success and (reply.model_version, reply.checkpoint, reply.pinned) == (2, "child_000002.pt", True)
    reply = call_service(client, ServeCheckpoint.Request(checkpoint="1"))
    assert reply.success and (reply.model_version, reply.checkpoint, reply.pinned) == (1, "child_000001.pt", True)
    assert [p.name for p in folder.glob("pinned_*")] == ["pinned_child_000001.pt"]
    # the cell's item table applies to a pinned model too: renamed, forgotten
    table = ros.node("annotator").create_publisher(ItemTable, "/items", latched_qos())
    table.publish(ItemTable(class_ids=[1], labels=["glass_cleaner"], forgotten_class_ids=[2],
                            forgotten_labels=["duct_tape"]))
    assert wait_until(lambda: node.model.child.labels == {1: "glass_cleaner"}, timeout=10)
    assert node.model.path == node._pinned and node.model.version == 1


def test_the_start_parameter_pins_and_a_pin_that_does_not_load_stops_the_server(ros, tmp_path):
    folder = tmp_path / "checkpoints"
    trainer_checkpoints(folder, 3)
    node = server(ros, folder, Parameter("serve_checkpoint", value="2"))
    assert node.model.version == 2 and node._pinned == folder / "pinned_child_000002.pt"
    stop(ros, node)
    for overrides, reason in (([Parameter("serve_checkpoint", value="../x.pt")], "neither a version number"),
                              ([Parameter("serve_checkpoint", value="9")], "no checkpoint 'child_000009.pt'")):
        with pytest.raises(ValueError, match=reason):
            DetectionServer(context=ros.context, parameter_overrides=[
                Parameter("checkpoint_dir", value=str(folder)), Parameter("camera", value=""), *overrides])
    (folder / "pinned_child_000002.pt").write_bytes(b"damaged")
    with pytest.raises(ValueError) as stopped:
        DetectionServer(context=ros.context, parameter_overrides=[
            Parameter("checkpoint_dir", value=str(folder)), Parameter("camera", value="")])
    assert "the checkpoint pinned does not load" in str(stopped.value)
    assert f"remove '{folder / 'pinned_child_000002.pt'}' to follow the trainer's newest" in str(stopped.value)


def test_without_a_server_the_tool_says_so_and_still_lists_and_keeps(tmp_path):
    folder = tmp_path / "checkpoints"
    trainer_checkpoints(folder, 2)
    alone = run("status", "--timeout", "1", "--ros-args", "-r", "__ns:=/no_cell_here")
    assert alone.returncode == 2
    assert "no /no_cell_here/serve_checkpoint service within 1 s: is the detection_server running" in alone.stderr
    listed = run("list", "--dir", folder, "--timeout", "1", "--ros-args", "-r", "__ns:=/no_cell_here")
    assert listed.returncode == 0 and listed.stdout.splitlines()[-1] == (
        "(no detection server answered: the one served is not marked)")
    kept = run("keep", "1", "first_items", "--dir", folder)
    assert kept.returncode == 0 and kept.stdout.strip() == f"kept '{folder / 'first_items.pt'}': version 1, 1 items"
    assert run("keep", "1", "first_items", "--dir", folder).returncode == 1
    for words, reason in ((("serve",), "serve needs a version"), (("follow", "2"), "follow takes no checkpoint"),
                          (("keep", "1"), "keep needs a version"), (("list", "--dir", tmp_path / "no"),
                                                                    "no checkpoint folder")):
        usage = run(*words)
        assert usage.returncode == 2 and reason in usage.stderr, usage.stderr
