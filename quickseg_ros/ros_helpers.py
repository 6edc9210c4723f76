"""Small ROS-side helpers shared by the nodes: message types by name, QoS, CameraInfo, and the
shell tools' service calls."""
from __future__ import annotations

import importlib
import os
import re
import sys
from typing import Callable, Optional, Sequence

import rclpy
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


def sensor_qos(depth: int = 5) -> QoSProfile:
    """Sensor-data QoS (best effort, volatile) keeping ``depth`` samples: a reader deeper than
    its default 5 loses no frame of a burst while its executor is busy."""
    return QoSProfile(depth=max(5, depth), reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)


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


# How often a spinning executor looks at its context. rclpy's C++ signal handler wakes the
# executor first and shuts the context down after, without the Python on_shutdown callbacks:
# an executor that wakes in between sees a live context, waits again with no timeout, and
# sleeps through the shutdown (a camera driver did so in CI, publishing into the dead
# context until it was killed).
SHUTDOWN_POLL_S = 0.25


def spin_until_shutdown(executor) -> None:
    """Spin until Ctrl-C or SIGTERM (rclpy's default handlers turn both into a shutdown),
    or until the executor's context is shut down by anyone."""
    from rclpy._rclpy_pybind11 import RCLError

    try:
        # the loop of Executor.spin(), with a timeout on each wait
        while executor.context.ok() and not executor._is_shutdown:
            executor.spin_once(timeout_sec=SHUTDOWN_POLL_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        # A signal that lands between two waits shuts the context down before the executor
        # builds its next wait set: rclpy raises "context is not valid" instead of
        # ExternalShutdownException (seen once in CI from bag_record). A shutdown all the same.
        if executor.context.ok():
            raise


def prepare_dds() -> None:
    """Set this process up for Fast DDS before rclpy.init(): the shipped profile, and the
    shared memory of killed participants freed (see remove_zombie_shm_segments)."""
    use_shipped_dds_profile()
    remove_zombie_shm_segments()


class ShellService:
    """One service of the graph, for the shell tools (quickseg_items, quickseg_detect): waits up
    to ``timeout`` s for it, else says which node to start and exits with status 2, the tools'
    "no server answering"; ``call`` does the same when an answer does not come."""

    def __init__(self, node, srv_type, name: str, tool: str, server: str, timeout: float):
        self.node, self.tool, self.client = node, tool, node.create_client(srv_type, name)
        self.full_name = node.resolve_service_name(name)
        if not self.client.wait_for_service(timeout_sec=timeout):
            print(f"{tool}: no {self.full_name} service within {timeout:g} s: is the {server} running?",
                  file=sys.stderr)
            sys.exit(2)

    def call(self, request, timeout: float, about: str = ""):
        future = self.client.call_async(request)
        rclpy.spin_until_future_complete(self.node, future, timeout_sec=timeout)
        if not future.done():
            print(f"{self.tool}: {self.full_name} did not answer{about}", file=sys.stderr)
            sys.exit(2)
        return future.result()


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


_SHM_SEGMENT_LOCK = re.compile(r"^fastrtps_[0-9a-f]{16}_el$")  # Fast DDS 2.x, one per participant


def remove_zombie_shm_segments(shm_dir: str = "/dev/shm", min_age_s: float = 30.0) -> tuple[int, int]:
    """Delete the Fast DDS shared-memory segments of processes that died without closing them.

    Each participant maps a segment (32 MB with the shipped profile) and holds an flock on its
    ``_el`` file for life; a node killed by SIGKILL or the OOM killer leaves both behind, in RAM,
    for ever (a fault-test run here left 1.5 GB). A lock file that is old and that nobody holds
    belongs to a dead process. Segments younger than ``min_age_s`` are left alone: their owner
    may be about to lock them. Returns (segments removed, bytes freed).
    """
    import fcntl
    import time

    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        return 0, 0
    removed = freed = 0
    try:
        names = os.listdir(shm_dir)
    except OSError:
        return 0, 0
    for name in names:
        if not _SHM_SEGMENT_LOCK.match(name):
            continue
        lock_path, segment_path = os.path.join(shm_dir, name), os.path.join(shm_dir, name[:-3])
        try:
            if time.time() - os.stat(lock_path).st_mtime < min_age_s:
                continue
            with open(lock_path, "rb") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # OSError: its owner is alive
                try:
                    size = os.stat(segment_path).st_size
                    os.remove(segment_path)
                except FileNotFoundError:
                    size = 0
                os.remove(lock_path)
        except OSError:
            continue  # alive, or gone meanwhile, or not ours to delete
        removed, freed = removed + 1, freed + size
    return removed, freed


def declare(node, name: str, default, description: str):
    """Declare a parameter with its description (shown by `ros2 param describe`) and return its value."""
    from rcl_interfaces.msg import ParameterDescriptor

    return node.declare_parameter(name, default, ParameterDescriptor(description=description)).value


# Parameters that rclpy itself declares and handles (use_sim_time switches the node's clock)
ROS_OWN_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})


