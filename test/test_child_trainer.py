"""Online child training: it learns, grows classes without restarting, resumes exactly."""
import copy
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from quickseg_ros.child import (EDGE_RADIUS, ChildConfig, ChildModel, ChildTrainer, ScaledDetectors, apparent_size_ratio,
                                class_probabilities, detection_input_size, follow_edges, learning_rate_doubt,
                                scale_at_distance)
from quickseg_ros.networks import BF16_ENV, Tutor, normalise
from quickseg_ros.tutor import CHECKPOINT_FORMAT, CheckpointError, save_checkpoint_atomically

TINY = ChildConfig(backbone="resnet18_half", head_channels=16, train_size=(64, 48), batch_size=4,
                   optimizer="sgd", learning_rate=0.05, lr_step_iterations=10_000, frozen_stages=0, bf16=False)
COLOURS = {1: (220, 30, 30), 2: (30, 30, 220), 3: (30, 200, 30)}


def toy_batch(rng, classes, n=4):
    images = np.full((n, 48, 64, 3), 128, np.uint8)
    labels = np.zeros((n, 48, 64), np.int64)
    for i in range(n):
        for class_id in rng.choice(classes, size=2):
            x, y = rng.integers(0, 44), rng.integers(0, 28)
            images[i, y:y + 20, x:x + 20] = COLOURS[int(class_id)]
            labels[i, y:y + 20, x:x + 20] = class_id
    return images, labels


def miou(trainer, rng, classes):
    model = ChildModel(trainer.model, trainer.state.labels, (64, 48))
    ious = []
    for _ in range(4):
        images, labels = toy_batch(rng, classes, 1)
        predicted = model.probabilities(images[0]).argmax(axis=0)
        for c in classes:
            union = np.logical_or(predicted == c, labels[0] == c).sum()
            if union:
                ious.append(np.logical_and(predicted == c, labels[0] == c).sum() / union)
    trainer.model.train()
    return float(np.mean(ious))


def test_learns_grows_a_class_in_place_and_keeps_the_old_ones():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    trainer = ChildTrainer(TINY, {1: "red", 2: "blue"})
    for _ in range(120):
        trainer.train_step(*toy_batch(rng, [1, 2]))
    before = miou(trainer, rng, [1, 2])
    assert before > 0.6, before
    old_rows = trainer.model.classifier.weight[:3].detach().clone()
    assert trainer.set_labels({1: "red", 2: "blue", 3: "green"}) == [3]
    assert trainer.model.num_classes == 4 and torch.equal(trainer.model.classifier.weight[:3], old_rows)
    for _ in range(120):
        trainer.train_step(*toy_batch(rng, [1, 2, 3]))
    assert miou(trainer, rng, [3]) > 0.5
    assert miou(trainer, rng, [1, 2]) > before - 0.1
    assert trainer.state.iteration == 240 and trainer.state.images_seen == 960


def test_a_forgotten_class_is_never_predicted_nor_learnt_again_and_the_others_carry_on(tmp_path):
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    trainer = ChildTrainer(TINY, {1: "red", 2: "blue", 3: "green"})
    for _ in range(150):
        trainer.train_step(*toy_batch(rng, [1, 2, 3]))
    images, labels = toy_batch(np.random.default_rng(5), [2], 1)
    taught = ChildModel(trainer.model, trainer.state.labels, (64, 48))
    assert (taught.probabilities(images[0]).argmax(axis=0) == 2).mean() > 0.5 * (labels[0] == 2).mean()
    # the detection server, before the trainer's next checkpoint: the same network, class 2 forgotten
    served = taught.without_classes([2])
    probabilities = served.probabilities(images[0])
    assert served.labels == {1: "red", 3: "green"} and taught.labels == {1: "red", 2: "blue", 3: "green"}
    assert probabilities[2].max() == 0.0 and np.allclose(probabilities.sum(axis=0), 1.0, atol=1e-5)
    # the item table as the store has it: 3 renamed, 2 forgotten, 9 not taught to this child (left out)
    table = taught.with_item_table({1: "red", 3: "lime", 9: "new"}, forgotten=[2])
    assert table.labels == {1: "red", 3: "lime"} and table.forgotten == {2}
    assert np.array_equal(table.probabilities(images[0]), probabilities)
    assert trainer.rename_classes({1: "red", 3: "lime", 9: "new"}) == [3]
    assert trainer.state.labels == {1: "red", 2: "blue", 3: "lime"}
    assert trainer.rename_classes({3: "green"}) == [3]
    before = miou(trainer, rng, [1, 3])
    assert trainer.forget_classes([2, 7]) == [2]  # 7: never taught, forgotten all the same
    assert trainer.forget_classes([2]) == []
    assert trainer.state.labels == {1: "red", 3: "green"} and trainer.state.forgotten_classes == {2, 7}
    with pytest.raises(ValueError, match="forgotten"):
        trainer.set_labels({1: "red", 2: "blue", 3: "green"})
    with pytest.raises(ValueError, match="forgotten class"):
        trainer.train_step(*toy_batch(rng, [2]))
    for _ in range(60):
        trainer.train_step(*toy_batch(rng, [1, 3]))
    assert miou(trainer, rng, [1, 3]) > before - 0.1
    live = ChildModel(trainer.model, trainer.state.labels, (64, 48)).probabilities(images[0])
    assert live[2].max() < 1e-6, "the silenced row takes no pixel, in training's own network either"
    path = trainer.save(tmp_path)
    loaded = ChildModel.load(path)
    assert loaded.labels == {1: "red", 3: "green"} and loaded.forgotten == {2, 7}
    assert loaded.probabilities(images[0])[2].max() == 0.0
    resumed = ChildTrainer.resume(path)
    assert resumed.state.forgotten_classes == {2, 7} and resumed.state.labels == {1: "red", 3: "green"}
    # the top class forgotten too: its row stays, so the checkpoint has more rows than its labels say
    resumed.forget_classes([3])
    resumed = ChildTrainer.resume(resumed.save(tmp_path))
    assert resumed.model.num_classes == 4 and resumed.state.labels == {1: "red"}
    # taught again: a new class, whose row starts like any new row (not from the silenced biases)
    assert resumed.set_labels({1: "red", 4: "blue"}) == [4]
    bias = resumed.model.classifier.bias.detach()
    assert resumed.model.num_classes == 5 and abs(float(bias[4] - bias[1])) < 1.0, bias
    assert float(bias[2]) == float(bias[3]) == -1e4
    for _ in range(80):
        images, labels = toy_batch(rng, [1, 2])
        resumed.train_step(images, np.where(labels == 2, 4, labels))  # blue is class 4 now
    silenced = resumed.model.classifier
    assert float(silenced.bias[2].detach()) == -1e4 and float(silenced.weight[2].detach().abs().max()) == 0.0, \
        "weight decay held off"
    images, labels = toy_batch(np.random.default_rng(5), [2], 1)
    predicted = ChildModel(resumed.model, resumed.state.labels, (64, 48)).probabilities(images[0]).argmax(axis=0)
    assert (predicted[labels[0] == 2] == 4).mean() > 0.5


def test_a_step_after_an_evaluation_trains_the_heads_batch_norm_as_before_it():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    trainer = ChildTrainer(TINY, {1: "red", 2: "blue"})
    trainer.train_step(*toy_batch(rng, [1, 2]))
    head_norm = trainer.model.head.merge[1]
    backbone_norm = trainer.model.backbone.stem[1]
    frozen_mean = backbone_norm.running_mean.clone()
    ChildModel(trainer.model, trainer.state.labels, (64, 48)).probabilities(toy_batch(rng, [1])[0][0])
    assert not trainer.model.training  # an evaluation leaves the network in eval mode ...
    head_mean = head_norm.running_mean.clone()
    trainer.train_step(*toy_batch(rng, [1, 2]))
    # ... and the next step learns from batch statistics again, the backbone's BN still frozen
    assert trainer.model.training and head_norm.training and not backbone_norm.training
    assert not torch.equal(head_norm.running_mean, head_mean)
    assert torch.equal(backbone_norm.running_mean, frozen_mean)


