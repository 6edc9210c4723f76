"""Train the class-agnostic tutor on `known` items only, and evaluate it on `novel` items.

    train_tutor --data ../shared/data --minutes 45 --out quickseg_ros/data/tutor.pt

Samples are drawn once into RAM (rendered turntable views of known items, and known-item
photo cut-outs composited onto empty-platform, tote and surface backgrounds), then trained
with the augmentations switched on, in bf16 on the CPU, for a wall-clock budget.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .networks import BACKBONES, Tutor, normalise, upsample_bilinear, use_bf16
from .plots import save_curves
from .progress import BudgetProgress, Progress, format_duration
from .tutor import CHECKPOINT_FORMAT, TutorModel, half_precision, save_checkpoint_atomically, training_metadata
from .tutor_eval import annotation_segmenter, rendered_test_set, score_masks
from .tutor_data import (Augmentations, TutorSampler, centernet_targets, empty_platforms, load_backgrounds,
                         load_photo_cutouts, load_split, load_views, crop_to_mask, platform_centre)


def build_sampler(data_root: Path, items: list[str], size, augmentations: Augmentations) -> TutorSampler:
    views = load_views(data_root, items)
    cutouts = load_photo_cutouts(data_root, items)
    cutouts += [c for v in views[::3] if (c := crop_to_mask(v.image, v.mask)) is not None]
    platform_views = views[::4]
    backgrounds = empty_platforms(platform_views) + load_backgrounds(data_root)
    anchors = [platform_centre(v) for v in platform_views]
    return TutorSampler(views, cutouts, backgrounds, tuple(size), augmentations, anchors=anchors)


def focal_loss(logits, target):
    """CenterNet's penalty-reduced focal loss on the centre heatmap."""
    prob = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    positive = target.eq(1).float()
    pos = -(torch.log(prob) * (1 - prob) ** 2 * positive).sum()
    neg = -(torch.log(1 - prob) * prob ** 2 * (1 - target) ** 4 * (1 - positive)).sum()
    return (pos + neg) / positive.sum().clamp(min=1)


def tutor_loss(out, masks, heat, size, offset, weight):
    mask_logits = upsample_bilinear(out["mask"].float(), masks.shape[-2:])
    bce = F.binary_cross_entropy_with_logits(mask_logits[:, 0], masks)
    prob = torch.sigmoid(mask_logits[:, 0])
    dice = 1 - (2 * (prob * masks).sum((1, 2)) + 1) / (prob.sum((1, 2)) + masks.sum((1, 2)) + 1)
    centres = weight.sum().clamp(min=1)
    size_l1 = (F.l1_loss(out["size"].float(), size, reduction="none") * weight).sum() / centres
    offset_l1 = (F.l1_loss(out["offset"].float(), offset, reduction="none") * weight).sum() / centres
    return bce + dice.mean() + focal_loss(out["heatmap"].float(), heat) + 0.5 * size_l1 + offset_l1


