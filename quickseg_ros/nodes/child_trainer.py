"""Child trainer: trains the child online, forever, on single-item images and synthetic scenes
at 1:3, growing its classes as items arrive.

Inputs: ``annotated_images`` (the tutor's single-item images; at start also everything in the
item store, so a restarted trainer has them again, and then every view that reaches the store
another way, polled: an imported item archive) and ``training_scenes`` (clutter synthesis).
It tells the clutter generator how many scenes it has room for on ``~/scene_queue_free``.
Outputs: ``~/status`` (quickseg_msgs/TrainerStatus, 1 Hz), ``~/checkpoint`` (the same type,
transient-local: every new checkpoint is announced, and a late subscriber gets the newest),
versioned checkpoints ``child_<version>.pt`` written atomically every ``checkpoint_interval_s``
and on ``~/save_checkpoint`` (std_srvs/Trigger). On start it resumes from the newest checkpoint
that loads (a damaged one is reported and skipped), with the same class table. The cell's item
table (``items``, and the store at start) renames classes and forgets items: a forgotten item
leaves the class table, its images and queued scenes are dropped, its classifier row is
silenced; either way a checkpoint with the new table is written at the next step.
"""
from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import UInt32
from std_srvs.srv import Trigger

from quickseg_msgs.msg import AnnotatedImage, ItemTable, TrainerStatus, TrainingScene

from ..child import (FIXED_BY_CHECKPOINT, ChildConfig, ChildModel, ChildTrainer, checkpoint_files,
                     learning_rate_doubt, shipped_start)
from ..child_eval import Confusion
from ..clutter import Scene
from ..image_conversion import ImageConversionError, image_msg_to_array
from ..item_store import ItemStore
from ..networks import cpu_has_bf16
from ..paths import data_home
from ..ros_helpers import Diagnostics, RateMeter, declare, judge_parameter_changes, latched_qos, reliable_qos, run_node
from ..tutor import CheckpointError
from ..training_stream import BatchMixer, ValidationPool
from .messages import annotated_image_arrays, record_key, rgb_from_msg, stamp_seconds


PRECISIONS = {"auto": None, "bf16": True, "fp32": False}
# The parameters that say how a resumed child trains on: they apply to it as to a new one
# (ChildTrainer.retune). The others describe its network, which its checkpoint fixes.
TRAINING_PARAMETERS = ("batch_size", "learning_rate", "lr_step_iterations", "lr_gamma", "lr_min_fraction",
                       "lr_restart_on_new_class", "lr_warmup_iterations", "hard_pixel_fraction", "iou_loss_weight",
                       "fit_new_classes", "loss_stride", "precise_bn_batches")
# (train_size is the width and height parameters; start_head is no parameter)
NETWORK_PARAMETERS = tuple(name for name in FIXED_BY_CHECKPOINT if name not in ("train_size", "start_head"))


def precision_choice(text: str) -> Optional[bool]:
    """The precision parameter -> ChildConfig.bf16."""
    if text not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {text!r}")
    return PRECISIONS[text]


def newest_loadable_checkpoint(directory: Path, logger=None, bf16: Optional[bool] = None
                               ) -> tuple[Optional[ChildTrainer], Optional[Path]]:
    """The trainer resumed from the newest child_NNNNNN.pt that loads, training on in ``bf16``
    (None: where the CPU has it); damaged ones are skipped."""
    for path in reversed(checkpoint_files(directory)):
        try:
            return ChildTrainer.resume(path, bf16), path
        except CheckpointError as error:
            if logger:
                logger.error(f"skipping damaged checkpoint: {error}")
    return None, None


