"""Bring-up of the whole graph: one command, processes or threads, clean stop; the launch file
for full Jazzy installs names only installed executables and existing parameter files."""
from __future__ import annotations

import ast
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor

from quickseg_ros.bringup import GRAPH, parse_override
from quickseg_ros.ros_helpers import spin_until_shutdown

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def console_scripts() -> set[str]:
    tree = ast.parse((ROOT / "setup.py").read_text())
    scripts = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and " = quickseg_ros." in node.value:
            scripts.add(node.value.split(" = ")[0].strip())
    return scripts


def test_the_launch_file_parses_and_names_installed_executables_and_existing_parameter_files():
    source = (ROOT / "launch" / "quickseg.launch.py").read_text()
    tree = ast.parse(source)  # launch/launch_ros are not installable here: check what it refers to
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "node"]
    named = [(c.args[0].value, c.args[1].value) for c in calls]
    assert {e for e, _ in named} == {p.executable for p in GRAPH}
    for executable, params_file in named:
        assert executable in console_scripts() and (BIN / executable).exists(), executable
        assert (ROOT / "config" / params_file).is_file(), params_file
    assert "generate_launch_description" in {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}


def test_every_parameter_file_names_its_node_and_only_declared_parameters():
    import importlib

    declared_in = {"tutor_annotator": "quickseg_ros/nodes/tutor_annotator.py",
                   "clutter_generator": "quickseg_ros/nodes/clutter_generator.py",
                   "child_trainer": "quickseg_ros/nodes/child_trainer.py",
                   "detection_server": "quickseg_ros/nodes/detection_server.py"}
    for part in GRAPH:
        spec = yaml.safe_load((ROOT / "config" / part.params_file).read_text())
        if part.group == "cameras":
            continue
        (node_name,) = spec
        assert node_name == part.node_names[0]
        source = (ROOT / declared_in[part.group]).read_text()
        declared = set(re.findall(r'declare\(self, "(\w+)"', source))
        assert set(spec[node_name]["ros__parameters"]) <= declared, set(spec[node_name]["ros__parameters"]) - declared
        importlib.import_module(declared_in[part.group][:-3].replace("/", "."))


def declared_defaults(module_path: str) -> dict:
    """name -> default of every ``declare(self, "name", default, ...)`` in a node's source, the
    default evaluated in the node module's namespace (ClutterConfig.size_from, 4096 * 4096, ...)."""
    import importlib

    module = importlib.import_module(module_path[:-3].replace("/", "."))
    tree = ast.parse((ROOT / module_path).read_text())
    return {call.args[1].value: eval(compile(ast.Expression(call.args[2]), module_path, "eval"), vars(module))
            for call in ast.walk(tree)
            if isinstance(call, ast.Call) and getattr(call.func, "id", "") == "declare" and len(call.args) >= 3}


def test_parameter_files_hold_the_nodes_defaults_and_the_trainer_defaults_are_the_libraries():
    # Three places carry a default (the library's config, the node's declare, config/*.yaml):
    # they must agree, or a launch with the shipped files runs something else than the docs measured.
    from quickseg_ros.child import ChildConfig

    for group in ("tutor_annotator", "clutter_generator", "child_trainer", "detection_server"):
        defaults = declared_defaults(f"quickseg_ros/nodes/{group}.py")
        (spec,) = yaml.safe_load((ROOT / "config" / f"{group}.yaml").read_text()).values()
        for name, value in spec["ros__parameters"].items():
            assert defaults[name] == value, f"{group}.yaml {name}: {value!r}, the node's default {defaults[name]!r}"
    trainer = declared_defaults("quickseg_ros/nodes/child_trainer.py")
    library = ChildConfig()
    assert (trainer["width"], trainer["height"]) == library.train_size
    for name in ("backbone", "head_channels", "batch_size", "learning_rate", "lr_step_iterations", "lr_gamma",
                 "lr_restart_on_new_class", "lr_min_fraction",
                 "lr_warmup_iterations", "frozen_stages", "hard_pixel_fraction", "iou_loss_weight",
                 "fit_new_classes", "loss_stride", "optimizer", "precise_bn_batches", "weight_average_iterations"):
        assert trainer[name] == getattr(library, name), name
    assert trainer["precision"] == "auto" and library.bf16 is None  # both: bf16 where the CPU has it


def test_overrides_are_checked():
    assert parse_override("child_trainer:width:=160") == ("child_trainer", "width", 160)
    assert parse_override("cameras:trigger:=platform_step") == ("cameras", "trigger", "platform_step")
    for bad in ("width:=160", "nobody:width:=1", "child_trainer:../x:=1"):
        with pytest.raises(ValueError):
            parse_override(bad)


@pytest.mark.parametrize("mode", ["processes", "threads"])
def test_one_command_starts_the_whole_graph_and_stops_it_cleanly(tmp_path, mode):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    process = subprocess.Popen([str(BIN / "quickseg_bringup"), "--mode", mode, "--home", str(tmp_path / "home"),
                                "-p", "cameras:trigger:=platform_step"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ.copy())
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bringup_probe", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    expected = {n for p in GRAPH for n in p.node_names}
    try:
        wanted_services = {"/teach_item", "/list_items", "/forget_item", "/rename_item", "/detect_instances",
                           "/child_trainer/save_checkpoint"}
        wanted_topics = {"/annotated_images", "/training_scenes", "/child_trainer/status", "/diagnostics",
                         "/items"}
        deadline = time.monotonic() + 120
        names, services, topics = set(), set(), set()
        while time.monotonic() < deadline and process.poll() is None and not (
                expected <= names and wanted_services <= services and wanted_topics <= topics):
            executor.spin_once(timeout_sec=0.5)
            names = set(node.get_node_names())
            services = {name for name, _ in node.get_service_names_and_types()}
            topics = {name for name, _ in node.get_topic_names_and_types()}
        assert expected <= names, f"missing {expected - names}"
        assert wanted_services <= services, wanted_services - services
        assert wanted_topics <= topics, wanted_topics - topics
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=60)
    assert process.returncode == 0, output
    if mode == "processes":
        assert "stopped cleanly" in output, output
        assert "[child_trainer]" in output and "[tutor_annotator]" in output  # each line says whose it is
    assert "Traceback" not in output, output


def test_a_node_stuck_on_its_way_out_prints_its_stacks_and_exits_1():
    # what run_node arms once spinning ends: here a shutdown that never finishes
    code = ("import threading, time\n"
            "from quickseg_ros.ros_helpers import arm_shutdown_watchdog\n"
            "arm_shutdown_watchdog('stuck_node', seconds=1.0)\n"
            "threading.Event().wait()  # a join that never returns\n")
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 1, done.stderr
    assert "stuck_node: shutting down" in done.stderr
    assert "most recent call first" in done.stderr and "<string>\", line 4" in done.stderr, done.stderr
    assert time.monotonic() - started < 30


def test_spinning_ends_when_the_context_is_shut_down_without_waking_the_executor():
    # rclpy's C++ signal handler wakes executors, then shuts the context down with no Python
    # on_shutdown callback; an executor woken in between waits again. This shuts the context
    # down the same way, with nothing to wake the executor at all.
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("shutdown_probe", context=context)
    executor = MultiThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=spin_until_shutdown, args=(executor,), daemon=True)
    spinner.start()
    try:
        time.sleep(0.5)
        assert spinner.is_alive()
        context.handle.shutdown()
        spinner.join(timeout=10)
        assert not spinner.is_alive(), "spin_until_shutdown slept through the shutdown of its context"
    finally:
        executor.shutdown(timeout_sec=1)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