def test_precise_batchnorm_statistics_are_the_mean_over_the_last_batches_and_leave_training_alone(tmp_path):
    torch.manual_seed(0)
    precise = ChildTrainer(replace(TINY, precise_bn_batches=3), {1: "red", 2: "blue"})
    torch.manual_seed(0)
    as_trained = ChildTrainer(replace(TINY, precise_bn_batches=0), {1: "red", 2: "blue"})
    assert not precise.refresh_batchnorm(), "nothing to recompute from before the first step"
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    batches = []
    for step in range(8):
        batch = toy_batch(rng_a, [1, 2])
        batches.append(batch[0])
        loss = precise.train_step(*batch)
        assert loss == as_trained.train_step(*toy_batch(rng_b, [1, 2])), "training is the same step for step"
        if step in (3, 5):
            assert precise.refresh_batchnorm()
            assert not precise.refresh_batchnorm(), "once per iteration"
    for a, b in zip(precise.model.parameters(), as_trained.model.parameters()):
        assert torch.equal(a, b)
    head_norm, backbone_norm = precise.model.head.merge[1], precise.model.backbone.stem[1]
    frozen = {k: v.clone() for k, v in backbone_norm.state_dict().items()}
    # what the head's norm sees of the last 3 batches at today's weights: their mean and variance
    inputs = []
    hook = head_norm.register_forward_pre_hook(lambda module, args: inputs.append(args[0].detach().float()))
    with torch.no_grad():
        precise.model.train()
        for images in batches[-3:]:
            precise.model.logits(normalise(torch.from_numpy(images)).contiguous(memory_format=torch.channels_last))
    hook.remove()
    channels = [x.permute(1, 0, 2, 3).reshape(x.shape[1], -1) for x in inputs]  # each batch: channel x pixels
    assert sum(c.shape[1] for c in channels) == 3 * inputs[0][0, 0].numel() * 4
    means = torch.stack([c.mean(dim=1) for c in channels]).mean(0)
    variances = torch.stack([c.var(dim=1) for c in channels]).mean(0)
    path = precise.save(tmp_path)  # a checkpoint carries the recomputed statistics
    assert torch.allclose(head_norm.running_mean, means, atol=1e-5)
    assert torch.allclose(head_norm.running_var, variances, rtol=1e-4, atol=1e-6)
    assert not torch.allclose(as_trained.model.head.merge[1].running_mean, means, atol=1e-3)
    assert head_norm.momentum == 0.1, "the running average goes on as before"
    for name, value in backbone_norm.state_dict().items():
        assert torch.equal(value, frozen[name]), f"the frozen backbone's {name}"
    state = torch.load(path, weights_only=True)["state_dict"]
    assert torch.equal(state["head.merge.1.running_mean"], head_norm.running_mean)
    with pytest.raises(ValueError, match="precise_bn_batches"):
        ChildConfig(precise_bn_batches=-1)


@pytest.mark.parametrize("bf16", ["1", "0"])
def test_a_loaded_child_runs_folded_in_the_cpus_precision_and_labels_as_the_trained_network(tmp_path, monkeypatch,
                                                                                           bf16):
    monkeypatch.setenv(BF16_ENV, bf16)  # as on a CPU with bf16 in hardware ("1") and one without
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    trainer = ChildTrainer(TINY, {1: "red", 2: "blue"})
    for _ in range(60):
        trainer.train_step(*toy_batch(rng, [1, 2]))
    # the network's labels as they come out (follow_edges has a test of its own)
    loaded = ChildModel.load(trainer.save(tmp_path), edge_radius=0)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in loaded.model.modules())
    assert {p.dtype for p in loaded.model.parameters()} == {torch.bfloat16 if bf16 == "1" else torch.float32}
    trainer.model.eval()
    for _ in range(3):
        image = toy_batch(rng, [1, 2], 1)[0][0]
        image = np.kron(image, np.ones((2, 2, 1), np.uint8))  # a 128x96 camera image
        with torch.no_grad():  # the reference: fp32, full-size logits, smoothed at the input size
            x = normalise(torch.from_numpy(image[::2, ::2][None].copy()))
            reference = class_probabilities(trainer.model(x), (96, 128), loaded.smoothing_sigma)
        probabilities = loaded.probabilities(image)
        assert probabilities.shape == reference.shape == (3, 96, 128)
        # bf16 and the smoothing at stride 4 move the labels only along the edges of the squares
        assert np.abs(probabilities - reference).mean() < 0.03
        assert (probabilities.argmax(axis=0) == reference.argmax(axis=0)).mean() > 0.95


def test_precision_follows_the_cpu_unless_told_and_a_resumed_trainer_decides_again(tmp_path, monkeypatch):
    from quickseg_ros.networks import cpu_has_bf16, use_bf16
    monkeypatch.delenv(BF16_ENV, raising=False)
    assert use_bf16() == cpu_has_bf16()
    for value, expected in (("1", True), ("off", False), ("auto", cpu_has_bf16())):
        monkeypatch.setenv(BF16_ENV, value)
        assert use_bf16() == expected
    monkeypatch.setenv(BF16_ENV, "maybe")
    with pytest.raises(ValueError, match="QUICKSEG_BF16 must be 1, 0 or auto"):
        use_bf16()
    monkeypatch.setenv(BF16_ENV, "0")
    assert not ChildTrainer(replace(TINY, bf16=None), {1: "red"}).bf16  # None: the machine decides
    assert ChildTrainer(replace(TINY, bf16=True), {1: "red"}).bf16  # told
    path = ChildTrainer(replace(TINY, bf16=True), {1: "red"}).save(tmp_path)  # written where bf16 is fast
    assert not ChildTrainer.resume(path).bf16 and ChildTrainer.resume(path).config.bf16 is None
    assert ChildTrainer.resume(path, bf16=True).bf16


def test_the_learning_rate_ramps_up_over_the_warmup_then_drops_by_steps():
    trainer = ChildTrainer(replace(TINY, learning_rate=0.1, lr_warmup_iterations=4, lr_step_iterations=6,
                                   lr_gamma=0.5), {1: "red"})
    expected = {0: 0.025, 1: 0.05, 2: 0.075, 3: 0.1, 5: 0.1, 6: 0.05, 12: 0.025}
    for iteration, rate in expected.items():
        trainer.state.iteration = iteration
        assert trainer.learning_rate() == pytest.approx(rate), iteration
    trainer.state.iteration = 1
    trainer.train_step(*toy_batch(np.random.default_rng(0), [1]))
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(0.05)  # the step used its iteration's rate
    assert ChildTrainer(TINY, {1: "red"}).learning_rate() == 0.05  # no warmup: the configured rate at once
    with pytest.raises(ValueError, match="lr_warmup_iterations"):
        replace(TINY, lr_warmup_iterations=-1)


