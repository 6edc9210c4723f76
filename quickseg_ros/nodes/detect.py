"""quickseg_detect: ask the detection server from a shell, as a grasp planner would (what
`ros2 service call /detect_instances` would do on a full ROS 2 install; PyPI has no ros2 CLI).

    quickseg_detect tote.png                   every instance: label, score, box, pixels, pick point
    quickseg_detect tote.png --targets windex  only these items, by the names they were taught by
    quickseg_detect a.jpg b.jpg -o pictures/   also writes pictures/a_detections.png, ... (image | detections)
    quickseg_detect --camera                   the server's camera's latest frame (no picture)
    quickseg_detect --camera --fresh           a frame the camera takes after this command starts
                                               (the server waits up to its fresh_frame_wait_s)
    quickseg_detect tote.png --roi 100,40,440,400   only that rectangle: x, y, width, height
    quickseg_detect tote.png --depth tote_depth.png --camera-info cam0.yaml
                                               each pick in 3D too: depth registered to the image
                                               (16-bit PNG in mm, or .npy in metres) and the camera's
                                               calibration (camera_calibration_parsers YAML)

Exit status: 0 answered, 1 refused (the server's reason is printed), 2 no server answering or
an image, depth file or calibration that cannot be read.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import rclpy
from rclpy.utilities import remove_ros_args

from quickseg_msgs.srv import DetectInstances
from sensor_msgs.msg import RegionOfInterest
from std_msgs.msg import Header

from ..ros_helpers import ShellService, prepare_dds


def instance_table(result) -> str:
    """An InstanceArray's instances, one a line, by descending score as the server sends them."""
    if not result.instances:
        return "no instances"
    width = max(5, *(len(i.label) for i in result.instances))
    depth = any(i.pick_3d_valid or i.pick_3d_note for i in result.instances)  # the server had depth
    lines = [f"{'id':>3}  {'label':<{width}}  {'score':>5}  {'box x, y, w, h':>19}  {'pixels':>7}  "
             f"{'pick x, y':>9}  clearance px" + ("  pick x, y, z m          normal               flatness mm"
                                                 if depth else "")]
    for i in result.instances:
        box = f"{i.x}, {i.y}, {i.width}, {i.height}"
        line = (f"{i.instance_id:>3}  {i.label:<{width}}  {i.score:>5.2f}  {box:>19}  {i.visible_pixels:>7}  "
                f"{f'{i.pick_x}, {i.pick_y}':>9}  {i.pick_clearance_px:>12.1f}")
        if i.pick_3d_valid:
            p, n = i.pick_position, i.pick_normal
            line += (f"  {f'{p.x:.3f}, {p.y:.3f}, {p.z:.3f}':<23}  {f'{n.x:.2f}, {n.y:.2f}, {n.z:.2f}':<19}  "
                     f"{1000 * i.pick_flatness_m:>11.1f}")
        elif depth:
            line += f"  no 3D pick: {i.pick_3d_note}"
        lines.append(line)
    return "\n".join(lines)


def read_depth(path: Path):
    """A depth image file as (array, encoding): a 16-bit PNG in millimetres (16UC1), or a .npy of
    metres (32FC1); ValueError with the reason where it is neither."""
    import cv2
    import numpy as np

    if path.suffix.lower() == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise ValueError(f"cannot read depth from '{path}': {error}") from None
        if depth.ndim != 2 or depth.dtype.kind != "f":
            raise ValueError(f"'{path}' holds {depth.dtype} of shape {depth.shape}, not one channel of metres")
        return depth.astype(np.float32), "32FC1"
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.ndim != 2 or depth.dtype != np.uint16:
        raise ValueError(f"'{path}' is not a one-channel 16-bit image of millimetres (or a .npy of metres)")
    return depth, "16UC1"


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


def add_request_options(parser: argparse.ArgumentParser) -> None:
    """--min-score, --distance and --timeout: how the shell tools that ask detect_instances
    (quickseg_detect, quickseg_score) fill their requests and wait for the server."""
    parser.add_argument("--min-score", type=float, default=0.0, metavar="S",
                        help="drop instances below it, in [0, 1] (min_score; default 0: every instance)")
    parser.add_argument("--distance", type=float, default=0.0, metavar="M",
                        help="the camera's distance to the items in metres (camera_distance_m; 0 = the server's)")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="how long to wait for the server's service (default 10 s)")


