"""A team's own labels (COCO instances JSON, or this package's scene folders) and the scores of
the server's answers against them: masks read as pycocotools reads them, every refusal with its
reason, and scores whose every number is known."""
import json
import math

import cv2
import numpy as np
import pycocotools.mask as coco_mask
import pytest

# pycocotools 2.0.11 passes copy=False to numpy 2's __array__ (its own warning, not this code's)
pytestmark = pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")

from quickseg_ros.acceptance import (AnnotationError, AnswerScores, ServedInstance, decode_rle, encode_rle,
                                     error_codes, load_coco, load_labelled, polygon_mask, report_markdown,
                                     strict_json)
from quickseg_ros.child_eval import SHIPPED_TOTE_SCENES, InstanceScene, PredictedInstance, average_precision_50


def test_run_length_masks_read_and_write_as_pycocotools_does():
    rng = np.random.default_rng(0)
    for _ in range(40):
        height, width = (int(v) for v in rng.integers(1, 70, 2))
        mask = rng.random((height, width)) < rng.random()
        theirs = coco_mask.encode(np.asfortranarray(mask.astype(np.uint8)))
        assert encode_rle(mask) == {"size": [height, width], "counts": theirs["counts"].decode()}
        assert np.array_equal(decode_rle(theirs["counts"].decode(), height, width), mask)
        # uncompressed runs, as CVAT writes them
        flat = mask.T.ravel()
        runs = np.diff(np.concatenate([[0], np.flatnonzero(np.diff(flat.astype(np.int8))) + 1, [flat.size]])).tolist()
        runs = ([0] if flat[0] else []) + runs
        assert np.array_equal(decode_rle(runs, height, width), mask)


@pytest.mark.parametrize("counts, reason", [
    ([3, 4], "RLE runs cover 7 pixels, the image has 3 x 3 = 9"),
    ([3, -1, 7], "negative run"),
    ("3 4", "not a run-length character"),
    ("a", "ends inside a number"),  # 'a' - 48 = 49: the 0x20 bit says more is to come
    ([1.5, 7.5], "a list of integers or a compressed string"),
])
def test_a_malformed_run_length_mask_is_refused_with_its_reason(counts, reason):
    with pytest.raises(ValueError, match=reason):
        decode_rle(counts, 3, 3)


def test_polygons_take_the_pixels_whose_centres_lie_inside_as_pycocotools_near_enough():
    square = polygon_mask([[10, 10, 40, 10, 40, 30, 10, 30]], 60, 60)
    assert square.sum() == 600 and np.array_equal(np.argwhere(square).min(0), [10, 10])
    assert np.array_equal(np.argwhere(square).max(0), [29, 39]), "columns 10..39: the area exactly"
    rng = np.random.default_rng(1)
    differ = covered = 0
    for _ in range(30):
        n = int(rng.integers(3, 9))
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        radius = rng.uniform(8, 35) * rng.uniform(0.5, 1, n)
        polygon = np.stack([80 + radius * np.cos(angles), 60 + radius * np.sin(angles)], 1).ravel().tolist()
        ours = polygon_mask([polygon], 120, 160)
        theirs = coco_mask.decode(coco_mask.merge(coco_mask.frPyObjects([polygon], 120, 160))).astype(bool)
        differ += np.count_nonzero(ours ^ theirs)
        covered += np.count_nonzero(ours | theirs)
    assert differ / covered < 0.015, "pycocotools' rasteriser differs a little along the edges"
    # an item in two parts, and a polygon that crosses itself (even-odd: the bow tie's two wings)
    parts = polygon_mask([[0, 0, 4, 0, 4, 4, 0, 4], [6, 0, 10, 0, 10, 4, 6, 4]], 5, 12)
    assert parts.sum() == 32 and not parts[:, 4:6].any()
    bow_tie = polygon_mask([[0, 0, 8, 8, 8, 0, 0, 8]], 8, 8)
    assert bow_tie[4, 1] and bow_tie[4, 6] and not bow_tie[1, 4] and not bow_tie[6, 4]


