"""quickseg_items: the cell's items from a shell, through the tutor annotator's services (what
`ros2 service call` would do on a full ROS 2 install; PyPI has no ros2 CLI).

    quickseg_items list                 class ids, labels, stored images, learnt by the child and
                                        its IoU on the trainer's synthetic validation scenes
    quickseg_items teach "Duct Tape"    start teaching an item (then turn the platform)
    quickseg_items stop                 stop teaching
    quickseg_items rename windx windex  give an item another name (a typo); what was learnt stays
    quickseg_items forget duct_tape     delete an item taught wrongly; its id is never given again
    quickseg_items review duct_tape     a PNG of every stored view of it, its mask and box drawn
                                        (from the item store itself: no annotator needed)

Exit status: 0 done, 1 refused (the reason is printed), 2 no annotator answering (or no store).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import rclpy
from rclpy.utilities import remove_ros_args

from quickseg_msgs.srv import ForgetItem, ListItems, RenameItem, TeachItem

from ..paths import data_home
from ..ros_helpers import ShellService, prepare_dds


def item_table(reply: ListItems.Response) -> str:
    """ListItems as a table, one item a line."""
    if not reply.class_ids:
        return "no items taught yet"
    width = max(5, *(len(label) for label in reply.labels))
    lines = [f"{'class':>5}  {'label':<{width}}  {'images':>6}  learnt  validation IoU"]
    ious = list(reply.validation_iou) or [math.nan] * len(reply.class_ids)  # an older annotator sends none
    for class_id, label, images, learnt, iou in zip(reply.class_ids, reply.labels, reply.image_counts, reply.learnt,
                                                    ious):
        shown = "-" if math.isnan(iou) else f"{iou:.1f}"
        lines.append(f"{class_id:>5}  {label:<{width}}  {images:>6}  {'yes' if learnt else 'no':<6}  {shown:>14}")
    return "\n".join(lines)


def review(label: str, store_dir: Path, output: Path | None) -> int:
    """Write the review sheet of one item; returns the exit status."""
    import cv2

    from ..item_review import review_sheet
    from ..item_store import DB_NAME, ItemStore, LabelError, normalise_label

    try:
        label = normalise_label(label)
    except LabelError as error:
        print(f"quickseg_items: refused label: {error}", file=sys.stderr)
        return 1
    if not (store_dir / DB_NAME).is_file():  # opening would make an empty store there
        print(f"quickseg_items: no item store in '{store_dir}' (--store names it)", file=sys.stderr)
        return 2
    with ItemStore(store_dir) as store:
        try:
            class_id = store.taught_class(label)
        except KeyError as error:
            print(error.args[0])
            return 1
        records = store.load_class(class_id, max_size=640)
    if not records:
        print(f"'{label}' (class {class_id}) has no stored view yet")
        return 1
    output = output or Path(f"review_{label}.png")  # a normalised label: a plain file name
    sheet = review_sheet(records, f"{label} (class {class_id}): {len(records)} stored views")
    if not cv2.imwrite(str(output), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        print(f"quickseg_items: cannot write '{output}'", file=sys.stderr)
        return 2
    print(f"wrote {output}: {len(records)} views of '{label}' from {len({r.camera for r in records})} camera(s)")
    return 0


def main(args=None) -> None:
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(prog="quickseg_items", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=("list", "teach", "stop", "rename", "forget", "review"))
    parser.add_argument("label", nargs="?", default="", help="the item's name (teach, rename, forget, review)")
    parser.add_argument("new_label", nargs="?", default="", help="rename: its new name")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="how long to wait for the annotator's services (default 10 s)")
    parser.add_argument("--store", type=Path, default=None, metavar="DIR",
                        help="review: the item store (default $QUICKSEG_HOME/store, ~/.quickseg/store)")
    parser.add_argument("-o", "--output", type=Path, default=None, metavar="PNG",
                        help="review: the picture to write (default review_<label>.png here)")
    options = parser.parse_args(remove_ros_args(["quickseg_items"] + argv)[1:])
    if options.command in ("teach", "rename", "forget", "review") and not options.label:
        parser.error(f"{options.command} needs the item's label")
    if options.command == "list" and options.label:
        parser.error("list takes no label")
    if (options.command == "rename") != bool(options.new_label):
        parser.error("rename needs the item's label and its new one" if options.command == "rename"
                     else f"{options.command} takes one label")
    if options.command == "review":
        sys.exit(review(options.label, options.store or data_home() / "store", options.output))
    service, request = {
        "list": (ListItems, ListItems.Request()),
        "teach": (TeachItem, TeachItem.Request(label=options.label, start=True)),
        "stop": (TeachItem, TeachItem.Request(label=options.label, start=False)),
        "rename": (RenameItem, RenameItem.Request(label=options.label, new_label=options.new_label)),
        "forget": (ForgetItem, ForgetItem.Request(label=options.label)),
    }[options.command]
    name = {ListItems: "list_items", TeachItem: "teach_item", RenameItem: "rename_item",
            ForgetItem: "forget_item"}[service]
    prepare_dds()
    rclpy.init(args=["quickseg_items"] + argv)
    node = rclpy.create_node("quickseg_items")
    try:
        annotator = ShellService(node, service, name, "quickseg_items", "tutor_annotator", options.timeout)
        reply = annotator.call(request, timeout=max(options.timeout, 30.0))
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
