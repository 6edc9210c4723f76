"""Conversions between the engine's plain data and quickseg_msgs messages (ROS side only)."""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, Vector3
from quickseg_msgs.msg import AnnotatedImage, Instance, InstanceArray, TrainingScene

from ..image_conversion import array_to_image_msg, image_msg_to_array, to_rgb
from ..item_store import AnnotatedRecord


def stamp_seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def record_key(camera: str, stamp: float) -> tuple[str, int]:
    """Identifies one annotated frame whether it came from the store or from a message."""
    return camera, int(round(stamp * 1e6))


def annotated_image_msg(record: AnnotatedRecord, header, mask_priority: float, box_priority: float,
                        box_score: float | None = None) -> AnnotatedImage:
    msg = AnnotatedImage()
    msg.header = header
    msg.camera, msg.label, msg.class_id = record.camera, record.label, record.class_id
    msg.image = array_to_image_msg(record.image, "rgb8", header)
    msg.mask = array_to_image_msg(record.mask, "mono8", header)
    msg.mask_box, msg.tutor_box, msg.final_box = list(record.mask_box), list(record.tutor_box), list(record.final_box)
    msg.fusion_rule = record.fusion_rule
    msg.mask_priority, msg.box_priority = float(mask_priority), float(box_priority)
    msg.mask_score, msg.box_score = float(record.mask_score), float(record.box_score)
    return msg


def annotated_image_arrays(msg: AnnotatedImage, max_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """(RGB image, mask uint8) of an AnnotatedImage; raises ImageConversionError if malformed."""
    image = to_rgb(image_msg_to_array(msg.image, max_pixels), msg.image.encoding)
    mask = image_msg_to_array(msg.mask, max_pixels)
    if mask.ndim != 2 or mask.shape != image.shape[:2]:
        from ..image_conversion import ImageConversionError

        raise ImageConversionError(f"mask {mask.shape} does not match image {image.shape[:2]}")
    return image, mask


def training_scene_msg(image: np.ndarray, class_labels: np.ndarray, grid_size: int, header) -> TrainingScene:
    msg = TrainingScene()
    msg.header = header
    msg.image = array_to_image_msg(image, "rgb8", header)
    msg.class_labels = array_to_image_msg(class_labels.astype(np.uint16), "16UC1", header)
    msg.grid_size = int(grid_size)
    msg.class_ids = [int(c) for c in np.unique(class_labels) if c]
    return msg


def instance_array_msg(detection, header, model_version: int, surfaces=None) -> InstanceArray:
    """``surfaces``: pick_geometry.surface_picks of the detection's instances, where it had depth."""
    msg = InstanceArray()
    msg.header = header
    for index, found in enumerate(detection.instances):
        x, y, w, h = found.box
        instance = Instance(class_id=found.class_id, label=found.label, instance_id=found.instance_id,
                            score=float(found.score), x=int(x), y=int(y), width=int(w), height=int(h),
                            visible_pixels=int(found.pixels), pick_x=int(found.pick[0]),
                            pick_y=int(found.pick[1]), pick_clearance_px=float(found.pick_clearance))
        if surfaces is not None:
            surface, instance.pick_3d_note = surfaces[index]
            if surface is not None:
                instance.pick_3d_valid = True
                instance.pick_position = Point(x=surface.position[0], y=surface.position[1], z=surface.position[2])
                instance.pick_normal = Vector3(x=surface.normal[0], y=surface.normal[1], z=surface.normal[2])
                instance.pick_clearance_m, instance.pick_flatness_m = surface.clearance_m, surface.flatness_m
        msg.instances.append(instance)
    msg.class_labels = array_to_image_msg(detection.class_labels, "16UC1", header)
    msg.instance_labels = array_to_image_msg(detection.instance_labels, "16UC1", header)
    msg.model_version = int(model_version)
    msg.inference_ms = float(detection.inference_ms)
    return msg


def rgb_from_msg(msg, max_pixels: int) -> np.ndarray:
    """RGB pixels of a colour (rgb8, bgr8) or mono8 sensor_msgs/Image; ImageConversionError if not."""
    return to_rgb(image_msg_to_array(msg, max_pixels), msg.encoding)