def judge_parameter_changes(node, live: Sequence[str] = (), apply: Optional[Callable[[dict], Optional[str]]] = None
                            ) -> None:
    """Answer run-time changes of the node's parameters (`ros2 param set`, a parameter client):
    rclpy accepts every declared one, but these nodes read theirs at start, so a change would be
    taken and do nothing. Each change is refused with that reason (a set to the value a parameter
    has already passes), except the ``live`` ones, which go to
    ``apply({name: value})``: it returns None once they are taken (all of one request, or none),
    else the reason they are refused. Call at the end of __init__, after the node's own sets."""
    from rcl_interfaces.msg import SetParametersResult

    judged = {name for name in node.list_parameters([], 0).names if name not in ROS_OWN_PARAMETERS}

    def unchanged(parameter) -> bool:  # a file of parameters loaded again sets them all to what they are
        now, new = node.get_parameter(parameter.name).value, parameter.value
        listed = not isinstance(now, (str, bytes)) and hasattr(now, "__len__")
        return list(now) == list(new) if listed and hasattr(new, "__len__") else now == new

    def on_set(parameters) -> SetParametersResult:
        changes = {p.name: p.value for p in parameters if p.name in judged and not unchanged(p)}
        start_only = sorted(set(changes) - set(live))
        if start_only:
            return SetParametersResult(successful=False, reason=(
                f"{', '.join(start_only)}: read at start; restart {node.get_name()} with the new value"
                + (f" (at run time it takes {', '.join(live)})" if live else "")))
        reason = apply(changes) if changes and apply else None
        return SetParametersResult(successful=reason is None, reason=reason or "")

    node.add_on_set_parameters_callback(on_set)


class Diagnostics:
    """Publishes the node's health on /diagnostics (diagnostic_msgs/DiagnosticArray) about once a
    second, as diagnostic_updater does: ``check()`` returns (level, message, {key: value}),
    level one of OK, WARN, ERROR, STALE."""

    OK, WARN, ERROR, STALE = 0, 1, 2, 3

    def __init__(self, node, check, period_s: float = 1.0, hardware_id: str = "quickseg"):
        from diagnostic_msgs.msg import DiagnosticArray

        self.node, self.check, self.hardware_id = node, check, hardware_id
        self.publisher = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.timer = node.create_timer(period_s, self.publish)

    def publish(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        try:
            level, message, values = self.check()
        except Exception as error:  # a broken check must still say something
            level, message, values = self.ERROR, f"diagnostic check failed: {error}", {}
        status = DiagnosticStatus(level=bytes([level]), name=f"{self.node.get_name()}: health", message=message,
                                  hardware_id=self.hardware_id,
                                  values=[KeyValue(key=str(k), value=_format_value(v)) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.node.get_clock().now().to_msg()
        self.publisher.publish(array)


def _format_value(value) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value)


class RateMeter:
    """Events per second over a sliding window (thread-safe enough for counters read at 1 Hz)."""

    def __init__(self, window_s: float = 5.0):
        import collections

        self.window_s = window_s
        self._times = collections.deque()

    def tick(self, count: int = 1) -> None:
        import time

        now = time.monotonic()
        for _ in range(count):
            self._times.append(now)
        self._trim(now)

    def rate(self) -> float:
        import time

        now = time.monotonic()
        self._trim(now)
        return len(self._times) / self.window_s

    def _trim(self, now: float) -> None:
        while self._times and self._times[0] < now - self.window_s:
            self._times.popleft()


# Room for a final checkpoint, and under the 20 s after which quickseg_bringup SIGKILLs a node
# (SIGTERM at 15 s does nothing to a node already shutting down)
SHUTDOWN_WATCHDOG_S = 18.0


def arm_shutdown_watchdog(name: str, seconds: float = SHUTDOWN_WATCHDOG_S) -> None:
    """A node that does not get out within ``seconds`` of its shutdown prints every thread's
    stack and exits with code 1, instead of hanging until whoever stopped it SIGKILLs it with
    nothing in its log. faulthandler's watchdog is a C thread: it fires even if a stuck
    thread holds the GIL."""
    import faulthandler
    import sys

    print(f"{name}: shutting down", file=sys.stderr, flush=True)
    faulthandler.dump_traceback_later(seconds, exit=True, file=sys.stderr)


def run_node(factory, name: str, args=None, threads: Optional[int] = None) -> None:
    """Init, build the node (exit 2 with the reason on bad configuration), spin until
    SIGINT/SIGTERM on ``threads`` executor threads (default one per core), clean up."""
    import sys

    import rclpy

    prepare_dds()
    rclpy.init(args=args)
    try:
        node = factory()
    except (ValueError, RuntimeError, OSError) as error:  # bad parameters, a refused checkpoint or store
        print(f"{name}: {error}", file=sys.stderr)
        rclpy.try_shutdown()
        sys.exit(2)
    from rclpy.executors import MultiThreadedExecutor

    executor = MultiThreadedExecutor(num_threads=threads)
    executor.add_node(node)
    spin_until_shutdown(executor)
    arm_shutdown_watchdog(name)
    node.destroy_node()
    rclpy.try_shutdown()
    executor.shutdown(timeout_sec=SHUTDOWN_WATCHDOG_S / 2)
