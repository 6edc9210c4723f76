"""quickseg_score: how well the cell's detection server does on the team's own labelled totes.

Label a few of the cell's tote images in a labelling tool (CVAT, Label Studio, ...) with each
item's name as its category, export COCO instances JSON, and score the running server on them,
through the same service a grasp planner calls:

    quickseg_score totes.json                     images beside the file (or --images DIR)
    quickseg_score totes.json -o score/           also score.md, score.json, per_item_iou.png and
                                                  errors/*.png: the images answered worst
    quickseg_score totes.json --require-miou 80 --require-picks 90
                                                  exit 1 unless the mIoU and the share of picks on
                                                  the item asked for reach these (an acceptance gate)
    quickseg_score quickseg_ros/data/tote_scenes  a folder of this package's scenes (NNNN.jpg,
                                                  NNNN_inst.png, NNNN.json, as rendered_dev/clutter)

Each item is scored by name (the categories' names normalised as teach_item stores them): its
IoU over all images, its mask and box AP50, and where its pick lands. The picks: each item in
each image whose largest labelled instance shows 80 pixels or more is asked for, and the
server's best instance of it is picked at its pick point, which lands on the item, on another
item, on the tote, or is not found.

Exit status: 0 scored (and every --require met), 1 a --require not met or an image refused by
the server, 2 labels or images that cannot be read, or no server answering.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import rclpy
from rclpy.utilities import remove_ros_args

from quickseg_msgs.srv import DetectInstances

from ..ros_helpers import ShellService, prepare_dds
from .detect import add_request_options


def picture_name(index: int, name: str) -> str:
    """errors/<NNN>_<the image's file name, made safe>.png"""
    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in Path(name).stem)[:60]
    return f"{index:03d}_{stem or 'image'}.png"


