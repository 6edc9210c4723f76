"""Fusion of the tutor's mask and box by the paper's priorities, and the label quality gate.

Boxes are (x, y, width, height) in pixels, covering columns x .. x+width-1 and rows
y .. y+height-1. With mask priority p_m and box priority p_b (Kumar & Behera, Sec. III-B):

    p_m < p_b   final box = box_b (the tutor's box)
    p_m = p_b   final box = box_m ∩ box_b (box_m = the tight box around the mask)
    p_m > p_b   final box = box_m

and the fused mask is the tutor's mask clipped to the final box. When the rule needs a box
that does not exist (an empty mask, no tutor box, disjoint boxes) there is no final box and
the fused mask is empty: the quality gate then rejects the image with the reason.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

Box = tuple[int, int, int, int]

RULE_BOX_B, RULE_INTERSECTION, RULE_BOX_M = "box_b", "intersection", "box_m"


def mask_box(mask: np.ndarray) -> Optional[Box]:
    """Tight box around the non-zero pixels of a mask; None for an empty mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)


def intersect(a: Optional[Box], b: Optional[Box]) -> Optional[Box]:
    if a is None or b is None:
        return None
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    return (x0, y0, x1 - x0, y1 - y0) if x1 > x0 and y1 > y0 else None


def box_area(box: Optional[Box]) -> int:
    return 0 if box is None else box[2] * box[3]


def box_iou(a: Optional[Box], b: Optional[Box]) -> float:
    inter = box_area(intersect(a, b))
    union = box_area(a) + box_area(b) - inter
    return inter / union if union else 0.0


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two masks (non-zero = inside); 1 when both are empty."""
    a, b = np.asarray(a) > 0, np.asarray(b) > 0
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def clip_box(box: Box, width: int, height: int) -> Optional[Box]:
    return intersect(box, (0, 0, width, height))


def fusion_rule(mask_priority: float, box_priority: float) -> str:
    if mask_priority < box_priority:
        return RULE_BOX_B
    if mask_priority > box_priority:
        return RULE_BOX_M
    return RULE_INTERSECTION


@dataclass(frozen=True)
class Fused:
    mask: np.ndarray  # uint8, 255 = item, clipped to final_box (all zero without a final box)
    mask_box: Optional[Box]
    tutor_box: Optional[Box]
    final_box: Optional[Box]
    rule: str


def fuse(mask: np.ndarray, tutor_box: Optional[Box], mask_priority: float, box_priority: float) -> Fused:
    """Fuse a binary mask (non-zero = item) with the tutor's box by the priorities."""
    height, width = mask.shape
    binary = mask > 0
    box_m = mask_box(binary)
    box_b = clip_box(tuple(int(v) for v in tutor_box), width, height) if tutor_box is not None else None
    rule = fusion_rule(mask_priority, box_priority)
    final = {RULE_BOX_B: box_b, RULE_BOX_M: box_m, RULE_INTERSECTION: intersect(box_m, box_b)}[rule]
    fused = np.zeros((height, width), np.uint8)
    if final is not None:
        x, y, w, h = final
        fused[y:y + h, x:x + w] = binary[y:y + h, x:x + w] * np.uint8(255)
    return Fused(fused, box_m, box_b, final, rule)


def enclosing_box(boxes: Sequence[Box]) -> Box:
    """The smallest box that holds all of ``boxes`` (at least one)."""
    x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
    x1, y1 = max(b[0] + b[2] for b in boxes), max(b[1] + b[3] for b in boxes)
    return x0, y0, x1 - x0, y1 - y0


def best_tutor_box(boxes: Sequence[Box], scores: Sequence[float], mask: np.ndarray) -> tuple[Optional[Box], float]:
    """The tutor box of a single-item image: the one that overlaps the mask's box most, or the
    box around all of those that overlap it where that agrees with the mask's box better (a
    single item that the box head sees as parts: the toilet brush's head and handle came as 2-4
    boxes, each at IoU 0.1-0.3 with a good mask's box, their enclosing box at 0.3-0.86), or the
    highest-scoring one when the mask is empty or overlaps none. Its score is the best of the
    boxes it is made of."""
    if len(boxes) == 0:
        return None, 0.0
    box_m = mask_box(mask > 0)
    overlaps = [box_iou(box_m, tuple(b)) for b in boxes]
    if max(overlaps) <= 0:
        best = int(np.argmax(scores))
        return tuple(int(v) for v in boxes[best]), float(scores[best])
    best = int(np.argmax(overlaps))
    parts = [k for k, overlap in enumerate(overlaps) if overlap > 0]
    if len(parts) > 1:
        whole = enclosing_box([tuple(int(v) for v in boxes[k]) for k in parts])
        if box_iou(box_m, whole) > overlaps[best]:
            return whole, float(max(scores[k] for k in parts))
    return tuple(int(v) for v in boxes[best]), float(scores[best])


@dataclass(frozen=True)
class GateConfig:
    min_pixels: int = 100  # smaller is noise, not an item
    max_area_fraction: float = 0.5  # a mask over most of the frame is the background
    # IoU of box_m and box_b below this: the tutor contradicts itself. Not higher: its box head
    # is the weaker half (bench/results/tutor.md), and at 0.5 the gate threw away good masks
    # of items whose scans come in two parts (windex: IoU 0.32-0.34, mask IoU 0.78-0.87).
    min_box_agreement: float = 0.3
    min_mask_score: float = 0.5

    def __post_init__(self):
        shares = (self.max_area_fraction, self.min_box_agreement, self.min_mask_score)
        if self.min_pixels < 0 or not all(0.0 <= v <= 1.0 for v in shares) or self.max_area_fraction == 0.0:
            raise ValueError(f"GateConfig: min_pixels must be >= 0, max_area_fraction in (0, 1], min_box_agreement "
                             f"and min_mask_score in [0, 1], got {self}")


def quality_gate(fused: Fused, mask_score: float, config: GateConfig = GateConfig()) -> Optional[str]:
    """None when the annotation may enter the training set, else the reason to reject it."""
    height, width = fused.mask.shape
    pixels = int(np.count_nonzero(fused.mask))
    if fused.mask_box is None:
        return "empty mask: the tutor found no item"
    if fused.final_box is None:
        if fused.tutor_box is None:
            return f"no tutor box, and rule {fused.rule} needs one"
        return f"mask box and tutor box do not overlap (rule {fused.rule})"
    if pixels < config.min_pixels:
        return f"mask too small: {pixels} pixels < {config.min_pixels}"
    if pixels > config.max_area_fraction * height * width:
        return f"mask covers {100.0 * pixels / (height * width):.0f}% of the frame (> {100 * config.max_area_fraction:.0f}%)"
    if fused.tutor_box is not None:
        agreement = box_iou(fused.mask_box, fused.tutor_box)
        if agreement < config.min_box_agreement:
            return f"mask and box disagree: IoU {agreement:.2f} < {config.min_box_agreement:.2f}"
    if mask_score < config.min_mask_score:
        return f"tutor unsure: mask score {mask_score:.2f} < {config.min_mask_score:.2f}"
    return None
