"""Instance-detection server: ``detect_instances`` (quickseg_msgs/DetectInstances) for grasp
planners, and an optional streaming mode.

A request carries an image, or none (width = height = 0) to use the latest frame of the
configured ``camera`` (or, with ``frame_not_before``, the first stamped at or after that time:
after a pick, a frame taken since, waited for up to ``fresh_frame_wait_s``, and its depth with
it); ``roi`` (or the ``region`` parameter) is the only part of the image looked at, at the scale
of the whole; ``target_labels`` filters the items, ``min_score`` the instances. In
streaming mode (``stream: true``) the node detects on the camera's frames (the newest one,
at most ``stream_rate_hz``) and publishes ``detections`` (InstanceArray) and
``detections/overlay`` (rgb8, for RViz).

The model follows the trainer: each checkpoint announced on ``child_trainer/checkpoint`` is
loaded in a background thread and swapped in whole, so a request in flight finishes on the
model it started with and none waits for a load. Only the announced file's name is used,
looked up in this server's ``checkpoint_dir``: a string from the graph never opens a file
elsewhere, and a trainer writing to another folder is said at its first checkpoint, not after
a restart. Requests run in a reentrant callback group: several clients are served at once.
The cell's item table (``items``) is applied to the model served at once, and to every
checkpoint loaded later: a renamed item is reported under its new label, a forgotten one is
out of every answer (its class's probability 0).

A cell can pin the model it serves instead (``serve_checkpoint``, quickseg_msgs/ServeCheckpoint;
``quickseg_models serve``): a version that passed its acceptance test, or a roll back after a
teaching turn that went wrong. The pin is a copy, ``pinned_<name>``, in ``checkpoint_dir``
(checkpoint_choice): the trainer's pruning never removes it, and a restarted server serves it
again. While it holds, the trainer's checkpoints are noted, not served; an empty choice follows
the newest again.

With depth registered to the colour image, each instance's pick also comes in 3D
(pick_geometry): from the request's ``depth`` and ``camera_info``, or, for a request without
an image, from ``depth_topic`` (the depth frame nearest the colour frame in time, within
``depth_sync_s``) and ``camera_info_topic``. Depth from the topics that cannot be used leaves
the answer 2D with the reason; a request's own unusable depth is refused. Streaming with depth
also publishes ``detections/picks`` (geometry_msgs/PoseArray, for RViz and planners): each 3D
pick as a suction tool's pose, its z axis into the surface.

A cell is tuned while it runs: the detection settings (LIVE_PARAMETERS: the detection scale,
smoothing, edges, flip, instance split and size, thresholds) are taken from `ros2 param set`
for the next request, the served model rebuilt on the same network; a bad value is refused
with the reason and changes nothing. The others are read at start, and a change is refused.
"""
from __future__ import annotations

import threading
import time
import weakref
from collections import deque
from pathlib import Path, PurePath
from typing import Callable, Optional

import numpy as np
import torch
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from geometry_msgs.msg import Pose, PoseArray
from sensor_msgs.msg import CameraInfo, Image

from quickseg_msgs.msg import InstanceArray, ItemTable, TrainerStatus
from quickseg_msgs.srv import DetectInstances, ServeCheckpoint

from ..checkpoint_choice import ChoiceError, chosen_file, pin, pinned_file, pinned_source, unpin
from ..child import (CHECKPOINT_NAME, EDGE_RADIUS, SMOOTHING_SIGMA, ChildModel, ScaledDetectors,
                     check_detection_scale, check_edge_radius, check_smoothing_sigma, checkpoint_files,
                     region_input_size, scale_at_distance)
from ..child_eval import overlay, tutor_box_finder
from ..image_conversion import ImageConversionError, array_to_image_msg, image_msg_to_array
from ..instance_detection import InstanceDetector, check_instance_split, check_region, placed_in_frame
from ..item_store import LabelError, normalise_label
from ..memory import return_freed_memory
from ..networks import weight_precision
from ..paths import data_home
from ..pick_geometry import (DepthError, PinholeCamera, approach_orientation, check_registered, depth_in_metres,
                             surface_picks)
from ..ros_helpers import Diagnostics, RateMeter, declare, judge_parameter_changes, latched_qos, reliable_qos, run_node
from ..tutor import SHIPPED_TUTOR, CheckpointError, TutorModel
from .messages import instance_array_msg, rgb_from_msg, stamp_seconds


def target_labels(requested) -> list[str]:
    """A request's target labels as teach_item stored them ("Duct Tape" is duct_tape), so a
    planner finds an item by the name it was taught by; a label no item can have is refused."""
    try:
        return [normalise_label(label) for label in requested]
    except LabelError as error:
        raise ValueError(f"target_labels: {error}") from None


# What a running server takes from `ros2 param set` or a parameter client: the next request is
# answered by it (the served model rebuilt on the same network, for the detection settings).
# The others say where it reads and what it serves, and are read at start.
LIVE_PARAMETERS = ("detection_scale", "reference_distance_m", "smoothing_sigma", "edge_radius", "test_time_flip",
                   "min_instance_pixels", "box_threshold", "instance_split", "tutor_mosaic", "max_pixels",
                   "frame_stale_s", "fresh_frame_wait_s", "depth_sync_s", "stream_rate_hz", "region")


