"""Mask/box fusion by priorities and the quality gate, on constructed cases with exact answers."""
import numpy as np
import pytest

from quickseg_ros.fusion import (GateConfig, best_tutor_box, box_iou, fuse, intersect, mask_box, mask_iou,
                                 quality_gate)


def mask_with(*rects, shape=(20, 30)):
    mask = np.zeros(shape, np.uint8)
    for x, y, w, h in rects:
        mask[y:y + h, x:x + w] = 1
    return mask


# mask pixels cover columns 4..13, rows 2..9 -> box_m = (4, 2, 10, 8)
MASK = mask_with((4, 2, 10, 8))
TUTOR = (8, 5, 12, 10)  # columns 8..19, rows 5..14


def test_box_helpers():
    assert mask_box(MASK) == (4, 2, 10, 8)
    assert mask_box(np.zeros((5, 5), np.uint8)) is None
    assert intersect((4, 2, 10, 8), TUTOR) == (8, 5, 6, 5)
    assert intersect((0, 0, 2, 2), (2, 0, 2, 2)) is None  # touching edges share no pixel
    assert box_iou((0, 0, 2, 2), (0, 0, 2, 2)) == 1.0
    assert box_iou((0, 0, 2, 2), (1, 0, 2, 2)) == pytest.approx(2 / 6)
    assert mask_iou(MASK, mask_with((4, 2, 5, 8))) == pytest.approx(40 / 80)
    assert mask_iou(MASK * 255, MASK > 0) == 1.0  # any non-zero pixel is inside
    assert mask_iou(np.zeros((5, 5)), np.zeros((5, 5))) == 1.0


def test_box_priority_higher_gives_the_tutor_box_and_clips_the_mask_to_it():
    fused = fuse(MASK, TUTOR, mask_priority=0.0, box_priority=1.0)
    assert (fused.rule, fused.final_box, fused.mask_box, fused.tutor_box) == ("box_b", TUTOR, (4, 2, 10, 8), TUTOR)
    np.testing.assert_array_equal(fused.mask, mask_with((8, 5, 6, 5)) * 255)


def test_equal_priorities_give_the_intersection():
    fused = fuse(MASK, TUTOR, mask_priority=1.0, box_priority=1.0)
    assert (fused.rule, fused.final_box) == ("intersection", (8, 5, 6, 5))
    np.testing.assert_array_equal(fused.mask, mask_with((8, 5, 6, 5)) * 255)
    assert fused.mask.dtype == np.uint8 and set(np.unique(fused.mask)) == {0, 255}


def test_mask_priority_higher_gives_the_mask_box_and_keeps_the_mask():
    fused = fuse(MASK, TUTOR, mask_priority=2.0, box_priority=1.0)
    assert (fused.rule, fused.final_box) == ("box_m", (4, 2, 10, 8))
    np.testing.assert_array_equal(fused.mask, MASK * 255)


@pytest.mark.parametrize("p_m, p_b, rule, final", [(0, 1, "box_b", TUTOR), (1, 1, "intersection", None),
                                                   (2, 1, "box_m", None)])
def test_empty_mask(p_m, p_b, rule, final):
    fused = fuse(np.zeros((20, 30), np.uint8), TUTOR, p_m, p_b)
    assert (fused.rule, fused.mask_box, fused.final_box) == (rule, None, final)
    assert not fused.mask.any()
    assert quality_gate(fused, 0.9) == "empty mask: the tutor found no item"


@pytest.mark.parametrize("p_m, p_b, final", [(0, 1, None), (1, 1, None), (2, 1, (4, 2, 10, 8))])
def test_no_tutor_box(p_m, p_b, final):
    fused = fuse(MASK, None, p_m, p_b)
    assert (fused.tutor_box, fused.final_box) == (None, final)
    if final is None:
        assert not fused.mask.any()
        assert quality_gate(fused, 0.9, GateConfig(min_pixels=10)).startswith("no tutor box")
    else:
        assert quality_gate(fused, 0.9, GateConfig(min_pixels=10)) is None


