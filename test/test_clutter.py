"""Occlusion-aware clutter synthesis: labels agree with pixels, the visibility rule, seeds."""
import hashlib
from dataclasses import replace

import cv2
import numpy as np
import pytest

from quickseg_ros.clutter import (ClutterConfig, ItemBank, ItemView, PastedObject, compose, drop_occluded, enlarge,
                                  paint_instances, place, synthesise, visible_pixels)

COLOURS = {1: (255, 0, 0), 2: (0, 255, 0), 3: (0, 0, 255), 4: (255, 255, 0)}
BASE_COLOUR = (10, 20, 30)


def solid_bank(classes=(1, 2, 3)):
    bank = ItemBank()
    for class_id in classes:
        for shape in range(3):  # differently shaped views of one solid-coloured item
            mask = np.zeros((60, 40), np.uint8)
            cv2.ellipse(mask, (20, 30), (19 - 5 * shape, 29), 0, 0, 360, 1, -1)
            bank.add(ItemView(class_id, np.full((60, 40, 3), COLOURS[class_id], np.uint8), mask))
    return bank


BASES = [np.full((240, 320, 3), BASE_COLOUR, np.uint8)]
# exact colours: no base variation, no item colour jitter, no blended edges
CONFIG = ClutterConfig(size=(320, 240), min_visible_fraction=0.3, vary_bases=False, item_colour_jitter=0.0,
                       edge_blend_fraction=0.0)


@pytest.mark.parametrize("squash_range, grid_extent", [((1.0, 1.0), (1.0, 1.0)), ((0.5, 1.0), (1.0, 1.0)),
                                                       ((1.0, 1.0), (0.4, 0.8))])
def test_every_pixel_label_matches_the_image(squash_range, grid_extent):
    rng = np.random.default_rng(0)
    for _ in range(10):
        scene = synthesise(solid_bank(), BASES, rng, replace(CONFIG, squash_range=squash_range, grid_extent=grid_extent))
        assert scene.grid_size in (3, 4, 5)
        for class_id, colour in COLOURS.items():
            labelled = scene.class_labels == class_id
            coloured = np.all(scene.image == colour, axis=2)
            np.testing.assert_array_equal(labelled, coloured, err_msg=f"class {class_id}")
        background = scene.class_labels == 0
        assert np.all(scene.image[background] == BASE_COLOUR)
        # instances: each kept object owns exactly its visible pixels, of its own class
        for k, obj in enumerate(scene.objects, start=1):
            own = scene.instance_labels == k
            assert own.any() and np.all(scene.class_labels[own] == obj.class_id)
        assert scene.class_ids == sorted(set(np.unique(scene.class_labels)) - {0})


def test_item_colour_jitter_changes_each_items_colours_not_its_labels():
    config = ClutterConfig(size=(320, 240), vary_bases=False, item_colour_jitter=0.35, max_empty_cell_fraction=0.0,
                           edge_blend_fraction=0.0)
    rng = np.random.default_rng(1)
    changed = 0
    for _ in range(5):
        scene = synthesise(solid_bank(), BASES, rng, config)
        assert np.all(scene.image[scene.class_labels == 0] == BASE_COLOUR)
        for k, obj in enumerate(scene.objects, start=1):
            pixels = scene.image[scene.instance_labels == k]
            # interior pixels of a solid item: one colour, scaled from its class colour
            colours, counts = np.unique(pixels, axis=0, return_counts=True)
            main = colours[counts.argmax()]
            truth = np.array(COLOURS[obj.class_id])
            assert np.all((main == 0) == (truth == 0)), "a channel that was dark stays dark"
            changed += int(not np.array_equal(main, truth))
    assert changed > 10, "the jitter changed most items' colours"


