"""Camera calibration files and interface type names: bad input gets a clear error."""
import pytest

from quickseg_ros.calibration import CalibrationError, load_calibration
from quickseg_ros.recording import SAMPLE_RECORDING
from quickseg_ros.ros_helpers import import_message_type


def test_sample_calibration_loads():
    calibration = load_calibration(SAMPLE_RECORDING / "calibration" / "cam0.yaml")
    assert (calibration.width, calibration.height) == (640, 480)
    assert calibration.k[0] == 570.0 and len(calibration.p) == 12


@pytest.mark.parametrize("text, message", [
    ("image_width: [\n", "is not valid YAML"),
    ("- a list\n", "is not a mapping"),
    ("image_height: 480\n", "lacks image_width/image_height"),
    ("image_width: 640\nimage_height: 480\ndistortion_coefficients: {data: [0]}\ncamera_matrix: {data: [1, 2]}\n",
     "'camera_matrix' has 2 values, expected 9"),
    ("image_width: 640\nimage_height: 480\n", "lacks a numeric 'distortion_coefficients.data'"),
])
def test_bad_calibration_files_are_refused(tmp_path, text, message):
    path = tmp_path / "cam.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=message):
        load_calibration(path)
    with pytest.raises(CalibrationError, match="cannot read calibration"):
        load_calibration(tmp_path / "missing.yaml")


def test_a_binary_file_given_as_a_calibration_is_refused(tmp_path):
    path = tmp_path / "cam.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe")  # an image given by mistake
    with pytest.raises(CalibrationError, match="is not a text"):
        load_calibration(path)


def test_interface_type_names_are_checked():
    assert import_message_type("sensor_msgs/msg/Image").__name__ == "Image"
    with pytest.raises(ValueError, match="is not a ROS interface type name"):
        import_message_type("os/system")
    with pytest.raises(ValueError, match="is not installed"):
        import_message_type("nonexistent_msgs/msg/Thing")
