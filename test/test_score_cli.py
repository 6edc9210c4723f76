"""quickseg_score, a cell scored on the team's own labelled images through the service a planner
calls: its usage and file errors, and against a real detection server serving a child that has
learnt red and blue squares, scores that must be what the server's own answers give, a perfect
score on labels that are those answers, and its acceptance gate."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from rclpy.parameter import Parameter

from conftest import call_service, wait_until
from quickseg_msgs.srv import DetectInstances
from quickseg_ros.acceptance import encode_rle
from quickseg_ros.child import ChildTrainer
from quickseg_ros.child_eval import PICK_OUTCOMES
from quickseg_ros.image_conversion import array_to_image_msg, image_msg_to_array
from quickseg_ros.nodes.detection_server import DetectionServer
from quickseg_ros.nodes.score import picture_name
from test_child_trainer import TINY, toy_batch

BIN = Path(sys.executable).parent


def run(*words, timeout=120):
    return subprocess.run([str(BIN / "quickseg_score"), *map(str, words)], capture_output=True, text=True,
                          timeout=timeout)


def test_usage_and_unreadable_labels_are_said_plainly(tmp_path):
    missing = run(tmp_path / "absent.json")
    assert missing.returncode == 2 and f"cannot read '{tmp_path / 'absent.json'}'" in missing.stderr
    (tmp_path / "labels.json").write_text(json.dumps({"images": [{"id": 1, "file_name": "../tote.png"}],
                                                      "categories": []}))
    outside = run(tmp_path / "labels.json")
    assert outside.returncode == 2 and "'../tote.png' is not a file name inside" in outside.stderr
    gate = run(tmp_path / "labels.json", "--require-miou", "150")
    assert gate.returncode == 2 and "--require-miou is a percentage, in [0, 100]: got 150" in gate.stderr
    pictures = run(tmp_path / "labels.json", "--pictures", "-1")
    assert pictures.returncode == 2 and "--pictures must be 0 or more" in pictures.stderr
    assert picture_name(3, "totes/left bin #2.jpg") == "003_left_bin__2.png"


def test_an_output_folder_that_cannot_be_made_is_said_before_any_request(tmp_path):
    image = np.zeros((48, 64, 3), np.uint8)
    labels_file = coco_of([image], [[("red", np.pad(np.ones((10, 10), bool), ((0, 38), (0, 54))))]], tmp_path)
    (tmp_path / "taken").write_text("a file, not a folder")
    blocked = run(labels_file, "-o", tmp_path / "taken", "--timeout", "1")
    assert blocked.returncode == 2 and f"cannot write into '{tmp_path / 'taken'}'" in blocked.stderr


def square_tote(rng):
    """A 128x96 image of red, blue and green squares, as the toy child learnt red and blue (at
    twice its size), and its class image (1 red, 2 blue, 3 green)."""
    images, labels = toy_batch(rng, [1, 2, 3], 1)
    return np.kron(images[0], np.ones((2, 2, 1), np.uint8)), np.kron(labels[0], np.ones((2, 2), np.int64))


NAMES = {1: "red", 2: "blue", 3: "green"}


def coco_of(images, masks_of, folder: Path) -> Path:
    """COCO JSON of the images (written as PNGs) and, per image, its (label, mask) instances:
    the odd ones as polygons (a square's corners), the even ones as compressed run lengths."""
    names = {label: class_id for class_id, label in NAMES.items()}
    entries, annotations = [], []
    for k, (image, masks) in enumerate(zip(images, masks_of)):
        cv2.imwrite(str(folder / f"tote_{k}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        entries.append({"id": k, "file_name": f"tote_{k}.png", "width": image.shape[1], "height": image.shape[0]})
        for label, mask in masks:
            rows, cols = np.nonzero(mask)
            square = mask.sum() == (np.ptp(rows) + 1) * (np.ptp(cols) + 1)
            if len(annotations) % 2 and square:
                x0, y0, x1, y1 = cols.min(), rows.min(), cols.max() + 1, rows.max() + 1
                segmentation = [[int(v) for v in (x0, y0, x1, y0, x1, y1, x0, y1)]]
            else:
                segmentation = encode_rle(mask)
            annotations.append({"id": len(annotations) + 1, "image_id": k, "category_id": names[label],
                                "segmentation": segmentation})
    path = folder / "labels.json"
    path.write_text(json.dumps({"images": entries, "annotations": annotations,
                                "categories": [{"id": 1, "name": "Red"}, {"id": 2, "name": "blue"},
                                               {"id": 3, "name": "green"}]}))
    return path


@pytest.fixture(scope="module")
def square_child(tmp_path_factory):
    """A checkpoint of the tiny child trained on red and blue squares (its test: test_child_trainer)."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    trainer = ChildTrainer(TINY, {1: "red", 2: "blue"})
    for _ in range(150):
        trainer.train_step(*toy_batch(rng, [1, 2]))
    folder = tmp_path_factory.mktemp("square_child")
    trainer.save(folder)
    return folder


def test_against_a_real_server_it_scores_what_the_server_answers(ros, tmp_path, square_child):
    server = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(square_child)), Parameter("camera", value="")]))
    assert wait_until(lambda: server.model is not None, timeout=30)
    rng = np.random.default_rng(7)
    totes = [square_tote(rng) for _ in range(6)]
    # the truth: each square an instance (two squares of one colour that touch are one), drawn 2 px
    # inside the square's edge on every other image (a labelling tool's care), green squares
    # too, which the child was never taught
    truth = []
    for k, (_, labels) in enumerate(totes):
        instances = []
        for class_id, label in NAMES.items():
            count, pieces = cv2.connectedComponents((labels == class_id).astype(np.uint8), connectivity=4)
            for piece in range(1, count):
                mask = pieces == piece
                if k % 2:
                    mask = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
                if mask.any():
                    instances.append((label, mask))
        truth.append(instances)
    assert any(label == "green" for instances in truth for label, _ in instances)
    labels_file = coco_of([image for image, _ in totes], truth, tmp_path)
    scored = run(labels_file, "-o", tmp_path / "score", "--require-miou", "40", "--pictures", "2")
    assert scored.returncode == 0, scored.stdout + scored.stderr
    summary = json.loads((tmp_path / "score" / "score.json").read_text())

    # the same images straight to the service, scored here by plain mask arithmetic
    client = ros.node("planner").create_client(DetectInstances, "/detect_instances")
    hits = {label: [0, 0] for label in NAMES.values()}  # label -> [intersection, union] over all images
    picks = dict.fromkeys(PICK_OUTCOMES, 0)
    answered = 0
    for (image, _), instances in zip(totes, truth):
        reply = call_service(client, DetectInstances.Request(image=array_to_image_msg(image, "rgb8")))
        assert reply.success
        answer = image_msg_to_array(reply.result.instance_labels)
        answered += len(reply.result.instances)
        for label in NAMES.values():
            ours = np.isin(answer, [i.instance_id for i in reply.result.instances if i.label == label])
            theirs = np.zeros(answer.shape, bool)
            for mask in (mask for other, mask in instances if other == label):
                theirs |= mask
            hits[label][0] += np.count_nonzero(ours & theirs)
            hits[label][1] += np.count_nonzero(ours | theirs)
        for label in sorted({label for label, mask in instances if mask.sum() >= 80}):
            best = next((i for i in reply.result.instances if i.label == label), None)
            under = [other for other, mask in instances if best is not None and mask[best.pick_y, best.pick_x]]
            picks["nothing found" if best is None else "on the tote" if not under
                  else "on the item" if under[-1] == label else "on another item"] += 1
    assert answered >= 6, "the child has learnt the squares: the comparison below means something"
    iou = {label: 100.0 * i / u for label, (i, u) in hits.items()}
    assert 50 < iou["red"] < 100 and 50 < iou["blue"] < 100 and iou["green"] == 0.0
    for label in NAMES.values():
        assert summary["items"][label]["iou"] == pytest.approx(iou[label])
    assert summary["miou"] == pytest.approx(sum(iou.values()) / 3)
    assert summary["picks"] == picks and picks["nothing found"] > 0 and picks["on the item"] > 0
    assert summary["images"] == 6 and summary["model_versions"] == [1]
    assert f"mIoU {summary['miou']:.1f}** over the 3 labelled item(s)" in scored.stdout
    assert f"met: mIoU {summary['miou']:.1f} % against the 40 % required" in scored.stdout
    errors = sorted((tmp_path / "score" / "errors").iterdir())
    assert len(errors) == 2 and cv2.imread(str(errors[0])).shape == (96, 3 * 128, 3), "truth | answer | errors"
    worst = sorted(summary["per_image"], key=lambda i: -i["wrong_percent"])[:2]
    assert [e.name for e in errors] == sorted(picture_name(int(i["name"][5]), i["name"]) for i in worst)
    assert (tmp_path / "score" / "per_item_iou.png").stat().st_size > 0
    assert (tmp_path / "score" / "score.md").read_text() in scored.stdout

    # labels that are the server's own answers score perfectly
    own = []
    for image, _ in totes:
        reply = call_service(client, DetectInstances.Request(image=array_to_image_msg(image, "rgb8")))
        answer = image_msg_to_array(reply.result.instance_labels)
        own.append([(i.label, answer == i.instance_id) for i in reply.result.instances])
    (tmp_path / "own").mkdir()
    perfect = run(coco_of([image for image, _ in totes], own, tmp_path / "own"), "-o", tmp_path / "own_score")
    assert perfect.returncode == 0, perfect.stdout + perfect.stderr
    best = json.loads((tmp_path / "own_score" / "score.json").read_text())
    assert best["miou"] == 100.0 and best["mask_ap50"] == 100.0 and best["box_ap50"] == 100.0
    assert best["picks"]["on the item"] == best["picks_asked"] > 0 and best["wrong_pixel_percent"] == 0.0

    # the gate: a share of picks not reached is exit status 1, said
    strict = run(labels_file, "--require-picks", "100", "--require-miou", "40")
    assert strict.returncode == 1
    assert f"met: mIoU {summary['miou']:.1f} % against the 40 % required" in strict.stdout
    shown = summary["pick_on_item_percent"]
    assert f"NOT MET: picks on the item asked for {shown:.1f} % against the 100 % required" in strict.stdout


def test_a_gate_on_answers_from_two_models_is_not_met(ros, tmp_path, square_child):
    folder = tmp_path / "checkpoints"
    shutil.copytree(square_child, folder)
    server = ros.add(DetectionServer(context=ros.context, parameter_overrides=[
        Parameter("checkpoint_dir", value=str(folder)), Parameter("camera", value="")]))
    assert wait_until(lambda: server.model is not None, timeout=30)
    second = ChildTrainer.resume(folder / "child_000001.pt").save(folder)
    answer = server.detect

    def answer_then_take_the_next_checkpoint(*args, **kwargs):  # as a trainer's checkpoint mid-score
        result = answer(*args, **kwargs)
        if server.model.version == 1:
            assert server._load(second)
        return result
    server.detect = answer_then_take_the_next_checkpoint
    rng = np.random.default_rng(3)
    totes = [square_tote(rng) for _ in range(3)]
    truth = [[(NAMES[c], labels == c) for c in NAMES if (labels == c).any()] for _, labels in totes]
    labels_file = coco_of([image for image, _ in totes], truth, tmp_path)
    gated = run(labels_file, "--require-miou", "0")
    assert gated.returncode == 1, gated.stdout + gated.stderr
    assert ("NOT MET: the answers came from 2 models (v1, v2): the trainer wrote a checkpoint while scoring. "
            "Pin one first (quickseg_models serve 2), then score again") in gated.stdout
    again = run(labels_file, "--require-miou", "0")  # every answer from version 2 now
    assert again.returncode == 0 and "NOT MET" not in again.stdout, again.stdout


def test_no_server_answering_is_exit_status_2(tmp_path):
    image = np.zeros((48, 64, 3), np.uint8)
    labels_file = coco_of([image], [[("red", np.pad(np.ones((10, 10), bool), ((0, 38), (0, 54))))]], tmp_path)
    alone = run(labels_file, "--timeout", "1", "--ros-args", "-r", "__ns:=/no_cell_here")
    assert alone.returncode == 2
    assert "no /no_cell_here/detect_instances service within 1 s: is the detection_server running" in alone.stderr
