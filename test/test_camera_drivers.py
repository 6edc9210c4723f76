"""Camera drivers on a real ROS graph: five at once, every frame in order, platform steps,
bag replay, and bad input that leaves the driver running."""
import time

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import UInt32

from conftest import make_image_folder, numbered_image, wait_until
from quickseg_ros.bag_io import BagWriter
from quickseg_ros.image_conversion import array_to_image_msg, image_msg_to_array
from quickseg_ros.nodes.camera_driver import CameraDriver
from quickseg_ros.recording import SAMPLE_RECORDING
from quickseg_ros.ros_helpers import reliable_qos, sensor_qos

CAMERAS = [f"cam{k}" for k in range(5)]
# Best effort like the drivers' sensor-data QoS, but a deep history: a listener that keeps
# every frame even when this busy test process is slow to take them.
KEEP_EVERY_FRAME = QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT)


def driver(ros, camera, **params):
    overrides = [Parameter("camera_name", value=camera)] + [Parameter(k, value=v) for k, v in params.items()]
    return ros.add(CameraDriver(f"{camera}_driver", context=ros.context, parameter_overrides=overrides))


def collect(ros, camera, msg_type=Image, suffix="image_raw", qos=KEEP_EVERY_FRAME, raw=False):
    received = []
    ros.node(f"listener_{camera}_{suffix}").create_subscription(
        msg_type, f"/{camera}/{suffix}", received.append, qos, raw=raw)
    return received


