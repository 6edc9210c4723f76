"""The child replicated over processes with torch DistributedDataParallel (gloo, 2 CPU processes)."""
import os
import socket
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from quickseg_ros.child import ChildConfig, ChildTrainer

CONFIG = ChildConfig(backbone="resnet18_half", head_channels=16, train_size=(64, 48),
                     frozen_stages=0, bf16=False, fit_new_classes=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


LEARNING_RATES = {"sgd": 0.05, "adamw": 0.001}


def replica(rank, world_size, port, out_dir, optimizer):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world_size)
    try:
        torch.manual_seed(100 + rank)  # different initial weights: DDP must broadcast rank 0's
        config = replace(CONFIG, optimizer=optimizer, learning_rate=LEARNING_RATES[optimizer])
        trainer = ChildTrainer(config, {1: "red"})
        trainer.enable_distributed()
        rng = np.random.default_rng(rank)  # each replica sees different data
        losses = []
        for step in range(3):
            images = rng.integers(0, 255, (2, 48, 64, 3), dtype=np.uint8)
            labels = (images[..., 0] > 128).astype(np.int64)
            if step == 2 and rank == 0:  # the new class shows on one replica only: its fitted row
                labels[:, :24] = 2         # must still reach both
            losses.append(trainer.train_step(images, labels))
            if step == 1:  # classes grow on every replica, training goes on
                trainer.set_labels({1: "red", 2: "blue"})
        weights = torch.cat([p.detach().flatten() for p in trainer.model.parameters()])
        torch.save({"weights": weights, "losses": losses, "fitted": sorted(trainer.state.fitted_classes)}, os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("optimizer", sorted(LEARNING_RATES))
def test_two_replicas_stay_identical_while_seeing_different_data(tmp_path, optimizer):
    mp.spawn(replica, args=(2, free_port(), str(tmp_path), optimizer), nprocs=2, join=True)
    a, b = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert a["losses"] != b["losses"], "the replicas trained on different batches"
    assert torch.allclose(a["weights"], b["weights"], atol=1e-6), "gradients are averaged: weights agree"
    assert a["fitted"] == b["fitted"] == [0, 1, 2], "rows fitted on either replica are fitted on both"
