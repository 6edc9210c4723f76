"""Picks in 3D over the graph: DetectInstances with a request's own depth and camera_info, and
with the server's depth and camera_info topics paired to its camera's frames by stamp; bad
depth refused with the reason, or (from the topics) the answer left 2D with the reason."""
from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image

import test_pick_geometry
from conftest import call_service, wait_until
from quickseg_msgs.srv import DetectInstances
from quickseg_ros.child import ChildConfig, ChildTrainer
from quickseg_ros.image_conversion import array_to_image_msg
from quickseg_ros.nodes.detection_server import DetectionServer
from quickseg_ros.pick_geometry import PinholeCamera

W, H = 64, 48
K = [70.0, 0.0, 31.5, 0.0, 72.0, 23.5, 0.0, 0.0, 1.0]
CAMERA = PinholeCamera(W, H, 70.0, 72.0, 31.5, 23.5)
NORMAL = np.array([0.2, -0.3, -0.93]) / np.linalg.norm([0.2, -0.3, -0.93])  # facing the camera
POINT = np.array([0.01, 0.02, 0.8])


def whole_frame_child(path_dir):
    """A child that calls every pixel windex: one instance, the whole frame, its pick the centre."""
    trainer = ChildTrainer(ChildConfig(train_size=(W, H)), {1: "windex"})
    with torch.no_grad():
        for network in {id(n): n for n in (trainer.model, trainer.inference_network())}.values():
            network.classifier.weight.zero_()
            network.classifier.bias.copy_(torch.tensor([-20.0, 20.0]))
    return trainer.save(path_dir)


def plane_depth():
    return test_pick_geometry.plane_depth(CAMERA, NORMAL, POINT, (H, W))


def camera_info(k=K, width=W, height=H):
    info = CameraInfo()
    info.width, info.height, info.k, info.distortion_model = width, height, list(k), "plumb_bob"
    return info


def expected_pick(pick_x, pick_y):
    return test_pick_geometry.true_pick(CAMERA, NORMAL, POINT, (pick_x, pick_y))


def check_3d(instance, tolerance):
    assert instance.pick_3d_valid and instance.pick_3d_note == ""
    position = np.array([instance.pick_position.x, instance.pick_position.y, instance.pick_position.z])
    normal = np.array([instance.pick_normal.x, instance.pick_normal.y, instance.pick_normal.z])
    np.testing.assert_allclose(position, expected_pick(instance.pick_x, instance.pick_y), atol=tolerance)
    np.testing.assert_allclose(normal, NORMAL, atol=0.01)
    assert instance.pick_clearance_m == pytest.approx(instance.pick_clearance_px * position[2] / 71.0, rel=1e-4)


@pytest.fixture
def server(ros, tmp_path):
    whole_frame_child(tmp_path / "checkpoints")
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(tmp_path / "checkpoints")), Parameter("camera", value="cam5"),
        Parameter("depth_topic", value="cam5/depth/image_raw")]))
    planner = ros.node("planner")
    return node, planner, planner.create_client(DetectInstances, "/detect_instances")


def colour():
    return array_to_image_msg(np.full((H, W, 3), 120, np.uint8), "rgb8")


def test_a_requests_own_depth_gives_each_pick_in_3d_in_both_encodings(server):
    _, _, detect = server
    metres = plane_depth()
    for depth in (array_to_image_msg(metres, "32FC1"),
                  array_to_image_msg(np.round(metres * 1000).astype(np.uint16), "16UC1")):
        reply = call_service(detect, DetectInstances.Request(image=colour(), depth=depth, camera_info=camera_info()))
        assert reply.success and reply.message.endswith("; 1 pick(s) in 3D"), reply.message
        (instance,) = reply.result.instances
        assert (instance.pick_x, instance.pick_y) in ((31, 23), (32, 24), (31, 24), (32, 23))  # the frame's middle
        check_3d(instance, 0.002 if depth.encoding == "16UC1" else 1e-5)
    # without depth the answer is as before: 2D, and says nothing of depth
    reply = call_service(detect, DetectInstances.Request(image=colour()))
    assert reply.success and "3D" not in reply.message and not reply.result.instances[0].pick_3d_valid


