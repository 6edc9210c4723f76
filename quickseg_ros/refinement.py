"""Refining the tutor's mask on the image's own colours (GrabCut). Plain Python, no ROS.

The tutor's mask edge is blurry at its 320x240 input and it fills holes it should not (the
duct tape's core). GrabCut (OpenCV) learns a colour model of the item and of the platform
from the tutor's own mask (its eroded core is the item for sure, far outside is the platform
for sure) and lets the edge move only within a band around the tutor's edge. On the novel
items' rendered views it raised the fused mask's mIoU (bench/results/tutor.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .fusion import mask_box, mask_iou


@dataclass(frozen=True)
class RefineConfig:
    band: int = 30  # pixels either side of the tutor's edge that GrabCut may move it
    iterations: int = 3
    # a refinement that keeps less IoU than this with the tutor's mask is not taken (the tutor's
    # mask is kept). Off by default: on the novel items' views, where they disagree this much
    # the refinement was the better mask more often (bench/results/tutor.md, min_agreement rows)
    min_agreement: float = 0.0

    def __post_init__(self):
        if self.band < 1 or self.iterations < 1 or not 0.0 <= self.min_agreement <= 1.0:
            raise ValueError(f"RefineConfig: band and iterations must be >= 1 and min_agreement in [0, 1], "
                             f"got {self}")


def refine_mask(image: np.ndarray, mask: np.ndarray, config: RefineConfig = RefineConfig()) -> np.ndarray:
    """RGB uint8 image + the tutor's 0/1 mask -> the refined bool mask, the same size. An empty
    mask, a mask GrabCut cannot model (no platform pixels left around it), or a refinement
    that disagrees with the tutor comes back as the tutor's mask."""
    mask = np.asarray(mask) > 0
    if image.shape[:2] != mask.shape:
        raise ValueError(f"refine_mask: image {image.shape[:2]} and mask {mask.shape} differ in size")
    box = mask_box(mask)
    if box is None:
        return mask
    h, w = mask.shape
    x, y, bw, bh = box
    pad = config.band + 10  # the crop holds the whole band and some platform beyond it
    x0, y0, x1, y1 = max(0, x - pad), max(0, y - pad), min(w, x + bw + pad), min(h, y + bh + pad)
    tutor = mask[y0:y1, x0:x1].astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * config.band + 1, 2 * config.band + 1))
    seeds = np.full(tutor.shape, cv2.GC_BGD, np.uint8)
    seeds[cv2.dilate(tutor, kernel) > 0] = cv2.GC_PR_BGD
    seeds[tutor > 0] = cv2.GC_PR_FGD
    seeds[cv2.erode(tutor, kernel) > 0] = cv2.GC_FGD
    if not (seeds == cv2.GC_BGD).any():
        return mask  # the band reaches every edge of the crop: no platform to learn from
    background, foreground = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    # GrabCut's colour models start from k-means on OpenCV's RNG, which is per thread and moves
    # with every use: seeded per frame, a frame's refinement is the same live and in bag replay
    cv2.setRNGSeed(0)
    try:
        cv2.grabCut(np.ascontiguousarray(image[y0:y1, x0:x1]), seeds, None, background, foreground,
                    config.iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:  # a colour model it cannot fit (too few pixels of one side)
        return mask
    refined = np.zeros_like(mask)
    refined[y0:y1, x0:x1] = (seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)
    return refined if mask_iou(refined, mask) >= config.min_agreement else mask
