"""quickseg_detect: ask the detection server from a shell, as a grasp planner would (what
`ros2 service call /detect_instances` would do on a full ROS 2 install; PyPI has no ros2 CLI).

    quickseg_detect tote.png                   every instance: label, score, box, pixels, pick point
    quickseg_detect tote.png --targets windex  only these items, by the names they were taught by
    quickseg_detect a.jpg b.jpg -o pictures/   also writes pictures/a_detections.png, ... (image | detections)
    quickseg_detect --camera                   the server's camera's latest frame (no picture)

Exit status: 0 answered, 1 refused (the server's reason is printed), 2 no server answering or
an image that cannot be read.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import rclpy
from rclpy.utilities import remove_ros_args

from quickseg_msgs.srv import DetectInstances

from ..ros_helpers import ShellService, prepare_dds


def instance_table(result) -> str:
    """An InstanceArray's instances, one a line, by descending score as the server sends them."""
    if not result.instances:
        return "no instances"
    width = max(5, *(len(i.label) for i in result.instances))
    lines = [f"{'id':>3}  {'label':<{width}}  {'score':>5}  {'box x, y, w, h':>19}  {'pixels':>7}  "
             f"{'pick x, y':>9}  clearance px"]
    for i in result.instances:
        box = f"{i.x}, {i.y}, {i.width}, {i.height}"
        lines.append(f"{i.instance_id:>3}  {i.label:<{width}}  {i.score:>5.2f}  {box:>19}  {i.visible_pixels:>7}  "
                     f"{f'{i.pick_x}, {i.pick_y}':>9}  {i.pick_clearance_px:>12.1f}")
    return "\n".join(lines)


def read_image(path: Path):
    """RGB pixels of an image file, or None where OpenCV cannot read it."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if image is None else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def write_picture(path: Path, image, result) -> bool:
    """The image beside its detections (class labels tinted, boxes, pick points)."""
    import cv2
    import numpy as np

    from ..child_eval import overlay
    from ..image_conversion import image_msg_to_array

    class_map = image_msg_to_array(result.class_labels)
    labels = {i.class_id: i.label for i in result.instances}
    drawn = overlay(image, class_map, labels, [(i.class_id, (i.x, i.y, i.width, i.height)) for i in result.instances],
                    [(i.pick_x, i.pick_y, i.pick_clearance_px) for i in result.instances])
    return bool(cv2.imwrite(str(path), cv2.cvtColor(np.hstack([image, drawn]), cv2.COLOR_RGB2BGR)))


def main(args=None) -> None:
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(prog="quickseg_detect", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("images", nargs="*", type=Path, help="image files (any OpenCV reads: PNG, JPEG, ...)")
    parser.add_argument("--camera", action="store_true", help="no image: the server's camera's latest frame")
    parser.add_argument("--targets", default="", metavar="LABELS", help="only these items, comma-separated")
    parser.add_argument("--min-score", type=float, default=0.0, metavar="S", help="drop instances below it, in [0, 1]")
    parser.add_argument("--distance", type=float, default=0.0, metavar="M",
                        help="the camera's distance to the items in metres (camera_distance_m; 0 = the server's)")
    parser.add_argument("-o", "--output", type=Path, default=None, metavar="DIR",
                        help="write <image>_detections.png for each image file here")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="how long to wait for the server's service (default 10 s)")
    options = parser.parse_args(remove_ros_args(["quickseg_detect"] + argv)[1:])
    if bool(options.images) == options.camera:
        parser.error("give image files or --camera (not both)")
    from ..image_conversion import array_to_image_msg

    requests = []  # (name, its image or None, the request)
    targets = [t for t in options.targets.split(",") if t.strip()]
    for path in options.images or [None]:
        image = None
        if path is not None:
            image = read_image(path)
            if image is None:
                print(f"quickseg_detect: cannot read an image from '{path}'", file=sys.stderr)
                sys.exit(2)
        request = DetectInstances.Request(target_labels=targets, min_score=options.min_score,
                                          camera_distance_m=options.distance)
        if image is not None:
            request.image = array_to_image_msg(image, "rgb8")
        requests.append((str(path) if path else "the camera's latest frame", image, request))
    if options.output is not None:
        options.output.mkdir(parents=True, exist_ok=True)
    prepare_dds()
    rclpy.init(args=["quickseg_detect"] + argv)
    node = rclpy.create_node("quickseg_detect")
    status = 0
    try:
        server = ShellService(node, DetectInstances, "detect_instances", "quickseg_detect", "detection_server",
                              options.timeout)
        for name, image, request in requests:
            reply = server.call(request, timeout=max(options.timeout, 60.0), about=f" for {name}")
            if not reply.success:
                print(f"{name}: refused: {reply.message}")
                status = 1
                continue
            result = reply.result
            count = len(result.instances)
            print(f"{name}: model v{result.model_version}, {count} instance{'' if count == 1 else 's'}, "
                  f"{result.inference_ms:.0f} ms ({reply.message})")
            print(instance_table(result))
            if options.output is not None and image is not None:
                picture = options.output / f"{Path(name).stem}_detections.png"
                if not write_picture(picture, image, result):
                    print(f"quickseg_detect: cannot write '{picture}'", file=sys.stderr)
                    sys.exit(2)
                print(f"wrote {picture}")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(status)


if __name__ == "__main__":
    main()
