#!/usr/bin/env python3
"""The child's benchmarks on this machine: quick learning against wall-clock minutes, the
paper's Table IV (child vs PSPNet, two learning rates, four clutter levels, equal wall time),
no forgetting when an item arrives late, instance AP50 against connected components, training
throughput and detection latency. Writes bench/results/child.md, child.json and PNGs.

    python bench/child_learning.py [--phases quick,forget,table4] [--quick-minutes 2,5,10,20]
                                   [--table-minutes 2] [--forget-minutes 5]

Teaching is the product's: the shipped tutor labels single-item images, its gate decides, and
only accepted (image, fused mask) pairs reach the child. The 8 rendered items are taught from
their turntable views in rendered_dev/teach; the 16 novel items with no rendering from
composites of their one photo on empty platforms. One child learns all 24 items; it is scored
on (a) the 30 rendered tote scenes (never used in training) and (b) 30 cluttered scenes of the
20 novel items from bench/novel_clutter.py, which shares no code with the training synthesiser.
The clock counts training and synthesis waits, never evaluation.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from novel_clutter import TEST_BACKGROUNDS, make_scenes  # noqa: E402
from quickseg_ros.annotator import Annotator  # noqa: E402
from quickseg_ros.child import ChildConfig, ChildModel, ChildTrainer  # noqa: E402
from quickseg_ros.child_eval import (PredictedInstance, average_precision_50, connected_component_instances,  # noqa: E402
                                     load_rendered_clutter, overlay, semantic_scores, tutor_box_finder)
from quickseg_ros.clutter import ClutterConfig, ClutterWorkers, ItemView  # noqa: E402
from quickseg_ros.instance_detection import InstanceDetector  # noqa: E402
from quickseg_ros.networks import PSPNet, normalise  # noqa: E402
from quickseg_ros.plots import save_curves  # noqa: E402
from quickseg_ros.progress import Progress  # noqa: E402
from quickseg_ros.training_stream import BatchMixer  # noqa: E402
from quickseg_ros.tutor import SHIPPED_TUTOR, TutorModel  # noqa: E402
from quickseg_ros.tutor_data import empty_platforms, load_backgrounds, load_photo_cutouts, load_split, load_views, paste  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "bench" / "results"
CHILD_DIR = ROOT / "reports" / "bench_child"  # the quick-learning child's checkpoint (not committed)
TRAIN_SIZE = (320, 240)
BATCH = 4
CLUTTER_LEVELS = {"none": (), "3": (3,), "3+4": (3, 4), "3+4+5": (3, 4, 5)}


# ------------------------------------------------------------------ teaching
def teaching_set(tutor: TutorModel, composites_per_item: int = 24, seed: int = 5):
    """label -> accepted (image, fused mask) pairs, and the gate's counts."""
    annotator = Annotator(tutor)
    split = load_split(DATA)
    rendered = sorted(p.name for p in (DATA / "rendered_dev" / "teach").iterdir() if p.is_dir())
    photo_items = [i for i in split["novel"] if i not in rendered]
    images_by_item: dict[str, list[np.ndarray]] = {}
    views = load_views(DATA, rendered)
    for view in views:
        images_by_item.setdefault(view.label, []).append(view.image)
    platforms = empty_platforms(views[::6])
    rng = np.random.default_rng(seed)
    for item, cutout in zip(photo_items, load_photo_cutouts(DATA, photo_items)):
        for _ in range(composites_per_item):
            canvas = platforms[rng.integers(len(platforms))].copy()
            scale = rng.uniform(0.18, 0.4) * 480 / max(cutout.mask.shape)
            paste(canvas, [], cutout, scale, int(rng.uniform(0.35, 0.65) * 640), int(rng.uniform(0.4, 0.7) * 480),
                  rng.uniform(-180, 180))
            images_by_item.setdefault(item, []).append(canvas)
    taught, counts = {}, {"annotated": 0, "accepted": 0}
    for item, images in sorted(images_by_item.items()):
        accepted = []
        for start in range(0, len(images), 5):  # five cameras' frames per tutor call, as in the cell
            batch = images[start:start + 5]
            for image, annotation in zip(batch, annotator.annotate(batch)):
                counts["annotated"] += 1
                if annotation.accepted:
                    accepted.append((image, annotation.fused.mask))
        counts["accepted"] += len(accepted)
        taught[item] = accepted
    return taught, counts, rendered, split["novel"]


