#!/usr/bin/env python3
"""The paper's Table III on novel items: tutor label quality per augmentation, beside the
classic alternatives, and annotation speed. Writes bench/results/tutor.md.

    python bench/tutor_table3.py [--minutes-per-row 4] [--samples 1500] [--rows all|none|shipped]

Each ablation row trains a tutor from scratch on `known` items only for the same short
budget; the shipped tutor (full budget, all augmentations) is evaluated as its own row.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quickseg_ros.annotator import MASK_THRESHOLD, Annotator  # noqa: E402
from quickseg_ros.fusion import mask_box  # noqa: E402
from quickseg_ros.refinement import RefineConfig  # noqa: E402
from quickseg_ros.networks import cpu_has_bf16, cpu_model_name, use_bf16  # noqa: E402
from quickseg_ros.tutor import SHIPPED_TUTOR, TutorModel  # noqa: E402
from quickseg_ros.tutor_data import Augmentations, load_split  # noqa: E402
from quickseg_ros.tutor_eval import (annotation_segmenter, background_subtraction, composite_test_set,  # noqa: E402
                                     otsu_threshold, rendered_test_set, score_masks, MaskErrors)  # noqa: E402
from quickseg_ros.tutor_training import build_sampler, train  # noqa: E402


THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.5)  # the mask thresholds swept


def kept_budget(budget: str, run_date: str | None) -> str:
    """A row kept from the run before says when it was measured: the date it already names, or that
    run's (a row kept twice used to gain a second, wrong date)."""
    if "kept from " in budget:
        return budget
    return f"{budget}, kept from {run_date or 'the run before'}"


