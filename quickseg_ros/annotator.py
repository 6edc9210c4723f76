"""Semi-supervised labelling of single-item images: tutor -> fusion -> quality gate. Plain Python.

The only human input is the item's name; everything here is what the tutor says about the
pixels, fused by the configured priorities and gated before it may enter the training set.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .fusion import Box, Fused, GateConfig, best_tutor_box, fuse, quality_gate
from .refinement import RefineConfig, refine_mask
from .tutor import TutorModel

# The tutor's probability above which a pixel is the item, before the refinement moves the
# edge. The tutor is less sure of items it never saw: on the novel items' views (the Table III
# of bench/results/tutor.md, rendered / composites) the refined mask went 80.1 / 90.0 mIoU at
# 0.5, 82.1 / 92.0 at 0.2, 82.4 / 93.8 at 0.1, 83.3 / 94.6 at 0.05, while on the known items
# it learnt from it fell, 91.2 / 90.4 / 89.7 / 89.0, and the gate passes fewer (92 / 88 / 87 /
# 86 %). 0.1: most of the novel items' gain, not the far end of the sweep.
MASK_THRESHOLD = 0.1


def check_mask_threshold(threshold: float) -> float:
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"the mask threshold must be within (0, 1), got {threshold}")
    return float(threshold)


@dataclass(frozen=True)
class Annotation:
    fused: Fused
    mask_score: float  # mean tutor foreground probability inside the fused mask
    box_score: float  # confidence of the chosen tutor box
    rejection: Optional[str]  # None = accepted

    @property
    def accepted(self) -> bool:
        return self.rejection is None

    @property
    def final_box(self) -> Optional[Box]:
        return self.fused.final_box


class Annotator:
    # p_m > p_b (final box = the mask's box) by default: on novel items the box around the
    # tutor's mask matches the true box far better than its box head (bench/results/tutor.md).
    # The tutor's mask is refined by GrabCut on the image's colours before fusion unless
    # ``refine`` is None: it raised both mask and box mIoU on novel items (same table).
    def __init__(self, tutor: TutorModel, mask_priority: float = 1.0, box_priority: float = 0.5,
                 gate: GateConfig = GateConfig(), mask_threshold: float = MASK_THRESHOLD,
                 refine: Optional[RefineConfig] = RefineConfig(), refine_workers: int = 2):
        self.tutor = tutor
        if not (np.isfinite(mask_priority) and np.isfinite(box_priority)):
            raise ValueError(f"the fusion priorities must be numbers, got p_m {mask_priority}, p_b {box_priority}")
        self.mask_priority, self.box_priority = float(mask_priority), float(box_priority)
        self.gate, self.mask_threshold = gate, check_mask_threshold(mask_threshold)
        self.refine = refine
        if refine_workers < 1:
            raise ValueError(f"refine_workers must be >= 1, got {refine_workers}")
        self.refine_workers = refine_workers
        # GrabCut runs on one core and releases the GIL: the five cameras' frames in parallel
        self._pool = ThreadPoolExecutor(refine_workers, thread_name_prefix="refine") \
            if refine is not None and refine_workers > 1 else None

    def with_settings(self, mask_priority: float, box_priority: float, gate: GateConfig, mask_threshold: float,
                      refine: Optional[RefineConfig]) -> "Annotator":
        """An annotator of the same tutor with these settings (ValueError where one is unusable).
        It shares this one's refinement threads, so a batch still running here keeps them."""
        other = Annotator(self.tutor, mask_priority, box_priority, gate, mask_threshold, refine=None,
                          refine_workers=self.refine_workers)
        other.refine = refine
        other._pool = self._pool
        if refine is not None and other._pool is None and self.refine_workers > 1:
            other._pool = ThreadPoolExecutor(self.refine_workers, thread_name_prefix="refine")
        return other

    def _refined(self, images: Sequence[np.ndarray], masks: list[np.ndarray]) -> list[np.ndarray]:
        if self.refine is None:
            return masks
        refine = lambda image, mask: refine_mask(image, mask, self.refine)  # noqa: E731
        return list(self._pool.map(refine, images, masks)) if self._pool else list(map(refine, images, masks))

    def annotate(self, images: Sequence[np.ndarray]) -> list[Annotation]:
        """RGB single-item images (for example one frame per camera) -> one annotation each."""
        predictions = self.tutor.annotate(images)
        masks = self._refined(images, [p.mask_probability > self.mask_threshold for p in predictions])
        annotations = []
        for prediction, mask in zip(predictions, masks):
            boxes = [tuple(int(v) for v in b) for b in np.round(prediction.boxes)]
            box, box_score = best_tutor_box(boxes, prediction.scores, mask)
            fused = fuse(mask, box, self.mask_priority, self.box_priority)
            inside = fused.mask > 0
            mask_score = float(prediction.mask_probability[inside].mean()) if inside.any() else 0.0
            annotations.append(Annotation(fused, mask_score, box_score, quality_gate(fused, mask_score, self.gate)))
        return annotations
