"""Pretrain the child's start on `known` items: a better start for every new child.

    pretrain_child --data ../shared/data --minutes 30 --out quickseg_ros/data/child_start.pt

A child must tell items apart, not only item from background. This trains the child's own
network (backbone + the paper's head) on the product's stream (single item images and clutter
scenes at 1:3, the same synthesis) to segment the `known` items one class each, with their
exact masks: the default child (ResNet-18 at half width) from scratch, a ResNet-18 child from
the tutor's backbone (``--backbone resnet18 --head-channels 128``). Only the backbone and head
are kept: a cell's child starts from them with a fresh classifier for its own items. Plain Python.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from .child import START_FORMAT, ChildConfig, ChildTrainer
from .clutter import ClutterConfig, ClutterWorkers, ItemView
from .plots import save_curves
from .progress import BudgetProgress
from .networks import BACKBONES
from .tutor import (CHECKPOINT_FORMAT as TUTOR_FORMAT, SHIPPED_TUTOR, half_precision, load_checkpoint,
                    save_checkpoint_atomically, training_metadata)
from .training_stream import BatchMixer
from .tutor_data import (empty_platforms, load_backgrounds, load_photo_cutouts, load_split, load_views,
                         platform_composite)

# The backgrounds of bench/novel_clutter.py's test scenes: never in any training.
HELD_OUT_BACKGROUNDS = ("surface_cardboard", "surface_brown_table")


def known_item_images(data_root: Path, items: Sequence[str], composites_per_item: int = 24,
                      seed: int = 0) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """label -> (RGB image, exact 0/1 mask) single-item images: rendered turntable views where
    the item has them, else its photo cut out and placed on empty platforms at random sizes
    and turns (what the cell's cameras would see)."""
    images: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    views = load_views(data_root, items)
    for view in views:
        images.setdefault(view.label, []).append((view.image, view.mask))
    platforms = empty_platforms(views[::6]) if views else \
        [cv2.resize(b, (640, 480)) for b in load_backgrounds(data_root)]
    rng = np.random.default_rng(seed)
    photo_items = [i for i in items if i not in images]
    for item, cutout in zip(photo_items, load_photo_cutouts(data_root, photo_items)):
        for _ in range(composites_per_item):
            canvas, mask = platform_composite(platforms, cutout, rng)
            if mask is not None and mask.any():
                images.setdefault(item, []).append((canvas, mask.astype(np.uint8)))
    return images


def pretraining_config(backbone: str = ChildConfig.backbone,
                       head_channels: int = ChildConfig.head_channels) -> ChildConfig:
    """The child's defaults, but every backbone stage learning, as when the shipped starts were
    made: from scratch or from the tutor's backbone, which knows item from background only (a
    cell's child, started from this start, freezes the stem and first stage:
    ChildConfig.frozen_stages). Another backbone or head width makes a start for a child of
    that shape. SGD at lr 0.01, as the shipped starts were trained (the cell's child's defaults
    have moved since)."""
    return ChildConfig(backbone=backbone, head_channels=head_channels, frozen_stages=0, optimizer="sgd",
                       learning_rate=0.01)


def training_bases(data_root: Path, size) -> list[np.ndarray]:
    paths = sorted((data_root / "arc2017" / "backgrounds").glob("*.jpg"))
    return [cv2.resize(b, tuple(size), interpolation=cv2.INTER_AREA) for b, path in
            zip(load_backgrounds(data_root), paths) if path.stem not in HELD_OUT_BACKGROUNDS]


def pretrain(images: dict[str, list[tuple[np.ndarray, np.ndarray]]], bases: Sequence[np.ndarray], minutes: float,
             config: ChildConfig, tutor: Path | None, seed: int = 0):
    """Train a child on every label of ``images`` for ``minutes`` of wall clock; returns the
    trainer and its (seconds, loss) history."""
    labels = {k + 1: label for k, label in enumerate(sorted(images))}
    trainer = ChildTrainer(config, labels, start_checkpoint=tutor)
    mixer = BatchMixer(config.train_size, (1, 3), seed=seed)
    view_scale = config.train_size[0] / 640
    history: list[tuple[float, float]] = []
    views = []
    for class_id, label in labels.items():
        for image, mask in images[label]:
            mixer.add_single(image, mask, class_id)
            view = ItemView.from_annotation(class_id, image, mask, scale=view_scale)
            if view is not None:
                views.append(view)
    # every item in the workers' first bank: the scene stream repeats under the seed
    with ClutterWorkers(bases, ClutterConfig(size=config.train_size), workers=1, seed=seed, views=views) as workers:
        progress = BudgetProgress(f"pretraining the child on {len(labels)} known items", 60 * minutes, "images",
                                  interval_s=2.0)
        while (elapsed := progress.elapsed()) < progress.budget_s:
            batch, targets, _ = mixer.batch(config.batch_size, lambda: workers.get(timeout=60))
            history.append((elapsed, trainer.train_step(batch, targets)))
            progress.update(trainer.state.images_seen, f"loss {np.mean([v for _, v in history[-50:]]):.3f}")
    return trainer, history


def start_payload(trainer: ChildTrainer, description: dict, history) -> dict:
    """Backbone and head only (fp16, the classifier is the cell's own), with their provenance."""
    return {
        "format": START_FORMAT, "version": 1,
        "architecture": {"network": "Segmenter", "backbone": trainer.config.backbone,
                         "head_channels": trainer.config.head_channels},
        "input_size": list(trainer.config.train_size),
        "state_dict": half_precision(trainer.model.state_dict(), drop_prefix="classifier."),
        "metadata": training_metadata(description, history, iterations=trainer.state.iteration,
                                      images_seen=trainer.state.images_seen),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="pretrain_child", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--out", type=Path, default=Path("child_start.pt"))
    parser.add_argument("--minutes", type=float, default=30.0, help="wall-clock training budget")
    parser.add_argument("--tutor", default="auto",
                        help="whose backbone to start from (a tutor of the child's backbone), 'none': from scratch, "
                             "or 'auto': the shipped tutor where its backbone is the child's, else from scratch")
    parser.add_argument("--backbone", default=ChildConfig.backbone, choices=sorted(BACKBONES),
                        help="the child's backbone (children started from this start must have it too)")
    parser.add_argument("--head-channels", type=int, default=ChildConfig.head_channels,
                        help="width of the paper's head")
    parser.add_argument("--seed", type=int, default=0)
    options = parser.parse_args(argv)
    if options.head_channels < 1:
        parser.error(f"--head-channels must be positive, got {options.head_channels}")
    if not options.minutes > 0:  # refused before the minutes of loading (and NaN too)
        parser.error(f"--minutes must be positive, got {options.minutes}")
    config = pretraining_config(options.backbone, options.head_channels)
    if options.tutor.lower() == "auto":
        tutor_backbone = load_checkpoint(SHIPPED_TUTOR, TUTOR_FORMAT)["architecture"]["backbone"]
        tutor = SHIPPED_TUTOR if tutor_backbone == options.backbone else None
    else:
        tutor = None if options.tutor.lower() == "none" else Path(options.tutor)
    try:  # a tutor that cannot start this child is refused before the minutes of loading and training
        ChildTrainer(config, {1: "probe"}, start_checkpoint=tutor)
    except ValueError as error:  # a CheckpointError among them: missing, corrupt, another backbone
        parser.error(f"--tutor {options.tutor}: {error}")
    torch.set_num_threads(max(1, torch.get_num_threads()))
    known = load_split(options.data)["known"]
    images = known_item_images(options.data, known, seed=options.seed)
    print(f"child pretraining on {len(images)} known items, {sum(map(len, images.values()))} single-item images",
          flush=True)
    trainer, history = pretrain(images, training_bases(options.data, config.train_size), options.minutes, config,
                                tutor, options.seed)
    description = {"items": "known only (arc2017/split.json)", "known_items": sorted(images),
                   "single_images": sum(map(len, images.values())), "minutes": options.minutes,
                   "started_from": tutor.name if tutor else "scratch (no tutor)"}
    save_checkpoint_atomically(start_payload(trainer, description, history), options.out)
    print(f"wrote {options.out} ({options.out.stat().st_size / 1e6:.1f} MB)")
    curve = options.out.with_name(options.out.stem + "_training.png")
    save_curves(curve, {"training loss": ([t / 60 for t, _ in history], [v for _, v in history])},
                "minutes", "cross-entropy", f"Child start on {len(images)} known items ({options.minutes:g} min)",
                smooth=50)
    print(f"wrote {curve}")


if __name__ == "__main__":
    main()
