"""Instances from class labels and boxes: shared pixels go to one instance, misses are kept."""
import cv2
import numpy as np
import pytest

from quickseg_ros.child import region_input_size
from quickseg_ros.instance_detection import (InstanceDetector, boxes_per_tile, check_region, connected_pieces,
                                          masked_mosaic, most_likely_class, pick_point, placed_in_frame, shelf_pack,
                                          split_class_pieces)


def split_class_mask(class_mask, boxes, scores, min_pixels):
    """split_class_pieces with each instance as a whole-frame mask: (mask, score)."""
    return [(piece.full_mask(class_mask.shape), piece.score)
            for piece in split_class_pieces(class_mask, boxes, scores, min_pixels)]


def test_two_touching_items_of_one_class_become_two_instances():
    mask = np.zeros((20, 40), bool)
    mask[5:15, 2:12] = True
    mask[5:15, 12:22] = True  # touching: one connected blob
    boxes = np.array([[2, 5, 10, 10], [12, 5, 10, 10]])
    instances = split_class_mask(mask, boxes, np.array([0.9, 0.8]), min_pixels=5)
    assert [int(m.sum()) for m, _ in instances] == [100, 100]
    assert instances[0][0][5:15, 2:12].all() and instances[1][0][5:15, 12:22].all()


def test_pixels_shared_by_overlapping_boxes_go_to_the_nearest_centre():
    mask = np.zeros((20, 40), bool)
    mask[5:15, 2:22] = True
    boxes = np.array([[2, 5, 12, 10], [10, 5, 12, 10]])  # overlap on columns 10..13
    (a, _), (b, _) = split_class_mask(mask, boxes, np.array([0.9, 0.9]), min_pixels=5)
    assert not np.logical_and(a, b).any() and int(a.sum() + b.sum()) == int(mask.sum())
    assert a[:, 10:12].any() and b[:, 12:14].any()  # the overlap is split at the midpoint


def test_mask_pixels_outside_every_box_form_their_own_instance():
    mask = np.zeros((20, 40), bool)
    mask[2:8, 2:8] = True
    mask[10:18, 25:35] = True  # the tutor found no box here
    instances = split_class_mask(mask, np.array([[2, 2, 6, 6]]), np.array([0.8]), min_pixels=5)
    assert [int(m.sum()) for m, _ in instances] == [36, 80]
    assert instances[1][1] < instances[0][1]


def colour_tutor(scores_by_colour: dict[tuple[int, int, int], float], calls: list):
    """A perfect tutor for painted test images: one box around each non-black colour it is
    shown, wherever the mosaic put it, scored by colour."""
    def find_boxes(images):
        calls.append([image.shape for image in images])
        results = []
        for image in images:
            boxes, scores = [], []
            for colour, score in scores_by_colour.items():
                ys, xs = np.nonzero((image == colour).all(axis=2))
                if len(xs):
                    boxes.append([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1])
                    scores.append(score)
            results.append((np.array(boxes, float).reshape(-1, 4), np.array(scores, float)))
        return results
    return find_boxes


def test_detector_uses_one_tutor_pass_for_all_classes_and_filters_labels():
    image = np.full((30, 60, 3), 200, np.uint8)
    image[5:15, 5:15], image[5:15, 15:25], image[18:28, 35:50] = (255, 0, 0), (0, 255, 0), (0, 0, 255)
    probabilities = np.zeros((3, 30, 60), np.float32)
    probabilities[0] = 1.0
    probabilities[1, 5:15, 5:25], probabilities[0, 5:15, 5:25] = 0.9, 0.1  # two touching class-1 items
    probabilities[2, 18:28, 35:50], probabilities[0, 18:28, 35:50] = 0.8, 0.2
    calls = []
    tutor = colour_tutor({(255, 0, 0): 0.9, (0, 255, 0): 0.7, (0, 0, 255): 0.95}, calls)
    detector = InstanceDetector(lambda _image: probabilities, tutor, {1: "windex", 2: "duct_tape"}, min_pixels=10)
    detection = detector.detect(image)
    assert len(calls) == 1 and len(calls[0]) == 1, "one tutor call on one mosaic for every class present"
    # by descending score = box score x mean class probability: 0.81, 0.76, 0.63
    assert [(i.label, i.box, i.pixels) for i in detection.instances] == [
        ("windex", (5, 5, 10, 10), 100), ("duct_tape", (35, 18, 15, 10), 150), ("windex", (15, 5, 10, 10), 100)]
    assert np.allclose([i.score for i in detection.instances], [0.81, 0.76, 0.63], atol=1e-5)
    ids = {i.instance_id for i in detection.instances}
    assert ids == {1, 2, 3} and set(np.unique(detection.instance_labels)) == {0, 1, 2, 3}
    assert set(np.unique(detection.class_labels)) == {0, 1, 2}
    only = detector.detect(image, target_labels=["windex"], min_score=0.65)
    assert [i.label for i in only.instances] == ["windex"] and len(calls) == 2


