"""Clutter generator: occlusion-aware synthetic scenes for the child trainer, for as long as
it trains.

The item bank is built from the item store (everything stored before the node started, then
every new record, polled) and from live ``annotated_images`` messages (so a new item is in
the next scenes even before a store poll); the same frame is never added twice. Synthesis
runs in worker processes (quickseg_ros.clutter.ClutterWorkers). Scenes go out on
``training_scenes`` at most at ``rate_hz`` and only while the trainer has room for them: it
publishes the free slots of its scene queue on ``child_trainer/scene_queue_free`` and this
node never sends more than that (back-pressure: a slow trainer is not flooded). An item
forgotten (the item table on ``items``, or the store's list) leaves the bank at once, and a
scene made before that still holds it is not sent.
"""
from __future__ import annotations

import queue
import threading
import time
from pathlib import Path

import cv2
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from std_msgs.msg import UInt32

from quickseg_msgs.msg import AnnotatedImage, ItemTable, TrainingScene

from ..clutter import ClutterConfig, ClutterWorkers, ItemView
from ..image_conversion import ImageConversionError
from ..item_store import ItemStore
from ..paths import PACKAGE_DIR, data_home
from ..ros_helpers import (Diagnostics, RateMeter, declare, judge_parameter_changes, latched_qos, reliable_qos,
                           run_node)
from ..tutor_data import read_rgb
from .messages import annotated_image_arrays, record_key, stamp_seconds, training_scene_msg

SHIPPED_BACKGROUNDS = PACKAGE_DIR / "data" / "backgrounds"