def write_coco(folder, images, annotations, categories=None, **extra):
    data = {"images": images, "categories": categories or [{"id": 1, "name": "Duct Tape"}, {"id": 2, "name": "windex"}],
            "annotations": annotations, **extra}
    path = folder / "labels.json"
    path.write_text(json.dumps(data))
    return path


def tote_images(folder, count=2, size=(64, 48)):
    entries = []
    for k in range(count):
        image = np.full((size[1], size[0], 3), 40 * (k + 1), np.uint8)
        (folder / "imgs").mkdir(exist_ok=True)
        cv2.imwrite(str(folder / "imgs" / f"tote_{k}.png"), image)
        entries.append({"id": 10 + k, "file_name": f"imgs/tote_{k}.png", "width": size[0], "height": size[1]})
    return entries


def test_coco_labels_become_scenes_by_item_name_polygons_and_run_lengths_alike(tmp_path):
    images = tote_images(tmp_path)
    tape = np.zeros((48, 64), bool)
    tape[5:20, 30:50] = True
    annotations = [
        {"id": 1, "image_id": 10, "category_id": 1, "segmentation": [[2, 2, 22, 2, 22, 12, 2, 12]], "iscrowd": 0},
        {"id": 2, "image_id": 10, "category_id": 2, "segmentation": encode_rle(tape), "iscrowd": 1},
        # windex again, lying over the duct tape's corner: the later annotation takes those pixels
        {"id": 3, "image_id": 10, "category_id": 2, "segmentation": [[12, 8, 30, 8, 30, 30, 12, 30]]},
        {"id": 4, "image_id": 11, "category_id": 1, "segmentation": {"size": [48, 64], "counts": [100, 50, 2922]}},
    ]
    labelled = load_coco(write_coco(tmp_path, images, annotations))
    assert labelled.names == ["imgs/tote_0.png", "imgs/tote_1.png"]
    first, second = labelled.scenes
    assert first.image.shape == (48, 64, 3) and first.image[0, 0, 0] == 40
    assert first.instance_items == {1: "duct_tape", 2: "windex", 3: "windex"}, "categories by the taught name"
    assert np.array_equal(first.instance_labels == 2, tape)
    duct = np.zeros((48, 64), bool)
    duct[2:12, 2:22] = True
    window = np.zeros((48, 64), bool)
    window[8:30, 12:30] = True
    assert np.array_equal(first.instance_labels == 1, duct & ~window)
    assert np.array_equal(first.instance_labels == 3, window)
    assert np.count_nonzero(second.instance_labels == 1) == 50
    assert (second.instance_labels == 1).T.ravel()[100:150].all(), "runs go down the columns"
    overlap = int(np.count_nonzero(duct & window) + np.count_nonzero(tape & window))
    assert f"{overlap} pixel(s) lie in more than one annotation: each went to the later one" in labelled.notes


def test_an_image_without_annotations_is_an_empty_tote_and_a_mask_wholly_covered_is_said(tmp_path):
    images = tote_images(tmp_path, 2)
    square = [[10, 10, 20, 10, 20, 20, 10, 20]]
    labelled = load_coco(write_coco(tmp_path, images, [
        {"id": 1, "image_id": 10, "category_id": 1, "segmentation": square},
        {"id": 2, "image_id": 10, "category_id": 2, "segmentation": [[5, 5, 30, 5, 30, 30, 5, 30]]}]))
    covered, empty = labelled.scenes
    assert covered.instance_items == {2: "windex"} and set(np.unique(covered.instance_labels)) == {0, 2}
    assert "imgs/tote_0.png: 1 annotation(s) wholly under later ones: left out" in labelled.notes
    assert empty.instance_items == {} and not empty.instance_labels.any() and empty.image[0, 0, 0] == 80


