"""Camera driver: publishes <camera>/image_raw and <camera>/camera_info (sensor-data QoS).

Sources (parameter ``source_type``):
  sample  the shipped sample recording's folder for this camera
  folder  a folder of images, natural sort order, at ``rate_hz``, once or looping
  bag     a sensor_msgs/Image topic of a rosbag2 bag, at recorded timing x ``rate_factor``, or a
          CompressedImage one (JPEG or PNG, as image_transport records it), decoded to Image
  opencv  a live camera: V4L2 device index or /dev/videoN, an RTSP/HTTP URL, or a video file

``trigger: platform_step`` emits one frame per message on ``platform_step_topic`` instead of
on a timer, as the acquisition platform does (12 steps per revolution).

Executables: ``camera_driver`` runs one driver; ``camera_drivers`` hosts one driver per
camera (default: the five cameras of the recording) in one process.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Optional

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from rclpy.serialization import deserialize_message
from rclpy.time import Time
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import UInt32

from ..calibration import CalibrationError, load_calibration
from ..camera_sources import IMAGE_MSGTYPE, BagSource, FolderSource, Frame, OpenCVSource, RawFrame, SourceError
from ..compressed_images import decode_compressed_image
from ..image_conversion import array_to_image_msg
from ..recording import SAMPLE_RECORDING, RecordingError, load_recording
from ..ros_helpers import (Diagnostics, camera_info_msg, judge_parameter_changes, prepare_dds, reliable_qos,
                           run_node, spin_until_shutdown)

SOURCE_TYPES = ("sample", "folder", "bag", "opencv")
TRIGGERS = ("timer", "platform_step")
OUTPUT_ENCODINGS = ("rgb8", "bgr8")


class CameraDriver(Node):
    def __init__(self, node_name: str = "camera_driver", default_camera: str = "cam0", **kwargs):
        super().__init__(node_name, **kwargs)

        def param(name, default, description):
            return self.declare_parameter(name, default, ParameterDescriptor(description=description)).value

        self.camera = param("camera_name", default_camera, "Camera name: topics are <camera_name>/image_raw and /camera_info")
        self.frame_id = param("frame_id", "", "Frame id of the images; empty = <camera_name>_optical_frame") \
            or f"{self.camera}_optical_frame"
        self.source_type = param("source_type", "sample", f"Frame source: one of {', '.join(SOURCE_TYPES)}")
        self.source_spec = param("source", "", "Folder, bag path, or camera (index, /dev/videoN, URL, video file); "
                                                "empty with source_type=sample")
        self.bag_topic = param("bag_topic", "", "Image or CompressedImage topic to replay from the bag; empty = "
                                                "/<camera_name>/image_raw, else /<camera_name>/image_raw/compressed")
        self.rate_hz = float(param("rate_hz", 5.0, "Frames per second for folder, sample and opencv sources "
                                                   "(timer trigger); 0 = as fast as the source gives them"))
        self.rate_factor = float(param("rate_factor", 1.0, "Bag replay speed relative to the recorded timing"))
        self.loop = bool(param("loop", False, "Start the folder, bag or video file again at its end"))
        self.trigger = param("trigger", "timer", f"When to emit a frame: one of {', '.join(TRIGGERS)}")
        self.step_topic = param("platform_step_topic", "/platform/step",
                                "std_msgs/UInt32 topic of platform steps (trigger=platform_step)")
        self.camera_info_file = param("camera_info_file", "", "Calibration YAML (camera_calibration_parsers "
                                                              "format); empty = the sample's, or uncalibrated")
        self.encoding = param("encoding", "rgb8", "Encoding of published colour images: rgb8 or bgr8")
        self.restamp = bool(param("restamp", True, "Bag replay: stamp frames with the current time "
                                                   "(false keeps the recorded headers, and an Image's bytes)"))
        self.retry_s = float(param("retry_s", 2.0, "Seconds between attempts to open a source that failed"))
        self.wait_for_subscribers_s = float(param(
            "wait_for_subscribers_s", 0.0, "Replays: wait up to this long for a subscriber before the first "
                                           "frame, so none is published before anyone listens (0 = don't wait)"))
        self._check_parameters()

        self.image_pub = self.create_publisher(Image, f"{self.camera}/image_raw", qos_profile_sensor_data)
        self.info_pub = self.create_publisher(CameraInfo, f"{self.camera}/camera_info", qos_profile_sensor_data)
        self.calibration = self._load_calibration()
        self._steps = threading.Semaphore(0)
        if self.trigger == "platform_step":
            self.create_subscription(UInt32, self.step_topic, lambda _msg: self._steps.release(), reliable_qos(50))

        self.frames_published = 0
        self.finished = threading.Event()  # a non-looping source has been replayed to its end
        self._stop = threading.Event()
        self._last_stamp_ns = 0
        self._source = None
        self._source_error = ""
        judge_parameter_changes(self)  # they are read at start: a run-time change is refused
        self.diagnostics = Diagnostics(self, self._health)
        self._worker = threading.Thread(target=self._run, name=f"{self.camera}_driver", daemon=True)
        self._worker.start()

    def _health(self):
        # "image subscribers": the readers this publisher has matched (its side of discovery),
        # which a cell compares with the graph's before it steps the platform: best-effort frames
        # sent before a reader is matched never reach it
        values = {"camera": self.camera, "frames published": self.frames_published,
                  "image subscribers": self.image_pub.get_subscription_count(),
                  "source": self.source_type, "trigger": self.trigger}
        if self._source_error:
            return Diagnostics.ERROR, self._source_error, values
        if self.finished.is_set():
            return Diagnostics.OK, f"replay finished after {self.frames_published} frames", values
        return Diagnostics.OK, "publishing" if self._source is not None else "opening its source", values

    # --- configuration -------------------------------------------------------------------
    def _check_parameters(self) -> None:
        problems = []
        if self.source_type not in SOURCE_TYPES:
            problems.append(f"source_type '{self.source_type}' is not one of {', '.join(SOURCE_TYPES)}")
        if self.trigger not in TRIGGERS:
            problems.append(f"trigger '{self.trigger}' is not one of {', '.join(TRIGGERS)}")
        if self.encoding not in OUTPUT_ENCODINGS:
            problems.append(f"encoding '{self.encoding}' is not one of {', '.join(OUTPUT_ENCODINGS)}")
        if self.rate_hz < 0 or self.rate_factor <= 0:
            problems.append("rate_hz must be >= 0 and rate_factor > 0")
        if self.source_type in ("folder", "bag", "opencv") and not self.source_spec:
            problems.append(f"source_type '{self.source_type}' needs the 'source' parameter")
        if problems:
            raise ValueError(f"camera driver {self.get_name()}: " + "; ".join(problems))

    def _load_calibration(self):
        path = self.camera_info_file
        if not path and self.source_type == "sample":
            path = SAMPLE_RECORDING / "calibration" / f"{self.camera}.yaml"
            path = str(path) if path.is_file() else ""
        if not path:
            return None
        try:
            return load_calibration(path)
        except CalibrationError as error:
            self.get_logger().error(f"{error}; publishing uncalibrated camera_info")
            return None

    def _open_source(self):
        warn = self.get_logger().warning
        if self.source_type == "sample":
            try:
                folder = load_recording(SAMPLE_RECORDING).camera_folder(self.camera)
            except RecordingError as error:
                raise SourceError(str(error)) from None
            return FolderSource(folder, self.loop, on_warning=warn)
        if self.source_type == "folder":
            return FolderSource(self.source_spec, self.loop, on_warning=warn)
        if self.source_type == "bag":
            raw = f"/{self.camera}/image_raw"
            return BagSource(self.source_spec, self.bag_topic or (raw, f"{raw}/compressed"), self.loop)
        return OpenCVSource(self.source_spec, loop=self.loop, on_warning=warn)

    # --- publishing thread ---------------------------------------------------------------
    def _wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self.wait_for_subscribers_s
        while self.image_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            if self._stop.wait(0.05):
                return
        if self.image_pub.get_subscription_count() == 0:
            self.get_logger().warning(f"no subscriber after {self.wait_for_subscribers_s:g} s; publishing anyway")
            return
        # Listeners of camera_info usually subscribe at the same moment: give them a second.
        info_deadline = min(deadline, time.monotonic() + 1.0)
        while self.info_pub.get_subscription_count() == 0 and time.monotonic() < info_deadline:
            if self._stop.wait(0.05):
                return
        # Discovery is two-way: the subscriber may not have matched us yet, and best-effort
        # frames sent before that are lost.
        self._stop.wait(0.5)

    def _run(self) -> None:
        logger = self.get_logger()
        if self.wait_for_subscribers_s > 0:
            self._wait_for_subscribers()
        next_due = time.monotonic()
        bag_start: Optional[tuple[float, int]] = None
        while not self._stop.is_set():
            if self._source is None:
                try:
                    self._source = self._open_source()
                    self._source_error = ""
                    logger.info(f"replaying {self._describe_source()}")
                except SourceError as error:
                    self._source_error = f"{error}; retrying every {self.retry_s:g} s"
                    logger.error(self._source_error, throttle_duration_sec=30.0)
                    self._stop.wait(self.retry_s)
                    continue
            if self.trigger == "platform_step":
                if not self._steps.acquire(timeout=0.2):
                    continue
            elif not isinstance(self._source, BagSource) and self.rate_hz > 0:
                self._stop.wait(max(0.0, next_due - time.monotonic()))
                next_due = max(next_due + 1.0 / self.rate_hz, time.monotonic() - 1.0)
            frame = self._source.next_frame()
            if frame is None:
                if self._source.ended:
                    logger.info(f"replay finished after {self.frames_published} frames")
                    self.finished.set()
                    self._stop.wait()
                continue
            if isinstance(frame, RawFrame) and self.trigger == "timer":
                if bag_start is None or frame.index == 0:
                    bag_start = (time.monotonic(), frame.timestamp_ns)
                due = bag_start[0] + (frame.timestamp_ns - bag_start[1]) * 1e-9 / self.rate_factor
                self._stop.wait(max(0.0, due - time.monotonic()))
            if self._stop.is_set():
                break
            try:
                self._publish(frame)
            except Exception as error:  # one bad frame must not kill the driver
                if not self.context.ok():
                    break  # shutting down: nothing more can be published
                logger.error(f"cannot publish frame {frame.index} from {frame.origin}: {error}")

    def _describe_source(self) -> str:
        if isinstance(self._source, FolderSource):
            return f"{len(self._source)} images from '{self._source.folder}' ({self.trigger} trigger)"
        if isinstance(self._source, BagSource):
            kind = "" if self._source.msgtype == IMAGE_MSGTYPE else " (compressed, decoded to Image)"
            return f"{self._source.message_count} frames of {self._source.topic}{kind} from '{self._source.path}'"
        return f"camera '{self.source_spec}'"

    def _next_stamp(self):
        now = self.get_clock().now().nanoseconds
        now = max(now, self._last_stamp_ns + 1)  # stamps strictly increase, even within a clock tick
        self._last_stamp_ns = now
        return Time(nanoseconds=now).to_msg()

    def _publish(self, frame: Frame | RawFrame) -> None:
        if isinstance(frame, RawFrame) and frame.msgtype == IMAGE_MSGTYPE:
            if not self.restamp:
                self.image_pub.publish(frame.data)  # the recorded bytes, untouched
                msg = deserialize_message(frame.data, Image)
            else:
                msg = deserialize_message(frame.data, Image)
                msg.header.stamp = self._next_stamp()
                msg.header.frame_id = self.frame_id
                self.image_pub.publish(msg)
        else:
            recorded_header = None
            if isinstance(frame, RawFrame):  # a compressed bag frame: decoded here, so every reader gets an Image
                compressed = deserialize_message(frame.data, CompressedImage)
                image, encoding = decode_compressed_image(compressed.format, compressed.data)
                recorded_header = compressed.header
            else:
                image, encoding = frame.image, frame.encoding
            if encoding == "bgr8" and self.encoding == "rgb8":
                image, encoding = image[:, :, ::-1], "rgb8"
            msg = array_to_image_msg(image, encoding)
            if recorded_header is not None and not self.restamp:
                msg.header = recorded_header
            else:
                msg.header.stamp = self._next_stamp()
                msg.header.frame_id = self.frame_id
            self.image_pub.publish(msg)
        self.info_pub.publish(camera_info_msg(self.calibration, msg.width, msg.height, msg.header))
        self.frames_published += 1

    def destroy_node(self):
        self._stop.set()
        self._worker.join(timeout=5.0)
        if self._source is not None and hasattr(self._source, "close"):
            self._source.close()
        return super().destroy_node()


def main(args=None) -> None:
    """One camera driver (its parameters from --ros-args)."""
    run_node(CameraDriver, "camera_driver", args)


def main_multi(args=None) -> None:
    """One process hosting a driver per camera; nodes are named <camera>_driver."""
    argv = sys.argv[1:] if args is None else list(args)
    ros_args = remove_ros_args(["camera_drivers"] + argv)[1:]
    parser = argparse.ArgumentParser(prog="camera_drivers", description=main_multi.__doc__)
    parser.add_argument("--cameras", nargs="+", help="camera names (default: the cameras of the sample recording)")
    options = parser.parse_args(ros_args)
    cameras = options.cameras or load_recording(SAMPLE_RECORDING).cameras
    prepare_dds()
    rclpy.init(args=["camera_drivers"] + argv)
    try:
        nodes = [CameraDriver(f"{camera}_driver", default_camera=camera) for camera in cameras]
    except ValueError as error:
        print(f"camera_drivers: {error}", file=sys.stderr)
        rclpy.try_shutdown()
        sys.exit(2)
    executor = MultiThreadedExecutor()
    for node in nodes:
        executor.add_node(node)
    spin_until_shutdown(executor)
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
