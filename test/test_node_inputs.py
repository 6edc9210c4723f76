"""Bad input into the running nodes: every case gets a clear refusal and the node stays alive.

Labels into TeachItem, malformed and oversized images into DetectInstances and the annotator
(property-based, hypothesis), requests before any model exists, and checkpoints that are
truncated, of another architecture, or a pickle carrying code.
"""
from __future__ import annotations

import pickle
import time
from array import array

import cv2
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from conftest import call_service, wait_until
from quickseg_msgs.msg import TrainerStatus
from quickseg_msgs.srv import DetectInstances, ListItems, TeachItem
from quickseg_ros.child import EDGE_RADIUS, ChildConfig, ChildTrainer
from quickseg_ros.image_conversion import array_to_image_msg
from quickseg_ros.nodes.detection_server import DetectionServer
from quickseg_ros.nodes.tutor_annotator import TutorAnnotator
from quickseg_ros.ros_helpers import latched_qos, reliable_qos


@pytest.fixture
def annotator(ros, tmp_path):
    node = ros.add(TutorAnnotator(context=ros.context, parameter_overrides=[
        Parameter("cameras", value=["cam0"]), Parameter("store_dir", value=str(tmp_path / "store")),
        Parameter("max_pixels", value=640 * 480)]))
    client = ros.node("teacher")
    return node, client.create_client(TeachItem, "/teach_item"), client


# (No NUL case: ROS strings end at the first NUL, so "a\x00b" arrives as "a". Invalid UTF-8
# cannot be sent at all; what it decodes to, U+FFFD or mojibake, is tried.)
@pytest.mark.parametrize("label, reason", [
    ("", "empty label"), ("   ", "empty label"), ("x" * 10_000, "label too long"),
    ("../../etc/passwd", "path-like"), ("a/b", "path-like"), ("C:\\\\items", "path-like"),
    ("caf\u00e9", "non-ASCII"), ("\ufffd\ufffdbad", "non-ASCII"), ("\u00c3\u00a9tiquette", "non-ASCII"),
    ("tab\tlabel", "characters"), ("semi;colon", "characters")])
def test_teach_item_refuses_bad_labels_with_the_reason(annotator, label, reason):
    node, teach, _ = annotator
    reply = call_service(teach, TeachItem.Request(label=label, start=True))
    assert not reply.success and reason in reply.message and reply.class_id == 0, reply.message
    assert node.teaching is None and node.store.labels() == {}


def test_teaching_survives_a_restart_of_the_annotator(ros, annotator, tmp_path):
    node, teach, client = annotator
    reply = call_service(teach, TeachItem.Request(label=" Duct Tape ", start=True))
    assert reply.success and reply.class_id == 1 and "duct_tape" in reply.message
    assert not call_service(teach, TeachItem.Request(label="windex", start=False)).success  # not the one taught
    ros.executor.remove_node(node)
    ros.nodes.remove(node)
    node.destroy_node()
    again = ros.add(TutorAnnotator(context=ros.context, parameter_overrides=[
        Parameter("cameras", value=["cam0"]), Parameter("store_dir", value=str(tmp_path / "store"))]))
    assert again.teaching == ("duct_tape", 1)
    listed = call_service(client.create_client(ListItems, "/list_items"), ListItems.Request())
    assert list(listed.labels) == ["duct_tape"] and list(listed.image_counts) == [0]
    stop = call_service(teach, TeachItem.Request(label="", start=False))
    assert stop.success and again.teaching is None


def test_an_item_taught_again_keeps_its_class(annotator):
    # a second revolution with the item turned over (the side the first never showed) adds to
    # the same class, however the name is written and whatever was taught in between
    node, teach, _ = annotator
    for label, class_id in (("windex", 1), ("duct_tape", 2), (" Windex ", 1)):
        start = call_service(teach, TeachItem.Request(label=label, start=True))
        assert start.success and start.class_id == class_id, start.message
        assert call_service(teach, TeachItem.Request(label="", start=False)).success
    assert node.store.labels() == {1: "windex", 2: "duct_tape"}


image_messages = st.builds(
    lambda encoding, width, height, step_delta, data_delta, big_endian: _image(encoding, width, height, step_delta,
                                                                              data_delta, big_endian),
    st.sampled_from(["rgb8", "bgr8", "mono8", "16UC1", "rgba8", "bayer_rggb8", "yuv422", "", "RGB8", "\u00e9"]),
    st.one_of(st.integers(0, 70), st.sampled_from([100_000, 2**31 - 1])),
    st.one_of(st.integers(0, 50), st.sampled_from([100_000, 2**31 - 1])),
    st.integers(-4, 8), st.integers(-7, 7), st.booleans())


def _image(encoding, width, height, step_delta, data_delta, big_endian) -> Image:
    msg = Image(encoding=encoding, width=width, height=height, is_bigendian=int(big_endian))
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1, "16UC1": 2, "rgba8": 4}.get(encoding, 1)
    msg.step = max(0, min(2**32 - 1, width * channels + step_delta))
    size = min(msg.step * height, 64 * 50 * 4 + 64) + data_delta  # never allocate what a huge header claims
    msg.data = array("B", bytes(max(0, size)))
    return msg


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(msg=image_messages)
def test_fuzzed_images_into_the_detection_server_get_clear_errors(detection_server, msg):
    _, detect, _ = detection_server
    reply = call_service(detect, DetectInstances.Request(image=msg), timeout=30)
    if not reply.success:
        assert reply.message and "internal error" not in reply.message, reply.message
    else:  # a well-formed colour or mono image of a sane size is served
        assert msg.encoding in ("rgb8", "bgr8", "mono8") and msg.width * msg.height > 0


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(msgs=st.lists(image_messages, min_size=1, max_size=5))
def test_fuzzed_frames_into_the_annotator_are_refused_and_counted(annotator, msgs):
    node, teach, _ = annotator
    if node.teaching is None:
        assert call_service(teach, TeachItem.Request(label="windex", start=True)).success
    before = node.counts["received"]
    for msg in msgs:
        node._on_frame("cam0", msg)  # the subscription callback itself, without DDS in between
    assert node.counts["received"] == before + len(msgs)
    assert wait_until(lambda: not node._queue, timeout=30)
    assert wait_until(lambda: node._health()[2]["frames pending"] == 0, timeout=30)  # each refusal settled
    time.sleep(0.1)
    assert node._worker.is_alive() and node._in_flight == 0
    assert "annotation failed" not in node.rejections, node.rejections


