"""Camera calibration files in the ROS camera_calibration_parsers YAML format, without ROS."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import yaml


class CalibrationError(ValueError):
    pass


@dataclass
class Calibration:
    width: int
    height: int
    distortion_model: str = "plumb_bob"
    d: list[float] = field(default_factory=list)
    k: list[float] = field(default_factory=lambda: [0.0] * 9)  # zeros = uncalibrated
    r: list[float] = field(default_factory=lambda: [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
    p: list[float] = field(default_factory=lambda: [0.0] * 12)


def _matrix(spec: dict, key: str, size: int) -> list[float]:
    try:
        data = [float(x) for x in spec[key]["data"]]
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"calibration lacks a numeric '{key}.data'") from None
    if size and len(data) != size:
        raise CalibrationError(f"calibration '{key}' has {len(data)} values, expected {size}")
    return data


def load_calibration(path: str | Path) -> Calibration:
    path = Path(path).expanduser()
    try:
        spec = yaml.safe_load(path.read_text())
    except OSError as error:
        raise CalibrationError(f"cannot read calibration '{path}': {error.strerror}") from None
    except UnicodeDecodeError:  # an image or other binary file given by mistake
        raise CalibrationError(f"calibration '{path}' is not a text (YAML) file") from None
    except yaml.YAMLError as error:
        raise CalibrationError(f"calibration '{path}' is not valid YAML: {error}") from None
    if not isinstance(spec, dict):
        raise CalibrationError(f"calibration '{path}' is not a mapping")
    try:
        width, height = int(spec["image_width"]), int(spec["image_height"])
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"calibration '{path}' lacks image_width/image_height") from None
    return Calibration(
        width, height, str(spec.get("distortion_model", "plumb_bob")),
        _matrix(spec, "distortion_coefficients", 0), _matrix(spec, "camera_matrix", 9),
        _matrix(spec, "rectification_matrix", 9), _matrix(spec, "projection_matrix", 12))


def calibration_of(camera_info) -> Calibration:
    """The Calibration a sensor_msgs/CameraInfo holds (rclpy's or a rosbags message alike)."""
    return Calibration(int(camera_info.width), int(camera_info.height), str(camera_info.distortion_model),
                       [float(v) for v in camera_info.d], [float(v) for v in camera_info.k],
                       [float(v) for v in camera_info.r], [float(v) for v in camera_info.p])


def calibration_yaml(calibration: Calibration, camera_name: str) -> str:
    """camera_calibration_parsers' YAML of a calibration, as load_calibration (and ROS) reads it."""
    def matrix(rows: int, cols: int, data: list[float]) -> dict:
        return {"rows": rows, "cols": cols, "data": [float(v) for v in data]}

    return yaml.safe_dump({
        "image_width": calibration.width, "image_height": calibration.height, "camera_name": camera_name,
        "camera_matrix": matrix(3, 3, calibration.k), "distortion_model": calibration.distortion_model,
        "distortion_coefficients": matrix(1, len(calibration.d), calibration.d),
        "rectification_matrix": matrix(3, 3, calibration.r), "projection_matrix": matrix(3, 4, calibration.p)},
        sort_keys=False)