def test_disjoint_boxes_with_equal_priorities_give_nothing():
    fused = fuse(MASK, (20, 12, 5, 5), 1.0, 1.0)
    assert fused.final_box is None and not fused.mask.any()
    assert quality_gate(fused, 0.9) == "mask box and tutor box do not overlap (rule intersection)"


def test_tutor_box_is_clipped_to_the_image():
    fused = fuse(MASK, (-5, -5, 100, 100), 0.0, 1.0)
    assert fused.tutor_box == (0, 0, 30, 20) and fused.final_box == (0, 0, 30, 20)


def test_quality_gate_reasons():
    config = GateConfig(min_pixels=10, max_area_fraction=0.5, min_box_agreement=0.5, min_mask_score=0.5)
    good = fuse(MASK, (4, 2, 10, 9), 1.0, 1.0)
    assert quality_gate(good, 0.9, config) is None
    assert quality_gate(fuse(mask_with((0, 0, 3, 3)), (0, 0, 3, 3), 1, 1), 0.9, config) == \
        "mask too small: 9 pixels < 10"
    assert quality_gate(fuse(mask_with((0, 0, 30, 12)), (0, 0, 30, 12), 1, 1), 0.9, config) == \
        "mask covers 60% of the frame (> 50%)"
    assert quality_gate(fuse(MASK, (4, 2, 3, 8), 2, 1), 0.9, config) == "mask and box disagree: IoU 0.30 < 0.50"
    assert quality_gate(good, 0.3, config) == "tutor unsure: mask score 0.30 < 0.50"


@pytest.mark.parametrize("field, value", [("min_pixels", -1), ("max_area_fraction", 0.0), ("max_area_fraction", 1.5),
                                          ("min_box_agreement", -0.1), ("min_mask_score", 2.0)])
def test_a_gate_that_could_never_or_always_pass_is_refused_with_the_ranges(field, value):
    with pytest.raises(ValueError, match=r"GateConfig: min_pixels must be >= 0, max_area_fraction in \(0, 1\]"):
        GateConfig(**{field: value})
    GateConfig(min_pixels=0, max_area_fraction=1.0, min_box_agreement=0.0, min_mask_score=1.0)  # the ends pass


def test_best_tutor_box_prefers_overlap_with_the_mask():
    boxes, scores = [(20, 10, 5, 5), (4, 2, 10, 8)], [0.9, 0.6]
    assert best_tutor_box(boxes, scores, MASK) == ((4, 2, 10, 8), 0.6)
    assert best_tutor_box(boxes, scores, np.zeros_like(MASK)) == ((20, 10, 5, 5), 0.9)
    assert best_tutor_box([], [], MASK) == (None, 0.0)


def test_an_item_the_box_head_sees_as_parts_gets_the_box_around_them():
    parts = [(4 + 2 * k, 2, 2, 8) for k in range(5)]  # five slices of the item, IoU 0.2 each
    boxes, scores = parts + [(20, 10, 5, 5)], [0.5, 0.7, 0.6, 0.5, 0.4, 0.9]  # and one box elsewhere
    assert best_tutor_box(boxes, scores, MASK) == ((4, 2, 10, 8), 0.7)
    config = GateConfig(min_pixels=10)
    assert quality_gate(fuse(MASK, best_tutor_box(boxes, scores, MASK)[0], 2, 1), 0.9, config) is None
    assert quality_gate(fuse(MASK, parts[1], 2, 1), 0.9, config) == "mask and box disagree: IoU 0.20 < 0.30"
    # a box that reaches out of the item would make the enclosing box worse: the best one stays
    assert best_tutor_box([(4, 2, 10, 8), (12, 0, 10, 10)], [0.6, 0.8], MASK) == ((4, 2, 10, 8), 0.6)
