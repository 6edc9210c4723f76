#!/usr/bin/env python3
"""Detection speed, all stages, against the detection code of an earlier commit in the same rounds.

    python bench/detection_speed.py [--rounds 3] [--baseline 31bf186] [--splits connected_components,tutor_boxes]

A whole 640x480 detection as the detection server runs it (the child at its detection scale,
its probabilities following the image's edges, the instance split: by connected components,
the server's default, or by the tutor's boxes on the mosaic of masked pieces; label images
back at 640x480), for the quick-learning children of bench/child_learning.py on their own
test scenes. Beside it the same children (and tutor) through the package as of
``--baseline`` (from git), every scene run by both, one after the other, in alternating
order: this shared machine's speed drifts by a third within minutes, a ratio of neighbours
does not. Also how far the two agree (share of pixels with the same class and instance
label, scenes whose instance lists are the same to the pixel count). Writes
bench/results/detection_speed.md.
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import io
import platform
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from child_learning import CHILD_DIR, DATA, DETECTION_SCALES, TRAIN_SIZE  # noqa: E402
from novel_clutter import make_scenes  # noqa: E402
from quickseg_ros import child, instance_detection, tutor  # noqa: E402
from quickseg_ros.child_eval import load_rendered_clutter  # noqa: E402

# The detection code before the guided filter's fit was solved in closed form and applied
# class-major, and the instance split worked on each piece's box (2026-12-20). Before it,
# de14378 (2026-12-17): the code before the networks were folded, the probabilities smoothed
# at the child's stride and the connected pieces found once per class.
BASELINE_COMMIT = "31bf186"
# what the default baseline lacks, for the report (another baseline: bench/HISTORY.md)
CHANGES = {
    "31bf186": "the guided filter's per-window fit solved in closed form (the 3x3 colour covariance inverted by "
               "its cofactors, where a batched np.linalg.inv and matmul took 5x as long) and all its window means "
               "in one box filter; its coefficients brought to the full size and applied there class-major, plane "
               "by plane (twice as fast as the pixel-major arrays of one resize call); the image resized once for "
               "the network and the filter; the class labels a plane at a time (numpy's argmax across 9 planes "
               "took 4-5x as long); the present classes counted by bincount, not np.unique; each class mask's "
               "connected pieces found in the box around its pixels (OpenCV's statistics pass over the whole "
               "frame cost 5x as much); each instance kept, scored and measured on its own box, not as a "
               "whole-frame mask; the image no longer resized for a split that makes no mosaic.",
    "de14378": "the child's batch norm folded into its convolutions and its weights held in bf16 (autocast cast "
               "them on every call); its probabilities softmaxed and smoothed at its stride 4 and only then "
               "brought to its input size; the tutor folded and in bf16 too; each class mask's connected pieces "
               "found once, for the mosaic and for the split, and the pieces cut to their boxes.",
}
SPLITS = ("connected_components", "tutor_boxes")
RESULTS = ROOT / "bench" / "results" / "detection_speed.md"


def load_baseline(commit: str):
    """The package as of ``commit``, importable beside today's as ``quickseg_baseline``."""
    try:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", commit, "quickseg_ros"],
                                 check=True, capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        raise SystemExit(f"no baseline: cannot read quickseg_ros at commit {commit} from git ({error})")
    folder = Path(tempfile.mkdtemp())
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(folder, filter="data")
    (folder / "quickseg_ros").rename(folder / "quickseg_baseline")
    sys.path.insert(0, str(folder))
    return {name: importlib.import_module(f"quickseg_baseline.{name}") for name in ("child", "tutor",
                                                                                     "instance_detection")}


def detector(modules, checkpoint: Path, scale: float, split: str):
    model = modules["child"].ChildModel.load(checkpoint, detection_scale=scale)
    boxes = modules["tutor"].TutorModel.load(tutor.SHIPPED_TUTOR) if split == "tutor_boxes" else None
    find_boxes = (lambda images: boxes.find_boxes(images)) if boxes is not None else None
    detector_class = modules["instance_detection"].InstanceDetector
    if "split" not in inspect.signature(detector_class).parameters:
        if split != "tutor_boxes":
            raise SystemExit(f"the baseline's detector has no {split} split: pass --splits tutor_boxes")
        found = detector_class(model.probabilities_at_input_size, find_boxes, model.labels)
    else:
        found = detector_class(model.probabilities_at_input_size, find_boxes, model.labels, split=split)
    found.warm_up((640, 480))
    return found


def instance_agreement(a: np.ndarray, b: np.ndarray) -> float:
    """The share of pixels whose instance is the same in two instance label images, whatever
    the numbering (connected pieces may be numbered in another order): each instance paired
    with the one of the other image it shares most pixels with, both ways, the lower share."""
    pairs, counts = np.unique(a.astype(np.int64).ravel() << 16 | b.astype(np.int64).ravel(), return_counts=True)
    shares = []
    for key in (pairs >> 16, pairs & 0xFFFF):
        best: dict[int, int] = {}
        for instance, count in zip(key.tolist(), counts.tolist()):
            best[instance] = max(best.get(instance, 0), count)
        shares.append(sum(best.values()) / a.size)
    return min(shares)


def same_instances(a, b) -> bool:
    return [(i.class_id, i.box, i.pixels, round(i.score, 4)) for i in a.instances] == \
        [(i.class_id, i.box, i.pixels, round(i.score, 4)) for i in b.instances]


