"""The tutor benchmark's scoring (bench/tutor_table3.py): exact answers on constructed masks."""
import numpy as np
import pytest

from quickseg_ros.tutor_eval import LabelledImage, MaskErrors, background_subtraction, score_masks


def square(y0, x0, size, shape=(40, 60)):
    mask = np.zeros(shape, bool)
    mask[y0:y0 + size, x0:x0 + size] = True
    return mask


def sample(mask, label="windex", camera="cam0"):
    return LabelledImage(np.zeros(mask.shape + (3,), np.uint8), mask, np.zeros(mask.shape + (3,), np.uint8), label,
                         camera)


def test_scores_and_errors_are_counted_per_item_and_camera_with_too_much_against_missed():
    truth_a, truth_b = square(5, 5, 10), square(20, 30, 10)  # 100 pixels each
    answers = {id(truth_a): (square(5, 5, 10) | square(5, 15, 10), (5, 5, 20, 10)),  # 100 right, 100 too much
               id(truth_b): (square(20, 30, 5), None)}  # 25 right, 75 missed, no box
    errors = MaskErrors()
    mask_miou, box_miou = score_masks([sample(truth_a, "windex", "cam0"), sample(truth_b, "duct_tape", "cam4")],
                                      lambda s: answers[id(s.mask)], errors)
    assert mask_miou == pytest.approx(100 * (0.5 + 0.25) / 2)
    assert box_miou == pytest.approx(100 * (0.5 + 0.0) / 2)  # a missing box scores 0
    assert errors.by("item") == pytest.approx({"duct_tape": 25.0, "windex": 50.0})
    assert errors.by("camera") == pytest.approx({"cam0": 50.0, "cam4": 25.0})
    assert errors.too_much_share() == pytest.approx(100 / 175)
    assert MaskErrors().too_much_share() == 0.0  # nothing wrong yet: no division by zero


def test_background_subtraction_finds_an_item_on_its_empty_platform():
    rng = np.random.default_rng(1)
    empty = np.clip(120 + rng.normal(0, 4, (80, 100, 3)), 0, 255).astype(np.uint8)
    image = empty.copy()
    image[20:50, 30:70] = (200, 40, 40)
    found = background_subtraction(image, empty)
    truth = np.zeros(found.shape, bool)
    truth[20:50, 30:70] = True
    assert (found & truth).sum() / (found | truth).sum() > 0.97  # its blur and opening round the corners
    assert not found[:15].any() and not found[55:].any()
