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
    quickseg_items export -o cell_a.tar [LABEL ...]
                                        every item (or those named) with all its views, in one file:
                                        a backup, or the items for another cell (from the store)
    quickseg_items import cell_a.tar [LABEL ...] [--merge | --restore]
                                        the archive's items into this cell's store, each as a new item;
                                        --merge adds views to an item of the same name here, --restore
                                        puts a backup back with its class ids (an empty store). A
                                        running cell takes them at once: the clutter generator and the
                                        trainer read new views from the store, and the annotator
                                        publishes its item table again.

Exit status: 0 done, 1 refused (the reason is printed), 2 no annotator answering (or no store,
or an archive that cannot be read or written).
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


def export_archive(labels: list[str], store_dir: Path, output: Path, overwrite: bool) -> int:
    """Write the store's items as an archive; returns the exit status."""
    from ..item_archive import ArchiveError, export_items
    from ..item_store import DB_NAME, ItemStore, LabelError

    if not (store_dir / DB_NAME).is_file():
        print(f"quickseg_items: no item store in '{store_dir}' (--store names it)", file=sys.stderr)
        return 2
    if output.exists() and not overwrite:
        print(f"quickseg_items: '{output}' exists: give another name, or --force to replace it", file=sys.stderr)
        return 1
    with ItemStore(store_dir) as store:
        try:
            report = export_items(store, output, labels, overwrite=overwrite, show_progress=True)
        except (KeyError, LabelError) as error:
            print(f"quickseg_items: {error.args[0]}", file=sys.stderr)
            return 1
        except ArchiveError as error:
            print(f"quickseg_items: {error}", file=sys.stderr)
            return 2
    for label, class_id, views in report.items:
        print(f"  class {class_id:>5}  {label}  {views} views")
    print(f"wrote {output}: {len(report.items)} items, {sum(v for _, _, v in report.items)} views, "
          f"{report.size_bytes / 1e6:.1f} MB")
    if report.damaged:
        print(f"{report.damaged} damaged view(s) left out: their files no longer match the store's checksums")
    return 0


def import_archive(archive_path: Path, labels: list[str], store_dir: Path, merge: bool, restore: bool) -> int:
    """Take an archive's items into the store (made if there is none); returns the exit status."""
    from ..item_archive import Archive, ArchiveError, ArchiveMismatch, import_items
    from ..item_store import ItemStore, LabelError, RecordError, StoreError

    try:
        archive = Archive(archive_path)
    except ArchiveError as error:
        print(f"quickseg_items: {error}", file=sys.stderr)
        return 2
    try:
        with archive, ItemStore(store_dir) as store:
            imported = import_items(store, archive, labels, merge=merge, restore=restore, show_progress=True)
    except (ArchiveMismatch, KeyError, LabelError) as error:
        print(f"quickseg_items: refused, nothing imported: {error.args[0]}", file=sys.stderr)
        return 1
    except ArchiveError as error:
        print(f"quickseg_items: nothing imported: {error}", file=sys.stderr)
        return 2
    except (StoreError, RecordError) as error:  # the items before it are whole, the one it hit is not there
        again = "--restore" if restore else "--merge"
        print(f"quickseg_items: {error}\nThe items before it are in the store whole. Once that is mended, the "
              f"same import with {again} adds the rest and skips what is there.", file=sys.stderr)
        return 2
    for item in imported:
        print(f"  class {item.class_id:>5}  {item.label}  {item.added} views added"
              + (f", {item.already_there} there already" if item.already_there else ""))
    print(f"imported {len(imported)} items into '{store_dir}' from {archive_path}")
    return 0


# how many words each command takes after it: (fewest, most; None = any), and what it says when wrong
_WORDS = {"list": (0, 0, "list takes no label"), "teach": (1, 1, "teach needs the item's label"),
          "stop": (0, 1, "stop takes one label"), "rename": (2, 2, "rename needs the item's label and its new one"),
          "forget": (1, 1, "forget needs the item's label"), "review": (1, 1, "review needs the item's label"),
          "export": (0, None, ""), "import": (1, None, "import needs the archive")}


def main(args=None) -> None:
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(prog="quickseg_items", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=tuple(_WORDS))
    parser.add_argument("words", nargs="*", default=[], metavar="LABEL",
                        help="the item's name (teach, forget, review); its name and new name (rename); the items "
                             "to export; the archive and the items to import (default all)")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="how long to wait for the annotator's services (default 10 s)")
    parser.add_argument("--store", type=Path, default=None, metavar="DIR",
                        help="review, export, import: the item store (default $QUICKSEG_HOME/store, "
                             "~/.quickseg/store)")
    parser.add_argument("-o", "--output", type=Path, default=None, metavar="FILE",
                        help="review: the picture to write (default review_<label>.png here); export: the archive")
    parser.add_argument("--force", action="store_true", help="export: replace an archive of that name")
    parser.add_argument("--merge", action="store_true", help="import: add the views of an item this store has "
                                                             "already to it (else such an item is refused)")
    parser.add_argument("--restore", action="store_true", help="import: a backup put back, its class ids and "
                                                               "forgotten items kept (an empty store)")
    options = parser.parse_args(remove_ros_args(["quickseg_items"] + argv)[1:])
    command, words = options.command, options.words
    fewest, most, wrong = _WORDS[command]
    if len(words) < fewest or (most is not None and len(words) > most):
        parser.error(wrong if len(words) < fewest or command not in ("teach", "forget", "review")
                     else f"{command} takes one label")
    if command == "export" and options.output is None:
        parser.error("export needs -o FILE, the archive to write")
    if (options.merge or options.restore) and command != "import" or options.force and command != "export":
        parser.error("--merge and --restore go with import, --force with export")
    if options.merge and options.restore:
        parser.error("--merge and --restore do not go together: a restore keeps the archive's class ids")
    store_dir = options.store or data_home() / "store"
    if command == "review":
        sys.exit(review(words[0], store_dir, options.output))
    if command == "export":
        sys.exit(export_archive(words, store_dir, options.output, options.force))
    if command == "import":
        sys.exit(import_archive(Path(words[0]), words[1:], store_dir, options.merge, options.restore))
    label, new_label = (words + ["", ""])[:2]
    service, request = {
        "list": (ListItems, ListItems.Request()),
        "teach": (TeachItem, TeachItem.Request(label=label, start=True)),
        "stop": (TeachItem, TeachItem.Request(label=label, start=False)),
        "rename": (RenameItem, RenameItem.Request(label=label, new_label=new_label)),
        "forget": (ForgetItem, ForgetItem.Request(label=label)),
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
