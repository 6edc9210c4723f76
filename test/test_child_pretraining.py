"""The child's start pretrained on known items: its data, its checkpoint, the shipped one."""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import eta_seconds
from quickseg_ros.child import SHIPPED_START, SHIPPED_STARTS, START_FORMAT, ChildConfig, ChildTrainer, shipped_start
from quickseg_ros.child_pretraining import (HELD_OUT_BACKGROUNDS, known_item_images, pretrain, pretraining_config,
                                            start_payload, training_bases)
from quickseg_ros.tutor import (SHIPPED_TUTOR, CheckpointError, half_precision, load_checkpoint,
                                save_checkpoint_atomically)
from quickseg_ros.tutor_data import load_split

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
TINY = replace(pretraining_config("resnet18_half", 16), train_size=(64, 48), batch_size=4, bf16=False)
needs_data = pytest.mark.skipif(not (DATA / "arc2017").is_dir(), reason="../shared/data is not here")


def test_the_start_is_pretrained_with_every_backbone_stage_learning():
    # the shipped start was made so; a cell's child freezes the stem and first stage of it
    config = pretraining_config()
    assert config.frozen_stages == 0 and ChildConfig().frozen_stages == 1
    # and with SGD at lr 0.01, the defaults of its day, whatever a cell's child now trains with
    assert (config.optimizer, config.learning_rate) == ("sgd", 0.01)

    def convolutions(trainer, part):
        return [m.weight for m in part(trainer.model.backbone).modules() if isinstance(m, torch.nn.Conv2d)]

    learning = ChildTrainer(config, {1: "a"}, start_checkpoint=None)
    assert all(w.requires_grad for w in convolutions(learning, lambda b: b))  # BN is frozen either way
    frozen = ChildTrainer(ChildConfig(), {1: "a"}, start_checkpoint=None)
    for early in (lambda b: b.stem, lambda b: b.stages[0]):
        assert not any(w.requires_grad for w in convolutions(frozen, early))
    assert all(w.requires_grad for w in convolutions(frozen, lambda b: b.stages[1]))


@needs_data
def test_known_item_images_are_views_or_platform_composites_with_exact_masks():
    images = known_item_images(DATA, ["crayons", "avery_binder"], composites_per_item=3, seed=1)
    assert sorted(images) == ["avery_binder", "crayons"]
    assert len(images["crayons"]) == 60  # 5 cameras x 12 turntable steps
    assert len(images["avery_binder"]) == 3  # no rendering: its photo on empty platforms
    for pairs in images.values():
        for image, mask in pairs:
            assert image.shape == (480, 640, 3) and mask.shape == (480, 640)
            assert set(np.unique(mask)) == {0, 1}
            assert 0.002 < mask.mean() < 0.5
    again = known_item_images(DATA, ["avery_binder"], composites_per_item=3, seed=1)
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(images["avery_binder"], again["avery_binder"]))


@needs_data
def test_training_bases_leave_out_the_test_scenes_backgrounds():
    bases = training_bases(DATA, (64, 48))
    every = sorted((DATA / "arc2017" / "backgrounds").glob("*.jpg"))
    assert len(bases) == len(every) - len(HELD_OUT_BACKGROUNDS) and all(b.shape == (48, 64, 3) for b in bases)
    assert all((DATA / "arc2017" / "backgrounds" / f"{name}.jpg").is_file() for name in HELD_OUT_BACKGROUNDS)


