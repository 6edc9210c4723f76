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