def checked_settings(values: dict) -> dict:
    """The live parameters' values (LIVE_PARAMETERS: value), each checked: a ValueError saying
    which one cannot be used and why, else the values as the server uses them."""
    settings = dict(values)
    settings["detection_scale"] = check_detection_scale(float(settings["detection_scale"]))
    settings["smoothing_sigma"] = check_smoothing_sigma(float(settings["smoothing_sigma"]))
    settings["edge_radius"] = check_edge_radius(settings["edge_radius"])
    settings["instance_split"] = check_instance_split(str(settings["instance_split"]))
    for name, unit in (("reference_distance_m", "metres"), ("depth_sync_s", "seconds"),
                       ("fresh_frame_wait_s", "seconds")):
        if not (np.isfinite(settings[name]) and settings[name] >= 0):
            raise ValueError(f"{name} must be 0 or a positive number of {unit}, got {settings[name]:g}")
    for name in ("frame_stale_s", "stream_rate_hz"):
        if not (np.isfinite(settings[name]) and settings[name] > 0):
            raise ValueError(f"{name} must be a positive number, got {settings[name]:g}")
    for name in ("min_instance_pixels", "max_pixels"):
        if int(settings[name]) < 1:
            raise ValueError(f"{name} must be at least 1, got {settings[name]}")
        settings[name] = int(settings[name])
    if not 0.0 <= settings["box_threshold"] <= 1.0:
        raise ValueError(f"box_threshold must be in [0, 1], got {settings['box_threshold']:g}")
    settings["box_threshold"] = float(settings["box_threshold"])
    for name in ("test_time_flip", "tutor_mosaic"):
        settings[name] = bool(settings[name])
    region = tuple(int(v) for v in settings["region"])
    if len(region) != 4 or min(region) < 0 or (region[2] == 0) != (region[3] == 0):
        raise ValueError(f"region must be [x, y, width, height] in pixels, or [0, 0, 0, 0] for the whole image, "
                         f"got {list(region)}")
    settings["region"] = None if region[2] == 0 else check_region(region, (region[0] + region[2],
                                                                           region[1] + region[3]))
    return settings


class LoadedModel:
    """One child checkpoint with the detectors built on it: swapped in whole. Requests at
    another camera distance get detectors of their own on the same network, one per input size
    (the few most recent kept)."""

    MAX_SCALED = 8

    def __init__(self, child: ChildModel, build_detector: Callable[[ChildModel], InstanceDetector], path: Path):
        self.child, self.path = child, path
        self.detectors = ScaledDetectors(child, build_detector, keep=self.MAX_SCALED)
        self.detector = self.detectors.detector

    @property
    def version(self) -> int:
        return self.child.version

    def detector_at(self, detection_scale: float) -> tuple[InstanceDetector, tuple[int, int]]:
        """The detector whose child input is the training size x ``detection_scale``, and that size."""
        _, detector, size = self.detectors.at(detection_scale)
        return detector, size

    def detector_of_size(self, size: tuple[int, int]) -> tuple[InstanceDetector, tuple[int, int]]:
        """The detector whose child input is (width, height) ``size``, and that size."""
        _, detector, size = self.detectors.at_size(size)
        return detector, size


