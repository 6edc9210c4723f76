"""How well the child segments and separates items in cluttered scenes. Plain Python.

Used by the benchmarks and by the main job's report: semantic mIoU from one confusion matrix
over a whole test set, and instance AP50 (mask and box) with greedy score-ordered matching.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

import cv2
import numpy as np

from .fusion import box_iou, mask_box
from .paths import file_in_folder
from .tutor_data import read_rgb


@dataclass
class InstanceScene:
    image: np.ndarray  # RGB
    instance_labels: np.ndarray  # uint16, 0 = background
    instance_items: dict[int, str]  # instance id -> item label
    # instances lying with a side up that the item's teaching views never showed (the rendered
    # tote: the scans' unscanned side, which the turntable kept face down), for error analysis
    unseen_side_up: frozenset[int] = frozenset()
    # how many pixels a metre at the items spans in the image (0 = unknown): the rendered tote's
    # focal length over its camera's distance, for sizes such as a suction cup's in pixels
    pixels_per_metre: float = 0.0

    def class_map(self, class_of_label: dict[str, int]) -> np.ndarray:
        """uint16 class ids (0 = background; an item the child does not know stays 0)."""
        lut = np.zeros(int(self.instance_labels.max()) + 1, np.uint16)
        for instance_id, item in self.instance_items.items():
            if instance_id < len(lut):
                lut[instance_id] = class_of_label.get(item, 0)
        return lut[self.instance_labels]

    def item_masks(self) -> dict[str, list[np.ndarray]]:
        """Each item's true instances as bool masks (an instance with no pixel left is none)."""
        masks: dict[str, list[np.ndarray]] = {}
        for instance_id, item in self.instance_items.items():
            mask = self.instance_labels == instance_id
            if mask.any():
                masks.setdefault(item, []).append(mask)
        return masks


SHIPPED_TOTE_SCENES = Path(__file__).resolve().parent / "data" / "tote_scenes"


def load_rendered_clutter(folder: Path = SHIPPED_TOTE_SCENES) -> list[InstanceScene]:
    """Rendered tote scenes (true 3D occlusion): <scene>.jpg, <scene>_inst.png, <scene>.json, as
    in rendered_dev/clutter (the 30 scenes ship in quickseg_ros/data/tote_scenes); an instance
    whose json says ``scanned_side_up: false`` goes into the scene's ``unseen_side_up``; its
    ``pixels_per_metre`` is the camera's focal length over its ``camera_distance_m``."""
    folder = Path(folder)
    scenes = []
    for meta_path in sorted(folder.glob("[0-9][0-9][0-9][0-9].json")):
        meta = json.loads(meta_path.read_text())
        # the json's file names are read from a file: checked before they become paths
        instance_path = file_in_folder(folder, meta["instance_map"], meta_path.name)
        instances = cv2.imread(str(instance_path), cv2.IMREAD_UNCHANGED)
        if instances is None or instances.ndim != 2:
            raise FileNotFoundError(f"instance map of {meta_path.name} cannot be read as one channel: "
                                    f"'{instance_path}'")
        image = read_rgb(file_in_folder(folder, meta["image"], meta_path.name))
        if image.shape[:2] != instances.shape:
            raise ValueError(f"{meta_path.name}: its image is {image.shape[1]}x{image.shape[0]}, its instance map "
                             f"{instances.shape[1]}x{instances.shape[0]}")
        unseen = frozenset(int(i["id"]) for i in meta["instances"] if not i.get("scanned_side_up", True))
        pixels_per_metre = (meta["intrinsics"]["fx"] / meta["camera_distance_m"]
                            if "camera_distance_m" in meta and "intrinsics" in meta else 0.0)
        scenes.append(InstanceScene(image, instances.astype(np.uint16),
                                    {int(i["id"]): str(i["item"]) for i in meta["instances"]}, unseen,
                                    pixels_per_metre))
    return scenes