def load_bases(folder: Path, size: tuple[int, int]) -> list:
    paths = sorted(p for p in Path(folder).glob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    bases = []
    for path in paths:
        try:
            bases.append(cv2.resize(read_rgb(path), size, interpolation=cv2.INTER_AREA))
        except (OSError, ValueError, cv2.error):
            continue
    if not bases:
        raise ValueError(f"no readable base image (jpg/png) in '{folder}'")
    return bases


class ClutterGenerator(Node):
    def __init__(self, **kwargs):
        super().__init__("clutter_generator", **kwargs)
        store_dir = declare(self, "store_dir", "", "Item store folder; empty = $QUICKSEG_HOME/store (~/.quickseg)")
        backgrounds = declare(self, "backgrounds_dir", "", "Base images (tote, bin, surfaces); empty = the shipped ones")
        width = int(declare(self, "width", 320, "Scene width: the trainer's training width"))
        height = int(declare(self, "height", 240, "Scene height: the trainer's training height"))
        grids = tuple(int(g) for g in declare(self, "grid_sizes", [3, 4, 5], "Paste grid sizes M (M x M cells)"))
        self.config = ClutterConfig(
            grid_sizes=grids, size=(width, height),
            min_visible_fraction=float(declare(self, "min_visible_fraction", ClutterConfig.min_visible_fraction,
                                               "Objects less visible than this are removed")),
            size_from=str(declare(self, "size_from", ClutterConfig.size_from,
                                  "'view': items keep the size the cameras saw; 'cell': sized to the grid cell")),
            scale_range=tuple(float(v) for v in declare(self, "scale_range", list(ClutterConfig.scale_range),
                                                        "Random size factor range [low, high]")),
            cell_fill=float(declare(self, "cell_fill", ClutterConfig.cell_fill,
                                    "With size_from 'cell': an item's longer side, in cells")),
            max_empty_cell_fraction=float(declare(self, "max_empty_cell_fraction",
                                                  ClutterConfig.max_empty_cell_fraction,
                                                  "Up to this share of a scene's cells left empty (background)")),
            item_colour_jitter=float(declare(self, "item_colour_jitter", ClutterConfig.item_colour_jitter,
                                             "Per item brightness 1 +- this, per-channel gain 1 +- half")),
            edge_blend_fraction=float(declare(self, "edge_blend_fraction", ClutterConfig.edge_blend_fraction,
                                              "Share of pasted items whose edge is blended, not cut hard")),
            squash_range=tuple(float(v) for v in declare(self, "squash_range", list(ClutterConfig.squash_range),
                                                         "Pasted items' rows squashed by a factor in [low, high] "
                                                         "(foreshortening); [1, 1] = none")),
            grid_extent=tuple(float(v) for v in declare(self, "grid_extent", list(ClutterConfig.grid_extent),
                                                        "Share of the frame's sides the grid spans, drawn per scene "
                                                        "from [low, high] (items in a pile); [1, 1] = the whole frame")))
        self.rate_hz = float(declare(self, "rate_hz", 10.0, "Most scenes published per second"))
        workers = int(declare(self, "workers", 1, "Synthesis worker processes"))
        self.poll_s = float(declare(self, "store_poll_s", 1.0, "Seconds between looks for new store records"))
        self.max_pixels = int(declare(self, "max_pixels", 4096 * 4096, "Larger annotated images are refused"))
        self.credit_timeout_s = float(declare(self, "credit_timeout_s", 3.0,
                                              "Without word from the trainer this long, send 1 scene/s at most"))
        if width < 16 or height < 16 or not grids or min(grids) < 1 or self.rate_hz <= 0 or workers < 1:
            raise ValueError("width/height >= 16, grid_sizes non-empty and positive, rate_hz > 0, workers >= 1")
        self.store = ItemStore(Path(store_dir) if store_dir else data_home() / "store")
        bases = load_bases(Path(backgrounds) if backgrounds else SHIPPED_BACKGROUNDS, (width, height))
        self.workers = ClutterWorkers(bases, self.config, workers=workers, seed=time.time_ns() % 2**32)

        self._lock = threading.Lock()
        self._seen: set = set()
        self._last_record_id = 0
        self.views_by_class: dict[int, int] = {}
        self._forgotten: set[int] = set()
        self.forgotten_dropped = 0  # scenes made before their item was forgotten, not sent
        self.published = 0
        self.held_back = 0
        self._credits = 0
        self._last_credit = -1e9
        self._last_trickle = 0.0
        self.publish_rate = RateMeter()

        self.scene_pub = self.create_publisher(TrainingScene, "training_scenes", reliable_qos(10))
        self.create_subscription(AnnotatedImage, "annotated_images", self._on_annotated, reliable_qos(50))
        self.create_subscription(UInt32, "child_trainer/scene_queue_free", self._on_credit, reliable_qos(10))
        self.create_subscription(ItemTable, "items", self._on_item_table, latched_qos())
        self._forget(self.store.forgotten())
        self.create_timer(1.0 / self.rate_hz, self._publish_scene, callback_group=MutuallyExclusiveCallbackGroup())
        judge_parameter_changes(self)  # they are read at start: a run-time change is refused
        self.diagnostics = Diagnostics(self, self._health)
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll_store, name="store_poller", daemon=True)
        self._poller.start()

    # ------------------------------------------------------------------ item bank
    def _forget(self, forgotten: dict[int, str]) -> None:
        with self._lock:
            new = sorted(set(forgotten) - self._forgotten)
            self._forgotten.update(new)
            held = [c for c in new if self.views_by_class.pop(c, None)]
            if new:
                self.workers.forget_classes(new)
        if held:
            self.get_logger().info(f"forgot item(s) {', '.join(forgotten[c] for c in held)}: out of the bank")

    def _on_item_table(self, msg: ItemTable) -> None:
        self._forget(dict(zip((int(c) for c in msg.forgotten_class_ids), msg.forgotten_labels)))

    def _add_view(self, key, class_id: int, image, mask) -> None:
        with self._lock:
            if key in self._seen or class_id in self._forgotten:
                return
            self._seen.add(key)
        # the crop at the scene's resolution
        view = ItemView.from_annotation(class_id, image, mask, scale=min(1.0, self.config.size[0] / image.shape[1]))
        if view is None:
            return
        with self._lock:  # one order in the workers' inboxes: a view of an item forgotten meanwhile stays out
            if class_id in self._forgotten:
                return
            self.workers.add_view(view)
            self.views_by_class[class_id] = self.views_by_class.get(class_id, 0) + 1

    def _poll_store(self) -> None:
        while not self._stop.is_set():
            try:
                self._forget(self.store.forgotten())  # also when no annotator publishes it
                # a frame that came as a message is in the bank already: not decoded a second time
                records, self._last_record_id = self.store.poll_new_records(
                    self._last_record_id, skip=lambda camera, stamp: record_key(camera, stamp) in self._seen)
                for record in records:
                    self._add_view(record_key(record.camera, record.stamp), record.class_id, record.image, record.mask)
            except Exception as error:  # a damaged record must not stop the bank growing
                self.get_logger().error(f"reading the item store failed: {error}", throttle_duration_sec=10.0)
            self._stop.wait(self.poll_s)

    def _on_annotated(self, msg: AnnotatedImage) -> None:
        try:
            image, mask = annotated_image_arrays(msg, self.max_pixels)
        except ImageConversionError as error:
            self.get_logger().warning(f"refused annotated image: {error}", throttle_duration_sec=5.0)
            return
        self._add_view(record_key(msg.camera, stamp_seconds(msg.header.stamp)), int(msg.class_id), image, mask)

    # ------------------------------------------------------------------ scenes
    def _on_credit(self, msg: UInt32) -> None:
        with self._lock:
            self._credits, self._last_credit = int(msg.data), time.monotonic()

    def _may_send(self) -> bool:
        with self._lock:
            if time.monotonic() - self._last_credit > self.credit_timeout_s:
                # no word from a trainer: trickle, so one that starts later is fed at once
                return time.monotonic() - self._last_trickle >= 1.0
            return self._credits > 0

    def _publish_scene(self) -> None:
        if self.scene_pub.get_subscription_count() == 0:
            return
        if not self._may_send():
            self.held_back += 1
            return
        try:
            scene = self.workers.get(timeout=0)
        except queue.Empty:
            return
        header = TrainingScene().header
        header.stamp = self.get_clock().now().to_msg()
        msg = training_scene_msg(scene.image, scene.class_labels, scene.grid_size, header)
        with self._lock:
            stale = not self._forgotten.isdisjoint(msg.class_ids)
            self.forgotten_dropped += stale
        if stale:  # made before its item was forgotten
            return
        self.scene_pub.publish(msg)
        with self._lock:
            self._credits -= 1
            self._last_trickle = time.monotonic()
        self.published += 1
        self.publish_rate.tick()

    def _health(self):
        with self._lock:
            values = {"scenes published": self.published, "scenes per s": self.publish_rate.rate(),
                      "held back (trainer busy)": self.held_back, "trainer free slots": self._credits,
                      "items": len(self.views_by_class), "views": sum(self.views_by_class.values()),
                      "scenes not sent (item forgotten)": self.forgotten_dropped}
            waiting = time.monotonic() - self._last_credit > self.credit_timeout_s
        if not self.views_by_class:
            return Diagnostics.WARN, "item bank empty: teach an item", values
        if waiting:
            return Diagnostics.WARN, "no word from the trainer (scene_queue_free is stale)", values
        return Diagnostics.OK, f"{len(self.views_by_class)} items in the bank", values

    def destroy_node(self):
        self._stop.set()
        self._poller.join(timeout=5.0)
        self.workers.close()
        self.store.close()
        return super().destroy_node()


def main(args=None) -> None:
    run_node(ClutterGenerator, "clutter_generator", args)


if __name__ == "__main__":
    main()
