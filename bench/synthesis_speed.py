#!/usr/bin/env python3
"""Clutter synthesis speed per core, beside the paper's 135 / 220 / 290 ms for M = 3 / 4 / 5.

    python bench/synthesis_speed.py [--scenes 200]

The item bank is prefetched in RAM (as in the paper): the 8 rendered items' turntable views
cut out along their masks; bases are the tote, bin and box photos. One process, OpenCV on
one thread: the figure is per core. Writes bench/results/synthesis_speed.md.
"""
from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quickseg_ros.clutter import ClutterConfig, ItemBank, ItemView, synthesise  # noqa: E402
from quickseg_ros.tutor_data import load_views, read_rgb  # noqa: E402

PAPER_MS = {3: 135, 4: 220, 5: 290}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "synthesis_speed.md")
    options = parser.parse_args()
    cv2.setNumThreads(1)

    items = sorted(p.name for p in (options.data / "rendered_dev" / "teach").iterdir())
    bank = ItemBank()
    for class_id, view in ((items.index(v.label) + 1, v) for v in load_views(options.data, items)):
        if (item := ItemView.from_annotation(class_id, view.image, view.mask)) is not None:
            bank.add(item)
    bases = [read_rgb(options.data / "arc2017" / "backgrounds" / f"{name}.jpg") for name in ("tote", "bin", "box")]
    rng = np.random.default_rng(0)
    rows = []
    default_fill = ClutterConfig().cell_fill
    # 640x480 as the paper; 320x240 is what the clutter generator makes for the trainer by default
    cases = [((640, 480), f, g) for f in sorted({1.0, default_fill}) for g in (3, 4, 5)] + \
        [((320, 240), default_fill, g) for g in (3, 4, 5)]
    for size, fill, grid in cases:
        config = ClutterConfig(grid_sizes=(grid,), size=size, cell_fill=fill)
        sized_bases = [cv2.resize(b, size, interpolation=cv2.INTER_AREA) for b in bases]
        for _ in range(5):
            synthesise(bank, sized_bases, rng, config)  # warm-up
        removed, start = 0, time.perf_counter()
        for _ in range(options.scenes):
            removed += synthesise(bank, sized_bases, rng, config).removed
        ms = 1000 * (time.perf_counter() - start) / options.scenes
        rows.append((size, fill, grid, ms, PAPER_MS[grid], PAPER_MS[grid] / ms, removed / options.scenes))
        print(f"{size[0]}x{size[1]}, fill {fill:g}, M={grid}: {ms:.2f} ms per scene, {PAPER_MS[grid] / ms:.0f}x the "
              f"paper's {PAPER_MS[grid]} ms (at 640x480), {removed / options.scenes:.1f} objects dropped per scene",
              flush=True)

    lines = ["# Clutter synthesis speed, one core", "",
             f"Machine: {platform.processor() or platform.machine()}, OpenCV {cv2.__version__} on one thread, "
             f"{options.scenes} scenes per row, item bank of {len(bank)} views of {len(items)} items in "
             "RAM, tote/bin/box bases. Produced by `python bench/synthesis_speed.py`.", "",
             "| scene size | item size (cell sizes) | grid M | ms per scene (this machine, 1 core) | paper, ms (640x480) | "
             "speed-up | objects dropped per scene |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {z[0]}x{z[1]} | {f:g}{' (default)' if f == default_fill else ''} | {g} | {ms:.2f} | {p} | "
              f"{s:.0f}x{'' if z == (640, 480) else ' (not comparable: smaller scenes)'} | {d:.1f} |"
              for z, f, g, ms, p, s, d in rows]
    best = max(s for z, f, g, ms, p, s, d in rows if z == (640, 480) and f == default_fill)
    worst = min(s for z, f, g, ms, p, s, d in rows if z == (640, 480) and f == default_fill)
    lines += ["", "Item size: an item's longer side before jitter, in cell sizes; at the default items overlap "
              "as in a tote and the visibility rule drops some. Each item is warped once (RGB + alpha, "
              "rotation + scale) into its rotated bounding box, channels are split and the mask thresholded "
              "by OpenCV, labels are painted in uint8 and looked up with cv2.LUT; the warp is most of what "
              f"is left. At 640x480 and the default item size: {worst:.0f}-{best:.0f}x the paper's speed per core "
              f"(target 50x: {'reached' if worst >= 50 else 'not reached'}).", ""]
    options.out.parent.mkdir(parents=True, exist_ok=True)
    options.out.write_text("\n".join(lines))
    print(f"wrote {options.out}")


if __name__ == "__main__":
    main()