class Confusion:
    """Pixel confusion matrix accumulated over scenes; IoU per class and their mean."""

    def __init__(self, num_classes: int):
        self.matrix = np.zeros((num_classes, num_classes), np.int64)

    def add(self, truth: np.ndarray, predicted: np.ndarray) -> None:
        n = len(self.matrix)
        index = truth.astype(np.int64).ravel() * n + np.minimum(predicted.astype(np.int64).ravel(), n - 1)
        self.matrix += np.bincount(index, minlength=n * n).reshape(n, n)

    def without_truth(self, classes: Iterable[int]) -> "Confusion":
        """The matrix with the pixels whose truth is one of ``classes`` not counted."""
        rest = Confusion(len(self.matrix))
        rest.matrix = self.matrix.copy()
        rest.matrix[list(classes)] = 0
        return rest

    def iou(self) -> np.ndarray:
        tp = np.diag(self.matrix).astype(np.float64)
        union = self.matrix.sum(0) + self.matrix.sum(1) - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(union > 0, tp / union, np.nan)

    def mean_iou(self, classes: Iterable[int]) -> float:
        """Mean IoU in percent over ``classes`` (the items of the test set; background excluded)."""
        values = self.iou()[list(classes)]
        return 100.0 * float(np.nanmean(values)) if len(values) else float("nan")


def semantic_scores(scenes: Sequence[InstanceScene], predict: Callable[[np.ndarray], np.ndarray],
                    labels: dict[int, str], left_out: Iterable[str] = ()) -> dict:
    """``predict``: RGB image -> uint16 class map. Returns mIoU over the items in the scenes and
    each item's IoU, in percent. With ``left_out`` (labels), also "per_item_without_left_out":
    every other item's IoU with the left-out items' true pixels not counted, so that an item the
    child was not taught yet, whose pixels it must give to others, does not count against them."""
    class_of_label = {label: class_id for class_id, label in labels.items()}
    confusion = Confusion(max(labels, default=0) + 1)
    present: set[int] = set()
    for scene in scenes:
        truth = scene.class_map(class_of_label)
        present.update(int(c) for c in np.unique(truth) if c)
        confusion.add(truth, predict(scene.image))
    ious = confusion.iou()
    scores = {"miou": confusion.mean_iou(sorted(present)),
              "per_item": {labels[c]: 100.0 * float(ious[c]) for c in sorted(present)}}
    left_out_ids = {class_of_label[label] for label in left_out if label in class_of_label}
    if left_out_ids:
        rest = confusion.without_truth(left_out_ids).iou()
        scores["per_item_without_left_out"] = {labels[c]: 100.0 * float(rest[c])
                                               for c in sorted(present - left_out_ids)}
    return scores


def asked_items(scene: InstanceScene, min_pixels: int = 80) -> list[tuple[str, int]]:
    """The items a planner working through an order would ask for in ``scene``: each item
    whose largest true instance shows at least ``min_pixels`` (the detection server's
    ``min_instance_pixels``: what is hidden all but a sliver is not asked for), with that
    instance's id, in the items' order."""
    sizes = np.bincount(scene.instance_labels.ravel(), minlength=max(scene.instance_items, default=0) + 1)
    largest: dict[str, int] = {}
    for instance, item in scene.instance_items.items():
        if item not in largest or sizes[instance] > sizes[largest[item]]:
            largest[item] = instance
    return [(item, largest[item]) for item in sorted(largest) if sizes[largest[item]] >= min_pixels]


PICK_OUTCOMES = ("on the item", "on another item", "on the tote", "nothing found")


def pick_outcome(scene: InstanceScene, item: str, point: Optional[tuple[int, int]]) -> str:
    """Where a pick asked for ``item`` at ``point`` (column, row; None: nothing found) lands in
    the scene's exact instance masks: one of PICK_OUTCOMES."""
    if point is None:
        return "nothing found"
    instance = int(scene.instance_labels[point[1], point[0]])
    if instance == 0:
        return "on the tote"
    return "on the item" if scene.instance_items.get(instance) == item else "on another item"


@dataclass(frozen=True)
class PredictedInstance:
    class_id: int
    score: float
    mask: np.ndarray  # bool, full image


def average_precision_50(scenes: Sequence[InstanceScene], detect: Callable[[np.ndarray], list[PredictedInstance]],
                         labels: dict[int, str]) -> dict:
    """Mask AP50 and box AP50 (percent, mean over the items present): per class, predictions by
    descending score match the unmatched true instance of highest IoU >= 0.5."""
    class_of_label = {label: class_id for class_id, label in labels.items()}
    records = {"mask": {}, "box": {}}  # kind -> class -> list of (score, is_true_positive)
    truths: dict[int, int] = {}
    for scene in scenes:
        truth_masks = {class_of_label[item]: masks for item, masks in scene.item_masks().items()
                       if item in class_of_label}
        for class_id, masks in truth_masks.items():
            truths[class_id] = truths.get(class_id, 0) + len(masks)
        predictions = [(p.class_id, p.score, p.mask) for p in detect(scene.image)]
        for kind, hits in match_at_50(truth_masks, predictions).items():
            for class_id, score, hit in hits:
                records[kind].setdefault(class_id, []).append((score, hit))
    result = {}
    for kind in ("mask", "box"):
        aps = [ap_from_matches(records[kind].get(c, []), n) for c, n in sorted(truths.items())]
        result[f"{kind}_ap50"] = 100.0 * float(np.mean(aps)) if aps else float("nan")
    return result