def test_the_step_policy_has_a_floor_so_that_an_item_taught_hours_in_still_learns():
    # an online cell trains for hours: halving from the first step, an item taught an hour in
    # learnt at 1/2048 of the rate
    config = replace(TINY, learning_rate=0.1, lr_step_iterations=6, lr_gamma=0.5, lr_min_fraction=0.125)
    trainer = ChildTrainer(config, {1: "red"})
    for iteration, rate in ((5, 0.1), (6, 0.05), (13, 0.025), (18, 0.0125), (24, 0.0125), (6000, 0.0125)):
        trainer.state.iteration = iteration
        assert trainer.learning_rate() == pytest.approx(rate), iteration
    trainer.set_labels({1: "red", 2: "blue"})  # a new item: the count goes on (the restart is off)
    assert trainer.state.schedule_start == 0 and trainer.learning_rate() == pytest.approx(0.0125)
    paper = ChildTrainer(replace(config, lr_min_fraction=0.0), {1: "red"})  # the paper's: no floor
    paper.state.iteration = 24
    assert paper.learning_rate() == pytest.approx(0.1 / 16)
    assert ChildConfig().lr_min_fraction == 0.0625 and not ChildConfig().lr_restart_on_new_class
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="lr_min_fraction"):
            ChildConfig(lr_min_fraction=bad)


@pytest.mark.parametrize("field, bad, reason", [
    ("learning_rate", 0.0, "learning_rate must be in"), ("learning_rate", float("nan"), "learning_rate must be in"),
    ("learning_rate", 50.0, "learning_rate must be in"), ("lr_gamma", 1.5, "lr_gamma in"),
    ("lr_gamma", 0.0, "lr_gamma in"), ("batch_size", 0, "batch_size and lr_step_iterations must be at least 1"),
    ("lr_step_iterations", 0, "batch_size and lr_step_iterations must be at least 1"),
    ("momentum", 1.0, "momentum and weight_decay must be in"), ("weight_decay", -1e-4, "momentum and weight_decay"),
    ("weight_decay", float("nan"), "momentum and weight_decay")])
def test_bad_training_settings_are_refused_with_the_reason(field, bad, reason):
    # what a node's parameter file or a run-time `ros2 param set` may send
    with pytest.raises(ValueError, match=reason):
        ChildConfig(**{field: bad})


def test_the_step_policy_may_count_from_the_newest_items_arrival(tmp_path):
    # lr_restart_on_new_class (off): the full rate again at every new item
    config = replace(TINY, learning_rate=0.1, lr_step_iterations=6, lr_gamma=0.5, lr_min_fraction=0.0,
                     lr_restart_on_new_class=True)
    trainer = ChildTrainer(config, {1: "red"})
    trainer.state.iteration = 13
    assert trainer.learning_rate() == pytest.approx(0.025)
    trainer.set_labels({1: "red"})  # more views of a known item: no restart
    assert trainer.learning_rate() == pytest.approx(0.025)
    trainer.set_labels({1: "red", 2: "blue"})
    assert trainer.state.schedule_start == 13 and trainer.learning_rate() == pytest.approx(0.1)
    trainer.state.iteration = 19
    assert trainer.learning_rate() == pytest.approx(0.05)
    path = trainer.save(tmp_path)
    resumed = ChildTrainer.resume(path)
    assert resumed.state.schedule_start == 13 and resumed.learning_rate() == pytest.approx(0.05)
    # a checkpoint written before the restart existed counts from the first step, as it trained
    payload = torch.load(path, weights_only=True)
    del payload["schedule_start"]
    save_checkpoint_atomically(payload, path)
    assert ChildTrainer.resume(path).learning_rate() == pytest.approx(0.1 * 0.5 ** 3)
    # off: the count from the first step
    counted = ChildTrainer(replace(config, lr_restart_on_new_class=False), {1: "red"})
    counted.state.iteration = 13
    counted.set_labels({1: "red", 2: "blue"})
    assert counted.state.schedule_start == 0 and counted.learning_rate() == pytest.approx(0.025)


def test_resumed_trainer_continues_exactly(tmp_path):
    torch.manual_seed(1)
    rng = np.random.default_rng(1)
    trainer = ChildTrainer(TINY, {1: "red", 2: "blue"})
    for _ in range(5):
        trainer.train_step(*toy_batch(rng, [1, 2]))
    path = trainer.save(tmp_path)
    assert path.name == "child_000001.pt"
    resumed = ChildTrainer.resume(path, bf16=TINY.bf16)  # the same precision, whatever this CPU would pick
    assert resumed.state.labels == {1: "red", 2: "blue"}
    assert (resumed.state.iteration, resumed.state.images_seen, resumed.state.version) == (5, 20, 1)
    batch = toy_batch(rng, [1, 2])
    assert trainer.train_step(*batch) == pytest.approx(resumed.train_step(*batch), abs=1e-6)
    for a, b in zip(trainer.model.parameters(), resumed.model.parameters()):
        assert torch.allclose(a, b, atol=1e-6)
    assert trainer.save(tmp_path).name == "child_000002.pt"



def test_a_resumed_trainer_trains_on_with_new_training_settings_and_keeps_its_network(tmp_path):
    # a cell restarted with a new rate or step policy gets them; what the checkpoint's weights
    # and optimiser state fix (FIXED_BY_CHECKPOINT) is refused
    rng = np.random.default_rng(2)
    config = replace(TINY, learning_rate=0.1, lr_step_iterations=6, lr_gamma=0.5, lr_min_fraction=0.0,
                     lr_restart_on_new_class=True, precise_bn_batches=3)
    trainer = ChildTrainer(config, {1: "red"})
    for _ in range(13):
        trainer.train_step(*toy_batch(rng, [1]))
    trainer.set_labels({1: "red", 2: "blue"})  # the restart: the count from step 13
    resumed = ChildTrainer.resume(trainer.save(tmp_path), bf16=False)
    assert resumed.state.schedule_start == 13 and resumed.learning_rate() == pytest.approx(0.1)
    changed = resumed.retune(learning_rate=0.2, lr_min_fraction=0.125, lr_restart_on_new_class=False,
                             weight_decay=0.01, momentum=0.5, precise_bn_batches=2, lr_gamma=0.5)
    assert changed == {"learning_rate": (0.1, 0.2), "lr_min_fraction": (0.0, 0.125),
                       "lr_restart_on_new_class": (True, False), "weight_decay": (1e-4, 0.01),
                       "momentum": (0.9, 0.5), "precise_bn_batches": (3, 2)}  # lr_gamma was 0.5 already
    # the restart off: the count from the first step again (13 steps: 0.5^2), then the floor at 1/8
    assert resumed.state.schedule_start == 0 and resumed.learning_rate() == pytest.approx(0.2 * 0.25)
    resumed.state.iteration = 30
    assert resumed.learning_rate() == pytest.approx(0.2 * 0.125)
    resumed.state.iteration = 13
    resumed.train_step(*toy_batch(rng, [1, 2]))
    group = resumed.optimizer.param_groups[0]
    assert (group["lr"], group["weight_decay"], group["momentum"]) == (pytest.approx(0.05), 0.01, 0.5)
    assert resumed._recent_batches.maxlen == 2 and len(resumed._recent_batches) == 1
    assert resumed.retune(learning_rate=0.2) == {}
    # the new settings are the next checkpoint's
    again = ChildTrainer.resume(resumed.save(tmp_path), bf16=False)
    assert (again.config.learning_rate, again.config.lr_min_fraction, again.config.lr_restart_on_new_class) == \
        (0.2, 0.125, False)
    for fixed in ({"backbone": "resnet18"}, {"train_size": (96, 72)}, {"optimizer": "adamw"}, {"frozen_stages": 2}):
        with pytest.raises(ValueError, match=f"cannot retune {next(iter(fixed))}: the checkpoint"):
            again.retune(**fixed)
    with pytest.raises(ValueError, match=r"cannot retune bf16, learning_speed: no such training setting \(bf16 is"):
        again.retune(learning_speed=1.0, bf16=True)
    with pytest.raises(ValueError, match="cannot retune learning_speed: no such training setting$"):
        again.retune(learning_speed=1.0)
    with pytest.raises(ValueError, match="lr_min_fraction must be in"):
        again.retune(lr_min_fraction=2.0)
    assert again.config.lr_min_fraction == 0.125  # a refused setting changes nothing