class ChildTrainerNode(Node):
    def __init__(self, **kwargs):
        super().__init__("child_trainer", **kwargs)
        checkpoint_dir = declare(self, "checkpoint_dir", "", "Checkpoint folder; empty = $QUICKSEG_HOME/checkpoints")
        store_dir = declare(self, "store_dir", "", "Item store read at start; empty = $QUICKSEG_HOME/store; "
                                                    "'none' = only live annotated_images")
        start = declare(self, "start_checkpoint", "", "What a new child starts from: a child start (backbone + "
                                                       "head) or a tutor (backbone); empty = the shipped child "
                                                       "start of the child's backbone and head width")
        self.precision = declare(self, "precision", "auto", "Training precision: bf16 autocast, fp32, or auto = "
                                 "bf16 where the CPU computes it (AVX512-BF16, AMX), fp32 elsewhere (emulated "
                                 "bf16 is about 10x slower)")
        self.config = ChildConfig(
            backbone=declare(self, "backbone", ChildConfig.backbone, "Child backbone (the start checkpoint's)"),
            head_channels=int(declare(self, "head_channels", ChildConfig.head_channels,
                                      "Channels of the paper's head (the start checkpoint's)")),
            train_size=(int(declare(self, "width", ChildConfig.train_size[0], "Training width")),
                        int(declare(self, "height", ChildConfig.train_size[1], "Training height"))),
            batch_size=int(declare(self, "batch_size", ChildConfig.batch_size, "Images per training step")),
            learning_rate=float(declare(self, "learning_rate", ChildConfig.learning_rate,
                                        "Learning rate (step policy)")),
            optimizer=declare(self, "optimizer", ChildConfig.optimizer, "adamw, or sgd (the paper's: momentum "
                                                                        "0.9, weight decay 1e-4; set learning_rate "
                                                                        "0.02 with it)"),
            lr_step_iterations=int(declare(self, "lr_step_iterations", ChildConfig.lr_step_iterations,
                                           "Steps between learning-rate drops")),
            lr_gamma=float(declare(self, "lr_gamma", ChildConfig.lr_gamma, "Learning-rate factor at each drop")),
            lr_min_fraction=float(declare(self, "lr_min_fraction", ChildConfig.lr_min_fraction,
                                          "The step policy's floor, a fraction of learning_rate; 0 = none")),
            lr_restart_on_new_class=bool(declare(self, "lr_restart_on_new_class", ChildConfig.lr_restart_on_new_class,
                                                 "The step policy counts from the newest item's arrival")),
            lr_warmup_iterations=int(declare(self, "lr_warmup_iterations", ChildConfig.lr_warmup_iterations,
                                             "First steps over which the learning rate ramps up; 0 = none")),
            frozen_stages=int(declare(self, "frozen_stages", ChildConfig.frozen_stages,
                                      "Stem + this many backbone stages frozen")),
            bf16=precision_choice(self.precision),
            hard_pixel_fraction=float(declare(self, "hard_pixel_fraction", 1.0, "Loss over this share of the "
                                                                                "hardest pixels; 1 = all")),
            iou_loss_weight=float(declare(self, "iou_loss_weight", ChildConfig.iou_loss_weight,
                                          "Weight of the Lovasz-softmax (per-class IoU) loss added to the "
                                          "cross entropy; 0 = cross entropy alone")),
            fit_new_classes=bool(declare(self, "fit_new_classes", True, "Fit a class's classifier row the first "
                                         "time the class shows in a batch, instead of leaving it to the optimiser")),
            loss_stride=int(declare(self, "loss_stride", ChildConfig.loss_stride, "The loss at 1/this of the "
                                    "labels' size (1, 2 or 4 = the head's own grid, against each cell's class "
                                    "shares): a cheaper step")),
            precise_bn_batches=int(declare(self, "precise_bn_batches", ChildConfig.precise_bn_batches,
                                           "The head's BN statistics recomputed from the last this many "
                                           "batches before each checkpoint and validation; 0 = as trained")),
            weight_average_iterations=int(declare(self, "weight_average_iterations",
                                                  ChildConfig.weight_average_iterations,
                                                  "Checkpoints and validation from a moving average of the "
                                                  "weights over about this many last steps; 0 = as trained")))
        self.checkpoint_interval_s = float(declare(self, "checkpoint_interval_s", 60.0,
                                                   "Seconds of training between checkpoints"))
        self.keep_checkpoints = int(declare(self, "keep_checkpoints", 5, "Checkpoints kept on disk (newest)"))
        self.save_timeout_s = float(declare(self, "save_timeout_s", 60.0, "How long save_checkpoint waits for "
                                                                          "the training loop's next write"))
        self.scene_queue_size = int(declare(self, "scene_queue_size", 16, "Scenes waiting to be trained on"))
        self.validation_every = int(declare(self, "validation_every", 10, "Every n-th scene is kept for validation"))
        self.validation_scenes = int(declare(self, "validation_scenes", 24,
                                             "Scenes in the validation pool; an item taught later still enters it"))
        self.validation_interval_s = float(declare(self, "validation_interval_s", 30.0, "Seconds between "
                                                                                         "validation passes"))
        self.store_poll_s = float(declare(self, "store_poll_s", 2.0, "Seconds between looks for views that reach "
                                          "the store another way than annotated_images (an imported archive); "
                                          "0 = the store is read at start only"))
        threads = int(declare(self, "torch_threads", 0, "torch intra-op threads; 0 = torch's default"))
        self.max_pixels = int(declare(self, "max_pixels", 4096 * 4096, "Larger images are refused"))
        self.checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir else data_home() / "checkpoints"
        if self.checkpoint_interval_s <= 0 or self.keep_checkpoints < 1:  # batch_size: ChildConfig checks it
            raise ValueError("checkpoint_interval_s > 0 and keep_checkpoints >= 1 are required")
        if not 0 < self.save_timeout_s <= 3600:  # also refuses NaN
            raise ValueError(f"save_timeout_s must be in (0, 3600], got {self.save_timeout_s}")
        if not self.store_poll_s >= 0:
            raise ValueError(f"store_poll_s must be 0 or more, got {self.store_poll_s}")
        if self.validation_scenes < 0:
            raise ValueError(f"validation_scenes must be 0 or more, got {self.validation_scenes}")
        if threads > 0:
            torch.set_num_threads(threads)
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        for leftover in self.checkpoint_dir.glob(".child_*.tmp"):  # a write killed half-way
            leftover.unlink(missing_ok=True)
        self.trainer, resumed = newest_loadable_checkpoint(self.checkpoint_dir, self.get_logger(), self.config.bf16)
        if self.trainer is None:
            start_path = Path(start) if start else shipped_start(self.config.backbone, self.config.head_channels)
            self.trainer = ChildTrainer(self.config, {}, start_checkpoint=start_path)
            self.get_logger().info(f"new child ({self.config.backbone}) started from '{start_path.name}'")
        else:
            self.get_logger().info(f"resumed from '{resumed}': version {self.trainer.state.version}, iteration "
                                   f"{self.trainer.state.iteration}, classes {self.trainer.state.labels}")
            self._train_on_as_asked(self.config)
        doubt = learning_rate_doubt(self.config)  # the rate and optimiser it trains with, a resumed child's too
        if doubt:
            self.get_logger().warning(doubt)
        self.get_logger().info(f"training in {'bf16' if self.trainer.bf16 else 'fp32'} (precision "
                               f"{self.precision}; this CPU {'has' if cpu_has_bf16() else 'has no'} bf16 in hardware)")
        self.store = None if store_dir == "none" else ItemStore(Path(store_dir) if store_dir else
                                                                data_home() / "store")
        self.mixer = BatchMixer(self.config.train_size, seed=int(time.time()))

        self._lock = threading.Lock()
        self._scenes: collections.deque = collections.deque()
        self._validation = ValidationPool(self.validation_scenes)
        self._labels: dict[int, str] = dict(self.trainer.state.labels)
        self._seen: set = set()
        self._store_mark = 0  # the newest store record read
        self._poller: Optional[threading.Thread] = None
        self.scenes_received = 0
        self.counts = collections.Counter()
        self._losses: collections.deque = collections.deque(maxlen=50)
        self.train_rate = RateMeter(window_s=10.0)
        self.validation_miou = float("nan")
        self.validation_class_iou: dict[int, float] = {}  # class id -> IoU %, the items the pool shows
        self.history: list[tuple[float, float, float]] = []  # (time, loss, validation mIoU)
        self.last_checkpoint: Optional[Path] = resumed
        self._scene_size_warned = False
        # its version, set with it under the lock: the trainer's own count runs ahead during a write
        self.last_checkpoint_version = self.trainer.state.version if resumed is not None else 0
        self._iteration_saved = self.trainer.state.iteration
        # Save requests are numbered; a write serves the requests made before it started. (A flag
        # cleared by whichever write ended next swallowed a request made during a periodic write.)
        self._save_requests = 0
        self._save_served = 0
        self._last_write_ok = True
        self._saved = threading.Condition(self._lock)
        # forgotten items: every id known forgotten, and those the training loop has yet to take
        self._forgotten: set[int] = set(self.trainer.state.forgotten_classes)
        self._forget_pending: dict[int, str] = {}
        if self.store is not None:  # a checkpoint from before a forget or a rename
            self._note_item_table(self.store.labels(), self.store.forgotten())

        inputs = ReentrantCallbackGroup()
        self.create_subscription(TrainingScene, "training_scenes", self._on_scene, reliable_qos(10),
                                 callback_group=inputs)
        self.create_subscription(AnnotatedImage, "annotated_images", self._on_annotated, reliable_qos(50),
                                 callback_group=inputs)
        self.create_subscription(ItemTable, "items", self._on_item_table, latched_qos(), callback_group=inputs)
        self.status_pub = self.create_publisher(TrainerStatus, "~/status", reliable_qos(10))
        self.checkpoint_pub = self.create_publisher(TrainerStatus, "~/checkpoint", latched_qos())
        self.credit_pub = self.create_publisher(UInt32, "~/scene_queue_free", reliable_qos(10))
        self.create_service(Trigger, "~/save_checkpoint", self._save_checkpoint,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(1.0, self._publish_status)
        self.diagnostics = Diagnostics(self, self._health)
        if resumed is not None:
            self._announce(resumed)
        # training parameters set at run time (`ros2 param set`), for the loop to take between steps
        self._pending_settings: dict = {}
        judge_parameter_changes(self, live=TRAINING_PARAMETERS, apply=self._retune_at_run_time)
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run, name="child_trainer", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------ inputs
    def _on_scene(self, msg: TrainingScene) -> None:
        try:
            image = rgb_from_msg(msg.image, self.max_pixels)
            labels = image_msg_to_array(msg.class_labels, self.max_pixels)
            if labels.shape != image.shape[:2]:
                raise ImageConversionError(f"labels {labels.shape} do not match image {image.shape[:2]}")
        except ImageConversionError as error:
            self.get_logger().warning(f"refused training scene: {error}", throttle_duration_sec=5.0)
            self.counts["scenes refused"] += 1
            return
        size = (image.shape[1], image.shape[0])
        if size != tuple(self.config.train_size) and not self._scene_size_warned:
            # resized to train on (training_stream), but made at the wrong size: enlarged scenes are blurred
            self._scene_size_warned = True
            self.get_logger().warning(
                f"training scenes come at {size[0]}x{size[1]} but the child trains at {self.config.train_size[0]}x"
                f"{self.config.train_size[1]}: they are resized; set the clutter generator's width and height to "
                f"{self.config.train_size[0]} and {self.config.train_size[1]}")
        scene = Scene(image, labels.astype(np.uint16), labels, int(msg.grid_size))
        with self._lock:
            if not self._forgotten.isdisjoint(msg.class_ids):  # made before its item was forgotten
                self.counts["scenes dropped (item forgotten)"] += 1
                return
            self.scenes_received += 1
            if not (self.validation_every > 0 and self.scenes_received % self.validation_every == 0
                    and self._validation.offer(scene)):
                if len(self._scenes) >= self.scene_queue_size:
                    self._scenes.popleft()
                    self.counts["scenes dropped (queue full)"] += 1
                self._scenes.append(scene)
        self._publish_credit()

    def _add_single(self, key, class_id: int, label: str, image, mask) -> None:
        with self._lock:  # under the lock that forgetting takes: an image of an item forgotten meanwhile stays out
            if key in self._seen or class_id in self._forgotten:
                return
            self._seen.add(key)
            self._labels.setdefault(class_id, label)
            self.mixer.add_single(image, mask, class_id)

    def _add_record(self, record) -> None:
        """A stored record (the store at start, or polled) as a single-item image."""
        self._add_single(record_key(record.camera, record.stamp), record.class_id, record.label, record.image,
                         record.mask)

    def _on_annotated(self, msg: AnnotatedImage) -> None:
        try:
            image, mask = annotated_image_arrays(msg, self.max_pixels)
        except ImageConversionError as error:
            self.get_logger().warning(f"refused annotated image: {error}", throttle_duration_sec=5.0)
            return
        if msg.class_id == 0 or not msg.label:
            self.get_logger().warning("refused annotated image without class id or label", throttle_duration_sec=5.0)
            return
        self._add_single(record_key(msg.camera, stamp_seconds(msg.header.stamp)), int(msg.class_id), msg.label,
                         image, mask)

    def _on_item_table(self, msg: ItemTable) -> None:
        self._note_item_table(dict(zip((int(c) for c in msg.class_ids), msg.labels)),
                              dict(zip((int(c) for c in msg.forgotten_class_ids), msg.forgotten_labels)))

    def _note_item_table(self, labels: dict[int, str], forgotten: dict[int, str]) -> None:
        """Take renames, and drop what is queued of newly forgotten items; the training loop
        changes the network's table between two steps (_take_item_changes)."""
        with self._lock:
            self._labels.update({c: label for c, label in labels.items() if c in self._labels})
            new = {c: label for c, label in forgotten.items() if c not in self._forgotten}
            if not new:
                return
            self._forgotten.update(new)
            self._forget_pending.update(new)
            for class_id in new:
                self._labels.pop(class_id, None)
            kept = [scene for scene in self._scenes if self._forgotten.isdisjoint(scene.class_ids)]
            self.counts["scenes dropped (item forgotten)"] += len(self._scenes) - len(kept)
            self._scenes.clear()
            self._scenes.extend(kept)
            self.counts["scenes dropped (item forgotten)"] += self._validation.remove_classes(new)
            removed = self.mixer.remove_classes(new)
        self.get_logger().info(f"forgetting item(s) {', '.join(new.values())}: {removed} single-item image(s) "
                               "dropped")

    def _take_item_changes(self) -> dict[int, str]:
        """Forget what was forgotten and rename what was renamed, in the network's table; returns
        the node's class table, which the network's now agrees with."""
        with self._lock:
            pending, self._forget_pending = self._forget_pending, {}
            labels = dict(self._labels)
        known = self.trainer.forget_classes(pending)
        old = dict(self.trainer.state.labels)
        renamed = self.trainer.rename_classes(labels)  # one snapshot with set_labels' below: no clash
        if renamed:
            self.get_logger().info("renamed " + ", ".join(f"'{old[c]}' to '{labels[c]}' (class {c})" for c in renamed))
        if known:
            self.get_logger().info(f"forgot item(s) {', '.join(pending[c] for c in known)}: out of the class "
                                   "table, a checkpoint without them follows")
        if renamed or known:
            with self._lock:
                self._save_requests += 1  # the server has the new table already; the next checkpoint agrees
        return labels

    def _load_store(self) -> None:
        if self.store is None:
            return
        width, _ = self.config.train_size
        try:
            self._store_mark = self.store.last_record_id()  # before the load: what lands meanwhile is polled
            with self._lock:
                self._labels.update(self.store.labels())
            for record in self.store.load_all(max_size=2 * width):
                self._add_record(record)
        except Exception as error:
            self.get_logger().error(f"reading the item store failed: {error}")
        self.get_logger().info(f"{len(self.mixer)} single-item images from the store")
        if self.store_poll_s > 0:
            self._poller = threading.Thread(target=self._poll_store, name="store_poller", daemon=True)
            self._poller.start()

    def _poll_store(self) -> None:
        """Views that reach the store another way than annotated_images (an imported archive)
        join the single-item images; a frame that came as a message is not read again."""
        width, _ = self.config.train_size
        while not self._stop.wait(self.store_poll_s) and self.context.ok():
            try:
                records, self._store_mark = self.store.poll_new_records(
                    self._store_mark, max_size=2 * width,
                    skip=lambda camera, stamp: record_key(camera, stamp) in self._seen)
                for record in records:
                    self._add_record(record)
                if records:
                    items = sorted({record.label for record in records})
                    self.get_logger().info(f"{len(records)} single-item image(s) of {', '.join(items)} read from "
                                           "the store")
            except Exception as error:  # a damaged record or a busy disk must not end the polling
                self.get_logger().error(f"reading the item store failed: {error}", throttle_duration_sec=10.0)

    def _publish(self, publisher, msg) -> None:
        """Publish unless ROS is shutting down (Ctrl-C, SIGTERM) under the training thread."""
        if self.context.ok():
            try:
                publisher.publish(msg)
            except Exception as error:  # the context went away between the check and the call
                if self.context.ok():
                    raise
                self.get_logger().debug(f"not published while shutting down: {error}")

    def _publish_credit(self) -> None:
        with self._lock:
            free = max(0, self.scene_queue_size - len(self._scenes))
        self._publish(self.credit_pub, UInt32(data=free))

    # ------------------------------------------------------------------ training
    def _next_scene(self) -> Scene:
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline and not self._stop.is_set():
            with self._lock:
                if self._scenes:
                    scene = self._scenes.popleft()
                    break
            time.sleep(0.01)
        else:  # starved of scenes: train on a single-item image rather than wait
            with self._lock:
                self.counts["scene slots without a scene"] += 1
            return self.mixer.random_single()
        self._publish_credit()
        return scene

    def _run(self) -> None:
        self._load_store()
        last_checkpoint = last_validation = time.monotonic()
        started = time.monotonic()
        self._publish_credit()
        while not self._stop.is_set() and self.context.ok():
            self._take_new_settings()
            labels = self._take_item_changes()
            if len(self.mixer) == 0:
                self._stop.wait(0.2)
                continue
            try:
                if set(labels) - set(self.trainer.state.labels):
                    new = self.trainer.set_labels(labels)
                    self.get_logger().info(f"learning new item(s): {', '.join(labels[c] for c in new)}")
                images, targets, _ = self.mixer.batch(self.config.batch_size, self._next_scene)
                if int(targets.max()) >= self.trainer.model.num_classes:  # a scene ahead of the class table
                    self.counts["batches skipped (unknown class)"] += 1
                    self._refresh_labels()
                    continue
                loss = self.trainer.train_step(images, targets)
            except Exception as error:  # keep training: one bad batch must not end the node
                self.get_logger().error(f"training step failed: {type(error).__name__}: {error}",
                                        throttle_duration_sec=5.0)
                self._stop.wait(0.5)
                continue
            self.train_rate.tick(len(images))
            with self._lock:
                self._losses.append(loss)
            now = time.monotonic()
            if now - last_validation >= self.validation_interval_s:
                self._validate()
                last_validation = now
                self.history.append((now - started, float(np.mean(self._losses)), self.validation_miou))
            if now - last_checkpoint >= self.checkpoint_interval_s or self._save_pending():
                self._write_checkpoint()
                last_checkpoint = time.monotonic()

    def _refresh_labels(self) -> None:
        if self.store is not None:
            try:
                with self._lock:
                    self._labels.update(self.store.labels())
            except Exception:
                pass

    def _validate(self) -> None:
        with self._lock:
            scenes = self._validation.scenes()
        if not scenes:
            return
        self.trainer.refresh_batchnorm()  # what the checkpoints carry: validation measures them
        model = ChildModel(self.trainer.inference_network(), self.trainer.state.labels, self.config.train_size)
        confusion = Confusion(self.trainer.model.num_classes)
        present = set()
        for scene in scenes:
            truth = scene.class_labels.astype(np.int64)
            if truth.max() >= self.trainer.model.num_classes:
                continue
            present.update(int(c) for c in np.unique(truth) if c)
            confusion.add(truth, model.probabilities(scene.image).argmax(axis=0))
        self.trainer.model.train()
        if present:
            self.validation_miou = confusion.mean_iou(sorted(present))
            ious = confusion.iou()
            self.validation_class_iou = {c: 100.0 * float(ious[c]) for c in sorted(present)}
            self.trainer.state.validation = {"miou": float(self.validation_miou),
                                             "class_iou": dict(self.validation_class_iou),
                                             "iteration": int(self.trainer.state.iteration)}

    def _save_pending(self) -> bool:
        with self._lock:
            return self._save_requests > self._save_served

    def _write_checkpoint(self) -> None:
        with self._lock:
            serving = self._save_requests
        try:
            path = self.trainer.save(self.checkpoint_dir)
        except OSError as error:  # a full disk: keep training, keep the old checkpoints, say so
            self.get_logger().error(f"cannot write a checkpoint: {error}", throttle_duration_sec=30.0)
            self.trainer.state.version -= 1
            with self._lock:
                self.counts["checkpoint writes failed"] += 1
                self._save_served, self._last_write_ok = serving, False
                self._saved.notify_all()
            return
        for old in checkpoint_files(self.checkpoint_dir)[:-self.keep_checkpoints]:
            old.unlink(missing_ok=True)
        with self._lock:
            self.last_checkpoint, self.last_checkpoint_version = path, self.trainer.state.version
            self._iteration_saved = self.trainer.state.iteration
            self._save_served, self._last_write_ok = serving, True
            self._saved.notify_all()
        self._announce(path)

    def _save_checkpoint(self, _request, response):
        if len(self.mixer) == 0:
            response.success, response.message = False, "nothing to save: no item taught yet"
            return response
        with self._lock:
            self._save_requests += 1
            ticket = self._save_requests
            served = self._saved.wait_for(lambda: self._save_served >= ticket, timeout=self.save_timeout_s)
            version, path = self.last_checkpoint_version, self.last_checkpoint
            failed = served and not self._last_write_ok
        response.success = served and not failed
        response.message = (f"wrote version {version}: {path}" if response.success else
                            "checkpoint write failed (see the log)" if failed else
                            f"no checkpoint written within {self.save_timeout_s:g} s (save_timeout_s): the "
                            "training step under way and the write take longer; the write still comes, "
                            "announced on child_trainer/checkpoint")
        return response

    # ------------------------------------------------------------------ outputs
    def _status_msg(self) -> TrainerStatus:
        msg = TrainerStatus()
        msg.header.stamp = self.get_clock().now().to_msg()
        state = self.trainer.state
        msg.iteration, msg.images_seen = state.iteration, state.images_seen
        with self._lock:
            msg.loss = float(np.mean(self._losses)) if self._losses else float("nan")
            path, version = self.last_checkpoint, self.last_checkpoint_version
        msg.images_per_second = float(self.train_rate.rate())
        table = dict(sorted(state.labels.items()))
        msg.class_ids, msg.class_labels = list(table), list(table.values())
        msg.model_version = version if path else 0
        msg.checkpoint_path = str(path or "")
        msg.validation_miou = float(self.validation_miou)
        class_iou = dict(self.validation_class_iou)
        msg.validation_class_iou = [class_iou.get(c, float("nan")) for c in table]
        return msg

    def _publish_status(self) -> None:
        self._publish(self.status_pub, self._status_msg())

    def _retune_at_run_time(self, changes: dict) -> Optional[str]:
        """A run-time change of training parameters: checked as a new child's would be, then left
        for the training loop (it takes them between two steps); the reason when refused."""
        with self._lock:
            wanted = {**self._pending_settings, **changes}
            try:
                replace(self.trainer.config, **wanted)
            except ValueError as error:
                return str(error)
            self._pending_settings = wanted
        return None

    def _take_new_settings(self) -> None:
        with self._lock:
            settings, self._pending_settings = self._pending_settings, {}
        if not settings:
            return
        try:
            changed = self.trainer.retune(**settings)
        except ValueError as error:  # checked when set: only a race of two requests gets here
            self.get_logger().error(f"training settings not taken: {error}")
            return
        self.config = self.trainer.config
        for name, (old, new) in changed.items():
            self.get_logger().info(f"{name}: {new!r} from step {self.trainer.state.iteration} on (was {old!r})")

    def _train_on_as_asked(self, asked: ChildConfig) -> None:
        """A resumed child trains on with this node's training parameters (a cell restarted with
        a new rate gets it); its network stays the checkpoint's, and a parameter asking for another
        is reported and set back to what runs, so that the parameters tell the truth."""
        for name, (stored, now) in self.trainer.retune(**{n: getattr(asked, n) for n in TRAINING_PARAMETERS}).items():
            self.get_logger().info(f"{name}: {now!r}, as the parameter says (the checkpoint trained with {stored!r})")
        self.config = self.trainer.config
        kept = [Parameter(name, value=getattr(self.config, name)) for name in NETWORK_PARAMETERS
                if getattr(self.config, name) != getattr(asked, name)]
        kept += [Parameter(name, value=stored) for name, stored, wanted
                 in zip(("width", "height"), self.config.train_size, asked.train_size) if stored != wanted]
        for parameter in kept:
            self.get_logger().warning(
                f"{parameter.name} stays {parameter.value!r}, the resumed child's (the parameter said "
                f"{self.get_parameter(parameter.name).value!r}): its checkpoint fixes its network; for "
                f"another, move the checkpoints out of '{self.checkpoint_dir}' and a new child starts")
        if kept:
            self.set_parameters(kept)

    def _announce(self, path: Path) -> None:
        msg = self._status_msg()
        msg.checkpoint_path = str(path)
        self._publish(self.checkpoint_pub, msg)
        self.get_logger().info(f"checkpoint version {msg.model_version}: {path}")

    def _health(self):
        with self._lock:
            queued, validation = len(self._scenes), len(self._validation)
            values = {"iteration": self.trainer.state.iteration, "images per s": self.train_rate.rate(),
                      "scene queue": queued, "validation scenes": validation, "singles": len(self.mixer),
                      "classes": len(self.trainer.state.labels), "version": self.trainer.state.version,
                      "validation mIoU": self.validation_miou, **self.counts}
        if len(self.mixer) == 0:
            return Diagnostics.WARN, "waiting for the first annotated image", values
        if self.counts["checkpoint writes failed"]:
            return Diagnostics.ERROR, "checkpoint writes fail (disk full?)", values
        if self.train_rate.rate() == 0:
            return Diagnostics.WARN, "not training", values
        miou = "" if math.isnan(self.validation_miou) else f", validation mIoU {self.validation_miou:.1f}"
        return Diagnostics.OK, f"training {self.train_rate.rate():.1f} images/s{miou}", values

    def destroy_node(self):
        self._stop.set()
        if self._worker.is_alive():
            self._worker.join(timeout=30.0)
        last = self.last_checkpoint
        if self.trainer.state.iteration and (last is None or self._iteration_saved != self.trainer.state.iteration):
            try:  # a clean stop keeps every step trained
                path = self.trainer.save(self.checkpoint_dir)
                self.get_logger().info(f"final checkpoint version {self.trainer.state.version}: {path}")
            except OSError as error:
                self.get_logger().error(f"cannot write the final checkpoint: {error}")
        if self._poller is not None:  # before the store closes under it
            self._poller.join(timeout=10.0)
        if self.store is not None:
            self.store.close()
        return super().destroy_node()


def main(args=None) -> None:
    run_node(ChildTrainerNode, "child_trainer", args)


if __name__ == "__main__":
    main()