def test_items_keep_the_size_the_cameras_saw_and_some_cells_stay_empty():
    bank = solid_bank(classes=(1,))
    view_pixels = {int(v.mask.sum()) for v in bank._views[1]}
    for grid in (3, 4):  # whatever the grid, each item as large as its view (cells' centres keep them in frame)
        config = ClutterConfig(size=(320, 240), grid_sizes=(grid,), vary_bases=False, size_from="view",
                               scale_range=(1.0, 1.0), rotation_deg=0.0, position_jitter=0.0, min_visible_fraction=0.0,
                               max_empty_cell_fraction=0.0)
        scene = synthesise(bank, BASES, np.random.default_rng(2), config)
        assert len(scene.objects) == grid * grid
        for obj in scene.objects:
            assert min(abs(obj.pasted_pixels - p) / p for p in view_pixels) < 0.05
    empty = ClutterConfig(size=(320, 240), vary_bases=False, max_empty_cell_fraction=0.9, min_visible_fraction=0.0)
    rng = np.random.default_rng(3)
    pasted = [(len(s.objects) + s.removed) / s.grid_size ** 2 for s in (synthesise(bank, BASES, rng, empty)
                                                                        for _ in range(40))]
    assert 0.35 < np.mean(pasted) < 0.75 and min(pasted) < 0.3, "on average about 45 % of the cells stay empty"
    with pytest.raises(ValueError, match="size_from"):
        ClutterConfig(size_from="tote")
    with pytest.raises(ValueError, match="scale_range"):
        ClutterConfig(scale_range=(1.2, 0.8))
    with pytest.raises(ValueError, match="max_empty_cell_fraction"):
        ClutterConfig(max_empty_cell_fraction=1.0)
    with pytest.raises(ValueError, match="item_colour_jitter"):
        ClutterConfig(item_colour_jitter=-0.1)
    with pytest.raises(ValueError, match="edge_blend_fraction"):
        ClutterConfig(edge_blend_fraction=1.5)


def test_a_squash_shortens_each_items_rows_and_keeps_its_columns():
    bank = solid_bank(classes=(1,))
    extents = [(np.ptp(r) + 1, np.ptp(c) + 1) for r, c in (np.nonzero(v.mask) for v in bank._views[1])]
    for squash in (1.0, 0.5):
        config = ClutterConfig(size=(320, 240), grid_sizes=(3,), vary_bases=False, scale_range=(1.0, 1.0),
                               rotation_deg=0.0, position_jitter=0.0, min_visible_fraction=0.0,
                               max_empty_cell_fraction=0.0, squash_range=(squash, squash))
        scene = synthesise(bank, BASES, np.random.default_rng(2), config)
        assert len(scene.objects) == 9
        for obj in scene.objects:
            rows, cols = np.nonzero(obj.mask)
            # the view it came from: the one of its width (the rows tell the squash)
            height, width = min(extents, key=lambda e: abs(np.ptp(cols) + 1 - e[1]))
            assert abs(np.ptp(cols) + 1 - width) <= 1 and abs(np.ptp(rows) + 1 - squash * height) <= 1.5
    for bad in ((0.5, 1.2), (0.0, 1.0), (0.9, 0.8), (1.0,)):
        with pytest.raises(ValueError, match="squash_range"):
            ClutterConfig(squash_range=bad)


def test_a_grid_extent_gathers_the_items_in_one_part_of_the_frame():
    bank = solid_bank(classes=(1,))
    # items a third of their views' size: none reaches past the frame's edge, so each mask's centroid is its centre
    exact = dict(size=(320, 240), grid_sizes=(3,), vary_bases=False, scale_range=(0.3, 0.3), rotation_deg=0.0,
                 position_jitter=0.0, min_visible_fraction=0.0, max_empty_cell_fraction=0.0)
    spans = []
    for seed in range(6):
        scene = synthesise(bank, BASES, np.random.default_rng(seed), ClutterConfig(**exact, grid_extent=(0.5, 0.5)))
        assert len(scene.objects) == 9
        # no jitter: the 3 x 3 centres sit at 1/6, 3/6, 5/6 of a region half the frame's width and height
        centres = np.array([(o.x + np.nonzero(o.mask)[1].mean(), o.y + np.nonzero(o.mask)[0].mean())
                            for o in scene.objects])
        xs, ys = np.unique(np.round(centres[:, 0])), np.unique(np.round(centres[:, 1]))
        assert len(xs) == 3 and len(ys) == 3
        assert np.allclose(np.diff(xs), 320 * 0.5 / 3, atol=1.5) and np.allclose(np.diff(ys), 240 * 0.5 / 3, atol=1.5)
        left, top = xs[0] - 320 * 0.5 / 6, ys[0] - 240 * 0.5 / 6
        assert -1.5 <= left <= 160 + 1.5 and -1.5 <= top <= 120 + 1.5, "the region lies inside the frame"
        spans.append((left, top))
    assert len({(round(x), round(y)) for x, y in spans}) > 3, "the region's place is drawn per scene"
    for bad in ((0.5, 1.2), (0.0, 1.0), (0.9, 0.8), (1.0,)):
        with pytest.raises(ValueError, match="grid_extent"):
            ClutterConfig(grid_extent=bad)


