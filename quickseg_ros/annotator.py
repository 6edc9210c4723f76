"""Semi-supervised labelling of single-item images: tutor -> fusion -> quality gate. Plain Python.

The only human input is the item's name; everything here is what the tutor says about the
pixels, fused by the configured priorities and gated before it may enter the training set.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .fusion import Box, Fused, GateConfig, best_tutor_box, fuse, quality_gate
from .tutor import TutorModel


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
    def __init__(self, tutor: TutorModel, mask_priority: float = 1.0, box_priority: float = 0.5,
                 gate: GateConfig = GateConfig(), mask_threshold: float = 0.5):
        self.tutor = tutor
        self.mask_priority, self.box_priority = mask_priority, box_priority
        self.gate, self.mask_threshold = gate, mask_threshold

    def annotate(self, images: Sequence[np.ndarray]) -> list[Annotation]:
        """RGB single-item images (for example one frame per camera) -> one annotation each."""
        annotations = []
        for prediction in self.tutor.annotate(images):
            mask = prediction.mask_probability > self.mask_threshold
            boxes = [tuple(int(v) for v in b) for b in np.round(prediction.boxes)]
            box, box_score = best_tutor_box(boxes, prediction.scores, mask)
            fused = fuse(mask, box, self.mask_priority, self.box_priority)
            inside = fused.mask > 0
            mask_score = float(prediction.mask_probability[inside].mean()) if inside.any() else 0.0
            annotations.append(Annotation(fused, mask_score, box_score, quality_gate(fused, mask_score, self.gate)))
        return annotations
