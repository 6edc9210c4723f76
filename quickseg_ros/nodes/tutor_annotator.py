"""Tutor annotator: labels the single-item frames of the cameras while an item is taught.

``teach_item`` (quickseg_msgs/TeachItem) starts teaching a label and stops it; while teaching,
every frame of the cameras is annotated by the tutor (frames of the five cameras batched into
one call), fused, gated, stored in the item store and published on ``annotated_images``.
Rejected frames are counted by reason. ``list_items`` answers from the store, which is the
truth: class ids, images and the label being taught survive a restart. ``forget_item``
(quickseg_msgs/ForgetItem) deletes an item taught wrongly from the store, ``rename_item``
(RenameItem) gives one another name; the store's whole item table, forgotten items included,
goes out on ``items`` (ItemTable, transient-local) for the generator, trainer and server.

Threading: camera callbacks only queue frames (bounded, oldest dropped and counted); one
worker thread runs the tutor, so a slow tutor never blocks the executor or the services.
"""
from __future__ import annotations

import collections
import json
import os
import threading
import time
from pathlib import Path
from typing import Optional

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import Image

from quickseg_msgs.msg import AnnotatedImage, ItemTable, TrainerStatus
from quickseg_msgs.srv import ForgetItem, ListItems, RenameItem, TeachItem

from ..annotator import MASK_THRESHOLD, Annotator
from ..fusion import GateConfig
from ..image_conversion import ImageConversionError
from ..item_store import AnnotatedRecord, ItemStore, LabelError, RecordError, StoreError, normalise_label
from ..networks import weight_precision
from ..paths import data_home
from ..refinement import RefineConfig
from ..ros_helpers import (Diagnostics, RateMeter, declare, judge_parameter_changes, latched_qos, reliable_qos,
                           run_node, sensor_qos)
from ..tutor import SHIPPED_TUTOR, TutorModel
from .messages import annotated_image_msg, rgb_from_msg, stamp_seconds

TEACHING_FILE = "teaching.json"  # the label being taught, so teaching survives a restart


# What a running annotator takes from `ros2 param set` or quickseg_param: how the next frames are
# labelled (fusion, gate, refinement). The others are read at start.
LIVE_PARAMETERS = ("mask_priority", "box_priority", "mask_threshold", "gate_min_pixels", "gate_max_area_fraction",
                   "gate_min_box_agreement", "gate_min_mask_score", "refine_band", "refine_iterations",
                   "refine_min_agreement")


def labelling_settings(values: dict) -> dict:
    """Annotator's settings (its keyword arguments) from the live parameters' values; a
    ValueError saying which cannot be used. refine_band 0 turns the refinement off."""
    gate = GateConfig(min_pixels=int(values["gate_min_pixels"]),
                      max_area_fraction=float(values["gate_max_area_fraction"]),
                      min_box_agreement=float(values["gate_min_box_agreement"]),
                      min_mask_score=float(values["gate_min_mask_score"]))
    band = int(values["refine_band"])
    refine = None if band == 0 else RefineConfig(band=band, iterations=int(values["refine_iterations"]),
                                                 min_agreement=float(values["refine_min_agreement"]))
    return dict(mask_priority=float(values["mask_priority"]), box_priority=float(values["box_priority"]), gate=gate,
                mask_threshold=float(values["mask_threshold"]), refine=refine)  # the Annotator checks these


