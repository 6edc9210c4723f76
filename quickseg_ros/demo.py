"""The main job on the embedded default: replay the sample recording through the five
camera drivers, report what they published, and let the shipped tutor label what arrived.

    quickseg_demo [--speed X] [--timeout S] [--report DIR]

The drivers run in their own process (``camera_drivers``), as on a cell; this process
subscribes to every camera like a downstream node would, checks what arrives, keeps one
frame per camera and item turn, and writes the tutor's labels of them as overlay PNGs with
their IoU against the recording's exact masks.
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
    def __init__(self, cameras, keep_step: int, steps: int):
        super().__init__("quickseg_demo_monitor")
        self.lock = threading.Lock()
        self.tallies = {camera: CameraTally() for camera in cameras}
        self.keep_step, self.steps = keep_step, steps
        self.kept: dict[tuple[str, int], Image] = {}  # (camera, item turn) -> the frame at keep_step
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
            if tally.frames % self.steps == self.keep_step:
                self.kept[(camera, tally.frames // self.steps)] = msg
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
    parser.add_argument("--report", type=Path, default=Path("reports") / "demo", help="folder for the report")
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
    monitor = CameraMonitor(recording.cameras, keep_step=4, steps=recording.steps_per_revolution)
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
    label_received_frames(recording, monitor.kept, options.report)
    sys.exit(0 if all_ok else 1)


def label_received_frames(recording, kept: dict, report: Path) -> None:
    """The shipped tutor labels one received frame per camera and item turn: overlays and IoU."""
    import cv2
    import numpy as np

    from .annotator import Annotator
    from .image_conversion import image_msg_to_array, to_rgb
    from .tutor import SHIPPED_TUTOR, TutorModel
    from .tutor_eval import iou

    annotator = Annotator(TutorModel.load(SHIPPED_TUTOR))
    report.mkdir(parents=True, exist_ok=True)
    print("\ntutor labels of the received frames (platform step 4 of each turn), shipped tutor trained on known items:")
    print(f"{'item':<24} {'split':<6} {'mask IoU':>9} {'accepted':>9}")
    for turn, item in enumerate(recording.items):
        frames = [(camera, kept[(camera, turn)]) for camera in recording.cameras if (camera, turn) in kept]
        if not frames:
            continue
        images = [to_rgb(image_msg_to_array(msg), msg.encoding) for _, msg in frames]
        tiles, ious, accepted = [], [], 0
        for (camera, _), image, annotation in zip(frames, images, annotator.annotate(images)):
            predicted = annotation.fused.mask > 0
            truth_path = recording.mask(camera, item, recording.images(camera, item)[4])
            if truth_path is not None:
                ious.append(iou(predicted, cv2.imread(str(truth_path), cv2.IMREAD_GRAYSCALE) > 127))
            accepted += annotation.accepted
            overlay = image.copy()
            overlay[predicted] = (0.45 * overlay[predicted] + (0, 140, 0)).astype(np.uint8)
            if annotation.final_box is not None:
                x, y, w, h = annotation.final_box
                cv2.rectangle(overlay, (x, y), (x + w - 1, y + h - 1), (255, 0, 0), 2)
            cv2.putText(overlay, f"{camera} {'ok' if annotation.accepted else 'rejected'}", (8, 24),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 0, 0), 2)
            tiles.append(cv2.resize(overlay, (320, 240), interpolation=cv2.INTER_AREA))
        path = report / f"tutor_{turn:02d}_{item.label}.png"
        cv2.imwrite(str(path), cv2.cvtColor(np.hstack(tiles), cv2.COLOR_RGB2BGR))
        mean_iou = f"{100 * np.mean(ious):.1f}" if ious else "-"
        print(f"{item.label:<24} {item.split:<6} {mean_iou:>9} {accepted:>5}/{len(frames)}")
    print(f"\nreport: overlays of the tutor's labels in {report.resolve()}")


if __name__ == "__main__":
    main()