def measure(name, scenes, checkpoint, scale, split, baseline, today, args) -> dict:
    """One test set at one scale and split, today's package against the baseline's."""
    now, before = detector(today, checkpoint, scale, split), detector(baseline, checkpoint, scale, split)
    times = {"today": [], "baseline": []}
    agree, agree_instances, identical, instances = [], [], 0, {"today": 0, "baseline": 0}
    for round_ in range(args.rounds):
        for k, scene in enumerate(scenes):
            order = (("today", now), ("baseline", before)) if (k + round_) % 2 else \
                (("baseline", before), ("today", now))
            results = {}
            for which, found in order:
                start = time.perf_counter()
                results[which] = found.detect(scene.image)
                times[which].append(1000 * (time.perf_counter() - start))
            if round_ == 0:
                agree.append(float(np.mean(results["today"].class_labels == results["baseline"].class_labels)))
                agree_instances.append(instance_agreement(results["today"].instance_labels,
                                                          results["baseline"].instance_labels))
                identical += same_instances(results["today"], results["baseline"])
                for which in instances:
                    instances[which] += len(results[which].instances)
    ratios = np.array(times["baseline"]) / np.array(times["today"])
    size = child.detection_input_size(TRAIN_SIZE, scale)
    r = {"cell": name, "split": split, "scale": scale, "size": size,
         **{f"{w}_{q}": float(np.percentile(times[w], p)) for w in times for q, p in (("p50", 50), ("p90", 90))},
         "ratio": float(np.median(ratios)), "agree": 100 * float(np.mean(agree)),
         "agree_instances": 100 * float(np.mean(agree_instances)), "identical": identical, "scenes": len(scenes),
         "instances_today": instances["today"], "instances_baseline": instances["baseline"]}
    print(f"{name} {split} x{scale:g} ({size[0]}x{size[1]}): today {r['today_p50']:.0f} / {r['today_p90']:.0f} ms, "
          f"{args.baseline} {r['baseline_p50']:.0f} / {r['baseline_p90']:.0f} ms (p50 / p90), "
          f"{r['ratio']:.2f}x; labels agree on {r['agree']:.2f} % of the pixels, instance lists the same in "
          f"{identical} of {len(scenes)} scenes", flush=True)
    return r


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "CPU unknown"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3, help="passes over each test set's 30 scenes")
    parser.add_argument("--baseline", default=BASELINE_COMMIT, help="the commit to measure against")
    parser.add_argument("--splits", default=",".join(SPLITS),
                        help=f"instance splits to measure, comma-separated, of {', '.join(SPLITS)}")
    args = parser.parse_args(argv)
    splits = [name for name in args.splits.split(",") if name]
    unknown = [name for name in splits if name not in SPLITS]
    if unknown or not splits:
        parser.error(f"--splits takes {', '.join(SPLITS)}, got {args.splits!r}")
    torch.set_num_threads(2)
    baseline = load_baseline(args.baseline)
    today = {"child": child, "tutor": tutor, "instance_detection": instance_detection}
    cells = {"rendered_tote": (load_rendered_clutter(DATA / "rendered_dev" / "clutter"),
                               sorted({1.5, 1.75, DETECTION_SCALES["rendered_tote"]})),
             "novel_clutter": (make_scenes(DATA, count=30), [DETECTION_SCALES["novel_clutter"]])}
    rows = []
    for name, (scenes, scales) in cells.items():
        checkpoint = max((CHILD_DIR / name).glob("child_*.pt"), default=None)
        if checkpoint is None:
            raise SystemExit(f"no child of {name} in {CHILD_DIR}: run bench/child_learning.py --phases quick first")
        for split in splits:
            for scale in scales:
                rows.append(measure(name, scenes, checkpoint, scale, split, baseline, today, args))
    lines = ["# Detection speed, all stages, against the code of " + args.baseline, "",
             f"Measured by `bench/detection_speed.py` on {platform.processor() or platform.machine()}, "
             f"{cpu_name()}, 2 torch threads, {time.strftime('%Y-%m-%d %H:%M')}. One 640x480 detection as the "
             "detection server runs it (the child at its detection scale, its probabilities following the "
             "image's edges, the instance split: by connected components, the server's default, or by the "
             "tutor's boxes on the mosaic of masked pieces; label images back at 640x480), for the "
             f"quick-learning children of `bench/child_learning.py` on their 30 test scenes, {args.rounds} rounds. "
             f"Every scene ran through both today's package and the package of {args.baseline} (from git), one "
             "right after the other in alternating order; the ratio is the median of those pairs' ratios.", "",
             "| test set | split | scale | child input | today ms p50 / p90 | " + args.baseline + " ms p50 / p90 | "
             "speed-up (pairs' median) | class / instance labels agreeing | scenes with the same instances | "
             "instances found, today / before |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['cell']} | {r['split']} | {r['scale']:g} | {r['size'][0]}x{r['size'][1]} | "
                     f"{r['today_p50']:.0f} / {r['today_p90']:.0f} | {r['baseline_p50']:.0f} / "
                     f"{r['baseline_p90']:.0f} | {r['ratio']:.2f}x | {r['agree']:.2f} / {r['agree_instances']:.2f} % "
                     f"| {r['identical']} of {r['scenes']} | {r['instances_today']} / {r['instances_baseline']} |")
    changes = CHANGES.get(args.baseline, "see bench/HISTORY.md.")
    lines += ["", f"What changed since {args.baseline}: {changes}", ""]
    RESULTS.write_text("\n".join(lines))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