def draw_samples(sampler: TutorSampler, count: int, seed: int):
    rng = np.random.default_rng(seed)
    W, H = sampler.size
    images = np.zeros((count, H, W, 3), np.uint8)
    masks = np.zeros((count, H, W), np.uint8)
    targets = [np.zeros((count, c, H // Tutor.STRIDE, W // Tutor.STRIDE), np.float32) for c in (1, 2, 2, 1)]
    progress = Progress("draw samples", count, "samples")
    for i in range(count):
        image, mask, boxes = sampler.sample(rng)
        images[i], masks[i] = image, mask
        for array, value in zip(targets, centernet_targets(boxes, W // Tutor.STRIDE, H // Tutor.STRIDE,
                                                          Tutor.STRIDE)):
            array[i] = value
        progress.update(i + 1)
    return images, masks, targets


def train(sampler: TutorSampler, minutes: float, samples: int, batch_size: int = 8, seed: int = 0,
          backbone: str = "resnet18_half", lr: float = 2e-3, log=print):
    torch.manual_seed(seed)
    images, masks, (heat, size, offset, weight) = draw_samples(sampler, samples, seed)
    network = Tutor(backbone).to(memory_format=torch.channels_last)
    optimiser = torch.optim.AdamW(network.parameters(), lr=lr, weight_decay=1e-4)
    budget_s = minutes * 60
    rng = np.random.default_rng(seed + 1)
    step, seen, history = 0, 0, []
    network.train()
    bf16 = use_bf16()  # where the CPU computes bf16; emulated it is 10x slower than fp32
    progress = BudgetProgress("train tutor", budget_s, "images", interval_s=15)
    while (elapsed := progress.elapsed()) < budget_s:
        for group in optimiser.param_groups:  # cosine decay over the time budget
            group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * min(1.0, elapsed / budget_s)))
        index = rng.integers(0, samples, batch_size)
        x = normalise(torch.from_numpy(images[index])).contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = network(x)
        loss = tutor_loss(out, torch.from_numpy(masks[index]).float(), *(torch.from_numpy(t[index])
                                                                          for t in (heat, size, offset, weight)))
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        step += 1
        seen += batch_size
        history.append((elapsed, loss.item()))
        progress.update(seen, extra=f"step {step}  loss {np.mean([h[1] for h in history[-20:]]):.3f}")
    log(f"trained {step} steps, {seen} images in {format_duration(progress.elapsed())}")
    return network.eval(), {"steps": step, "images_seen": seen, "history": history}


def checkpoint_payload(network: Tutor, size, data_description: dict, stats: dict) -> dict:
    return {
        "format": CHECKPOINT_FORMAT, "version": 1,
        "architecture": {"network": "Tutor", "backbone": network.backbone.name,
                         "head_channels": network.head.out_channels},
        "input_size": list(size),
        "state_dict": half_precision(network.state_dict()),
        "metadata": training_metadata(data_description, stats["history"], steps=stats["steps"],
                                      images_seen=stats["images_seen"]),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="train_tutor", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--out", type=Path, default=Path("tutor.pt"))
    parser.add_argument("--minutes", type=float, default=40.0, help="wall-clock training budget")
    parser.add_argument("--samples", type=int, default=6000, help="training samples drawn into RAM")
    parser.add_argument("--size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    parser.add_argument("--backbone", default="resnet18", choices=sorted(BACKBONES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--curve", type=Path, help="training-curve PNG (default: next to --out)")
    options = parser.parse_args(argv)
    # refused before the minutes of drawing samples (and NaN too)
    if not options.minutes > 0 or options.samples < 1:
        parser.error(f"--minutes must be positive and --samples at least 1, got {options.minutes} and "
                     f"{options.samples}")
    torch.set_num_threads(max(1, torch.get_num_threads()))

    split = load_split(options.data)
    sampler = build_sampler(options.data, split["known"], options.size, Augmentations())
    print(f"tutor training on {len(split['known'])} known items: {len(sampler.views)} rendered views, "
          f"{len(sampler.cutouts)} cut-outs, {len(sampler.backgrounds)} backgrounds", flush=True)
    network, stats = train(sampler, options.minutes, options.samples, seed=options.seed, backbone=options.backbone)
    description = {"items": "known only (arc2017/split.json)", "known_items": split["known"],
                   "rendered_views": len(sampler.views), "cutouts": len(sampler.cutouts),
                   "samples": options.samples, "minutes": options.minutes}
    save_checkpoint_atomically(checkpoint_payload(network, options.size, description, stats), options.out)
    print(f"wrote {options.out} ({options.out.stat().st_size / 1e6:.1f} MB)")
    curve = options.curve or options.out.with_name(options.out.stem + "_training.png")
    save_curves(curve, {"training loss": ([t / 60 for t, _ in stats["history"]], [v for _, v in stats["history"]])},
                "minutes", "loss (mask BCE + dice + box focal + size/offset L1)",
                f"Tutor training on known items ({network.backbone.name}, {options.minutes:g} min)", smooth=50)
    print(f"wrote {curve}")
    model = TutorModel.load(options.out)
    novel_views = rendered_test_set(options.data)
    if novel_views:  # the figure bench/tutor_table3.py reports for this set
        mask_miou, box_miou = score_masks(novel_views, annotation_segmenter(model))
        print(f"novel rendered views: mask mIoU {mask_miou:.1f}, box mIoU {box_miou:.1f} ({len(novel_views)} images)")


if __name__ == "__main__":
    main()
