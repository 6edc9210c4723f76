"""quickseg_items: the cell's items from a shell, through the tutor annotator's services (what
`ros2 service call` would do on a full ROS 2 install; PyPI has no ros2 CLI).

    quickseg_items list                 class ids, labels, stored images, learnt by the child
    quickseg_items teach "Duct Tape"    start teaching an item (then turn the platform)
    quickseg_items stop                 stop teaching
    quickseg_items forget duct_tape     delete an item taught wrongly; its id is never given again

Exit status: 0 done, 1 refused (the reason is printed), 2 no annotator answering.
"""
from __future__ import annotations

import argparse
import sys

import rclpy
from rclpy.utilities import remove_ros_args

from quickseg_msgs.srv import ForgetItem, ListItems, TeachItem

from ..ros_helpers import prepare_dds


def item_table(reply: ListItems.Response) -> str:
    """ListItems as a table, one item a line."""
    if not reply.class_ids:
        return "no items taught yet"
    width = max(5, *(len(label) for label in reply.labels))
    lines = [f"{'class':>5}  {'label':<{width}}  {'images':>6}  learnt"]
    for class_id, label, images, learnt in zip(reply.class_ids, reply.labels, reply.image_counts, reply.learnt):
        lines.append(f"{class_id:>5}  {label:<{width}}  {images:>6}  {'yes' if learnt else 'no'}")
    return "\n".join(lines)


def main(args=None) -> None:
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(prog="quickseg_items", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=("list", "teach", "stop", "forget"))
    parser.add_argument("label", nargs="?", default="", help="the item's name (teach, forget)")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="how long to wait for the annotator's services (default 10 s)")
    options = parser.parse_args(remove_ros_args(["quickseg_items"] + argv)[1:])
    if options.command in ("teach", "forget") and not options.label:
        parser.error(f"{options.command} needs the item's label")
    if options.command == "list" and options.label:
        parser.error("list takes no label")
    service, request = {
        "list": (ListItems, ListItems.Request()),
        "teach": (TeachItem, TeachItem.Request(label=options.label, start=True)),
        "stop": (TeachItem, TeachItem.Request(label=options.label, start=False)),
        "forget": (ForgetItem, ForgetItem.Request(label=options.label)),
    }[options.command]
    name = {ListItems: "list_items", TeachItem: "teach_item", ForgetItem: "forget_item"}[service]
    prepare_dds()
    rclpy.init(args=["quickseg_items"] + argv)
    node = rclpy.create_node("quickseg_items")
    try:
        client = node.create_client(service, name)
        full_name = node.resolve_service_name(name)
        if not client.wait_for_service(timeout_sec=options.timeout):
            print(f"quickseg_items: no {full_name} service within {options.timeout:g} s: is the "
                  "tutor_annotator running?", file=sys.stderr)
            sys.exit(2)
        future = client.call_async(request)
        rclpy.spin_until_future_complete(node, future, timeout_sec=max(options.timeout, 30.0))
        if not future.done():
            print(f"quickseg_items: {full_name} did not answer", file=sys.stderr)
            sys.exit(2)
        reply = future.result()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if options.command == "list":
        print(item_table(reply))
        return
    print(reply.message)
    if not reply.success:
        sys.exit(1)


if __name__ == "__main__":
    main()
