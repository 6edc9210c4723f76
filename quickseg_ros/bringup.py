"""Bring up the whole graph: five camera drivers, tutor annotator, clutter generator, child
trainer and detection server, with their parameters from config/*.yaml.

    quickseg_bringup [--mode processes|threads] [--config-dir DIR] [--home DIR]
                     [-p NODE:NAME:=VALUE ...] [--without NODE ...]

``processes`` (default) starts one process per executable, as a cell runs them, prefixes each
log line with the process's name, and stops them all on Ctrl-C / SIGTERM (SIGINT first, as a
terminal would, then SIGTERM, then SIGKILL). ``threads`` hosts every node in this process on
one multithreaded executor (less memory, one log). ``-p`` overrides a parameter of one node
group, for example ``-p cameras:trigger:=platform_step`` or ``-p child_trainer:width:=160``.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import yaml

from .paths import config_file


@dataclass(frozen=True)
class Part:
    group: str  # name used by -p and --without
    executable: str
    params_file: str
    node_names: tuple[str, ...]


CAMERAS = ("cam0", "cam1", "cam2", "cam3", "cam4")
GRAPH = (
    Part("cameras", "camera_drivers", "cameras.yaml", tuple(f"{c}_driver" for c in CAMERAS)),
    Part("tutor_annotator", "tutor_annotator", "tutor_annotator.yaml", ("tutor_annotator",)),
    Part("clutter_generator", "clutter_generator", "clutter_generator.yaml", ("clutter_generator",)),
    Part("child_trainer", "child_trainer", "child_trainer.yaml", ("child_trainer",)),
    Part("detection_server", "detection_server", "detection_server.yaml", ("detection_server",)),
)


def parse_override(text: str) -> tuple[str, str, object]:
    """'group:name:=value' -> (group, name, value parsed as YAML: 160 -> int, true -> bool)."""
    try:
        target, value = text.split(":=", 1)
        group, name = target.split(":", 1)
    except ValueError:
        raise ValueError(f"override '{text}' is not GROUP:NAME:=VALUE") from None
    groups = {p.group for p in GRAPH}
    if group not in groups:
        raise ValueError(f"override '{text}': group '{group}' is not one of {', '.join(sorted(groups))}")
    if not name.isidentifier():
        raise ValueError(f"override '{text}': '{name}' is not a parameter name")
    return group, name, yaml.safe_load(value) if value else ""


def executable_path(name: str) -> str:
    found = shutil.which(name, path=str(Path(sys.executable).parent)) or shutil.which(name)
    if not found:
        raise FileNotFoundError(f"executable '{name}' not found; run `make env` (or colcon build) first")
    return found


class ProcessGraph:
    """The graph as child processes; ``stop()`` ends them all."""

    def __init__(self, config_dir: Optional[Path] = None, overrides=(), without=(), env=None,
                 log_level: str = "info", echo=True):
        self.processes: dict[str, subprocess.Popen] = {}
        self._threads = []
        self.env = dict(env or os.environ)
        self.log_lines: list[str] = []
        self.echo = echo
        self._lock = threading.Lock()
        for part in GRAPH:
            if part.group in without:
                continue
            params = Path(config_dir) / part.params_file if config_dir else config_file(part.params_file)
            command = [executable_path(part.executable), "--ros-args", "--params-file", str(params),
                       "--log-level", log_level]
            for group, name, value in overrides:
                if group == part.group:
                    command += ["-p", f"{name}:={_ros_value(value)}"]
            self.start(part.group, command)

    def start(self, name: str, command: list[str]) -> subprocess.Popen:
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                   env=self.env, start_new_session=True)  # Ctrl-C reaches them through us
        self.processes[name] = process
        thread = threading.Thread(target=self._pump, args=(name, process), daemon=True)
        thread.start()
        self._threads.append(thread)
        return process

    def _pump(self, name: str, process: subprocess.Popen) -> None:
        for line in process.stdout:
            line = f"[{name}] {line.rstrip()}"
            with self._lock:
                self.log_lines.append(line)
            if self.echo:
                print(line, flush=True)

    def exited(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.processes.items() if p.poll() is not None}

    def stop(self, timeout: float = 15.0) -> dict[str, int]:
        for process in self.processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for process in self.processes.values():
                try:
                    process.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    process.send_signal(sig)
            deadline = time.monotonic() + 5.0
        for thread in self._threads:
            thread.join(timeout=2.0)
        return {n: p.wait() for n, p in self.processes.items()}


def _ros_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_ros_value(v) for v in value) + "]"
    return str(value)


def run_threads(config_dir: Optional[Path], overrides, without) -> int:
    """Every node in this process on one MultiThreadedExecutor."""
    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter

    from .nodes.camera_driver import CameraDriver
    from .nodes.child_trainer import ChildTrainerNode
    from .nodes.clutter_generator import ClutterGenerator
    from .nodes.detection_server import DetectionServer
    from .nodes.tutor_annotator import TutorAnnotator
    from .ros_helpers import arm_shutdown_watchdog, prepare_dds, spin_until_shutdown

    parts = [p for p in GRAPH if p.group not in without]
    args = ["quickseg_bringup", "--ros-args"]
    for part in parts:
        args += ["--params-file", str(Path(config_dir) / part.params_file if config_dir
                                      else config_file(part.params_file))]
    prepare_dds()
    rclpy.init(args=args)
    factories = {"tutor_annotator": TutorAnnotator, "clutter_generator": ClutterGenerator,
                 "child_trainer": ChildTrainerNode, "detection_server": DetectionServer}
    nodes = []
    try:
        for part in parts:
            extra = [Parameter(name, value=value) for group, name, value in overrides if group == part.group]
            if part.group == "cameras":
                nodes += [CameraDriver(f"{c}_driver", default_camera=c, parameter_overrides=extra) for c in CAMERAS]
            else:
                nodes.append(factories[part.group](parameter_overrides=extra))
    except (ValueError, RuntimeError, OSError) as error:
        print(f"quickseg_bringup: {error}", file=sys.stderr)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
        return 2
    executor = MultiThreadedExecutor(num_threads=max(8, len(nodes) + 2))
    for node in nodes:
        executor.add_node(node)
    print(f"quickseg_bringup: {len(nodes)} nodes in one process; Ctrl-C stops them", flush=True)
    spin_until_shutdown(executor)
    arm_shutdown_watchdog("quickseg_bringup", seconds=30.0)  # nine nodes, the trainer's final checkpoint
    for node in reversed(nodes):
        node.destroy_node()
    rclpy.try_shutdown()
    return 0


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="quickseg_bringup", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mode", choices=("processes", "threads"), default="processes")
    parser.add_argument("--config-dir", type=Path, help="folder of the *.yaml files (default: the package's config/)")
    parser.add_argument("--home", type=Path, help="QUICKSEG_HOME for this run: item store and checkpoints")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="GROUP:NAME:=VALUE")
    parser.add_argument("--without", action="append", default=[], choices=[p.group for p in GRAPH],
                        help="leave a part out (for example cameras, on a cell with its own drivers)")
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warn", "error"))
    options = parser.parse_args(argv)
    try:
        overrides = [parse_override(text) for text in options.param]
    except ValueError as error:
        parser.error(str(error))
    if options.config_dir is not None:
        missing = [p.params_file for p in GRAPH if not (options.config_dir / p.params_file).is_file()]
        if missing:
            parser.error(f"--config-dir {options.config_dir} lacks {', '.join(missing)}")
    if options.home is not None:
        os.environ["QUICKSEG_HOME"] = str(options.home.resolve())
    if options.mode == "threads":
        sys.exit(run_threads(options.config_dir, overrides, set(options.without)))

    stopping = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopping.set())
    try:
        graph = ProcessGraph(options.config_dir, overrides, set(options.without), log_level=options.log_level)
    except FileNotFoundError as error:
        print(f"quickseg_bringup: {error}", file=sys.stderr)
        sys.exit(2)
    print(f"quickseg_bringup: started {', '.join(f'{n} (pid {p.pid})' for n, p in graph.processes.items())}; "
          "Ctrl-C stops them", flush=True)
    reported: set[str] = set()
    while not stopping.wait(0.5):
        for name, code in graph.exited().items():
            if name not in reported:
                print(f"quickseg_bringup: {name} exited with code {code}", flush=True)
                reported.add(name)
        if len(reported) == len(graph.processes):
            break
    codes = graph.stop()
    failed = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT)}
    print("quickseg_bringup: stopped" + (f"; non-zero exits: {failed}" if failed else " cleanly"), flush=True)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
