#!/usr/bin/env python3
"""bf16 against fp32 on this machine's CPU, for the child's training step, the child's and the
tutor's inference: what ``QUICKSEG_BF16=auto`` (the default) should pick here.

    python bench/precision.py [--rounds 3]

A CPU with AVX512-BF16 or AMX computes bf16 in hardware and runs these networks faster in it;
one without (AVX2 only) has oneDNN emulate it, far slower than fp32. Both precisions are timed
in alternating rounds (this shared machine's speed drifts within minutes; neighbours compare),
the median round reported. Writes bench/results/precision.md.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quickseg_ros.child import SHIPPED_START, ChildConfig, ChildModel, ChildTrainer  # noqa: E402
from quickseg_ros.networks import BF16_ENV, cpu_flags, cpu_has_bf16, cpu_model_name, use_bf16  # noqa: E402
from quickseg_ros.tutor import TutorModel  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "precision.md"
PRECISIONS = {"fp32": "0", "bf16": "1"}


def timed(run, repeats: int) -> float:
    """Milliseconds per call, after one call that prepares the shapes."""
    run()
    start = time.perf_counter()
    for _ in range(repeats):
        run()
    return 1000 * (time.perf_counter() - start) / repeats


def cases(tmp: Path) -> dict:
    """name -> precision -> a callable timing one unit of work (ms), built in that precision."""
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (4, 240, 320, 3), np.uint8)
    labels = rng.integers(0, 9, (4, 240, 320)).astype(np.int64)
    frames = [rng.integers(0, 255, (480, 640, 3), np.uint8) for _ in range(5)]
    built = {}
    for precision, flag in PRECISIONS.items():
        os.environ[BF16_ENV] = flag
        trainer = ChildTrainer(ChildConfig(), {k: f"item{k}" for k in range(1, 9)}, start_checkpoint=SHIPPED_START)
        path = trainer.save(tmp / precision)
        child_train = ChildModel.load(path)
        child_tote = ChildModel.load(path, detection_scale=1.75)
        tutor = TutorModel.load()
        built[precision] = {
            "child training step (batch 4, 320x240), ms per image":
                lambda t=trainer: timed(lambda: t.train_step(images, labels), 2) / 4,
            "child inference at 320x240 (novel piles' scale 1), ms":
                lambda c=child_train: timed(lambda: c.probabilities_at_input_size(frames[0]), 5),
            "child inference at 560x416 (the tote's scale 1.75), ms":
                lambda c=child_tote: timed(lambda: c.probabilities_at_input_size(frames[0]), 5),
            "tutor, both passes on 5 camera frames (640x480), ms per frame":
                lambda m=tutor: timed(lambda: m.annotate(frames), 2) / 5,
        }
    return built


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(2)
    chosen = use_bf16()  # before this run sets the variable: what auto (or the caller's setting) picks
    earlier = os.environ.get(BF16_ENV)
    with tempfile.TemporaryDirectory() as tmp:
        built = cases(Path(tmp))
        times: dict[str, dict[str, list[float]]] = {}
        for round_index in range(args.rounds):
            order = list(PRECISIONS) if round_index % 2 == 0 else list(reversed(PRECISIONS))
            for name in built["fp32"]:
                for precision in order:
                    os.environ[BF16_ENV] = PRECISIONS[precision]
                    times.setdefault(name, {}).setdefault(precision, []).append(built[precision][name]())
                print(f"round {round_index + 1}: {name}: " + ", ".join(
                    f"{p} {times[name][p][-1]:.0f}" for p in PRECISIONS), flush=True)
    if earlier is None:
        os.environ.pop(BF16_ENV, None)
    else:
        os.environ[BF16_ENV] = earlier
    flags = sorted(cpu_flags() & {"avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"})
    cpu = f"{cpu_model_name()} ({platform.machine()})"
    lines = ["# bf16 or fp32 on this CPU", "",
             f"Measured by `bench/precision.py` on {cpu}, {torch.get_num_threads()} torch threads, torch "
             f"{torch.__version__}, {time.strftime('%Y-%m-%d %H:%M')}. CPU flags: {', '.join(flags) or 'none of note'}; "
             f"bf16 in hardware: **{'yes' if cpu_has_bf16() else 'no'}**, so `QUICKSEG_BF16=auto` (the default of "
             f"every node, and the trainer's `precision: auto`) runs **{'bf16' if chosen else 'fp32'}** here.", "",
             f"Median of {args.rounds} alternating rounds. The child: the default (backbone {ChildConfig.backbone}, "
             f"a head of {ChildConfig.head_channels} channels) from its shipped start, 8 classes; inference folded, "
             "its weights in the precision; the tutor: the shipped one, its two passes (GrabCut refinement not "
             "included).", "",
             "| work | fp32 | bf16 | bf16 / fp32 |", "|---|---|---|---|"]
    for name, by_precision in times.items():
        fp32, bf16 = (float(np.median(by_precision[p])) for p in PRECISIONS)
        lines.append(f"| {name} | {fp32:.0f} | {bf16:.0f} | {bf16 / fp32:.2f}x |")
    lines += ["", "A ratio above 1 means bf16 is slower. Without bf16 in hardware oneDNN emulates it; with AVX512-BF16 "
              "or AMX it computes it natively (on this project's earlier Intel machine, with AMX, bf16 + channels_last "
              "took ResNet-50 + head inference at 640x480 from 330 to 127 ms and the ResNet-18 child's training from "
              "6.2 to 9.8 images/s).", ""]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text("\n".join(lines))
    print("\n".join(lines))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