def test_detector_working_at_the_networks_size_returns_labels_at_the_images_size():
    image = np.full((40, 80, 3), 200, np.uint8)
    image[10:20, 8:28] = (255, 0, 0)
    probabilities = np.zeros((2, 20, 40), np.float32)  # the child's output at half the image's size
    probabilities[0] = 1.0
    probabilities[1, 5:10, 4:14], probabilities[0, 5:10, 4:14] = 0.9, 0.1
    calls = []
    detection = InstanceDetector(lambda _image: probabilities, colour_tutor({(255, 0, 0): 0.8}, calls), {1: "windex"},
                                 min_pixels=40).detect(image)
    assert calls == [[(128, 64, 3)]], "the tutor sees the mosaic of the working size, padded to its stride " \
        "across and to the detector's height step (128) down"
    assert detection.class_labels.shape == detection.instance_labels.shape == (40, 80)
    (found,) = detection.instances
    assert (found.label, found.box, found.pixels) == ("windex", (8, 10, 20, 10), 200)
    assert (detection.instance_labels == found.instance_id).sum() == 200
    assert set(np.unique(detection.class_labels)) == {0, 1}


def test_shelf_pack_places_regions_apart_tallest_first():
    corners, height = shelf_pack([(10, 5), (20, 12), (30, 8), (25, 3)], width=64, gap=4)
    # tallest first: (20, 12) at 0, (30, 8) after it, (10, 5) no longer fits the first shelf
    assert corners == [(0, 16), (0, 0), (24, 0), (14, 16)] and height == 21
    with pytest.raises(ValueError, match="does not fit"):
        shelf_pack([(65, 1)], width=64, gap=4)
    assert shelf_pack([], width=64, gap=4) == ([], 0)


def test_mosaic_holds_each_class_masked_and_boxes_come_back_to_image_coordinates():
    rng = np.random.default_rng(0)
    image = rng.integers(1, 255, (48, 64, 3), dtype=np.uint8)
    a = np.zeros((48, 64), bool)
    a[30:40, 40:60] = True
    b = np.zeros((48, 64), bool)
    b[2:10, 3:9] = True
    b[20:22, 3:5] = True
    mosaic, tiles = masked_mosaic(image, [a, b], [1, 2], margin=1, gap=8)
    assert mosaic.shape == (32, 64, 3)
    ta, tb = tiles
    assert (ta.class_id, ta.x, ta.y, ta.width, ta.height) == (1, 39, 29, 22, 12)
    assert (tb.class_id, tb.x, tb.y, tb.width, tb.height) == (2, 2, 1, 8, 22)
    for tile, mask in ((ta, a), (tb, b)):
        window = mosaic[tile.mosaic_y:tile.mosaic_y + tile.height, tile.mosaic_x:tile.mosaic_x + tile.width]
        source = mask[tile.y:tile.y + tile.height, tile.x:tile.x + tile.width]
        crop = image[tile.y:tile.y + tile.height, tile.x:tile.x + tile.width]
        assert (window[source] == crop[source]).all() and not window[~source].any()
    assert int((mosaic.max(axis=2) > 0).sum()) == int(a.sum() + b.sum()), "nothing but the masked pixels"
    # a box centred in tile b, sticking out of it, is clipped and moved; one in no tile is dropped
    boxes = np.array([[tb.mosaic_x + 1, tb.mosaic_y + 1, 12, 5], [63, 31, 1, 1]], float)
    (boxes_a, _), (boxes_b, scores_b) = boxes_per_tile(tiles, boxes, np.array([0.9, 0.5]))
    assert len(boxes_a) == 0
    assert np.allclose(boxes_b, [[3, 2, 7, 5]]) and np.allclose(scores_b, [0.9])


