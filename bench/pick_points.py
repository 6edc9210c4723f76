"""Where a grasp planner would pick: do the detection server's pick points land on the item asked for?

    python bench/pick_points.py [--images 10000] [--cells rendered_tote,novel_clutter] [--retrain] [--seed 0]

Each test set's child is trained as in bench/child_learning.py (its items taught from the
shipped tutor's gated labels, the defaults, to ``--images`` images; kept under
reports/bench_pick/ and reused unless ``--retrain``), and detects as the server does (its
detection scale, split by connected components). Then, as a planner working through an order,
every item present in a scene is asked for (``target_labels`` = that item) and the
highest-scored instance of it is picked at one point, by three rules applied to the same
instance: the server's pick point (the pixel farthest from every pixel not the instance's),
the centroid of the instance's pixels, the centre of its box. Each pick is scored against the
scene's exact instance masks: on the item asked for, and then with room for a suction cup of
radius 10 / 15 mm (its true clearance on that instance, in the scene's pixels per metre); on
another item; on the tote; nothing found. The same rules on the item's largest true instance
show what a rule costs with a perfect mask. Also: the pick point's cost per detection, the
pick point taking the instance of largest clearance instead of the highest score, and what the
request's ``min_score`` trades (wrong picks against items found). Writes
bench/results/pick_points.md and .json, and pick_points_<test set>_<k>.png (two scenes each).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import child_learning as bench  # noqa: E402
from novel_clutter import make_scenes  # noqa: E402

from quickseg_ros.child import ChildModel  # noqa: E402
from quickseg_ros.child_eval import (PICK_OUTCOMES, InstanceScene, asked_items, load_rendered_clutter,  # noqa: E402
                                     overlay, pick_outcome)
from quickseg_ros.fusion import mask_box  # noqa: E402
from quickseg_ros.instance_detection import InstanceDetector, clearance_map, pick_point  # noqa: E402
from quickseg_ros.networks import cpu_model_name  # noqa: E402
from quickseg_ros.tutor import TutorModel  # noqa: E402

FOLDER = bench.ROOT / "reports" / "bench_pick"  # each test set's child (not committed)
CUP_RADII_MM = (10, 15)
RULES = ("pick point", "mask centroid", "box centre")
MIN_SCORES = (0.0, 0.5, 0.6, 0.7, 0.8, 0.9)  # the request's min_score a planner might set
OUTCOMES = (PICK_OUTCOMES[0], *(f"with a {r} mm cup" for r in CUP_RADII_MM), *PICK_OUTCOMES[1:])


def rule_points(mask: np.ndarray, box: tuple[int, int, int, int], pick: tuple[int, int]) -> dict[str, tuple[int, int]]:
    """Each rule's point (column, row) for one instance: ``mask`` its pixels (bool, whole frame)."""
    rows, cols = np.nonzero(mask)
    x, y, w, h = box
    return {"pick point": pick, "mask centroid": (int(round(cols.mean())), int(round(rows.mean()))),
            "box centre": (x + w // 2, y + h // 2)}


def true_clearances(scene: InstanceScene) -> np.ndarray:
    """Each pixel's distance to the nearest pixel not of its true instance (another instance,
    the tote, beyond the frame), in pixels, as the pick point counts it; 0 on the tote."""
    clearances = np.zeros(scene.instance_labels.shape, np.float32)
    for instance in scene.instance_items:
        mask = scene.instance_labels == instance
        box = mask_box(mask)
        if box is not None:
            x, y, w, h = box
            window = (slice(y, y + h), slice(x, x + w))
            clearances[window] = np.where(mask[window], clearance_map(mask[window]), clearances[window])
    return clearances


def outcome(scene: InstanceScene, clearances: np.ndarray, item: str, point, radii_px: list[float]) -> list[str]:
    """What a pick at ``point`` (or None: nothing found) does: the outcomes it counts for."""
    landed = pick_outcome(scene, item, point)
    if landed != "on the item":
        return [landed]
    return [landed] + [f"with a {r} mm cup" for r, px in zip(CUP_RADII_MM, radii_px)
                       if clearances[point[1], point[0]] > px]


def score_cell(name: str, detector: InstanceDetector, scenes: list[InstanceScene], pictures: int = 2) -> dict:
    counts = {f"{source}/{rule}": dict.fromkeys(OUTCOMES, 0) for source in ("child", "truth") for rule in RULES}
    counts["child/pick point, largest clearance"] = dict.fromkeys(OUTCOMES, 0)
    asked, detection_ms, pick_ms, instances_seen, on_own_item = 0, [], [], 0, 0
    sizes_found, sizes_missed = [], []  # the largest true instance's pixels of the items asked for
    scored_picks = []  # (the best instance's score, where its pick point landed) per item found
    for k, scene in enumerate(scenes):
        clearances = true_clearances(scene)
        radii_px = [r / 1000.0 * scene.pixels_per_metre for r in CUP_RADII_MM]
        start = time.perf_counter()
        detection = detector.detect(scene.image)
        detection_ms.append(1000 * (time.perf_counter() - start))
        start = time.perf_counter()  # what the pick points cost: each instance's again, on its box
        for found in detection.instances:
            x, y, w, h = found.box
            pick_point(detection.instance_labels[y:y + h, x:x + w] == found.instance_id)
        pick_ms.append(1000 * (time.perf_counter() - start))
        for found in detection.instances:  # every instance the server reports, whatever is asked
            instances_seen += 1
            truth = int(scene.instance_labels[found.pick[1], found.pick[0]])
            on_own_item += scene.instance_items.get(truth) == found.label
        picked = []  # (item asked for, its pick point, on it)
        for item, largest in asked_items(scene, detector.min_pixels):
            asked += 1
            theirs = [i for i in detection.instances if i.label == item]  # target_labels=[item]
            (sizes_found if theirs else sizes_missed).append(int((scene.instance_labels == largest).sum()))
            best = max(theirs, key=lambda i: i.score, default=None)
            points = (rule_points(detection.instance_labels == best.instance_id, best.box, best.pick)
                      if best is not None else dict.fromkeys(RULES))
            for rule, point in points.items():
                results = outcome(scene, clearances, item, point, radii_px)
                for result in results:
                    counts[f"child/{rule}"][result] += 1
                if rule == "pick point" and point is not None:
                    picked.append((item, point, results[0] == "on the item"))
                    scored_picks.append((best.score, results[0]))
            roomiest = max(theirs, key=lambda i: i.pick_clearance, default=None)
            for result in outcome(scene, clearances, item, roomiest.pick if roomiest else None, radii_px):
                counts["child/pick point, largest clearance"][result] += 1
            true_mask = scene.instance_labels == largest
            box = mask_box(true_mask)
            x, y, _ = pick_point(true_mask[box[1]:box[1] + box[3], box[0]:box[0] + box[2]])
            for rule, point in rule_points(true_mask, box, (x + box[0], y + box[1])).items():
                for result in outcome(scene, clearances, item, point, radii_px):
                    counts[f"truth/{rule}"][result] += 1
        if k < pictures:
            save_picture(bench.RESULTS / f"pick_points_{name}_{k}.png", scene, detection, detector.labels, picked)
        print(f"  {name}: scene {k + 1}/{len(scenes)}, {len(detection.instances)} instances, "
              f"{detection_ms[-1]:.0f} ms", flush=True)
    return {"asked": asked, "counts": counts, "detection_ms_p50": float(np.median(detection_ms)),
            "pick_ms_p50": float(np.median(pick_ms)), "pick_ms_max": float(np.max(pick_ms)),
            # the share is steadier than either time: this shared machine's speed drifts between runs
            "pick_share_p50": float(np.median(np.array(pick_ms) / np.array(detection_ms))),
            "instances": instances_seen, "instances_on_own_item": on_own_item,
            "by_min_score": {f"{t:g}": {o: sum(1 for score, landed in scored_picks if score >= t and landed == o)
                                         for o in PICK_OUTCOMES[:3]} for t in MIN_SCORES},
            "median_pixels_found": float(np.median(sizes_found)) if sizes_found else float("nan"),
            "median_pixels_missed": float(np.median(sizes_missed)) if sizes_missed else float("nan"),
            "pixels_per_metre": [float(np.min([s.pixels_per_metre for s in scenes])),
                                 float(np.max([s.pixels_per_metre for s in scenes]))]}


def save_picture(path: Path, scene: InstanceScene, detection, labels: dict[int, str], picked: list) -> None:
    """The child's detection with every instance's pick point and clearance circle | the scene
    with each asked-for item's pick, green where it lies on that item, red where not."""
    left = overlay(scene.image, detection.class_labels, labels, [(i.class_id, i.box) for i in detection.instances],
                   [(*i.pick, i.pick_clearance) for i in detection.instances])
    right = scene.image.copy()
    for item, (x, y), right_item in picked:
        colour = (40, 220, 40) if right_item else (230, 30, 30)
        cv2.circle(right, (x, y), 5, colour, -1, cv2.LINE_AA)
        cv2.putText(right, item, (x + 7, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.hstack([left, right]), cv2.COLOR_RGB2BGR))


def child_of(name: str, items: list[str], scenes, args) -> Path:
    """The test set's child: the one kept from an earlier run, or trained now to --images."""
    folder = FOLDER / name
    kept = max(folder.glob("child_*.pt"), default=None)
    if kept is not None and not args.retrain:
        print(f"{name}: the child kept in {kept} (--retrain trains a new one)", flush=True)
        return kept
    print(f"{name}: teaching {len(items)} items (the tutor labels every single-item image) ...", flush=True)
    taught, _ = bench.teaching_set(TutorModel.load(), needed=set(items))
    labels = bench.class_table(items)
    print(f"{name}: the defaults to {args.images} images", flush=True)
    _, _, trainer = bench.run("child", bench.DEFAULT_LR, "3+4+5", [], taught, labels,
                              bench.training_bases(bench.TRAIN_SIZE), {name: scenes}, seed=args.seed,
                              keep_model=True, marks_images=[args.images])
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("child_*.pt"):
        old.unlink()
    return trainer.save(folder)


def child_arguments(parser: argparse.ArgumentParser, seed_help: str = "the training stream's seed") -> None:
    """The options that choose the test sets and their children (this bench's and pick_3d's)."""
    parser.add_argument("--images", type=int, default=10000, help="images each child trains on (a new child)")
    parser.add_argument("--cells", default="rendered_tote,novel_clutter", help="test sets, comma-separated")
    parser.add_argument("--retrain", action="store_true", help="train new children even where one is kept")
    parser.add_argument("--seed", type=int, default=0, help=seed_help)


def chosen_cells(parser: argparse.ArgumentParser, args) -> list[str]:
    """The test sets asked for; a usage error for others or for too few images."""
    cells = [c for c in args.cells.split(",") if c]
    if not cells or set(cells) - {"rendered_tote", "novel_clutter"}:
        parser.error(f"--cells takes rendered_tote and novel_clutter, got {args.cells!r}")
    if args.images < 100:
        parser.error("--images must be at least 100")
    torch.set_num_threads(2)
    cv2.setNumThreads(1)
    return cells


def served_detector(name: str, items: list[str], scenes, args) -> tuple[InstanceDetector, ChildModel, int]:
    """The test set's child (child_of) detecting as the server does: at its detection scale,
    split by connected components; with the child and the images it trained on."""
    path = child_of(name, items, scenes, args)
    model = ChildModel.load(path, detection_scale=bench.DETECTION_SCALES[name])
    detector = InstanceDetector(model.probabilities_at_input_size, None, model.labels, split="connected_components")
    detector.warm_up((640, 480))
    return detector, model, int(torch.load(path, map_location="cpu", weights_only=True)["images_seen"])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="pick_points", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    child_arguments(parser)
    args = parser.parse_args(argv)
    cells = chosen_cells(parser, args)
    rendered, novel = bench.item_lists()
    sets = {"rendered_tote": (sorted(rendered), load_rendered_clutter(bench.DATA / "rendered_dev" / "clutter")),
            "novel_clutter": (sorted(novel), make_scenes(bench.DATA, count=30))}
    result = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": cpu_model_name(), "cells": {}}
    for name in cells:
        items, scenes = sets[name]
        detector, model, images_seen = served_detector(name, items, scenes, args)
        result["cells"][name] = {**score_cell(name, detector, scenes), "images_seen": images_seen,
                                 "input": list(model.input_size)}
    bench.save_results("pick_points", result, report_lines(result))
    return 0


def percent(count: int, total: int) -> str:
    return f"{100.0 * count / total:.1f}" if total else "-"


def report_lines(result: dict) -> list[str]:
    lines = [f"# Pick points on the test scenes ({result['date']}, {result['machine']})", "",
             "Each test set's child (the defaults, its items taught through the tutor) detects as the detection "
             "server does (its detection scale, split by connected components). Every item present in a scene "
             "(its largest true instance at least 80 pixels) is asked for, and the highest-scored instance of it "
             "is picked at one point by each rule. Shares of the items asked for, in percent: on a true "
             "instance of that item, and with room there for a suction cup of that radius (the point's distance "
             "to the nearest pixel not of that true instance, against the cup's radius in the scene's pixels "
             "per metre); on another item; on the tote; no instance found. \"Truth\" rows: the same rules on "
             "the item's largest true instance (a perfect mask).", ""]
    header = "| test set | masks | rule | " + " | ".join(OUTCOMES) + " |"
    lines += [header, "|" + "---|" * (3 + len(OUTCOMES))]
    for name, cell in result["cells"].items():
        for key, counts in cell["counts"].items():
            source, rule = key.split("/")
            lines.append(f"| {name} | {'the child' if source == 'child' else 'truth'} | {rule} | "
                         + " | ".join(percent(counts[o], cell["asked"]) for o in OUTCOMES) + " |")
    lines += ["", "The request's `min_score` against wrong picks: the pick point of the best instance, where its score "
              "reaches the threshold (else nothing is found), in percent of the items asked for.", "",
              "| test set | min_score | on the item | on another item | on the tote | nothing found | of the picks "
              "made, on the item |", "|---|---|---|---|---|---|---|"]
    for name, cell in result["cells"].items():
        for threshold, landed in cell["by_min_score"].items():
            made = sum(landed.values())
            lines.append(f"| {name} | {threshold} | {percent(landed['on the item'], cell['asked'])} | "
                         f"{percent(landed['on another item'], cell['asked'])} | "
                         f"{percent(landed['on the tote'], cell['asked'])} | "
                         f"{percent(cell['asked'] - made, cell['asked'])} | {percent(landed['on the item'], made)} |")
    lines += ["", "| test set | child | input | items asked for | their largest instance's pixels, median: found / "
              "nothing found | scenes' pixels per metre | every reported instance's pick point on its own item | "
              "detection ms p50 | of it the pick points, ms p50 (max) | their share of a detection, median |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for name, cell in result["cells"].items():
        low, high = cell["pixels_per_metre"]
        lines.append(f"| {name} | {cell['images_seen']} images | {cell['input'][0]}x{cell['input'][1]} | "
                     f"{cell['asked']} | {cell['median_pixels_found']:.0f} / {cell['median_pixels_missed']:.0f} | "
                     f"{low:.0f}-{high:.0f} | "
                     f"{percent(cell['instances_on_own_item'], cell['instances'])} % of {cell['instances']} | "
                     f"{cell['detection_ms_p50']:.0f} | {cell['pick_ms_p50']:.1f} ({cell['pick_ms_max']:.1f}) | "
                     f"{100.0 * cell['pick_share_p50']:.1f} % |")
    return lines + [""]


if __name__ == "__main__":
    sys.exit(main())