def test_the_annotator_reports_the_camera_publishers_each_frame_subscription_has_matched(ros, annotator):
    # the other side of discovery a cell waits on before stepping the platform (demo.frames_would_arrive)
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    node, _, client = annotator
    assert node._health()[2]["publishers cam0"] == 0
    camera = client.create_publisher(Image, "/cam0/image_raw", qos_profile_sensor_data)
    assert wait_until(lambda: node._health()[2]["publishers cam0"] == 1)
    client.destroy_publisher(camera)
    assert wait_until(lambda: node._health()[2]["publishers cam0"] == 0)


@pytest.fixture
def detection_server(ros, tmp_path):
    checkpoints = tmp_path / "checkpoints"
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value=""),
        Parameter("max_pixels", value=640 * 480)]))
    client = ros.node("planner")
    return node, client.create_client(DetectInstances, "/detect_instances"), (client, checkpoints)


def tiny_child(path_dir, labels={1: "windex"}):
    trainer = ChildTrainer(ChildConfig(train_size=(64, 48)), labels)
    return trainer.save(path_dir)


def test_requests_before_a_model_and_bad_requests_are_refused_clearly(detection_server):
    node, detect, (client, checkpoints) = detection_server
    image = array_to_image_msg(np.zeros((48, 64, 3), np.uint8), "rgb8")
    reply = call_service(detect, DetectInstances.Request(image=image))
    assert not reply.success and "no child model yet" in reply.message
    announce = client.create_publisher(TrainerStatus, "/child_trainer/checkpoint", latched_qos())
    path = tiny_child(checkpoints)
    announce.publish(TrainerStatus(model_version=1, checkpoint_path=str(path)))
    assert wait_until(lambda: node.model is not None and node.model.version == 1, timeout=20)
    assert call_service(detect, DetectInstances.Request(image=image)).success
    reply = call_service(detect, DetectInstances.Request(image=image, min_score=1.5))
    assert not reply.success and "min_score" in reply.message
    reply = call_service(detect, DetectInstances.Request())
    assert not reply.success and "no image and no camera" in reply.message
    huge = Image(encoding="rgb8", width=100_000, height=100_000, step=300_000)
    reply = call_service(detect, DetectInstances.Request(image=huge))
    assert not reply.success and "exceeds the limit" in reply.message


def test_target_labels_are_taken_as_teach_item_takes_labels(detection_server):
    node, detect, (client, checkpoints) = detection_server
    tiny_child(checkpoints, labels={1: "windex", 2: "duct_tape"})
    announce = client.create_publisher(TrainerStatus, "/child_trainer/checkpoint", latched_qos())
    announce.publish(TrainerStatus(model_version=1, checkpoint_path=str(checkpoints / "child_000001.pt")))
    assert wait_until(lambda: node.model is not None, timeout=20)
    image = array_to_image_msg(np.zeros((48, 64, 3), np.uint8), "rgb8")
    # the name the item was taught by ("Duct Tape" was stored as duct_tape) finds it
    reply = call_service(detect, DetectInstances.Request(image=image, target_labels=["Duct Tape", " WINDEX"]))
    assert reply.success and "not learnt" not in reply.message, reply.message
    reply = call_service(detect, DetectInstances.Request(image=image, target_labels=["Glass-Cleaner"]))
    assert reply.success and reply.message.endswith("; not learnt: glass_cleaner"), reply.message
    for label, reason in (("../windex", "path-like"), ("", "empty label"), ("x" * 100, "label too long")):
        reply = call_service(detect, DetectInstances.Request(image=image, target_labels=["windex", label]))
        assert not reply.success and reply.message.startswith("target_labels: ") and reason in reply.message, \
            reply.message


def test_bad_checkpoints_are_refused_and_the_served_model_stays(detection_server, tmp_path):
    node, detect, (client, checkpoints) = detection_server
    announce = client.create_publisher(TrainerStatus, "/child_trainer/checkpoint", latched_qos())
    good = tiny_child(checkpoints)
    announce.publish(TrainerStatus(model_version=1, checkpoint_path=str(good)))
    assert wait_until(lambda: node.model is not None, timeout=20)
    truncated = checkpoints / "child_000002.pt"
    truncated.write_bytes(good.read_bytes()[:5000])

    class Payload:
        def __reduce__(self):
            return (exec, ("open('" + str(tmp_path / "pwned") + "', 'w').write('x')",))
    evil = checkpoints / "child_000003.pt"
    evil.write_bytes(pickle.dumps({"format": "quickseg-child", "payload": Payload()}))
    from quickseg_ros.tutor import SHIPPED_TUTOR
    other = checkpoints / "child_000004.pt"  # a real checkpoint, of the tutor: another architecture
    other.write_bytes(SHIPPED_TUTOR.read_bytes())
    for version, path in ((2, truncated), (3, evil), (4, other)):
        announce.publish(TrainerStatus(model_version=version, checkpoint_path=str(path)))
        time.sleep(1.0)
        assert node.model.version == 1 and node.model.path == good
    assert not (tmp_path / "pwned").exists(), "the pickle's code ran"
    image = array_to_image_msg(np.zeros((48, 64, 3), np.uint8), "rgb8")
    assert call_service(detect, DetectInstances.Request(image=image)).success


def test_an_announced_checkpoint_is_only_looked_for_by_its_name_in_the_servers_folder(ros, detection_server, tmp_path):
    node, detect, (client, checkpoints) = detection_server
    errors = []
    rosout = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    ros.node("rosout_listener").create_subscription(
        Log, "/rosout", lambda m: errors.append(m.msg) if m.name == "detection_server" and m.level >= 40 else None,
        rosout)
    announce = client.create_publisher(TrainerStatus, "/child_trainer/checkpoint", latched_qos())
    good = tiny_child(checkpoints)
    announce.publish(TrainerStatus(model_version=1, checkpoint_path=str(good)))
    assert wait_until(lambda: node.model is not None and node.model.version == 1, timeout=20)
    # another folder, as from a trainer given another checkpoint_dir: that file is never opened
    elsewhere = tiny_child(tmp_path / "elsewhere")
    elsewhere = elsewhere.rename(elsewhere.with_name("child_000002.pt"))
    # a file of the server's folder that holds another version than the one announced
    stranger = checkpoints / "child_000003.pt"
    stranger.write_bytes(good.read_bytes())
    announcements = ((5, "/etc/passwd"), (6, "../../child_000006.pt.bak"), (2, str(elsewhere)),
                     (3, str(tmp_path / "elsewhere" / "child_000003.pt")))
    for count, (version, path) in enumerate(announcements):
        announce.publish(TrainerStatus(model_version=version, checkpoint_path=path))  # one at a time: the newest counts
        assert wait_until(lambda: len(errors) > count, timeout=20), errors
    own = checkpoints / "child_000002.pt"
    assert errors[0] == ("not loading the announced checkpoint '/etc/passwd': not a child checkpoint's name "
                         "(child_NNNNNN.pt)")
    assert "not loading the announced checkpoint '../../child_000006.pt.bak'" in errors[1]
    assert errors[2] == (f"not using checkpoint: checkpoint '{own}' does not exist (announced as '{elsewhere}'): "
                         f"give the trainer and this server the same checkpoint_dir (this server's: '{checkpoints}')")
    assert errors[3] == (f"not using checkpoint '{stranger}': it holds version 1, but version 3 was announced as "
                         f"'{tmp_path / 'elsewhere' / 'child_000003.pt'}': give the trainer and this server the same "
                         f"checkpoint_dir (this server's: '{checkpoints}')")
    assert node.model.version == 1 and node.model.path == good
    # the same folder, announced by another path to it (a mount, a link): served
    linked = tmp_path / "linked"
    linked.symlink_to(checkpoints)
    trainer = ChildTrainer.resume(good)
    newer = trainer.save(tmp_path / "newer")
    newer.rename(checkpoints / newer.name)
    announce.publish(TrainerStatus(model_version=2, checkpoint_path=str(linked / newer.name)))
    assert wait_until(lambda: node.model.version == 2, timeout=20)
    assert node.model.path == checkpoints / "child_000002.pt"


