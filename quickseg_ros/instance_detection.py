"""Instance detection (Kumar & Behera, Sec. III-E): the child's class labels give one masked
image per present class, the tutor finds every instance's box in those images, and each
instance is its box intersected with its class mask. Plain Python.

The masked images are mostly black, and on a CPU the tutor's cost is its input's area, so
each connected piece of a class's mask is cut out and all of them are packed, apart, into one
mosaic: one tutor pass whose cost follows the area the items cover, not the number of classes
present (a whole 640x480 detection on the rendered tote: 65 ms p50 against 138 ms with one
masked image per class; bench/results/child.md).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import cv2
import numpy as np

from .fusion import box_iou, mask_box


Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class DetectedInstance:
    class_id: int
    label: str
    instance_id: int  # its value in Detection.instance_labels
    score: float
    box: Box  # x, y, width, height of its pixels
    pixels: int
    pick: tuple[int, int]  # column, row of its pixel farthest from every pixel not its own (pick_point)
    pick_clearance: float  # that pixel's distance in pixels to the nearest pixel not its own


@dataclass
class Detection:
    instances: list[DetectedInstance]
    class_labels: np.ndarray  # uint16 (H, W), 0 = background
    instance_labels: np.ndarray  # uint16 (H, W), 0 = none
    inference_ms: float


@dataclass(frozen=True)
class Tile:
    """One class's masked region in the mosaic."""
    class_id: int
    x: int  # the region's left edge in the image
    y: int
    width: int
    height: int
    mosaic_x: int  # where it sits in the mosaic
    mosaic_y: int

    def holds(self, cx: float, cy: float) -> bool:
        return (self.mosaic_x <= cx < self.mosaic_x + self.width
                and self.mosaic_y <= cy < self.mosaic_y + self.height)


def shelf_pack(sizes: Sequence[tuple[int, int]], width: int, gap: int) -> tuple[list[tuple[int, int]], int]:
    """(w, h) rectangles, each at most ``width`` wide -> their top-left corners in a strip of that
    width, ``gap`` pixels apart (tallest first, left to right, shelf by shelf), and the strip's
    height."""
    order = sorted(range(len(sizes)), key=lambda k: -sizes[k][1])
    corners: list[tuple[int, int]] = [(0, 0)] * len(sizes)
    x = y = shelf_height = 0
    for k in order:
        w, h = sizes[k]
        if w > width:
            raise ValueError(f"a {w} pixel wide region does not fit a {width} pixel wide mosaic")
        if x and x + w > width:
            x, y, shelf_height = 0, y + shelf_height + gap, 0
        corners[k] = (x, y)
        x += w + gap
        shelf_height = max(shelf_height, h)
    return corners, (y + shelf_height if sizes else 0)


def masked_mosaic(image: np.ndarray, masks: Sequence[np.ndarray], class_ids: Sequence[int], margin: int = 4,
                  gap: int = 16, multiple: int = 32,
                  height_step: Optional[int] = None) -> tuple[np.ndarray, list[Tile]]:
    """Each mask's masked image cut to the mask's box (+ ``margin``), packed ``gap`` pixels
    apart (black, so the tutor never joins two tiles) into one image as wide as ``image``
    padded to a multiple of ``multiple`` (the tutor's stride), and as tall as the tiles need,
    padded to a multiple of ``height_step`` (default ``multiple``): few distinct heights, few
    input shapes for the tutor (oneDNN prepares each new shape once, at a cost)."""
    pieces = []
    for mask in masks:
        x, y, bw, bh = cv2.boundingRect(mask.view(np.uint8) if mask.dtype == bool else mask.astype(np.uint8))
        pieces.append((x, y, mask[y:y + bh, x:x + bw]))
    return pieces_mosaic(image, pieces, class_ids, margin, gap, multiple, height_step)


