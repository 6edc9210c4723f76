"""quickseg_detect, a planner's request from a shell: its usage errors, an unreadable image, no
server answering, and against a real detection server its table and picture, which must say
what the service itself answers for the same image."""
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
from rclpy.parameter import Parameter

from conftest import call_service, wait_until
from quickseg_msgs.msg import Instance, InstanceArray
from quickseg_msgs.srv import DetectInstances
from quickseg_ros.child import ChildConfig, ChildTrainer
from quickseg_ros.child_eval import load_rendered_clutter
from quickseg_ros.image_conversion import array_to_image_msg
from quickseg_ros.nodes.detect import instance_table
from quickseg_ros.nodes.detection_server import DetectionServer

BIN = Path(sys.executable).parent


def run(*words, timeout=90):
    return subprocess.run([str(BIN / "quickseg_detect"), *map(str, words)], capture_output=True, text=True,
                          timeout=timeout)


def test_the_instance_table_has_a_line_per_instance_with_its_pick_point():
    result = InstanceArray(instances=[
        Instance(instance_id=2, label="windex", score=0.875, x=10, y=20, width=30, height=40, visible_pixels=900,
                 pick_x=25, pick_y=41, pick_clearance_px=12.5),
        Instance(instance_id=1, label="duct_tape", score=0.5, x=0, y=0, width=5, height=5, visible_pixels=20,
                 pick_x=2, pick_y=2, pick_clearance_px=3.0)])
    assert instance_table(result).splitlines() == [
        " id  label      score       box x, y, w, h   pixels  pick x, y  clearance px",
        "  2  windex      0.88       10, 20, 30, 40      900     25, 41          12.5",
        "  1  duct_tape   0.50           0, 0, 5, 5       20       2, 2           3.0"]
    assert instance_table(InstanceArray()) == "no instances"


def test_usage_errors_an_unreadable_image_and_no_server_are_said_plainly(tmp_path):
    usage = run()
    assert usage.returncode == 2 and "give image files or --camera" in usage.stderr
    both = run(tmp_path / "a.png", "--camera")
    assert both.returncode == 2 and "give image files or --camera (not both)" in both.stderr
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    broken = run(tmp_path / "broken.png")
    assert broken.returncode == 2 and f"cannot read an image from '{tmp_path / 'broken.png'}'" in broken.stderr
    alone = run("--camera", "--timeout", "1", "--ros-args", "-r", "__ns:=/no_cell_here")
    assert alone.returncode == 2
    assert "no /no_cell_here/detect_instances service within 1 s: is the detection_server running" in alone.stderr


def test_against_a_real_server_it_prints_what_the_service_answers_and_draws_it(ros, tmp_path):
    checkpoints = tmp_path / "checkpoints"
    ChildTrainer(ChildConfig(train_size=(160, 120)), {1: "windex", 2: "duct_tape"}).save(checkpoints)
    server = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value="")]))
    assert wait_until(lambda: server.model is not None, timeout=30)
    scene = load_rendered_clutter()[0]
    image_file = tmp_path / "tote.png"
    cv2.imwrite(str(image_file), cv2.cvtColor(scene.image, cv2.COLOR_RGB2BGR))
    shown = run(image_file, "-o", tmp_path / "pictures")
    assert shown.returncode == 0, shown.stdout + shown.stderr
    # the same request straight to the service: the tool must print exactly its instances
    client = ros.node("planner").create_client(DetectInstances, "/detect_instances")
    reply = call_service(client, DetectInstances.Request(image=array_to_image_msg(scene.image, "rgb8")))
    assert reply.success
    lines = shown.stdout.splitlines()
    count = len(reply.result.instances)
    assert lines[0].startswith(f"{image_file}: model v1, {count} instance{'' if count == 1 else 's'}, ")
    assert lines[1:1 + max(1, len(reply.result.instances) + 1)] == instance_table(reply.result).splitlines()
    picture = cv2.imread(str(tmp_path / "pictures" / "tote_detections.png"))
    assert picture.shape == (480, 1280, 3), "the image beside its detections"
    assert np.array_equal(cv2.cvtColor(picture[:, :640], cv2.COLOR_BGR2RGB), scene.image)
    assert lines[-1] == f"wrote {tmp_path / 'pictures' / 'tote_detections.png'}"
    # a refusal is the server's reason, exit status 1
    refused = run(image_file, "--min-score", "1.5")
    assert refused.returncode == 1 and "refused: " in refused.stdout and "min_score" in refused.stdout
    camera = run("--camera")
    assert camera.returncode == 1 and "no image and no camera" in camera.stdout
