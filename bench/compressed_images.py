"""Benchmark: what recording the cameras compressed (``bag_record --compress``) saves and costs.

On two sets of 640x480 frames, the sample recording's rendered turntable views (what
``make demo`` replays) and the ARC 2017 item photos shrunk to 640x480 (a real camera's noise
and print), it measures the bytes per frame against the raw rgb8 frame, and the one-core time
to encode a frame (the recorder) and to decode it (the camera driver's bag replay), for JPEG
at a few qualities and PNG; the cell's cameras give 6 frames/s (5 cameras x 12 views per 10 s
revolution). Then, whether a compressed recording changes what the cell learns from: the
shipped tutor's labels (mask and box mIoU, as the annotator fuses them) on the rendered
turntable views of the novel items as given and after a JPEG / PNG round trip. Writes
bench/results/compressed_images.md.

    .venv/bin/python bench/compressed_images.py [--frames 40] [--rounds 5] [--no-tutor]
"""
from __future__ import annotations

import argparse
import datetime
import time
from pathlib import Path

import cv2
import numpy as np

from quickseg_ros.compressed_images import decode_compressed_image, encode_compressed_image
from quickseg_ros.networks import cpu_model_name
from quickseg_ros.recording import SAMPLE_RECORDING

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
RESULTS = Path(__file__).resolve().parent / "results" / "compressed_images.md"
SETTINGS = (("jpeg", 95), ("jpeg", 90), ("jpeg", 80), ("png", 0))
CAMERA_RATE = 6.0  # frames/s the cell's five cameras give together


def frame_sets(count: int, data_root: Path) -> dict[str, list[np.ndarray]]:
    rendered = sorted(SAMPLE_RECORDING.glob("cam*/*/*.jpg"))
    photos = sorted(data_root.glob("arc2017/items/*/*.jpg"))
    sets = {"sample recording (rendered)": [cv2.imread(str(p))[:, :, ::-1].copy()
                                            for p in rendered[::max(1, len(rendered) // count)][:count]]}
    if photos:
        sets["ARC 2017 photos at 640x480"] = [
            cv2.resize(cv2.imread(str(p)), (640, 480), interpolation=cv2.INTER_AREA)[:, :, ::-1].copy()
            for p in photos[:count]]
    return sets


def measure(frames: list[np.ndarray], compression: str, quality: int, rounds: int) -> dict:
    sizes, encode_s, decode_s = [], [], []
    for round_ in range(rounds):
        for frame in frames:
            started = time.perf_counter()
            format, data = encode_compressed_image(frame, "rgb8", compression, quality or 95)
            encode_s.append(time.perf_counter() - started)
            started = time.perf_counter()
            decoded, _ = decode_compressed_image(format, data)
            decode_s.append(time.perf_counter() - started)
            if round_ == 0:
                sizes.append(len(data))
                error = np.abs(decoded[:, :, ::-1].astype(np.int16) - frame).mean()
    return {"bytes": float(np.mean(sizes)), "ratio": frames[0].nbytes / float(np.mean(sizes)),
            "encode_ms": 1e3 * float(np.median(encode_s)), "decode_ms": 1e3 * float(np.median(decode_s)),
            "error": float(error)}


def tutor_rows(data_root: Path) -> list[str]:
    """The shipped tutor's mask / box mIoU on the novel rendered views, as given and re-encoded."""
    from dataclasses import replace

    from quickseg_ros.tutor import SHIPPED_TUTOR, TutorModel
    from quickseg_ros.tutor_eval import annotation_segmenter, rendered_test_set, score_masks

    test_set = rendered_test_set(data_root)
    segment = annotation_segmenter(TutorModel.load(SHIPPED_TUTOR))
    rows = []
    for compression, quality in ((None, 0),) + SETTINGS:
        started = time.perf_counter()
        images = test_set
        if compression:
            images = [replace(sample, image=np.ascontiguousarray(decode_compressed_image(
                *encode_compressed_image(sample.image, "rgb8", compression, quality or 95))[0][:, :, ::-1]))
                for sample in test_set]
        mask, box = score_masks(images, segment)
        label = ("as given (the dataset's own JPEGs)" if compression is None else
                 f"JPEG, quality {quality}" if compression == "jpeg" else "PNG (lossless)")
        rows.append(f"| {label} | {mask:.1f} | {box:.1f} |")
        print(rows[-1], f"({time.perf_counter() - started:.0f} s)", flush=True)
    return [f"The shipped tutor's labels on the {len(test_set)} rendered turntable views of the novel items "
            f"(scored against their exact masks, as `bench/tutor_table3.py` scores them), the views as given "
            f"and after a round trip through each format:", "",
            "| views | mask mIoU | box mIoU |", "|---|---|---|", *rows]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=40, help="frames per set")
    parser.add_argument("--rounds", type=int, default=5, help="times each frame is encoded and decoded")
    parser.add_argument("--no-tutor", action="store_true", help="sizes and times only, not the tutor's labels")
    parser.add_argument("--data", type=Path, default=DATA, help="the shared data folder")
    options = parser.parse_args()
    cv2.setNumThreads(1)  # per core, as the recorder and a driver each get about one
    lines = ["# Recording the cameras compressed: size and cost per 640x480 frame, one core", "",
             f"Machine: {cpu_model_name()}, {datetime.date.today()}, OpenCV "
             f"{cv2.__version__} on one thread, {options.frames} frames per set, each encoded and decoded "
             f"{options.rounds} times (the median time). The raw rgb8 frame is 921600 bytes. Produced by "
             f"`python bench/compressed_images.py`.", "",
             "| frames | stored as | bytes per frame | smaller than raw | encode ms (recorder) | decode ms (driver) "
             "| the recorder's share of a core at 6 frames/s | mean abs. error (0-255) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, frames in frame_sets(options.frames, options.data).items():
        for compression, quality in SETTINGS:
            row = measure(frames, compression, quality, options.rounds)
            label = f"JPEG, quality {quality}" if compression == "jpeg" else "PNG (lossless)"
            share = CAMERA_RATE * row["encode_ms"] / 1e3
            lines.append(f"| {name} | {label} | {row['bytes']:.0f} | {row['ratio']:.1f}x | {row['encode_ms']:.1f} | "
                         f"{row['decode_ms']:.1f} | {100 * share:.1f} % | {row['error']:.2f} |")
            print(lines[-1], flush=True)
    lines += ["", "The mean absolute error is the decoded frame's against the raw one, per channel. The camera "
              "driver decodes a replayed frame in the decode time, well inside the time between a camera's frames "
              "(833 ms at 12 views per 10 s revolution)."]
    if not options.no_tutor and (options.data / "rendered_dev").is_dir():
        lines += [""] + tutor_rows(options.data)
    RESULTS.write_text("\n".join(lines) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