@pytest.mark.parametrize("change, reason", [
    (lambda d: d["images"][0].update(file_name="../outside.png"), "not a file name inside"),
    (lambda d: d["images"][0].update(file_name="/etc/passwd"), "not a file name inside"),
    (lambda d: d["images"][0].update(file_name="C:\\x.png"), "not a file name inside"),
    (lambda d: d["images"][0].update(file_name=""), "the file name is empty"),
    (lambda d: d["images"][0].update(file_name="imgs/missing.png"), "is not a file"),
    (lambda d: d["images"][0].update(width=640), "is 64x48, the labels say 640x48"),
    (lambda d: d["images"].append(dict(d["images"][0])), "image id 10 is given twice"),
    (lambda d: d["categories"].append({"id": 3, "name": "../../x"}), "category 3: its name cannot be an item's label"),
    (lambda d: d["categories"].append({"id": 4, "name": ""}), "category 4: its name cannot be an item's label: empty"),
    (lambda d: d["annotations"][0].update(image_id=99), "annotation 1: image_id 99 is not among the images"),
    (lambda d: d["annotations"][0].update(category_id=7), "annotation 1: category_id 7 is not among the categories"),
    (lambda d: d["annotations"][0].update(segmentation=[]), "annotation 1: it has no mask"),
    (lambda d: d["annotations"][0].update(segmentation=[[1, 2, 3, 4]]), "at least 3 x, y pairs"),
    (lambda d: d["annotations"][0].update(segmentation={"size": [48, 60], "counts": "0"}), "RLE is of size"),
    (lambda d: d["annotations"][0].update(segmentation={"size": [48, 64], "counts": [5]}), "annotation 1: RLE runs"),
    (lambda d: d.pop("categories"), "needs lists 'images' and 'categories'"),
    (lambda d: d["annotations"].append("x"), "an annotation is not an object"),
    (lambda d: d["images"].append({"file_name": "a.png"}), "an image entry needs an integer 'id'"),
    (lambda d: d["categories"].append({"name": "x"}), "a category needs an integer 'id'"),
])
def test_labels_that_cannot_be_scored_against_are_refused_with_the_reason(tmp_path, change, reason):
    data = {"images": tote_images(tmp_path, 1), "categories": [{"id": 1, "name": "duct_tape"}],
            "annotations": [{"id": 1, "image_id": 10, "category_id": 1, "segmentation": [[2, 2, 22, 2, 22, 12]]}]}
    change(data)
    path = tmp_path / "labels.json"
    path.write_text(json.dumps(data))
    with pytest.raises(AnnotationError, match=reason.replace("(", r"\(").replace(")", r"\)")):
        load_coco(path)


def test_a_file_that_is_not_coco_json_is_refused_and_an_empty_mask_left_out_with_a_note(tmp_path):
    (tmp_path / "binary.json").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff")
    with pytest.raises(AnnotationError, match="is not COCO JSON"):
        load_coco(tmp_path / "binary.json")
    with pytest.raises(AnnotationError, match="cannot read"):
        load_coco(tmp_path / "absent.json")
    images = tote_images(tmp_path, 1)
    labelled = load_coco(write_coco(tmp_path, images, [
        {"id": 5, "image_id": 10, "category_id": 2, "segmentation": [[100, 100, 110, 100, 110, 110]]}]))
    assert labelled.scenes[0].instance_items == {} and not labelled.scenes[0].instance_labels.any()
    assert labelled.notes == ["annotation 5 (windex) covers no pixel: left out"]