def test_shadows_darken_what_lies_beneath_and_never_the_labels_or_the_items_on_top():
    # constructed: a square on a grey base, its shadow shifted right by 10 px, blurred by 2 px,
    # opacity 0.5. Far from it the base is untouched; under the shifted square's interior (not
    # under the square itself) the base is halved; the square keeps its own colour.
    base = np.full((60, 80, 3), 200, np.uint8)
    obj = square(1, 20, 20, 20)
    obj.shadow = (10.0, 0.0, 2.0, 0.5)
    image, class_labels, _ = compose(base, [obj])
    plain, plain_labels, _ = compose(base, [square(1, 20, 20, 20)])
    np.testing.assert_array_equal(class_labels, plain_labels)
    np.testing.assert_array_equal(image[20:40, 20:40], plain[20:40, 20:40])  # the item is painted over its shadow
    core = image[26:34, 40:44].astype(int)  # 3 sigma inside the shifted square, right of the item
    assert np.all(np.abs(core - 100) <= 1), "the shadow's core: the base at half its light"
    assert np.all(image[:, :12] == 200) and np.all(image[:12] == 200) and np.all(image[:, 60:] == 200)
    assert np.all(image <= plain), "a shadow only darkens"
    # synthesised: the same objects' labels with and without shadows; items on top keep their
    # colours exactly where no later item's shadow falls, and the background only darkens
    bank = solid_bank()
    shadowed = replace(CONFIG, shadow_opacity=(0.4, 0.7))
    darkened = 0
    for seed in range(5):
        scene = synthesise(bank, BASES, np.random.default_rng(seed), shadowed)
        again = compose(BASES[0], [replace(o, shadow=None) for o in scene.objects])
        np.testing.assert_array_equal(scene.class_labels, again[1])
        np.testing.assert_array_equal(scene.instance_labels, again[2])
        assert np.all(scene.image <= again[0])
        top = scene.instance_labels == len(scene.objects)
        np.testing.assert_array_equal(scene.image[top], again[0][top])
        darkened += int((scene.image[scene.class_labels == 0] < BASE_COLOUR).any(axis=1).sum())
        assert all(o.shadow is not None and 0.4 <= o.shadow[3] <= 0.7 for o in scene.objects)
    assert darkened > 1000, "the shadows reached the tote floor"
    # no shadows asked for: the stream is the one it was (no extra draws)
    a = synthesise(bank, BASES, np.random.default_rng(7), CONFIG)
    b = synthesise(bank, BASES, np.random.default_rng(7), replace(CONFIG, shadow_opacity=(0.0, 0.0)))
    np.testing.assert_array_equal(a.image, b.image)
    for bad in ({"shadow_opacity": (0.7, 0.4)}, {"shadow_opacity": (0.0, 1.5)}, {"shadow_opacity": (0.5,)},
                {"shadow_softness": 0.0}, {"shadow_offset": -0.1}):
        with pytest.raises(ValueError, match="shadow_"):
            ClutterConfig(**bad)


def square(class_id, x, y, size, colour_class=None):
    return PastedObject(class_id, x, y, np.ones((size, size), np.uint8),
                        np.full((size, size, 3), COLOURS[colour_class or class_id], np.uint8), size * size)


