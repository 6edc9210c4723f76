"""Shared fixtures: a real ROS 2 graph on this machine, isolated from other test runs."""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

# One DDS domain per test run, traffic kept on this machine; set before rclpy creates anything
# so that child processes inherit it too.
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

from quickseg_ros.ros_helpers import prepare_dds  # noqa: E402

prepare_dds()  # also frees the shared memory of nodes the fault tests SIGKILLed

import rclpy  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402

BIN_DIR = Path(sys.executable).parent


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


def eta_seconds(line: str) -> int:
    """The ETA of a progress line ("ETA 5s", "ETA 1m05s", "ETA 2h03m") in seconds."""
    hours, minutes, seconds = re.search(r"ETA (?:(\d+)h)?(?:(\d+)m)?(?:(\d+)s)?", line).groups()
    return 3600 * int(hours or 0) + 60 * int(minutes or 0) + int(seconds or 0)


class RosGraph:
    """An rclpy context with a multithreaded executor spinning in the background."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
        self.nodes = []
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def node(self, name: str):
        return self.add(rclpy.create_node(name, context=self.context))

    def close(self):
        for node in reversed(self.nodes):
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown(timeout_sec=2)
        self._thread.join(timeout=5)
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def ros():
    graph = RosGraph()
    yield graph
    graph.close()


class Processes:
    """Executables of the package started as real processes; all stopped at teardown."""

    def __init__(self):
        self.running = []

    def start(self, executable: str, *args: str, **kwargs) -> subprocess.Popen:
        path = BIN_DIR / executable
        assert path.exists(), f"{executable} is not installed in {BIN_DIR}"
        process = subprocess.Popen([str(path), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                   text=True, **kwargs)
        self.running.append(process)
        return process

    @staticmethod
    def stop(process: subprocess.Popen, timeout: float = 15.0) -> str:
        """SIGINT, as Ctrl-C would; returns everything the process printed."""
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        try:
            output, _ = process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            output, _ = process.communicate()
            raise AssertionError(f"{process.args[0]} ignored SIGINT:\n{output}")
        return output

    def close(self):
        for process in self.running:
            if process.poll() is None:
                process.kill()
                process.communicate()


@pytest.fixture
def processes():
    procs = Processes()
    yield procs
    procs.close()


def numbered_image(index: int, width: int = 64, height: int = 48) -> np.ndarray:
    """A BGR image whose content tells its index (JPEG-proof: large flat blocks)."""
    image = np.zeros((height, width, 3), np.uint8)
    image[:, :, 0] = 20 * (index % 10)
    image[:, :, 1] = 20 * (index // 10 % 10)
    image[: height // 2, : width // 2, 2] = 255
    return image


def make_image_folder(folder: Path, count: int, start: int = 0, ext: str = ".png") -> list[np.ndarray]:
    """PNG frames (lossless, so replays can be compared exactly) named 1..count without zero
    padding, which only a natural sort puts in the right order."""
    folder.mkdir(parents=True, exist_ok=True)
    images = []
    for i in range(count):
        image = numbered_image(start + i)
        cv2.imwrite(str(folder / f"frame_{i + 1}{ext}"), image)
        images.append(image)
    return images


@pytest.fixture
def image_folder(tmp_path):
    images = make_image_folder(tmp_path / "frames", 12)
    return tmp_path / "frames", images


def have_executable(name: str) -> bool:
    return (BIN_DIR / name).exists() or shutil.which(name) is not None


def call_service(client, request, timeout: float = 30.0):
    """Call a service from the test thread while the graph's executor spins in the background."""
    assert client.wait_for_service(timeout_sec=timeout), f"service {client.srv_name} not available"
    future = client.call_async(request)
    assert wait_until(future.done, timeout=timeout), f"service {client.srv_name} did not answer in {timeout} s"
    return future.result()
