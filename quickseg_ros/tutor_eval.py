"""Test sets and classic baselines for the tutor's labels (novel items only). Plain Python.

Two sets, reported separately:
  * rendered: the rendered turntable views of the novel items, with their exact masks (the
    modality the cell sees). The empty-platform image that background subtraction needs is
    made by inpainting a generous region around the item, which tells the baseline roughly
    where the item is: if anything this favours the baseline.
  * composites: cut-outs of the other novel items' photos pasted on empty platforms; the
    mask is exact by construction and the empty platform is the image before pasting.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import cv2
import numpy as np

from .fusion import box_iou, mask_box, mask_iou
from .refinement import RefineConfig
from .tutor_data import empty_platforms, largest_filled_component, load_photo_cutouts, load_split, load_views, paste


@dataclass
class LabelledImage:
    image: np.ndarray  # RGB
    mask: np.ndarray  # bool
    empty: np.ndarray  # RGB empty platform as the same camera sees it
    label: str
    camera: str = ""  # the turntable camera of a rendered view


def rendered_test_set(data_root: Path, split: str = "novel") -> list[LabelledImage]:
    """The rendered turntable views of the ``split``'s items (novel: the test set), with their
    exact masks and the empty platform each camera sees."""
    views = load_views(data_root, load_split(data_root)[split])
    platforms = empty_platforms(views)
    return [LabelledImage(v.image, v.mask > 0, p, v.label, v.camera) for v, p in zip(views, platforms)]


def composite_test_set(data_root: Path, per_item: int = 8, seed: int = 11) -> list[LabelledImage]:
    split = load_split(data_root)
    rendered = set(p.name for p in (data_root / "rendered_dev" / "teach").iterdir())
    photo_items = [i for i in split["novel"] if i not in rendered]
    cutouts = load_photo_cutouts(data_root, photo_items)
    platforms = empty_platforms(load_views(data_root, [i for i in split["novel"] if i in rendered])[::7])
    rng = np.random.default_rng(seed)
    images = []
    for item, cutout in zip(photo_items, cutouts):
        for _ in range(per_item):
            empty = platforms[rng.integers(len(platforms))]
            canvas = empty.copy()
            masks: list[np.ndarray] = []
            scale = rng.uniform(0.18, 0.4) * 480 / max(cutout.mask.shape)
            paste(canvas, masks, cutout, scale, int(rng.uniform(0.35, 0.65) * 640), int(rng.uniform(0.4, 0.7) * 480),
                  rng.uniform(-180, 180))
            if masks and masks[0].sum() > 200:
                images.append(LabelledImage(canvas, masks[0] > 0, empty, item))
    return images


def _largest_filled_component(binary: np.ndarray) -> np.ndarray:
    binary = cv2.morphologyEx(binary.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return largest_filled_component(binary, close=7)


def background_subtraction(image: np.ndarray, empty: np.ndarray) -> np.ndarray:
    """Classic OpenCV background subtraction: |image - empty platform| in Lab, Otsu threshold,
    morphology, largest component with holes filled."""
    difference = cv2.absdiff(cv2.cvtColor(image, cv2.COLOR_RGB2LAB), cv2.cvtColor(empty, cv2.COLOR_RGB2LAB))
    magnitude = cv2.GaussianBlur(difference.max(axis=2), (5, 5), 0)
    _, binary = cv2.threshold(magnitude, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return _largest_filled_component(binary)


def otsu_threshold(image: np.ndarray) -> np.ndarray:
    """Colour/Otsu threshold: Otsu on grey levels, the polarity whose largest blob is nearer the
    image centre (the item sits on the platform centre)."""
    grey = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), (5, 5), 0)
    _, binary = cv2.threshold(grey, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    h, w = grey.shape
    best, best_distance = np.zeros((h, w), bool), np.inf
    for candidate in (binary, 1 - binary):
        blob = _largest_filled_component(candidate)
        if blob.any() and blob.mean() < 0.5:
            ys, xs = np.nonzero(blob)
            distance = np.hypot(xs.mean() - w / 2, ys.mean() - h / 2)
            if distance < best_distance:
                best, best_distance = blob, distance
    return best


iou = mask_iou  # the name the demo and the benchmarks use


def annotation_segmenter(model, accepted: Optional[list] = None, mask_priority: float = 1.0,
                         box_priority: float = 0.5, refine: Optional[RefineConfig] = RefineConfig(),
                         mask_threshold: Optional[float] = None
                         ) -> Callable[[LabelledImage], tuple[np.ndarray, Optional[tuple]]]:
    """What enters the training set, for score_masks: the fused mask and final box of the
    Annotator (by default p_m > p_b, the tutor's mask refined; ``refine`` None: as the tutor
    gives it; ``mask_threshold`` None: the annotator's default); each gate decision is appended
    to ``accepted``."""
    from .annotator import MASK_THRESHOLD, Annotator

    annotator = Annotator(model, mask_priority, box_priority, refine=refine,
                          mask_threshold=MASK_THRESHOLD if mask_threshold is None else mask_threshold)

    def segment(sample: LabelledImage):
        (annotation,) = annotator.annotate([sample.image])
        if accepted is not None:
            accepted.append(annotation.accepted)
        return annotation.fused.mask > 0, annotation.final_box
    return segment


def score_masks(test_set: list[LabelledImage], segment: Callable[[LabelledImage], tuple[np.ndarray, Optional[tuple]]],
                errors: Optional["MaskErrors"] = None):
    """Mean mask IoU and box IoU in percent; ``segment`` returns (mask, box or None); each
    image's mask is also added to ``errors``, if given."""
    mask_ious, box_ious = [], []
    for sample in test_set:
        mask, box = segment(sample)
        mask_ious.append(iou(mask, sample.mask))
        box_ious.append(box_iou(box, mask_box(sample.mask)) if box is not None else 0.0)
        if errors is not None:
            errors.add(sample, mask)
    return 100 * float(np.mean(mask_ious)), 100 * float(np.mean(box_ious))


class MaskErrors:
    """Where masks go wrong: mask mIoU per item and per camera, and of the wrong pixels the share
    that is platform taken for the item (too much) rather than item missed."""

    def __init__(self):
        self.ious: dict[tuple[str, str], list[float]] = {}
        self.too_much, self.missed = 0, 0

    def add(self, sample: LabelledImage, mask: np.ndarray) -> None:
        self.ious.setdefault((sample.label, sample.camera), []).append(iou(mask, sample.mask))
        self.too_much += int((mask & ~sample.mask).sum())
        self.missed += int((~mask & sample.mask).sum())

    def by(self, key: str) -> dict[str, float]:
        """Mask mIoU in percent per ``key`` ("item" or "camera")."""
        index = 0 if key == "item" else 1
        grouped: dict[str, list[float]] = {}
        for names, values in self.ious.items():
            grouped.setdefault(names[index], []).extend(values)
        return {name: 100 * float(np.mean(v)) for name, v in sorted(grouped.items())}

    def too_much_share(self) -> float:
        return self.too_much / max(1, self.too_much + self.missed)