# ------------------------------------------------------------------ training
class PSPNetTrainer:
    """The baseline on the same stream: ResNet-50 dilated + pyramid pooling, SGD, bf16. No
    pretrained backbone exists here (no ImageNet), so its BN learns (frozen BN from scratch is
    meaningless)."""

    def __init__(self, num_classes: int, learning_rate: float):
        self.model = PSPNet("resnet50", num_classes).to(memory_format=torch.channels_last)
        self.optimizer = torch.optim.SGD(self.model.parameters(), lr=learning_rate, momentum=0.9, weight_decay=1e-4)
        self.images_seen = 0

    def train_step(self, images: np.ndarray, labels: np.ndarray) -> float:
        self.model.train()
        x = normalise(torch.from_numpy(images)).contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            logits = self.model(x)
        loss = F.cross_entropy(logits.float(), torch.from_numpy(labels))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.images_seen += len(images)
        return float(loss.detach())


@torch.inference_mode()
def probabilities_of(model: torch.nn.Module, image: np.ndarray) -> np.ndarray:
    model.eval()
    small = cv2.resize(image, TRAIN_SIZE, interpolation=cv2.INTER_AREA)
    x = normalise(torch.from_numpy(small[None])).contiguous(memory_format=torch.channels_last)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits = model(x).float()
    logits = F.interpolate(logits, size=image.shape[:2], mode="bilinear", align_corners=False)
    return torch.softmax(logits, dim=1)[0].numpy()


def evaluate(model, labels, test_sets) -> dict:
    predict = lambda image: probabilities_of(model, image).argmax(axis=0).astype(np.uint16)  # noqa: E731
    return {name: semantic_scores(scenes, predict, labels) for name, scenes in test_sets.items()}