def test_a_requests_bad_depth_is_refused_with_the_reason_and_the_server_goes_on(server):
    _, _, detect = server
    good = array_to_image_msg(plane_depth(), "32FC1")
    truncated = array_to_image_msg(plane_depth(), "32FC1")
    truncated.data = truncated.data[:-4]
    small = array_to_image_msg(plane_depth()[::2, ::2].copy(), "32FC1")
    for request, reason in (
            (DetectInstances.Request(image=colour(), depth=good), "needs its camera_info"),
            (DetectInstances.Request(image=colour(), depth=good, camera_info=camera_info(k=[0.0] * 9)),
             "needs its camera_info"),
            (DetectInstances.Request(image=colour(), depth=colour(), camera_info=camera_info()), "neither 16UC1"),
            (DetectInstances.Request(image=colour(), depth=truncated, camera_info=camera_info()),
             "depth image: data holds"),
            (DetectInstances.Request(image=colour(), depth=small, camera_info=camera_info()),
             "must be registered to the colour image"),
            (DetectInstances.Request(image=colour(), depth=good, camera_info=camera_info(width=2 * W, height=2 * H)),
             "camera_info is for 128x96 images"),
            (DetectInstances.Request(depth=good, camera_info=camera_info()), "gives depth but no image")):
        reply = call_service(detect, request)
        assert not reply.success and reason in reply.message, reply.message
    reply = call_service(detect, DetectInstances.Request(image=colour(), depth=good, camera_info=camera_info()))
    assert reply.success and reply.result.instances[0].pick_3d_valid


def test_the_cameras_depth_topic_is_paired_by_stamp_and_a_missing_pair_leaves_the_answer_2d(server):
    node, planner, detect = server
    frames = planner.create_publisher(Image, "/cam5/image_raw", 10)
    depths = planner.create_publisher(Image, "/cam5/depth/image_raw", 10)
    infos = planner.create_publisher(CameraInfo, "/cam5/camera_info", 10)
    assert wait_until(lambda: frames.get_subscription_count() and depths.get_subscription_count()
                      and infos.get_subscription_count())

    def publish(depth_offset_s=0.0, with_depth=True, with_info=True):
        stamp = planner.get_clock().now()
        frame = colour()
        frame.header.stamp, frame.header.frame_id = stamp.to_msg(), "cam5_optical_frame"
        depth = array_to_image_msg(np.round(plane_depth() * 1000).astype(np.uint16), "16UC1")
        depth.header.stamp = (stamp + rclpy_duration(depth_offset_s)).to_msg()
        if with_depth:
            depths.publish(depth)
        if with_info:
            info = camera_info()
            info.header = frame.header
            infos.publish(info)
        frames.publish(frame)
        assert wait_until(lambda: node._latest_frame is not None
                          and node._latest_frame[1].header.stamp == frame.header.stamp)
        if with_depth:
            assert wait_until(lambda: node._depth_frames and node._depth_frames[-1].header.stamp == depth.header.stamp)

    publish(with_depth=False, with_info=False)
    reply = call_service(detect, DetectInstances.Request())
    assert reply.success and "2D only: no depth frame has come on 'cam5/depth/image_raw'" in reply.message
    publish(with_info=False)
    reply = call_service(detect, DetectInstances.Request())
    assert reply.success and "2D only: no camera_info has come on 'cam5/camera_info'" in reply.message
    publish()
    reply = call_service(detect, DetectInstances.Request())
    assert reply.success and reply.message.endswith("1 pick(s) in 3D"), reply.message
    assert reply.result.header.frame_id == "cam5_optical_frame"
    check_3d(reply.result.instances[0], 0.002)
    time.sleep(0.3)  # the depth frame kept from before is now 0.3 s older than the next colour frame
    publish(depth_offset_s=0.5)  # and this one is of another moment
    reply = call_service(detect, DetectInstances.Request())
    assert reply.success and "2D only: no depth frame within 0.05 s of the colour frame" in reply.message
    assert not reply.result.instances[0].pick_3d_valid


def rclpy_duration(seconds):
    from rclpy.duration import Duration

    return Duration(nanoseconds=int(seconds * 1e9))