def test_streaming_mode_publishes_detections_and_an_overlay_for_the_cameras_frames(ros, tmp_path):
    from quickseg_msgs.msg import InstanceArray

    checkpoints = tmp_path / "checkpoints"
    tiny_child(checkpoints)  # served from the folder at start
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value="cam3"),
        Parameter("stream", value=True), Parameter("stream_rate_hz", value=5.0)]))
    assert node.model is not None and node.model.version == 1
    probe = ros.node("rviz")
    detections, overlays = [], []
    probe.create_subscription(InstanceArray, "/detections", detections.append, 10)
    probe.create_subscription(Image, "/detections/overlay", overlays.append, 10)
    camera = probe.create_publisher(Image, "/cam3/image_raw", 10)
    frame = array_to_image_msg(np.full((48, 64, 3), 90, np.uint8), "rgb8")
    frame.header.frame_id = "cam3_optical_frame"
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not (detections and overlays):
        frame.header.stamp = probe.get_clock().now().to_msg()
        camera.publish(frame)
        time.sleep(0.2)
    assert detections and overlays, "nothing streamed"
    assert detections[0].header.frame_id == "cam3_optical_frame" and detections[0].model_version == 1
    assert (overlays[0].width, overlays[0].height, overlays[0].encoding) == (64, 48, "rgb8")
    reply = call_service(probe.create_client(DetectInstances, "/detect_instances"), DetectInstances.Request())
    assert reply.success and reply.result.header.frame_id == "cam3_optical_frame"  # the latest camera frame


def test_a_request_for_a_fresh_frame_waits_for_one_stamped_after_its_time_and_its_depth(ros, tmp_path):
    # after a pick the planner asks for a frame taken since: an older frame, which still shows the
    # item picked, must not answer; a frame that does not come in time refuses the request
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import CameraInfo

    checkpoints = tmp_path / "checkpoints"
    tiny_child(checkpoints)
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value="cam3"),
        Parameter("depth_topic", value="cam3/depth"), Parameter("fresh_frame_wait_s", value=20.0)]))
    probe = ros.node("planner")
    camera = probe.create_publisher(Image, "/cam3/image_raw", 10)
    depth_pub = probe.create_publisher(Image, "/cam3/depth", 10)
    info_pub = probe.create_publisher(CameraInfo, "/cam3/camera_info", 10)
    detect = probe.create_client(DetectInstances, "/detect_instances")
    assert detect.wait_for_service(timeout_sec=10)

    def frame(sec: int) -> Image:
        msg = array_to_image_msg(np.full((48, 64, 3), 90, np.uint8), "rgb8")
        msg.header.stamp.sec = sec
        return msg

    def depth(sec: int) -> Image:
        msg = array_to_image_msg(np.full((48, 64), 800, np.uint16), "16UC1")
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, 10_000_000  # 10 ms after its colour frame
        return msg

    def published_until(publish, done, timeout=20.0) -> bool:  # best effort: sent again until taken
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not done():
            publish()
            time.sleep(0.1)
        return done()

    info = CameraInfo(width=64, height=48, k=[60.0, 0, 32, 0, 60.0, 24, 0, 0, 1], distortion_model="plumb_bob",
                      d=[0.0] * 5)
    assert published_until(lambda: (info_pub.publish(info), camera.publish(frame(100))),
                           lambda: node._latest_frame is not None and node._camera_info is not None)
    # the latest frame (stamped 100) answers a plain request, without depth, which has not come
    reply = call_service(detect, DetectInstances.Request())
    assert reply.success and reply.result.header.stamp.sec == 100, reply.message
    assert "2D only: no depth frame has come on 'cam3/depth'" in reply.message, reply.message

    pending = detect.call_async(DetectInstances.Request(frame_not_before=Time(sec=200)))
    time.sleep(1.0)
    assert not pending.done()  # waiting: frame 100 is from before the pick
    assert not published_until(lambda: camera.publish(frame(150)), pending.done, timeout=1.5)  # nor 150
    assert node._latest_frame[1].header.stamp.sec == 150
    camera.publish(frame(201))
    time.sleep(1.0)
    assert not pending.done()  # its colour frame has come, its depth not yet
    assert published_until(lambda: (camera.publish(frame(201)), depth_pub.publish(depth(201))), pending.done)
    reply = pending.result()
    assert reply.success and reply.result.header.stamp.sec == 201, reply.message
    assert "2D only" not in reply.message, reply.message  # the depth 10 ms after it was paired

    # a frame that does not come in time: refused with the reason (the wait is a live setting)
    assert [r.successful for r in set_remotely(ros, "detection_server", fresh_frame_wait_s=0.5)] == [True]
    started = time.monotonic()
    reply = call_service(detect, DetectInstances.Request(frame_not_before=Time(sec=1000)))
    assert not reply.success and reply.message == (
        "no 'cam3' frame stamped at or after 1000.000 came within 0.5 s (fresh_frame_wait_s; the latest is "
        "stamped 201.000)"), reply.message
    assert time.monotonic() - started < 10
    # a request with its own image takes no camera frame: frame_not_before is not used
    own = DetectInstances.Request(image=frame(5), frame_not_before=Time(sec=1000))
    reply = call_service(detect, own)
    assert reply.success and reply.result.header.stamp.sec == 5, reply.message


