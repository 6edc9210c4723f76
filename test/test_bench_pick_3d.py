"""The 3D pick benchmark's made-up depth and its scoring, on constructed scenes with known answers."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import pick_3d  # noqa: E402

from quickseg_ros.child_eval import InstanceScene  # noqa: E402
from quickseg_ros.instance_detection import InstanceDetector  # noqa: E402
from quickseg_ros.pick_geometry import depth_in_metres  # noqa: E402

W, H = 160, 120


def looking_down_meta(item_z=0.012):
    """A camera 0.8 m above the world's origin looking straight down, a book lying flat under it."""
    return {"intrinsics": {"width": W, "height": H, "fx": 150.0, "fy": 150.0, "cx": 79.5, "cy": 59.5},
            "T_world_camera": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.8], [0, 0, 0, 1]],
            "tote": {"inner_floor_z_m": 0.012},
            "instances": [{"id": 1, "item": "book", "T_world_item": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, item_z],
                                                                     [0, 0, 0, 1]]}]}


def test_the_totes_made_up_depth_puts_each_item_s_top_face_where_its_pose_says():
    camera, planes = pick_3d.tote_planes(looking_down_meta(), {"book": [0.2, 0.1, 0.05]})
    labels = np.zeros((H, W), np.uint16)
    labels[30:90, 40:120] = 1
    depth = pick_3d.plane_depth(camera, planes, labels)
    np.testing.assert_allclose(depth[labels == 1], 0.8 - 0.062, atol=1e-9)  # its top, 5 cm above the floor
    np.testing.assert_allclose(depth[labels == 0], 0.8 - 0.012, atol=1e-9)  # the tote's floor
    for normal, _ in planes.values():
        np.testing.assert_allclose(normal, [0, 0, -1], atol=1e-12)  # facing the camera


def test_the_depth_camera_adds_noise_mixed_edges_and_holes_in_millimetres():
    rng = np.random.default_rng(0)
    true = np.full((H, W), 0.788)
    true[30:90, 40:120] = 0.738
    seen = pick_3d.as_a_depth_camera_sees_it(true, 1.5, rng)
    assert seen.dtype == np.uint16
    holes = seen == 0
    assert 0.05 < holes.mean() < 0.2
    assert holes[28:33, 38:122].mean() > 0.3  # along the 5 cm step, far more than elsewhere
    flat = seen[50:70, 60:100][seen[50:70, 60:100] > 0].astype(float)
    assert abs(flat.mean() - 738) < 0.5 and 1.0 < flat.std() < 2.5  # sigma 1.5 mm (plus rounding)


def test_on_a_perfect_mask_the_servers_pick_reads_the_surface_and_the_pick_pixels_normal_does_not():
    labels = np.zeros((H, W), np.uint16)
    labels[20:100, 30:130] = 1
    scene = InstanceScene(np.zeros((H, W, 3), np.uint8), labels, {1: "book"}, pixels_per_metre=150 / 0.8)
    probabilities = np.stack([labels == 0, labels == 1]).astype(np.float32)
    detector = InstanceDetector(lambda _image: probabilities, None, {1: "book"}, split="connected_components")
    meta = looking_down_meta()
    tilt = np.radians(15)  # the book leans 15 degrees about the world's x axis
    meta["instances"][0]["T_world_item"] = [[1, 0, 0, 0], [0, np.cos(tilt), -np.sin(tilt), 0],
                                            [0, np.sin(tilt), np.cos(tilt), 0.05], [0, 0, 0, 1]]
    geometry = [pick_3d.tote_planes(meta, {"book": [0.2, 0.1, 0.05]})]
    result = pick_3d.score_cell("constructed", detector, [scene], geometry, seed=0, picture=False)
    assert result["asked"] == 1
    for noise in pick_3d.NOISE_SIGMA_MM:
        server = result["summary"][f"child/{noise}/{pick_3d.METHODS[2]}"]
        naive = result["summary"][f"child/{noise}/{pick_3d.METHODS[0]}"]
        assert server["answered"] == 1 and server["position_mm_p50"] < 1.0 and server["normal_deg_p50"] < 3.0
        assert naive["normal_deg_p50"] > server["normal_deg_p50"]
        assert result["summary"][f"truth/{noise}/{pick_3d.METHODS[2]}"]["answered"] == 1
    lines = pick_3d.report_lines({"date": "d", "machine": "m", "cells": {"constructed": {
        **result, "images_seen": 10}}})
    assert any(line.startswith("| constructed | the child | sigma 1.5 mm | **robust plane") for line in lines)
    assert "| constructed | 10 images | 1 |" in "\n".join(lines)


def test_the_pick_pixels_own_depth_is_taken_from_the_nearest_valid_pixel():
    camera, planes = pick_3d.tote_planes(looking_down_meta(), {"book": [0.2, 0.1, 0.05]})
    depth = depth_in_metres(np.full((H, W), 700, np.uint16), "16UC1")
    depth[60, 80] = np.nan  # a hole at the pick: its neighbour's depth is taken
    position, normal = pick_3d.naive_pick(depth, (80, 60), camera)
    assert position[2] == pytest.approx(0.7) and normal == pytest.approx([0, 0, -1], abs=1e-6)
    assert pick_3d.naive_pick(np.full((H, W), np.nan, np.float32), (80, 60), camera) is None
