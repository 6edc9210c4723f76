"""Recordings of the acquisition platform: the documented folder layout and the shipped sample.

A recording is a folder laid out like this (the sample in quickseg_ros/data/sample_recording
is one, and a user's own recording follows the same layout)::

    recording.yaml            cameras, platform timing, items in the order they were shown
    calibration/<camera>.yaml camera calibration (ROS camera_calibration_parsers format), optional
    <camera>/<NN>_<label>/<step>.jpg
                              one folder per item turn, one image per platform step
    masks/<camera>/<NN>_<label>/<step>.png
                              exact item masks, optional, for evaluation only

A camera driver replaying ``<camera>/`` in natural sort order therefore shows the items one
after the other, ``steps_per_revolution`` frames each, in step with the other cameras.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import yaml

SAMPLE_RECORDING = Path(__file__).resolve().parent / "data" / "sample_recording"


class RecordingError(ValueError):
    pass


@dataclass(frozen=True)
class ItemTurn:
    label: str
    folder: str
    split: str  # "known" (the tutor may have seen it) or "novel"


@dataclass(frozen=True)
class Recording:
    root: Path
    cameras: list[str]
    steps_per_revolution: int
    revolution_s: float
    items: list[ItemTurn]

    def camera_folder(self, camera: str) -> Path:
        if camera not in self.cameras:
            raise RecordingError(f"recording '{self.root}' has no camera '{camera}'; it has {', '.join(self.cameras)}")
        return self.root / camera

    def calibration_file(self, camera: str) -> Optional[Path]:
        path = self.root / "calibration" / f"{camera}.yaml"
        return path if path.is_file() else None

    def images(self, camera: str, item: ItemTurn) -> list[Path]:
        return sorted((self.camera_folder(camera) / item.folder).glob("*.jpg"))

    def mask(self, camera: str, item: ItemTurn, image: Path) -> Optional[Path]:
        path = self.root / "masks" / camera / item.folder / f"{image.stem}.png"
        return path if path.is_file() else None

    @property
    def frames_per_camera(self) -> int:
        return sum(len(self.images(self.cameras[0], item)) for item in self.items)


def load_recording(root: str | Path = SAMPLE_RECORDING) -> Recording:
    root = Path(root).expanduser()
    index = root / "recording.yaml"
    if not index.is_file():
        raise RecordingError(f"'{root}' is not a recording: it has no recording.yaml")
    try:
        spec = yaml.safe_load(index.read_text()) or {}
        cameras = [str(c) for c in spec["cameras"]]
        items = [ItemTurn(str(i["label"]), str(i["folder"]), str(i.get("split", "novel"))) for i in spec["items"]]
        recording = Recording(root, cameras, int(spec.get("steps_per_revolution", 12)),
                              float(spec.get("revolution_s", 10.0)), items)
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as error:
        raise RecordingError(f"'{index}' is malformed: {error!r}") from None
    for camera in cameras:
        if not (root / camera).is_dir():
            raise RecordingError(f"recording '{root}' lists camera '{camera}' but has no folder for it")
    return recording