def main(args=None) -> None:
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(prog="quickseg_detect", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("images", nargs="*", type=Path, help="image files (any OpenCV reads: PNG, JPEG, ...)")
    parser.add_argument("--camera", action="store_true", help="no image: the server's camera's latest frame")
    parser.add_argument("--fresh", action="store_true",
                        help="with --camera: a frame stamped after this command starts (frame_not_before)")
    parser.add_argument("--targets", default="", metavar="LABELS", help="only these items, comma-separated")
    parser.add_argument("--depth", nargs="+", type=Path, default=[], metavar="FILE",
                        help="depth registered to each image, in order (16-bit PNG in mm, or .npy in metres)")
    parser.add_argument("--camera-info", type=Path, default=None, metavar="YAML",
                        help="the camera's calibration for --depth (camera_calibration_parsers YAML)")
    parser.add_argument("--roi", default="", metavar="X,Y,W,H",
                        help="only this rectangle of the image, in pixels (roi; default the server's region)")
    parser.add_argument("-o", "--output", type=Path, default=None, metavar="DIR",
                        help="write <image>_detections.png for each image file here")
    add_request_options(parser)
    options = parser.parse_args(remove_ros_args(["quickseg_detect"] + argv)[1:])
    if bool(options.images) == options.camera:
        parser.error("give image files or --camera (not both)")
    if options.fresh and not options.camera:
        parser.error("--fresh goes with --camera (an image file is as fresh as it is)")
    roi = RegionOfInterest()
    if options.roi:
        try:
            values = [int(v) for v in options.roi.split(",")]
        except ValueError:
            values = []
        if len(values) != 4 or min(values) < 0:
            parser.error(f"--roi takes x,y,width,height: four whole numbers of pixels, got '{options.roi}'")
        roi.x_offset, roi.y_offset, roi.width, roi.height = values
    if options.depth and len(options.depth) != len(options.images):
        parser.error(f"--depth gives {len(options.depth)} file(s) for {len(options.images)} image(s): one for each")
    if bool(options.depth) != (options.camera_info is not None):
        parser.error("--depth and --camera-info go together")
    from ..image_conversion import array_to_image_msg

    camera_info = None
    if options.camera_info is not None:
        from ..calibration import CalibrationError, load_calibration
        from ..ros_helpers import camera_info_msg

        try:
            calibration = load_calibration(options.camera_info)
        except CalibrationError as error:
            print(f"quickseg_detect: {error}", file=sys.stderr)
            sys.exit(2)
        camera_info = camera_info_msg(calibration, calibration.width, calibration.height, Header())

    requests = []  # (name, its image or None, the request)
    targets = [t for t in options.targets.split(",") if t.strip()]
    for index, path in enumerate(options.images or [None]):
        image = None
        if path is not None:
            image = read_image(path)
            if image is None:
                print(f"quickseg_detect: cannot read an image from '{path}'", file=sys.stderr)
                sys.exit(2)
        request = DetectInstances.Request(target_labels=targets, min_score=options.min_score,
                                          camera_distance_m=options.distance, roi=roi)
        if image is not None:
            request.image = array_to_image_msg(image, "rgb8")
        if options.depth:
            try:
                request.depth = array_to_image_msg(*read_depth(options.depth[index]))
            except ValueError as error:
                print(f"quickseg_detect: {error}", file=sys.stderr)
                sys.exit(2)
            request.camera_info = camera_info
        requests.append((str(path) if path else "the camera's latest frame", image, request))
    if options.output is not None:
        options.output.mkdir(parents=True, exist_ok=True)
    prepare_dds()
    rclpy.init(args=["quickseg_detect"] + argv)
    node = rclpy.create_node("quickseg_detect")
    status = 0
    if options.fresh:  # stamped on the graph's clock, as the camera stamps its frames
        for _, _, request in requests:
            request.frame_not_before = node.get_clock().now().to_msg()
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