def test_streaming_with_depth_publishes_each_pick_as_a_tools_pose(ros, tmp_path):
    from geometry_msgs.msg import PoseArray

    from quickseg_msgs.msg import InstanceArray
    whole_frame_child(tmp_path / "checkpoints")
    ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(tmp_path / "checkpoints")), Parameter("camera", value="cam6"),
        Parameter("depth_topic", value="cam6/depth/image_raw"), Parameter("stream", value=True),
        Parameter("stream_rate_hz", value=5.0)]))
    probe = ros.node("rviz")
    detections, picks = [], []
    probe.create_subscription(InstanceArray, "/detections", detections.append, 10)
    probe.create_subscription(PoseArray, "/detections/picks", picks.append, 10)
    frames = probe.create_publisher(Image, "/cam6/image_raw", 10)
    depths = probe.create_publisher(Image, "/cam6/depth/image_raw", 10)
    infos = probe.create_publisher(CameraInfo, "/cam6/camera_info", 10)
    depth = array_to_image_msg(plane_depth(), "32FC1")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not any(p.poses for p in picks):
        frame = colour()
        frame.header.stamp, frame.header.frame_id = probe.get_clock().now().to_msg(), "cam6_optical_frame"
        depth.header = frame.header
        info = camera_info()
        info.header = frame.header
        infos.publish(info)
        depths.publish(depth)
        frames.publish(frame)
        time.sleep(0.2)
    posed = next(p for p in picks if p.poses)
    assert posed.header.frame_id == "cam6_optical_frame"
    assert wait_until(lambda: any(d.header.stamp == posed.header.stamp for d in detections))
    (instance,) = next(d for d in detections if d.header.stamp == posed.header.stamp).instances
    check_3d(instance, 1e-5)
    (pose,) = posed.poses
    assert pose.position == instance.pick_position
    q = pose.orientation
    np.testing.assert_allclose(test_pick_geometry.rotation_of((q.x, q.y, q.z, q.w))[:, 2], -NORMAL, atol=1e-4)  # into the surface


def test_a_recorded_depth_cameras_bag_replays_into_3d_picks(ros, processes, tmp_path):
    """An engineer's bag replay: colour, aligned depth and camera_info recorded with the same
    stamps, played back by bag_play, paired by the server without an image in the request."""
    from rclpy.serialization import serialize_message

    from quickseg_ros.bag_io import BagWriter

    bag = tmp_path / "depth_session"
    millimetres = np.round(plane_depth() * 1000).astype(np.uint16)
    with BagWriter(bag) as writer:
        topics = {"/cam7/image_raw": "sensor_msgs/msg/Image", "/cam7/camera_info": "sensor_msgs/msg/CameraInfo",
                  "/cam7/aligned_depth_to_color/image_raw": "sensor_msgs/msg/Image"}
        for topic, msgtype in topics.items():
            writer.add_topic(topic, msgtype)
        for k in range(15):
            stamp_ns = 1_700_000_000_000_000_000 + k * 200_000_000  # 5 Hz
            frame, depth, info = colour(), array_to_image_msg(millimetres, "16UC1"), camera_info()
            for msg in (frame, depth, info):
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
                msg.header.frame_id = "cam7_color_optical_frame"
            for topic, msg in zip(topics, (frame, info, depth)):
                writer.write(topic, stamp_ns, serialize_message(msg))
    whole_frame_child(tmp_path / "checkpoints")
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(tmp_path / "checkpoints")), Parameter("camera", value="cam7"),
        Parameter("depth_topic", value="cam7/aligned_depth_to_color/image_raw")]))
    player = processes.start("bag_play", str(bag), "--wait-for-subscribers", "20")
    assert wait_until(lambda: node._camera_info is not None and len(node._depth_frames) >= 3, timeout=40)
    detect = ros.node("planner").create_client(DetectInstances, "/detect_instances")
    reply = call_service(detect, DetectInstances.Request())
    assert reply.success and reply.message.endswith("1 pick(s) in 3D"), reply.message
    assert reply.result.header.frame_id == "cam7_color_optical_frame"
    check_3d(reply.result.instances[0], 0.002)
    processes.stop(player, timeout=30)


def test_a_bad_depth_sync_is_refused_at_start(ros, tmp_path):
    for value in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="depth_sync_s must be 0 or a positive number of seconds"):
            DetectionServer(context=ros.context, parameter_overrides=[
                Parameter("checkpoint_dir", value=str(tmp_path)), Parameter("depth_sync_s", value=value)])
