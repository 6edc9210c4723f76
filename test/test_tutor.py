"""The tutor: box targets and decoding, training data, checkpoint safety, the shipped model."""
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import eta_seconds
from quickseg_ros.fusion import box_iou, mask_box
from quickseg_ros.networks import Tutor, decode_boxes
from quickseg_ros.recording import SAMPLE_RECORDING, load_recording
from quickseg_ros.tutor import (CHECKPOINT_FORMAT, SHIPPED_TUTOR, CheckpointError, TutorModel,
                                save_checkpoint_atomically)
from quickseg_ros.tutor_data import (Cutout, TutorSampler, centernet_targets, crop_region, item_longest_dimension_m,
                                     load_photo_cutouts, paste, platform_composite, zoom_region)

# The shipped tutor on the 8 novel views of test_shipped_tutor_..., with a margin for other CPUs.
MIN_MASK_IOU, MIN_BOX_IOU = 0.65, 0.75  # measured: 0.80 and 0.91


def test_box_targets_decode_back_to_the_boxes():
    boxes = [(10, 20, 40, 30), (100, 60, 25, 70), (200, 150, 90, 60)]
    heat, size, offset, _ = centernet_targets(boxes, 80, 60, 4)
    logits = torch.logit(torch.from_numpy(heat).clamp(1e-6, 1 - 1e-6))[None]
    (decoded, scores), = decode_boxes(logits, torch.from_numpy(size)[None], torch.from_numpy(offset)[None], 4,
                                      threshold=0.9)
    assert len(decoded) == 3 and torch.all(scores > 0.99)
    for box in boxes:
        assert max(box_iou(box, tuple(int(round(v)) for v in d)) for d in decoded.tolist()) > 0.9


def test_paste_updates_the_masks_of_what_it_covers():
    canvas = np.zeros((50, 50, 3), np.uint8)
    masks = []
    red = Cutout(np.full((10, 10, 3), (255, 0, 0), np.uint8), np.ones((10, 10), np.uint8))
    blue = Cutout(np.full((10, 10, 3), (0, 0, 255), np.uint8), np.ones((10, 10), np.uint8))
    paste(canvas, masks, red, 1.0, 20, 20, 0.0)
    paste(canvas, masks, blue, 1.0, 25, 25, 0.0)
    assert len(masks) == 2
    assert not np.logical_and(masks[0], masks[1]).any(), "an occluded pixel belongs to the top item only"
    assert (canvas[masks[1] > 0] == (0, 0, 255)).all()
    assert (canvas[masks[0] > 0] == (255, 0, 0)).all()
    assert int(masks[0].sum()) + int(masks[1].sum()) == int((canvas.sum(axis=2) > 0).sum())


def test_platform_composite_sizes_the_item_as_asked_or_by_the_frame():
    import cv2
    platform = np.zeros((480, 640, 3), np.uint8)
    bar = Cutout(np.full((20, 100, 3), 200, np.uint8), np.ones((20, 100), np.uint8))
    rng = np.random.default_rng(0)

    def longer_side(mask):  # of the rotated rectangle around the pasted bar, whatever its turn
        (_, _), (w, h), _ = cv2.minAreaRect(np.argwhere(mask > 0)[:, ::-1].astype(np.float32))
        return max(w, h)
    for _ in range(10):
        image, mask = platform_composite([platform], bar, rng, longer_side_px=(150.0, 150.0))
        assert 147 <= longer_side(mask) <= 153
        inside = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # edges are interpolated
        assert inside.sum() > 0.8 * 150 * 30 and (image[inside] == 200).all()
    for _ in range(10):  # by default 0.18-0.4 of the frame's height, whatever the item
        _, mask = platform_composite([platform], bar, rng)
        assert 0.18 * 480 - 3 <= longer_side(mask) <= 0.4 * 480 + 3


