"""What forgetting an item (forget_item) does to the child, on the rendered tote.

    python bench/forget_item.py [--item windex] [--prefix-images 10000] [--after-images 5000] [--seed 1]

The defaults train on the 8 rendered items (taught from their turntable views through the
tutor, as in bench/child_learning.py) to ``--prefix-images``; the checkpoint then goes on in two
arms on the same stream and seed for ``--after-images``: every item kept, or ``--item``
forgotten as the trainer node forgets it (ChildTrainer.forget_classes: its row silenced, its
images and scenes out of the stream). Each is scored on the 30 tote scenes at the tote's
detection scale: the other items' mIoU with the forgotten item's true pixels left out and
counted, its own IoU, and where its pixels go (background, another item). "At the forget" is
the checkpoint as the detection server serves it the moment the item is forgotten: its class's
probability 0. Writes bench/results/forget_item.md and .json.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import child_learning as bench  # noqa: E402

from quickseg_ros.child import ChildModel, ChildTrainer  # noqa: E402
from quickseg_ros.child_eval import load_rendered_clutter, semantic_scores  # noqa: E402
from quickseg_ros.networks import cpu_model_name  # noqa: E402
from quickseg_ros.tutor import TutorModel  # noqa: E402

CELL = "rendered_tote"
FOLDER = bench.ROOT / "reports" / "bench_forget"  # the prefix's checkpoint (not committed)


def scores(network, labels: dict[int, str], scenes, size: tuple[int, int], forgotten: str) -> dict:
    """The other items' mIoU (the forgotten item's true pixels left out, and counted), its IoU,
    and the shares of its true pixels labelled background, another item, itself."""
    child = ChildModel(network, labels, size)
    class_of = {label: c for c, label in labels.items()}
    gone = class_of[forgotten]
    predictions = {id(scene.image): child.probabilities(scene.image).argmax(axis=0) for scene in scenes}
    semantic = semantic_scores(scenes, lambda image: predictions[id(image)], labels, left_out=(forgotten,))
    went = np.zeros(3)
    for scene in scenes:
        truth = scene.class_map(class_of) == gone
        predicted = predictions[id(scene.image)][truth]
        went += [(predicted == 0).sum(), ((predicted != 0) & (predicted != gone)).sum(), (predicted == gone).sum()]
    network.train()
    others = [v for k, v in semantic["per_item"].items() if k != forgotten]
    return {"others_alone": float(np.mean(list(semantic["per_item_without_left_out"].values()))),
            "others_all": float(np.mean(others)), "forgotten_iou": semantic["per_item"].get(forgotten, float("nan")),
            "forgotten_pixels": {k: float(v) for k, v in zip(("background", "other items", "itself"),
                                                             100.0 * went / max(1.0, went.sum()))},
            "per_item_alone": semantic["per_item_without_left_out"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="forget_item", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--item", default="windex", help="the item forgotten (one of the 8 rendered items)")
    parser.add_argument("--prefix-images", type=int, default=10000, help="images trained before the forget")
    parser.add_argument("--after-images", type=int, default=5000, help="images trained after it, in each arm")
    parser.add_argument("--seed", type=int, default=1, help="the prefix's stream (the arms take seed + 1)")
    args = parser.parse_args(argv)
    if args.prefix_images < 100 or args.after_images < 100:
        parser.error("--prefix-images and --after-images must be at least 100")
    rendered, _ = bench.item_lists()
    items = sorted(rendered)
    if args.item not in items:
        parser.error(f"--item must be one of the rendered items: {', '.join(items)}")
    torch.set_num_threads(2)
    torch.manual_seed(0)
    import cv2

    cv2.setNumThreads(1)
    started = time.strftime("%Y-%m-%d %H:%M")
    labels = bench.class_table(items)
    kept_labels = {c: label for c, label in labels.items() if label != args.item}
    scenes = load_rendered_clutter(bench.DATA / "rendered_dev" / "clutter")
    size = bench.detection_sizes_of(CELL)[CELL]
    bases = bench.training_bases(bench.TRAIN_SIZE)
    print("teaching: the tutor labels every single-item image ...", flush=True)
    taught, _ = bench.teaching_set(TutorModel.load(), needed=set(items))

    print(f"prefix: the defaults on all {len(items)} items to {args.prefix_images} images", flush=True)
    _, _, trainer = bench.run("child", bench.DEFAULT_LR, "3+4+5", [], taught, labels, bases, {CELL: scenes},
                              seed=args.seed, keep_model=True, marks_images=[args.prefix_images])
    FOLDER.mkdir(parents=True, exist_ok=True)
    for old in FOLDER.glob("child_*.pt"):
        old.unlink()
    path = trainer.save(FOLDER)
    rows = {"at the forget": {"kept": scores(trainer.inference_network(), labels, scenes, size, args.item)}}
    served = ChildTrainer.resume(path)
    served.forget_classes([c for c, label in labels.items() if label == args.item])
    rows["at the forget"]["forgotten"] = scores(served.inference_network(), labels, scenes, size, args.item)
    after = f"{args.after_images} images later"
    rows[after] = {}
    for arm, arm_labels in (("kept", labels), ("forgotten", kept_labels)):
        print(f"arm '{arm}': {args.after_images} more images", flush=True)
        resumed = ChildTrainer.resume(path)
        if arm == "forgotten":
            resumed.forget_classes([c for c in labels if c not in arm_labels])
        _, _, resumed = bench.run("child", bench.DEFAULT_LR, "3+4+5", [], taught, arm_labels, bases, {CELL: scenes},
                                  seed=args.seed + 1, keep_model=True, trainer=resumed,
                                  marks_images=[resumed.state.images_seen + args.after_images])
        rows[after][arm] = scores(resumed.inference_network(), labels, scenes, size, args.item)
    result = {"date": started, "machine": cpu_model_name(), "item": args.item, "prefix_images": args.prefix_images,
              "after_images": args.after_images, "seed": args.seed, "detection_size": list(size), "rows": rows}
    bench.save_results("forget_item", result, report_lines(result))
    return 0


def report_lines(result: dict) -> list[str]:
    item = result["item"]
    lines = [f"# Forgetting an item: `{item}` on the rendered tote ({result['date']}, {result['machine']})", "",
             f"The defaults trained on the 8 rendered items to {result['prefix_images']} images (seed "
             f"{result['seed']}), then the checkpoint trained on in two arms on the same stream (seed "
             f"{result['seed'] + 1}): every item kept, or `{item}` forgotten as the trainer node forgets it (its "
             "classifier row silenced, its images and scenes out of the stream). \"At the forget\": the "
             "checkpoint as the detection server serves it once the item is forgotten (its class's probability 0). "
             f"mIoU on the 30 tote scenes at the detection scale ({result['detection_size'][0]}x"
             f"{result['detection_size'][1]}); the other 7 items with `{item}`'s true pixels left out, and "
             "counted (then a pixel of it labelled as another item is that item's false positive).", "",
             f"| when | arm | other items, its pixels left out | other items, its pixels counted | `{item}` IoU | "
             f"its pixels labelled background / another item / itself (%) |", "|---|---|---|---|---|---|"]
    for when, arms in result["rows"].items():
        for arm, row in arms.items():
            went = row["forgotten_pixels"]
            lines.append(f"| {when} | {arm} | {row['others_alone']:.1f} | {row['others_all']:.1f} | "
                         f"{row['forgotten_iou']:.1f} | {went['background']:.0f} / {went['other items']:.0f} / "
                         f"{went['itself']:.0f} |")
    return lines + [""]


if __name__ == "__main__":
    sys.exit(main())