def test_a_component_with_one_box_stays_whole_and_duplicate_boxes_count_once():
    mask = np.zeros((30, 40), bool)
    mask[5:25, 5:35] = True  # one item; the tutor's box covers only its left part
    (whole, score), = split_class_mask(mask, np.array([[5, 5, 12, 20]]), np.array([0.7]), min_pixels=5)
    assert whole.sum() == mask.sum() and score == 0.7
    # two near-identical boxes on one item: still one instance, with the better score
    instances = split_class_mask(mask, np.array([[5, 5, 30, 20], [6, 5, 29, 20]]), np.array([0.6, 0.9]),
                                 min_pixels=5)
    assert [(int(m.sum()), s) for m, s in instances] == [(600, 0.9)]


def test_each_connected_piece_of_a_class_is_its_own_tile_and_its_boxes_reach_the_right_instance():
    image = np.full((60, 120, 3), 200, np.uint8)
    image[5:15, 5:15] = image[45:55, 100:110] = (255, 0, 0)  # one class in two far corners
    image[30:32, 60:62] = (255, 0, 0)  # and a speck smaller than min_pixels
    probabilities = np.zeros((2, 60, 120), np.float32)
    probabilities[0] = 1.0
    for window in ((slice(5, 15), slice(5, 15)), (slice(45, 55), slice(100, 110)), (slice(30, 32), slice(60, 62))):
        probabilities[1][window], probabilities[0][window] = 0.9, 0.1
    shown = []

    def tutor(images):  # a box around each blob it is shown, score 0.8
        shown.extend(images)
        results = []
        for picture in images:
            count, _, stats, _ = cv2.connectedComponentsWithStats((picture.max(axis=2) > 0).astype(np.uint8))
            results.append((stats[1:count, :4].astype(float), np.full(count - 1, 0.8)))
        return results
    detection = InstanceDetector(lambda _image: probabilities, tutor, {1: "windex"}, min_pixels=20,
                                 mosaic_height_step=32).detect(image)
    (mosaic,) = shown
    # two 10x10 pieces (+ margins) side by side, not the class's 105x50 box; the speck is left out
    assert mosaic.shape == (32, 128, 3) and int((mosaic.max(axis=2) > 0).sum()) == 200
    assert sorted((i.box, i.pixels) for i in detection.instances) == [((5, 5, 10, 10), 100), ((100, 45, 10, 10), 100)]
    assert {round(i.score, 5) for i in detection.instances} == {0.72}, "each piece got its box's score x 0.9"


def test_warm_up_runs_the_child_once_and_the_tutor_on_every_mosaic_height():
    probabilities = np.zeros((2, 24, 40), np.float32)
    seen, calls = [], []
    detector = InstanceDetector(lambda image: seen.append(image.shape) or probabilities,
                                colour_tutor({}, calls), {1: "windex"}, mosaic_height_step=64)
    detector.warm_up((80, 48), max_mosaic_heights=3)
    assert seen == [(48, 80, 3)]
    assert calls == [[(64, 64, 3)], [(128, 64, 3)], [(192, 64, 3)]], "widths padded to the stride, heights by step"