def test_an_object_hidden_below_the_threshold_is_removed_and_shows_what_lies_beneath():
    base = np.full((50, 50, 3), BASE_COLOUR, np.uint8)
    bottom = square(1, 0, 0, 10)  # 100 pixels
    middle = square(2, 5, 0, 20)  # covers columns 5..9 of the bottom: 50 of its 100 pixels stay visible
    top = square(3, 2, 0, 10)  # covers columns 2..11: the bottom keeps 20 %, the middle loses 70 of 400
    scene = drop_occluded(base, [bottom, middle, top], min_visible_fraction=0.3)
    assert scene.removed == 1 and [o.class_id for o in scene.objects] == [2, 3]
    # the bottom square's visible strip (columns 0..1) now shows the base, labelled background
    assert np.all(scene.image[0:10, 0:2] == BASE_COLOUR) and not scene.class_labels[0:10, 0:2].any()
    assert np.all(scene.class_labels[0:10, 2:12] == 3) and np.all(scene.class_labels[0:20, 12:25] == 2)
    assert np.all(scene.instance_labels[0:10, 2:12] == 2) and np.all(scene.instance_labels[10:20, 5:25] == 1)


@pytest.mark.parametrize("threshold, kept", [(0.2, 3), (0.21, 2)])
def test_visibility_threshold_is_inclusive(threshold, kept):
    base = np.zeros((50, 50, 3), np.uint8)
    objects = [square(1, 0, 0, 10), square(2, 5, 0, 20), square(3, 2, 0, 10)]  # the bottom one: 20 % visible
    assert len(drop_occluded(base, objects, threshold).objects) == kept


def fingerprint(scene):
    return hashlib.sha1(scene.image.tobytes() + scene.class_labels.tobytes()).hexdigest()


def test_same_seed_same_scene_other_seed_other_scene():
    a = synthesise(solid_bank(), BASES, np.random.default_rng(5), CONFIG)
    b = synthesise(solid_bank(), BASES, np.random.default_rng(5), CONFIG)
    c = synthesise(solid_bank(), BASES, np.random.default_rng(6), CONFIG)
    assert fingerprint(a) == fingerprint(b) != fingerprint(c)


def test_a_class_added_while_running_appears_in_the_next_scenes():
    bank, rng = solid_bank((1, 2)), np.random.default_rng(1)
    seen_before = set().union(*(synthesise(bank, BASES, rng, CONFIG).class_ids for _ in range(5)))
    assert 4 not in seen_before
    mask = np.ones((30, 30), np.uint8)
    bank.add(ItemView(4, np.full((30, 30, 3), COLOURS[4], np.uint8), mask))
    seen_after = set().union(*(synthesise(bank, BASES, rng, CONFIG).class_ids for _ in range(5)))
    assert 4 in seen_after


def test_a_forgotten_class_is_in_no_later_scene_and_the_others_stay():
    bank, rng = solid_bank((1, 2, 3)), np.random.default_rng(2)
    assert set().union(*(synthesise(bank, BASES, rng, CONFIG).class_ids for _ in range(5))) == {1, 2, 3}
    bank.remove_classes([2, 9])  # an id the bank never held is no error
    assert bank.class_ids() == [1, 3]
    seen = [synthesise(bank, BASES, rng, CONFIG).class_ids for _ in range(20)]
    assert set().union(*seen) == {1, 3}
    bank.remove_classes([1, 3])
    with pytest.raises(LookupError, match="item bank is empty"):
        synthesise(bank, BASES, rng, CONFIG)


def test_empty_bank_is_a_clear_error():
    with pytest.raises(LookupError, match="item bank is empty"):
        synthesise(ItemBank(), BASES, np.random.default_rng(0), CONFIG)


