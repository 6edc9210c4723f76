#!/usr/bin/env python3
"""Clutter synthesis speed per core, beside the paper's 135 / 220 / 290 ms for M = 3 / 4 / 5.

    python bench/synthesis_speed.py [--scenes 600] [--rounds 15]

The item bank is prefetched in RAM (as in the paper): the 8 rendered items' turntable views
cut out along their masks; bases are the tote, bin and box photos. One process, OpenCV on
one thread: the figure is per core. Writes bench/results/synthesis_speed.md.
"""
from __future__ import annotations

import argparse
import importlib.util
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quickseg_ros.clutter import ClutterConfig, ItemBank, ItemView, synthesise  # noqa: E402
from quickseg_ros.networks import cpu_model_name  # noqa: E402
from quickseg_ros.tutor_data import load_views, read_rgb  # noqa: E402

PAPER_MS = {3: 135, 4: 220, 5: 290}
# Earlier synthesis code, measured in the same rounds for ratios that the machine's drifts (up to
# a third between runs of this benchmark) do not move: b9407d5, before the item patch was cut to
# the item's turned outline and the base enlarged in one warp (2026-12-17); 2cf4cfa, before views
# were stored turned to their smallest box (2026-12-24).
BASELINE_COMMITS = "b9407d5,2cf4cfa"