def test_connected_components_split_makes_each_piece_an_instance_without_the_tutor():
    image = np.full((30, 60, 3), 200, np.uint8)
    probabilities = np.zeros((3, 30, 60), np.float32)
    probabilities[0] = 1.0
    probabilities[1, 5:15, 5:25], probabilities[0, 5:15, 5:25] = 0.9, 0.1  # two touching class-1 items
    probabilities[1, 20:25, 2:6], probabilities[0, 20:25, 2:6] = 0.6, 0.4  # a piece apart, 20 pixels
    probabilities[2, 18:28, 35:50], probabilities[0, 18:28, 35:50] = 0.8, 0.2
    probabilities[2, 0:2, 0:2], probabilities[0, 0:2, 0:2] = 0.7, 0.3  # 4 pixels: under min_pixels
    detector = InstanceDetector(lambda _image: probabilities, None, {1: "windex", 2: "duct_tape"}, min_pixels=10,
                                split="connected_components")
    detector.warm_up((60, 30))  # the child only: there is no tutor to warm up
    detection = detector.detect(image)
    # the touching pair stays one instance (no tutor boxes to split it); scores = mean class probability
    assert [(i.label, i.box, i.pixels) for i in detection.instances] == [
        ("windex", (5, 5, 20, 10), 200), ("duct_tape", (35, 18, 15, 10), 150), ("windex", (2, 20, 4, 5), 20)]
    assert np.allclose([i.score for i in detection.instances], [0.9, 0.8, 0.6], atol=1e-5)
    assert int((detection.class_labels == 2).sum()) == 150  # the 4-pixel piece is no instance, and unlabelled
    assert [i.label for i in detector.detect(image, target_labels=["duct_tape"]).instances] == ["duct_tape"]
    with pytest.raises(ValueError, match="split must be one of"):
        InstanceDetector(lambda _image: probabilities, None, {1: "windex"}, split="watershed")
    with pytest.raises(ValueError, match="needs find_boxes"):
        InstanceDetector(lambda _image: probabilities, None, {1: "windex"})