def test_item_view_from_an_annotation_is_cropped_to_its_mask():
    image = np.zeros((20, 30, 3), np.uint8)
    mask = np.zeros((20, 30), np.uint8)
    mask[5:9, 10:20] = 255
    view = ItemView.from_annotation(2, image, mask)
    assert view.mask.shape == (4, 10) and view.mask.max() == 1 and view.image.shape == (4, 10, 3)
    assert ItemView.from_annotation(2, image, np.zeros_like(mask)) is None
    half = ItemView.from_annotation(2, image, mask, scale=0.5)  # a camera's crop at the scenes' resolution
    assert half.mask.shape == (2, 5) and half.image.shape == (2, 5, 3) and half.mask.max() == 1


def test_worker_processes_never_repeat_a_scene_and_learn_new_items_while_running():
    from quickseg_ros.clutter import ClutterWorkers

    bank = solid_bank((1, 2))
    with ClutterWorkers(BASES, CONFIG, workers=2, queue_size=4, seed=3) as workers:
        for class_id in (1, 2):
            for view in bank._views[class_id]:
                workers.add_view(view)
        scenes = [workers.get(timeout=60) for _ in range(30)]
        assert {c for s in scenes for c in s.class_ids} <= {1, 2}
        workers.add_view(ItemView(4, np.full((30, 30, 3), COLOURS[4], np.uint8), np.ones((30, 30), np.uint8)))
        later = [workers.get(timeout=60) for _ in range(40)]
        assert any(4 in s.class_ids for s in later[-20:])
        workers.forget_classes([1])  # a forgotten item: the scenes made before it may still hold it
        after = [workers.get(timeout=60) for _ in range(40)]
        assert any(1 in s.class_ids for s in later) and not any(1 in s.class_ids for s in after[-20:])
        assert {c for s in after[-20:] for c in s.class_ids} == {2, 4}
    fingerprints = [fingerprint(s) for s in scenes + later + after]
    assert len(set(fingerprints)) == len(fingerprints)


def test_workers_started_with_their_bank_give_the_same_scenes_under_the_same_seed():
    # views sent with add_view land between scenes as they arrive (a timing no seed fixes); a
    # bank given at the start is in every scene, so one worker's stream repeats under its seed
    from quickseg_ros.clutter import ClutterWorkers

    views = [v for class_id in (1, 2, 3) for v in solid_bank()._views[class_id]]

    def stream(seed):
        with ClutterWorkers(BASES, CONFIG, workers=1, queue_size=2, seed=seed, views=views) as workers:
            return [fingerprint(workers.get(timeout=60)) for _ in range(12)]
    first = stream(7)
    assert stream(7) == first
    assert not set(stream(8)) & set(first)


def test_varied_bases_change_the_background_and_never_the_labels():
    rng = np.random.default_rng(2)
    config = ClutterConfig(size=(320, 240), min_visible_fraction=0.3, item_colour_jitter=0.0,
                           edge_blend_fraction=0.0)  # bases varied
    photo = [np.dstack([np.tile(np.arange(320, dtype=np.uint8)[None], (240, 1))] * 3)]
    backgrounds = set()
    for _ in range(12):
        scene = synthesise(solid_bank(), photo, rng, config)
        for class_id, colour in COLOURS.items():  # every item pixel still labelled by its class
            labelled = scene.class_labels == class_id
            assert np.all(scene.image[labelled] == colour), class_id
        background = scene.class_labels == 0
        assert background.any()
        backgrounds.add(tuple(np.round(scene.image[background].mean(axis=0)).astype(int)))
    assert len(backgrounds) == 12, "every scene's background differs"


def test_visible_pixels_counted_only_where_patches_overlap_equal_a_count_over_the_frame():
    rng = np.random.default_rng(4)
    bank = ItemBank()
    for class_id in (1, 2, 3):
        mask = (rng.random((30, 40)) < 0.8).astype(np.uint8)
        bank.add(ItemView(class_id, rng.integers(1, 255, (30, 40, 3), dtype=np.uint8), mask))
    base = np.zeros((120, 160, 3), np.uint8)
    for grid in (3, 5):
        config = ClutterConfig(grid_sizes=(grid,), size=(160, 120), size_from="cell", min_visible_fraction=0.0)
        for _ in range(10):
            objects = synthesise(bank, [base], rng, config).objects
            _, _, instance_labels = compose(base, objects)
            visible = visible_pixels(objects, paint_instances(base.shape[:2], objects))
            truth = np.bincount(instance_labels.ravel(), minlength=len(objects) + 1)[1:]
            assert list(visible) == list(truth)