class TutorAnnotator(Node):
    def __init__(self, **kwargs):
        super().__init__("tutor_annotator", **kwargs)
        self.cameras = list(declare(self, "cameras", ["cam0", "cam1", "cam2", "cam3", "cam4"],
                                    "Camera names; frames come from <camera>/image_raw"))
        store_dir = declare(self, "store_dir", "", "Item store folder; empty = $QUICKSEG_HOME/store (~/.quickseg)")
        tutor_path = declare(self, "tutor_checkpoint", "", "Tutor checkpoint; empty = the shipped tutor")
        declare(self, "mask_priority", 1.0, "Fusion priority p_m of the tutor's mask")
        declare(self, "box_priority", 0.5, "Fusion priority p_b of the tutor's box")
        declare(self, "gate_min_pixels", GateConfig.min_pixels, "Smallest accepted mask")
        declare(self, "gate_max_area_fraction", GateConfig.max_area_fraction,
                "Masks over more of the frame than this are rejected")
        declare(self, "gate_min_box_agreement", GateConfig.min_box_agreement,
                "Least IoU of the mask's box and the tutor's box")
        declare(self, "gate_min_mask_score", GateConfig.min_mask_score, "Least mean tutor probability inside the mask")
        declare(self, "refine_band", RefineConfig.band,
                "Pixels either side of the tutor's mask edge that GrabCut may move it; 0 = no refinement")
        declare(self, "refine_iterations", RefineConfig.iterations, "GrabCut iterations")
        declare(self, "refine_min_agreement", RefineConfig.min_agreement,
                "A refined mask with less IoU with the tutor's is not taken")
        self.max_pixels = int(declare(self, "max_pixels", 4096 * 4096,
                                      "Frames with more pixels are refused before any allocation"))
        self.batch_size = int(declare(self, "batch_size", 5, "Frames per tutor call (one per camera)"))
        # one revolution of five cameras: a tutor slowed by training catches up instead of dropping views
        self.queue_size = int(declare(self, "queue_size", 60, "Frames waiting for the tutor; older ones are "
                                                              "dropped (and counted) beyond this"))
        self.stale_after_s = float(declare(self, "stale_after_s", 3.0, "A camera silent this long is stale"))
        self.store_poll_s = float(declare(self, "store_poll_s", 2.0, "Seconds between looks for items changed in the "
                                                                     "store by another process (an import); 0 = never"))
        threads = int(declare(self, "torch_threads", 0, "torch intra-op threads; 0 = torch's default"))
        self.store_dir = Path(store_dir) if store_dir else data_home() / "store"
        if self.batch_size < 1 or self.queue_size < 1 or self.max_pixels < 1:
            raise ValueError("batch_size, queue_size and max_pixels must be positive")
        if not self.store_poll_s >= 0:
            raise ValueError(f"store_poll_s must be 0 or more, got {self.store_poll_s}")
        if not self.cameras:
            raise ValueError("cameras must name at least one camera")
        if threads > 0:
            import torch

            torch.set_num_threads(threads)
        self.store = ItemStore(self.store_dir)
        declare(self, "mask_threshold", MASK_THRESHOLD,
                "Tutor probability above which a pixel is the item, before the refinement")
        labelling = labelling_settings({name: self.get_parameter(name).value for name in LIVE_PARAMETERS})
        self.annotator = Annotator(TutorModel.load(Path(tutor_path) if tutor_path else SHIPPED_TUTOR), **labelling)

        self._lock = threading.Lock()
        self._queue: collections.deque = collections.deque()
        self._wake = threading.Condition(self._lock)
        self.teaching: Optional[tuple[str, int]] = None  # (label, class id)
        self.counts = collections.Counter()  # frames received / annotated / stored / dropped / ignored
        self.rejections = collections.Counter()  # reason -> frames
        self._rejection_kinds = collections.Counter()
        self._last_frame: dict[str, float] = {}
        self._started = time.monotonic()  # a camera is not stale before stale_after_s have passed at all
        self._learnt: set[int] = set()
        self._validation_iou: dict[int, float] = {}  # class id -> IoU % at the newest checkpoint
        self._in_flight = 0  # frames taken from the queue whose record is not stored (or refused) yet
        self._paused_warned = False
        self.annotate_rate = RateMeter()
        self._restore_teaching()

        frames = ReentrantCallbackGroup()
        # Sensor-data QoS, but each camera's reader keeps its share of a revolution: with the
        # default depth of 5, a burst of steps while the executor waits on the GIL (training
        # on the same cores) lost views silently, before any count saw them.
        frame_qos = sensor_qos(self.queue_size // len(self.cameras))
        self._frame_subscriptions = {
            camera: self.create_subscription(Image, f"{camera}/image_raw", lambda msg, c=camera: self._on_frame(c, msg),
                                             frame_qos, callback_group=frames)
            for camera in self.cameras}
        self.annotated_pub = self.create_publisher(AnnotatedImage, "annotated_images", reliable_qos(50))
        self.items_pub = self.create_publisher(ItemTable, "items", latched_qos())
        self._publish_items()
        services = MutuallyExclusiveCallbackGroup()
        self.create_service(TeachItem, "teach_item", self._teach_item, callback_group=services)
        self.create_service(ListItems, "list_items", self._list_items, callback_group=services)
        self.create_service(ForgetItem, "forget_item", self._forget_item, callback_group=services)
        self.create_service(RenameItem, "rename_item", self._rename_item, callback_group=services)
        self.create_subscription(TrainerStatus, "child_trainer/checkpoint", self._on_checkpoint, latched_qos())
        judge_parameter_changes(self, live=LIVE_PARAMETERS, apply=self._relabel)  # the others: read at start
        self.diagnostics = Diagnostics(self, self._health)
        self.create_timer(1.0, self._watch_cameras)
        if self.store_poll_s > 0:  # with the services: a look never runs beside a teach, forget or rename
            self.create_timer(self.store_poll_s, self._watch_store, callback_group=services)
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run, name="tutor_annotator", daemon=True)
        self._worker.start()
        self.get_logger().info(f"store '{self.store_dir}' ({len(self.store)} images, {len(self.store.labels())} "
                               f"items); cameras {', '.join(self.cameras)}; tutor in "
                               f"{weight_precision(self.annotator.tutor.network)}")

    # ------------------------------------------------------------------ teaching state
    def _restore_teaching(self) -> None:
        path = self.store_dir / TEACHING_FILE
        try:
            label = json.loads(path.read_text()).get("label") if path.exists() else None
            if label:
                self.teaching = (normalise_label(label), self.store.class_id_for(label))
                self.get_logger().info(f"resuming teaching of '{self.teaching[0]}' (class {self.teaching[1]}) "
                                       "after a restart")
        except (OSError, ValueError, LabelError, AttributeError) as error:
            self.get_logger().warning(f"ignoring unreadable {path}: {error}")

    def _save_teaching_logged(self) -> None:
        try:
            self._save_teaching()
        except OSError as error:
            self.get_logger().error(f"cannot save the teaching state: {error}")

    def _save_teaching(self) -> None:
        path = self.store_dir / TEACHING_FILE
        tmp = path.with_suffix(".json.tmp")
        with open(tmp, "w") as f:
            json.dump({"label": self.teaching[0] if self.teaching else None}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def _teach_item(self, request, response):
        response.images_collected = 0
        try:
            label = normalise_label(request.label) if request.label or request.start else ""
        except LabelError as error:
            response.success, response.message = False, f"refused label: {error}"
            return response
        with self._lock:
            current = self.teaching
        if request.start:
            try:
                is_new = label not in self.store.labels().values()
                class_id = self.store.class_id_for(label)
            except (StoreError, LabelError) as error:
                response.success, response.message = False, str(error)
                return response
            if is_new:
                self._publish_items()
            with self._lock:
                self.teaching = (label, class_id)
            note = f" (stopped '{current[0]}')" if current and current[0] != label else ""
            response.message = f"teaching '{label}' as class {class_id}{note}"
        else:
            if current is None or (label and label != current[0]):
                response.success = False
                response.message = f"not teaching '{label}'" if label else "not teaching any item"
                if current:
                    response.message += f" (teaching '{current[0]}')"
                return response
            label, class_id = current
            with self._lock:
                self.teaching = None
            response.message = f"stopped teaching '{label}'"
        self._save_teaching_logged()
        response.success, response.class_id = True, class_id
        response.images_collected = self.store.count_by_class().get(class_id, 0)
        self.get_logger().info(response.message)
        return response

    def _list_items(self, _request, response):
        counts = self.store.count_by_class()
        labels = self.store.labels()
        response.class_ids = list(labels)
        response.labels = list(labels.values())
        response.image_counts = [int(counts.get(c, 0)) for c in labels]
        response.learnt = [c in self._learnt for c in labels]
        response.validation_iou = [float(self._validation_iou.get(c, float("nan"))) for c in labels]
        return response

    def _forget_item(self, request, response):
        response.class_id, response.images_removed = 0, 0
        try:
            label = normalise_label(request.label)
        except LabelError as error:
            response.success, response.message = False, f"refused label: {error}"
            return response
        with self._lock:
            teaching = self.teaching
        if teaching and teaching[0] == label:
            response.success, response.message = False, f"'{label}' is being taught: stop teaching it first"
            return response
        refusal, (class_id, removed) = _store_change(lambda: self.store.forget(label), (0, 0))
        if refusal:
            response.success, response.message = False, refusal
            return response
        self._publish_items()
        response.success, response.class_id, response.images_removed = True, class_id, removed
        response.message = (f"forgot '{label}' (class {class_id}): {removed} stored image(s) deleted; "
                            "teaching it again makes a new class")
        self.get_logger().info(response.message)
        return response

    def _rename_item(self, request, response):
        response.class_id = 0
        try:
            label, new_label = normalise_label(request.label), normalise_label(request.new_label)
        except LabelError as error:
            response.success, response.message = False, f"refused label: {error}"
            return response
        refusal, class_id = _store_change(lambda: self.store.rename(label, new_label), 0)
        if refusal:
            response.success, response.message = False, refusal
            return response
        with self._lock:
            renaming_taught = self.teaching is not None and self.teaching[1] == class_id
            if renaming_taught:  # its next frames are stored under the new name
                self.teaching = (new_label, class_id)
        if renaming_taught:
            self._save_teaching_logged()
        self._publish_items()
        response.success, response.class_id = True, class_id
        response.message = f"renamed '{label}' (class {class_id}) to '{new_label}'"
        self.get_logger().info(response.message)
        return response

    def _watch_store(self) -> None:
        """Publish the item table again when the store's items changed behind this node's back:
        ``quickseg_items import`` writes the store itself, and the table's readers (a planner's item
        list, the generator, the trainer and the server for forgotten items) would wait for a restart."""
        try:
            table = (self.store.labels(), self.store.forgotten())
        except StoreError as error:
            self.get_logger().warning(f"cannot read the item store's items: {error}", throttle_duration_sec=60.0)
            return
        if table != self._published_table:
            self.get_logger().info(f"the store's items changed outside this node (an import?): "
                                   f"{len(table[0])} items, {len(table[1])} forgotten; item table published")
            self._publish_items()

    def _publish_items(self) -> None:
        labels, forgotten = self.store.labels(), self.store.forgotten()
        self._published_table = (labels, forgotten)
        msg = ItemTable(class_ids=list(labels), labels=list(labels.values()),
                        forgotten_class_ids=list(forgotten), forgotten_labels=list(forgotten.values()))
        msg.header.stamp = self.get_clock().now().to_msg()
        self.items_pub.publish(msg)

    def _on_checkpoint(self, msg: TrainerStatus) -> None:
        self._learnt = set(int(c) for c in msg.class_ids)
        # a trainer older than the field sends none: nothing measured
        self._validation_iou = dict(zip((int(c) for c in msg.class_ids), msg.validation_class_iou))

    # ------------------------------------------------------------------ frames
    def _on_frame(self, camera: str, msg: Image) -> None:
        now = time.monotonic()
        with self._lock:
            self._last_frame[camera] = now
            self.counts["received"] += 1
            if self.teaching is None:
                self.counts["ignored (not teaching)"] += 1
                return
            if len(self._queue) >= self.queue_size:
                self._queue.popleft()
                self.counts["dropped (tutor busy)"] += 1
            self._queue.append((camera, msg, self.teaching))
            self._wake.notify()

    def _take_batch(self) -> list:
        with self._lock:
            if not self._queue:
                self._wake.wait(timeout=0.2)
            batch = []
            while self._queue and len(batch) < self.batch_size:
                batch.append(self._queue.popleft())
            self._in_flight = len(batch)
            return batch

    def _run(self) -> None:
        while not self._stop.is_set():
            batch = self._take_batch()
            if batch:
                try:
                    self._annotate(batch)
                except Exception as error:  # the worker must outlive any one bad batch
                    self.get_logger().error(f"annotation failed: {type(error).__name__}: {error}")
                    with self._lock:  # the frames of the batch that have no outcome yet
                        unsettled = self._in_flight
                    self._reject("annotation failed", unsettled)
                finally:
                    with self._lock:
                        self._in_flight = 0

    def _reject(self, reason: str, count: int = 1) -> None:
        with self._lock:
            self.rejections[reason] += count
            self._in_flight -= count

    def _stored(self) -> None:
        with self._lock:
            self.counts["stored"] += 1
            self._in_flight -= 1

    def _annotate(self, batch) -> None:
        frames = []
        for camera, msg, teaching in batch:
            try:
                frames.append((camera, msg, teaching, rgb_from_msg(msg, self.max_pixels)))
            except ImageConversionError as error:
                self.get_logger().warning(f"{camera}: refused frame: {error}", throttle_duration_sec=5.0)
                self._reject(f"bad image: {str(error).split(':')[0]}")
        if not frames:
            return
        annotator = self.annotator  # this batch's settings, whatever a retune swaps in meanwhile
        annotations = annotator.annotate([f[3] for f in frames])
        self.annotate_rate.tick(len(frames))
        with self._lock:
            self.counts["annotated"] += len(frames)
        current = self.store.labels()  # a frame queued before its item was renamed goes under the new name
        for (camera, msg, (label, class_id), image), annotation in zip(frames, annotations):
            if not annotation.accepted:
                self._reject(annotation.rejection.split(":")[0])
                continue
            label = current.get(class_id, label)
            fused = annotation.fused
            record = AnnotatedRecord(image=image, mask=fused.mask, mask_box=fused.mask_box,
                                     tutor_box=fused.tutor_box or (0, 0, 0, 0), final_box=fused.final_box,
                                     fusion_rule=fused.rule, label=label, camera=camera,
                                     stamp=stamp_seconds(msg.header.stamp), mask_score=annotation.mask_score,
                                     box_score=annotation.box_score, class_id=class_id)
            try:
                record = self.store.add(record)
            except RecordError as error:  # its item was forgotten (or renamed) while the frame waited
                self.get_logger().warning(f"not storing a '{label}' image: {error}", throttle_duration_sec=5.0)
                self._reject("item forgotten or renamed meanwhile")
                continue
            except (StoreError, OSError) as error:
                self.get_logger().error(f"cannot store a '{label}' image: {error}", throttle_duration_sec=5.0)
                self._reject("store write failed")
                continue
            self._stored()
            self.annotated_pub.publish(annotated_image_msg(record, msg.header, annotator.mask_priority,
                                                           annotator.box_priority))

    def _relabel(self, changes: dict) -> Optional[str]:
        """Take run-time changes of the labelling parameters (judge_parameter_changes' apply):
        all of one request, or none and the reason. The next batch of frames is labelled with
        them; a batch under way finishes as it began. The views stored before keep their labels."""
        values = {name: self.get_parameter(name).value for name in LIVE_PARAMETERS}
        try:
            annotator = self.annotator.with_settings(**labelling_settings({**values, **changes}))
        except ValueError as error:
            return str(error)
        self.annotator = annotator
        self.get_logger().info("labelling retuned: " + ", ".join(f"{name} {values[name]} -> {value}"
                                                                  for name, value in changes.items()))
        return None

    # ------------------------------------------------------------------ health
    def stale_cameras(self) -> list[str]:
        now = time.monotonic()
        with self._lock:
            return [c for c in self.cameras if now - self._last_frame.get(c, self._started) > self.stale_after_s]

    def _watch_cameras(self) -> None:
        stale = self.stale_cameras()
        if self.teaching is not None and len(stale) == len(self.cameras):
            if not self._paused_warned:
                self.get_logger().warning(f"teaching '{self.teaching[0]}' paused: no frame from any camera for "
                                          f"{self.stale_after_s:g} s")
                self._paused_warned = True
        elif self._paused_warned:
            self.get_logger().info("frames are back: teaching resumed")
            self._paused_warned = False

    def _health(self):
        stale = self.stale_cameras()
        with self._lock:
            # frames pending = queued + being annotated: 0 means every frame received so far has its
            # outcome (stored, rejected or dropped), which is what a cell waits for before the next item
            values = {"teaching": self.teaching[0] if self.teaching else "", "queue depth": len(self._queue),
                      "frames pending": len(self._queue) + self._in_flight,
                      "annotated per s": self.annotate_rate.rate(), **self.counts,
                      **{f"rejected: {k}": v for k, v in self.rejections.items()},
                      "stale cameras": ",".join(stale)}
        # the camera publishers each frame subscription has matched (this side of discovery): a
        # cell that steps the platform before they are matched loses the first views
        values.update({f"publishers {camera}": subscription.get_publisher_count()
                       for camera, subscription in self._frame_subscriptions.items()})
        if self.teaching and len(stale) == len(self.cameras):
            return Diagnostics.WARN, "teaching paused: every camera is stale", values
        if stale:
            return Diagnostics.WARN, f"stale camera(s): {', '.join(stale)}", values
        return Diagnostics.OK, f"teaching '{self.teaching[0]}'" if self.teaching else "idle", values

    def destroy_node(self):
        self._stop.set()
        if self._worker.is_alive():
            self._worker.join(timeout=10.0)
        self.store.close()
        return super().destroy_node()


def _store_change(change, refused):
    """(None, what ``change`` returns), or (the reason the store refused it, ``refused``)."""
    try:
        return None, change()
    except LabelError as error:
        return f"refused label: {error}", refused
    except KeyError as error:
        return error.args[0], refused
    except StoreError as error:
        return str(error), refused


def main(args=None) -> None:
    run_node(TutorAnnotator, "tutor_annotator", args)


if __name__ == "__main__":
    main()
