"""The main job on the embedded default: the whole cell learns the sample items online, then
finds them in cluttered totes.

    quickseg_demo [--minutes 15] [--speed 5] [--scenes 30] [--report reports/demo] [--mode processes]

1. Brings up the graph (``quickseg_bringup``'s processes: five camera drivers replaying the
   sample recording one frame per platform step, tutor annotator, clutter generator, child
   trainer, detection server) with a fresh item store and checkpoint folder in the report.
2. Acts as the cell: for each item of the recording, calls ``teach_item`` when its turn comes
   on the platform, steps the platform through one revolution (12 steps, five cameras each),
   and stops teaching. Training runs from the first labelled image on, while later items are
   still being taught (online learning).
3. Lets the graph learn for ``--minutes`` in all (default 15 on 2 cores), showing phase, items
   taught, images/s and the time left.
4. Asks the trainer for a checkpoint, waits until the detection server serves it, and calls
   ``detect_instances`` on the shipped rendered tote scenes of the taught items, scoring them
   against their exact masks.
5. Writes the report folder: detection overlays, the tutor's labels of each item, the training
   curve (loss and validation mIoU against time), a per-item IoU table (also printed) and
   metrics.json; ends by printing where it is.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import UInt32
from std_srvs.srv import Trigger

from quickseg_msgs.msg import AnnotatedImage, TrainerStatus
from quickseg_msgs.srv import DetectInstances, TeachItem

from .bringup import ProcessGraph, parse_override
from .child_eval import (PICK_OUTCOMES, Confusion, PredictedInstance, asked_items, average_precision_50,
                         load_rendered_clutter, overlay, pick_outcome)
from .image_conversion import array_to_image_msg, image_msg_to_array, to_rgb
from .plots import save_panels
from .progress import Progress
from .recording import SAMPLE_RECORDING, load_recording
from .ros_helpers import latched_qos, prepare_dds, reliable_qos, sensor_qos
from .tutor_eval import iou


class Cell(Node):
    """The main job's side of the graph: platform, teaching, detection requests, monitoring."""

    def __init__(self, cameras, **node_options):
        super().__init__("quickseg_main_job", **node_options)
        self.lock = threading.Lock()
        self.step_pub = self.create_publisher(UInt32, "/platform/step", reliable_qos(50))
        self.teach = self.create_client(TeachItem, "/teach_item")
        self.detect = self.create_client(DetectInstances, "/detect_instances")
        self.save = self.create_client(Trigger, "/child_trainer/save_checkpoint")
        self.frames = {c: [] for c in cameras}  # camera -> stamps of received frames, in order
        self.annotated: dict[str, list[AnnotatedImage]] = {}
        self.status: list[tuple[float, TrainerStatus]] = []
        self.checkpoint: TrainerStatus | None = None
        self.start = time.monotonic()
        # frames are matched to their recorded views by arrival order, so a lost one would shift
        # the rest: a revolution of depth, as the annotator keeps
        self._frame_subscriptions = {
            camera: self.create_subscription(Image, f"/{camera}/image_raw", lambda m, c=camera: self._on_frame(c, m),
                                             sensor_qos(12))
            for camera in cameras}
        self.create_subscription(AnnotatedImage, "/annotated_images", self._on_annotated, reliable_qos(100))
        self.create_subscription(TrainerStatus, "/child_trainer/status", self._on_status, reliable_qos(10))
        self.create_subscription(TrainerStatus, "/child_trainer/checkpoint", self._on_checkpoint, latched_qos())
        self.annotator_health: dict[str, str] = {}  # the annotator's latest diagnostics values
        self.driver_health: dict[str, dict[str, str]] = {}  # camera -> its driver's latest diagnostics values
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)

    def _on_frame(self, camera, msg):
        with self.lock:
            self.frames[camera].append((msg.header.stamp.sec, msg.header.stamp.nanosec))

    def _on_annotated(self, msg):
        with self.lock:
            self.annotated.setdefault(msg.label, []).append(msg)

    def _on_status(self, msg):
        with self.lock:
            self.status.append((time.monotonic() - self.start, msg))

    def _on_checkpoint(self, msg):
        with self.lock:
            self.checkpoint = msg

    def _on_diagnostics(self, msg):
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if status.name.startswith("tutor_annotator"):
                with self.lock:
                    self.annotator_health = values
            elif "camera" in values and "image subscribers" in values:  # a camera driver
                with self.lock:
                    self.driver_health[values["camera"]] = values

    def frames_would_arrive(self, cameras) -> bool:
        """Whether a frame published now by every camera would reach the annotator and this job:
        discovery has matched both sides. The annotator's subscriptions have matched their
        camera's publisher (its diagnostics), and each driver's publisher has matched every
        reader the graph shows on its topic, the annotator's among them (the driver's
        diagnostics). Seeing the annotator's subscription in the graph is not enough: best-effort
        frames sent before the driver has matched it are lost (the first steps of a turn were)."""
        with self.lock:
            annotator, drivers = dict(self.annotator_health), dict(self.driver_health)
        for camera in cameras:
            readers = self.get_subscriptions_info_by_topic(f"/{camera}/image_raw")
            if not any(reader.node_name == "tutor_annotator" for reader in readers):
                return False
            if self._frame_subscriptions[camera].get_publisher_count() < 1:  # this job's own count of frames
                return False
            try:
                if int(annotator.get(f"publishers {camera}", "0")) < 1 or \
                        int(drivers.get(camera, {}).get("image subscribers", "0")) < len(readers):
                    return False
            except ValueError:
                return False
        return True

    def frames_received(self) -> int:
        with self.lock:
            return sum(len(v) for v in self.frames.values())

    def annotated_count(self, label: str) -> int:
        with self.lock:
            return len(self.annotated.get(label, []))

    def latest_status(self) -> TrainerStatus | None:
        with self.lock:
            return self.status[-1][1] if self.status else None

    def call(self, client, request, timeout: float = 30.0):
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.01)
        if not future.done():
            future.cancel()
            raise TimeoutError(f"{client.srv_name} did not answer within {timeout:g} s")
        return future.result()


