"""The main job on the embedded default: replay the sample recording through the five
camera drivers and report what they published.

    quickseg_demo [--speed X] [--timeout S]

The drivers run in their own process (``camera_drivers``), as on a cell; this process
subscribes to every camera like a downstream node would and checks what arrives.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image

from .paths import config_file
from .progress import Progress
from .recording import SAMPLE_RECORDING, load_recording
from .ros_helpers import use_shipped_dds_profile


@dataclass
class CameraTally:
    frames: int = 0
    encodings: set = field(default_factory=set)
    sizes: set = field(default_factory=set)
    first_stamp: float = 0.0
    last_stamp: float = 0.0
    stamps_monotonic: bool = True


class CameraMonitor(Node):
    def __init__(self, cameras):
        super().__init__("quickseg_demo_monitor")
        self.lock = threading.Lock()
        self.tallies = {camera: CameraTally() for camera in cameras}
        for camera in cameras:
            self.create_subscription(Image, f"/{camera}/image_raw",
                                     lambda msg, c=camera: self._on_image(c, msg),
                                     QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT))

    def _on_image(self, camera: str, msg: Image) -> None:
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        with self.lock:
            tally = self.tallies[camera]
            if tally.frames == 0:
                tally.first_stamp = stamp
            elif stamp <= tally.last_stamp:
                tally.stamps_monotonic = False
            tally.last_stamp = stamp
            tally.frames += 1
            tally.encodings.add(msg.encoding)
            tally.sizes.add(f"{msg.width}x{msg.height}")

    def received(self) -> int:
        with self.lock:
            return sum(t.frames for t in self.tallies.values())


def executable(name: str) -> str:
    found = shutil.which(name, path=str(Path(sys.executable).parent)) or shutil.which(name)
    if not found:
        raise SystemExit(f"quickseg_demo: executable '{name}' not found; run `make env` first")
    return found


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="quickseg_demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--speed", type=float, default=5.0,
                        help="platform speed relative to the paper's 10 s revolution (default 5)")
    parser.add_argument("--timeout", type=float, default=0.0, help="give up after S seconds (0 = automatic)")
    options = parser.parse_args(argv)

    recording = load_recording(SAMPLE_RECORDING)
    per_camera = recording.frames_per_camera
    rate_hz = options.speed * recording.steps_per_revolution / recording.revolution_s
    expected_s = per_camera / rate_hz
    timeout = options.timeout or expected_s * 1.5 + 30.0
    print(f"quickseg demo: replaying the sample recording ({len(recording.items)} items x "
          f"{len(recording.cameras)} cameras x {recording.steps_per_revolution} steps = "
          f"{per_camera * len(recording.cameras)} frames) at {rate_hz:g} frames/s per camera, "
          f"about {expected_s:.0f} s", flush=True)

    use_shipped_dds_profile()
    rclpy.init()
    monitor = CameraMonitor(recording.cameras)
    executor = SingleThreadedExecutor()
    executor.add_node(monitor)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()

    drivers = subprocess.Popen(
        [executable("camera_drivers"), "--cameras", *recording.cameras, "--ros-args",
         "--params-file", str(config_file("cameras.yaml")), "-p", f"rate_hz:={rate_hz}",
         "-p", "wait_for_subscribers_s:=10.0",
         "--log-level", "warn"], env=os.environ.copy())
    total = per_camera * len(recording.cameras)
    progress = Progress("replay", total, "frames")
    deadline = time.monotonic() + timeout
    last_change, last_count = time.monotonic(), 0
    try:
        while time.monotonic() < deadline and drivers.poll() is None:
            count = monitor.received()
            if count != last_count:
                last_change, last_count = time.monotonic(), count
            progress.update(count)
            if count >= total or (count and time.monotonic() - last_change > 10.0):
                break
            time.sleep(0.2)
        progress.update(monitor.received(), force=True)
    finally:
        if drivers.poll() is None:
            drivers.send_signal(signal.SIGINT)
            try:
                drivers.wait(timeout=10)
            except subprocess.TimeoutExpired:
                drivers.kill()
        executor.shutdown(timeout_sec=1)
        spinner.join(timeout=5)
        monitor.destroy_node()
        rclpy.try_shutdown()

    print()
    print(f"{'topic':<18} {'frames':>8} {'of':>5}  {'encoding':<9} {'size':<9} {'rate Hz':>8}  stamps")
    all_ok = True
    for camera, tally in monitor.tallies.items():
        span = tally.last_stamp - tally.first_stamp
        rate = (tally.frames - 1) / span if tally.frames > 1 and span > 0 else 0.0
        ok = tally.frames == per_camera and tally.stamps_monotonic
        all_ok &= ok
        print(f"/{camera}/image_raw  {tally.frames:>8} {per_camera:>5}  {','.join(sorted(tally.encodings)):<9} "
              f"{','.join(sorted(tally.sizes)):<9} {rate:>8.2f}  "
              f"{'increasing' if tally.stamps_monotonic else 'NOT increasing'}")
    print()
    print("items shown on the platform, in order: " + ", ".join(f"{i.label} ({i.split})" for i in recording.items))
    print("every frame received, stamps increasing" if all_ok else
          "some frames were not received (sensor-data QoS is best effort) or stamps went backwards")
    sys.exit(0 if all_ok else 1)


if __name__ == "__main__":
    main()