def test_detection_scale_enlarges_the_served_childs_input_and_a_bad_scale_is_refused_at_start(ros, tmp_path):
    checkpoints = tmp_path / "checkpoints"
    tiny_child(checkpoints)  # trained at 64x48
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value=""),
        Parameter("detection_scale", value=1.5)]))
    assert node.model.child.input_size == (96, 72) and node.model.child.smoothing_sigma == 3.0
    assert not node.model.child.test_time_flip and node.model.child.edge_radius == EDGE_RADIUS
    detect = ros.node("planner").create_client(DetectInstances, "/detect_instances")
    reply = call_service(detect, DetectInstances.Request(image=array_to_image_msg(np.zeros((48, 64, 3), np.uint8),
                                                                                  "rgb8")))
    assert reply.success and (reply.result.class_labels.width, reply.result.class_labels.height) == (64, 48)
    with pytest.raises(ValueError, match="detection scale must be within"):
        DetectionServer(context=ros.context, parameter_overrides=[
            Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("detection_scale", value=0.0)])
    with pytest.raises(ValueError, match="smoothing sigma must be within"):
        DetectionServer(context=ros.context, parameter_overrides=[
            Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("smoothing_sigma", value=-1.0)])
    with pytest.raises(ValueError, match="edge radius must be"):
        DetectionServer(context=ros.context, parameter_overrides=[
            Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("edge_radius", value=40)])
    plain = DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value=""),
        Parameter("edge_radius", value=0)])
    try:
        assert plain.model.child.edge_radius == 0
    finally:
        plain.destroy_node()


def test_a_requests_camera_distance_scales_the_childs_input_and_bad_distances_are_refused(ros, tmp_path):
    checkpoints = tmp_path / "checkpoints"
    tiny_child(checkpoints)  # trained at 64x48
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value=""),
        Parameter("detection_scale", value=1.5), Parameter("reference_distance_m", value=0.8)]))
    detect = ros.node("planner").create_client(DetectInstances, "/detect_instances")
    image = array_to_image_msg(np.random.default_rng(4).integers(0, 255, (48, 64, 3), np.uint8), "rgb8")
    reply = call_service(detect, DetectInstances.Request(image=image))
    assert reply.success and reply.message.endswith("its input 96x72"), reply.message
    reply = call_service(detect, DetectInstances.Request(image=image, camera_distance_m=1.2))  # items 1.5x smaller
    assert reply.success and reply.message.endswith("its input 144x112"), reply.message  # 64x48 x 2.25, to 8 px
    assert (reply.result.class_labels.width, reply.result.class_labels.height) == (64, 48)  # labels at the image's
    # the same distance again reuses its detector; the served child's own is untouched
    scaled = node.model.detector_at(2.25)[0]
    assert call_service(detect, DetectInstances.Request(image=image, camera_distance_m=1.2)).success
    assert node.model.detector_at(2.25)[0] is scaled and node.model.detector is not scaled
    for distance, reason in ((-1.0, "distance must be a positive number"), (float("nan"), "distance must be"),
                             (5.0, "detection scale must be within")):
        reply = call_service(detect, DetectInstances.Request(image=image, camera_distance_m=distance))
        assert not reply.success and reason in reply.message, reply.message
    assert call_service(detect, DetectInstances.Request(image=image)).success  # still serving
    fixed = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value="")]))
    with pytest.raises(ValueError, match="no reference_distance_m"):
        fixed.detect(image, [], 0.0, fixed.model, camera_distance_m=1.0)
    with pytest.raises(ValueError, match="reference_distance_m must be 0 or a positive"):
        DetectionServer(context=ros.context, parameter_overrides=[
            Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("reference_distance_m", value=-0.5)])


def test_a_test_time_flip_is_configured_at_start_and_the_flipped_child_serves(ros, tmp_path):
    checkpoints = tmp_path / "checkpoints"
    tiny_child(checkpoints)
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value=""),
        Parameter("test_time_flip", value=True)]))
    assert node.model.child.test_time_flip
    detect = ros.node("planner").create_client(DetectInstances, "/detect_instances")
    image = np.random.default_rng(3).integers(0, 255, (48, 64, 3), np.uint8)
    reply = call_service(detect, DetectInstances.Request(image=array_to_image_msg(image, "rgb8")))
    assert reply.success and (reply.result.class_labels.width, reply.result.class_labels.height) == (64, 48)