def test_wrong_labels_and_bad_checkpoints_are_refused(tmp_path):
    trainer = ChildTrainer(TINY, {1: "red"})
    with pytest.raises(ValueError, match="call set_labels first"):
        trainer.train_step(*toy_batch(np.random.default_rng(0), [2], 1))
    with pytest.raises(ValueError, match="class id 1 is 'red' here but 'blue'"):
        trainer.set_labels({1: "blue"})
    path = trainer.save(tmp_path)
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[:len(data) // 3])
    with pytest.raises(CheckpointError, match="cannot be loaded safely"):
        ChildTrainer.resume(tmp_path / "cut.pt")
    with pytest.raises(CheckpointError, match="cannot be loaded safely"):
        ChildModel.load(tmp_path / "cut.pt")


def test_child_backbone_starts_from_the_tutor_and_the_head_too_when_asked(tmp_path):
    tutor = Tutor("resnet18_half", 16)
    payload = {"format": CHECKPOINT_FORMAT, "version": 1,
               "architecture": {"network": "Tutor", "backbone": "resnet18_half", "head_channels": 16},
               "input_size": [64, 48], "state_dict": tutor.state_dict(), "metadata": {}}
    save_checkpoint_atomically(payload, tmp_path / "tutor.pt")
    child = ChildTrainer(TINY, {1: "red"}, start_checkpoint=tmp_path / "tutor.pt")
    assert torch.equal(child.model.backbone.stem[0].weight, tutor.backbone.stem[0].weight)
    assert not torch.equal(child.model.head.merge[0].weight, tutor.head.merge[0].weight)  # by default a fresh head
    with_head = ChildTrainer(replace(TINY, start_head=True), {1: "red"}, start_checkpoint=tmp_path / "tutor.pt")
    assert torch.equal(with_head.model.head.merge[0].weight, tutor.head.merge[0].weight)
    with pytest.raises(CheckpointError, match="16 head channels, the child 8"):
        ChildTrainer(replace(TINY, start_head=True, head_channels=8), {1: "red"}, start_checkpoint=tmp_path / "tutor.pt")
    with pytest.raises(CheckpointError, match="has a resnet18_half backbone, the child a resnet18"):
        ChildTrainer(ChildConfig(backbone="resnet18", head_channels=16), {1: "red"},
                     start_checkpoint=tmp_path / "tutor.pt")


def test_detection_scale_enlarges_the_input_by_the_cameras_size_ratio(tmp_path):
    # turntable cameras at 0.5 m, f = 600 px; a tote camera at 0.8 m, f = 600: items 1.6x smaller
    assert apparent_size_ratio(600, 0.5, 600, 0.8) == pytest.approx(1.6)
    assert apparent_size_ratio(600, 0.5, 960, 0.8) == pytest.approx(1.0)  # a longer lens makes up for it
    assert detection_input_size((320, 240), 1.6) == (512, 384)
    assert detection_input_size((320, 240), 1.48) == (472, 352)  # each side to a multiple of 8
    assert detection_input_size((300, 200), 1.0) == (300, 200)  # unscaled: the training size as it is
    for bad in (0.0, -1.0, 5.0, float("nan")):
        with pytest.raises(ValueError, match="detection scale"):
            detection_input_size((320, 240), bad)
    with pytest.raises(ValueError, match="must be positive"):
        apparent_size_ratio(600, 0.0, 600, 0.8)
    trainer = ChildTrainer(TINY, {1: "red"})
    path = trainer.save(tmp_path)
    assert ChildModel.load(path).input_size == (64, 48)
    child = ChildModel.load(path, detection_scale=1.5)
    assert child.input_size == (96, 72)
    assert child.probabilities(np.zeros((48, 64, 3), np.uint8)).shape == (2, 48, 64)
    assert child.probabilities_at_input_size(np.zeros((48, 64, 3), np.uint8)).shape == (2, 72, 96)
    with pytest.raises(ValueError, match="detection scale"):
        ChildModel.load(path, detection_scale=10.0)


def test_a_camera_farther_from_the_items_scales_the_childs_input_in_proportion(tmp_path):
    assert scale_at_distance(1.5, 0.8, 1.2) == pytest.approx(2.25)  # 1.5x farther: items 1.5x smaller
    assert scale_at_distance(1.5, 0.8, 0.4) == pytest.approx(0.75)
    assert scale_at_distance(1.0, 0.5, 0.5) == 1.0
    for distance in (0.0, -0.3, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="distance must be a positive number of metres"):
            scale_at_distance(1.5, 0.8, distance)
    with pytest.raises(ValueError, match="reference distance must be a positive"):
        scale_at_distance(1.5, 0.0, 0.8)
    with pytest.raises(ValueError, match="detection scale must be within"):
        scale_at_distance(1.5, 0.8, 3.0)  # 5.6x: beyond what the child's input may grow to
    child = ChildModel.load(ChildTrainer(TINY, {1: "red"}).save(tmp_path), detection_scale=1.5)
    assert child.train_size == (64, 48) and child.input_size == (96, 72)
    farther = child.at_scale(2.0)  # from the training size, not from the scaled input
    assert farther.input_size == (128, 96) and farther.model is child.model and farther.train_size == (64, 48)
    image = np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)
    assert farther.probabilities_at_input_size(image).shape == (2, 96, 128)
    assert child.at_scale(1.5).input_size == child.input_size


def test_scaled_detectors_build_one_detector_per_input_size_and_keep_the_most_recent(tmp_path):
    child = ChildModel.load(ChildTrainer(TINY, {1: "red"}).save(tmp_path), detection_scale=1.5)
    built = []

    def build(scaled):  # a stand-in detector: which child it was built on
        built.append(scaled.input_size)
        return ("detector", scaled.input_size)

    detectors = ScaledDetectors(child, build, keep=2)
    assert built == [(96, 72)] and detectors.detector == ("detector", (96, 72))
    own = detectors.at(1.5)  # the child's own size: its detector, nothing built
    assert own[0] is child and own[1] is detectors.detector and own[2] == (96, 72) and len(built) == 1
    scaled, detector, size = detectors.at(2.0)
    assert size == (128, 96) and scaled.input_size == size and scaled.model is child.model
    assert detector == ("detector", (128, 96))
    assert detectors.at(2.0)[1] is detector and built == [(96, 72), (128, 96)], "a size's detector is reused"
    detectors.at(1.0)
    detectors.at(2.0)  # used again: now the most recent
    detectors.at(3.0)  # a third other size: the least recently used (64x48) goes
    assert detectors.sizes == [(128, 96), (192, 144)]
    assert detectors.at(2.0)[1] is detector
    detectors.at(1.0)
    assert built[-1] == (64, 48) and built.count((64, 48)) == 2, "an evicted size is built again"
    assert detectors.at(1.5)[1] is detectors.detector, "the child's own size is never evicted"
    every = ScaledDetectors(child, build, keep=None)
    for scale in (0.5, 1.0, 2.0, 2.5, 3.0):
        every.at(scale)
    assert len(every.sizes) == 5
    for bad in (0, -1):
        with pytest.raises(ValueError, match="keep must be at least 1"):
            ScaledDetectors(child, build, keep=bad)
    with pytest.raises(ValueError, match="detection scale"):
        detectors.at(10.0)


class FixedLogits(torch.nn.Module):
    """A network that answers every image with the same logits: what smoothing is tested on."""

    def __init__(self, logits: torch.Tensor):
        super().__init__()
        self.register_buffer("logits", logits)

    def forward(self, x):
        return self.logits.expand(x.shape[0], -1, -1, -1)


