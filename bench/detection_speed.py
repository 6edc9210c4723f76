#!/usr/bin/env python3
"""Detection speed, all stages, against the detection code of an earlier commit in the same rounds.

    python bench/detection_speed.py [--rounds 3] [--baseline de14378]

A whole 640x480 detection as the detection server runs it (the child at its detection scale,
the tutor's boxes on the mosaic of masked pieces, the instance split, label images back at
640x480), for the quick-learning children of bench/child_learning.py on their own test
scenes. Beside it the same children and tutor through the package as of ``--baseline`` (from
git), every scene run by both, one after the other, in alternating order: this shared
machine's speed drifts by a third within minutes, a ratio of neighbours does not. Also how
far the two agree (share of pixels with the same class label, instances found). Writes
bench/results/detection_speed.md.
"""
from __future__ import annotations

import argparse
import importlib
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

# The detection code before the child and the tutor ran folded in bf16, the child's
# probabilities were smoothed at its stride and connected components were found once per
# class (2026-12-17)
BASELINE_COMMIT = "de14378"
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


def detector(modules, checkpoint: Path, scale: float):
    model = modules["child"].ChildModel.load(checkpoint, detection_scale=scale)
    boxes = modules["tutor"].TutorModel.load(tutor.SHIPPED_TUTOR)
    found = modules["instance_detection"].InstanceDetector(model.probabilities_at_input_size,
                                                           lambda images: boxes.find_boxes(images), model.labels)
    found.warm_up((640, 480))
    return found


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3, help="passes over each test set's 30 scenes")
    parser.add_argument("--baseline", default=BASELINE_COMMIT, help="the commit to measure against")
    args = parser.parse_args(argv)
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
        for scale in scales:
            now, before = detector(today, checkpoint, scale), detector(baseline, checkpoint, scale)
            times = {"today": [], "baseline": []}
            agree, instances = [], {"today": 0, "baseline": 0}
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
                        for which in instances:
                            instances[which] += len(results[which].instances)
            ratios = np.array(times["baseline"]) / np.array(times["today"])
            size = child.detection_input_size(TRAIN_SIZE, scale)
            rows.append({"cell": name, "scale": scale, "size": size,
                         **{f"{w}_{q}": float(np.percentile(times[w], p)) for w in times for q, p in (("p50", 50), ("p90", 90))},
                         "ratio": float(np.median(ratios)), "agree": 100 * float(np.mean(agree)),
                         "instances_today": instances["today"], "instances_baseline": instances["baseline"]})
            r = rows[-1]
            print(f"{name} x{scale:g} ({size[0]}x{size[1]}): today {r['today_p50']:.0f} / {r['today_p90']:.0f} ms, "
                  f"{args.baseline} {r['baseline_p50']:.0f} / {r['baseline_p90']:.0f} ms (p50 / p90), "
                  f"{r['ratio']:.2f}x; labels agree on {r['agree']:.2f} % of the pixels", flush=True)
    lines = ["# Detection speed, all stages, against the code of " + args.baseline, "",
             f"Measured by `bench/detection_speed.py` on {platform.processor() or platform.machine()}, 2 torch "
             f"threads, {time.strftime('%Y-%m-%d %H:%M')}. One 640x480 detection as the detection server runs "
             "it (the child at its detection scale, the tutor's boxes on the mosaic of masked pieces, the "
             "instance split, label images back at 640x480), for the quick-learning children of "
             f"`bench/child_learning.py` on their 30 test scenes, {args.rounds} rounds. Every scene ran through "
             f"both today's package and the package of {args.baseline} (from git), one right after the other in "
             "alternating order; the ratio is the median of those pairs' ratios.", "",
             "| test set | scale | child input | today ms p50 / p90 | " + args.baseline + " ms p50 / p90 | "
             "speed-up (pairs' median) | class labels agreeing | instances found, today / before |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['cell']} | {r['scale']:g} | {r['size'][0]}x{r['size'][1]} | {r['today_p50']:.0f} / "
                     f"{r['today_p90']:.0f} | {r['baseline_p50']:.0f} / {r['baseline_p90']:.0f} | {r['ratio']:.2f}x | "
                     f"{r['agree']:.2f} % | {r['instances_today']} / {r['instances_baseline']} |")
    lines += ["", f"What changed since {args.baseline}: the child's batch norm folded into its convolutions and "
              "its weights held in bf16 (autocast cast them on every call); its probabilities softmaxed and "
              "smoothed at its stride 4 (sigma 3 / 4 px there) and only then brought to its input size, where "
              "before the logits were brought to the input size first: 16x the pixels for the softmax and the "
              "smoothing; the tutor folded and in bf16 too; each class mask's connected pieces found once, for "
              "the mosaic and for the split, and the pieces cut to their boxes, not a whole-frame mask each.", ""]
    RESULTS.write_text("\n".join(lines))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
