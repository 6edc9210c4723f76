"""The running graph under load: DetectInstances from 8 concurrent clients while the trainer
keeps training and announcing checkpoints, and five cameras at 10 Hz into the annotator while
teaching. Figures are printed (README.md reports a full run); the assertions are about
correctness and bounds, never speed.

    QUICKSEG_LOAD_REQUESTS=2000 python -m pytest test/test_load.py -s   # the full run
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from conftest import call_service, wait_until
from learning_scenes import scene_image
from quickseg_msgs.msg import AnnotatedImage, TrainerStatus
from quickseg_msgs.srv import DetectInstances, ListItems, TeachItem
from quickseg_ros.image_conversion import array_to_image_msg, image_msg_to_array
from quickseg_ros.nodes.tutor_annotator import TutorAnnotator
from quickseg_ros.ros_helpers import latched_qos, reliable_qos
from test_faults import fill_store, sample_frames

BIN = Path(sys.executable).parent
REQUESTS = int(os.environ.get("QUICKSEG_LOAD_REQUESTS", "240"))
CLIENTS = 8
RSS_GROWTH_BOUND_MB = 150  # of the floor between checkpoint swaps; a leak grows without end
SAMPLE_S = 0.5  # between RSS samples
SETTLE_S = 4.0  # after the last request: a few swaps, each one's old model freed and trimmed
# The load goes on past REQUESTS until the server has hot-swapped a checkpoint under it, for at
# most this long: a fast server can answer REQUESTS before the trainer's next checkpoint lands
SWAP_WAIT_S = 120.0


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def consistent(reply, frame_id: str) -> str:
    """'' when the answer is well-formed and belongs to this request, else what is wrong."""
    if not reply.success:
        return f"failed: {reply.message}"
    result = reply.result
    if result.header.frame_id != frame_id:
        return f"answer of another request ({result.header.frame_id} for {frame_id})"
    instances = image_msg_to_array(result.instance_labels)
    classes = image_msg_to_array(result.class_labels)
    if instances.shape != (480, 640) or classes.shape != (480, 640):
        return f"label images of {instances.shape}"
    counts = np.bincount(instances.ravel(), minlength=len(result.instances) + 1)
    for instance in result.instances:
        pixels = instances == instance.instance_id
        if counts[instance.instance_id] != instance.visible_pixels or not (classes[pixels] == instance.class_id).all():
            return f"instance {instance.instance_id} disagrees with the label images"
        if instances[instance.pick_y, instance.pick_x] != instance.instance_id or instance.pick_clearance_px < 1:
            return f"instance {instance.instance_id}'s pick point is not on its pixels"
    return ""


def test_detect_instances_under_8_clients_while_the_trainer_trains(tmp_path):
    store, checkpoints = tmp_path / "store", tmp_path / "checkpoints"
    fill_store(store)
    logs = {name: open(tmp_path / f"{name}.log", "w") for name in ("trainer", "server")}
    trainer = subprocess.Popen(
        [str(BIN / "child_trainer"), "--ros-args", "-p", f"checkpoint_dir:={checkpoints}", "-p", f"store_dir:={store}",
         "-p", "width:=160", "-p", "height:=120", "-p", "checkpoint_interval_s:=2.0", "-p", "torch_threads:=1"],
        stdout=logs["trainer"], stderr=subprocess.STDOUT)
    server = subprocess.Popen(
        [str(BIN / "detection_server"), "--ros-args", "-p", f"checkpoint_dir:={checkpoints}", "-p", 'camera:=""',
         "-p", "torch_threads:=1"], stdout=logs["server"], stderr=subprocess.STDOUT)
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = MultiThreadedExecutor(num_threads=CLIENTS + 2, context=context)  # one thread per client
    nodes = [rclpy.create_node(f"planner_{k}", context=context) for k in range(CLIENTS)]
    for node in nodes:
        executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        versions_announced = []
        nodes[0].create_subscription(TrainerStatus, "/child_trainer/checkpoint",
                                     lambda m: versions_announced.append(m.model_version), latched_qos())
        clients = [n.create_client(DetectInstances, "/detect_instances") for n in nodes]
        images = [scene_image(labels, size=(640, 480))[0] for labels in (["windex"], ["crayons"], ["windex", "crayons"])]
        probe = DetectInstances.Request(image=array_to_image_msg(images[0], "rgb8"))
        assert wait_until(lambda: call_service(clients[0], probe, 60).success, timeout=180), \
            (tmp_path / "server.log").read_text()
        latencies, problems, served_versions, memory = [], [], [], []
        lock = threading.Lock()
        issued = [0]

        def next_request():
            """The next request's number, or None once REQUESTS are out and a swap was served."""
            with lock:
                swapped = len(set(served_versions)) >= 2
                if issued[0] >= REQUESTS and (swapped or time.monotonic() - started > SWAP_WAIT_S):
                    return None
                issued[0] += 1
                return issued[0] - 1

        def work(k):
            last_version = 0
            while (n := next_request()) is not None:
                msg = array_to_image_msg(images[n % len(images)], "rgb8")
                msg.header.frame_id = f"client{k}_request{n}"
                start = time.perf_counter()
                reply = call_service(clients[k], DetectInstances.Request(image=msg), timeout=120)
                elapsed = 1000 * (time.perf_counter() - start)
                problem = consistent(reply, msg.header.frame_id)
                if not problem and reply.result.model_version < last_version:
                    problem = f"model version went back from {last_version} to {reply.result.model_version}"
                with lock:
                    latencies.append(elapsed)
                    served_versions.append(reply.result.model_version)
                    if problem:
                        problems.append(problem)
                last_version = max(last_version, reply.result.model_version)

        def sample_memory(stop):
            while not stop.wait(SAMPLE_S):
                with lock:
                    done = len(latencies)
                memory.append((done, rss_mb(server.pid)))
        stop = threading.Event()
        sampler = threading.Thread(target=sample_memory, args=(stop,))
        sampler.start()
        started = time.monotonic()
        workers = [threading.Thread(target=work, args=(k,)) for k in range(CLIENTS)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        wall = time.monotonic() - started
        time.sleep(SETTLE_S)  # requests over; the trainer still checkpoints, the server still swaps
        stop.set()
        sampler.join()
        assert trainer.poll() is None and server.poll() is None, "a node died under load"
        total = issued[0]
        # A checkpoint swap holds two models for a moment (the peak); what a leak raises is the
        # floor between swaps: the lowest RSS early in the load against the lowest once it is over.
        early = [mb for done, mb in memory if 0.2 * total <= done <= 0.5 * total] or [memory[0][1]]
        settled = [mb for done, mb in memory if done == total][-int(SETTLE_S / SAMPLE_S):]
        growth = min(settled) - min(early)
        p50, p99 = np.percentile(latencies, 50), np.percentile(latencies, 99)
        print(f"\nload: {len(latencies)} requests of 640x480 from {CLIENTS} clients in {wall:.0f} s "
              f"({len(latencies) / wall:.1f}/s), latency p50 {p50:.0f} ms p99 {p99:.0f} ms, "
              f"{len(problems)} failed or wrong, model versions {min(served_versions)}..{max(served_versions)} "
              f"({len(set(served_versions))} served, trainer announced {len(set(versions_announced))}), "
              f"server RSS floor {min(early):.0f} MB early in the load -> {min(settled):.0f} MB after it, "
              f"peak {max(mb for _, mb in memory):.0f} MB "
              f"(growth {growth:.0f} MB)")
        assert len(latencies) == total >= REQUESTS and not problems, problems[:5]
        assert len(set(served_versions)) >= 2, "no checkpoint was hot-swapped during the load"
        assert growth < RSS_GROWTH_BOUND_MB, memory
    finally:
        for process in (trainer, server):
            process.terminate()
            process.wait(timeout=30)
        executor.shutdown(timeout_sec=2)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_five_cameras_at_10_hz_into_the_annotator_while_teaching(ros, tmp_path):
    annotator = ros.add(TutorAnnotator(context=ros.context, parameter_overrides=[
        Parameter("cameras", value=[f"cam{k}" for k in range(5)]),
        Parameter("store_dir", value=str(tmp_path / "store")), Parameter("queue_size", value=10)]))
    node = ros.node("cameras")
    publishers = [node.create_publisher(Image, f"/cam{k}/image_raw", 10) for k in range(5)]
    arrivals = []
    node.create_subscription(AnnotatedImage, "/annotated_images",
                             lambda m: arrivals.append(time.time() - (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)),
                             reliable_qos(500))
    assert call_service(node.create_client(TeachItem, "/teach_item"), TeachItem.Request(label="windex",
                                                                                      start=True)).success
    list_items = node.create_client(ListItems, "/list_items")
    assert wait_until(lambda: all(p.get_subscription_count() for p in publishers), timeout=10)
    frames = [image for image, _ in sample_frames("windex", size=(640, 480))]
    seconds, sent = 15.0, [0]
    stop = threading.Event()

    def camera(k):
        n, next_due = 0, time.monotonic()
        while not stop.is_set():
            msg = array_to_image_msg(frames[(n + k) % len(frames)], "rgb8")
            msg.header.stamp = node.get_clock().now().to_msg()
            publishers[k].publish(msg)
            sent[0] += 1
            n += 1
            next_due += 0.1
            time.sleep(max(0.0, next_due - time.monotonic()))
    threads = [threading.Thread(target=camera, args=(k,)) for k in range(5)]
    for t in threads:
        t.start()
    service_times = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:  # the node answers services all along
        start = time.monotonic()
        call_service(list_items, ListItems.Request(), timeout=10)
        service_times.append(time.monotonic() - start)
        time.sleep(0.5)
    stop.set()
    for t in threads:
        t.join()
    assert wait_until(lambda: not annotator._queue, timeout=30), "the annotator stalled"

    def accounted() -> int:  # every frame received is annotated, dropped or refused, once
        return annotator.counts["annotated"] + annotator.counts["dropped (tutor busy)"] + sum(
            v for k, v in annotator.rejections.items() if k.startswith("bad image"))
    # the queue is empty as soon as the tutor takes its last batch; on a slow CPU that batch
    # takes a second or more to come out, and "frames pending" (what a cell waits on) counts it
    def outcomes() -> int:  # stored, dropped or rejected (by the gate or as a bad image), once
        return annotator.counts["stored"] + annotator.counts["dropped (tutor busy)"] + sum(
            annotator.rejections.values())
    assert wait_until(lambda: annotator._health()[2]["frames pending"] == 0
                      and outcomes() == annotator.counts["received"], timeout=30), (
        annotator._health()[2], outcomes())
    counts = annotator.counts
    dropped = counts["dropped (tutor busy)"]
    lost_in_transport = sent[0] - counts["received"]
    print(f"\ncamera load: {sent[0]} frames from 5 cameras at 10 Hz in {seconds:g} s: {counts['received']} received, "
          f"{counts['annotated']} annotated, {counts['stored']} stored, {dropped} dropped by the annotator "
          f"(tutor busy), {lost_in_transport} lost in transport; frame-to-annotation latency p50 "
          f"{np.percentile(arrivals, 50):.2f} s p99 {np.percentile(arrivals, 99):.2f} s; services answered in "
          f"at most {max(service_times):.2f} s")
    assert counts["received"] == accounted()
    assert counts["annotated"] > 0 and counts["stored"] > 0
    assert max(service_times) < 5.0  # the executor is never starved by the frames
    # a bounded queue bounds the latency: at most queue_size (10) frames wait ahead of any frame
    rate = counts["annotated"] / seconds
    assert np.percentile(arrivals, 99) < 2.0 * (10 + 5) / max(rate, 0.5) + 2.0