def test_a_running_server_is_retuned_by_its_detection_parameters_and_refuses_bad_values_and_the_rest(ros,
                                                                                                       tmp_path):
    # `ros2 param set` on a running server: the next request is answered at the new settings, on
    # the same network; a bad value, or a parameter read at start, is refused and changes nothing
    from rclpy.parameter_client import AsyncParameterClient
    from quickseg_ros.nodes.detection_server import LIVE_PARAMETERS

    checkpoints = tmp_path / "checkpoints"
    tiny_child(checkpoints)  # trained at 64x48
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value="")]))
    planner = ros.node("planner")
    detect = planner.create_client(DetectInstances, "/detect_instances")
    image = array_to_image_msg(np.random.default_rng(5).integers(0, 255, (48, 64, 3), np.uint8), "rgb8")
    assert call_service(detect, DetectInstances.Request(image=image)).message.endswith("its input 64x48")
    network = node.model.child.model
    taken = set_remotely(ros, "detection_server", detection_scale=1.5, test_time_flip=True, edge_radius=0,
                         smoothing_sigma=1.0, min_instance_pixels=5, tutor_mosaic=False)
    assert [r.successful for r in taken] == [True] * 6, [r.reason for r in taken]
    child, detector = node.model.child, node.model.detector
    assert child.model is network and child.version == 1  # rebuilt on the network served, not reloaded
    assert (child.input_size, child.test_time_flip, child.edge_radius, child.smoothing_sigma) == ((96, 72), True,
                                                                                                  0, 1.0)
    assert (detector.min_pixels, detector.mosaic) == (5, False)
    reply = call_service(detect, DetectInstances.Request(image=image))
    assert reply.success and reply.message.endswith("its input 96x72"), reply.message
    assert (reply.result.class_labels.width, reply.result.class_labels.height) == (64, 48)

    # refused, each with its reason, and nothing changed: the values and the model served
    bad = set_remotely(ros, "detection_server", detection_scale=0.1, edge_radius=40, smoothing_sigma=-1.0,
                       min_instance_pixels=0, box_threshold=1.5, instance_split="watershed", stream_rate_hz=0.0,
                       reference_distance_m=-1.0, max_pixels=0, camera="cam1", checkpoint_dir=str(tmp_path))
    reasons = [r.reason for r in bad]
    assert not any(r.successful for r in bad), reasons
    assert reasons[:9] == ["detection scale must be within [0.25, 4], got 0.1",
                           "the edge radius must be a whole number of logit cells within [0, 16], got 40",
                           "label smoothing sigma must be within [0, 32] pixels, got -1.0",
                           "min_instance_pixels must be at least 1, got 0", "box_threshold must be in [0, 1], got 1.5",
                           "instance_split must be one of tutor_boxes, connected_components, got 'watershed'",
                           "stream_rate_hz must be a positive number, got 0",
                           "reference_distance_m must be 0 or a positive number of metres, got -1",
                           "max_pixels must be at least 1, got 0"], reasons
    for name, reason in zip(("camera", "checkpoint_dir"), reasons[9:]):
        assert reason == (f"{name}: read at start; restart detection_server with the new value (at run time it "
                          f"takes {', '.join(LIVE_PARAMETERS)})")
    # one request setting two at once takes both or, as here, neither
    client = AsyncParameterClient(ros.node("atomic_client"), "detection_server")
    assert client.wait_for_services(timeout_sec=10)
    future = client.set_parameters_atomically([Parameter("detection_scale", value=2.0),
                                               Parameter("edge_radius", value=99)])
    assert wait_until(future.done, timeout=10) and not future.result().result.successful
    assert node.get_parameter("detection_scale").value == 1.5 and node.get_parameter("camera").value == ""
    assert node.model.child is child and node.model.child.input_size == (96, 72)

    # a checkpoint announced later is served at the settings of now
    trainer = ChildTrainer(ChildConfig(train_size=(64, 48)), {1: "windex"})
    trainer.state.version = 1
    newer = trainer.save(checkpoints)  # child_000002.pt
    announce = planner.create_publisher(TrainerStatus, "/child_trainer/checkpoint", latched_qos())
    announce.publish(TrainerStatus(model_version=2, checkpoint_path=str(newer)))
    assert wait_until(lambda: node.model.version == 2, timeout=20)
    child = node.model.child
    assert (child.input_size, child.test_time_flip, child.edge_radius, child.smoothing_sigma) == ((96, 72), True,
                                                                                                  0, 1.0)
    # the paper's split loads the tutor when it is chosen, and lets it go when it is not
    assert node.tutor is None
    assert [r.successful for r in set_remotely(ros, "detection_server", instance_split="tutor_boxes")] == [True]
    assert node.tutor is not None and node.model.detector.split == "tutor_boxes"
    assert call_service(detect, DetectInstances.Request(image=image)).success
    assert [r.successful for r in set_remotely(ros, "detection_server", instance_split="connected_components",
                                               detection_scale=1.0)] == [True, True]
    assert node.tutor is None and node.model.detector.split == "connected_components"
    assert call_service(detect, DetectInstances.Request(image=image)).message.endswith("its input 64x48")