def pieces_mosaic(image: np.ndarray, pieces: Sequence[tuple[int, int, np.ndarray]], class_ids: Sequence[int],
                  margin: int = 4, gap: int = 16, multiple: int = 32,
                  height_step: Optional[int] = None) -> tuple[np.ndarray, list[Tile]]:
    """masked_mosaic of masks given as (x, y, the mask cut to its box at x, y): what connected
    components give at once, with no whole-frame mask per piece to make and scan again."""
    h, w = image.shape[:2]
    regions = []
    for x, y, crop in pieces:
        bh, bw = crop.shape
        x0, y0 = max(0, x - margin), max(0, y - margin)
        regions.append((x0, y0, min(w, x + bw + margin) - x0, min(h, y + bh + margin) - y0))
    width = -(-w // multiple) * multiple
    corners, height = shelf_pack([(rw, rh) for _, _, rw, rh in regions], width, gap)
    step = height_step or multiple
    mosaic = np.zeros((max(step, -(-height // step) * step), width, 3), np.uint8)
    tiles = []
    for class_id, (x, y, crop), (x0, y0, rw, rh), (mx, my) in zip(class_ids, pieces, regions, corners):
        bh, bw = crop.shape
        target = mosaic[my + y - y0:my + y - y0 + bh, mx + x - x0:mx + x - x0 + bw]
        cv2.copyTo(image[y:y + bh, x:x + bw], crop.view(np.uint8) if crop.dtype == bool else crop.astype(np.uint8),
                   target)
        tiles.append(Tile(int(class_id), x0, y0, rw, rh, mx, my))
    return mosaic, tiles


def boxes_per_tile(tiles: Sequence[Tile], boxes: np.ndarray,
                   scores: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The tutor's boxes on the mosaic -> each tile's boxes (those centred in it), clipped to it
    and moved back to image coordinates."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    scores = np.asarray(scores, np.float64).reshape(-1)
    centres = boxes[:, :2] + boxes[:, 2:] / 2
    result = []
    for tile in tiles:
        inside = [k for k, (cx, cy) in enumerate(centres) if tile.holds(cx, cy)]
        picked = boxes[inside]
        x0 = np.clip(picked[:, 0], tile.mosaic_x, tile.mosaic_x + tile.width)
        y0 = np.clip(picked[:, 1], tile.mosaic_y, tile.mosaic_y + tile.height)
        x1 = np.clip(picked[:, 0] + picked[:, 2], tile.mosaic_x, tile.mosaic_x + tile.width)
        y1 = np.clip(picked[:, 1] + picked[:, 3], tile.mosaic_y, tile.mosaic_y + tile.height)
        moved = np.stack([x0 - tile.mosaic_x + tile.x, y0 - tile.mosaic_y + tile.y, x1 - x0, y1 - y0], axis=1)
        result.append((moved, scores[inside]))
    return result


def most_likely_class(probabilities: np.ndarray) -> np.ndarray:
    """(C, H, W) probabilities -> uint16 (H, W) index of the largest (the first of equals), as
    argmax(axis=0), a plane at a time: numpy's argmax across planes took 4-5x as long on
    the tote's 9 classes at 560x416 (4.5 against 1.0 ms)."""
    best = probabilities[0].copy()
    labels = np.zeros(best.shape, np.uint16)
    greater = np.empty(best.shape, bool)
    for c in range(1, probabilities.shape[0]):
        np.greater(probabilities[c], best, out=greater)
        labels[greater] = c
        np.maximum(best, probabilities[c], out=best)
    return labels


def connected_pieces(mask: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """cv2.connectedComponentsWithStats of a bool or uint8 mask, in the whole mask's
    coordinates, found in the box around its pixels only: OpenCV's statistics pass cost 5x
    as much over the whole frame as over that box on the tote's class masks (1.2 against
    0.24 ms). The same pieces, though OpenCV's parallel labelling of a large frame may number
    them in another order; row 0 of the statistics (the background) counts only the box's."""
    mask = mask.view(np.uint8) if mask.dtype == bool else mask.astype(np.uint8)
    x, y, w, h = cv2.boundingRect(mask)
    components = np.zeros(mask.shape, np.int32)
    if not w:
        return 1, components, np.array([[0, 0, mask.shape[1], mask.shape[0], mask.size]], np.int32), np.zeros((1, 2))
    count, components[y:y + h, x:x + w], stats, centroids = cv2.connectedComponentsWithStats(mask[y:y + h, x:x + w])
    stats[:, 0] += x
    stats[:, 1] += y
    return count, components, stats, centroids + (x, y)


@dataclass(frozen=True)
class InstancePiece:
    """One instance's pixels as the split finds them: a mask cut to its box at (x, y)."""
    x: int
    y: int
    mask: np.ndarray  # bool (h, w)
    score: float

    def full_mask(self, shape: tuple[int, int]) -> np.ndarray:
        mask = np.zeros(shape, bool)
        mask[self.y:self.y + self.mask.shape[0], self.x:self.x + self.mask.shape[1]] = self.mask
        return mask


def split_class_pieces(class_mask: np.ndarray, boxes: np.ndarray, scores: np.ndarray,
                       min_pixels: int, duplicate_iou: float = 0.5,
                       components_with_stats: Optional[tuple] = None) -> list[InstancePiece]:
    """One class's mask -> its instances, one connected component at a time: a component
    that holds two or more of the tutor's boxes (touching items of one class) is split among
    them, each pixel to the box whose centre is nearest in units of its size, so pixels shared
    by overlapping boxes belong to one instance; a component with one box or none stays whole
    (the tutor's boxes are used only where they add information: on these benchmarks a
    split on every box cut single items apart). ``components_with_stats``: what
    connected_pieces gave for ``class_mask``, where the caller has it already.
    Each instance comes cut to its component's box: no whole-frame mask to make and scan per
    instance."""
    if components_with_stats is None:
        components_with_stats = connected_pieces(class_mask)
    count, components, stats, _ = components_with_stats
    boxes = np.asarray(boxes, np.int64).reshape(-1, 4)
    scores = np.asarray(scores, np.float64).reshape(-1)
    order = np.argsort(-scores, kind="stable")
    kept: list[int] = []  # the tutor may report one item twice: keep the better of near-duplicates
    for k in order:
        if all(box_iou(tuple(boxes[k]), tuple(boxes[j])) <= duplicate_iou for j in kept):
            kept.append(int(k))
    fallback_score = 0.5 * float(np.max(scores, initial=0.5))
    instances = []
    for c in range(1, count):
        x, y, w, h, area = (int(v) for v in stats[c])
        if area < min_pixels:
            continue
        component = components[y:y + h, x:x + w] == c
        members = []  # boxes with most of their mask pixels in this component
        for k in kept:
            bx, by, bw, bh = boxes[k]
            window = components[max(by, 0):max(by + bh, 0), max(bx, 0):max(bx + bw, 0)]
            inside = np.count_nonzero(window == c)
            if inside >= min_pixels and inside >= 0.5 * np.count_nonzero(window):
                members.append(k)
        if len(members) < 2:
            instances.append(InstancePiece(x, y, component, float(scores[members[0]]) if members else fallback_score))
            continue
        ys, xs = np.nonzero(component)
        distances = np.stack([np.hypot((xs + x + 0.5 - bx - bw / 2) / max(bw, 1), (ys + y + 0.5 - by - bh / 2) / max(bh, 1))
                              for bx, by, bw, bh in boxes[members]])
        nearest = distances.argmin(axis=0)
        for m, k in enumerate(members):
            take = nearest == m
            if take.sum() >= min_pixels:
                mask = np.zeros(component.shape, bool)
                mask[ys[take], xs[take]] = True
                instances.append(InstancePiece(x, y, mask, float(scores[k])))
    return instances


INSTANCE_SPLITS = ("tutor_boxes", "connected_components")


def check_region(region: Box, image_size: tuple[int, int], smallest: int = 32) -> Box:
    """``region`` (x, y, width, height) if it lies within an image of ``image_size`` (width,
    height) and is at least ``smallest`` pixels each way; else a ValueError saying why."""
    x, y, w, h = (int(v) for v in region)
    width, height = image_size
    if x < 0 or y < 0 or x + w > width or y + h > height:
        raise ValueError(f"the region x {x}, y {y}, {w}x{h} does not lie within the {width}x{height} image")
    if w < smallest or h < smallest:
        raise ValueError(f"the region {w}x{h} is smaller than {smallest}x{smallest} pixels")
    return x, y, w, h


def placed_in_frame(detection: Detection, x: int, y: int, frame_size: tuple[int, int]) -> Detection:
    """The detection of a crop whose top-left corner is at (x, y), in the whole frame of
    ``frame_size`` (width, height): its label images placed there, 0 around them, and its
    instances' boxes and picks in the frame's pixels. A pick's clearance stays the crop's: its
    edge counts as the border, so no cup is sent across it."""
    width, height = frame_size
    class_labels = np.zeros((height, width), detection.class_labels.dtype)
    instance_labels = np.zeros((height, width), detection.instance_labels.dtype)
    h, w = detection.class_labels.shape
    class_labels[y:y + h, x:x + w] = detection.class_labels
    instance_labels[y:y + h, x:x + w] = detection.instance_labels
    instances = [DetectedInstance(i.class_id, i.label, i.instance_id, i.score,
                                  (i.box[0] + x, i.box[1] + y, i.box[2], i.box[3]), i.pixels,
                                  (i.pick[0] + x, i.pick[1] + y), i.pick_clearance) for i in detection.instances]
    return Detection(instances, class_labels, instance_labels, detection.inference_ms)


def check_instance_split(split: str) -> str:
    """``split`` if it names an instance split (InstanceDetector's), else a ValueError saying which do."""
    if split not in INSTANCE_SPLITS:
        raise ValueError(f"instance_split must be one of {', '.join(INSTANCE_SPLITS)}, got {split!r}")
    return split


class InstanceDetector:
    """child (image -> class probabilities) + tutor (masked images -> boxes) = instances."""

    def __init__(self, segment: Callable[[np.ndarray], np.ndarray], find_boxes: Optional[Callable],
                 labels: dict[int, str], min_pixels: int = 80, box_threshold: float = 0.3, mosaic: bool = True,
                 mosaic_height_step: int = 128, split: str = "tutor_boxes"):
        """``segment``: RGB image -> (C, h, w) class probabilities (index = class id, 0 = background),
        at the image's size or smaller: then the detector works at (h, w) and brings the label
        images back to the image's size at the end (cheaper, and the boxes come out as fine).
        ``find_boxes``: list of RGB images of any size -> list of (boxes (K, 4), scores (K,)) in
        each image's own pixels; the detector calls it once, with one mosaic of every present
        class's masked region; with ``mosaic`` off, with every class's whole masked image (a
        GPU, whose cost is not the input's area, may prefer that). The mosaic holds one tile per
        connected piece of a class's mask (an instance never spans two pieces: split_class_pieces
        works piece by piece), so scattered pixels of a class do not widen its tile; its height
        is padded to a multiple of ``mosaic_height_step`` (see warm_up).
        ``split``: "tutor_boxes" (the paper's, above) or "connected_components": every connected
        piece of a class's mask is one instance, scored by its mean class probability, with no
        tutor pass (``find_boxes`` may be None). Touching items of one class then stay one
        instance; on a CPU it saves the tutor's pass, a third of the detection or more, and on
        the benchmarks its AP50 was as good (bench/results/child.md, "Instances")."""
        if check_instance_split(split) == "tutor_boxes" and find_boxes is None:
            raise ValueError("the tutor_boxes split needs find_boxes (the tutor)")
        self.split = split
        self.segment, self.find_boxes, self.labels, self.mosaic = segment, find_boxes, labels, mosaic
        self.min_pixels, self.box_threshold, self.mosaic_height_step = min_pixels, box_threshold, mosaic_height_step

    def warm_up(self, image_size: tuple[int, int], max_mosaic_heights: int = 12) -> None:
        """Run the child once and the tutor once on a black mosaic of every padded height up to
        ``max_mosaic_heights`` steps, so that the first requests do not pay for preparing the
        networks for new input shapes (on a CPU it doubled the tutor's time for a new height)."""
        width, height = image_size
        probabilities = self.segment(np.zeros((height, width, 3), np.uint8))
        if self.split != "tutor_boxes":
            return
        mosaic_width = -(-probabilities.shape[2] // 32) * 32
        for k in range(1, max_mosaic_heights + 1):
            self.find_boxes([np.zeros((k * self.mosaic_height_step, mosaic_width, 3), np.uint8)])

    def detect(self, image: np.ndarray, target_labels: Optional[Sequence[str]] = None,
               min_score: float = 0.0) -> Detection:
        start = time.perf_counter()
        probabilities = self.segment(image)
        full_h, full_w = image.shape[:2]
        h, w = probabilities.shape[1:]
        by_tutor = self.split == "tutor_boxes"
        if (h, w) != (full_h, full_w) and by_tutor:  # the mosaic is cut from the image at (h, w)
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        min_pixels = max(1, int(round(self.min_pixels * h * w / (full_h * full_w))))
        class_map = most_likely_class(probabilities)
        counts = np.bincount(class_map.ravel(), minlength=probabilities.shape[0])
        present = [c for c in range(1, len(counts)) if counts[c] >= min_pixels]
        if target_labels:
            wanted = set(target_labels)
            present = [c for c in present if self.labels.get(c) in wanted]
        masks = [class_map == c for c in present]
        # each class mask's connected pieces, found once: for the mosaic and for the split
        pieces_of = [connected_pieces(mask) for mask in masks]
        box_sets = [(np.zeros((0, 4)), np.zeros(0)) for _ in masks]
        if by_tutor and masks and self.mosaic:
            pieces, owners = [], []  # each class's connected pieces (x, y, cut mask), the class index of each
            for k, (count, components, stats, _) in enumerate(pieces_of):
                for c in range(1, count):
                    x, y, bw, bh, area = stats[c]
                    if area >= min_pixels:  # smaller ones make no instance
                        pieces.append((int(x), int(y), components[y:y + bh, x:x + bw] == c))
                        owners.append(k)
            if pieces:
                mosaic, tiles = pieces_mosaic(image, pieces, [present[k] for k in owners],
                                              height_step=self.mosaic_height_step)
                (boxes, scores), = self.find_boxes([mosaic])
                for k, (tile_boxes, tile_scores) in zip(owners, boxes_per_tile(tiles, boxes, scores)):
                    box_sets[k] = (np.concatenate([box_sets[k][0], tile_boxes]),
                                   np.concatenate([box_sets[k][1], tile_scores]))
        elif by_tutor and masks:
            box_sets = self.find_boxes([np.where(mask[..., None], image, 0).astype(np.uint8) for mask in masks])
        instance_labels = np.zeros(class_map.shape, np.uint16)
        found = [(0, 0.0, None)]  # instance id k -> (class id, score, its pixels' box at (h, w): x0, y0, x1, y1)
        for class_id, mask, (boxes, scores), pieces_with_stats in zip(present, masks, box_sets, pieces_of):
            confidence = probabilities[class_id]
            for piece in split_class_pieces(mask, np.round(boxes).astype(int), scores, min_pixels,
                                            components_with_stats=pieces_with_stats):
                ph, pw = piece.mask.shape
                window = (slice(piece.y, piece.y + ph), slice(piece.x, piece.x + pw))
                # no tutor: the child's own confidence alone
                score = (piece.score if by_tutor else 1.0) * float(confidence[window][piece.mask].mean())
                if score >= min_score:
                    instance_labels[window][piece.mask] = len(found)
                    found.append((class_id, score, (piece.x, piece.y, piece.x + pw, piece.y + ph)))
        if (h, w) != (full_h, full_w):
            instance_labels = cv2.resize(instance_labels, (full_w, full_h), interpolation=cv2.INTER_NEAREST)
        class_of_instance = np.array([c for c, _, _ in found], np.uint16)
        instances = []
        for instance_id, (class_id, score, window) in enumerate(found[1:], start=1):
            measured = _measure_instance(instance_labels, instance_id,
                                         _scaled_window(window, (w, h), (full_w, full_h)))
            if measured is not None:  # instances are disjoint: none is lost unless the label image shrank
                pixels, box, pick, clearance = measured
                instances.append(DetectedInstance(class_id, self.labels.get(class_id, str(class_id)), instance_id,
                                                  score, box, pixels, pick, clearance))
        instances.sort(key=lambda i: -i.score)
        return Detection(instances, class_of_instance[instance_labels], instance_labels,
                         1000 * (time.perf_counter() - start))


def _scaled_window(window: tuple[int, int, int, int], size: tuple[int, int],
                   full_size: tuple[int, int]) -> tuple[int, int, int, int]:
    """A box x0, y0, x1, y1 of an image of ``size`` (w, h) -> a box of the same image at
    ``full_size`` that holds every pixel a nearest-neighbour resize maps from it (one pixel
    of margin each side)."""
    (x0, y0, x1, y1), (w, h), (full_w, full_h) = window, size, full_size
    return (max(0, x0 * full_w // w - 1), max(0, y0 * full_h // h - 1),
            min(full_w, -(-x1 * full_w // w) + 1), min(full_h, -(-y1 * full_h // h) + 1))


def _measure_instance(labels: np.ndarray, value: int,
                      window: tuple[int, int, int, int]) -> Optional[tuple[int, Box, tuple[int, int], float]]:
    """(pixel count, box x, y, w, h, pick point x, y, its clearance) of the pixels equal to
    ``value`` in ``labels``, all of which lie in ``window`` (x0, y0, x1, y1); None where there
    are none."""
    x0, y0, x1, y1 = window
    mask = labels[y0:y1, x0:x1] == value
    box = mask_box(mask)
    if box is None:
        return None
    left, top, width, height = box
    pick_x, pick_y, clearance = pick_point(mask[top:top + height, left:left + width])
    return (int(np.count_nonzero(mask)), (left + x0, top + y0, width, height),
            (pick_x + left + x0, pick_y + top + y0), clearance)


def clearance_map(mask: np.ndarray) -> np.ndarray:
    """Each pixel of ``mask`` (bool)'s distance in pixels to the nearest pixel centre not in it,
    every pixel beyond the mask's frame counting as not in it (float32; 0 off the mask)."""
    padded = np.zeros((mask.shape[0] + 2, mask.shape[1] + 2), np.uint8)
    padded[1:-1, 1:-1] = mask
    return cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]


def pick_point(mask: np.ndarray, tolerance: float = 1.0) -> tuple[int, int, float]:
    """Where a suction cup should go on one instance: ``mask`` (bool, cut to the instance's
    box) -> (column, row, clearance) of its pixel farthest from every pixel that is not its
    own, the clearance being that distance in pixels (exact Euclidean, between pixel centres).
    Every pixel beyond the cut counts as not its own, so the image's border does too: what
    lies beyond it is not seen. A cup of radius r pixels lies wholly on the visible item where
    r < clearance. Of the pixels within ``tolerance`` of the largest clearance, the one
    nearest their mean (ties in reading order): a long item's ridge is a line of equal
    clearances, and its middle is the pick a planner wants, not one end. The mask's centroid
    or its box's centre can lie off the item (a ring, an L, a partly hidden item); this point
    never does. An empty mask is a ValueError."""
    mask = np.asarray(mask, bool)
    if not mask.any():
        raise ValueError("pick_point of an empty mask")
    distance = clearance_map(mask)
    # OpenCV's float distances differ in their last bits from call to call: a pixel exactly
    # ``tolerance`` below the largest is a tie every time, so the same mask gives the same point
    ties = distance >= float(distance.max()) - tolerance - 1e-3
    rows, cols = np.nonzero(ties & mask)  # not the pixels off it
    nearest = int(np.argmin((rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2))
    row, col = int(rows[nearest]), int(cols[nearest])
    return col, row, float(distance[row, col])