class DetectionServer(Node):
    def __init__(self, **kwargs):
        super().__init__("detection_server", **kwargs)
        tutor = declare(self, "tutor_checkpoint", "", "Tutor checkpoint (boxes of instances); empty = shipped")
        checkpoint_dir = declare(self, "checkpoint_dir", "", "Newest child_NNNNNN.pt here is loaded at start; "
                                                             "empty = $QUICKSEG_HOME/checkpoints")
        choice = str(declare(self, "serve_checkpoint", "", "A checkpoint to pin at start: a version ('12') or a "
                             ".pt file's name in checkpoint_dir; empty = the pin a serve_checkpoint call left "
                             "there, if any, else the trainer's newest")).strip()
        self.camera = declare(self, "camera", "cam0", "Camera whose latest frame serves requests without an "
                                                      "image, and the streaming input; empty = none")
        self.stream = bool(declare(self, "stream", False, "Detect continuously on the camera's frames"))
        declare(self, "stream_rate_hz", 2.0, "Most streamed detections per second")
        declare(self, "max_pixels", 4096 * 4096, "Images with more pixels are refused before any allocation")
        declare(self, "min_instance_pixels", 80, "Smallest instance reported")
        declare(self, "box_threshold", 0.3, "Tutor box score threshold")
        declare(self, "tutor_mosaic", True, "One tutor pass on a mosaic of the classes' masked regions (CPU); "
                                            "false: one masked image per class")
        # connected_components by default: on both benchmarks' test sets its mask AP50 beat the
        # tutor's boxes' in every run but one, in half the time (bench/results/child.md, "Instances")
        declare(self, "instance_split", "connected_components", "How a class's mask becomes instances: "
                "connected_components (each connected piece one instance, no tutor pass) or tutor_boxes (the "
                "paper's: the tutor's boxes on the masked regions split touching items of one class)")
        declare(self, "frame_stale_s", 2.0, "A camera frame older than this is stale")
        declare(self, "fresh_frame_wait_s", 2.0, "How long a request without an image that asks for a frame "
                "stamped after a time (frame_not_before) waits for one")
        declare(self, "detection_scale", 1.0, "How many times smaller items look to this camera than to the "
                "turntable cameras (focal length / distance ratio): the child's input is enlarged by it")
        declare(self, "reference_distance_m", 0.0, "Distance from the camera to the items at which "
                "detection_scale holds; a request's camera_distance_m scales it in proportion. 0 = requests "
                "must not give one")
        declare(self, "smoothing_sigma", SMOOTHING_SIGMA, "Gaussian sigma, in the child's input pixels, "
                "smoothing its class probabilities before the labels are taken; 0 = none")
        declare(self, "edge_radius", EDGE_RADIUS, "The child's class probabilities follow the image's colour "
                "edges over this many cells of its stride (a guided filter) on their way to its input size; "
                "0 = plain bilinear (bench/results/child.md)")
        declare(self, "test_time_flip", False, "The child also sees each image mirrored, the two passes' class "
                "probabilities averaged: a little more accuracy for a second child pass (bench/results/child.md)")
        self.depth_topic = str(declare(self, "depth_topic", "", "Depth registered to the camera's image (16UC1 mm "
                                       "or 32FC1 m, e.g. cam0/aligned_depth_to_color/image_raw): picks in 3D "
                                       "for requests without an image; empty = none"))
        self.camera_info_topic = str(declare(self, "camera_info_topic", "", "The camera's intrinsics for those "
                                             "picks; empty = <camera>/camera_info"))
        if not self.camera_info_topic and self.camera:
            self.camera_info_topic = f"{self.camera}/camera_info"
        declare(self, "depth_sync_s", 0.05, "Largest time between a colour frame's stamp and the depth frame's "
                "paired with it")
        declare(self, "region", [0, 0, 0, 0], "[x, y, width, height]: only this rectangle of the images is "
                "looked at (the tote), for requests that give no roi; [0, 0, 0, 0] = the whole image")
        # refused at start (ValueError) as at run time, not at each model
        self._take(checked_settings({name: self.get_parameter(name).value for name in LIVE_PARAMETERS}))
        threads = int(declare(self, "torch_threads", 0, "torch intra-op threads; 0 = torch's default"))
        if threads > 0:
            torch.set_num_threads(threads)
        self.checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir else data_home() / "checkpoints"
        # the tutor only splits instances: without its split it is not loaded (memory, start time)
        self._tutor_path = Path(tutor) if tutor else SHIPPED_TUTOR
        self.tutor = TutorModel.load(self._tutor_path) if self.instance_split == "tutor_boxes" else None
        self.model: Optional[LoadedModel] = None
        self._lock = threading.Lock()
        self._frame_came = threading.Condition(self._lock)  # a camera or depth frame: for fresh-frame requests
        self._latest_frame: Optional[tuple[float, Image]] = None
        self._depth_frames: deque = deque(maxlen=8)  # the latest depth Images, to pair by stamp
        self._camera_info: Optional[CameraInfo] = None
        self.served, self.failed = 0, 0
        self.request_rate = RateMeter()
        self._pending: Optional[tuple[Path, str, int]] = None  # the file here, the path and version announced
        self._warmed: set[tuple] = set()  # (child input size, flip, instance split) warmed up
        self._load_wanted = threading.Event()
        self._item_table: Optional[tuple[dict[int, str], frozenset]] = None  # (labels, forgotten ids)
        self._swap_lock = threading.Lock()  # the loader and the item table both swap models
        self._old_model_freed = threading.Event()
        self._stop = threading.Event()
        self._pinned: Optional[Path] = None  # the pin served, while one holds
        self._newest_announced = 0  # the newest version the trainer has announced
        self._choice_lock = threading.Lock()  # one serve_checkpoint call at a time

        if not self._serve_pin_at_start(choice):
            for path in reversed(checkpoint_files(self.checkpoint_dir)):
                if self._load(path):
                    break
        requests = ReentrantCallbackGroup()
        self.create_service(DetectInstances, "detect_instances", self._detect, callback_group=requests)
        self.create_service(ServeCheckpoint, "serve_checkpoint", self._serve_checkpoint,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.create_subscription(TrainerStatus, "child_trainer/checkpoint", self._on_checkpoint, latched_qos(),
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_subscription(ItemTable, "items", self._on_item_table, latched_qos(),
                                 callback_group=MutuallyExclusiveCallbackGroup())
        if self.camera:
            self.create_subscription(Image, f"{self.camera}/image_raw", self._on_frame, qos_profile_sensor_data,
                                     callback_group=MutuallyExclusiveCallbackGroup())
        if self.depth_topic and not self.camera:
            self.get_logger().warning(f"depth_topic '{self.depth_topic}' is not read: it serves the camera's frames, "
                                      f"and no camera is set (requests can still send their own depth)")
        if self.camera and self.depth_topic:
            self.create_subscription(Image, self.depth_topic, self._on_depth, qos_profile_sensor_data,
                                     callback_group=MutuallyExclusiveCallbackGroup())
            self.create_subscription(CameraInfo, self.camera_info_topic, self._on_camera_info,
                                     qos_profile_sensor_data, callback_group=MutuallyExclusiveCallbackGroup())
        self.detections_pub = self.create_publisher(InstanceArray, "detections", reliable_qos(5))
        self.overlay_pub = self.create_publisher(Image, "detections/overlay", reliable_qos(5))
        self.picks_pub = (self.create_publisher(PoseArray, "detections/picks", reliable_qos(5))
                          if self.stream and self.camera and self.depth_topic else None)
        judge_parameter_changes(self, live=LIVE_PARAMETERS, apply=self._retune)  # the others: read at start
        self.diagnostics = Diagnostics(self, self._health)
        self._loader = threading.Thread(target=self._load_loop, name="model_loader", daemon=True)
        self._loader.start()
        self._streamer = None
        if self.stream and self.camera:
            self._streamer = threading.Thread(target=self._stream_loop, name="streamer", daemon=True)
            self._streamer.start()

    # ------------------------------------------------------------------ models
    def _open_child(self, path: Path) -> ChildModel:
        """The child of a checkpoint, at this server's settings; CheckpointError where it does not load."""
        return ChildModel.load(path, detection_scale=self.detection_scale, smoothing_sigma=self.smoothing_sigma,
                               test_time_flip=self.test_time_flip, edge_radius=self.edge_radius)

    def _load(self, path: Path, announced: str = "", announced_version: Optional[int] = None) -> bool:
        """Serve the trainer's checkpoint at ``path`` (unless a pin holds); ``announced``,
        ``announced_version``: what the trainer said of it."""
        same_folder = (f"give the trainer and this server the same checkpoint_dir "
                       f"(this server's: '{self.checkpoint_dir}')")
        try:
            child = self._open_child(path)
        except CheckpointError as error:
            hint = f" (announced as '{announced}'): {same_folder}" if announced and not path.exists() else ""
            self.get_logger().error(f"not using checkpoint: {error}{hint}")
            return False
        if announced_version is not None and child.version != announced_version:  # another trainer's file
            self.get_logger().error(f"not using checkpoint '{path}': it holds version {child.version}, but version "
                                    f"{announced_version} was announced as '{announced}': {same_folder}")
            return False
        with self._swap_lock:
            if self._pinned is not None:  # pinned while it loaded
                self.get_logger().info(f"child version {child.version} not served: pinned to "
                                       f"'{pinned_source(self._pinned)}'")
                return False
            child = self._serve(child, path)
        self._log_serving(child, path)
        return True

    def _log_serving(self, child: ChildModel, path: Path) -> None:
        self.get_logger().info(f"serving child version {child.version} ({len(child.labels)} items) from '{path}' "
                               f"at {child.input_size[0]}x{child.input_size[1]} in {weight_precision(child.model)}"
                               + (", with a test-time flip" if child.test_time_flip else "")
                               + ("" if self.tutor else ", instances split by connected components (no tutor)"))

    def _serve_pin_at_start(self, choice: str) -> bool:
        """Serve the ``serve_checkpoint`` parameter's choice, else the pin left in the folder;
        False where neither is set. A choice or a pin that does not load stops the server
        (ValueError): serving the newest instead would ignore what the cell chose."""
        source = chosen_file(self.checkpoint_dir, choice) if choice else pinned_file(self.checkpoint_dir)
        if source is None:
            return False
        try:
            child = self._open_child(source)
        except CheckpointError as error:
            fix = ("choose another" if choice else
                   f"remove '{source}' to follow the trainer's newest, or set serve_checkpoint")
            raise ValueError(f"the checkpoint pinned does not load: {error}; {fix}") from None
        self._pin(source, child)  # the parameter's choice is kept as the folder's pin too
        self.get_logger().info(f"pinned to '{pinned_source(self._pinned)}': the trainer's checkpoints are not "
                               f"served until serve_checkpoint is called with an empty choice")
        return True

    def _serve_checkpoint(self, request, response):
        with self._choice_lock:
            try:
                response.message = (self._served_summary() if request.query_only
                                    else self._choose(request.checkpoint.strip()))
                response.success = True
            except (ChoiceError, CheckpointError, OSError) as error:
                response.success = False
                response.message = f"refused: {error}; {self._served_summary()}"
        model = self.model
        response.model_version = model.version if model else 0
        response.checkpoint = self._served_name(model)
        response.pinned = self._pinned is not None
        response.newest_version = self._newest_announced
        if not request.query_only:
            said = f"serve_checkpoint '{request.checkpoint.strip()}': {response.message}"
            if response.success:  # rclpy refuses one call site logging at two severities
                self.get_logger().info(said)
            else:
                self.get_logger().warning(said)
        return response

    def _choose(self, choice: str) -> str:
        """Pin the checkpoint ``choice`` names, or follow the newest for "". Raises (the served
        model left as it was) where the choice names nothing, does not load, or cannot be copied."""
        if not choice:
            return self._follow_newest()
        source = chosen_file(self.checkpoint_dir, choice)
        self._pin(source, self._open_child(source))
        return f"pinned: {self._served_summary()}"

    def _pin(self, source: Path, child: ChildModel) -> None:
        """Copy ``source`` as the folder's pin and serve ``child`` (its model) from it."""
        with self._swap_lock:
            pinned = pin(source)  # a full disk raises here, before anything is swapped
            self._pinned = pinned
            child = self._serve(child, pinned)
        self._log_serving(child, pinned)

    def _follow_newest(self) -> str:
        if self._pinned is None:
            return f"not pinned: {self._served_summary()}"
        for path in reversed(checkpoint_files(self.checkpoint_dir)):
            try:
                child = self._open_child(path)
            except CheckpointError as error:
                self.get_logger().error(f"not using checkpoint: {error}")
                continue
            break
        else:
            child = None
        with self._swap_lock:
            unpin(self.checkpoint_dir)
            self._pinned = None
            if child is not None:
                child = self._serve(child, path)
        if child is None:
            return f"following the trainer's newest; none loads yet: {self._served_summary()}"
        self._log_serving(child, path)
        return f"following the trainer's newest: {self._served_summary()}"

    def _served_name(self, model: Optional[LoadedModel]) -> str:
        if model is None:
            return ""
        return pinned_source(model.path) if model.path == self._pinned else model.path.name

    def _served_summary(self) -> str:
        model = self.model
        newest = f"the trainer's newest announced: {self._newest_announced or 'none yet'}"
        if model is None:
            return f"no child model served yet; {newest}"
        held = ", pinned" if self._pinned is not None and model.path == self._pinned else ""
        return f"serving version {model.version} from '{self._served_name(model)}'{held}; {newest}"

    def _serve(self, child: ChildModel, path: Path) -> ChildModel:
        """Swap in ``child`` as the item table has its classes (renamed, forgotten); returns what
        is served. Called under _swap_lock."""
        if self._item_table is not None:
            child = child.with_item_table(*self._item_table)
        # as the settings are now: a checkpoint opened before a retune is served after it
        child = child.with_settings(self.detection_scale, self.smoothing_sigma, self.test_time_flip, self.edge_radius)
        loaded = LoadedModel(child, self._detector_for, path)
        shapes = (child.input_size, child.test_time_flip, self.instance_split)  # the networks' input shapes
        if shapes not in self._warmed:
            # before serving, or the first requests would pay for preparing the networks for these
            # shapes; those preparations are the process's, so later children of the same need none
            loaded.detector.warm_up((640, 480))
            self._warmed.add(shapes)
        previous = self.model
        self.model = loaded  # one assignment: requests see old or new, whole
        if previous is not None:  # freed when its last request finishes; then its memory goes back
            weakref.finalize(previous, self._old_model_freed.set)
            del previous
        return child

    def _on_item_table(self, msg: ItemTable) -> None:
        labels = dict(zip((int(c) for c in msg.class_ids), msg.labels))
        forgotten = frozenset(int(c) for c in msg.forgotten_class_ids)
        with self._swap_lock:
            self._item_table = (labels, forgotten)
            current = self.model
            if current is None:
                return
            served, wanted = current.child, current.child.with_item_table(labels, forgotten)
            if (wanted.labels, wanted.forgotten) == (served.labels, served.forgotten):
                return  # a new item's turn: nothing the served model knows changed
            after = self._serve(served, current.path).labels
        changes = [f"'{label}' forgotten" if c not in after else f"'{label}' renamed '{after[c]}'"
                   for c, label in served.labels.items() if after.get(c) != label]
        if changes:
            self.get_logger().info(f"item table: {', '.join(changes)} (child version {current.version})")

    def _detector_for(self, child: ChildModel) -> InstanceDetector:
        # the detector works at the child's input size and brings labels back to the image's
        return InstanceDetector(child.probabilities_at_input_size,
                                tutor_box_finder(self.tutor, self.box_threshold) if self.tutor else None,
                                child.labels, min_pixels=self.min_pixels, mosaic=self.mosaic,
                                split=self.instance_split)

    # ------------------------------------------------------------------ settings
    def _take(self, settings: dict) -> None:
        """The live parameters' checked values (checked_settings) as the attributes read by requests."""
        self.detection_scale, self.reference_distance_m = settings["detection_scale"], settings["reference_distance_m"]
        self.smoothing_sigma, self.edge_radius = settings["smoothing_sigma"], settings["edge_radius"]
        self.test_time_flip, self.min_pixels = settings["test_time_flip"], settings["min_instance_pixels"]
        self.box_threshold, self.instance_split = settings["box_threshold"], settings["instance_split"]
        self.mosaic, self.max_pixels = settings["tutor_mosaic"], settings["max_pixels"]
        self.frame_stale_s, self.depth_sync_s = settings["frame_stale_s"], settings["depth_sync_s"]
        self.fresh_frame_wait_s = settings["fresh_frame_wait_s"]
        self.stream_rate_hz, self.region = settings["stream_rate_hz"], settings["region"]

    def _retune(self, changes: dict) -> Optional[str]:
        """Take run-time changes of live parameters (judge_parameter_changes' apply): all of one
        request, or none and the reason. The served model is rebuilt with them at once, on the
        same network (a request in flight finishes as it began), and so is every checkpoint
        served later. The tutor is loaded for the tutor_boxes split, and let go without it."""
        values = {name: self.get_parameter(name).value for name in LIVE_PARAMETERS}  # as they are until taken
        try:
            settings = checked_settings({**values, **changes})
        except ValueError as error:
            return str(error)
        tutor = self.tutor
        if settings["instance_split"] == "tutor_boxes" and tutor is None:
            try:
                tutor = TutorModel.load(self._tutor_path)
            except CheckpointError as error:
                return f"instance_split tutor_boxes needs the tutor, which does not load: {error}"
        with self._swap_lock:
            self._take(settings)
            self.tutor = tutor if settings["instance_split"] == "tutor_boxes" else None
            current = self.model
            if current is not None:
                self._serve(current.child, current.path)
        changed = ", ".join(f"{name} {values[name]} -> {value}" for name, value in changes.items())
        served = self.model
        self.get_logger().info(f"retuned: {changed}" + (
            f"; serving child version {served.version} at {served.child.input_size[0]}x{served.child.input_size[1]}"
            if served is not None else ""))
        return None

    def _on_checkpoint(self, msg: TrainerStatus) -> None:
        if not msg.checkpoint_path:
            return
        self._newest_announced = max(self._newest_announced, int(msg.model_version))
        if self._pinned is not None:  # noted (diagnostics, serve_checkpoint), not served
            return
        current = self.model
        if current is not None and msg.model_version <= current.version:
            return
        name = PurePath(msg.checkpoint_path).name
        if not CHECKPOINT_NAME.fullmatch(name):
            self.get_logger().error(f"not loading the announced checkpoint '{msg.checkpoint_path}': not a child "
                                    f"checkpoint's name (child_NNNNNN.pt)")
            return
        with self._lock:
            self._pending = (self.checkpoint_dir / name, msg.checkpoint_path, int(msg.model_version))
        self._load_wanted.set()

    def _load_loop(self) -> None:
        while not self._stop.is_set():
            if not self._load_wanted.wait(timeout=0.5):
                if self._old_model_freed.is_set():
                    self._old_model_freed.clear()
                    return_freed_memory()
                continue
            self._load_wanted.clear()
            with self._lock:
                pending, self._pending = self._pending, None
            if pending is not None:
                self._load(*pending)

    # ------------------------------------------------------------------ requests
    def _on_frame(self, msg: Image) -> None:
        with self._lock:
            self._latest_frame = (time.monotonic(), msg)
            self._frame_came.notify_all()

    def _on_depth(self, msg: Image) -> None:
        with self._lock:
            self._depth_frames.append(msg)
            self._frame_came.notify_all()

    def _on_camera_info(self, msg: CameraInfo) -> None:
        with self._lock:
            self._camera_info = msg

    def _detect(self, request, response):
        start = time.perf_counter()
        model = self.model  # this request's model, whatever is swapped in meanwhile
        try:
            targets = target_labels(request.target_labels)
            response.result, size, depth_note = self.detect(request.image, targets, float(request.min_score), model,
                                                            float(request.camera_distance_m), request.depth,
                                                            request.camera_info,
                                                            frame_not_before=stamp_seconds(request.frame_not_before),
                                                            region=_region_of(request.roi))
            response.success = True
            instances = response.result.instances
            pinned = " (pinned)" if model is not None and model.path == self._pinned else ""
            response.message = (f"{len(instances)} instance(s) by child version {response.result.model_version}"
                                f"{pinned}, its input {size[0]}x{size[1]}")
            if depth_note:
                response.message += f"; 2D only: {depth_note}"
            elif depth_note is not None and instances:
                response.message += f"; {sum(i.pick_3d_valid for i in instances)} pick(s) in 3D"
            unknown = sorted(set(targets) - set(model.child.labels.values()))
            if unknown:
                response.message += f"; not learnt: {', '.join(unknown)}"
        except (ValueError, ImageConversionError) as error:
            response.success, response.message = False, str(error)
            with self._lock:
                self.failed += 1
        except Exception as error:  # never let one request take the server down
            self.get_logger().error(f"detection failed: {type(error).__name__}: {error}")
            response.success, response.message = False, f"internal error: {type(error).__name__}: {error}"
            with self._lock:
                self.failed += 1
        self.request_rate.tick()
        with self._lock:
            self.served += 1
        self.get_logger().debug(f"request served in {1000 * (time.perf_counter() - start):.0f} ms")
        return response

    def detect(self, image_msg: Image, target_labels: list[str], min_score: float, model: Optional[LoadedModel],
               camera_distance_m: float = 0.0, depth_msg: Optional[Image] = None,
               camera_info: Optional[CameraInfo] = None, camera_frame: bool = False,
               frame_not_before: float = 0.0,
               region: Optional[tuple[int, int, int, int]] = None) -> tuple[InstanceArray, tuple[int, int],
                                                                             Optional[str]]:
        """The detections, the child's input size they were made at, and why the picks are 2D
        only ("" where they are in 3D; None where no depth was given or configured).
        ``camera_frame``: ``image_msg`` is the camera's (streaming), its depth from the topics.
        ``frame_not_before``: without an image, a camera frame stamped at or after this time
        (seconds; 0 = the latest), waited for up to fresh_frame_wait_s. ``region``: (x, y,
        width, height), the only part of the image looked at (None: the server's region)."""
        if model is None:
            raise ValueError("no child model yet: teach an item and let the trainer write a checkpoint")
        if not 0.0 <= min_score <= 1.0:
            raise ValueError(f"min_score must be in [0, 1], got {min_score:g}")
        detector, size = model.detector, model.child.input_size
        if camera_distance_m != 0.0:
            if not self.reference_distance_m:
                raise ValueError("the request gives camera_distance_m but this server has no reference_distance_m "
                                 "(the distance at which its detection_scale holds): set it, or send 0")
            scale = scale_at_distance(self.detection_scale, self.reference_distance_m, camera_distance_m)
            detector, size = model.detector_at(scale)
        if not _has_pixels(image_msg):
            if depth_msg is not None and _has_pixels(depth_msg):
                raise DepthError("the request gives depth but no image: send the image it is registered to, "
                                 "or neither (the server's depth_topic is then used)")
            if not self.camera:
                raise ValueError("the request has no image and no camera is configured")
            deadline = time.monotonic() + self.fresh_frame_wait_s if frame_not_before else None
            image_msg, camera_frame = self._camera_frame(frame_not_before, deadline), True
        else:
            deadline = None
        if camera_frame:
            depth, depth_note = self._depth_from_topics(image_msg, deadline)
        else:
            depth, depth_note = self._depth_from_request(depth_msg, camera_info, image_msg)
        image = rgb_from_msg(image_msg, self.max_pixels)
        region = region or self.region
        if region is None:
            detection = detector.detect(image, target_labels or None, min_score)
        else:  # the child sees the region at the scale it would see the whole image at
            frame_size = (image.shape[1], image.shape[0])
            x, y, w, h = check_region(region, frame_size)
            detector, size = model.detector_of_size(region_input_size(size, frame_size, (w, h)))
            detection = placed_in_frame(detector.detect(image[y:y + h, x:x + w], target_labels or None, min_score),
                                        x, y, frame_size)
        surfaces = None if depth is None else surface_picks(detection.instances, detection.instance_labels, *depth)
        return instance_array_msg(detection, image_msg.header, model.version, surfaces), size, depth_note

    def _depth_from_request(self, depth_msg: Optional[Image], camera_info: Optional[CameraInfo],
                            image_msg: Image):
        """((depth in metres, camera), "") from a request's depth and camera_info, (None, None)
        where it gave none; DepthError (the request refused: the caller's mistake, said at once)
        for depth that cannot be used."""
        if depth_msg is None or not _has_pixels(depth_msg):
            return None, None
        if camera_info is None or not any(camera_info.k):
            raise DepthError("the request's depth needs its camera_info (the camera's K) to place picks in 3D")
        return _registered_depth(depth_msg, camera_info, image_msg, self.max_pixels), ""

    def _camera_frame(self, not_before: float, deadline: Optional[float]) -> Image:
        """The camera's latest frame, no older than frame_stale_s; or, with ``not_before``, the
        first stamped at or after it, waited for until ``deadline`` (time.monotonic()). A
        ValueError says why there is none."""
        with self._lock:
            while not_before:
                latest = self._latest_frame
                if latest is not None and stamp_seconds(latest[1].header.stamp) >= not_before:
                    return latest[1]
                if self._stop.is_set() or not self._frame_came.wait(max(0.0, deadline - time.monotonic())):
                    seen = ("no frame has come" if latest is None else
                            f"the latest is stamped {stamp_seconds(latest[1].header.stamp):.3f}")
                    raise ValueError(f"no '{self.camera}' frame stamped at or after {not_before:.3f} came within "
                                     f"{self.fresh_frame_wait_s:g} s (fresh_frame_wait_s; {seen})")
            latest = self._latest_frame
        if latest is None:
            raise ValueError(f"the request has no image and no frame has come from '{self.camera}'")
        age = time.monotonic() - latest[0]
        if age > self.frame_stale_s:
            raise ValueError(f"the request has no image and the latest '{self.camera}' frame is {age:.1f} s old "
                             f"(stale)")
        return latest[1]

    def _depth_from_topics(self, image_msg: Image, deadline: Optional[float] = None):
        """The depth frame nearest ``image_msg`` in time and the latest camera_info, as
        ((depth in metres, camera), ""), or (None, why not); (None, None) with no depth_topic.
        With a ``deadline`` (time.monotonic()), a depth frame within depth_sync_s of the image
        is waited for until then (a fresh frame's depth may come just after it)."""
        if not self.depth_topic:
            return None, None
        stamp = stamp_seconds(image_msg.header.stamp)
        with self._lock:
            while deadline is not None and not self._stop.is_set() and not any(
                    abs(stamp_seconds(frame.header.stamp) - stamp) <= self.depth_sync_s for frame in self._depth_frames):
                if not self._frame_came.wait(max(0.0, deadline - time.monotonic())):
                    break
            frames, info = list(self._depth_frames), self._camera_info
        if not frames:
            return None, f"no depth frame has come on '{self.depth_topic}'"
        if info is None:
            return None, f"no camera_info has come on '{self.camera_info_topic}'"
        nearest = min(frames, key=lambda frame: abs(stamp_seconds(frame.header.stamp) - stamp))
        apart = abs(stamp_seconds(nearest.header.stamp) - stamp)
        if apart > self.depth_sync_s:
            return None, (f"no depth frame within {self.depth_sync_s:g} s of the colour frame (the nearest is "
                          f"{apart:.3f} s apart)")
        try:
            return _registered_depth(nearest, info, image_msg, self.max_pixels), ""
        except DepthError as error:
            return None, str(error)

    def _stream_loop(self) -> None:
        last_stamp = None
        while not self._stop.wait(1.0 / self.stream_rate_hz):  # read each time: it is live
            with self._lock:
                latest = self._latest_frame
            model = self.model
            if latest is None or latest[1].header.stamp == last_stamp or model is None:
                continue
            last_stamp = latest[1].header.stamp
            try:
                result, _, _ = self.detect(latest[1], [], 0.0, model, camera_frame=True)
            except Exception as error:
                self.get_logger().warning(f"streaming detection failed: {error}", throttle_duration_sec=5.0)
                continue
            self.detections_pub.publish(result)
            if self.picks_pub is not None:
                self.picks_pub.publish(pick_poses(result))
            if self.overlay_pub.get_subscription_count():
                from ..image_conversion import image_msg_to_array

                image = rgb_from_msg(latest[1], self.max_pixels)
                labels = image_msg_to_array(result.class_labels)
                boxes = [(i.class_id, (i.x, i.y, i.width, i.height)) for i in result.instances]
                picks = [(i.pick_x, i.pick_y, i.pick_clearance_px) for i in result.instances]
                self.overlay_pub.publish(array_to_image_msg(overlay(image, labels, model.child.labels, boxes, picks),
                                                            "rgb8", latest[1].header))

    def _health(self):
        model = self.model
        with self._lock:
            latest = self._latest_frame
            values = {"requests": self.served, "failed": self.failed, "requests per s": self.request_rate.rate(),
                      "model version": model.version if model else 0,
                      "pinned": pinned_source(self._pinned) if self._pinned is not None else "no",
                      "newest version announced": self._newest_announced}
            depth = self._depth_frames[-1] if self._depth_frames else None
        if latest is not None:
            values["frame age s"] = time.monotonic() - latest[0]
        if self.depth_topic and latest is not None:  # pairing needs a lag within depth_sync_s
            values["depth lag s"] = ("no depth frame" if depth is None else
                                     stamp_seconds(latest[1].header.stamp) - stamp_seconds(depth.header.stamp))
        if model is None:
            return Diagnostics.WARN, "no child model yet", values
        if self.camera and (latest is None or time.monotonic() - latest[0] > self.frame_stale_s):
            return Diagnostics.WARN, f"camera '{self.camera}' is stale", values
        if self._pinned is not None:
            return Diagnostics.OK, f"serving pinned version {model.version}", values
        return Diagnostics.OK, f"serving version {model.version}", values

    def destroy_node(self):
        self._stop.set()
        with self._lock:
            self._frame_came.notify_all()  # requests waiting for a frame give up now
        self._load_wanted.set()
        self._loader.join(timeout=5.0)
        if self._streamer is not None:
            self._streamer.join(timeout=5.0)
        return super().destroy_node()


def pick_poses(result: InstanceArray) -> PoseArray:
    """The 3D picks of a detection as suction tool poses (z into the surface), in its frame."""
    poses = PoseArray(header=result.header)
    for instance in result.instances:
        if instance.pick_3d_valid:
            normal = instance.pick_normal
            x, y, z, w = approach_orientation((normal.x, normal.y, normal.z))
            pose = Pose(position=instance.pick_position)
            pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = x, y, z, w
            poses.poses.append(pose)
    return poses


def _region_of(roi) -> Optional[tuple[int, int, int, int]]:
    """A request's roi (sensor_msgs/RegionOfInterest) as (x, y, width, height); None where it
    gives none (width = height = 0)."""
    if roi.width == 0 and roi.height == 0:
        return None
    return int(roi.x_offset), int(roi.y_offset), int(roi.width), int(roi.height)


def _has_pixels(msg: Image) -> bool:
    return not (msg.width == 0 and msg.height == 0 and len(msg.data) == 0)


def _registered_depth(depth_msg: Image, info: CameraInfo, image_msg: Image,
                      max_pixels: int) -> tuple[np.ndarray, PinholeCamera]:
    """(depth in metres, camera) for the colour image ``image_msg``; DepthError saying why where
    the depth cannot be read or is not registered to it."""
    try:
        depth = depth_in_metres(image_msg_to_array(depth_msg, max_pixels), depth_msg.encoding)
    except ImageConversionError as error:
        raise DepthError(f"depth image: {error}") from None
    camera = PinholeCamera.from_camera_info(info.width, info.height, info.k, info.d, info.distortion_model)
    check_registered(depth, camera, (image_msg.width, image_msg.height))
    return depth, camera


def main(args=None) -> None:
    # a request waiting for a fresh frame holds an executor thread: with one thread per core (the
    # default) two of them would leave none to take the camera's frames in
    run_node(DetectionServer, "detection_server", args, threads=8)


if __name__ == "__main__":
    main()