def test_a_blended_edge_mixes_item_and_base_colours_while_the_labels_stay_the_hard_mask():
    base = np.full((40, 40, 3), BASE_COLOUR, np.uint8)
    hard = PastedObject(1, 10, 10, np.zeros((20, 20), np.uint8), np.full((20, 20, 3), COLOURS[1], np.uint8), 100)
    hard.mask[5:15, 5:15] = 1
    soft = PastedObject(1, 10, 10, hard.mask.copy(), hard.image.copy(), 100,
                        alpha=cv2.GaussianBlur(hard.mask.astype(np.float32), (0, 0), 1.0))
    hard_image, hard_labels, _ = compose(base, [hard])
    soft_image, soft_labels, _ = compose(base, [soft])
    assert (soft_labels == hard_labels).all() and int((soft_labels == 1).sum()) == 100
    assert (soft_image[18:22, 18:22] == hard_image[18:22, 18:22]).all(), "the item's inside is the item"
    edge = soft_image[15, 18].astype(int)  # the item's first row: part item, part base
    low, high = np.minimum(COLOURS[1], BASE_COLOUR), np.maximum(COLOURS[1], BASE_COLOUR)
    assert (edge >= low).all() and (edge <= high).all() and (edge != COLOURS[1]).any()
    assert (soft_image[14, 18] != BASE_COLOUR).any(), "the blend reaches the pixel beyond the mask"
    assert (hard_image[14, 18] == BASE_COLOUR).all()

    # in synthesis: with every edge blended each kept object carries its soft alpha, none without
    rng = np.random.default_rng(5)
    for fraction in (0.0, 1.0):
        config = ClutterConfig(size=(320, 240), vary_bases=False, edge_blend_fraction=fraction)
        objects = synthesise(solid_bank(), BASES, rng, config).objects
        assert objects and all((obj.alpha is not None) == bool(fraction) for obj in objects)


def test_more_than_255_objects_are_labelled_in_uint16_and_counted_right():
    # 300 objects of 2x2 on a 20 x 30 grid, each shifted by one pixel from the one before: every
    # object but the last loses pixels to the next
    objects = [PastedObject(1 + k % 3, k % 30, k // 30 * 2, np.ones((2, 2), np.uint8),
                            np.full((2, 2, 3), 200, np.uint8), 4) for k in range(300)]
    labels = paint_instances((24, 32), objects)
    assert labels.dtype == np.uint16 and labels.max() == 300
    visible = visible_pixels(objects, labels)
    assert visible == list(np.bincount(labels.ravel(), minlength=301)[1:])
    assert visible[-1] == 4 and visible[0] == 2  # the next object covers its right column
    image, class_labels, instance_labels = compose(np.zeros((24, 32, 3), np.uint8), objects)
    assert class_labels.dtype == np.uint16 and np.array_equal(instance_labels, labels)
    assert class_labels[0, 0] == objects[0].class_id


def whole_frame_placement(view, width, height, cx, cy, longer_side, angle, squash=1.0):
    """The reference ``place`` must agree with: the view warped into the whole frame, turned back
    (if it is stored turned) about its crop's centre, which lands at (cx, cy)."""
    ph, pw = view.rgba.shape[:2]
    centre = (pw / 2 + view.offset[0], ph / 2 + view.offset[1])
    matrix = cv2.getRotationMatrix2D(centre, angle - view.turn, longer_side / max(view.mask.shape))
    matrix[:, 2] += (cx - centre[0], cy - centre[1])
    matrix[1] *= squash  # rows pulled towards cy: y -> cy + squash (y - cy)
    matrix[1, 2] += (1 - squash) * cy
    warped = cv2.warpAffine(view.rgba, matrix, (width, height), flags=cv2.INTER_LINEAR)
    return (warped[:, :, 3] > 127).astype(np.uint8), warped[:, :, :3]