def run(network: str, learning_rate: float, clutter: str, marks_s: list[float], taught, labels: dict[int, str],
        bases, test_sets, seed: int = 0, arrivals: dict[float, str] | None = None, keep_model: bool = False):
    """Train one network on the 1:3 stream for max(marks_s) seconds of its own clock, evaluate
    at every mark. ``arrivals``: second -> label taught only then (classes grow in place)."""
    arrivals = dict(arrivals or {})
    late = set(arrivals.values())
    class_of = {label: class_id for class_id, label in labels.items()}
    start_labels = {c: l for c, l in labels.items() if l not in late}
    if network == "child":
        trainer = ChildTrainer(ChildConfig(learning_rate=learning_rate, train_size=TRAIN_SIZE, batch_size=BATCH),
                               start_labels, tutor_checkpoint=SHIPPED_TUTOR)
    else:
        trainer = PSPNetTrainer(max(labels) + 1, learning_rate)
    grids = CLUTTER_LEVELS[clutter]
    mixer = BatchMixer(TRAIN_SIZE, (1, 3) if grids else (1, 0), seed=seed)
    workers = ClutterWorkers(bases, ClutterConfig(grid_sizes=grids, size=TRAIN_SIZE), workers=1,
                             seed=seed) if grids else None

    def teach(label: str) -> None:
        for image, mask in taught[label]:
            mixer.add_single(image, mask, class_of[label])
            if workers is not None and (view := ItemView.from_annotation(class_of[label], image, mask)) is not None:
                small = cv2.resize(view.image, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
                workers.add_view(ItemView(view.class_id, small,
                                          cv2.resize(view.mask, small.shape[1::-1], interpolation=cv2.INTER_NEAREST)))
    for label in start_labels.values():
        teach(label)
    rows, losses, clock = [], [], 0.0
    progress = Progress(f"{network} lr={learning_rate} clutter={clutter}", max(marks_s), "s", show_rate=False)
    pending = sorted(marks_s)
    try:
        while pending:
            for second in sorted(arrivals):
                if clock >= second:
                    label = arrivals.pop(second)
                    teach(label)
                    if network == "child":
                        trainer.set_labels({c: l for c, l in labels.items() if l not in arrivals.values()})
            tick = time.perf_counter()
            images, targets, _ = mixer.batch(BATCH, lambda: workers.get(timeout=60))
            losses.append((clock, trainer.train_step(images, targets)))
            clock += time.perf_counter() - tick
            progress.update(min(clock, max(marks_s)), f"loss {np.mean([l for _, l in losses[-20:]]):.3f}")
            if clock >= pending[0]:
                seen = trainer.state.images_seen if network == "child" else trainer.images_seen
                scores = evaluate(trainer.model, labels, test_sets)
                rows.append({"seconds": pending.pop(0), "images": seen, "images_per_s": seen / clock, **scores})
                print(f"  at {rows[-1]['seconds'] / 60:.1f} min: "
                      + "  ".join(f"{k} mIoU {v['miou']:.1f}" for k, v in scores.items()), flush=True)
    finally:
        if workers is not None:
            workers.close()
    return rows, losses, (trainer if keep_model else None)


# ------------------------------------------------------------------ phases
def instance_quality(child: ChildModel, tutor: TutorModel, test_sets, out: dict) -> None:
    detector = InstanceDetector(child.probabilities_at_input_size, tutor_box_finder(tutor), child.labels)
    for name, scenes in test_sets.items():
        latencies = []

        def with_tutor(image):
            start = time.perf_counter()
            detection = detector.detect(image)
            latencies.append(1000 * (time.perf_counter() - start))
            return [PredictedInstance(i.class_id, i.score, detection.instance_labels == i.instance_id)
                    for i in detection.instances]
        ours = average_precision_50(scenes, with_tutor, child.labels)
        components = average_precision_50(scenes, lambda im: connected_component_instances(child.probabilities(im)),
                                          child.labels)
        out.setdefault("instances", {})[name] = {"tutor_boxes": ours, "connected_components": components,
                                                 "latency_ms_p50": float(np.median(latencies)),
                                                 "latency_ms_p90": float(np.percentile(latencies, 90))}
        for k in range(2):
            detection = detector.detect(scenes[k].image)
            picture = overlay(scenes[k].image, detection.class_labels, child.labels,
                              [(i.class_id, i.box) for i in detection.instances])
            cv2.imwrite(str(RESULTS / f"child_detections_{name}_{k}.png"), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))


