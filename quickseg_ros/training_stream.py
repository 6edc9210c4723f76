"""The child's training batches: single-item images and synthetic scenes at 1:3. Plain Python.

Single-item images come from the item store (the tutor's fused masks), scenes from clutter
synthesis; both are brought to the training size here. Items can be added at any time and
are in the very next batch's choices.
"""
from __future__ import annotations

import threading
from collections import Counter
from typing import Callable, Optional

import cv2
import numpy as np

from .clutter import Scene


class BatchMixer:
    def __init__(self, train_size: tuple[int, int], singles_per_scenes: tuple[int, int] = (1, 3), seed: int = 0):
        self.train_size = train_size
        self.pattern = [True] * singles_per_scenes[0] + [False] * singles_per_scenes[1]
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._singles: list[tuple[np.ndarray, np.ndarray, int]] = []  # image, labels, class id
        self._slot = 0

    def add_single(self, image: np.ndarray, mask: np.ndarray, class_id: int) -> None:
        """A tutor-labelled single-item image: its label map is class_id where the mask is set."""
        width, height = self.train_size
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
        labels = np.where(cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST) > 0,
                          class_id, 0).astype(np.uint16)
        with self._lock:
            self._singles.append((image, labels, int(class_id)))

    def remove_classes(self, class_ids) -> int:
        """Forgotten items: their single-item images leave the mix. Returns how many left."""
        gone = {int(c) for c in class_ids}
        with self._lock:
            kept = [single for single in self._singles if single[2] not in gone]
            removed, self._singles = len(self._singles) - len(kept), kept
        return removed

    def __len__(self) -> int:
        with self._lock:
            return len(self._singles)

    def random_single(self) -> Scene:
        """A stored single-item image as a scene (grid size 0): what a trainer starved of scenes
        trains on instead of waiting. Raises LookupError while there is none."""
        with self._lock:
            if not self._singles:
                raise LookupError("no single-item image yet")
            image, labels, _ = self._singles[self._rng.integers(len(self._singles))]
        return Scene(image, labels, labels, 0)

    def batch(self, size: int, next_scene: Callable[[], Scene]) -> tuple[np.ndarray, np.ndarray, int]:
        """``size`` images and labels; slots follow the single:scene pattern (1:3 by default),
        a single slot takes a scene while no single-item image exists yet. Returns
        (images (N, H, W, 3) uint8, labels (N, H, W) int64, singles used)."""
        width, height = self.train_size
        images = np.zeros((size, height, width, 3), np.uint8)
        labels = np.zeros((size, height, width), np.int64)
        singles = 0
        for i in range(size):
            with self._lock:
                want_single = self.pattern[self._slot % len(self.pattern)] and bool(self._singles)
                self._slot += 1
                pick = self._singles[self._rng.integers(len(self._singles))] if want_single else None
            if pick is not None:
                image, label, _ = pick
                if self._rng.random() < 0.5:  # mirror: the cheapest augmentation that still helps
                    image, label = image[:, ::-1], label[:, ::-1]
                singles += 1
            else:
                scene = next_scene()
                image, label = scene.image, scene.class_labels
                if image.shape[1] != width or image.shape[0] != height:
                    image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
                    label = cv2.resize(label, (width, height), interpolation=cv2.INTER_NEAREST)
            images[i], labels[i] = image, label
        return images, labels, singles


class ValidationPool:
    """The synthetic scenes held out to validate the child on, in which every item taught shows.

    It fills with the scenes offered (each ``validation_every``-th the trainer receives) up to
    ``capacity``. Once full, a scene offered still comes in where it shows an item that fewer
    than ``min_scenes`` of the pool's scenes show: an item taught since the pool filled. It takes
    the place of the scene whose rarest item is the most common, so no other item falls below
    ``min_scenes`` for it. A pool that only filled once would never validate an item taught an
    hour in, and its validation mIoU would say nothing of the item a person has just taught."""

    def __init__(self, capacity: int, min_scenes: Optional[int] = None):
        if capacity < 0:
            raise ValueError(f"capacity must be 0 or more, got {capacity}")
        self.capacity = capacity
        self.min_scenes = max(1, capacity // 6) if min_scenes is None else int(min_scenes)
        self._scenes: list[Scene] = []
        self._classes: list[frozenset] = []

    def __len__(self) -> int:
        return len(self._scenes)

    def scenes(self) -> list[Scene]:
        return list(self._scenes)

    def offer(self, scene: Scene) -> bool:
        """True where the pool took the scene (it is then held out, not trained on)."""
        classes = frozenset(scene.class_ids)
        if len(self._scenes) < self.capacity:
            self._scenes.append(scene)
            self._classes.append(classes)
            return True
        if not self._scenes:
            return False
        counts = Counter(c for shown in self._classes for c in shown)
        if all(counts[c] >= self.min_scenes for c in classes):
            return False  # nothing in it that the pool lacks
        # the scene whose rarest item is the most common; the oldest of equals
        rarest = [min((counts[c] for c in shown), default=len(self._scenes) + 1) for shown in self._classes]
        k = max(range(len(rarest)), key=lambda i: (rarest[i], -i))
        if rarest[k] <= self.min_scenes:
            return False  # every scene holds an item the pool cannot spare
        self._scenes[k], self._classes[k] = scene, classes
        return True

    def remove_classes(self, class_ids) -> int:
        """Forgotten items: the scenes showing them leave the pool. Returns how many left."""
        gone = {int(c) for c in class_ids}
        kept = [(s, c) for s, c in zip(self._scenes, self._classes) if gone.isdisjoint(c)]
        removed = len(self._scenes) - len(kept)
        self._scenes, self._classes = [s for s, _ in kept], [c for _, c in kept]
        return removed