def test_a_placed_item_is_warped_into_a_patch_that_holds_all_of_it():
    # Items of awkward outlines (thin diagonal bars, a ring's arc, a blob at a crop corner), at
    # every kind of angle (whole degrees and between), shrunk and enlarged, squashed or not, cut
    # by the frame edge.
    rng = np.random.default_rng(7)
    shapes = []
    for thickness in (1, 3):
        bar = np.zeros((80, 120), np.uint8)
        cv2.line(bar, (2, 77), (117, 2), 1, thickness)
        shapes.append(bar)
    arc = np.zeros((90, 90), np.uint8)
    cv2.ellipse(arc, (45, 45), (40, 40), 0, 200, 340, 1, 4)
    corner = np.zeros((50, 70), np.uint8)
    cv2.circle(corner, (60, 8), 7, 1, -1)
    corner[45:, :3] = 1
    shapes += [arc, corner, np.ones((1, 1), np.uint8)]
    checked, turned = 0, 0
    for mask in shapes:
        view = ItemView(1, rng.integers(0, 255, (*mask.shape, 3), dtype=np.uint8), mask)
        turned += view.turn != 0
        for _ in range(60):
            angle = float(rng.choice([0.0, 45.0, -90.0, 179.5, rng.uniform(-180, 180)]))
            cx, cy = rng.uniform(-40, 200), rng.uniform(-40, 160)
            longer = max(mask.shape) * rng.uniform(0.3, 2.5)
            squash = float(rng.choice([1.0, rng.uniform(0.3, 1.0)]))
            expected_mask, expected_rgb = whole_frame_placement(view, 160, 120, cx, cy, longer, angle, squash)
            obj = place(view, 160, 120, cx, cy, longer, angle, squash=squash)
            got = np.zeros_like(expected_mask)
            if obj is None:
                assert not expected_mask.any()
                continue
            rows, cols = obj.region()
            got[rows, cols] = obj.mask > 0
            np.testing.assert_array_equal(got, expected_mask)
            assert obj.pasted_pixels == int(expected_mask.sum())
            inside = obj.mask > 0
            # the same colours, but for the warp's fixed-point rounding of another offset
            assert np.abs(obj.image[inside].astype(int) - expected_rgb[rows, cols][inside]).max() <= 1
            checked += 1
    assert checked > 100
    assert turned >= 2, "the diagonal bars are stored turned, the others as given"


def textured_blob(rng, height, width, angle):
    """A rectangle of rounded corners turned by ``angle`` degrees in a crop of its own, printed with
    smooth random colours: an item photographed at a slant."""
    mask = np.zeros((height, width), np.uint8)
    box = cv2.boxPoints(((width / 2, height / 2), (0.8 * width, 0.35 * height), angle))
    cv2.fillConvexPoly(mask, box.round().astype(np.int32), 1)
    mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    x, y, w, h = cv2.boundingRect(mask)
    print_ = cv2.GaussianBlur(rng.integers(0, 255, (height, width, 3), dtype=np.uint8), (0, 0), 2.0)
    return np.ascontiguousarray(print_[y:y + h, x:x + w]), np.ascontiguousarray(mask[y:y + h, x:x + w])