def wait_for(predicate, timeout: float, what: str, graph: ProcessGraph | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if graph is not None and graph.exited():
            raise RuntimeError(f"while waiting for {what}: {graph.exited()} exited; log:\n"
                               + "\n".join(graph.log_lines[-40:]))
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {what} after {timeout:g} s")
        time.sleep(0.1)


# how long an item's turn waits at most for the tutor to receive and label its frames
QUEUE_DRAIN_TIMEOUT_S = 120.0


def annotator_counts(cell: Cell) -> dict[str, int]:
    """The annotator's frame counters from one diagnostics message (so they agree)."""
    with cell.lock:
        health = dict(cell.annotator_health)
    counts = {}
    for key in ("received", "frames pending", "stored", "dropped (tutor busy)"):
        try:
            counts[key] = int(float(health.get(key, "0")))
        except ValueError:
            counts[key] = 0
    counts["rejected"] = sum(int(float(v)) for k, v in health.items() if k.startswith("rejected: "))
    return counts


def drain(cell: Cell, before: dict[str, int], shown: int, graph) -> dict[str, int]:
    """Wait until the annotator has received this turn's ``shown`` frames and given each its
    outcome (no frame pending). On a loaded CPU frames reach it late and the tutor lags behind
    the platform; stopping the teaching before that loses the views (received after the stop,
    they are ignored). Returns the counters then; a frame never received shows as a shortfall
    once QUEUE_DRAIN_TIMEOUT_S has passed, instead of waiting forever."""
    deadline = time.monotonic() + QUEUE_DRAIN_TIMEOUT_S
    while True:
        counts = annotator_counts(cell)
        if counts["received"] - before["received"] >= shown and counts["frames pending"] == 0:
            return counts
        if time.monotonic() > deadline:
            print(f"[teach] after {QUEUE_DRAIN_TIMEOUT_S:g} s the tutor has received "
                  f"{counts['received'] - before['received']} of {shown} frames, {counts['frames pending']} "
                  "pending; going on", flush=True)
            return counts
        if graph.exited():
            raise RuntimeError(f"{graph.exited()} exited while teaching")
        time.sleep(0.2)


def teach_items(cell: Cell, recording, rate_hz: float, graph) -> dict:
    """The paper's acquisition: each item's turn on the platform while it is being taught."""
    taught = {}
    steps = recording.steps_per_revolution
    shown = steps * len(recording.cameras)
    progress = Progress("teach", len(recording.items) * steps, "steps")
    # the annotator's first diagnostics, so that each turn's counts are differences
    wait_for(lambda: "frames pending" in cell.annotator_health, 30, "annotator diagnostics", graph)
    before = annotator_counts(cell)
    for turn, item in enumerate(recording.items):
        reply = cell.call(cell.teach, TeachItem.Request(label=item.label, start=True))
        if not reply.success:
            raise RuntimeError(f"teach_item refused '{item.label}': {reply.message}")
        for step in range(steps):
            cell.step_pub.publish(UInt32(data=turn * steps + step))
            time.sleep(1.0 / rate_hz)
            status = cell.latest_status()
            rate = f", trainer {status.images_per_second:.1f} images/s" if status else ""
            progress.update(turn * steps + step + 1, f"item {turn + 1}/{len(recording.items)} '{item.label}': "
                                                     f"{cell.annotated_count(item.label)} labelled{rate}",
                            force=step == 0)
        # the next item's frames would be labelled as this one's if teaching moved on early
        after = drain(cell, before, shown, graph)
        reply = cell.call(cell.teach, TeachItem.Request(label=item.label, start=False))
        taught[item.label] = {"class_id": int(reply.class_id), "images_stored": int(reply.images_collected),
                              "frames_shown": shown,
                              **{f"frames_{name}": after[key] - before[key] for name, key in
                                 (("received", "received"), ("dropped", "dropped (tutor busy)"),
                                  ("rejected", "rejected"), ("stored", "stored"))}}
        before = after
    return taught


def train_until(cell: Cell, deadline: float, graph) -> None:
    """Training has run since the first item's first labels; this waits out what is left of the
    budget. It always prints the trainer's state, first and last, even when teaching (slow on a
    loaded machine: the tutor's backlog drains before each item ends) used up the whole budget."""
    total = max(1.0, deadline - time.monotonic())
    progress = Progress("train", total, "s", show_rate=False, interval_s=10.0)
    if time.monotonic() >= deadline:
        print("[train] teaching took the whole learning budget; the child trained during it", flush=True)
    first = True
    while True:
        if graph.exited():
            raise RuntimeError(f"{graph.exited()} exited while training")
        left = max(0.0, deadline - time.monotonic())
        progress.update(total - left, trainer_state(cell.latest_status()), force=first or left == 0.0)
        first = False
        if left == 0.0:
            return
        time.sleep(min(1.0, left))


def trainer_state(status) -> str:
    if status is None:
        return "no trainer status yet"
    miou = "" if math.isnan(status.validation_miou) else f", validation mIoU {status.validation_miou:.1f}"
    return (f"{status.images_per_second:.1f} images/s, {status.images_seen} images, loss {status.loss:.3f}"
            f"{miou}, {len(status.class_ids)} items, checkpoint v{status.model_version}")


def detect_scenes(cell: Cell, scenes, labels: dict[int, str], report: Path, overlays: int = 6) -> dict:
    class_of = {label: c for c, label in labels.items()}
    confusion = Confusion(max(labels) + 1)
    present, latencies, results, failures = set(), [], [], []
    picks = dict.fromkeys(PICK_OUTCOMES, 0)  # each item present asked for: where its best instance's pick lands
    progress = Progress("detect", len(scenes), "scenes")
    for k, scene in enumerate(scenes):
        request = DetectInstances.Request(image=array_to_image_msg(scene.image, "rgb8"), min_score=0.0)
        start = time.monotonic()
        reply = cell.call(cell.detect, request, timeout=60.0)
        latencies.append(1000 * (time.monotonic() - start))
        if not reply.success:
            failures.append(reply.message)
            continue
        class_map = image_msg_to_array(reply.result.class_labels)
        instance_map = image_msg_to_array(reply.result.instance_labels)
        truth = scene.class_map(class_of)
        present.update(int(c) for c in np.unique(truth) if c)
        confusion.add(truth, class_map)
        results.append([PredictedInstance(i.class_id, i.score, instance_map == i.instance_id)
                        for i in reply.result.instances])
        for item, _ in asked_items(scene):
            best = next((i for i in reply.result.instances if i.label == item), None)  # by descending score
            picks[pick_outcome(scene, item, None if best is None else (best.pick_x, best.pick_y))] += 1
        if k < overlays:
            boxes = [(i.class_id, (i.x, i.y, i.width, i.height)) for i in reply.result.instances]
            marks = [(i.pick_x, i.pick_y, i.pick_clearance_px) for i in reply.result.instances]
            picture = np.hstack([scene.image, overlay(scene.image, class_map, labels, boxes, marks)])
            cv2.imwrite(str(report / f"detections_{k:02d}.png"), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
        progress.update(k + 1, f"{len(reply.result.instances)} instances, {latencies[-1]:.0f} ms")
    ious = confusion.iou()
    predictions = iter(results)
    ap = average_precision_50([s for s in scenes[:len(results)]], lambda _image: next(predictions), labels) \
        if not failures else {"mask_ap50": float("nan"), "box_ap50": float("nan")}
    return {"scenes": len(scenes), "failed_requests": failures,
            "miou": confusion.mean_iou(sorted(present)),
            "per_item_iou": {labels[c]: 100.0 * float(ious[c]) for c in sorted(present)},
            "latency_ms_p50": float(np.median(latencies)), "latency_ms_max": float(np.max(latencies)),
            "picks": picks, **ap}


def tutor_report(cell: Cell, recording, report: Path) -> dict:
    """The tutor's labels as the annotator published them: one picture per item (a frame per
    camera) and the mask IoU against the recording's exact masks."""
    out = {}
    with cell.lock:
        index_of = {c: {stamp: k for k, stamp in enumerate(stamps)} for c, stamps in cell.frames.items()}
        annotated = {k: list(v) for k, v in cell.annotated.items()}
    for turn, item in enumerate(recording.items):
        ious, tiles, used = [], [], set()
        for msg in annotated.get(item.label, []):
            index = index_of.get(msg.camera, {}).get((msg.header.stamp.sec, msg.header.stamp.nanosec))
            if index is None or index // recording.steps_per_revolution != turn:
                continue
            step = index % recording.steps_per_revolution
            truth_path = recording.mask(msg.camera, item, recording.images(msg.camera, item)[step])
            mask = image_msg_to_array(msg.mask) > 0
            if truth_path is not None:
                ious.append(iou(mask, cv2.imread(str(truth_path), cv2.IMREAD_GRAYSCALE) > 127))
            if msg.camera not in used:
                used.add(msg.camera)
                image = to_rgb(image_msg_to_array(msg.image), msg.image.encoding)
                picture = overlay(image, mask.astype(np.uint16), {1: item.label}, [(1, tuple(msg.final_box))])
                tiles.append(cv2.resize(picture, (320, 240), interpolation=cv2.INTER_AREA))
        if tiles:
            cv2.imwrite(str(report / f"tutor_{turn:02d}_{item.label}.png"),
                        cv2.cvtColor(np.hstack(tiles), cv2.COLOR_RGB2BGR))
        out[item.label] = 100.0 * float(np.mean(ious)) if ious else float("nan")
    return out


def training_curve(cell: Cell, report: Path) -> None:
    """Loss and validation mIoU (held-out synthetic scenes) against time, from TrainerStatus."""
    with cell.lock:
        status = list(cell.status)
    if not status:
        return
    panels = [("training loss", [t / 60 for t, _ in status], [s.loss for _, s in status])]
    valid = [(t / 60, s.validation_miou) for t, s in status if not math.isnan(s.validation_miou)]
    if valid:
        panels.append(("validation mIoU (%)", [t for t, _ in valid], [v for _, v in valid]))
    save_panels(report / "training_curve.png", panels, "minutes since the graph started",
                "Child trained online while the items were taught")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="quickseg_demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=15.0, help="learning time in all (default 15)")
    parser.add_argument("--speed", type=float, default=5.0,
                        help="platform speed relative to the paper's 10 s revolution (default 5)")
    parser.add_argument("--scenes", type=int, default=30, help="tote scenes to detect on (at most 30)")
    parser.add_argument("--report", type=Path, default=Path("reports") / "demo", help="folder for the report")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="GROUP:NAME:=VALUE",
                        help="parameter override passed to the graph (see quickseg_bringup)")
    options = parser.parse_args(argv)
    if options.minutes <= 0 or options.speed <= 0 or options.scenes < 1:
        parser.error("--minutes and --speed must be positive, --scenes at least 1")
    overrides = [parse_override(p) for p in options.param]
    recording = load_recording(SAMPLE_RECORDING)
    rate_hz = options.speed * recording.steps_per_revolution / recording.revolution_s
    report = options.report.resolve()
    home = report / "home"  # a fresh item store and checkpoint folder: the run learns from nothing
    shutil.rmtree(home, ignore_errors=True)
    for old in report.glob("*.png"):
        old.unlink()
    report.mkdir(parents=True, exist_ok=True)
    print(f"quickseg main job: {len(recording.items)} items x {len(recording.cameras)} cameras x "
          f"{recording.steps_per_revolution} platform steps, {options.minutes:g} min of learning in all; "
          f"store and checkpoints in {home}", flush=True)

    prepare_dds()
    import os

    env = dict(os.environ, QUICKSEG_HOME=str(home))
    graph = ProcessGraph(overrides=[("cameras", "trigger", "platform_step"),
                                    ("tutor_annotator", "torch_threads", 1),
                                    ("detection_server", "torch_threads", 1),
                                    # the rendered tote's camera sees items smaller than the turntable's
                                    # (bench/results/child.md, "Detection scale"); 1.5, not the 1.75 of
                                    # a server with 2 cores to itself: here the trainer shares them
                                    ("detection_server", "detection_scale", 1.5),
                                    ("child_trainer", "checkpoint_interval_s", 60.0), *overrides],
                         env=env, log_level="warn", echo=False)
    rclpy.init()
    cell = Cell(recording.cameras)
    executor = MultiThreadedExecutor(num_threads=4)
    executor.add_node(cell)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    started = time.monotonic()
    deadline = started + 60 * options.minutes
    metrics: dict = {"minutes": options.minutes, "items": [i.label for i in recording.items]}
    ok = False
    try:
        print("[start] waiting for the graph (services, cameras) ...", flush=True)
        wait_for(lambda: cell.teach.service_is_ready() and cell.detect.service_is_ready()
                 and cell.save.service_is_ready(), 120, "graph services", graph)
        def wait_until_matched():
            wait_for(lambda: cell.step_pub.get_subscription_count() >= len(recording.cameras)
                     and cell.frames_would_arrive(recording.cameras),
                     60, "camera drivers and annotator subscriptions, matched both ways", graph)
        wait_until_matched()
        time.sleep(1.0)  # and again a second later: a reader the graph had not shown yet must be matched too
        wait_until_matched()
        metrics["taught"] = teach_items(cell, recording, rate_hz, graph)
        metrics["teaching_s"] = time.monotonic() - started
        train_until(cell, deadline, graph)
        reply = cell.call(cell.save, Trigger.Request(), timeout=120)
        if not reply.success:
            raise RuntimeError(f"the trainer wrote no checkpoint: {reply.message}")
        final = cell.latest_status()
        version = max(s.model_version for _, s in cell.status) if cell.status else 0
        print(f"[detect] {reply.message}; waiting for the detection server to serve it", flush=True)
        scenes = load_rendered_clutter()[:options.scenes]
        probe = DetectInstances.Request(image=array_to_image_msg(scenes[0].image, "rgb8"))
        wait_for(lambda: (r := cell.call(cell.detect, probe, 60)).success and r.result.model_version >= version,
                 120, f"child version {version} in the detection server", graph)
        labels = dict(zip(final.class_ids, final.class_labels))
        metrics["trainer"] = {"iterations": final.iteration, "images_seen": final.images_seen,
                              "images_per_second": final.images_per_second, "model_version": version,
                              "validation_miou": final.validation_miou}
        metrics["detection"] = detect_scenes(cell, scenes, labels, report)
        metrics["tutor_mask_iou"] = tutor_report(cell, recording, report)
        metrics["frames_received"] = cell.frames_received()
        ok = not metrics["detection"]["failed_requests"]
    except (RuntimeError, TimeoutError) as error:
        print(f"quickseg main job failed: {error}", file=sys.stderr)
        metrics["error"] = str(error)
    finally:
        training_curve(cell, report)
        codes = graph.stop()
        metrics["exit_codes"] = codes
        (report / "graph.log").write_text("\n".join(graph.log_lines) + "\n")
        executor.shutdown(timeout_sec=1)
        spinner.join(timeout=5)
        cell.destroy_node()
        rclpy.try_shutdown()
    (report / "metrics.json").write_text(json.dumps(metrics, indent=1, default=str))
    if ok:
        print_table(metrics, recording, report)
    print(f"\nreport: {report} (metrics.json, detections_*.png, tutor_*.png, training_curve.png, graph.log)")
    sys.exit(0 if ok else 1)


def picks_said(picks: dict) -> str:
    """The pick points' outcomes in words: each item present asked for, its best instance's pick."""
    asked = sum(picks.values())
    shares = ", ".join(f"{100.0 * n / max(asked, 1):.0f} % {outcome}" for outcome, n in picks.items())
    return f"pick points, each item in a scene asked for ({asked}): {shares}"


def print_table(metrics: dict, recording, report: Path) -> None:
    detection = metrics["detection"]
    lines = [f"{'item':<24} {'split':<6} {'shown':>5} {'received':>8} {'stored':>6} {'rejected':>8} {'dropped':>7} "
             f"{'tutor IoU':>9} {'tote IoU':>9}"]
    for item in recording.items:
        taught = metrics["taught"].get(item.label, {})
        tote = detection["per_item_iou"].get(item.label, float("nan"))
        lines.append(f"{item.label:<24} {item.split:<6} {taught.get('frames_shown', 0):>5} "
                     f"{taught.get('frames_received', 0):>8} {taught.get('images_stored', 0):>6} "
                     f"{taught.get('frames_rejected', 0):>8} {taught.get('frames_dropped', 0):>7} "
                     f"{metrics['tutor_mask_iou'].get(item.label, float('nan')):>9.1f} {tote:>9.1f}")
    trainer = metrics["trainer"]
    lines += ["", f"tote scenes: mIoU {detection['miou']:.1f}, mask AP50 {detection['mask_ap50']:.1f}, box AP50 "
                  f"{detection['box_ap50']:.1f} on {detection['scenes']} scenes; detection {detection['latency_ms_p50']:.0f} "
                  f"ms per request (p50, service round trip)",
              picks_said(detection["picks"]),
              f"trainer: {trainer['images_seen']} images in {metrics['minutes']:g} min "
              f"({trainer['images_per_second']:.1f} images/s at the end), checkpoint v{trainer['model_version']}"]
    text = "\n".join(lines)
    print("\n" + text)
    (report / "items.md").write_text("```\n" + text + "\n```\n")


if __name__ == "__main__":
    main()