def test_connected_pieces_are_opencvs_components_of_the_whole_mask():
    rng = np.random.default_rng(3)
    for shape in [(47, 71)] * 20 + [(416, 560)] * 3:  # the large ones take OpenCV's parallel labelling
        mask = np.zeros(shape, bool)
        for _ in range(int(rng.integers(1, 40))):  # blobs anywhere, touching the border too
            x, y = int(rng.integers(-5, shape[1])), int(rng.integers(-5, shape[0]))
            size = int(rng.integers(1, shape[0] // 3))
            mask[max(y, 0):y + size, max(x, 0):x + int(rng.integers(1, size + 2))] = True
        count, components, stats, centroids = connected_pieces(mask)
        expected = cv2.connectedComponentsWithStats(mask.view(np.uint8))
        assert count == expected[0]
        # the same pieces, perhaps numbered in another order: each label is one of OpenCV's
        pairs = np.unique(np.stack([components.ravel(), expected[1].ravel()]), axis=1)
        assert pairs.shape[1] == count and len(set(pairs[0])) == len(set(pairs[1])) == count
        for label, theirs in pairs.T[1:]:
            assert np.array_equal(stats[label], expected[2][theirs]), "row 0 (the background) is the box's alone"
            np.testing.assert_allclose(centroids[label], expected[3][theirs])
    count, components, _, _ = connected_pieces(np.zeros((5, 7), np.uint8))
    assert count == 1 and components.shape == (5, 7) and not components.any()


def test_instances_boxes_and_pixel_counts_are_those_of_the_label_image_at_any_scale():
    # the detector measures each instance where the nearest-neighbour resize put its pixels,
    # in a window around its working-size box: the window has to hold them at any size ratio
    rng = np.random.default_rng(4)
    for (image_h, image_w), (h, w) in (((61, 97), (23, 37)), ((48, 64), (48, 64)), ((50, 70), (33, 41))):
        probabilities = np.zeros((4, h, w), np.float32)
        probabilities[0] = 0.5
        for _ in range(12):
            c, x, y = int(rng.integers(1, 4)), int(rng.integers(0, w)), int(rng.integers(0, h))
            probabilities[c, y:y + int(rng.integers(1, 8)), x:x + int(rng.integers(1, 8))] = 0.9
        detection = InstanceDetector(lambda _image: probabilities, None, {1: "a", 2: "b", 3: "c"}, min_pixels=1,
                                     split="connected_components").detect(np.zeros((image_h, image_w, 3), np.uint8))
        assert detection.instances
        for found in detection.instances:
            pixels = detection.instance_labels == found.instance_id
            rows, cols = np.flatnonzero(pixels.any(axis=1)), np.flatnonzero(pixels.any(axis=0))
            assert found.pixels == int(pixels.sum())
            assert found.box == (cols[0], rows[0], cols[-1] - cols[0] + 1, rows[-1] - rows[0] + 1)
            # the pick point: on the instance, at its largest clearance in the whole label image
            clearances = brute_force_clearances(pixels)
            assert pixels[found.pick[1], found.pick[0]]
            assert found.pick_clearance == pytest.approx(clearances[found.pick[1], found.pick[0]], abs=1e-4)
            assert found.pick_clearance >= clearances.max() - 1.0 - 1e-4
        assert int((detection.instance_labels > 0).sum()) == sum(i.pixels for i in detection.instances)


def test_the_most_likely_class_is_argmax_with_ties_to_the_first():
    rng = np.random.default_rng(9)
    probabilities = rng.random((7, 30, 40)).astype(np.float32)
    probabilities[3, :5] = probabilities[5, :5] = 2.0  # ties: the first class wins, as numpy's argmax
    probabilities[:, 10] = 0.25
    labels = most_likely_class(probabilities)
    assert labels.dtype == np.uint16 and np.array_equal(labels, probabilities.argmax(axis=0))
    assert (labels[:5] == 3).all() and (labels[10] == 0).all()
    assert not most_likely_class(np.ones((1, 4, 4), np.float32)).any()


def brute_force_clearances(mask: np.ndarray) -> np.ndarray:
    """Each pixel of ``mask``'s distance to the nearest pixel centre that is not in it, the
    frame's outside included (0 off the mask), by trying every such pixel."""
    padded = np.pad(mask, 1)
    out_rows, out_cols = np.nonzero(~padded)
    clearances = np.zeros(mask.shape)
    for row, col in zip(*np.nonzero(mask)):
        clearances[row, col] = np.sqrt(((out_rows - row - 1) ** 2 + (out_cols - col - 1) ** 2).min())
    return clearances


def test_the_pick_point_is_the_middle_of_a_bars_ridge_and_on_a_ring_never_in_its_hole():
    bar = np.ones((20, 100), bool)  # rows 9 and 10 are 10 pixels from the bar's long edges
    assert pick_point(bar) == (49, 9, 10.0), "the ridge's middle, not its end (the first in reading order)"
    ring = np.zeros((61, 61), np.uint8)
    cv2.circle(ring, (30, 30), 30, 1, -1)
    cv2.circle(ring, (30, 30), 12, 0, -1)
    x, y, clearance = pick_point(ring.astype(bool))
    assert ring[y, x] and 8.0 <= clearance <= 9.5, "on the ring, about half its width from either edge"
    assert not ring[30, 30], "its centroid, the box's centre, lies in the hole"
    ell = np.zeros((40, 40), bool)
    ell[:, :10], ell[30:, :] = True, True  # an L: its centroid (13.7, 26.1) lies off it
    x, y, clearance = pick_point(ell)
    assert ell[y, x] and clearance == pytest.approx(brute_force_clearances(ell).max(), abs=1.0)
    assert pick_point(np.ones((1, 1), bool)) == (0, 0, 1.0), "one pixel: the pixels around it are not its own"
    with pytest.raises(ValueError, match="empty"):
        pick_point(np.zeros((3, 3), bool))


def test_the_pick_point_counts_what_lies_beyond_the_cut_as_not_the_items():
    rng = np.random.default_rng(11)
    for _ in range(30):
        mask = np.zeros((int(rng.integers(1, 25)), int(rng.integers(1, 25))), bool)
        for _ in range(int(rng.integers(1, 5))):
            y, x = int(rng.integers(0, mask.shape[0])), int(rng.integers(0, mask.shape[1]))
            mask[y:y + int(rng.integers(1, 15)), x:x + int(rng.integers(1, 15))] = True
        x, y, clearance = pick_point(mask)
        clearances = brute_force_clearances(mask)
        assert mask[y, x] and clearance == pytest.approx(clearances[y, x], abs=1e-4)
        assert clearance >= clearances.max() - 1.0 - 1e-4, "within the tolerance of the largest clearance"
    full = np.ones((7, 7), bool)  # an item cut by the image's border on every side
    assert pick_point(full) == (3, 3, 4.0)


def test_the_pick_point_is_the_same_whether_the_distances_come_a_bit_low_or_high(monkeypatch):
    """OpenCV's float distances differ in their last bits from call to call; a pixel exactly a
    pixel below the largest clearance must be a tie every time, or the point moves."""
    import quickseg_ros.instance_detection as detection

    mask = np.zeros((30, 40), bool)
    mask[1:5, 0:17], mask[11:17, 3:20], mask[25:27, 0:22] = True, True, True
    exact = detection.clearance_map(mask)
    expected = pick_point(mask)[:2]
    top = exact.max()
    for direction in (-np.inf, np.inf):  # every distance but the largest a last bit lower, then higher
        nudged = np.where(exact < top, np.nextafter(exact, direction, dtype=np.float32), exact).astype(np.float32)
        monkeypatch.setattr(detection, "clearance_map", lambda _mask, nudged=nudged: nudged)
        assert pick_point(mask)[:2] == expected, direction


def test_a_regions_detection_placed_in_the_frame_is_the_whole_frames_there_and_nothing_around():
    # items inside and outside a region: the region's detection, placed back in the frame, has the
    # inside items where a whole-frame detection has them, and nothing of the others
    image = np.full((60, 80, 3), 200, np.uint8)
    probabilities = np.zeros((2, 60, 80), np.float32)
    probabilities[0] = 1.0
    probabilities[1, 30:45, 40:60], probabilities[0, 30:45, 40:60] = 0.9, 0.1  # inside x 32.., y 20..
    probabilities[1, 5:15, 5:15], probabilities[0, 5:15, 5:15] = 0.8, 0.2  # outside
    corner = [0, 0]  # where the image the made-up child is shown lies in the frame

    def child(shown):
        x0, y0 = corner
        return probabilities[:, y0:y0 + shown.shape[0], x0:x0 + shown.shape[1]]
    detector = InstanceDetector(child, None, {1: "windex"}, min_pixels=10, split="connected_components")
    whole = detector.detect(image)
    x, y, w, h = check_region((32, 20, 40, 36), (80, 60))
    corner[:] = [x, y]
    placed = placed_in_frame(detector.detect(image[y:y + h, x:x + w]), x, y, (80, 60))
    inside = next(i for i in whole.instances if i.box[0] >= x)
    (found,) = placed.instances
    assert (found.box, found.pick, found.pixels, found.pick_clearance) == (inside.box, inside.pick, inside.pixels,
                                                                          inside.pick_clearance)
    assert placed.class_labels.shape == (60, 80) and placed.instance_labels.shape == (60, 80)
    assert np.array_equal(placed.class_labels[y:y + h, x:x + w], whole.class_labels[y:y + h, x:x + w])
    assert not placed.class_labels[:y].any() and not placed.class_labels[:, :x].any()
    assert int((placed.instance_labels == found.instance_id).sum()) == found.pixels


@pytest.mark.parametrize("region, reason", [((-1, 0, 40, 40), "does not lie within the 80x60 image"),
                                            ((50, 0, 40, 40), "does not lie within"),
                                            ((0, 30, 40, 40), "does not lie within"),
                                            ((0, 0, 31, 40), "is smaller than 32x32")])
def test_a_region_outside_the_image_or_too_small_is_refused_with_the_reason(region, reason):
    with pytest.raises(ValueError, match=reason):
        check_region(region, (80, 60))
    assert check_region((48, 28, 32, 32), (80, 60)) == (48, 28, 32, 32)


def test_a_regions_child_input_is_its_share_of_the_whole_images():
    # the child sees the whole 640x480 frame at 560x416: a 320x240 region at 280x208, items the same size
    assert region_input_size((560, 416), (640, 480), (320, 240)) == (280, 208)
    assert region_input_size((560, 416), (640, 480), (640, 480)) == (560, 416)
    assert region_input_size((320, 240), (640, 480), (100, 33)) == (48, 16)  # to 8 px, 8 at least
    assert region_input_size((320, 240), (640, 480), (10, 10)) == (8, 8)
