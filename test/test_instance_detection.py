"""Instances from class labels and boxes: shared pixels go to one instance, misses are kept."""
import numpy as np

from quickseg_ros.instance_detection import InstanceDetector, split_class_mask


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


def test_detector_uses_one_tutor_pass_for_all_classes_and_filters_labels():
    image = np.full((30, 60, 3), 200, np.uint8)
    probabilities = np.zeros((3, 30, 60), np.float32)
    probabilities[0] = 1.0
    probabilities[1, 5:15, 5:25], probabilities[0, 5:15, 5:25] = 0.9, 0.1  # two touching class-1 items
    probabilities[2, 18:28, 35:50], probabilities[0, 18:28, 35:50] = 0.8, 0.2
    calls = []

    def find_boxes(masked_images):
        calls.append(len(masked_images))
        results = []
        for masked in masked_images:
            if masked[10, 10].any():
                results.append((np.array([[5, 5, 10, 10], [15, 5, 10, 10]], float), np.array([0.9, 0.7])))
            else:
                results.append((np.array([[35, 18, 15, 10]], float), np.array([0.95])))
        return results

    detector = InstanceDetector(lambda _image: probabilities, find_boxes, {1: "windex", 2: "duct_tape"},
                                min_pixels=10)
    detection = detector.detect(image)
    assert calls == [2], "one batched tutor call for every class present"
    # by descending score = box score x mean class probability: 0.81, 0.76, 0.63
    assert [(i.label, i.box, i.pixels) for i in detection.instances] == [
        ("windex", (5, 5, 10, 10), 100), ("duct_tape", (35, 18, 15, 10), 150), ("windex", (15, 5, 10, 10), 100)]
    assert np.allclose([i.score for i in detection.instances], [0.81, 0.76, 0.63], atol=1e-5)
    ids = {i.instance_id for i in detection.instances}
    assert ids == {1, 2, 3} and set(np.unique(detection.instance_labels)) == {0, 1, 2, 3}
    assert set(np.unique(detection.class_labels)) == {0, 1, 2}
    only = detector.detect(image, target_labels=["windex"], min_score=0.65)
    assert [i.label for i in only.instances] == ["windex"] and calls[-1] == 1


def test_detector_working_at_the_networks_size_returns_labels_at_the_images_size():
    image = np.full((40, 80, 3), 200, np.uint8)
    probabilities = np.zeros((2, 20, 40), np.float32)  # the child's output at half the image's size
    probabilities[0] = 1.0
    probabilities[1, 5:10, 4:14], probabilities[0, 5:10, 4:14] = 0.9, 0.1
    seen_sizes = []

    def find_boxes(masked_images):
        seen_sizes.extend(m.shape for m in masked_images)
        return [(np.array([[4, 5, 10, 5]], float), np.array([0.8]))]

    detection = InstanceDetector(lambda _image: probabilities, find_boxes, {1: "windex"}, min_pixels=40).detect(image)
    assert seen_sizes == [(20, 40, 3)], "the tutor sees masked images at the working size"
    assert detection.class_labels.shape == detection.instance_labels.shape == (40, 80)
    (found,) = detection.instances
    assert (found.label, found.box, found.pixels) == ("windex", (8, 10, 20, 10), 200)
    assert (detection.instance_labels == found.instance_id).sum() == 200
    assert set(np.unique(detection.class_labels)) == {0, 1}


def test_a_component_with_one_box_stays_whole_and_duplicate_boxes_count_once():
    mask = np.zeros((30, 40), bool)
    mask[5:25, 5:35] = True  # one item; the tutor's box covers only its left part
    (whole, score), = split_class_mask(mask, np.array([[5, 5, 12, 20]]), np.array([0.7]), min_pixels=5)
    assert whole.sum() == mask.sum() and score == 0.7
    # two near-identical boxes on one item: still one instance, with the better score
    instances = split_class_mask(mask, np.array([[5, 5, 30, 20], [6, 5, 29, 20]]), np.array([0.6, 0.9]),
                                 min_pixels=5)
    assert [(int(m.sum()), s) for m, s in instances] == [(600, 0.9)]
