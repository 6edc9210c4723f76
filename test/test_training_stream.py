"""Training batches mix single-item images and synthetic scenes 1:3; the validation pool keeps
every item taught in view."""
import numpy as np
import pytest

from quickseg_ros.clutter import Scene
from quickseg_ros.training_stream import BatchMixer, ValidationPool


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


def labelled_scene(*class_ids):
    """A scene showing these classes (a stripe each)."""
    labels = np.zeros((4, 8), np.uint16)
    for k, class_id in enumerate(class_ids):
        labels[:, k] = class_id
    return Scene(np.zeros((4, 8, 3), np.uint8), labels, labels, 3)


def test_the_validation_pool_fills_then_takes_in_an_item_taught_later_without_starving_the_others():
    pool = ValidationPool(6, min_scenes=2)
    for classes in ((1, 2), (1, 2), (1, 3), (2, 3), (1, 2, 3), (1, 2)):
        assert pool.offer(labelled_scene(*classes))
    assert len(pool) == 6
    assert not pool.offer(labelled_scene(1, 2)), "nothing in it that the pool lacks: it is trained on"
    # item 4, taught once the pool was full, comes in where the rarest item is the most common:
    # scene 0 (1, 2): 1 and 2 show in 5 scenes each, item 3 in 3
    assert pool.offer(labelled_scene(4, 1))
    assert [s.class_ids for s in pool.scenes()] == [[1, 4], [1, 2], [1, 3], [2, 3], [1, 2, 3], [1, 2]]
    assert pool.offer(labelled_scene(4))  # 4 in one scene still: the next most redundant, scene 1, goes
    assert [s.class_ids for s in pool.scenes()][1] == [4]
    # item 5: scenes 0 and 1 hold item 4, now in 2 scenes; (1, 3) is the oldest of those whose rarest
    # item shows in 3
    assert pool.offer(labelled_scene(5, 4))
    assert [s.class_ids for s in pool.scenes()] == [[1, 4], [4], [4, 5], [2, 3], [1, 2, 3], [1, 2]]
    # the pool never trades an item it holds at min_scenes for a new one
    tight = ValidationPool(2, min_scenes=1)
    assert tight.offer(labelled_scene(1)) and tight.offer(labelled_scene(2))
    assert not tight.offer(labelled_scene(3)), "every scene holds an item the pool cannot spare"
    assert tight.remove_classes([2]) == 1 and [s.class_ids for s in tight.scenes()] == [[1]]
    assert ValidationPool(0).offer(labelled_scene(1)) is False
    with pytest.raises(ValueError, match="capacity must be 0 or more"):
        ValidationPool(-1)