def test_start_keeps_backbone_and_head_and_a_new_child_gets_a_classifier_of_its_own(tmp_path):
    rng = np.random.default_rng(0)
    images = {}
    for label, colour in (("red", (220, 30, 30)), ("blue", (30, 30, 220))):
        pairs = []
        for _ in range(4):
            image = np.full((480, 640, 3), 128, np.uint8)
            mask = np.zeros((480, 640), np.uint8)
            x, y = rng.integers(0, 500), rng.integers(0, 340)
            image[y:y + 120, x:x + 120], mask[y:y + 120, x:x + 120] = colour, 1
            pairs.append((image, mask))
        images[label] = pairs
    bases = [np.full((48, 64, 3), 90, np.uint8)]
    trainer, history = pretrain(images, bases, minutes=0.05, config=TINY, tutor=None)
    assert history and trainer.state.images_seen >= 4
    payload = start_payload(trainer, {"items": "test"}, history)
    assert payload["format"] == START_FORMAT
    assert not any(k.startswith("classifier.") for k in payload["state_dict"])
    save_checkpoint_atomically(payload, tmp_path / "start.pt")

    child = ChildTrainer(TINY, {1: "a", 2: "b", 3: "c"}, start_checkpoint=tmp_path / "start.pt")
    for name, module in (("backbone", child.model.backbone), ("head", child.model.head)):
        for key, value in module.state_dict().items():
            expected = trainer.model.state_dict()[f"{name}.{key}"]
            assert torch.allclose(value.float(), expected.float(), atol=1e-2 * (1 + expected.abs().max())), key
    assert child.model.num_classes == 4  # its own items, not the known ones

    with pytest.raises(CheckpointError, match="16 head channels, the child 32"):
        ChildTrainer(ChildConfig(backbone="resnet18_half", head_channels=32), {1: "a"},
                     start_checkpoint=tmp_path / "start.pt")


def test_shipped_weights_are_halved_unless_a_value_is_beyond_fp16s_range():
    # a batch norm's running variance of 1.8e5 had become inf in fp16: every output through it NaN
    state = {"conv.weight": torch.tensor([0.5, -2.0]), "norm.running_var": torch.tensor([1.0, 1.8e5]),
             "norm.num_batches_tracked": torch.tensor(7), "classifier.weight": torch.ones(2)}
    shipped = half_precision(state, drop_prefix="classifier.")
    assert set(shipped) == {"conv.weight", "norm.running_var", "norm.num_batches_tracked"}
    assert shipped["conv.weight"].dtype == torch.float16 and torch.equal(shipped["conv.weight"].float(),
                                                                         state["conv.weight"])
    assert shipped["norm.running_var"].dtype == torch.float32 and torch.equal(shipped["norm.running_var"],
                                                                              state["norm.running_var"])
    assert shipped["norm.num_batches_tracked"].dtype == torch.int64


@pytest.mark.parametrize("backbone, head_channels", sorted(SHIPPED_STARTS))
def test_shipped_starts_are_small_load_safely_and_saw_known_items_only(backbone, head_channels):
    path = shipped_start(backbone, head_channels)
    assert path.is_file(), f"quickseg_ros/data/{path.name} must ship with the package"
    assert path.stat().st_size <= 25 * 1024 * 1024
    payload = load_checkpoint(path, START_FORMAT)
    assert payload["architecture"]["backbone"] == backbone
    assert payload["architecture"]["head_channels"] == head_channels
    trained_on = set(payload["metadata"]["training_data"]["known_items"])
    if (DATA / "arc2017").is_dir():
        split = load_split(DATA)
        assert trained_on and trained_on <= set(split["known"]) and not trained_on & set(split["novel"])
    child = ChildTrainer(ChildConfig(backbone=backbone, head_channels=head_channels), {1: "novel item"},
                         start_checkpoint=path)
    assert child.model.num_classes == 2


def test_the_default_child_has_the_default_start_and_another_shape_is_told_how_to_make_one():
    assert shipped_start(ChildConfig().backbone, ChildConfig().head_channels) == SHIPPED_START
    with pytest.raises(CheckpointError, match="no child start ships for a resnet50 child with 128 head channels.*"
                                              "pretrain_child --backbone resnet50 --head-channels 128"):
        shipped_start("resnet50", 128)
    with pytest.raises(CheckpointError, match="no child start ships"):
        shipped_start("resnet18", 64)  # a shipped backbone with another head width does not fit either