def write_report(results: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "child.json").write_text(json.dumps(results, indent=1))
    sets = results["test_sets"]
    lines = ["# The child on this machine: quick learning, Table IV, forgetting, instances, speed", "",
             f"Measured by `bench/child_learning.py` on {results['machine']} ({results['threads']} torch threads), "
             f"{results['date']}. Training at {TRAIN_SIZE[0]}x{TRAIN_SIZE[1]}, batch {BATCH}, bf16 autocast + "
             "channels_last; the clock counts training and waits for synthesis, never evaluation.", "",
             f"Teaching: the shipped tutor annotated {results['teaching']['annotated']} single-item images "
             f"(turntable views of the 8 rendered items, platform composites of the 16 other novel items), "
             f"its gate accepted {results['teaching']['accepted']}; only those reach the child. "
             f"One child learns all {results['items']} items. mIoU is over the items present in each test set "
             "(background excluded), from one confusion matrix per set:", "",
             *[f"- **{name}**: {desc}" for name, desc in sets.items()], ""]
    quick = results.get("quick")
    if quick:
        lines += ["## Quick learning (child, ResNet-18 from the tutor's backbone, lr 0.01, clutter 3+4+5)", "",
                  "| minutes | images seen | images/s | " + " | ".join(f"{n} mIoU" for n in sets) + " |",
                  "|---|---|---|" + "---|" * len(sets)]
        for row in quick["rows"]:
            lines.append(f"| {row['seconds'] / 60:g} | {row['images']} | {row['images_per_s']:.1f} | "
                         + " | ".join(f"{row[n]['miou']:.1f}" for n in sets) + " |")
        last = quick["rows"][-1]
        lines += ["", "![quick learning](child_quick_learning.png)", "",
                  f"Per item after {last['seconds'] / 60:g} min:", "",
                  "| item | " + " | ".join(sets) + " |", "|---|" + "---|" * len(sets)]
        items = sorted(set().union(*[last[n]["per_item"] for n in sets]))
        for item in items:
            lines.append(f"| {item} | " + " | ".join(f"{last[n]['per_item'][item]:.1f}" if item in last[n]["per_item"]
                                                    else "" for n in sets) + " |")
        lines.append("")
    if "instances" in results:
        lines += ["## Instances (the quick-learning child at its last mark)", "",
                  "| test set | mask AP50 tutor boxes | box AP50 tutor boxes | mask AP50 connected components | "
                  "box AP50 connected components | detection ms p50 / p90 |", "|---|---|---|---|---|---|"]
        for name, r in results["instances"].items():
            lines.append(f"| {name} | {r['tutor_boxes']['mask_ap50']:.1f} | {r['tutor_boxes']['box_ap50']:.1f} | "
                         f"{r['connected_components']['mask_ap50']:.1f} | {r['connected_components']['box_ap50']:.1f} | "
                         f"{r['latency_ms_p50']:.0f} / {r['latency_ms_p90']:.0f} |")
        lines += ["", "Detection latency is all stages for one 640x480 image: child at 320x240, one batched tutor "
                  "pass over every present class's masked image, instance split at 320x240, label images "
                  "brought back to 640x480.", "",
                  "![detections](child_detections_rendered_tote_0.png) "
                  "![detections](child_detections_novel_clutter_0.png)", ""]
    forget = results.get("forget")
    if forget:
        lines += [f"## No forgetting: `{forget['late_item']}` taught after {forget['arrival_s'] / 60:g} min", "",
                  "| minutes | old items mIoU (" + ", ".join(sets) + ") | late item IoU (" + ", ".join(sets) + ") |",
                  "|---|---|---|"]
        for row in forget["rows"]:
            lines.append(f"| {row['seconds'] / 60:.1f} | " + " / ".join(f"{row['old'][n]:.1f}" for n in sets) + " | "
                         + " / ".join(f"{row['late'][n]:.1f}" if row['late'][n] == row['late'][n] else "-"
                                      for n in sets) + " |")
        lines += ["", "Change of the old items' mIoU from the arrival to the end: "
                  + ", ".join(f"{n} {forget['change'][n]:+.1f}" for n in sets)
                  + " points (target: no drop beyond 2 points).", ""]
    table = results.get("table4")
    if table:
        lines += [f"## Table IV: child vs PSPNet, {table['minutes']:g} min of training each, same stream", "",
                  "| network | lr | clutter | images seen | images/s | " + " | ".join(f"{n} mIoU" for n in sets) + " |",
                  "|---|---|---|---|---|" + "---|" * len(sets)]
        for row in table["rows"]:
            lines.append(f"| {row['network']} | {row['lr']:g} | {row['clutter']} | {row['images']} | "
                         f"{row['images_per_s']:.1f} | " + " | ".join(f"{row[n]['miou']:.1f}" for n in sets) + " |")
        lines.append("")
    (RESULTS / "child.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--phases", default="quick,forget,table4",
                        help="any of quick, instances, forget, table4; 'report' rewrites child.md from child.json")
    parser.add_argument("--quick-minutes", default="2,5,10,20")
    parser.add_argument("--forget-minutes", type=float, default=5.0, help="before and after the late item")
    parser.add_argument("--table-minutes", type=float, default=2.0)
    args = parser.parse_args(argv)
    if args.phases == "report":
        write_report(json.loads((RESULTS / "child.json").read_text()))
        return 0
    torch.set_num_threads(2)
    torch.manual_seed(0)
    cv2.setNumThreads(1)
    tutor = TutorModel.load()
    print("teaching: the tutor labels every single-item image ...", flush=True)
    taught, counts, rendered, novel = teaching_set(tutor)
    labels = {k + 1: label for k, label in enumerate(sorted(taught))}
    print(f"  {counts['accepted']} of {counts['annotated']} accepted, {len(labels)} items", flush=True)
    bases = [cv2.resize(b, TRAIN_SIZE, interpolation=cv2.INTER_AREA) for b, path in
             zip(load_backgrounds(DATA), sorted((DATA / "arc2017" / "backgrounds").glob("*.jpg")))
             if path.stem not in TEST_BACKGROUNDS]
    test_sets = {"rendered_tote": load_rendered_clutter(DATA / "rendered_dev" / "clutter"),
                 "novel_clutter": make_scenes(DATA, count=30)}
    results_path = RESULTS / "child.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    results.update({
        "machine": f"{platform.machine()} {torch.get_num_threads()}-thread CPU", "threads": torch.get_num_threads(),
        "date": time.strftime("%Y-%m-%d"), "teaching": counts, "items": len(labels),
        "test_sets": {"rendered_tote": "the 30 rendered tote scenes of rendered_dev/clutter (8 items, true 3D "
                                       "occlusion, repeated instances)",
                      "novel_clutter": "30 piles of the 20 novel items from bench/novel_clutter.py (no grid, real "
                                       "sizes, repeats, perspective, tinted light, backgrounds training never uses)"}})
    phases = args.phases.split(",")
    if "quick" in phases:
        marks = [60 * float(m) for m in args.quick_minutes.split(",")]
        rows, losses, trainer = run("child", 0.01, "3+4+5", marks, taught, labels, bases, test_sets, keep_model=True)
        results["quick"] = {"rows": rows}
        save_curves(RESULTS / "child_quick_learning.png",
                    {f"{n} mIoU": ([r["seconds"] / 60 for r in rows], [r[n]["miou"] for r in rows])
                     for n in test_sets}, "training minutes (2 CPU cores)", "mIoU (%)",
                    "Child learning 24 items online")
        trainer.save(CHILD_DIR)  # for the instances phase, which can be rerun alone
        write_report(results)
    if "quick" in phases or "instances" in phases:
        newest = max(CHILD_DIR.glob("child_*.pt"), default=None)
        if newest is None:
            raise SystemExit("the instances phase needs the quick phase's child: run --phases quick first")
        instance_quality(ChildModel.load(newest, TRAIN_SIZE), tutor, test_sets, results)
        write_report(results)
    if "forget" in phases:
        late = "expo_eraser"  # in both test sets
        arrival = 60 * args.forget_minutes
        order = [l for l in sorted(taught) if l != late] + [late]  # the late item gets the next class id
        forget_labels = {k + 1: label for k, label in enumerate(order)}
        rows, _, _ = run("child", 0.01, "3+4+5", [arrival - 1, 2 * arrival], taught, forget_labels, bases, test_sets,
                         seed=1, arrivals={arrival: late})
        table = []
        for row in rows:
            old = {n: float(np.nanmean([v for k, v in row[n]["per_item"].items() if k != late])) for n in test_sets}
            table.append({"seconds": row["seconds"], "old": old,
                          "late": {n: row[n]["per_item"].get(late, float("nan")) for n in test_sets}})
        results["forget"] = {"late_item": late, "arrival_s": arrival, "rows": table,
                             "change": {n: table[-1]["old"][n] - table[0]["old"][n] for n in test_sets}}
        write_report(results)
    if "table4" in phases:
        rows = []
        for network in ("child", "pspnet"):
            for lr in (0.01, 0.001):
                for clutter in CLUTTER_LEVELS:
                    (row,), _, _ = run(network, lr, clutter, [60 * args.table_minutes], taught, labels, bases,
                                       test_sets, seed=2)
                    rows.append({"network": network, "lr": lr, "clutter": clutter, **row})
                    results["table4"] = {"minutes": args.table_minutes, "rows": rows}
                    write_report(results)
    write_report(results)
    print(f"wrote {RESULTS / 'child.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