def load_baseline(commit: str):
    """quickseg_ros/clutter.py as of ``commit`` (from git), as a module; None, with a note, if
    git or the commit is not at hand."""
    try:
        source = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:quickseg_ros/clutter.py"],
                                check=True, capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        print(f"no baseline: cannot read commit {commit} of quickseg_ros/clutter.py ({error})")
        return None
    path = Path(tempfile.mkdtemp()) / f"clutter_{commit}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(f"quickseg_ros.clutter_{commit}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def make_bank(views, items: list[str], scale: float, module=None) -> ItemBank:
    """The views cut out along their masks, at ``scale`` (the clutter generator brings the
    cameras' 640x480 crops to the scene's resolution), by ``module``'s ItemView (a baseline's
    own: how a view is stored is part of what is measured), else today's."""
    bank = ItemBank() if module is None else module.ItemBank()
    item_view = ItemView if module is None else module.ItemView
    for view in views:
        resized = {} if scale == 1.0 else {"scale": scale}  # b9407d5's from_annotation had no scale
        item = item_view.from_annotation(items.index(view.label) + 1, view.image, view.mask, **resized)
        if item is not None:
            bank.add(item)
    return bank


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--scenes", type=int, default=600)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--baseline", default=BASELINE_COMMITS,
                        help="commits (comma-separated) whose synthesis is measured beside today's ('' for none)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "synthesis_speed.md")
    options = parser.parse_args()
    cv2.setNumThreads(1)

    items = sorted(p.name for p in (options.data / "rendered_dev" / "teach").iterdir())
    views = load_views(options.data, items)
    banks = {1.0: make_bank(views, items, 1.0), 0.5: make_bank(views, items, 0.5)}
    bank = banks[1.0]
    bases = [read_rgb(options.data / "arc2017" / "backgrounds" / f"{name}.jpg") for name in ("tote", "bin", "box")]
    rng = np.random.default_rng(0)
    rows = []
    settings = {  # name -> ClutterConfig fields besides grid and size
        "paper grid: items one cell large, every cell filled, hard edges": dict(
            size_from="cell", cell_fill=1.0, max_empty_cell_fraction=0.0, item_colour_jitter=0.0,
            edge_blend_fraction=0.0),
        "items 1.5 cells (overlapping), every cell filled, hard edges": dict(
            size_from="cell", cell_fill=1.5, max_empty_cell_fraction=0.0, item_colour_jitter=0.0,
            edge_blend_fraction=0.0),
        "defaults but half the edges blended (edge_blend_fraction 0.5, tried, not kept)": dict(
            edge_blend_fraction=0.5),
        "default: items at their camera size, up to half the cells empty, item colour jitter": {},
    }
    default = list(settings)[-1]
    # 640x480 as the paper; 320x240 is what the clutter generator makes for the trainer by default
    cases = [((640, 480), name, g) for name in settings for g in (3, 4, 5)]
    cases += [((320, 240), name, g) for name in list(settings)[-2:] for g in (3, 4, 5)]
    baselines = {}  # row name -> (commit, module, its own bank of the views)
    for commit in filter(None, options.baseline.split(",")):
        module = load_baseline(commit)
        if module is not None:
            name = f"default, the code of {commit} (baseline)"
            settings[name] = {}
            baselines[name] = (commit, module, make_bank(views, items, 1.0, module))
            cases += [((640, 480), name, g) for g in (3, 4, 5)]
    # Rounds: every case runs a share of its scenes in each round, so that a slow spell of this
    # shared machine slows every case alike; each case's figure is its median round.
    prepared = []
    for size, name, grid in cases:
        module = baselines[name][1] if name in baselines else None
        module_synthesise, module_config = ((module.synthesise, module.ClutterConfig) if module is not None
                                            else (synthesise, ClutterConfig))
        config = module_config(grid_sizes=(grid,), size=size, **settings[name])
        sized_bases = [cv2.resize(b, size, interpolation=cv2.INTER_AREA) for b in bases]
        sized_bank = baselines[name][2] if name in baselines else banks[size[0] / 640]
        for _ in range(5):
            module_synthesise(sized_bank, sized_bases, rng, config)  # warm-up
        prepared.append((module_synthesise, config, sized_bases, sized_bank))
    per_round = max(1, options.scenes // options.rounds)
    round_ms = [[] for _ in cases]
    pasted, removed = [0] * len(cases), [0] * len(cases)
    for _ in range(options.rounds):
        for k, (module_synthesise, config, sized_bases, sized_bank) in enumerate(prepared):
            start = time.perf_counter()
            for _ in range(per_round):
                scene = module_synthesise(sized_bank, sized_bases, rng, config)
                removed[k] += scene.removed
                pasted[k] += len(scene.objects) + scene.removed
            round_ms[k].append(1000 * (time.perf_counter() - start) / per_round)
    scenes = per_round * options.rounds
    for k, (size, name, grid) in enumerate(cases):
        ms = float(np.median(round_ms[k]))
        rows.append((size, name, grid, ms, PAPER_MS[grid], PAPER_MS[grid] / ms, pasted[k] / scenes, removed[k] / scenes,
                     min(round_ms[k]), max(round_ms[k])))
        print(f"{size[0]}x{size[1]}, {name}, M={grid}: {ms:.2f} ms per scene (rounds {min(round_ms[k]):.2f}-"
              f"{max(round_ms[k]):.2f}), {PAPER_MS[grid] / ms:.0f}x the paper's {PAPER_MS[grid]} ms (at 640x480), "
              f"{removed[k] / scenes:.1f} objects dropped per scene", flush=True)

    lines = ["# Clutter synthesis speed, one core", "",
             f"Machine: {cpu_model_name()} ({platform.machine()}), {time.strftime('%Y-%m-%d')}, "
             f"OpenCV {cv2.__version__} on one thread, "
             f"{scenes} scenes per row in {options.rounds} interleaved rounds (the figure is the median "
             f"round, the range beside it), item bank of {len(bank)} views of {len(items)} items in "
             "RAM, tote/bin/box bases. Produced by `python bench/synthesis_speed.py`.", "",
             "| scene size | items | grid M | ms per scene (this machine, 1 core) | rounds, ms | paper, ms (640x480) | "
             "speed-up | items pasted per scene | dropped per scene |",
             "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {z[0]}x{z[1]} | {n} | {g} | {ms:.2f} | {lo:.2f}-{hi:.2f} | {p} | "
              f"{s:.0f}x{'' if z == (640, 480) else ' (not comparable: smaller scenes)'} | {c:.1f} | {d:.1f} |"
              for z, n, g, ms, p, s, c, d, lo, hi in rows]
    at_default = [s for z, n, g, ms, p, s, c, d, lo, hi in rows if z == (640, 480) and n == default]
    fastest = [p / lo for z, n, g, ms, p, s, c, d, lo, hi in rows if z == (640, 480) and n == default]
    against_baseline = ""
    for name, (commit, _, _) in baselines.items():
        # per round, today's default against the baseline's: the two ran seconds apart
        ratios = []
        for grid in (3, 4, 5):
            today, before = cases.index(((640, 480), default, grid)), cases.index(((640, 480), name, grid))
            ratios.append(float(np.median(np.array(round_ms[before]) / np.array(round_ms[today]))))
        line = (f" Against the code of {commit}, in the same rounds (the median of the per-round ratios, 640x480, "
                "default settings): " + " / ".join(f"{r:.2f}x" for r in ratios) + " at M = 3 / 4 / 5.")
        print(line.strip())
        against_baseline += line
    lines += ["", "Each item is warped once (RGB + alpha, rotation + scale) into the box that its turned outline "
              "needs: the convex hull of its mask, kept as a support function per degree, gives the box in four "
              "look-ups (the box around the turned crop, used before, is half as large again and its corners "
              "hold no item; the warp's cost is in the pixels that sample the crop). For the same reason each "
              "view is stored turned, once, so that its smallest enclosing rectangle lies along the axes, when "
              "that shrinks its box to 85 % of the pixels or less (44 % of the rendered views: their boxes are "
              "58 % item, 72 % once turned); the paste turns it back. The mask is read off the alpha in one "
              "vectorised compare (each RGBA pixel as an int32: alpha >= 128 is a negative number), "
              "labels are painted in uint8 by a pixel-wise max "
              "(the upper object has the larger index) and looked up with "
              "cv2.LUT; colours are jittered by cv2.transform (a 3-channel cv2.LUT took a third of a scene's "
              "time before: 13.1 ms at M = 5 then). A varied base is cropped, flipped and enlarged in one "
              "cv2.warpAffine (half the time of cv2.resize here, and no separate flip). A scene's random draws "
              "are made in a few vectorised calls, "
              "the labels painted to judge visibility are reused when no object is dropped, a varied base is "
              "painted on rather than copied and a made-up one is made at 1/16 of the size. The warp is still "
              "half of a scene; a nearest-neighbour warp would halve it, but was not taken: it aliases the "
              "items' print. Blending an item's edge "
              "(cv2.blendLinear over its patch, with a blurred mask; an option, off by default) costs about as "
              "much as its warp: the rows with half the edges blended, measured in the same rounds, show it. "
              "Items keep the size the cameras saw them at by default "
              "(in a tote a small item stays small), so the cost per item no longer grows with the cell."
              + against_baseline + " This shared machine's speed drifts by up to a third from one run to the "
              "next; the fastest round is the nearest to an unshared core. "
              f"At 640x480 and the default settings: {min(at_default):.0f}-{max(at_default):.0f}x the paper's "
              f"speed per core by the median round ({min(fastest):.0f}-{max(fastest):.0f}x by the fastest; "
              f"target 50x: {'reached' if min(at_default) >= 50 else 'not reached'} by the median).", ""]
    options.out.parent.mkdir(parents=True, exist_ok=True)
    options.out.write_text("\n".join(lines))
    print(f"wrote {options.out}")


if __name__ == "__main__":
    main()