def test_a_folder_of_scenes_loads_as_the_shipped_tote_and_its_file_names_are_checked(tmp_path):
    shipped = load_labelled(SHIPPED_TOTE_SCENES)
    assert len(shipped.scenes) == 30 and shipped.names[:2] == ["0000", "0001"]
    folder = tmp_path / "scenes"
    folder.mkdir()
    meta = json.loads((SHIPPED_TOTE_SCENES / "0000.json").read_text())
    for name in (meta["image"], meta["instance_map"]):
        (folder / name).write_bytes((SHIPPED_TOTE_SCENES / name).read_bytes())
    meta["instances"][0]["item"] = "Laugh Out Loud Jokes"
    (folder / "0000.json").write_text(json.dumps(meta))
    assert load_labelled(folder).scenes[0].instance_items[1] == "laugh_out_loud_jokes"
    meta["instance_map"] = "../../0000_inst.png"
    (folder / "0000.json").write_text(json.dumps(meta))
    with pytest.raises(AnnotationError, match="0000.json: '../../0000_inst.png' is not a file name inside"):
        load_labelled(folder)
    with pytest.raises(AnnotationError, match="holds no scenes"):
        load_labelled(tmp_path)
    with pytest.raises(AnnotationError, match="a scene folder holds its own images: give no image folder"):
        load_labelled(SHIPPED_TOTE_SCENES, tmp_path)
    meta["instance_map"] = "0000_inst.png"
    (folder / "0000.json").write_text(json.dumps(meta))
    cv2.imwrite(str(folder / "0000_inst.png"), np.zeros((48, 64), np.uint16))
    with pytest.raises(AnnotationError, match="0000.json: its image is 640x480, its instance map 64x48"):
        load_labelled(folder)


def square_scene():
    """A 40x40 tote: duct_tape rows 0-9 x columns 0-9, windex rows 20-29 x columns 20-29, and a
    second windex rows 0-9 x columns 30-39."""
    labels = np.zeros((40, 40), np.uint16)
    labels[0:10, 0:10] = 1
    labels[20:30, 20:30] = 2
    labels[0:10, 30:40] = 3
    return InstanceScene(np.zeros((40, 40, 3), np.uint8), labels, {1: "duct_tape", 2: "windex", 3: "windex"})


def test_answers_are_scored_by_item_name_with_every_number_known():
    scene = square_scene()
    answer = np.zeros((40, 40), np.uint16)
    answer[0:10, 0:10] = 7  # duct_tape, exactly
    answer[20:30, 25:35] = 4  # the first windex, shifted 5 columns: IoU 50 / 150
    answer[30:35, 0:8] = 9  # a crayons where the tote is
    instances = [ServedInstance("windex", 0.9, 4, (27, 22)),  # the best windex's pick: on the windex
                 ServedInstance("duct_tape", 0.8, 7, (5, 5)),
                 ServedInstance("crayons", 0.5, 9, (3, 32))]
    scores = AnswerScores()
    codes = scores.add("tote", scene, answer, instances, round_trip_ms=20.0, inference_ms=15.0)
    summary = scores.summary()
    windex_iou = 100.0 * 50 / (200 + 100 - 50)
    assert summary["items"]["duct_tape"]["iou"] == 100.0
    assert summary["items"]["windex"]["iou"] == pytest.approx(windex_iou)
    assert summary["miou"] == pytest.approx((100.0 + windex_iou) / 2)
    # AP50: duct_tape's one answer hits; windex's (IoU 1/3) misses both of its true instances
    assert summary["items"]["duct_tape"]["mask_ap50"] == 100.0 and summary["items"]["windex"]["mask_ap50"] == 0.0
    assert summary["mask_ap50"] == 50.0 and summary["box_ap50"] == 50.0
    assert summary["items"]["windex"]["true_instances"] == 2
    # picks: each item whose largest instance shows 80 px or more is asked for once
    assert summary["picks"] == {"on the item": 2, "on another item": 0, "on the tote": 0, "nothing found": 0}
    assert summary["answered_not_labelled"] == {"crayons": 40}
    wrong = 50 + 50 + 100 + 40  # windex missed (its left half, all of the second), the shift's tote, crayons
    assert summary["wrong_pixel_percent"] == pytest.approx(100.0 * wrong / 1600)
    assert summary["wrong_pixels"] == pytest.approx({"item missed": 100.0 * 150 / wrong,
                                                     "false item": 100.0 * 90 / wrong, "another item": 0.0})
    assert summary["items"]["windex"]["taken_for"] == {"background": 150}
    assert np.count_nonzero(codes == 1) == 150 and np.count_nonzero(codes == 2) == 150
    assert np.count_nonzero(codes == 3) == 90 and np.count_nonzero(codes == 4) == 0
    assert summary["per_image"][0]["miou"] == pytest.approx((100.0 + windex_iou) / 2)
    assert summary["times_ms"]["round_trip_ms"]["p50"] == 20.0
    # a second image in which windex is taken for duct_tape and its pick lands on the other windex
    second = np.zeros((40, 40), np.uint16)
    second[20:30, 20:30] = 1
    second[0:10, 30:40] = 2
    scores.add("tote 2", scene, second, [ServedInstance("duct_tape", 0.7, 1, (25, 25)),
                                         ServedInstance("windex", 0.6, 2, (35, 5))])
    summary = scores.summary()
    assert summary["picks"] == {"on the item": 3, "on another item": 1, "on the tote": 0, "nothing found": 0}
    assert summary["items"]["duct_tape"]["picks"]["on another item"] == 1
    assert summary["items"]["windex"]["taken_for"] == {"background": 150, "duct_tape": 100}
    # duct_tape: 100 of its 200 true pixels found, and 100 of windex taken for it
    assert summary["items"]["duct_tape"]["iou"] == pytest.approx(100.0 * 100 / 300)
    report = report_markdown(summary, "labels.json", "the detection server (model v3)")
    assert "2 image(s) answered by the detection server (model v3)." in report
    assert "| duct_tape | 33.3 |" in report and "Answered but labelled in no image" in report


