"""Small ROS-side helpers shared by the nodes: message types by name, QoS, CameraInfo."""
from __future__ import annotations

import importlib
import os
import re
from typing import Optional

from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .calibration import Calibration

_TYPE_NAME = re.compile(r"^([a-zA-Z_][a-zA-Z0-9_]*)/(msg|srv)/([A-Z][A-Za-z0-9]*)$")


def import_message_type(name: str):
    """The Python class of a ROS interface named like 'sensor_msgs/msg/Image'."""
    match = _TYPE_NAME.match(name)
    if not match:
        raise ValueError(f"'{name}' is not a ROS interface type name like 'sensor_msgs/msg/Image'")
    package, kind, type_name = match.groups()
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), type_name)
    except (ImportError, AttributeError):
        raise ValueError(f"interface type '{name}' is not installed") from None


def reliable_qos(depth: int = 100) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)


def latched_qos(depth: int = 1) -> QoSProfile:
    """Transient-local: late subscribers get the last message (like ROS 1 latching)."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)


def subscription_qos_for(node, topic: str, depth: int = 100) -> QoSProfile:
    """A QoS that matches every current publisher of ``topic`` (as `ros2 bag record` does):
    reliable only if all publishers are reliable, transient-local only if all are."""
    infos = node.get_publishers_info_by_topic(topic)
    qos = reliable_qos(depth)
    if any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos):
        qos.reliability = ReliabilityPolicy.BEST_EFFORT
    if infos and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos):
        qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return qos


def camera_info_msg(calibration: Optional[Calibration], width: int, height: int, header):
    """CameraInfo from a calibration, or an uncalibrated one (K = 0) for the frame's size."""
    from sensor_msgs.msg import CameraInfo

    calibration = calibration or Calibration(width, height)
    info = CameraInfo()
    info.header = header
    info.width, info.height = width, height
    info.distortion_model = calibration.distortion_model
    info.d = list(calibration.d)
    info.k = list(calibration.k)
    info.r = list(calibration.r)
    info.p = list(calibration.p)
    return info


def spin_until_shutdown(executor) -> None:
    """Spin until Ctrl-C or SIGTERM (rclpy's default handlers turn both into a shutdown)."""
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


def use_shipped_dds_profile() -> None:
    """Point Fast DDS at config/fastdds_large_images.xml unless the user chose a profile.

    Without it, best-effort 640x480 images between processes mostly get lost (see the
    file's comment). Call before rclpy.init(): the variable is read when the DDS
    participant is created.
    """
    from .paths import config_file

    if "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ and "FASTDDS_DEFAULT_PROFILES_FILE" not in os.environ:
        try:
            os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(config_file("fastdds_large_images.xml"))
        except FileNotFoundError:
            pass