def red_square_child(checkpoints) -> None:
    """A small child taught red squares (class 1, windex) on grey, so that what it finds is known."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    trainer = ChildTrainer(ChildConfig(backbone="resnet18_half", head_channels=16, train_size=(64, 48),
                                       learning_rate=0.05, bf16=False), {1: "windex"})
    for _ in range(60):
        images, labels = np.full((4, 48, 64, 3), 128, np.uint8), np.zeros((4, 48, 64), np.int64)
        for i in range(4):
            x, y = rng.integers(0, 44), rng.integers(0, 28)
            images[i, y:y + 20, x:x + 20], labels[i, y:y + 20, x:x + 20] = (220, 30, 30), 1
        trainer.train_step(images, labels)
    trainer.save(checkpoints)


def test_a_region_limits_what_is_looked_at_by_request_or_by_the_servers_parameter(ros, tmp_path):
    # two totes in view, or a camera that sees past the tote: only the region is looked at, and
    # what is found there comes in the whole image's pixels
    from sensor_msgs.msg import RegionOfInterest
    from quickseg_ros.image_conversion import image_msg_to_array

    checkpoints = tmp_path / "checkpoints"
    red_square_child(checkpoints)
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value=""),
        Parameter("min_instance_pixels", value=20)]))
    detect = ros.node("planner").create_client(DetectInstances, "/detect_instances")
    image = np.full((48, 64, 3), 128, np.uint8)
    image[4:20, 4:20] = image[26:44, 40:58] = (220, 30, 30)  # one item left, one right
    frame = array_to_image_msg(image, "rgb8")
    whole = call_service(detect, DetectInstances.Request(image=frame))
    assert whole.success and len(whole.result.instances) == 2, whole.message
    right = next(i for i in whole.result.instances if i.x >= 32)

    def answer(**request):
        reply = call_service(detect, DetectInstances.Request(image=frame, **request))
        assert reply.success, reply.message
        return reply, image_msg_to_array(reply.result.class_labels)
    reply, classes = answer(roi=RegionOfInterest(x_offset=32, y_offset=0, width=32, height=48))
    (found,) = reply.result.instances
    assert reply.message.endswith("its input 32x48"), reply.message  # half the frame, at the same scale
    assert (found.x, found.y, found.width, found.height) == (right.x, right.y, right.width, right.height)
    assert 32 <= found.pick_x < 64 and (classes.shape, classes[:, :32].any()) == ((48, 64), False)
    # the server's own region, for requests that give none (a live setting); a request's roi wins
    assert [r.successful for r in set_remotely(ros, "detection_server", region=[0, 0, 32, 48])] == [True]
    reply, classes = answer()
    assert [i.x < 32 for i in reply.result.instances] == [True] and not classes[:, 32:].any()
    reply, _ = answer(roi=RegionOfInterest(x_offset=32, y_offset=0, width=32, height=48))
    assert [i.x >= 32 for i in reply.result.instances] == [True]
    # refused with the reason: a region off the image, too small, or not a rectangle
    for roi, reason in ((RegionOfInterest(x_offset=40, width=32, height=48), "does not lie within the 64x48 image"),
                        (RegionOfInterest(width=16, height=48), "is smaller than 32x32 pixels")):
        reply = call_service(detect, DetectInstances.Request(image=frame, roi=roi))
        assert not reply.success and reason in reply.message, reply.message
    bad = set_remotely(ros, "detection_server", region=[0, 0, 32])
    assert not bad[0].successful and bad[0].reason.startswith("region must be [x, y, width, height]")
    assert node.region == (0, 0, 32, 48)


def test_connected_components_split_is_the_default_serves_without_a_tutor_and_a_bad_split_is_refused(ros,
                                                                                                       tmp_path):
    import cv2
    from quickseg_ros.image_conversion import image_msg_to_array

    checkpoints = tmp_path / "checkpoints"
    red_square_child(checkpoints)
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("camera", value=""),
        Parameter("min_instance_pixels", value=20)]))  # instance_split left at its default
    assert node.tutor is None and node.model.detector.split == "connected_components"
    detect = ros.node("planner").create_client(DetectInstances, "/detect_instances")
    image = np.full((48, 64, 3), 128, np.uint8)
    image[4:20, 4:20] = image[26:44, 40:58] = (220, 30, 30)  # two items of one class, apart
    reply = call_service(detect, DetectInstances.Request(image=array_to_image_msg(image, "rgb8")))
    assert reply.success, reply.message
    classes = image_msg_to_array(reply.result.class_labels)
    instances = image_msg_to_array(reply.result.instance_labels)
    assert len(reply.result.instances) == 2 and instances[12, 12] != instances[35, 49]
    for found in reply.result.instances:  # each instance is one whole connected piece of its class
        assert found.label == "windex" and 0 < found.score <= 1
        mask = instances == found.instance_id
        _, pieces = cv2.connectedComponents((classes == found.class_id).astype(np.uint8))
        (piece,) = set(np.unique(pieces[mask]))
        assert piece > 0 and np.array_equal(pieces == piece, mask)
    with pytest.raises(ValueError, match="instance_split must be one of"):
        DetectionServer(context=ros.context, parameter_overrides=[
            Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("instance_split", value="watershed")])


def test_a_running_annotator_labels_the_next_frames_by_its_labelling_parameters_set_at_run_time(ros, tmp_path):
    # `ros2 param set` while an item is taught: the fusion, gate and refinement of the next frames
    # change, on the same tutor; a bad value, or all of a request with one, is refused
    from rclpy.parameter_client import AsyncParameterClient
    from rclpy.qos import qos_profile_sensor_data
    from quickseg_msgs.msg import AnnotatedImage
    from test_faults import sample_frames

    node = ros.add(TutorAnnotator(context=ros.context, parameter_overrides=[
        Parameter("cameras", value=["cam0"]), Parameter("store_dir", value=str(tmp_path / "store"))]))
    tutor = node.annotator.tutor
    taken = set_remotely(ros, "tutor_annotator", mask_priority=0.5, mask_threshold=0.3, gate_min_pixels=150,
                         refine_band=0)
    assert [r.successful for r in taken] == [True] * 4, [r.reason for r in taken]
    labelling = node.annotator
    assert labelling.tutor is tutor and labelling.refine is None
    assert (labelling.mask_priority, labelling.box_priority, labelling.mask_threshold) == (0.5, 0.5, 0.3)
    assert labelling.gate.min_pixels == 150

    bad = set_remotely(ros, "tutor_annotator", mask_threshold=1.0, gate_max_area_fraction=1.5, refine_band=-5,
                       box_priority=float("nan"), cameras=["cam1"])
    assert not any(r.successful for r in bad)
    reasons = [r.reason for r in bad]
    assert reasons[0] == "the mask threshold must be within (0, 1), got 1.0"
    assert reasons[1].startswith("GateConfig: min_pixels must be >= 0, max_area_fraction in (0, 1]")
    assert reasons[2].startswith("RefineConfig: band and iterations must be >= 1")
    assert reasons[3] == "the fusion priorities must be numbers, got p_m 0.5, p_b nan"
    assert reasons[4].startswith("cameras: read at start; restart tutor_annotator with the new value")
    client = AsyncParameterClient(ros.node("atomic_client"), "tutor_annotator")
    assert client.wait_for_services(timeout_sec=10)
    future = client.set_parameters_atomically([Parameter("refine_band", value=20),
                                               Parameter("gate_min_mask_score", value=2.0)])
    assert wait_until(future.done, timeout=10) and not future.result().result.successful
    assert node.annotator is labelling and node.get_parameter("refine_band").value == 0

    # the frames of an item taught now come out fused by the new rule (p_m = p_b: the boxes' intersection)
    teacher = ros.node("teacher")
    annotated = []
    teacher.create_subscription(AnnotatedImage, "/annotated_images", annotated.append, reliable_qos(20))
    camera = teacher.create_publisher(Image, "/cam0/image_raw", qos_profile_sensor_data)
    teach = teacher.create_client(TeachItem, "/teach_item")
    assert call_service(teach, TeachItem.Request(label="windex", start=True)).success
    frames = [image for image, _ in sample_frames("windex")]
    deadline = time.monotonic() + 60
    k = 0
    while not annotated and time.monotonic() < deadline:
        camera.publish(array_to_image_msg(frames[k % len(frames)], "rgb8"))
        k += 1
        time.sleep(0.3)
    assert annotated, f"no frame stored: {dict(node.counts)}, rejected {dict(node.rejections)}"
    assert (annotated[0].mask_priority, annotated[0].box_priority, annotated[0].fusion_rule) == (0.5, 0.5,
                                                                                                  "intersection")
    # and the refinement comes back, with threads to run it
    assert [r.successful for r in set_remotely(ros, "tutor_annotator", refine_band=20)] == [True]
    assert node.annotator.refine.band == 20 and node.annotator._pool is not None


def test_mask_refinement_is_configured_at_start_and_a_bad_band_is_refused(ros, tmp_path):
    store = Parameter("store_dir", value=str(tmp_path / "store"))
    node = ros.add(TutorAnnotator(context=ros.context, parameter_overrides=[
        Parameter("cameras", value=["cam0"]), store, Parameter("refine_band", value=12)]))
    assert (node.annotator.refine.band, node.annotator.refine.min_agreement) == (12, 0.0)
    off = ros.add(TutorAnnotator(context=ros.context, namespace="off", parameter_overrides=[
        Parameter("cameras", value=["cam0"]), Parameter("store_dir", value=str(tmp_path / "other")),
        Parameter("refine_band", value=0)]))
    assert off.annotator.refine is None
    for name, value in (("refine_band", -5), ("refine_iterations", 0), ("refine_min_agreement", 2.0)):
        with pytest.raises(ValueError, match="RefineConfig"):
            TutorAnnotator(context=ros.context, namespace="bad", parameter_overrides=[
                Parameter("store_dir", value=str(tmp_path / "bad")), Parameter(name, value=value)])


def test_the_mask_threshold_is_configured_at_start_and_one_outside_0_1_is_refused(ros, tmp_path):
    node = ros.add(TutorAnnotator(context=ros.context, parameter_overrides=[
        Parameter("cameras", value=["cam0"]), Parameter("store_dir", value=str(tmp_path / "store")),
        Parameter("mask_threshold", value=0.3)]))
    assert node.annotator.mask_threshold == 0.3
    for value in (0.0, 1.0, -0.2, 7.0):
        with pytest.raises(ValueError, match="mask threshold must be within"):
            TutorAnnotator(context=ros.context, namespace="bad", parameter_overrides=[
                Parameter("store_dir", value=str(tmp_path / "bad")), Parameter("mask_threshold", value=value)])


def test_the_trainers_precision_and_optimiser_are_set_at_start_and_unknown_ones_refused(ros, tmp_path, monkeypatch):
    from quickseg_ros.nodes.child_trainer import ChildTrainerNode
    monkeypatch.setenv("QUICKSEG_BF16", "0")  # as on a CPU without bf16 in hardware
    common = [Parameter("checkpoint_dir", value=str(tmp_path / "checkpoints")), Parameter("store_dir", value="none"),
              Parameter("width", value=64), Parameter("height", value=48)]
    warnings = []  # the trainers' warnings about their learning rate, from /rosout (transient local: none missed)
    rosout = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    ros.node("rosout_listener").create_subscription(
        Log, "/rosout", lambda m: warnings.append(m) if "learning_rate" in m.msg else None, rosout)
    auto = ros.add(ChildTrainerNode(context=ros.context, parameter_overrides=common))
    assert auto.config.bf16 is None and not auto.trainer.bf16
    forced = ros.add(ChildTrainerNode(context=ros.context, namespace="forced", parameter_overrides=[
        *common, Parameter("checkpoint_dir", value=str(tmp_path / "other")), Parameter("precision", value="bf16"),
        Parameter("optimizer", value="sgd"), Parameter("learning_rate", value=0.02)]))
    assert forced.trainer.bf16
    assert isinstance(forced.trainer.optimizer, torch.optim.SGD) and forced.trainer.optimizer.defaults["lr"] == 0.02
    with pytest.raises(ValueError, match="precision must be one of auto, bf16, fp32"):
        ChildTrainerNode(context=ros.context, namespace="bad", parameter_overrides=[
            *common, Parameter("precision", value="half")])
    assert auto.config.optimizer == "adamw" and isinstance(auto.trainer.optimizer, torch.optim.AdamW)
    with pytest.raises(ValueError, match="optimizer must be one of \\['adamw', 'sgd'\\], got 'adam'"):
        ChildTrainerNode(context=ros.context, namespace="bad", parameter_overrides=[
            *common, Parameter("optimizer", value="adam")])
    # a rate far from its optimiser's measured ones is said on /rosout, as a warning; the node runs
    doubtful = ros.add(ChildTrainerNode(context=ros.context, namespace="doubtful", parameter_overrides=[
        *common, Parameter("checkpoint_dir", value=str(tmp_path / "third")), Parameter("learning_rate", value=0.02)]))
    assert isinstance(doubtful.trainer.optimizer, torch.optim.AdamW)
    assert wait_until(lambda: any("doubtful" in m.name for m in warnings), timeout=10), [m.msg for m in warnings]
    (warning,) = [m for m in warnings if "doubtful" in m.name]
    assert warning.level == Log.WARN and warning.msg == (
        "learning_rate 0.02 with optimizer adamw: the rates measured are adamw 0.0005-0.002, sgd 0.01-0.04; "
        "is it the other optimiser's rate?")
    assert len(warnings) == 1, "the defaults and SGD at 0.02 are not doubted"


def test_scenes_of_another_size_than_the_trainers_are_said_once(ros, tmp_path, monkeypatch):
    # a resumed child's checkpoint fixes its training size; a generator left at another size has
    # each scene resized (enlarged: blurred), which nothing said
    from quickseg_msgs.msg import TrainingScene
    from quickseg_ros.nodes.child_trainer import ChildTrainerNode
    from quickseg_ros.nodes.messages import training_scene_msg
    monkeypatch.setenv("QUICKSEG_BF16", "0")
    warnings = []
    rosout = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    ros.node("rosout_listener").create_subscription(
        Log, "/rosout", lambda m: warnings.append(m.msg) if "training scenes" in m.msg else None, rosout)
    trainer = ros.add(ChildTrainerNode(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(tmp_path / "checkpoints")), Parameter("store_dir", value="none"),
        Parameter("width", value=96), Parameter("height", value=72)]))
    generator = ros.node("generator").create_publisher(TrainingScene, "/training_scenes", reliable_qos(10))
    assert wait_until(lambda: generator.get_subscription_count() > 0, timeout=10)
    labels = np.zeros((48, 64), np.uint16)
    labels[10:30, 10:30] = 1
    for size in ((64, 48), (96, 72), (64, 48)):
        image = np.zeros((size[1], size[0], 3), np.uint8)
        generator.publish(training_scene_msg(image, cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST), 3,
                                             Header()))
    assert wait_until(lambda: trainer.scenes_received == 3, timeout=10)
    assert wait_until(lambda: warnings, timeout=5)
    time.sleep(0.5)
    assert warnings == ["training scenes come at 64x48 but the child trains at 96x72: they are resized; set the "
                        "clutter generator's width and height to 96 and 72"]


def test_a_resumed_trainer_takes_the_nodes_training_parameters_and_keeps_its_network(ros, tmp_path, monkeypatch):
    # a cell restarted with a new rate or step policy trains on with them (its checkpoint stored
    # others); the parameters that describe its network say the checkpoint's after the warning
    from quickseg_ros.nodes.child_trainer import ChildTrainerNode
    monkeypatch.setenv("QUICKSEG_BF16", "0")
    checkpoints = tmp_path / "checkpoints"
    stored = ChildTrainer(ChildConfig(head_channels=16, train_size=(64, 48), optimizer="sgd", learning_rate=0.02,
                                      lr_min_fraction=0.0, lr_restart_on_new_class=True, bf16=False), {1: "red"})
    stored.state.iteration = 4500
    stored.set_labels({1: "red", 2: "blue"})  # the restart: the count from step 4500
    stored.save(checkpoints)
    logs = []
    rosout = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    ros.node("rosout_listener").create_subscription(
        Log, "/rosout", lambda m: logs.append(m) if m.name.endswith("child_trainer") else None, rosout)
    node = ros.add(ChildTrainerNode(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(checkpoints)), Parameter("store_dir", value="none"),
        Parameter("width", value=96), Parameter("height", value=48), Parameter("learning_rate", value=0.01),
        Parameter("batch_size", value=2)]))
    config = node.trainer.config
    assert node.config is config and node.trainer.state.iteration == 4500
    # as the parameters say: the rate, the batch, the defaults' step policy (no restart: the
    # count from the first step, 4500 steps = two halvings, above the floor of 1/16)
    assert (config.learning_rate, config.batch_size, config.lr_min_fraction, config.lr_restart_on_new_class) == \
        (0.01, 2, ChildConfig.lr_min_fraction, False)
    assert node.trainer.state.schedule_start == 0 and node.trainer.learning_rate() == pytest.approx(0.0025)
    # the checkpoint's network, and the parameters set back to it
    assert (config.head_channels, config.train_size, config.optimizer) == (16, (64, 48), "sgd")
    assert isinstance(node.trainer.optimizer, torch.optim.SGD)
    assert [node.get_parameter(n).value for n in ("head_channels", "width", "height", "optimizer", "backbone")] == \
        [16, 64, 48, "sgd", "resnet18_half"]
    assert wait_until(lambda: sum(m.level == Log.WARN for m in logs) >= 3, timeout=10), [m.msg for m in logs]
    warned = sorted(m.msg.split(" ")[0] for m in logs if m.level == Log.WARN)
    assert warned == ["head_channels", "optimizer", "width"], [m.msg for m in logs]  # SGD at 0.01 is not doubted
    (head,) = [m.msg for m in logs if m.msg.startswith("head_channels")]
    assert head == (f"head_channels stays 16, the resumed child's (the parameter said 64): its checkpoint fixes its "
                    f"network; for another, move the checkpoints out of '{checkpoints}' and a new child starts")
    told = [m.msg for m in logs if m.level == Log.INFO and "as the parameter says" in m.msg]
    assert sorted(told) == ["batch_size: 2, as the parameter says (the checkpoint trained with 4)",
                            "learning_rate: 0.01, as the parameter says (the checkpoint trained with 0.02)",
                            "lr_min_fraction: 0.0625, as the parameter says (the checkpoint trained with 0.0)",
                            "lr_restart_on_new_class: False, as the parameter says (the checkpoint trained with True)"]


def set_remotely(ros, node_name: str, **values) -> list:
    """``values`` set on the running node ``node_name`` through its parameter services, one request
    per parameter (what `ros2 param set` sends); each parameter's SetParametersResult."""
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(ros.node(f"param_client_{len(ros.nodes)}"), node_name)
    assert client.wait_for_services(timeout_sec=10)
    results = []
    for name, value in values.items():
        future = client.set_parameters([Parameter(name, value=value)])
        assert wait_until(future.done, timeout=10)
        results += future.result().results
    return results