def test_a_view_stored_turned_pastes_the_item_a_view_stored_as_given_pastes(monkeypatch):
    import quickseg_ros.clutter as clutter

    rng = np.random.default_rng(11)
    for slant in (20.0, 35.0, -30.0, 60.0):
        image, mask = textured_blob(rng, 140, 200, slant)
        turned = ItemView(1, image, mask)
        with monkeypatch.context() as patch:
            patch.setattr(clutter, "TURN_WHEN_BOX_SHRINKS_TO", 0.0)  # never turned
            given = ItemView(1, image, mask)
        assert turned.turn != 0 and given.turn == 0
        assert turned.rgba.shape[0] * turned.rgba.shape[1] <= 0.85 * given.rgba.size / 4
        assert turned.extent == given.extent == max(mask.shape)
        for angle in (0.0, 90.0, float(rng.uniform(-180, 180)), float(rng.uniform(-180, 180))):
            scale = float(rng.uniform(0.6, 1.4))
            squash = float(rng.choice([1.0, 0.7]))
            a = place(turned, 320, 240, 160, 120, turned.extent * scale, angle, squash=squash)
            b = place(given, 320, 240, 160, 120, given.extent * scale, angle, squash=squash)
            frames = []
            for obj in (a, b):  # into the frame, where the two patches' boxes may differ
                frame, pixels = np.zeros((240, 320, 3), np.uint8), np.zeros((240, 320), bool)
                rows, cols = obj.region()
                frame[rows, cols], pixels[rows, cols] = obj.image, obj.mask > 0
                frames.append((frame, pixels))
            (frame_a, mask_a), (frame_b, mask_b) = frames
            # the same pixels, but for the outline's rounding after two warps
            assert (mask_a & mask_b).sum() / (mask_a | mask_b).sum() > 0.97, (slant, angle)
            both = mask_a & mask_b
            error = frame_a[both].astype(float) - frame_b[both]
            assert 10 * np.log10(255 ** 2 / np.mean(error ** 2)) > 35, (slant, angle)
            assert np.abs(error).max() < 40


def test_items_keep_their_upright_pose_under_a_small_rotation_jitter_when_stored_turned():
    # rotation_deg = 0: every item is pasted as the camera saw it, whichever way it is stored
    image, mask = textured_blob(np.random.default_rng(12), 140, 200, 30.0)
    view = ItemView(1, image, mask)
    assert view.turn != 0
    bank = ItemBank()
    bank.add(view)
    config = ClutterConfig(size=(320, 240), grid_sizes=(1,), vary_bases=False, size_from="view", scale_range=(1, 1),
                           rotation_deg=0.0, position_jitter=0.0, item_colour_jitter=0.0, max_empty_cell_fraction=0.0)
    scene = synthesise(bank, BASES, np.random.default_rng(0), config)
    pasted = (scene.class_labels == 1).astype(np.uint8)
    x, y, w, h = cv2.boundingRect(pasted)
    assert abs(w - mask.shape[1]) <= 2 and abs(h - mask.shape[0]) <= 2, "the crop's box, not the turned one"
    # at the frame's centre, where the crop's centre was put
    assert abs(x + w / 2 - 160) <= 1.5 and abs(y + h / 2 - 120) <= 1.5
    expected = np.zeros_like(pasted)
    expected[y:y + h, x:x + w] = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)
    assert (pasted & expected).sum() / (pasted | expected).sum() > 0.95


@pytest.mark.parametrize("mirror, upside_down, flip_code", [(False, False, None), (True, False, 1),
                                                            (False, True, 0), (True, True, -1)])
def test_enlarge_is_a_bilinear_resize_with_its_flip(mirror, upside_down, flip_code):
    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.integers(0, 255, (77, 103, 3), dtype=np.uint8), (0, 0), 1.5)
    expected = cv2.resize(image, (320, 240), interpolation=cv2.INTER_LINEAR)
    if flip_code is not None:
        expected = cv2.flip(expected, flip_code)
    got = enlarge(image, 320, 240, mirror, upside_down)
    assert got.shape == (240, 320, 3)
    assert np.abs(got.astype(int) - expected).max() <= 1


def test_the_pasted_mask_is_the_alpha_from_128_up_whether_or_not_the_patch_is_contiguous():
    from quickseg_ros.clutter import alpha_above_half

    rng = np.random.default_rng(13)
    rgba = rng.integers(0, 256, (37, 53, 4), dtype=np.uint8)
    rgba[0, :4, 3] = (127, 128, 0, 255)  # either side of the edge
    expected = np.where(rgba[:, :, 3] >= 128, 255, 0).astype(np.uint8)
    np.testing.assert_array_equal(alpha_above_half(rgba), expected)  # the int32 compare
    strided = rgba[:, ::2]  # not contiguous: the channel copy and threshold
    assert not strided.flags.c_contiguous
    np.testing.assert_array_equal(alpha_above_half(strided), expected[:, ::2])