def test_smoothing_takes_a_lone_pixels_label_from_its_neighbours_and_keeps_probabilities_summing_to_1(tmp_path):
    logits = torch.zeros(1, 3, 48, 64)
    logits[0, 1, :, :32], logits[0, 2, :, 32:] = 4.0, 4.0  # class 1 on the left half, 2 on the right
    logits[0, :, 20, 10] = torch.tensor([0.0, 0.0, 6.0])  # one pixel of class 2 inside class 1
    logits[0, :, 30:33, 50:53] = torch.tensor([8.0, 0.0, 0.0])  # a 3x3 speck of background in class 2
    image = np.zeros((96, 128, 3), np.uint8)
    # the Gaussian alone (following the edges, tested below, would smooth this flat image too)
    plain = ChildModel(FixedLogits(logits), {1: "a", 2: "b"}, (64, 48), smoothing_sigma=0, edge_radius=0)
    smoothed = ChildModel(FixedLogits(logits), {1: "a", 2: "b"}, (64, 48), smoothing_sigma=3, edge_radius=0)
    for at_input_size, (h, w) in ((True, (48, 64)), (False, (96, 128))):
        raw = plain.probabilities(image, at_input_size).argmax(axis=0)
        probabilities = smoothed.probabilities(image, at_input_size)
        assert probabilities.shape == (3, h, w) and probabilities.dtype == np.float32
        np.testing.assert_allclose(probabilities.sum(axis=0), 1.0, atol=1e-5)
        labels = probabilities.argmax(axis=0)
        k = h // 48  # the image's pixels per input pixel
        assert raw[20 * k, 10 * k] == 2 and labels[20 * k, 10 * k] == 1
        assert raw[31 * k, 51 * k] == 0 and labels[31 * k, 51 * k] == 2
        # the boundary between the halves stays where it was
        assert (labels[:, :30 * k] == 1).all() and (labels[:, 34 * k:] == 2).all()
    single = ChildModel(FixedLogits(torch.zeros(1, 1, 48, 64)), {}, (64, 48), smoothing_sigma=3)
    assert single.probabilities(image).shape == (1, 96, 128)  # background only: one channel, all ones
    for bad in (-1.0, 100.0, float("nan")):
        with pytest.raises(ValueError, match="smoothing sigma"):
            ChildModel(FixedLogits(logits), {1: "a", 2: "b"}, (64, 48), smoothing_sigma=bad)
    path = ChildTrainer(TINY, {1: "red"}).save(tmp_path)
    assert ChildModel.load(path).smoothing_sigma == 3.0 and ChildModel.load(path, smoothing_sigma=0).smoothing_sigma == 0
    with pytest.raises(ValueError, match="smoothing sigma"):
        ChildModel.load(path, smoothing_sigma=-2)


