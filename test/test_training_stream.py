"""Training batches mix single-item images and synthetic scenes 1:3."""
import numpy as np

from quickseg_ros.clutter import Scene
from quickseg_ros.training_stream import BatchMixer


def scene_source():
    count = [0]

    def next_scene():
        count[0] += 1
        labels = np.full((24, 32), 7, np.uint16)
        return Scene(np.full((24, 32, 3), 9, np.uint8), labels, labels, 3)
    return next_scene, count


def test_one_single_item_image_for_three_scenes():
    mixer = BatchMixer((32, 24))
    next_scene, count = scene_source()
    images, labels, singles = mixer.batch(4, next_scene)
    assert singles == 0 and count[0] == 4, "no single-item image yet: scenes fill every slot"
    image = np.full((48, 64, 3), 200, np.uint8)
    mask = np.zeros((48, 64), np.uint8)
    mask[10:30, 20:40] = 255
    mixer.add_single(image, mask, class_id=3)
    total_singles = sum(mixer.batch(4, next_scene)[2] for _ in range(10))
    assert total_singles == 10 and count[0] == 4 + 30
    images, labels, singles = mixer.batch(4, next_scene)
    single = [i for i in range(4) if (labels[i] != 7).any()]
    assert len(single) == 1
    k = single[0]
    assert set(np.unique(labels[k])) == {0, 3} and (labels[k] == 3).sum() == 10 * 10
    assert images.shape == (4, 24, 32, 3) and labels.dtype == np.int64


def test_a_forgotten_items_single_images_leave_the_mix():
    mixer = BatchMixer((32, 24))
    next_scene, _ = scene_source()
    mask = np.zeros((48, 64), np.uint8)
    mask[10:30, 20:40] = 255
    for class_id in (3, 5, 3):
        mixer.add_single(np.full((48, 64, 3), 200, np.uint8), mask, class_id=class_id)
    assert mixer.remove_classes([3, 8]) == 2 and len(mixer) == 1
    single_classes = set()
    for _ in range(10):
        _, labels, singles = mixer.batch(4, next_scene)
        single_classes |= {int(c) for k in range(4) for c in np.unique(labels[k]) if c not in (0, 7)}
    assert single_classes == {5}
    assert mixer.remove_classes([5]) == 1 and len(mixer) == 0
    assert mixer.batch(4, next_scene)[2] == 0, "no single-item image left: scenes fill every slot"
