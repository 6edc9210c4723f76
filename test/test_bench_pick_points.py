"""The pick-point benchmark's scoring, on constructed scenes whose answers are known."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import pick_points  # noqa: E402

from quickseg_ros.child_eval import InstanceScene  # noqa: E402
from quickseg_ros.instance_detection import InstanceDetector  # noqa: E402


def l_and_square_scene() -> InstanceScene:
    """An L-shaped windex (its centroid and box centre lie off it, on the tote) and a square
    duct tape beside it, 1000 pixels per metre (a 10 mm cup is 10 pixels, a 15 mm one 15)."""
    labels = np.zeros((80, 120), np.uint16)
    labels[5:75, 5:20] = 1
    labels[60:75, 5:60] = 1
    labels[10:60, 70:115] = 2  # 50 rows x 45 columns: column 92 is 23 pixels from the columns beside it
    image = np.zeros((80, 120, 3), np.uint8)
    return InstanceScene(image, labels, {1: "windex", 2: "duct_tape"}, pixels_per_metre=1000.0)


def test_a_pick_is_scored_by_the_true_instance_under_it_and_the_room_around_it():
    scene = l_and_square_scene()
    clearances = pick_points.true_clearances(scene)
    assert clearances[35, 92] == pytest.approx(23.0) and clearances[0, 0] == 0.0
    radii = [10.0, 15.0]
    assert pick_points.outcome(scene, clearances, "duct_tape", (92, 35), radii) == [
        "on the item", "with a 10 mm cup", "with a 15 mm cup"]
    assert pick_points.outcome(scene, clearances, "duct_tape", (72, 35), radii) == ["on the item"]  # 3 px to an edge
    assert pick_points.outcome(scene, clearances, "windex", (92, 35), radii) == ["on another item"]
    assert pick_points.outcome(scene, clearances, "windex", (40, 30), radii) == ["on the tote"]
    assert pick_points.outcome(scene, clearances, "windex", None, radii) == ["nothing found"]


def test_a_perfect_child_picks_every_item_by_its_pick_point_while_the_ls_centroid_falls_off_it():
    scene = l_and_square_scene()
    probabilities = np.zeros((3, 80, 120), np.float32)
    for class_id in range(3):
        probabilities[class_id][scene.instance_labels == class_id] = 1.0
    detector = InstanceDetector(lambda _image: probabilities, None, {1: "windex", 2: "duct_tape"},
                                split="connected_components")
    result = pick_points.score_cell("constructed", detector, [scene], pictures=0)
    assert result["asked"] == 2 and result["instances"] == result["instances_on_own_item"] == 2
    assert result["median_pixels_found"] == (1650 + 2250) / 2
    # both instances score 1 (the mean of a probability of 1): every threshold keeps both picks
    assert result["by_min_score"]["0.9"] == {"on the item": 2, "on another item": 0, "on the tote": 0}
    child, truth = result["counts"]["child/pick point"], result["counts"]["truth/pick point"]
    assert child == truth and child["on the item"] == 2 and child["with a 15 mm cup"] == 1
    centroid = result["counts"]["child/mask centroid"]
    assert (centroid["on the item"], centroid["on the tote"]) == (1, 1), "the L's centroid lies on the tote"
    assert result["counts"]["child/box centre"]["on the tote"] == 1
    lines = pick_points.report_lines({"date": "d", "machine": "m", "cells": {"constructed": {
        **result, "images_seen": 10, "input": [120, 80]}}})
    assert "| constructed | the child | mask centroid | 50.0 | 50.0 | 50.0 | 0.0 | 50.0 | 0.0 |" in lines
    assert "| constructed | 0.9 | 100.0 | 0.0 | 0.0 | 0.0 | 100.0 |" in lines


@pytest.mark.parametrize("argv,reason", [(["--cells", "tote"], "--cells takes"), (["--images", "5"], "at least 100")])
def test_bad_arguments_are_refused_before_any_training(argv, reason, capsys):
    with pytest.raises(SystemExit) as stop:
        pick_points.main(argv)
    assert stop.value.code == 2 and reason in capsys.readouterr().err