def _reference_guided_filter(probabilities, image, size, radius, eps):
    """The colour guided filter written out plainly, one window at a time: a least-squares fit
    of each class's probability to the colour (np.linalg.solve), the fits' coefficients
    averaged over the windows, brought to ``size`` and applied to the image there."""
    height, width = size
    h, w, classes = probabilities.shape
    full = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA).astype(np.float64) / 255
    guide = cv2.resize(full.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    pad = lambda a: np.pad(a, ((radius, radius), (radius, radius), (0, 0)), mode="reflect")  # = BORDER_REFLECT_101
    guide_p, probabilities_p = pad(guide), pad(probabilities.astype(np.float64))
    coefficients = np.zeros((h, w, 4, classes))
    for y in range(h):
        for x in range(w):
            colours = guide_p[y:y + 2 * radius + 1, x:x + 2 * radius + 1].reshape(-1, 3)
            values = probabilities_p[y:y + 2 * radius + 1, x:x + 2 * radius + 1].reshape(-1, classes)
            mean_colour, mean_value = colours.mean(axis=0), values.mean(axis=0)
            covariance = (colours - mean_colour).T @ (colours - mean_colour) / len(colours) + eps * np.eye(3)
            slopes = np.linalg.solve(covariance, (colours - mean_colour).T @ (values - mean_value) / len(colours))
            coefficients[y, x, :3], coefficients[y, x, 3] = slopes, mean_value - mean_colour @ slopes
    coefficients = pad(coefficients.reshape(h, w, -1))
    averaged = np.stack([coefficients[y:y + 2 * radius + 1, x:x + 2 * radius + 1].mean(axis=(0, 1))
                         for y in range(h) for x in range(w)]).reshape(h, w, 4 * classes).astype(np.float32)
    averaged = cv2.resize(averaged, (width, height), interpolation=cv2.INTER_LINEAR).reshape(height, width, 4, classes)
    out = np.clip(np.einsum("hwic,hwi->hwc", averaged[..., :3, :], full) + averaged[..., 3, :], 0, None)
    return (out / np.maximum(out.sum(axis=2, keepdims=True), 1e-6)).transpose(2, 0, 1)


def test_following_the_edges_is_the_guided_filter_written_out_one_window_at_a_time():
    rng = np.random.default_rng(8)
    image = cv2.resize(rng.integers(0, 256, (12, 16, 3)).astype(np.uint8), (64, 48), interpolation=cv2.INTER_CUBIC)
    probabilities = rng.random((12, 16, 5)).astype(np.float32) ** 3
    probabilities /= probabilities.sum(axis=2, keepdims=True)
    for radius, eps, size in ((4, 1e-3, (48, 64)), (2, 1e-2, (37, 53))):
        fast = follow_edges(probabilities, image, size, radius, eps)
        np.testing.assert_allclose(fast, _reference_guided_filter(probabilities, image, size, radius, eps), atol=2e-4)


def test_following_the_edges_puts_a_label_edge_on_the_images_colour_edge_where_bilinear_misses_it(tmp_path):
    # a red left part and a blue right part meeting at x = 52 of a 128x96 image; the network,
    # at stride 4 of its 64x48 input (8 image pixels a cell), saw class 1 up to cell 5 and class 2
    # from cell 8 on, unsure between: plain bilinear puts the label edge near x = 56, not at 52
    image = np.zeros((96, 128, 3), np.uint8)
    image[:, :52] = (200, 30, 30)
    image[:, 52:] = (30, 30, 200)
    image = np.clip(image + np.random.default_rng(5).integers(-6, 7, image.shape), 0, 255).astype(np.uint8)
    logits = torch.zeros(1, 3, 12, 16)
    logits[0, 1, :, :6], logits[0, 2, :, 8:] = 5.0, 5.0
    logits[0, 1:, :, 6:8] = 2.0
    bilinear = ChildModel(FixedLogits(logits), {1: "red", 2: "blue"}, (64, 48), smoothing_sigma=0, edge_radius=0)
    following = ChildModel(FixedLogits(logits), {1: "red", 2: "blue"}, (64, 48), smoothing_sigma=0)
    assert following.edge_radius == EDGE_RADIUS > 0
    for at_input_size, k in ((False, 1), (True, 2)):  # k: image pixels per probability pixel
        plain = bilinear.probabilities(image, at_input_size).argmax(axis=0)
        probabilities = following.probabilities(image, at_input_size)
        assert probabilities.shape == (3, 96 // k, 128 // k) and probabilities.dtype == np.float32
        np.testing.assert_allclose(probabilities.sum(axis=0), 1.0, atol=1e-4)
        assert probabilities.min() >= 0.0 and probabilities.max() <= 1.0
        labels = probabilities.argmax(axis=0)
        assert (labels[:, :52 // k] == 1).all() and (labels[:, 52 // k:] == 2).all()
        assert (plain[:, 52 // k:56 // k] == 1).all()  # what it fixes
    # a flat image has no edge to follow: the probabilities are only smoothed, their labels kept
    flat = following.probabilities(np.full((96, 128, 3), 90, np.uint8))
    np.testing.assert_allclose(flat.sum(axis=0), 1.0, atol=1e-4)
    assert (flat.argmax(axis=0)[:, :40] == 1).all() and (flat.argmax(axis=0)[:, 72:] == 2).all()
    # a cell of many items: 4 coefficients a class are more channels than OpenCV takes in one call
    many = np.random.default_rng(6).random((12, 16, 150)).astype(np.float32)
    many /= many.sum(axis=2, keepdims=True)
    spread = follow_edges(many, image, (96, 128))
    assert spread.shape == (150, 96, 128)
    np.testing.assert_allclose(spread.sum(axis=0), 1.0, atol=1e-4)
    for radius in (0, EDGE_RADIUS):  # and the smoothing and plain resizing before it
        smoothed = class_probabilities(torch.randn(1, 150, 12, 16), (96, 128), 3.0, 4.0, image, radius)
        assert smoothed.shape == (150, 96, 128)
        np.testing.assert_allclose(smoothed.sum(axis=0), 1.0, atol=1e-4)
    # the setting: whole cells, checked where it is given
    for bad in (-1, 17, 2.5, float("nan"), float("inf"), "4", True):
        with pytest.raises(ValueError, match="edge radius"):
            ChildModel(FixedLogits(logits), {1: "red", 2: "blue"}, (64, 48), edge_radius=bad)
    path = ChildTrainer(TINY, {1: "red"}).save(tmp_path)
    assert ChildModel.load(path).edge_radius == EDGE_RADIUS and ChildModel.load(path, edge_radius=0).edge_radius == 0
    assert ChildModel.load(path, edge_radius=2).with_test_time_flip().edge_radius == 2
    assert following.with_edge_radius(0).edge_radius == 0 and following.with_edge_radius(0).smoothing_sigma == 0
    with pytest.raises(ValueError, match="edge radius"):
        ChildModel.load(path, edge_radius=-3)


class LeftHalfIsClassOne(torch.nn.Module):
    """A network blind to the image: class 1 on the left half of its input, class 2 on the right."""

    def forward(self, x):
        logits = torch.zeros(x.shape[0], 3, x.shape[2], x.shape[3])
        half = x.shape[3] // 2
        logits[:, 1, :, :half], logits[:, 2, :, half:] = 5.0, 5.0
        return logits


def test_a_test_time_flip_averages_the_image_and_its_mirror_image_mirrored_back(tmp_path):
    image = np.random.default_rng(8).integers(0, 255, (96, 128, 3), np.uint8)
    blind = ChildModel(LeftHalfIsClassOne(), {1: "a", 2: "b"}, (64, 48), smoothing_sigma=0, test_time_flip=True)
    # the mirrored pass says class 2 where the plain one says class 1, so the average is even
    even = blind.probabilities(image)
    np.testing.assert_allclose(even[1], even[2], atol=1e-6)
    assert (even[1] > 0.49).all()  # against 0.99 / 0.007 for one pass
    path = ChildTrainer(TINY, {1: "red", 2: "blue"}).save(tmp_path)
    for sigma in (0.0, 3.0):
        plain = ChildModel.load(path, smoothing_sigma=sigma)
        flipped = ChildModel.load(path, smoothing_sigma=sigma, test_time_flip=True)
        assert not plain.test_time_flip and flipped.test_time_flip
        for at_input_size in (True, False):
            expected = 0.5 * (plain.probabilities(image, at_input_size)
                              + plain.probabilities(np.ascontiguousarray(image[:, ::-1]), at_input_size)[:, :, ::-1])
            got = flipped.probabilities(image, at_input_size)
            assert got.shape == expected.shape
            np.testing.assert_allclose(got.sum(axis=0), 1.0, atol=1e-4)
            # one batch of two against two single passes: bf16 rounding apart, the same
            assert np.abs(got - expected).max() < 0.02
            assert np.abs(got - plain.probabilities(image, at_input_size)).max() > 0.001
            np.testing.assert_array_equal(plain.with_test_time_flip().probabilities(image, at_input_size), got)


def test_hard_pixel_loss_averages_the_hardest_share_of_the_pixels():
    from quickseg_ros.child import pixel_loss
    torch.manual_seed(6)
    logits = torch.randn(2, 3, 4, 5)
    labels = torch.randint(0, 3, (2, 4, 5))
    per_pixel = torch.nn.functional.cross_entropy(logits, labels, reduction="none").flatten()
    assert torch.allclose(pixel_loss(logits, labels), per_pixel.mean())
    hardest = per_pixel.sort(descending=True).values[:10]  # a quarter of the 40 pixels
    assert torch.allclose(pixel_loss(logits, labels, 0.25), hardest.mean())
    assert pixel_loss(logits, labels, 0.25) > pixel_loss(logits, labels)
    assert torch.allclose(pixel_loss(logits, labels, 1e-6), per_pixel.max())  # never no pixel at all
    with pytest.raises(ValueError, match="hard_pixel_fraction"):
        ChildConfig(hard_pixel_fraction=1.5)
    trainer = ChildTrainer(replace(TINY, hard_pixel_fraction=0.25), {1: "red", 2: "blue"})
    rng = np.random.default_rng(6)
    losses = [trainer.train_step(*toy_batch(rng, [1, 2])) for _ in range(40)]
    assert np.mean(losses[-5:]) < np.mean(losses[:5])  # it learns on its hardest pixels


def test_lovasz_loss_is_each_present_class_s_jaccard_loss_and_trains():
    from quickseg_ros.child import lovasz_softmax, pixel_loss
    labels = torch.tensor([[[0, 0, 1, 1], [0, 0, 1, 2]]])  # 8 pixels, classes 0 / 1 / 2
    predicted = torch.tensor([[[0, 1, 1, 1], [0, 0, 0, 0]]])  # hard predictions
    logits = 60.0 * torch.nn.functional.one_hot(predicted, 3).permute(0, 3, 1, 2).float()
    # class 0: truth 4 pixels, predicted 5, shared 3 -> IoU 3/6; class 1: truth 3, predicted 3,
    # shared 2 -> 2/4; class 2: truth 1, predicted 0 -> 0: mean Jaccard loss (0.5 + 0.5 + 1) / 3
    assert torch.allclose(lovasz_softmax(logits, labels), torch.tensor(2 / 3), atol=1e-5)
    right = 60.0 * torch.nn.functional.one_hot(labels, 3).permute(0, 3, 1, 2).float()
    assert float(lovasz_softmax(right, labels)) < 1e-5
    # a class absent from the labels takes no part: only class 0 here, all predicted right
    assert float(lovasz_softmax(right[:, :, :, :2], labels[:, :, :2])) < 1e-5
    soft = torch.zeros(1, 3, 2, 4, requires_grad=True)  # uniform probabilities
    value = lovasz_softmax(soft, labels)
    value.backward()
    assert 0 < float(value.detach()) < 1 and torch.isfinite(soft.grad).all() and soft.grad.abs().sum() > 0
    cross_entropy = torch.nn.functional.cross_entropy(logits, labels)
    assert torch.allclose(pixel_loss(logits, labels, 1.0, 0.5, 1), cross_entropy + 0.5 * 2 / 3, atol=1e-5)
    assert torch.allclose(pixel_loss(logits, labels, 1.0, 0.0), cross_entropy)
    for bad in ({"iou_loss_weight": -1.0}, {"iou_loss_weight": float("nan")}, {"iou_loss_stride": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ChildConfig(**bad)
    trainer = ChildTrainer(replace(TINY, iou_loss_weight=1.0), {1: "red", 2: "blue"})
    rng = np.random.default_rng(8)
    losses = [trainer.train_step(*toy_batch(rng, [1, 2])) for _ in range(40)]
    assert np.mean(losses[-5:]) < np.mean(losses[:5])


def test_fitted_rows_tell_new_classes_apart_and_leave_the_learnt_rows_alone():
    from quickseg_ros.child import fit_classifier_rows
    gen = torch.Generator().manual_seed(7)
    centres = torch.tensor([[0.0, 0.0, 0.0, 0.0], [6.0, 0.0, 2.0, 0.0], [0.0, 6.0, 0.0, 2.0]])
    targets = torch.tensor([0] * 600 + [1] * 100 + [2] * 50)
    features = centres[targets] + 0.5 * torch.randn(len(targets), 4, generator=gen)
    # class 0 has learnt its row (a zero row: its logit is 0 everywhere), 1 and 2 are new
    weight, bias = torch.zeros(3, 4), torch.zeros(3)
    weight_before, bias_before = weight.clone(), bias.clone()
    fitted_weight, fitted_bias = fit_classifier_rows(features, targets, weight, bias, [1, 2], learnt={0})
    assert fitted_weight.shape == (2, 4) and fitted_bias.shape == (2,)
    assert torch.equal(weight, weight_before) and torch.equal(bias, bias_before)
    logits = features @ torch.cat([weight[:1], fitted_weight]).T + torch.cat([bias[:1], fitted_bias])
    predicted = logits.argmax(dim=1)
    for class_id in range(3):
        assert (predicted[targets == class_id] == class_id).float().mean() > 0.97, class_id
    # pixels of a class that is neither fitted nor learnt take no part: a fourth class's pixels
    # lying on class 1 leave its row as it was
    crowded = torch.cat([targets, torch.full((100,), 3)])
    with_intruder = torch.cat([features, centres[1] + 0.5 * torch.randn(100, 4, generator=gen)])
    alone = fit_classifier_rows(features, targets, torch.zeros(4, 4), torch.zeros(4), [1, 2], learnt={0})
    crowded_fit = fit_classifier_rows(with_intruder, crowded, torch.zeros(4, 4), torch.zeros(4), [1, 2], learnt={0})
    assert torch.allclose(alone[0], crowded_fit[0], atol=1e-4)


def test_a_classs_row_is_fitted_the_first_time_it_shows_and_learns_on_from_there(tmp_path):
    with pytest.raises(ValueError, match="fit_min_pixels must be at least 1, got 0"):
        replace(TINY, fit_min_pixels=0)
    fitting, unfitting = replace(TINY, fit_new_classes=True), replace(TINY, fit_new_classes=False)
    torch.manual_seed(8)
    rng = np.random.default_rng(8)
    batch = toy_batch(rng, [1, 2])
    trainer = ChildTrainer(fitting, {1: "red", 2: "blue", 3: "green"})
    torch.manual_seed(8)
    plain = ChildTrainer(unfitting, {1: "red", 2: "blue", 3: "green"})
    assert trainer.state.fitted_classes == set()
    first_loss = trainer.train_step(*batch)
    assert trainer.state.fitted_classes == {0, 1, 2}, "green has not shown yet: its row waits"
    # the same network and batch with its rows as initialised: its loss starts near log(4)
    assert first_loss < 0.5 * plain.train_step(*batch)
    trainer.train_step(*toy_batch(rng, [1, 2]))
    assert 3 not in trainer.state.fitted_classes
    images, labels = toy_batch(rng, [3])
    unfitted = copy.deepcopy(trainer)
    unfitted.config = unfitting
    assert trainer.train_step(images, labels) < unfitted.train_step(images, labels)
    assert trainer.state.fitted_classes == {0, 1, 2, 3}
    assert trainer.set_labels({1: "red", 2: "blue", 3: "green", 4: "yellow"}) == [4]
    assert 4 not in trainer.state.fitted_classes
    resumed = ChildTrainer.resume(trainer.save(tmp_path))
    assert resumed.state.fitted_classes == {0, 1, 2, 3}
    # a checkpoint written before rows were fitted: every row it holds has trained
    payload = torch.load(tmp_path / "child_000001.pt", weights_only=True)
    del payload["fitted_classes"]
    save_checkpoint_atomically(payload, tmp_path / "older.pt")
    assert ChildTrainer.resume(tmp_path / "older.pt").state.fitted_classes == {0, 1, 2, 3, 4}


def test_a_coarser_loss_stride_learns_from_each_cells_class_shares():
    from quickseg_ros.child import class_shares, pixel_loss
    from quickseg_ros.networks import Segmenter
    labels = torch.tensor([[[0, 0, 1, 1], [1, 2, 1, 1], [3, 3, 3, 3], [3, 3, 0, 3]]])
    shares = class_shares(labels, 4, 2)  # four 2x2 cells
    assert shares.shape == (1, 4, 2, 2)
    assert torch.equal(shares[0, :, 0, 0], torch.tensor([0.5, 0.25, 0.25, 0.0]))
    assert torch.equal(shares[0, :, 0, 1], torch.tensor([0.0, 1.0, 0.0, 0.0]))
    assert torch.equal(shares[0, :, 1, 1], torch.tensor([0.25, 0.0, 0.0, 0.75]))
    torch.manual_seed(9)
    many = torch.randint(0, 6, (3, 24, 32))
    planes = torch.nn.functional.one_hot(many, 6).permute(0, 3, 1, 2).float()
    for stride in (1, 2, 4):  # the same as one-hot planes averaged over each cell
        pooled = torch.nn.functional.avg_pool2d(planes, stride)
        assert torch.allclose(class_shares(many, 6, stride), pooled)
    logits = torch.randn(3, 6, 6, 8)
    soft = class_shares(many, 6, 4)
    expected = -(soft * torch.log_softmax(logits, 1)).sum(1).mean()
    assert torch.allclose(pixel_loss(logits, soft), expected)
    network = Segmenter("resnet18_half", 3, 16).eval()
    x = torch.randn(1, 3, 48, 64)
    with torch.no_grad():
        assert torch.equal(network(x, 4), network.logits(x))  # the head's own grid: nothing upsampled
        assert network(x, 2).shape[-2:] == (24, 32) and network(x).shape[-2:] == (48, 64)
    for bad in (3, 8):
        with pytest.raises(ValueError, match="loss_stride"):
            ChildConfig(loss_stride=bad)
    with pytest.raises(ValueError, match="divide train_size"):  # 66 columns are no whole number of 4-cells
        ChildConfig(train_size=(66, 48), loss_stride=4)
    assert ChildConfig(train_size=(66, 48), loss_stride=2).loss_stride == 2
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    trainer = ChildTrainer(replace(TINY, loss_stride=4), {1: "red", 2: "blue"})
    for _ in range(120):
        trainer.train_step(*toy_batch(rng, [1, 2]))
    assert miou(trainer, rng, [1, 2]) > 0.6


def test_adamw_learns_grows_a_class_with_its_moments_kept_and_resumes_exactly(tmp_path):
    with pytest.raises(ValueError, match="optimizer must be one of \\['adamw', 'sgd'\\], got 'adam'"):
        replace(TINY, optimizer="adam")
    adamw = replace(TINY, optimizer="adamw", learning_rate=0.003)
    torch.manual_seed(2)
    rng = np.random.default_rng(2)
    trainer = ChildTrainer(adamw, {1: "red", 2: "blue"})
    assert isinstance(trainer.optimizer, torch.optim.AdamW)
    for _ in range(80):
        trainer.train_step(*toy_batch(rng, [1, 2]))
    assert miou(trainer, rng, [1, 2]) > 0.6
    moments = {key: trainer.optimizer.state[trainer.model.classifier.weight][key].clone()
               for key in ("exp_avg", "exp_avg_sq")}
    trainer.set_labels({1: "red", 2: "blue", 3: "green"})
    grown = trainer.optimizer.state[trainer.model.classifier.weight]
    for key, old in moments.items():  # the old rows' moments kept, the new row's zero
        assert torch.equal(grown[key][:3], old) and not grown[key][3].any()
    for _ in range(80):
        trainer.train_step(*toy_batch(rng, [1, 2, 3]))
    assert 3 in trainer.state.fitted_classes and miou(trainer, rng, [3]) > 0.5
    resumed = ChildTrainer.resume(trainer.save(tmp_path), bf16=TINY.bf16)
    assert isinstance(resumed.optimizer, torch.optim.AdamW)
    batch = toy_batch(rng, [1, 2, 3])
    assert trainer.train_step(*batch) == pytest.approx(resumed.train_step(*batch), abs=1e-6)
    for a, b in zip(trainer.model.parameters(), resumed.model.parameters()):
        assert torch.allclose(a, b, atol=1e-6)
    # a row that trained (pushed down) before its class first showed: its fit clears its moments,
    # which pointed the other way; the learnt rows' stay
    waiting = ChildTrainer(adamw, {1: "red", 2: "blue", 3: "green"})
    for _ in range(3):
        waiting.train_step(*toy_batch(rng, [1, 2]))
    state = waiting.optimizer.state[waiting.model.classifier.weight]
    assert state["exp_avg"][3].any() and state["exp_avg_sq"][3].any()
    learnt = state["exp_avg"][:3].clone()
    images, labels = toy_batch(rng, [3])
    x = normalise(torch.from_numpy(images)).contiguous(memory_format=torch.channels_last)
    assert waiting._fit_new_classes(x, torch.from_numpy(labels)) == [3]
    assert not state["exp_avg"][3].any() and not state["exp_avg_sq"][3].any()
    assert torch.equal(state["exp_avg"][:3], learnt)


def test_a_checkpoint_written_before_the_optimiser_choice_resumes_with_sgd(tmp_path):
    torch.manual_seed(3)
    rng = np.random.default_rng(3)
    trainer = ChildTrainer(TINY, {1: "red", 2: "blue"})  # SGD, as every child was until 2026-12-22
    for _ in range(3):
        trainer.train_step(*toy_batch(rng, [1, 2]))
    payload = torch.load(trainer.save(tmp_path), weights_only=True)
    del payload["config"]["optimizer"]
    save_checkpoint_atomically(payload, tmp_path / "older.pt")
    resumed = ChildTrainer.resume(tmp_path / "older.pt", bf16=TINY.bf16)
    assert isinstance(resumed.optimizer, torch.optim.SGD) and resumed.config.optimizer == "sgd"
    batch = toy_batch(rng, [1, 2])
    assert trainer.train_step(*batch) == pytest.approx(resumed.train_step(*batch), abs=1e-6)


def test_the_weights_average_is_what_inference_reads_and_leaves_training_alone(tmp_path, monkeypatch):
    # fp32 throughout: where the CPU has bf16, load would hold the weights in it and the live
    # network would run under autocast, two roundings of the same weights (0.03 apart in logits)
    monkeypatch.setenv(BF16_ENV, "0")
    with pytest.raises(ValueError, match="weight_average_iterations must be in 0..100000, got -1"):
        replace(TINY, weight_average_iterations=-1)
    torch.manual_seed(4)
    averaging = ChildTrainer(replace(TINY, weight_average_iterations=4), {1: "red", 2: "blue"})
    torch.manual_seed(4)
    plain = ChildTrainer(TINY, {1: "red", 2: "blue"})
    assert plain.inference_network() is plain.model
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    head_weight = "head.merge.0.weight"
    steps = []  # the training network's head weight after each step
    for _ in range(7):
        assert averaging.train_step(*toy_batch(rng_a, [1, 2])) == plain.train_step(*toy_batch(rng_b, [1, 2]))
        steps.append(averaging.model.state_dict()[head_weight].clone())
    for a, b in zip(averaging.model.parameters(), plain.model.parameters()):
        assert torch.equal(a, b), "training is the same step for step"
    # the plain mean of the first 4 steps' weights, then each step 1/4 of the way to the weights
    expected = torch.stack(steps[:4]).mean(0)
    for weights in steps[4:]:
        expected += (weights - expected) / 4
    averaged = averaging.inference_network()
    assert averaged is not averaging.model and not averaged.training
    assert torch.allclose(averaged.state_dict()[head_weight], expected, atol=1e-6)
    assert not torch.allclose(expected, steps[-1], atol=1e-3)
    frozen = "backbone.stem.0.weight"  # frozen_stages 0 in TINY: the stem learns; a frozen layer stays itself
    assert not torch.equal(averaged.state_dict()[frozen], averaging.model.state_dict()[frozen])
    # a new class's row enters the average as it starts, then as fitted on its first batch
    averaging.set_labels({1: "red", 2: "blue", 3: "green"})
    assert torch.equal(averaged.classifier.weight[3], averaging.model.classifier.weight[3])
    assert averaged.classifier.weight.shape[0] == 4 and not averaged.classifier.weight.requires_grad
    images, labels = toy_batch(rng_a, [3])
    x = normalise(torch.from_numpy(images)).contiguous(memory_format=torch.channels_last)
    assert averaging._fit_new_classes(x, torch.from_numpy(labels)) == [3]
    assert torch.equal(averaged.classifier.weight[3], averaging.model.classifier.weight[3])
    assert torch.equal(averaged.classifier.bias[3], averaging.model.classifier.bias[3])
    for _ in range(3):
        averaging.train_step(*toy_batch(rng_a, [1, 2, 3]))
    # the checkpoint: the average for inference (its head's batch norm recomputed for it), the
    # training network's weights to resume from
    path = averaging.save(tmp_path)
    payload = torch.load(path, weights_only=True)
    for name, value in averaged.state_dict().items():
        assert torch.equal(payload["state_dict"][name], value)
    for name, value in averaging.model.state_dict().items():
        assert torch.equal(payload["training_state_dict"][name], value)
    loaded = ChildModel.load(path)
    image = toy_batch(rng_a, [1, 2, 3], 1)[0][0]
    # an evaluation of the live average moves its grown classifier to channels_last (new tensors):
    # the steps after it must still average into the network inference reads
    assert np.allclose(loaded.probabilities(image), ChildModel(averaged, averaging.state.labels, (64, 48))
                       .probabilities(image), atol=1e-4)
    resumed = ChildTrainer.resume(path, bf16=TINY.bf16)
    batch = toy_batch(rng_a, [1, 2, 3])
    assert averaging.train_step(*batch) == pytest.approx(resumed.train_step(*batch), abs=1e-6)
    for mine, theirs in ((averaging.model, resumed.model), (averaged, resumed.inference_network())):
        for a, b in zip(mine.state_dict().values(), theirs.state_dict().values()):
            assert torch.allclose(a.float(), b.float(), atol=1e-6)


def test_a_learning_rate_far_from_its_optimisers_measured_ones_is_doubted():
    assert learning_rate_doubt(ChildConfig()) is None  # AdamW at 0.001
    assert learning_rate_doubt(ChildConfig(optimizer="sgd", learning_rate=0.02)) is None
    assert learning_rate_doubt(ChildConfig(optimizer="adamw", learning_rate=0.0002)) is None  # within 3x of 0.0005
    assert learning_rate_doubt(ChildConfig(optimizer="adamw", learning_rate=0.02)) == (
        "learning_rate 0.02 with optimizer adamw: the rates measured are adamw 0.0005-0.002, sgd 0.01-0.04; "
        "is it the other optimiser's rate?")
    assert "with optimizer sgd" in learning_rate_doubt(ChildConfig(optimizer="sgd", learning_rate=0.001))