def annotation_speed(model: TutorModel, images, repeats: int = 6, refine: RefineConfig | None = None) -> float:
    """ms per 640x480 image for mask + box (+ refinement) + fusion + gate, five cameras' frames per batch."""
    annotator = Annotator(model, refine=refine)
    batch = list(images[:5])
    annotator.annotate(batch)  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        annotator.annotate(batch)
    return 1000 * (time.perf_counter() - start) / (repeats * len(batch))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--minutes-per-row", type=float, default=4.0)
    parser.add_argument("--samples", type=int, default=1500)
    parser.add_argument("--backbone", default="resnet18", help="of the ablation rows (the shipped tutor's)")
    parser.add_argument("--rows", choices=["all", "none", "shipped"], default="all",
                        help="'none': shipped tutor and baselines only; 'shipped': the baselines, the shipped "
                             "tutor's two main rows and the speed, every other row kept from the last run")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "tutor.md")
    options = parser.parse_args()
    torch.manual_seed(0)

    rendered = rendered_test_set(options.data)
    composites = composite_test_set(options.data)
    rows = []

    def evaluate(name, segment, budget, accepted=None, errors=(None, None)):
        r = score_masks(rendered, segment, errors[0])
        c = score_masks(composites, segment, errors[1])
        gate = f"{100 * np.mean(accepted):.0f}%" if accepted else "-"
        rows.append((name, budget, *r, *c, gate))
        print(f"{name:<28} rendered mask {r[0]:5.1f} box {r[1]:5.1f} | composites mask {c[0]:5.1f} box {c[1]:5.1f}",
              flush=True)

    evaluate("background subtraction", lambda s: (m := background_subtraction(s.image, s.empty), mask_box(m)),
             "-")
    evaluate("Otsu threshold", lambda s: (m := otsu_threshold(s.image), mask_box(m)), "-")
    earlier = options.out.with_suffix(".json")
    before = json.loads(earlier.read_text()) if earlier.exists() else {}
    if options.rows in ("none", "shipped"):  # the augmentation rows of the last full run stay
        rows += [tuple(r) for r in before.get("rows", []) if r[0].startswith("tutor, ")]
    if options.rows == "all":
        split = load_split(options.data)
        for name, augmentations in Augmentations.ablation_rows():
            sampler = build_sampler(options.data, split["known"], (320, 240), augmentations)
            network, stats = train(sampler, options.minutes_per_row, options.samples, backbone=options.backbone,
                                   log=lambda *_: None)
            model = TutorModel(network, (320, 240), {})
            accepted = []
            # the network's own masks: what the augmentations change, before any refinement
            evaluate(f"tutor, {name}", annotation_segmenter(model, accepted, refine=None, mask_threshold=0.5),
                     f"{options.backbone}, {options.minutes_per_row:g} min, {stats['images_seen']} images", accepted)
    speed_ms = unrefined_speed_ms = float("nan")
    shipped_errors = (None, None)
    known_rows, known_date = [], time.strftime("%Y-%m-%d")
    known_views = rendered_test_set(options.data, split="known")
    if SHIPPED_TUTOR.exists():
        shipped = TutorModel.load(SHIPPED_TUTOR)
        meta = shipped.metadata
        accepted, unrefined = [], []
        shipped_errors = (MaskErrors(), MaskErrors())
        evaluate(f"shipped tutor (all augmentations), mask refined by GrabCut (band {RefineConfig().band} px: "
                 "the annotator's default)", annotation_segmenter(shipped, accepted),
                 f"{shipped.network.backbone.name}, {meta.get('training_data', {}).get('minutes', '?')} min, "
                 f"{meta.get('images_seen', '?')} images",
                 accepted, shipped_errors)
        evaluate(f"shipped tutor, its mask as it is (no refinement; threshold {MASK_THRESHOLD:g})",
                 annotation_segmenter(shipped, unrefined, refine=None), "same", unrefined)
        if options.rows == "shipped":  # the sweeps as the last run left them
            measured = {r[0] for r in rows}
            rows += [(r[0], kept_budget(r[1], before.get("date")), *r[2:]) for r in before.get("rows", [])
                     if r[0].startswith("shipped tutor, ") and r[0] not in measured]
            known_rows = [tuple(r) for r in before.get("known_rows", [])]
            known_date = before.get("known_date", before.get("date", "the run before"))
        else:
            evaluate("shipped tutor, its mask as it is, threshold 0.5",
                     annotation_segmenter(shipped, [], refine=None, mask_threshold=0.5), "same")
            for threshold in THRESHOLDS:
                if threshold != MASK_THRESHOLD:
                    gated = []
                    evaluate(f"shipped tutor, refined, mask threshold {threshold:g}"
                             + (" (the default before 2026-12-17)" if threshold == 0.5 else ""),
                             annotation_segmenter(shipped, gated, mask_threshold=threshold), "same", gated)
            # the same sweep on the known items' rendered views, which the tutor learnt from
            for threshold in THRESHOLDS:
                known_rows.append((threshold, *score_masks(known_views, annotation_segmenter(
                    shipped, [], mask_threshold=threshold))))
                print(f"known items' views, threshold {threshold:g}: mask {known_rows[-1][1]:.1f} box "
                      f"{known_rows[-1][2]:.1f}", flush=True)
            for band in (10, 20):
                evaluate(f"shipped tutor, refinement band {band} px",
                         annotation_segmenter(shipped, [], refine=RefineConfig(band=band)), "same")
            for agreement in (0.3, 0.6):
                evaluate("shipped tutor, refinement not taken where its IoU with the tutor's mask is under "
                         f"{agreement:g}",
                         annotation_segmenter(shipped, [], refine=RefineConfig(min_agreement=agreement)), "same")
            for rule, (p_m, p_b) in (("box_b", (0.5, 1.0)), ("intersection", (1.0, 1.0))):
                evaluate(f"shipped tutor, fusion rule {rule}", annotation_segmenter(shipped, [], p_m, p_b), "same")
        speed_images = [s.image for s in rendered[::37]]
        speed_ms = annotation_speed(shipped, speed_images)
        unrefined_speed_ms = annotation_speed(shipped, speed_images, refine=None)

    options.out.parent.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Tutor label quality on novel items (the paper's Table III)", "",
        f"Machine: {cpu_model_name()} ({platform.machine()}, {'with' if cpu_has_bf16() else 'without'} bf16 in "
        f"hardware: the networks in {'bf16' if use_bf16() else 'fp32'}), {torch.get_num_threads()} torch threads, "
        f"torch {torch.__version__}. Produced by `python bench/tutor_table3.py`.", "",
        f"Test sets (novel items only, never used in training): **rendered** = {len(rendered)} rendered turntable "
        f"views of the 4 novel rendered items (exact masks); **composites** = {len(composites)} cut-outs of the other "
        "16 novel items' photos on empty platforms (exact masks). Mask mIoU: mean IoU of the mask thresholded at "
        f"{MASK_THRESHOLD:g} (0.5 in the augmentation rows: the networks' own masks), refined unless the row says "
        "otherwise, and fused with the box (what enters the training set; fusion rule box_m, p_m > p_b, unless the row "
        "says otherwise); box mIoU: mean IoU of the final box against the exact box; passed the gate: share of images the quality gate accepts (scores count "
        "every image, rejected ones too). Tutor rows are trained on `known` items only.", "",
        "| method | training budget | rendered mask mIoU | rendered box mIoU | composites mask mIoU | "
        "composites box mIoU | passed the gate |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [f"| {n} | {b} | {rm:.1f} | {rb:.1f} | {cm:.1f} | {cb:.1f} | {g} |" for n, b, rm, rb, cm, cb, g in rows]
    lines += ["", "Background subtraction compares each image with the empty platform: exact for the composites; "
              "for the rendered views it is made by inpainting a generous region around the item, which tells the "
              "baseline where the item is (it favours the baseline).", ""]
    if known_rows:
        lines += [f"The mask threshold (the tutor's probability above which a pixel is the item, before the "
                  f"refinement; the annotator's default {MASK_THRESHOLD:g}) on the {len(known_views)} rendered "
                  "views of the 4 *known* rendered items, which the tutor learnt from, refined as by default: "
                  "the tutor is surer of them, and there the sweep goes the other way"
                  + (f" ({known_date})" if options.rows == "shipped" else "") + ".", "",
                  "| mask threshold | known items' views, mask mIoU | box mIoU |", "|---|---|---|"]
        lines += [f"| {t:g} | {m:.1f} | {b:.1f} |" for t, m, b in known_rows]
        lines += [""]
    if shipped_errors[0] is not None:
        rendered_errors, composite_errors = shipped_errors
        elevations = json.loads((options.data / "rendered_dev" / "manifest.json").read_text())["teach"][
            "elevations_deg"]
        by_camera = rendered_errors.by("camera")
        lines += ["Where the shipped tutor's labels (the first tutor row) go wrong. Per turntable camera, "
                  "rendered views (mask mIoU over the 4 novel rendered items):", "",
                  "| camera | " + " | ".join(by_camera) + " |", "|---|" + "---|" * len(by_camera),
                  "| elevation (degrees) | " + " | ".join(f"{elevations[int(c[3:])]:g}" if c[3:].isdigit() and
                                                          int(c[3:]) < len(elevations) else "?"
                                                          for c in by_camera) + " |",
                  "| mask mIoU | " + " | ".join(f"{v:.1f}" for v in by_camera.values()) + " |", "",
                  "Per item: rendered " + ", ".join(f"{k} {v:.1f}" for k, v in rendered_errors.by("item").items())
                  + "; composites, the five worst " + ", ".join(
                      f"{k} {v:.1f}" for k, v in sorted(composite_errors.by("item").items(), key=lambda kv: kv[1])[:5])
                  + ".", "",
                  f"Of the wrong pixels, platform taken for the item (too much) rather than item missed: "
                  f"{100 * rendered_errors.too_much_share():.0f} % on the rendered views, "
                  f"{100 * composite_errors.too_much_share():.0f} % on the composites. On the rendered views "
                  "that was, by eye on 2026-12-17, mostly the item's shadow and the platform next to its base, worst from the low "
                  "cameras, and the duct tape's hole.", ""]
    if speed_ms == speed_ms:
        lines += [f"Annotation speed (mask + box + refinement + fusion + gate, batches of 5 camera frames, 640x480): "
                  f"**{speed_ms:.0f} ms per image = {1000 / speed_ms:.1f} images/s** against the 6 images/s the cell "
                  "needs (5 cameras x 12 views per 10 s revolution); without the refinement "
                  f"{unrefined_speed_ms:.0f} ms ({1000 / unrefined_speed_ms:.1f} images/s). The refinement runs "
                  "GrabCut on a crop around each frame's item, one frame per core.", ""]
    options.out.write_text("\n".join(lines))
    (options.out.with_suffix(".json")).write_text(json.dumps({"rows": rows, "annotation_ms": speed_ms,
                                                               "unrefined_annotation_ms": unrefined_speed_ms,
                                                               "known_rows": known_rows, "known_date": known_date,
                                                               "date": time.strftime("%Y-%m-%d")}, indent=1))
    print(f"wrote {options.out}")


if __name__ == "__main__":
    main()