def match_at_50(truth_masks: dict, predictions: Sequence[tuple]) -> dict[str, list[tuple]]:
    """One scene's predictions (class, score, bool mask) matched to its true instances (class ->
    masks), by mask IoU and by box IoU: by descending score, each takes the unmatched true
    instance of its class with the highest IoU >= 0.5. Returns kind -> [(class, score, hit)]."""
    ordered = sorted(predictions, key=lambda p: -p[1])
    matched = {}
    for kind in ("mask", "box"):
        taken = {c: [False] * len(m) for c, m in truth_masks.items()}
        hits = []
        for class_id, score, predicted in ordered:
            candidates = truth_masks.get(class_id, [])
            best, best_iou = -1, 0.5
            for k, truth in enumerate(candidates):
                if taken[class_id][k]:
                    continue
                if kind == "mask":
                    union = np.logical_or(truth, predicted).sum()
                    value = np.logical_and(truth, predicted).sum() / union if union else 0.0
                else:
                    value = box_iou(mask_box(truth), mask_box(predicted))
                if value >= best_iou:
                    best, best_iou = k, value
            if best >= 0:
                taken[class_id][best] = True
            hits.append((class_id, score, best >= 0))
        matched[kind] = hits
    return matched


def ap_from_matches(scored: list[tuple[float, bool]], positives: int) -> float:
    """Average precision (0..1) of (score, hit) pairs against ``positives`` true instances: the
    area under the precision envelope (all-point interpolation, as VOC 2010+ and COCO)."""
    if positives == 0:
        return float("nan")
    if not scored:
        return 0.0
    hits = np.array([tp for _, tp in sorted(scored, key=lambda s: -s[0])], np.float64)
    tp = np.cumsum(hits)
    precision = tp / np.arange(1, len(hits) + 1)
    recall = tp / positives
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    previous = np.concatenate([[0.0], recall[:-1]])
    return float(np.sum((recall - previous) * precision))


def tutor_box_finder(tutor, box_threshold: float = 0.3) -> Callable:
    """The instance detector's ``find_boxes`` from a TutorModel: boxes at each image's own scale."""
    def find_boxes(images: list[np.ndarray]):
        return tutor.find_boxes(images, box_threshold)
    return find_boxes


def overlay(image: np.ndarray, class_map: np.ndarray, labels: dict[int, str],
            boxes: Optional[Sequence[tuple[int, tuple[int, int, int, int]]]] = None,
            picks: Optional[Sequence[tuple[int, int, float]]] = None) -> np.ndarray:
    """RGB picture of a class map (and optional (class id, box) pairs, and pick points (x, y,
    clearance): a dot in a circle as wide as the clearance) over the image."""
    rng = np.random.default_rng(3)
    palette = rng.integers(40, 255, (max(labels, default=0) + 2, 3)).astype(np.uint8)
    palette[0] = 0
    colours = palette[np.minimum(class_map, len(palette) - 1)]
    out = np.where(class_map[..., None] > 0, (0.45 * image + 0.55 * colours).astype(np.uint8), image)
    for class_id, (x, y, w, h) in boxes or []:
        colour = tuple(int(v) for v in palette[min(class_id, len(palette) - 1)])
        cv2.rectangle(out, (x, y), (x + w - 1, y + h - 1), colour, 2)
        cv2.putText(out, labels.get(class_id, str(class_id)), (x + 2, max(12, y + 12)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (255, 255, 255), 1, cv2.LINE_AA)
    for x, y, clearance in picks or []:
        cv2.circle(out, (int(x), int(y)), max(2, int(clearance)), (255, 255, 255), 1, cv2.LINE_AA)
        cv2.circle(out, (int(x), int(y)), 2, (255, 255, 255), -1, cv2.LINE_AA)
    return np.ascontiguousarray(out)