@needs_data
def test_pretrain_child_command_writes_a_start_a_new_child_can_use(tmp_path, capsys):
    from quickseg_ros.child_pretraining import main

    main(["--data", str(DATA), "--minutes", "0.05", "--out", str(tmp_path / "start.pt")])
    printed = capsys.readouterr().out
    assert "child pretraining on 20 known items" in printed and "ETA" in printed
    # every line after a step, within the 3 s budget (timed before the step, the first line's ETA was absurd)
    progress = [line for line in printed.splitlines() if line.startswith("[pretraining") and "ETA" in line]
    assert progress and all(eta_seconds(line) <= 3 for line in progress), progress
    payload = load_checkpoint(tmp_path / "start.pt", START_FORMAT)
    assert payload["metadata"]["training_data"]["known_items"] == sorted(load_split(DATA)["known"])
    assert payload["metadata"]["images_seen"] > 0
    # the default child's shape; the shipped tutor is a resnet18, so this one starts from scratch
    assert payload["architecture"] == {"network": "Segmenter", "backbone": ChildConfig().backbone,
                                       "head_channels": ChildConfig().head_channels}
    assert payload["metadata"]["training_data"]["started_from"] == "scratch (no tutor)"
    assert (tmp_path / "start_training.png").stat().st_size > 1000
    child = ChildTrainer(ChildConfig(), {1: "a"}, start_checkpoint=tmp_path / "start.pt")
    started = {k: v.float() for k, v in payload["state_dict"].items()}
    for name, value in child.model.state_dict().items():  # every part but the new classifier came from the start
        if not name.startswith("classifier."):
            assert torch.equal(value.float(), started[name]), name


@needs_data
def test_pretrain_child_makes_a_start_of_another_shape_from_the_tutor_that_fits_it(tmp_path, capsys):
    from quickseg_ros.child_pretraining import main

    out = tmp_path / "resnet18.pt"
    # the shipped tutor's backbone is a resnet18: it cannot start a half-width child, said before any training
    with pytest.raises(SystemExit):
        main(["--data", str(DATA), "--minutes", "0.05", "--backbone", "resnet18_half", "--tutor", str(SHIPPED_TUTOR),
              "--out", str(out)])
    assert "has a resnet18 backbone, the child a resnet18_half" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--data", str(DATA), "--minutes", "0.05", "--head-channels", "0", "--out", str(out)])
    assert "--head-channels must be positive" in capsys.readouterr().err
    for minutes in ("0", "-1", "nan"):
        with pytest.raises(SystemExit):
            main(["--data", str(DATA), "--minutes", minutes, "--out", str(out)])
        assert "--minutes must be positive" in capsys.readouterr().err
    assert not out.exists()

    main(["--data", str(DATA), "--minutes", "0.05", "--backbone", "resnet18", "--head-channels", "128",
          "--out", str(out)])
    payload = load_checkpoint(out, START_FORMAT)
    assert payload["architecture"] == {"network": "Segmenter", "backbone": "resnet18", "head_channels": 128}
    assert payload["metadata"]["training_data"]["started_from"] == SHIPPED_TUTOR.name
    ChildTrainer(ChildConfig(backbone="resnet18", head_channels=128), {1: "a"}, start_checkpoint=out)
    with pytest.raises(CheckpointError, match="resnet18 backbone, the child a resnet18_half"):
        ChildTrainer(ChildConfig(), {1: "a"}, start_checkpoint=out)


def test_a_start_of_another_kind_is_refused_with_the_formats_it_may_be(tmp_path):
    trainer = ChildTrainer(TINY, {1: "a"})
    trainer.save(tmp_path)  # a child checkpoint, not a start
    with pytest.raises(CheckpointError, match="is not a quickseg-child-start or quickseg-tutor checkpoint"):
        ChildTrainer(TINY, {1: "a"}, start_checkpoint=tmp_path / "child_000001.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        ChildTrainer(TINY, {1: "a"}, start_checkpoint=tmp_path / "missing.pt")