def test_the_trainers_training_parameters_apply_at_run_time_and_the_others_are_refused(ros, tmp_path, monkeypatch):
    # `ros2 param set` on a running trainer: a new rate or step policy is taken between two
    # steps; a bad value, or a parameter read at start, is refused with the reason
    from quickseg_ros.nodes.child_trainer import TRAINING_PARAMETERS, ChildTrainerNode
    monkeypatch.setenv("QUICKSEG_BF16", "0")
    node = ros.add(ChildTrainerNode(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(tmp_path / "checkpoints")), Parameter("store_dir", value="none"),
        Parameter("width", value=64), Parameter("height", value=48)]))
    taken = set_remotely(ros, "child_trainer", learning_rate=0.0005, lr_min_fraction=0.25, batch_size=2)
    assert [r.successful for r in taken] == [True, True, True], [r.reason for r in taken]
    assert wait_until(lambda: node.trainer.config.batch_size == 2, timeout=10)
    config = node.trainer.config
    assert node.config is config and (config.learning_rate, config.lr_min_fraction) == (0.0005, 0.25)
    assert node.trainer.learning_rate() == pytest.approx(0.0005)
    bad, network, start_only = set_remotely(ros, "child_trainer", lr_min_fraction=2.0, backbone="resnet18",
                                            checkpoint_interval_s=5.0)
    assert not bad.successful and bad.reason == "lr_min_fraction must be in [0, 1], got 2.0"
    assert not network.successful and network.reason == (
        f"backbone: read at start; restart child_trainer with the new value (at run time it takes "
        f"{', '.join(TRAINING_PARAMETERS)})")
    assert not start_only.successful and start_only.reason.startswith("checkpoint_interval_s: read at start")
    # refused: the parameters still say what runs
    assert [node.get_parameter(n).value for n in ("lr_min_fraction", "backbone", "checkpoint_interval_s")] == \
        [0.25, "resnet18_half", 60.0]
    time.sleep(0.5)  # the loop has had its turns: nothing refused reached the trainer
    assert node.trainer.config.lr_min_fraction == 0.25 and node.checkpoint_interval_s == 60.0
    (clock,) = set_remotely(ros, "child_trainer", use_sim_time=True)  # rclpy's own: not judged
    assert clock.successful


