"""quickseg_msgs: every interface imports, and messages and services cross a real ROS graph."""
import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest
from ament_index_python.packages import get_package_share_directory
from geometry_msgs.msg import Point, Vector3
from std_msgs.msg import Header

from conftest import wait_until
from quickseg_msgs.msg import AnnotatedImage, Instance, InstanceArray, TrainerStatus, TrainingScene
from quickseg_msgs.srv import DetectInstances, ListItems, TeachItem
from quickseg_ros.bag_io import typestore
from quickseg_ros.image_conversion import array_to_image_msg, image_msg_to_array
from quickseg_ros.ros_helpers import reliable_qos

labels16 = np.arange(12, dtype=np.uint16).reshape(3, 4)
rgb = np.arange(36, dtype=np.uint8).reshape(3, 4, 3)


def filled_messages():
    header = Header(frame_id="cam2_optical_frame")
    header.stamp.sec, header.stamp.nanosec = 1700000000, 123
    instance = Instance(class_id=3, label="duct_tape", instance_id=2, score=0.75, x=1, y=2, width=3, height=1,
                        visible_pixels=3, pick_x=2, pick_y=2, pick_clearance_px=1.5, pick_3d_valid=True,
                        pick_position=Point(x=0.125, y=-0.25, z=0.75), pick_normal=Vector3(x=0.0, y=-0.6, z=-0.8),
                        pick_clearance_m=0.0625, pick_flatness_m=0.001953125)
    array = InstanceArray(header=header, instances=[instance], class_labels=array_to_image_msg(labels16, "16UC1"),
                          instance_labels=array_to_image_msg(labels16, "16UC1"), model_version=7, inference_ms=12.5)
    annotated = AnnotatedImage(header=header, camera="cam2", label="windex", class_id=4,
                               image=array_to_image_msg(rgb, "rgb8"),
                               mask=array_to_image_msg((labels16 > 5).astype(np.uint8) * 255, "mono8"),
                               mask_box=[1, 1, 3, 2], tutor_box=[0, 1, 4, 2], final_box=[1, 1, 3, 2],
                               fusion_rule="intersection", mask_priority=1.0, box_priority=1.0,
                               mask_score=0.875, box_score=0.625)  # exact in float32
    scene = TrainingScene(header=header, image=array_to_image_msg(rgb, "rgb8"),
                          class_labels=array_to_image_msg(labels16, "16UC1"), grid_size=4, class_ids=[1, 3])
    status = TrainerStatus(header=header, iteration=10, images_seen=40, loss=0.5, images_per_second=5.5,
                           class_ids=[1, 2], class_labels=["windex", "duct_tape"], model_version=2,
                           checkpoint_path="/tmp/x.pt", validation_miou=math.nan,
                           validation_class_iou=[87.5, math.nan])
    return [instance, array, annotated, scene, status]


def same(a, b):
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if hasattr(a, "get_fields_and_field_types"):
        return all(same(getattr(a, f), getattr(b, f)) for f in a.get_fields_and_field_types())
    if isinstance(a, (list, tuple, bytes)) or (hasattr(a, "__len__") and not isinstance(a, str)):
        a, b = list(a), list(b)
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


@pytest.mark.parametrize("index", range(5), ids=["Instance", "InstanceArray", "AnnotatedImage", "TrainingScene",
                                                  "TrainerStatus"])
def test_message_round_trips_through_a_publisher_and_a_subscriber(ros, index):
    sent = filled_messages()[index]
    topic = f"/test_interfaces/{type(sent).__name__}"
    received = []
    ros.node("listener").create_subscription(type(sent), topic, received.append, reliable_qos(10))
    publisher = ros.node("talker").create_publisher(type(sent), topic, reliable_qos(10))
    assert wait_until(lambda: publisher.get_subscription_count() > 0)
    assert wait_until(lambda: (publisher.publish(sent), received)[1], timeout=10, interval=0.2)
    got = received[0]
    assert same(sent, got), f"{got} != {sent}"
    if isinstance(sent, InstanceArray):
        np.testing.assert_array_equal(image_msg_to_array(got.class_labels), labels16)


def test_services_answer_over_the_graph(ros):
    server = ros.node("item_server")

    def teach(request, response):
        response.success = bool(request.label)
        response.message = f"teaching {request.label}" if request.start else f"stopped {request.label}"
        response.class_id, response.images_collected = 5, 60
        return response

    def list_items(_request, response):
        response.class_ids, response.labels, response.image_counts, response.learnt = [5], ["windex"], [60], [True]
        response.validation_iou = [91.5]
        return response

    def detect(request, response):
        response.success, response.message = False, f"no model yet (min_score {request.min_score:g})"
        return response

    server.create_service(TeachItem, "/teach_item", teach)
    server.create_service(ListItems, "/list_items", list_items)
    server.create_service(DetectInstances, "/detect_instances", detect)
    client_node = ros.node("item_client")

    def call(srv_type, name, request):
        client = client_node.create_client(srv_type, name)
        assert client.wait_for_service(timeout_sec=10)
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _f: done.set())
        assert done.wait(10)
        return future.result()

    taught = call(TeachItem, "/teach_item", TeachItem.Request(label="windex", start=True))
    assert (taught.success, taught.message, taught.class_id, taught.images_collected) == (True, "teaching windex", 5, 60)
    items = call(ListItems, "/list_items", ListItems.Request())
    assert (list(items.labels), list(items.image_counts), list(items.learnt), list(items.validation_iou)) == (
        ["windex"], [60], [True], [91.5])
    detection = call(DetectInstances, "/detect_instances",
                     DetectInstances.Request(target_labels=["windex"], min_score=0.5))
    assert not detection.success and detection.message == "no model yet (min_score 0.5)"


def test_bag_type_store_matches_the_built_interfaces():
    """Bags carry definitions from rosbags' type store; its RIHS01 hashes must equal the ones
    rosidl computed when building quickseg_msgs, or Jazzy tools would reject the bags."""
    share = Path(get_package_share_directory("quickseg_msgs")) / "msg"
    names = sorted(p.stem for p in share.glob("*.msg"))
    assert names == ["AnnotatedImage", "Instance", "InstanceArray", "ItemTable", "TrainerStatus", "TrainingScene"]
    for name in names:
        hashes = json.loads((share / f"{name}.json").read_text())["type_hashes"]
        expected = next(h["hash_string"] for h in hashes if h["type_name"] == f"quickseg_msgs/msg/{name}")
        assert typestore().hash_rihs01(f"quickseg_msgs/msg/{name}") == expected