def test_item_photos_and_sizes_come_in_order_or_not_at_all(tmp_path):
    items = tmp_path / "arc2017" / "items"
    (items / "box").mkdir(parents=True)
    photo = np.zeros((60, 80, 3), np.uint8)
    photo[10:50, 20:60] = 180
    import cv2
    cv2.imwrite(str(items / "box" / "top.jpg"), photo)
    (items / "box" / "info.json").write_text('{"dimensions": [0.1, 0.25, 0.05]}')
    (cutout,) = load_photo_cutouts(tmp_path, ["box"])
    assert cutout.mask.sum() > 0.9 * 40 * 40
    assert item_longest_dimension_m(tmp_path, "box") == 0.25
    assert item_longest_dimension_m(tmp_path, "nothing_known") == 0.15
    with pytest.raises(ValueError, match="'missing'"):  # skipped, it would shift the labels after it
        load_photo_cutouts(tmp_path, ["box", "missing"])


def test_sampler_labels_match_the_pasted_items():
    rng = np.random.default_rng(3)
    cutouts = [Cutout(np.full((30, 20, 3), c, np.uint8), np.ones((30, 20), np.uint8)) for c in (60, 120, 250)]
    background = np.zeros((480, 640, 3), np.uint8)
    sampler = TutorSampler([], cutouts, [background], (160, 120))
    for _ in range(20):
        image, mask, boxes = sampler.sample(rng)
        assert image.shape == (120, 160, 3) and mask.shape == (120, 160)
        # The background is black and the items bright: the mask is where the image is bright
        # (up to resampling at edges).
        bright = image.max(axis=2) > 30
        agreement = np.logical_and(bright, mask > 0).sum() / max(1, np.logical_or(bright, mask > 0).sum())
        assert mask.sum() == 0 or agreement > 0.8
        for box in boxes:
            assert box is not None


def test_zoom_region_keeps_the_aspect_and_centre():
    region = zoom_region((100, 100, 40, 20), 2.0, 4 / 3)
    x, y, w, h = region
    assert abs(w / h - 4 / 3) < 0.05 and w == 80
    assert abs((x + w / 2) - 120) <= 1 and abs((y + h / 2) - 110) <= 1
    image = np.arange(480 * 640, dtype=np.float32).reshape(480, 640)
    crop = crop_region(image, (-10, -10, 20, 20), 20, 20, interpolation=0)
    assert crop[0, 0] == 0 and crop[15, 15] == image[5, 5]


def tiny_checkpoint(path, backbone="resnet18_half"):
    network = Tutor(backbone, 16)
    payload = {"format": CHECKPOINT_FORMAT, "version": 1,
               "architecture": {"network": "Tutor", "backbone": backbone, "head_channels": 16},
               "input_size": [64, 48], "state_dict": network.state_dict(), "metadata": {"training_data": "test"}}
    save_checkpoint_atomically(payload, path)
    return payload


def test_checkpoint_round_trip_and_prediction(tmp_path):
    tiny_checkpoint(tmp_path / "t.pt")
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    model = TutorModel.load(tmp_path / "t.pt")
    image = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    (prediction,) = model.predict([image])
    assert prediction.mask_probability.shape == (96, 128)
    assert prediction.boxes.ndim == 2 and prediction.boxes.shape[1] == 4
    (annotation,) = model.annotate([image])
    assert annotation.mask_probability.shape == (96, 128)


@pytest.mark.parametrize("bf16", ["1", "0"])
def test_a_loaded_tutor_holds_its_weights_in_the_cpus_precision_with_the_same_masks(tmp_path, monkeypatch, bf16):
    tiny_checkpoint(tmp_path / "t.pt")
    image = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    monkeypatch.setenv("QUICKSEG_BF16", "0")
    reference = TutorModel.load(tmp_path / "t.pt").predict([image])[0].mask_probability
    monkeypatch.setenv("QUICKSEG_BF16", bf16)
    model = TutorModel.load(tmp_path / "t.pt")
    assert model.use_bf16 == (bf16 == "1")
    assert {p.dtype for p in model.network.parameters()} == {torch.bfloat16 if bf16 == "1" else torch.float32}
    assert np.abs(model.predict([image])[0].mask_probability - reference).max() < (0.05 if bf16 == "1" else 1e-5)


def test_truncated_checkpoint_is_refused(tmp_path):
    tiny_checkpoint(tmp_path / "t.pt")
    data = (tmp_path / "t.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cannot be loaded safely"):
        TutorModel.load(tmp_path / "cut.pt")


