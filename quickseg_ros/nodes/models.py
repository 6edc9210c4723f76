"""quickseg_models: which child model the cell serves, from a shell (what `ros2 service call`
would do on a full ROS 2 install; PyPI has no ros2 CLI).

    quickseg_models list                    the checkpoints in the folder: version, when written,
                                            images trained on, items, validation mIoU; the served one
                                            marked where a detection server answers
    quickseg_models status                  what the detection server serves, and the newest version
    quickseg_models serve 12                pin version 12 (or a kept copy: serve before_xmas.pt):
                                            the server serves it, whatever the trainer writes next
    quickseg_models follow                  serve the trainer's newest again
    quickseg_models keep 12 before_xmas     copy version 12 as before_xmas.pt, out of the trainer's
                                            pruning, to serve again later

list and keep work on the checkpoint folder (--dir, default $QUICKSEG_HOME/checkpoints, as the
nodes); status, serve and follow ask the detection server's serve_checkpoint service.

Exit status: 0 done, 1 refused (the reason is printed), 2 no server answering, or a folder or
file that cannot be read or written.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rclpy.utilities import remove_ros_args

from ..paths import data_home

COMMANDS = ("list", "status", "serve", "follow", "keep")


def ask_server(request, timeout: float, argv: list[str], required: bool = True):
    """The detection server's answer to a ServeCheckpoint request; None where no server answers
    and ``required`` is False (else exit status 2)."""
    import rclpy

    from quickseg_msgs.srv import ServeCheckpoint

    from ..ros_helpers import ShellService, prepare_dds

    prepare_dds()
    rclpy.init(args=["quickseg_models"] + argv)
    node = rclpy.create_node("quickseg_models")
    try:
        if not required:  # a look only: no server is no error
            client = node.create_client(ServeCheckpoint, "serve_checkpoint")
            if not client.wait_for_service(timeout_sec=timeout):
                return None
            future = client.call_async(request)
            rclpy.spin_until_future_complete(node, future, timeout_sec=max(timeout, 10.0))
            return future.result() if future.done() else None
        server = ShellService(node, ServeCheckpoint, "serve_checkpoint", "quickseg_models", "detection_server",
                              timeout)
        return server.call(request, timeout=max(timeout, 60.0))  # a pin loads and copies a checkpoint
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def main(args=None) -> None:
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(prog="quickseg_models", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=COMMANDS)
    parser.add_argument("checkpoint", nargs="?", default="",
                        help="serve, keep: a version (12) or a .pt file's name in the folder")
    parser.add_argument("name", nargs="?", default="", help="keep: the copy's name (.pt added)")
    parser.add_argument("--dir", type=Path, default=None, metavar="DIR",
                        help="list, keep: the checkpoint folder (default $QUICKSEG_HOME/checkpoints)")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="how long to wait for the detection server (default 10 s; list: 5 s)")
    options = parser.parse_args(remove_ros_args(["quickseg_models"] + argv)[1:])
    wanted = {"serve": 1, "keep": 2}.get(options.command, 0)
    given = bool(options.checkpoint) + bool(options.name)
    if given != wanted:
        parser.error({0: f"{options.command} takes no checkpoint", 1: "serve needs a version or a file's name",
                      2: "keep needs a version (or a file's name) and the copy's name"}[wanted])
    directory = options.dir or data_home() / "checkpoints"
    if options.command in ("list", "keep") and not directory.is_dir():
        print(f"quickseg_models: no checkpoint folder '{directory}' (--dir names it)", file=sys.stderr)
        sys.exit(2)
    if options.command == "keep":
        sys.exit(keep(directory, options.checkpoint, options.name))
    from quickseg_msgs.srv import ServeCheckpoint

    if options.command == "list":
        from ..checkpoint_choice import PINNED_PREFIX, checkpoint_table

        # the served one marked, where a server answers soon; the folder is listed either way
        wait = 5.0 if options.timeout is None else options.timeout
        reply = ask_server(ServeCheckpoint.Request(query_only=True), wait, argv, required=False)
        served = "" if reply is None else (PINNED_PREFIX + reply.checkpoint if reply.pinned else reply.checkpoint)
        print(checkpoint_table(directory, served=served))  # a pin is served from its copy
        if reply is None:
            print("(no detection server answered: the one served is not marked)")
        return
    request = ServeCheckpoint.Request(checkpoint=options.checkpoint, query_only=options.command == "status")
    reply = ask_server(request, 10.0 if options.timeout is None else options.timeout, argv)
    print(reply.message)
    if not reply.success:
        sys.exit(1)


def keep(directory: Path, checkpoint: str, name: str) -> int:
    """Copy a checkpoint under a name of its own; returns the exit status."""
    from ..checkpoint_choice import ChoiceError, keep as keep_copy, summarise

    try:
        copy = keep_copy(directory, checkpoint, name)
    except ChoiceError as error:
        print(f"quickseg_models: refused: {error}")
        return 1
    except OSError as error:  # a full disk: the copy is whole or absent
        print(f"quickseg_models: cannot write the copy: {error}", file=sys.stderr)
        return 2
    summary = summarise(copy)
    print(f"kept '{copy}': version {summary.version}, {len(summary.labels)} items"
          + (f" (does not load: {summary.error})" if summary.error else ""))
    return 0


if __name__ == "__main__":
    main()
