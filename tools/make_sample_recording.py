#!/usr/bin/env python3
"""Build the sample recording shipped in quickseg_ros/data/sample_recording.

Source: ../shared/data/rendered_dev/teach (3D-rendered turntable views of 8 real ARC 2017
items, 5 cameras x 12 platform steps, BSD-3-Clause, JSK Lab). Images are copied byte for
byte into the documented recording layout (see quickseg_ros/recording.py); ground-truth
masks go under masks/ for evaluation only (drivers never publish them).

    python tools/make_sample_recording.py [--source DIR] [--out DIR]
"""
import argparse
import json
import shutil
from pathlib import Path

import yaml

from quickseg_ros.calibration import Calibration, calibration_yaml

ROOT = Path(__file__).resolve().parents[1]


def ideal_calibration(intrinsics: dict) -> Calibration:
    """The renderer's ideal pinhole (no distortion) as a calibration."""
    fx, fy, cx, cy = (intrinsics[k] for k in ("fx", "fy", "cx", "cy"))
    return Calibration(intrinsics["width"], intrinsics["height"], "plumb_bob", [0.0] * 5,
                       [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                       [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", type=Path, default=ROOT.parent / "shared/data/rendered_dev")
    parser.add_argument("--out", type=Path, default=ROOT / "quickseg_ros/data/sample_recording")
    args = parser.parse_args()

    split = json.loads((args.source.parent / "arc2017/split.json").read_text())
    items = sorted(p.name for p in (args.source / "teach").iterdir() if p.is_dir())
    if args.out.exists():
        shutil.rmtree(args.out)
    cameras = [f"cam{k}" for k in range(5)]
    entries = []
    intrinsics = None
    for index, item in enumerate(items):
        folder = f"{index:02d}_{item}"
        meta = json.loads((args.source / "teach" / item / "meta.json").read_text())
        intrinsics = intrinsics or meta["intrinsics"]
        for camera in cameras:
            src = args.source / "teach" / item / camera
            (args.out / camera / folder).mkdir(parents=True)
            (args.out / "masks" / camera / folder).mkdir(parents=True)
            for image in sorted(src.glob("[0-9][0-9].jpg")):
                shutil.copyfile(image, args.out / camera / folder / image.name)
                shutil.copyfile(src / f"{image.stem}_mask.png", args.out / "masks" / camera / folder / f"{image.stem}.png")
        split_name = "known" if item in split["known"] else "novel" if item in split["novel"] else "other"
        entries.append({"label": item, "folder": folder, "split": split_name})

    (args.out / "calibration").mkdir()
    for camera in cameras:
        (args.out / "calibration" / f"{camera}.yaml").write_text(calibration_yaml(ideal_calibration(intrinsics),
                                                                                  camera))
    recording = {
        "name": "quickseg sample turntable recording",
        "description": "5 cameras around a rotating platform, one item at a time, 12 platform steps per revolution",
        "cameras": cameras,
        "steps_per_revolution": 12,
        "revolution_s": 10.0,
        "image_size": [intrinsics["width"], intrinsics["height"]],
        "items": entries,
        "source": "rendered from JSK Lab's textured scans of real ARC 2017 items (start-jsk/jsk_apc, BSD-3-Clause)",
    }
    with open(args.out / "recording.yaml", "w") as f:
        yaml.safe_dump(recording, f, sort_keys=False)
    shutil.copyfile(args.source.parent / "arc2017/LICENSE-jsk_apc.txt", args.out / "LICENSE-jsk_apc.txt")
    (args.out / "ATTRIBUTION.md").write_text(
        "# Attribution\n\nThe images and masks in this folder are 3D renderings of JSK Lab's textured scans of\n"
        "real Amazon Robotics Challenge 2017 items, from the JSK APC repository\n"
        "(github.com/start-jsk/jsk_apc), BSD 3-Clause licence, copyright JSK Lab: see\n"
        "LICENSE-jsk_apc.txt. Keep this attribution wherever these images are copied.\n")
    print(f"wrote {len(items)} items x {len(cameras)} cameras to {args.out}")


if __name__ == "__main__":
    main()
