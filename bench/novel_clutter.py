"""Test scenes of cluttered novel items with exact instance masks, for the child's benchmarks.

Shares nothing with the training synthesiser (quickseg_ros/clutter.py): items are dropped as
a pile at random points (no grid), at the scale of their real size, two or three copies of
some items, the whole scene is seen through a random perspective, lit by a colour-tinted
gradient, on a background training never uses (cardboard / brown table).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from quickseg_ros.child_eval import InstanceScene
from quickseg_ros.child_pretraining import HELD_OUT_BACKGROUNDS as TEST_BACKGROUNDS  # training never uses them
from quickseg_ros.tutor_data import (crop_to_mask, item_longest_dimension_m, load_photo_cutouts, load_split,
                                     load_views, read_rgb)


def novel_cutouts(data_root: Path) -> dict[str, list]:
    """item -> cut-outs: every rendered view of the rendered novel items, the photo of the others."""
    split = load_split(data_root)
    rendered = {p.name for p in (data_root / "rendered_dev" / "teach").iterdir()}
    cutouts: dict[str, list] = {}
    for view in load_views(data_root, [i for i in split["novel"] if i in rendered]):
        if (c := crop_to_mask(view.image, view.mask, margin=0)) is not None:
            cutouts.setdefault(view.label, []).append(c)
    photo_items = [i for i in split["novel"] if i not in rendered]
    for item, cutout in zip(photo_items, load_photo_cutouts(data_root, photo_items)):
        cutouts[item] = [cutout]
    return cutouts


def make_scenes(data_root: Path, count: int = 30, seed: int = 2024, items_per_scene=(6, 11),
                labels: list[str] | None = None) -> list[InstanceScene]:
    rng = np.random.default_rng(seed)
    cutouts = novel_cutouts(data_root)
    if labels is not None:
        cutouts = {k: v for k, v in cutouts.items() if k in labels}
    names = sorted(cutouts)
    sizes = {item: item_longest_dimension_m(data_root, item) for item in names}
    backgrounds = [read_rgb(data_root / "arc2017" / "backgrounds" / f"{b}.jpg") for b in TEST_BACKGROUNDS]
    scenes = []
    pixels_per_metre = rng.uniform(1100, 1500)
    for _ in range(count):
        W, H = 640, 480
        canvas = cv2.resize(backgrounds[rng.integers(len(backgrounds))], (W, H), interpolation=cv2.INTER_AREA)
        instances = np.zeros((H, W), np.uint16)
        items_here = {}
        chosen = list(rng.choice(names, size=int(rng.integers(*items_per_scene)), replace=True))
        pile_x, pile_y = rng.uniform(0.35, 0.65) * W, rng.uniform(0.35, 0.65) * H
        for instance_id, item in enumerate(chosen, start=1):
            cutout = cutouts[item][rng.integers(len(cutouts[item]))]
            longer = np.clip(sizes[item] * pixels_per_metre * rng.uniform(0.6, 0.9), 50, 260)
            scale = longer / max(cutout.mask.shape)
            matrix = cv2.getRotationMatrix2D((cutout.mask.shape[1] / 2, cutout.mask.shape[0] / 2),
                                             rng.uniform(0, 360), scale)
            matrix[:, 2] += (pile_x + rng.normal(0, 0.18 * W) - cutout.mask.shape[1] / 2,
                             pile_y + rng.normal(0, 0.18 * H) - cutout.mask.shape[0] / 2)
            mask = cv2.warpAffine(cutout.mask, matrix, (W, H), flags=cv2.INTER_NEAREST) > 0
            image = cv2.warpAffine(cutout.image, matrix, (W, H), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)
            if mask.sum() < 200:
                continue
            canvas[mask] = image[mask]
            instances[mask] = instance_id
            items_here[instance_id] = item
        # perspective: the tote seen from a camera that is not straight above
        corners = np.float32([[0, 0], [W, 0], [W, H], [0, H]])
        moved = (corners + rng.uniform(-0.07, 0.07, corners.shape) * [W, H]).astype(np.float32)
        homography = cv2.getPerspectiveTransform(corners, moved)
        canvas = cv2.warpPerspective(canvas, homography, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        instances = cv2.warpPerspective(instances, homography, (W, H), flags=cv2.INTER_NEAREST)
        # lighting: a tinted gradient
        ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
        angle = rng.uniform(0, 2 * np.pi)
        ramp = (np.cos(angle) * (xs / W - 0.5) + np.sin(angle) * (ys / H - 0.5))
        gain = (1.0 + rng.uniform(0.2, 0.45) * ramp)[..., None] * rng.uniform(0.85, 1.15, 3)
        canvas = np.clip(canvas.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        visible = {i: item for i, item in items_here.items() if (instances == i).sum() >= 150}
        instances[~np.isin(instances, list(visible) or [0])] = 0
        scenes.append(InstanceScene(canvas, instances, visible, pixels_per_metre=float(pixels_per_metre)))
    return scenes