def test_an_answer_of_another_size_or_refused_is_said_and_a_missed_item_is_nothing_found():
    scene = square_scene()
    scores = AnswerScores()
    with pytest.raises(ValueError, match="the answer's labels are 20x20, the image 40x40"):
        scores.add("small", scene, np.zeros((20, 20), np.uint16), [])
    scores.add("empty", scene, np.zeros((40, 40), np.uint16), [])
    scores.refuse("broken", "image: truncated buffer")
    summary = scores.summary()
    assert summary["picks"]["nothing found"] == 2 and summary["miou"] == 0.0 and summary["mask_ap50"] == 0.0
    assert summary["refused"] == [{"image": "broken", "reason": "image: truncated buffer"}]
    assert math.isnan(summary["times_ms"]["round_trip_ms"]["p50"])
    # score.json is strict JSON: no NaN, which jq and most parsers outside Python refuse
    strict = json.loads(json.dumps(strict_json(summary), allow_nan=False))
    assert strict["times_ms"]["round_trip_ms"]["p50"] is None and strict["miou"] == 0.0


def test_error_codes_name_each_kind_of_pixel():
    truth = np.array([[0, 0, 1, 1, 2]])
    answer = np.array([[0, 3, 1, 0, 1]])
    assert error_codes(truth, answer).tolist() == [[0, 3, 1, 2, 4]]


def test_average_precision_takes_answers_by_score_and_each_true_instance_once():
    scene = square_scene()
    windex = scene.instance_labels == 2
    other = scene.instance_labels == 3
    answers = [PredictedInstance(2, 0.9, windex), PredictedInstance(2, 0.8, windex),  # a duplicate: a false one
               PredictedInstance(2, 0.3, other), PredictedInstance(1, 0.5, np.zeros((40, 40), bool))]
    scores = average_precision_50([scene], lambda image: answers, {1: "duct_tape", 2: "windex"})
    # windex: hit, miss, hit -> precision 1 at recall 1/2, 2/3 at recall 1: AP 0.5 + 0.5 x 2/3; duct_tape 0
    assert scores["mask_ap50"] == pytest.approx(100.0 * (0.5 + 0.5 * 2 / 3) / 2)
