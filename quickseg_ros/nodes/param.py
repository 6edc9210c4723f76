"""quickseg_param: a running node's parameters from a shell (what `ros2 param` does on a full
ROS 2 install; PyPI has no ros2 CLI).

    quickseg_param list detection_server                      every parameter, its value and what it does
    quickseg_param get detection_server detection_scale       values
    quickseg_param set detection_server detection_scale 1.6   set at run time
    quickseg_param set child_trainer learning_rate 0.0005 batch_size 2
                                                              several at once: all taken, or none

A value is read as YAML (true, 1.6, [3, 4]), as `ros2 param set` reads it, then brought to the
type the node declared: 2 for a parameter of real numbers is 2.0, and a string parameter takes
the words as typed. Only the parameters a node takes while it runs can change (the detection
server's detection settings, the trainer's training ones); the node refuses the others with
the reason, which is printed.

Exit status: 0 done, 1 refused (the reason is printed) or no such parameter, 2 no such node
answering, or a value that does not fit its parameter's type.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import yaml
from rcl_interfaces.msg import ParameterType
from rclpy.utilities import remove_ros_args

COMMANDS = ("list", "get", "set")
TYPE_NAMES = {ParameterType.PARAMETER_BOOL: "a boolean", ParameterType.PARAMETER_INTEGER: "an integer",
              ParameterType.PARAMETER_DOUBLE: "a number", ParameterType.PARAMETER_STRING: "a string",
              ParameterType.PARAMETER_BOOL_ARRAY: "a list of booleans",
              ParameterType.PARAMETER_INTEGER_ARRAY: "a list of integers",
              ParameterType.PARAMETER_DOUBLE_ARRAY: "a list of numbers",
              ParameterType.PARAMETER_STRING_ARRAY: "a list of strings"}


class ValueMismatch(ValueError):
    """A value typed in the shell that does not fit its parameter's type."""


def typed_value(text: str, type_code: int) -> Any:
    """``text`` as a value of the parameter type ``type_code`` (rcl_interfaces ParameterType);
    ValueMismatch saying what the parameter takes where it does not fit."""
    def element(value, code: int):
        if code == ParameterType.PARAMETER_BOOL and isinstance(value, bool):
            return value
        if code == ParameterType.PARAMETER_INTEGER and isinstance(value, int) and not isinstance(value, bool):
            return value
        if code == ParameterType.PARAMETER_DOUBLE and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if code == ParameterType.PARAMETER_STRING:  # in a list: [cam0, 12] is two words
            return value if isinstance(value, str) else str(value)
        raise ValueMismatch(f"'{text}' is not {TYPE_NAMES.get(type_code, 'of a type this tool sets')}")

    if type_code == ParameterType.PARAMETER_STRING:
        return text  # as typed: a label, a path, "true" or "12" as words
    if type_code not in TYPE_NAMES:
        raise ValueMismatch(f"'{text}': this tool does not set parameters of type {type_code}")
    try:
        value = yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError:
        value = text
    arrays = {ParameterType.PARAMETER_BOOL_ARRAY: ParameterType.PARAMETER_BOOL,
              ParameterType.PARAMETER_INTEGER_ARRAY: ParameterType.PARAMETER_INTEGER,
              ParameterType.PARAMETER_DOUBLE_ARRAY: ParameterType.PARAMETER_DOUBLE,
              ParameterType.PARAMETER_STRING_ARRAY: ParameterType.PARAMETER_STRING}
    if type_code in arrays:
        if not isinstance(value, list):
            raise ValueMismatch(f"'{text}' is not {TYPE_NAMES[type_code]} (write it as [a, b])")
        return [element(v, arrays[type_code]) for v in value]
    return element(value, type_code)


def shown(value: Any) -> str:
    """A parameter's value as YAML reads it back (true, 1.6, [3, 4], "cam0")."""
    return json.dumps(value)


def _wait(node, future, timeout: float, what: str):
    import rclpy

    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        print(f"quickseg_param: {what} did not answer", file=sys.stderr)
        sys.exit(2)
    return future.result()


def main(args=None) -> None:
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(prog="quickseg_param", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=COMMANDS)
    parser.add_argument("node", help="the node's name (detection_server, or /ns/detection_server)")
    parser.add_argument("words", nargs="*", help="get: names; set: name value pairs")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="how long to wait for the node (default 10 s)")
    options = parser.parse_args(remove_ros_args(["quickseg_param"] + argv)[1:])
    if options.command == "list" and options.words:
        parser.error("list takes no names")
    if options.command == "get" and not options.words:
        parser.error("get needs the names of the parameters")
    if options.command == "set" and (not options.words or len(options.words) % 2):
        parser.error("set needs name value pairs")
    import rclpy
    from rclpy.parameter import Parameter, parameter_value_to_python
    from rclpy.parameter_client import AsyncParameterClient

    from ..ros_helpers import prepare_dds

    prepare_dds()
    rclpy.init(args=["quickseg_param"] + argv)
    node = rclpy.create_node("quickseg_param")
    try:
        client = AsyncParameterClient(node, options.node)
        if not client.wait_for_services(timeout_sec=options.timeout):
            print(f"quickseg_param: no node '{options.node}' answering within {options.timeout:g} s: is it running?",
                  file=sys.stderr)
            sys.exit(2)
        about = f"'{options.node}'"
        declared = list(_wait(node, client.list_parameters(), options.timeout, about).result.names)
        names = {"list": declared, "set": options.words[::2]}.get(options.command, options.words)
        unknown = [name for name in names if name not in declared]  # rclpy describes none of a request then
        if unknown:
            print(f"quickseg_param: {about} has no parameter {', '.join(unknown)}", file=sys.stderr)
            sys.exit(1)
        descriptors = _wait(node, client.describe_parameters(names), options.timeout, about).descriptors
        if options.command != "set":
            values = _wait(node, client.get_parameters(names), options.timeout, about).values
            for name, value, descriptor in zip(names, values, descriptors):
                line = f"{name}: {shown(parameter_value_to_python(value))}"
                print(line + (f"  # {descriptor.description}" if options.command == "list" and
                              descriptor.description else ""))
            return
        try:
            wanted = [Parameter(name, Parameter.Type(d.type), typed_value(text, d.type))
                      for name, text, d in zip(names, options.words[1::2], descriptors)]
        except ValueMismatch as error:
            print(f"quickseg_param: {error}", file=sys.stderr)
            sys.exit(2)
        if len(wanted) == 1:
            (result,) = _wait(node, client.set_parameters(wanted), options.timeout, about).results
        else:  # all or none, as one request
            result = _wait(node, client.set_parameters_atomically(wanted), options.timeout, about).result
        if not result.successful:
            print(f"refused: {result.reason or 'the node gave no reason'}")
            sys.exit(1)
        print(f"set: {', '.join(f'{p.name} {shown(p.value)}' for p in wanted)}")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