def stamp_ns(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def test_five_drivers_publish_every_frame_in_order(ros, tmp_path):
    folders = {}
    for k, camera in enumerate(CAMERAS):
        folders[camera] = make_image_folder(tmp_path / camera, 12, start=k * 12)
    images = {c: collect(ros, c) for c in CAMERAS}
    infos = {c: collect(ros, c, CameraInfo, "camera_info") for c in CAMERAS}
    drivers = [driver(ros, c, source_type="folder", source=str(tmp_path / c), rate_hz=25.0,
                      wait_for_subscribers_s=10.0) for c in CAMERAS]
    assert wait_until(lambda: all(d.finished.is_set() for d in drivers), timeout=30)
    assert wait_until(lambda: all(len(infos[c]) == 12 for c in CAMERAS), timeout=5)
    for camera in CAMERAS:
        got = images[camera]
        assert len(got) == 12, f"{camera} received {len(got)} of 12 frames"
        for msg, expected in zip(got, folders[camera]):
            assert (msg.encoding, msg.header.frame_id) == ("rgb8", f"{camera}_optical_frame")
            np.testing.assert_array_equal(image_msg_to_array(msg), expected[:, :, ::-1])
        stamps = [stamp_ns(m) for m in got]
        assert all(a < b for a, b in zip(stamps, stamps[1:])), "stamps must strictly increase"
        assert [stamp_ns(i) for i in infos[camera]] == stamps
        assert (infos[camera][0].width, infos[camera][0].height) == (64, 48)


def test_camera_drivers_executable_hosts_five_named_nodes(ros, processes, image_folder):
    folder, frames = image_folder
    images = {c: collect(ros, c) for c in CAMERAS}
    process = processes.start("camera_drivers", "--ros-args", "-p", "source_type:=folder", "-p",
                              f"source:={folder}", "-p", "rate_hz:=20.0", "-p", "wait_for_subscribers_s:=15.0",
                              "-p", "encoding:=bgr8")
    probe = ros.node("graph_probe")
    assert wait_until(lambda: {f"{c}_driver" for c in CAMERAS} <= set(probe.get_node_names()), timeout=15)
    assert wait_until(lambda: all(len(images[c]) == 12 for c in CAMERAS), timeout=30), \
        {c: len(v) for c, v in images.items()}
    for camera in CAMERAS:
        for msg, expected in zip(images[camera], frames):
            assert msg.encoding == "bgr8"
            np.testing.assert_array_equal(image_msg_to_array(msg), expected)
    output = processes.stop(process)
    assert process.returncode == 0, output
    assert output.count("replay finished after 12 frames") == 5


def test_platform_step_trigger_emits_one_frame_per_step(ros, image_folder):
    folder, frames = image_folder
    images = collect(ros, "cam0")
    cam = driver(ros, "cam0", source_type="folder", source=str(folder), trigger="platform_step",
                 wait_for_subscribers_s=10.0)
    steps = ros.node("platform").create_publisher(UInt32, "/platform/step", reliable_qos(50))
    assert wait_until(lambda: steps.get_subscription_count() > 0 and cam.image_pub.get_subscription_count() > 0)
    time.sleep(0.5)
    for step in range(5):
        steps.publish(UInt32(data=step))
        time.sleep(0.05)
    assert wait_until(lambda: len(images) == 5, timeout=10)
    time.sleep(0.5)
    assert len(images) == 5 and cam.frames_published == 5
    for msg, expected in zip(images, frames):
        np.testing.assert_array_equal(image_msg_to_array(msg), expected[:, :, ::-1])


def test_a_driver_reports_the_readers_its_publisher_has_matched_and_a_missing_source(ros, image_folder, tmp_path):
    # what a cell waits on before it steps the platform (the demo's frames_would_arrive): a
    # best-effort frame sent before the driver has matched a reader never reaches it
    from diagnostic_msgs.msg import DiagnosticArray

    folder, _ = image_folder
    cam = driver(ros, "cam0", source_type="folder", source=str(folder), trigger="platform_step")
    assert wait_until(lambda: cam._source is not None)
    level, message, values = cam._health()
    assert (level, message, values["image subscribers"], values["frames published"]) == (0, "publishing", 0, 0)
    collect(ros, "cam0")
    assert wait_until(lambda: cam._health()[2]["image subscribers"] == 1)
    seen = []
    ros.node("diagnostics_listener").create_subscription(DiagnosticArray, "/diagnostics", seen.append, 10)
    assert wait_until(lambda: any(status.name == "cam0_driver: health"
                                  and {kv.key: kv.value for kv in status.values}.get("image subscribers") == "1"
                                  for array in seen for status in array.status), timeout=10)
    missing = driver(ros, "cam1", source_type="folder", source=str(tmp_path / "not_there"), retry_s=0.2)
    assert wait_until(lambda: missing._health()[0] == 2)  # ERROR, with the reason
    assert "not_there" in missing._health()[1] and "retrying every 0.2 s" in missing._health()[1]


def test_bag_source_replays_recorded_bytes_unchanged(ros, tmp_path):
    from rclpy.serialization import serialize_message

    bag = tmp_path / "cams"
    recorded = []
    with BagWriter(bag, "mcap") as writer:
        writer.add_topic("/cam3/image_raw", "sensor_msgs/msg/Image")
        for i in range(8):
            msg = array_to_image_msg(numbered_image(i)[:, :, ::-1].copy(), "rgb8")
            msg.header.frame_id, msg.header.stamp.sec = "recorded_frame", 100 + i
            recorded.append(serialize_message(msg))
            writer.write("/cam3/image_raw", (100 + i) * 10**9 // 20, recorded[-1])  # 20 Hz
    raw = collect(ros, "cam3", raw=True)
    cam = driver(ros, "cam3", source_type="bag", source=str(bag), restamp=False, wait_for_subscribers_s=10.0)
    assert wait_until(lambda: cam.finished.is_set(), timeout=20)
    assert wait_until(lambda: len(raw) == 8, timeout=5)
    assert raw == recorded


def test_a_compressed_bag_replays_decoded_with_its_headers_and_a_broken_frame_is_skipped(ros, tmp_path):
    import cv2
    from rcl_interfaces.msg import Log
    from rclpy.qos import DurabilityPolicy
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import CompressedImage

    bag = tmp_path / "compressed"  # what image_transport's compressed transport records: PNG here, lossless
    with BagWriter(bag, "sqlite3") as writer:
        writer.add_topic("/cam1/image_raw/compressed", "sensor_msgs/msg/CompressedImage")
        for i in range(7):
            data = cv2.imencode(".png", numbered_image(i))[1].tobytes()
            if i == 3:  # a frame cut short (a recorder killed mid-write): skipped, not published wrong
                data = cv2.imencode(".jpg", numbered_image(i))[1].tobytes()[:300]
            msg = CompressedImage(format="bgr8; png compressed bgr8", data=data)
            msg.header.frame_id, msg.header.stamp.sec = "recorded_frame", 100 + i
            writer.write("/cam1/image_raw/compressed", (100 + i) * 10**9 // 20, serialize_message(msg))
    logs = []
    rosout = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    ros.node("rosout_listener").create_subscription(
        Log, "/rosout", lambda m: logs.append(m.msg) if m.name == "cam1_driver" else None, rosout)
    images = collect(ros, "cam1")
    infos = collect(ros, "cam1", CameraInfo, "camera_info")
    # no bag_topic: the bag has no /cam1/image_raw, so the driver takes /cam1/image_raw/compressed
    cam = driver(ros, "cam1", source_type="bag", source=str(bag), restamp=False, wait_for_subscribers_s=10.0)
    assert wait_until(lambda: cam.finished.is_set(), timeout=20)
    assert wait_until(lambda: len(images) == 6 and len(infos) == 6, timeout=5)
    assert cam.frames_published == 6
    for msg, i in zip(images, (0, 1, 2, 4, 5, 6)):
        assert (msg.encoding, msg.header.frame_id, msg.header.stamp.sec) == ("rgb8", "recorded_frame", 100 + i)
        np.testing.assert_array_equal(image_msg_to_array(msg), numbered_image(i)[:, :, ::-1])
    assert [stamp_ns(m) for m in infos] == [stamp_ns(m) for m in images]
    assert wait_until(lambda: any("cannot publish frame 3" in m and "JPEG is truncated" in m for m in logs), timeout=5)
    assert any("/cam1/image_raw/compressed (compressed, decoded to Image)" in m for m in logs)


def test_missing_folder_is_reported_and_the_driver_waits_for_it(ros, processes, tmp_path):
    folder = tmp_path / "not_yet"
    images = collect(ros, "cam0")
    # looping: the 4 frames come again and again, so a subscription that matches late (DDS
    # discovery on a loaded machine) still sees them (once, they could all pass before it)
    process = processes.start("camera_driver", "--ros-args", "-p", "source_type:=folder", "-p",
                              f"source:={folder}", "-p", "rate_hz:=20.0", "-p", "retry_s:=0.2", "-p", "loop:=true")
    time.sleep(2.0)
    assert process.poll() is None, "the driver must keep running"
    assert images == []
    make_image_folder(folder, 4)
    assert wait_until(lambda: len(images) >= 3, timeout=15)
    output = processes.stop(process)
    assert f"image folder '{folder}' does not exist; retrying every 0.2 s" in output


def test_bag_without_the_topic_is_reported(processes, tmp_path):
    bag = tmp_path / "other"
    with BagWriter(bag, "sqlite3") as writer:
        writer.add_topic("/cam1/image_raw", "sensor_msgs/msg/Image")
    process = processes.start("camera_driver", "--ros-args", "-p", "camera_name:=cam4", "-p", "source_type:=bag",
                              "-p", f"source:={bag}", "-p", "retry_s:=0.5")
    time.sleep(3.0)
    assert process.poll() is None, "the driver must keep running"
    output = processes.stop(process)
    assert (f"bag '{bag}' has no topic '/cam4/image_raw' or '/cam4/image_raw/compressed'; its image topics: "
            f"/cam1/image_raw") in output


@pytest.mark.parametrize("params, message", [
    (["source_type:=usb"], "source_type 'usb' is not one of sample, folder, bag, opencv"),
    (["encoding:=rgba8"], "encoding 'rgba8' is not one of rgb8, bgr8"),
    (["source_type:=folder"], "source_type 'folder' needs the 'source' parameter"),
    (["trigger:=sometimes"], "trigger 'sometimes' is not one of timer, platform_step"),
])
def test_bad_parameters_stop_the_driver_with_a_clear_message(processes, params, message):
    args = ["--ros-args"] + [x for p in params for x in ("-p", p)]
    process = processes.start("camera_driver", *args)
    output, _ = process.communicate(timeout=20)
    assert process.returncode == 2
    assert message in output


def test_sample_source_publishes_the_shipped_recording_with_calibration(ros):
    images = collect(ros, "cam2")
    infos = collect(ros, "cam2", CameraInfo, "camera_info")
    driver(ros, "cam2", source_type="sample", rate_hz=30.0, wait_for_subscribers_s=10.0)
    assert wait_until(lambda: len(images) >= 3 and len(infos) >= 3, timeout=15)
    first = image_msg_to_array(images[0])
    import cv2
    expected = cv2.imread(str(SAMPLE_RECORDING / "cam2" / "00_composition_book" / "00.jpg"))[:, :, ::-1]
    np.testing.assert_array_equal(first, expected)
    assert list(infos[0].k) == [570.0, 0.0, 319.5, 0.0, 570.0, 239.5, 0.0, 0.0, 1.0]


def test_a_deeper_frame_reader_is_sensor_data_qos_in_all_but_its_depth():
    # so it matches every best-effort camera, as qos_profile_sensor_data does; never shallower
    for depth, kept in ((12, 12), (2, 5)):
        qos = sensor_qos(depth)
        assert qos.depth == kept
        for policy in ("history", "reliability", "durability", "lifespan", "deadline", "liveliness"):
            assert getattr(qos, policy) == getattr(qos_profile_sensor_data, policy), policy