class _Exploit:
    def __reduce__(self):
        return (os.system, (f"touch {_Exploit.marker}",))


def test_checkpoint_carrying_code_is_refused_and_never_run(tmp_path):
    _Exploit.marker = tmp_path / "pwned"
    with open(tmp_path / "evil.pt", "wb") as f:
        pickle.dump({"format": CHECKPOINT_FORMAT, "payload": _Exploit()}, f)
    with pytest.raises(CheckpointError, match="cannot be loaded safely"):
        TutorModel.load(tmp_path / "evil.pt")
    assert not _Exploit.marker.exists()


def test_checkpoint_of_another_kind_or_architecture_is_refused(tmp_path):
    torch.save({"format": "something-else", "state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="is not a quickseg-tutor checkpoint"):
        TutorModel.load(tmp_path / "other.pt")
    payload = tiny_checkpoint(tmp_path / "t.pt")
    payload["architecture"]["backbone"] = "resnet34"
    torch.save(payload, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="does not fit the tutor network"):
        TutorModel.load(tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        TutorModel.load(tmp_path / "missing.pt")


def test_shipped_tutor_is_small_known_only_and_labels_novel_items():
    """The shipped checkpoint exists, fits the 25 MB budget, was trained on known items only,
    and labels novel items of the sample recording it never saw (thresholds well below the
    benchmark's figures: this guards against a broken or wrong checkpoint, it measures nothing)."""
    import cv2

    from quickseg_ros.annotator import Annotator

    assert SHIPPED_TUTOR.is_file(), "quickseg_ros/data/tutor.pt must ship with the package"
    assert SHIPPED_TUTOR.stat().st_size <= 25 * 1024 * 1024
    model = TutorModel.load(SHIPPED_TUTOR)
    training = model.metadata["training_data"]
    assert training["items"].startswith("known only") and "windex" not in training["known_items"]
    recording = load_recording(SAMPLE_RECORDING)
    annotator = Annotator(model)
    mask_ious, box_ious = [], []
    for item in [i for i in recording.items if i.split == "novel"]:
        paths = [recording.images(camera, item)[4] for camera in ("cam1", "cam3")]
        images = [cv2.imread(str(p))[:, :, ::-1].copy() for p in paths]
        for path, annotation in zip(paths, annotator.annotate(images)):
            truth = cv2.imread(str(recording.mask(camera_of(path), item, path)), cv2.IMREAD_GRAYSCALE) > 127
            predicted = annotation.fused.mask > 0
            mask_ious.append(np.logical_and(predicted, truth).sum() / np.logical_or(predicted, truth).sum())
            box_ious.append(box_iou(mask_box(truth), annotation.final_box))
    assert np.mean(mask_ious) > MIN_MASK_IOU, mask_ious
    assert np.mean(box_ious) > MIN_BOX_IOU, box_ious


def test_the_annotators_mask_threshold_decides_which_tutor_pixels_are_the_item():
    """Unrefined, the fused mask (p_m > p_b) is the tutor's probability above the threshold: a
    lower threshold keeps every pixel of a higher one and more; outside (0, 1) is refused."""
    import cv2

    from quickseg_ros.annotator import Annotator

    model = TutorModel.load(SHIPPED_TUTOR)
    recording = load_recording(SAMPLE_RECORDING)
    item = next(i for i in recording.items if i.split == "novel")
    image = cv2.imread(str(recording.images("cam1", item)[4]))[:, :, ::-1].copy()
    (probability,) = [p.mask_probability for p in model.annotate([image])]
    masks = {}
    for threshold in (0.1, 0.5):
        (annotation,) = Annotator(model, mask_threshold=threshold, refine=None).annotate([image])
        masks[threshold] = annotation.fused.mask > 0
        np.testing.assert_array_equal(masks[threshold], probability > threshold)
    assert masks[0.5].sum() > 0 and np.all(masks[0.1][masks[0.5]]) and masks[0.1].sum() > masks[0.5].sum()
    for threshold in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match="mask threshold must be within"):
            Annotator(model, mask_threshold=threshold)


def camera_of(path: Path) -> str:
    return path.parent.parent.name


def test_find_boxes_runs_each_image_at_its_own_size():
    """What the instance detector's mosaic needs: boxes in each image's own pixels, whatever its
    size (padded to the stride, not resized), equal sizes batched without changing the answer."""
    import cv2

    model = TutorModel.load(SHIPPED_TUTOR)
    recording = load_recording(SAMPLE_RECORDING)
    item = next(i for i in recording.items if i.split == "novel")
    path = recording.images("cam2", item)[3]
    frame = cv2.resize(cv2.imread(str(path))[:, :, ::-1], (320, 240), interpolation=cv2.INTER_AREA)
    truth = cv2.resize((cv2.imread(str(recording.mask("cam2", item, path)), cv2.IMREAD_GRAYSCALE) > 127)
                       .astype(np.uint8), (320, 240), interpolation=cv2.INTER_NEAREST)
    x, y, w, h = mask_box(truth > 0)
    odd = np.ascontiguousarray(frame[max(0, y - 30):y + h + 17, max(0, x - 25):x + w + 9])  # no multiple of 32
    together = model.find_boxes([frame, odd, frame])
    alone = [model.find_boxes([image])[0] for image in (frame, odd)]
    for (boxes, scores), (single_boxes, single_scores) in zip(together, alone + alone[:1]):
        assert len(boxes) >= 1 and len(boxes) == len(single_boxes)
        assert np.allclose(boxes, single_boxes, atol=2.0) and np.allclose(scores, single_scores, atol=0.05)
    assert box_iou(tuple(together[0][0][0]), (x, y, w, h)) > 0.5
    ox, oy = max(0, x - 25), max(0, y - 30)  # the crop's box, back in the frame, is the same item
    cx, cy, cw, ch = together[1][0][0]
    assert box_iou((cx + ox, cy + oy, cw, ch), (x, y, w, h)) > 0.5


def test_training_checkpoint_is_fp16_with_its_provenance_and_loads(tmp_path):
    from quickseg_ros.tutor_training import checkpoint_payload

    history = [(0.5 * k, 3.0 - 0.01 * k) for k in range(25)]
    payload = checkpoint_payload(Tutor("resnet18_half", 16), (64, 48), {"items": "test"},
                                 {"steps": 25, "images_seen": 200, "history": history})
    assert all(v.dtype == torch.float16 for v in payload["state_dict"].values() if v.is_floating_point())
    metadata = payload["metadata"]
    assert metadata["training_data"] == {"items": "test"} and metadata["steps"] == 25
    assert metadata["images_seen"] == 200 and metadata["loss_history"] == [[0.0, 3.0], [5.0, 2.9], [10.0, 2.8]]
    save_checkpoint_atomically(payload, tmp_path / "tutor.pt")
    assert TutorModel.load(tmp_path / "tutor.pt").input_size == (64, 48)


@pytest.mark.parametrize("arguments", [["--minutes", "0"], ["--minutes", "nan"], ["--samples", "0"]])
def test_train_tutor_refuses_an_empty_budget_before_drawing_samples(arguments, tmp_path, capsys):
    from quickseg_ros.tutor_training import main

    # a missing data folder shows it is refused before anything is loaded
    with pytest.raises(SystemExit):
        main(["--data", str(tmp_path / "no data"), "--out", str(tmp_path / "tutor.pt"), *arguments])
    assert "--minutes must be positive and --samples at least 1" in capsys.readouterr().err
    assert not (tmp_path / "tutor.pt").exists()


def test_training_shows_progress_whose_eta_stays_inside_the_time_budget(capsys):
    from quickseg_ros.tutor_training import train

    cutouts = [Cutout(np.full((30, 20, 3), c, np.uint8), np.ones((30, 20), np.uint8)) for c in (60, 250)]
    sampler = TutorSampler([], cutouts, [np.zeros((480, 640, 3), np.uint8)], (64, 48))
    _, stats = train(sampler, minutes=0.05, samples=8, batch_size=2, backbone="resnet18_half", log=lambda *_: None)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[train tutor]")]
    assert stats["steps"] >= 1 and lines
    # the first line comes after one step: timed before that step, it once said "ETA 451h19m" for a 50-minute budget
    assert all(eta_seconds(line) <= 3 for line in lines if "ETA" in line), lines
    assert "ETA" in lines[0] and "images/s" in lines[0]
