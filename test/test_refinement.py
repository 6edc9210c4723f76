"""GrabCut refinement of the tutor's mask, on constructed images whose true mask is known."""
import cv2
import numpy as np
import pytest

from quickseg_ros.fusion import mask_iou
from quickseg_ros.refinement import RefineConfig, refine_mask


def platform_with_disc(radius=50, centre=(160, 120), item=(200, 40, 30), seed=0):
    """A noisy grey platform with a red disc: the image and the disc's true mask."""
    rng = np.random.default_rng(seed)
    image = np.clip(rng.normal(120, 12, (240, 320, 3)), 0, 255).astype(np.uint8)
    truth = np.zeros((240, 320), np.uint8)
    cv2.circle(truth, centre, radius, 1, -1)
    image[truth > 0] = np.clip(rng.normal(item, 10, (int(truth.sum()), 3)), 0, 255).astype(np.uint8)
    return image, truth > 0


def disc_mask(radius, centre=(160, 120)):
    mask = np.zeros((240, 320), np.uint8)
    cv2.circle(mask, centre, radius, 1, -1)
    return mask > 0


def test_a_blurry_tutor_edge_moves_onto_the_item_edge():
    image, truth = platform_with_disc()
    for tutor in (disc_mask(60), disc_mask(42)):  # 10 px too large, 8 px too small
        refined = refine_mask(image, tutor)
        assert refined.dtype == bool and refined.shape == truth.shape
        assert mask_iou(refined, truth) > 0.97 > mask_iou(tutor, truth)


def test_the_edge_moves_only_within_the_band():
    image, truth = platform_with_disc(radius=50)
    tutor = disc_mask(20)  # 30 px inside the true edge, beyond a 5 px band
    refined = refine_mask(image, tutor, RefineConfig(band=5, min_agreement=0.0))
    assert refined.sum() <= disc_mask(26).sum()  # at most the band (and a pixel of rounding) outside the tutor
    assert refined[disc_mask(14)].all()  # the eroded core stays the item for sure


def test_an_empty_mask_comes_back_unchanged():
    image, _ = platform_with_disc()
    empty = np.zeros((240, 320), bool)
    np.testing.assert_array_equal(refine_mask(image, empty), empty)


def test_a_mask_with_no_platform_around_it_comes_back_unchanged():
    image, _ = platform_with_disc()
    everything = np.ones((240, 320), bool)
    everything[0, 0] = False  # not one pixel of sure platform once the band is drawn
    np.testing.assert_array_equal(refine_mask(image, everything), everything)


def test_a_refinement_that_disagrees_with_the_tutor_is_not_taken():
    image, truth = platform_with_disc()
    tutor = disc_mask(60)
    assert not np.array_equal(refine_mask(image, tutor, RefineConfig(min_agreement=0.0)), tutor)
    # any change at all counts as disagreement at min_agreement 1: the tutor's mask stays
    np.testing.assert_array_equal(refine_mask(image, tutor, RefineConfig(min_agreement=1.0)), tutor)


def test_bad_input_is_refused_with_the_reason():
    image, truth = platform_with_disc()
    with pytest.raises(ValueError, match="differ in size"):
        refine_mask(image, truth[:100])
    for bad in ({"band": 0}, {"iterations": 0}, {"min_agreement": 1.5}):
        with pytest.raises(ValueError, match="RefineConfig"):
            RefineConfig(**bad)


def test_the_refinement_of_a_frame_does_not_depend_on_what_ran_before():
    # live and bag replay must label a frame alike, whatever OpenCV's RNG did in between
    image, _ = platform_with_disc(item=(150, 110, 100))  # close colours: k-means' start matters
    tutor = disc_mask(58)
    first = refine_mask(image, tutor)
    cv2.setRNGSeed(1234)
    cv2.kmeans(np.random.default_rng(0).random((50, 2), np.float32), 3, None,
               (cv2.TERM_CRITERIA_MAX_ITER, 5, 0), 1, cv2.KMEANS_RANDOM_CENTERS)
    np.testing.assert_array_equal(refine_mask(image, tutor), first)
