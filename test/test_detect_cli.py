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
    fresh = run(tmp_path / "a.png", "--fresh")
    assert fresh.returncode == 2 and "--fresh goes with --camera" in fresh.stderr
    for roi in ("1,2,3", "a,b,c,d", "0,-1,40,40"):
        bad = run(tmp_path / "a.png", "--roi", roi)
        assert bad.returncode == 2 and "--roi takes x,y,width,height" in bad.stderr, roi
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
    # --roi is the request's region: the answer names the child input of that share of the image
    region = run(image_file, "--roi", "0,0,320,240")
    assert region.returncode == 0 and "its input 80x64" in region.stdout, region.stdout + region.stderr
    outside = run(image_file, "--roi", "400,0,320,240")
    assert outside.returncode == 1 and "does not lie within the 640x480 image" in outside.stdout


def test_with_depth_and_a_calibration_it_prints_each_pick_in_3d(ros, tmp_path):
    from test_pick_3d_service import H, K, W, plane_depth, whole_frame_child

    whole_frame_child(tmp_path / "checkpoints")
    server = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(tmp_path / "checkpoints")), Parameter("camera", value="")]))
    assert wait_until(lambda: server.model is not None, timeout=30)
    image = np.full((H, W, 3), 120, np.uint8)
    cv2.imwrite(str(tmp_path / "tote.png"), image)
    millimetres = np.round(plane_depth() * 1000).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "tote_depth.png"), millimetres)
    np.save(tmp_path / "tote_depth.npy", plane_depth())
    (tmp_path / "cam.yaml").write_text(
        f"image_width: {W}\nimage_height: {H}\ncamera_name: cam0\ndistortion_model: plumb_bob\n"
        f"camera_matrix: {{rows: 3, cols: 3, data: {K}}}\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n"
        "rectification_matrix: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}\n"
        "projection_matrix: {rows: 3, cols: 4, data: [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]}\n")
    info = server_camera_info(tmp_path / "cam.yaml")
    client = ros.node("planner").create_client(DetectInstances, "/detect_instances")
    for depth_file, encoding in ((tmp_path / "tote_depth.png", "16UC1"), (tmp_path / "tote_depth.npy", "32FC1")):
        shown = run(tmp_path / "tote.png", "--depth", depth_file, "--camera-info", tmp_path / "cam.yaml")
        assert shown.returncode == 0, shown.stdout + shown.stderr
        depth = millimetres if encoding == "16UC1" else plane_depth()
        reply = call_service(client, DetectInstances.Request(image=array_to_image_msg(image[:, :, ::-1].copy(),
                                                                                      "rgb8"),
                                                             depth=array_to_image_msg(depth, encoding),
                                                             camera_info=info))
        (instance,) = reply.result.instances
        assert instance.pick_3d_valid
        lines = shown.stdout.splitlines()
        assert lines[1:3] == instance_table(reply.result).splitlines()
        assert "pick x, y, z m" in lines[1]
        p = instance.pick_position
        assert f"{p.x:.3f}, {p.y:.3f}, {p.z:.3f}" in lines[2]
    for words, reason in (((tmp_path / "tote.png", "--depth", tmp_path / "tote_depth.png"), "go together"),
                          ((tmp_path / "tote.png", "--depth", tmp_path / "tote_depth.png", tmp_path / "tote.png",
                            "--camera-info", tmp_path / "cam.yaml"), "2 file(s) for 1 image(s)"),
                          ((tmp_path / "tote.png", "--depth", tmp_path / "tote.png", "--camera-info",
                            tmp_path / "cam.yaml"), "not a one-channel 16-bit image"),
                          ((tmp_path / "tote.png", "--depth", tmp_path / "tote_depth.png", "--camera-info",
                            tmp_path / "tote.png"), "calibration")):
        refused = run(*words)
        assert refused.returncode == 2 and reason in refused.stderr, refused.stderr


def server_camera_info(path):
    from quickseg_ros.calibration import load_calibration
    from quickseg_ros.ros_helpers import camera_info_msg
    from std_msgs.msg import Header

    calibration = load_calibration(path)
    return camera_info_msg(calibration, calibration.width, calibration.height, Header())


def test_fresh_asks_for_a_frame_the_camera_takes_after_the_command_starts(ros, tmp_path):
    import threading
    import time

    from sensor_msgs.msg import Image

    checkpoints = tmp_path / "checkpoints"
    ChildTrainer(ChildConfig(train_size=(64, 48)), {1: "windex"}).save(checkpoints)
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value="cam0"),
        Parameter("frame_stale_s", value=120.0), Parameter("fresh_frame_wait_s", value=1.0)]))
    camera_node = ros.node("camera")
    camera = camera_node.create_publisher(Image, "/cam0/image_raw", 10)

    def frame() -> Image:
        msg = array_to_image_msg(np.full((48, 64, 3), 90, np.uint8), "rgb8")
        msg.header.stamp = camera_node.get_clock().now().to_msg()
        return msg
    assert wait_until(lambda: (camera.publish(frame()), node._latest_frame is not None)[1], timeout=20)
    # the camera has gone quiet: its last frame answers a plain request, not a fresh one
    assert run("--camera").returncode == 0
    stale = run("--camera", "--fresh")
    assert stale.returncode == 1 and "frame stamped at or after" in stale.stdout + stale.stderr, stale
    running = threading.Event()

    def stream():
        while not running.is_set():
            camera.publish(frame())
            time.sleep(0.1)
    streamer = threading.Thread(target=stream)
    streamer.start()
    try:
        answered = run("--camera", "--fresh")
    finally:
        running.set()
        streamer.join()
    assert answered.returncode == 0, answered.stdout + answered.stderr