def test_parameters_read_at_start_are_refused_at_run_time_by_every_node(ros, detection_server, annotator, tmp_path):
    # rclpy would take them and nothing would change: the parameters would no longer say what runs
    from quickseg_ros.nodes.camera_driver import CameraDriver
    from quickseg_ros.nodes.clutter_generator import ClutterGenerator
    from quickseg_ros.nodes.platform_stepper import PlatformStepper
    ros.add(PlatformStepper(context=ros.context))
    ros.add(CameraDriver(context=ros.context, parameter_overrides=[Parameter("rate_hz", value=1.0)]))
    ros.add(ClutterGenerator(context=ros.context, parameter_overrides=[
        Parameter("store_dir", value=str(tmp_path / "store")), Parameter("rate_hz", value=1.0)]))
    for node_name, name, value in (("platform_stepper", "revolution_s", 5.0), ("camera_driver", "rate_hz", 9.0),
                                   ("detection_server", "checkpoint_dir", "/elsewhere"),
                                   ("tutor_annotator", "queue_size", 30),
                                   ("clutter_generator", "min_visible_fraction", 0.5)):
        (result,) = set_remotely(ros, node_name, **{name: value})
        assert not result.successful and result.reason.startswith(  # the server names what it takes live
            f"{name}: read at start; restart {node_name} with the new value"), node_name
        assert node_name in ("detection_server", "tutor_annotator") or not result.reason.endswith(")"), result.reason
    # a parameters file loaded again sets each parameter to what it is: nothing to refuse
    again = set_remotely(ros, "clutter_generator", min_visible_fraction=0.3, grid_sizes=[3, 4, 5], rate_hz=1.0)
    assert all(r.successful for r in again), [r.reason for r in again]
