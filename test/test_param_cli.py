"""quickseg_param against a real detection server over the graph: a detection setting taken at
run time from a shell, values read back, and every refusal (a start-only parameter, a value
that does not fit, an unknown name, one bad value among several, no such node) leaving the
server as it was."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from rcl_interfaces.msg import ParameterType as T
from rclpy.parameter import Parameter

from conftest import wait_until
from quickseg_ros.child import ChildConfig, ChildTrainer
from quickseg_ros.nodes.detection_server import DetectionServer
from quickseg_ros.nodes.param import ValueMismatch, typed_value

BIN = Path(sys.executable).parent


def run(*words, timeout=90):
    return subprocess.run([str(BIN / "quickseg_param"), *map(str, words)], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("text, type_code, value", [
    ("1.6", T.PARAMETER_DOUBLE, 1.6), ("2", T.PARAMETER_DOUBLE, 2.0), ("true", T.PARAMETER_BOOL, True),
    ("False", T.PARAMETER_BOOL, False), ("12", T.PARAMETER_INTEGER, 12), ("[3, 4]", T.PARAMETER_INTEGER_ARRAY, [3, 4]),
    ("[0.5, 1]", T.PARAMETER_DOUBLE_ARRAY, [0.5, 1.0]), ("[cam0, cam1]", T.PARAMETER_STRING_ARRAY, ["cam0", "cam1"]),
    ("tutor_boxes", T.PARAMETER_STRING, "tutor_boxes"), ("12", T.PARAMETER_STRING, "12"),
    ("", T.PARAMETER_STRING, ""), ("a: b", T.PARAMETER_STRING, "a: b")])
def test_a_typed_value_takes_the_parameters_declared_type(text, type_code, value):
    taken = typed_value(text, type_code)
    assert taken == value and type(taken) is type(value)


@pytest.mark.parametrize("text, type_code, reason", [
    ("1.5", T.PARAMETER_INTEGER, "'1.5' is not an integer"), ("true", T.PARAMETER_DOUBLE, "'true' is not a number"),
    ("abc", T.PARAMETER_DOUBLE, "'abc' is not a number"), ("", T.PARAMETER_DOUBLE, "'' is not a number"),
    ("1", T.PARAMETER_BOOL, "'1' is not a boolean"), ("3", T.PARAMETER_INTEGER_ARRAY, "is not a list of integers"),
    ("[3, x]", T.PARAMETER_INTEGER_ARRAY, "is not a list of integers"),
    ("[1", T.PARAMETER_DOUBLE, "is not a number"), ("00", T.PARAMETER_BYTE_ARRAY, "does not set parameters")])
def test_a_value_that_does_not_fit_its_type_is_refused_with_what_the_parameter_takes(text, type_code, reason):
    with pytest.raises(ValueMismatch, match=reason.replace("[", r"\[")):
        typed_value(text, type_code)


def test_a_running_server_is_tuned_from_a_shell_and_every_refusal_leaves_it_as_it_was(ros, tmp_path):
    folder = tmp_path / "checkpoints"
    ChildTrainer(ChildConfig(train_size=(64, 48)), {1: "windex"}).save(folder)
    node = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(folder)), Parameter("camera", value="")]))
    assert wait_until(lambda: node.model is not None, timeout=30)

    taken = run("set", "detection_server", "detection_scale", "2")  # typed as an integer: the parameter's a double
    assert taken.returncode == 0, taken.stdout + taken.stderr
    assert taken.stdout.strip() == "set: detection_scale 2.0"
    assert node.model.child.input_size == (128, 96)
    several = run("set", "/detection_server", "test_time_flip", "true", "instance_split", "connected_components",
                  "min_instance_pixels", "30")
    assert several.returncode == 0, several.stdout + several.stderr
    assert node.model.child.test_time_flip and node.model.detector.min_pixels == 30
    got = run("get", "detection_server", "detection_scale", "test_time_flip", "camera")
    assert got.returncode == 0 and got.stdout.splitlines() == ["detection_scale: 2.0", "test_time_flip: true",
                                                               'camera: ""'], got.stdout + got.stderr
    listed = run("list", "detection_server")
    assert listed.returncode == 0, listed.stderr
    assert 'instance_split: "connected_components"  # How a class\'s mask becomes instances' in listed.stdout
    assert "min_instance_pixels: 30  # Smallest instance reported" in listed.stdout

    refusals = [
        (("set", "detection_server", "checkpoint_dir", "/elsewhere"), 1,
         "refused: checkpoint_dir: read at start; restart detection_server with the new value"),
        (("set", "detection_server", "detection_scale", "9"), 1,
         "refused: detection scale must be within [0.25, 4], got 9.0"),
        (("set", "detection_server", "detection_scale", "1.5", "edge_radius", "99"), 1,  # all or none
         "refused: the edge radius must be a whole number"),
        (("set", "detection_server", "detection_scale", "big"), 2, "quickseg_param: 'big' is not a number"),
        (("set", "detection_server", "no_such_setting", "1"), 1,
         "quickseg_param: 'detection_server' has no parameter no_such_setting"),
        (("get", "no_such_node", "x", "--timeout", "1"), 2, "quickseg_param: no node 'no_such_node' answering"),
        (("set", "detection_server", "detection_scale"), 2, "set needs name value pairs"),
    ]
    for words, status, said in refusals:
        result = run(*words)
        assert result.returncode == status and said in result.stdout + result.stderr, (words, result)
    assert node.get_parameter("detection_scale").value == 2.0 and node.get_parameter("edge_radius").value == 4
    assert node.model.child.input_size == (128, 96) and node.model.child.edge_radius == 4
