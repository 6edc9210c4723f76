"""Small real inputs for the graph tests: the sample recording's frames at 320x240 and test
images made of its items (cut out along their exact masks) on a shipped background."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from quickseg_ros.recording import SAMPLE_RECORDING, load_recording
from quickseg_ros.tutor_data import read_rgb

BACKGROUND = SAMPLE_RECORDING.parent / "backgrounds" / "tote.jpg"
SIZE = (320, 240)


def write_mini_recording(root: Path, labels: list[str], cameras=("cam0", "cam1"), steps=range(0, 12, 2)) -> dict:
    """<root>/<camera>/<NN>_<label>/<step>.jpg at 320x240, in the recording's layout: what a
    folder-source driver replays one frame per platform step. Returns label -> frame count."""
    recording = load_recording(SAMPLE_RECORDING)
    turns = {t.label: t for t in recording.items}
    for camera in cameras:
        for k, label in enumerate(labels):
            folder = root / camera / f"{k:02d}_{label}"
            folder.mkdir(parents=True, exist_ok=True)
            paths = recording.images(camera, turns[label])
            for step in steps:
                image = cv2.resize(cv2.imread(str(paths[step])), SIZE, interpolation=cv2.INTER_AREA)
                cv2.imwrite(str(folder / f"{step:02d}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return {label: len(list(steps)) for label in labels}


def item_cutout(label: str, camera: str = "cam1", step: int = 3):
    recording = load_recording(SAMPLE_RECORDING)
    turn = next(t for t in recording.items if t.label == label)
    path = recording.images(camera, turn)[step]
    image = read_rgb(path)
    mask = cv2.imread(str(recording.mask(camera, turn, path)), cv2.IMREAD_GRAYSCALE) > 127
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    return image[y0:y1, x0:x1], mask[y0:y1, x0:x1]


def scene_image(labels: list[str], size=SIZE):
    """Items side by side on the tote background; returns (RGB image, {label: true box})."""
    width, height = size
    canvas = cv2.resize(read_rgb(BACKGROUND), size, interpolation=cv2.INTER_AREA)
    boxes = {}
    for k, label in enumerate(labels):
        image, mask = item_cutout(label)
        scale = 0.4 * min(width / len(labels), height) / max(image.shape[:2])
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask.astype(np.uint8), image.shape[1::-1], interpolation=cv2.INTER_NEAREST) > 0
        h, w = mask.shape
        x = int((k + 0.5) * width / len(labels) - w / 2)
        y = int(height / 2 - h / 2)
        region = canvas[y:y + h, x:x + w]
        region[mask] = image[mask]
        ys, xs = np.nonzero(mask)
        boxes[label] = (x + int(xs.min()), y + int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))
    return canvas, boxes