def main(args=None) -> None:
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(prog="quickseg_score", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("labels", type=Path, help="COCO instances JSON, or a folder of this package's scenes")
    parser.add_argument("--images", type=Path, default=None, metavar="DIR",
                        help="where the JSON's file_name entries are (default: the JSON's own folder)")
    parser.add_argument("-o", "--output", type=Path, default=None, metavar="DIR",
                        help="write score.md, score.json, per_item_iou.png and errors/*.png here")
    parser.add_argument("--pictures", type=int, default=12, metavar="N",
                        help="with -o: error pictures of the N images answered worst (default 12, 0 = none)")
    parser.add_argument("--require-miou", type=float, default=None, metavar="P",
                        help="exit 1 unless the mIoU reaches P percent")
    parser.add_argument("--require-picks", type=float, default=None, metavar="P",
                        help="exit 1 unless P percent of the picks land on the item asked for")
    add_request_options(parser)
    options = parser.parse_args(remove_ros_args(["quickseg_score"] + argv)[1:])
    if options.pictures < 0:
        parser.error("--pictures must be 0 or more")
    for name in ("require_miou", "require_picks"):
        value = getattr(options, name)
        if value is not None and not 0 <= value <= 100:
            parser.error(f"--{name.replace('_', '-')} is a percentage, in [0, 100]: got {value:g}")
    import cv2
    import numpy as np

    from ..acceptance import (AnnotationError, AnswerScores, ServedInstance, error_picture, load_labelled,
                              report_markdown, strict_json)
    from ..child_eval import overlay
    from ..image_conversion import ImageConversionError, array_to_image_msg, image_msg_to_array
    from ..progress import Progress

    try:
        labelled = load_labelled(options.labels, options.images)
    except AnnotationError as error:
        print(f"quickseg_score: {error}", file=sys.stderr)
        sys.exit(2)
    for note in labelled.notes:
        print(f"note: {note}")
    if options.output is not None:
        try:
            (options.output / "errors").mkdir(parents=True, exist_ok=True)
        except OSError as error:
            print(f"quickseg_score: cannot write into '{options.output}': {error.strerror or error}", file=sys.stderr)
            sys.exit(2)
    prepare_dds()
    rclpy.init(args=["quickseg_score"] + argv)
    node = rclpy.create_node("quickseg_score")
    scores = AnswerScores()
    worst: list[tuple[float, int, np.ndarray]] = []  # (wrong pixel %, image index, its picture), worst first
    versions = set()
    served_ids: dict[str, int] = {}  # item label -> the server's class id, as answers show them
    try:
        server = ShellService(node, DetectInstances, "detect_instances", "quickseg_score", "detection_server",
                              options.timeout)
        progress = Progress("score", len(labelled.scenes), "images")
        for index, (name, scene) in enumerate(zip(labelled.names, labelled.scenes)):
            request = DetectInstances.Request(image=array_to_image_msg(scene.image, "rgb8"),
                                              min_score=options.min_score, camera_distance_m=options.distance)
            start = time.monotonic()
            reply = server.call(request, timeout=max(options.timeout, 60.0), about=f" for {name}")
            round_trip = 1000 * (time.monotonic() - start)
            if not reply.success:
                print(f"{name}: refused: {reply.message}")
                scores.refuse(name, reply.message)
                continue
            result = reply.result
            versions.add(result.model_version)
            served_ids.update({i.label: int(i.class_id) for i in result.instances})
            try:
                instance_labels = image_msg_to_array(result.instance_labels)
            except ImageConversionError as error:
                scores.refuse(name, f"its instance labels cannot be read: {error}")
                continue
            instances = [ServedInstance(i.label, float(i.score), int(i.instance_id), (int(i.pick_x), int(i.pick_y)))
                         for i in result.instances]
            codes = scores.add(name, scene, instance_labels, instances, round_trip, float(result.inference_ms))
            wrong = scores.images[-1]["wrong_percent"]
            if options.output is not None and options.pictures and (len(worst) < options.pictures
                                                                    or wrong > worst[-1][0]):
                class_labels = image_msg_to_array(result.class_labels)
                labels = {i.class_id: i.label for i in result.instances}
                # the truth drawn in the server's colours of its items; an item it never answered
                # gets an id of its own
                truth_ids = {label: served_ids.get(label, 1000 + k)
                             for k, label in enumerate(sorted(set(scene.instance_items.values())))}
                truth = overlay(scene.image, scene.class_map(truth_ids), {k: v for v, k in truth_ids.items()})
                answer = overlay(scene.image, class_labels, labels,
                                 [(i.class_id, (i.x, i.y, i.width, i.height)) for i in result.instances],
                                 [(i.pick_x, i.pick_y, i.pick_clearance_px) for i in result.instances])
                picture = np.hstack([truth, answer, error_picture(scene.image, codes)])
                worst = sorted(worst + [(wrong, index, picture)], key=lambda w: (-w[0], w[1]))[:options.pictures]
            progress.update(index + 1, f"{len(instances)} instances, {round_trip:.0f} ms")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    summary = scores.summary()
    summary["model_versions"] = sorted(versions)
    server_name = f"the detection server (model v{', v'.join(map(str, sorted(versions))) or ' none'})"
    report = report_markdown(summary, str(options.labels), server_name)
    print("\n" + report)
    status = 1 if summary["refused"] else 0
    for option, key, what in (("require_miou", "miou", "mIoU"), ("require_picks", "pick_on_item_percent",
                                                                  "picks on the item asked for")):
        wanted = getattr(options, option)
        if wanted is not None:
            value = summary[key]
            met = math.isfinite(value) and value >= wanted
            print(f"{'met' if met else 'NOT MET'}: {what} {value:.1f} % against the {wanted:g} % required")
            status = status if met else 1
    mixed = mixed_versions(versions)
    if mixed and (options.require_miou is not None or options.require_picks is not None):
        print(f"NOT MET: {mixed}")
        status = 1
    if options.output is not None:
        from ..plots import save_bars

        try:
            (options.output / "score.md").write_text(report)
            (options.output / "score.json").write_text(json.dumps(strict_json(summary), indent=1, allow_nan=False))
            items = sorted(summary["items"].items(), key=lambda kv: kv[1]["iou"])
            save_bars(options.output / "per_item_iou.png", [label for label, _ in items],
                      [item["iou"] for _, item in items], "IoU %", f"quickseg_score: {options.labels.name}")
            for wrong, index, picture in worst:
                path = options.output / "errors" / picture_name(index, labelled.names[index])
                if not cv2.imwrite(str(path), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
                    raise OSError(f"cannot write '{path}'")
        except OSError as error:
            print(f"quickseg_score: {error}", file=sys.stderr)
            sys.exit(2)
        print(f"wrote {options.output / 'score.md'}, score.json, per_item_iou.png and {len(worst)} error picture(s)")
    sys.exit(status)


def mixed_versions(versions) -> str:
    """Why a gate cannot pass on answers from several models ("" where they came from one)."""
    if len(versions) <= 1:
        return ""
    shown = ", ".join(f"v{v}" for v in sorted(versions))
    return (f"the answers came from {len(versions)} models ({shown}): the trainer wrote a checkpoint while "
            f"scoring. Pin one first (quickseg_models serve {max(versions)}), then score again")


if __name__ == "__main__":
    main()
