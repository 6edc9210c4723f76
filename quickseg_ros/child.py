"""The child: online training of the semantic segmentation network, its checkpoints, and
inference. Plain Python.

Class index k of the network is the item store's class id k (0 = background), so the class
table is the store's and growing it only ever appends. Checkpoints hold the weights, the
optimiser state and the counters, so a trainer restarted from one goes on where it stopped.
"""
from __future__ import annotations

import copy
import re
import threading
import time
from collections import OrderedDict, deque
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Callable, Generic, Optional, TypeVar

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .networks import Segmenter, bf16_forward, fold_batchnorm, normalise, use_bf16
from .tutor import CHECKPOINT_FORMAT as TUTOR_FORMAT, CheckpointError, load_checkpoint, save_checkpoint_atomically

CHILD_FORMAT = "quickseg-child"
CHECKPOINT_NAME = re.compile(r"child_\d{6,}\.pt")  # what save writes, and all a checkpoint folder is read for
START_FORMAT = "quickseg-child-start"  # backbone + head pretrained on known items (child_pretraining.py)
SHIPPED_START = Path(__file__).resolve().parent / "data" / "child_start.pt"  # for the default child
# the shipped starts, by the child shape each fits (backbone, head channels)
SHIPPED_STARTS = {("resnet18_half", 64): SHIPPED_START,
                  ("resnet18", 128): SHIPPED_START.with_name("child_start_resnet18.pt")}


def shipped_start(backbone: str, head_channels: int) -> Path:
    """The shipped child start that fits a child of this backbone and head width; another shape
    needs its own (``pretrain_child --backbone ... --head-channels ...``)."""
    path = SHIPPED_STARTS.get((backbone, int(head_channels)))
    if path is None:
        shapes = ", ".join(f"{b} with {c} head channels" for b, c in SHIPPED_STARTS)
        raise CheckpointError(f"no child start ships for a {backbone} child with {head_channels} head channels "
                              f"(they fit: {shapes}); make one with pretrain_child --backbone {backbone} "
                              f"--head-channels {head_channels} and give it as start_checkpoint")
    return path


def checkpoint_name(version: int) -> str:
    """The file name of a child checkpoint's version (zero-padded: the names sort as the versions)."""
    return f"child_{version:06d}.pt"


def checkpoint_files(directory: Path) -> list[Path]:
    """The child checkpoints in ``directory``, oldest first; other files (a cell's own
    child_best.pt copy, a write's temporary file) are not theirs to load or prune."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.glob("child_*.pt") if CHECKPOINT_NAME.fullmatch(p.name))


OPTIMIZERS = {"sgd", "adamw"}
# the learning rates measured for each optimiser (bench/HISTORY.md, 2026-12-19 and 2026-12-22)
MEASURED_RATES = {"adamw": (0.0005, 0.002), "sgd": (0.01, 0.04)}


def learning_rate_doubt(config: "ChildConfig") -> Optional[str]:
    """A warning when the learning rate is far outside what was measured for its optimiser (a
    cell's file that sets SGD's 0.02 and leaves the optimiser at AdamW trains at 20x its rate),
    else None. Not an error: a rate is the cell's to choose."""
    low, high = MEASURED_RATES[config.optimizer]
    if low / 3 <= config.learning_rate <= high * 3:
        return None
    others = ", ".join(f"{name} {a:g}-{b:g}" for name, (a, b) in sorted(MEASURED_RATES.items()))
    return (f"learning_rate {config.learning_rate:g} with optimizer {config.optimizer}: the rates measured are "
            f"{others}; is it the other optimiser's rate?")


@dataclass
class ChildConfig:
    # ResNet-18 at half width (32-256 channels) with a head of 64 channels, started from a start
    # pretrained on the known items from scratch: on the 2-core AVX2 machine it trained 4x the
    # images of ResNet-18 + a 128-channel head in 10 minutes (23 against 5.8 images/s) and led
    # the rendered tote by 62.7 against 55.6 mIoU at its detection scale, its whole detection
    # 99 ms split by connected components (bench/HISTORY.md, 2026-12-18, fourteenth)
    backbone: str = "resnet18_half"
    head_channels: int = 64
    train_size: tuple[int, int] = (320, 240)  # width, height of training images
    batch_size: int = 4
    # "adamw" (Adam with decoupled weight decay: each parameter's step scaled by its own
    # gradient's size) or "sgd", the paper's (momentum, weight decay); both follow the step policy
    # and warmup below. AdamW at lr 0.001 against SGD at its best rate (0.02), paired on the same
    # stream on the fp32 AVX2 machine: the rendered tote at its detection scale +3.1 / +1.9 mIoU
    # (seed 0) and +1.8 / +3.2 (seed 1) at 5000 / 10000 images, the novel piles +3.6 / +1.6 and
    # +1.6 / +2.7 at 2000 / 5000, in about the same time; lr 0.0005 +0.8 / +2.7 and +2.6 / -1.0,
    # 0.002 -5.6 / -0.2 (bench/HISTORY.md, 2026-12-22). SGD wants learning_rate 0.02 for the
    # half-width child (it led 0.01 on three seeds, 2026-12-19) and 0.01 for the ResNet-18 one.
    optimizer: str = "adamw"
    learning_rate: float = 0.001
    momentum: float = 0.9
    weight_decay: float = 1e-4
    lr_step_iterations: int = 2000  # step policy: lr x lr_gamma every this many iterations
    lr_gamma: float = 0.5
    # A cell trains for hours: halving every 2000 steps from the first left an item taught an
    # hour in (about 22000 steps here) 1/2048 of the rate, and it learnt little (the rendered
    # tote: 29.5 IoU 5000 images after its arrival). The step policy never goes below this
    # fraction of learning_rate: with the floor at 1/16 the late item reached 62.6 / 57.8 and the
    # old items moved +1.0 / +0.5 (the tote / the piles, its pixels left out; bench/HISTORY.md,
    # `child_learning.py --phases late`). 0 = the paper's policy.
    lr_min_fraction: float = 0.0625
    # The step policy counted from the newest class's arrival instead of the first step: the full
    # rate again at every new item. Measured and not kept (on from 2026-12-22 noon to evening):
    # 9000 steps in, the old items -3.5 / -2.9 after 5000 images, the late item 55.5 / 65.9.
    lr_restart_on_new_class: bool = False
    # the learning rate ramped up linearly over this many first iterations (0 = none): a large
    # rate's first steps can knock a pretrained start off. Measured and not kept: lr 0.02 with
    # 100 warmup steps was within the noise of lr 0.01 on the rendered tote (bench/HISTORY.md)
    lr_warmup_iterations: int = 0
    # stem + this many backbone stages frozen: cheaper steps (the backward skips the largest
    # feature maps). From the child start on the fp32 AVX2 machine, stem + stage 1 frozen saw
    # 1.2x the images and led both test sets at 5 minutes (+5.2 / +3.0 mIoU, paired); from the
    # tutor's backbone (Intel, bf16) every stage learning had led (bench/HISTORY.md)
    frozen_stages: int = 1
    # with a tutor as the start, take its head (FSB/FIB/CEB) too (same head_channels needed); a
    # child start always brings its head. Measured: the tutor's head is a worse start than a
    # fresh one (35.0 against 41.1 mIoU on the rendered tote, bench/results/child.md)
    start_head: bool = False
    # bf16 autocast in training: None = where the CPU computes bf16 (AVX512-BF16, AMX), fp32
    # elsewhere, where emulated bf16 is about 10x slower (bench/results/precision.md). A
    # machine's property, not the model's: a resumed trainer decides again.
    bf16: Optional[bool] = None
    # the loss averaged over this share of each batch's pixels, the hardest (highest loss) ones:
    # 1 = plain cross entropy over all of them (online hard example mining below 1). Measured
    # and not kept (bench/results/child.md): 0.25 and 0.5 gained 2-3 mIoU on the novel piles
    # at 10 minutes but none on the rendered tote, their curves dipped on the way, and with the
    # learning rate halved (the mined loss is larger) the gain was gone
    hard_pixel_fraction: float = 1.0
    # the Lovasz-softmax loss (Berman et al. 2018, a convex surrogate of each class's IoU, the
    # measure mIoU averages) added to the cross entropy with this weight; 0 = cross entropy
    # alone. It weighs a small item's pixels as much as the background's many: the cross
    # entropy, by pixel count, spends its gradient on the background. Computed on every
    # ``iou_loss_stride``-th pixel of each axis (it sorts each present class's pixels)
    iou_loss_weight: float = 0.0
    iou_loss_stride: int = 2
    # a class's classifier row, until then untrained (a new child's every row, a new item's
    # when it arrives), fitted the first time the class shows in a batch (fit_classifier_rows:
    # the class's mean feature there, refined by a softmax regression on that batch's features
    # with every trained row held), so the class is told apart from the first step on instead
    # of after hundreds of SGD steps from near zero (bench/results/child.md)
    fit_new_classes: bool = True
    fit_min_pixels: int = 16  # at the head's stride (4): fewer pixels of a class wait for a later batch
    # the loss computed at 1/loss_stride of the labels' size: 1 = the paper's (the logits
    # upsampled to the labels); 2, or 4 = the head's own grid (no upsampling), against each
    # cell's class shares as soft targets (class_shares). 4: a step 1.25x cheaper here, as much
    # learnt per image (paired at 2000 / 5000 images: the rendered tote -0.1 / +0.3 and +2.4 /
    # -0.8 mIoU on seeds 0 / 1, -1.0 / -0.5 at 10000; the novel piles -1.4 / -0.7;
    # bench/HISTORY.md, 2026-12-20)
    loss_stride: int = 4
    # the head's batch-norm statistics recomputed at the current weights from the last this many
    # training batches (their plain mean, no grad) before every checkpoint and evaluation; 0 =
    # the running averages as trained. Training itself is untouched (in training BN uses each
    # batch's own statistics), only what inference uses: the running averages (momentum 0.1)
    # trail weights that move at every step. Paired on the rendered tote (the same training, so
    # the difference is the statistics' alone): +2.1 / +1.0 mIoU at 5000 / 10000 images on seed
    # 0, +2.8 / +0.2 on seed 1, at its detection scale; the novel piles +4.4 / +0.7 at 2000 /
    # 5000 (bench/HISTORY.md, 2026-12-21); a refresh of 10 batches took 0.3 s on the 2-core
    # AVX-512 machine in bf16.
    precise_bn_batches: int = 10
    # checkpoints and evaluations from an exponential moving average of the weights over about
    # this many last iterations (each step moves the average 1/this of the way to the weights;
    # fewer in the first steps); 0 = the weights as trained. Training is untouched: the average
    # is a second copy that only inference reads, its head's batch norm recomputed for it
    # (precise_bn_batches). A new class's row enters the average as fitted, so it is not held back.
    # Off: paired with AdamW on the tote (seed 0, 5000 / 10000 images) 250 steps gave -0.3 / +0.8
    # and 1000 steps -2.4 / -0.9, inside the noise or worse (bench/HISTORY.md, 2026-12-22).
    weight_average_iterations: int = 0

    def __post_init__(self):
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {sorted(OPTIMIZERS)}, got {self.optimizer!r}")
        # the comparisons written so that NaN fails them
        if not (0.0 < self.learning_rate < 10.0) or not (0.0 < self.lr_gamma <= 1.0):
            raise ValueError(f"learning_rate must be in (0, 10) and lr_gamma in (0, 1], "
                             f"got {self.learning_rate} and {self.lr_gamma}")
        if self.batch_size < 1 or self.lr_step_iterations < 1:
            raise ValueError(f"batch_size and lr_step_iterations must be at least 1, "
                             f"got {self.batch_size} and {self.lr_step_iterations}")
        if not (0.0 <= self.momentum < 1.0) or not (0.0 <= self.weight_decay < 1.0):
            raise ValueError(f"momentum and weight_decay must be in [0, 1), "
                             f"got {self.momentum} and {self.weight_decay}")
        if not 0.0 < self.hard_pixel_fraction <= 1.0:
            raise ValueError(f"hard_pixel_fraction must be in (0, 1], got {self.hard_pixel_fraction}")
        if not (0.0 <= self.iou_loss_weight <= 100.0):  # also refuses NaN
            raise ValueError(f"iou_loss_weight must be in [0, 100], got {self.iou_loss_weight}")
        if not 1 <= self.iou_loss_stride <= 16:
            raise ValueError(f"iou_loss_stride must be in 1..16, got {self.iou_loss_stride}")
        if not 0.0 <= self.lr_min_fraction <= 1.0:  # also refuses NaN
            raise ValueError(f"lr_min_fraction must be in [0, 1], got {self.lr_min_fraction}")
        if self.lr_warmup_iterations < 0:
            raise ValueError(f"lr_warmup_iterations must be >= 0, got {self.lr_warmup_iterations}")
        if not 0 <= self.precise_bn_batches <= 1000:
            raise ValueError(f"precise_bn_batches must be in 0..1000, got {self.precise_bn_batches}")
        if not 0 <= self.weight_average_iterations <= 100_000:
            raise ValueError(f"weight_average_iterations must be in 0..100000, got {self.weight_average_iterations}")
        if self.fit_min_pixels < 1:
            raise ValueError(f"fit_min_pixels must be at least 1, got {self.fit_min_pixels}")
        if self.loss_stride not in (1, 2, 4) or any(side % self.loss_stride for side in self.train_size):
            raise ValueError(f"loss_stride must be 1, 2 or 4 and divide train_size {list(self.train_size)} "
                             f"(else set loss_stride 1), got {self.loss_stride}")


@dataclass
class TrainerState:
    iteration: int = 0
    images_seen: int = 0
    # the iteration the step policy counts from: the newest class's arrival (ChildConfig.lr_restart_on_new_class)
    schedule_start: int = 0
    version: int = 0  # of the newest checkpoint written
    labels: dict[int, str] = field(default_factory=dict)  # class id -> label
    # class ids (0 = background) whose classifier rows have learnt: every other row waits for
    # its fit (ChildConfig.fit_new_classes); a checkpoint's rows have all learnt
    fitted_classes: set[int] = field(default_factory=set)
    # forgotten items (the store's forget): out of ``labels``, their rows silenced for good
    forgotten_classes: set[int] = field(default_factory=set)
    # the newest validation before a checkpoint, carried in it for a person choosing one:
    # {"miou": %, "class_iou": {class id: %}, "iteration": the step it was measured at}
    validation: dict = field(default_factory=dict)


# A forgotten class's classifier row: zero weights and this bias, so its logit never competes
# (its softmax share, and so its gradient, is 0). Set again after every step: weight decay
# alone would bring it back to 0 over a long enough run.
SILENCED_BIAS = -1e4


def class_shares(labels: torch.Tensor, num_classes: int, stride: int) -> torch.Tensor:
    """(N, H, W) class ids -> (N, num_classes, H / stride, W / stride) float: each class's share
    of each stride x stride cell (the labels brought to a coarser grid without losing a thin
    item or an edge's position: soft targets). One bincount: a tenth of one-hot + pooling."""
    n, height, width = labels.shape
    h, w = height // stride, width // stride
    rows = torch.arange(h * stride).div(stride, rounding_mode="floor")
    columns = torch.arange(w * stride).div(stride, rounding_mode="floor")
    cell = rows[:, None] * w + columns[None, :]
    index = (torch.arange(n)[:, None, None] * num_classes + labels[:, :h * stride, :w * stride]) * (h * w) + cell
    counts = torch.bincount(index.flatten(), minlength=n * num_classes * h * w)
    return counts.view(n, num_classes, h, w).float().div_(stride * stride)


def pixel_loss(logits: torch.Tensor, labels: torch.Tensor, hard_fraction: float = 1.0,
               iou_weight: float = 0.0, iou_stride: int = 2) -> torch.Tensor:
    """Cross entropy per pixel, averaged over all pixels or over the ``hard_fraction`` of them
    with the highest loss (the rest are learnt already: their gradient is spent elsewhere),
    plus ``iou_weight`` x the Lovasz-softmax loss on every ``iou_stride``-th pixel. ``labels``:
    (N, H, W) class ids, or (N, C, H, W) class shares (soft targets, class_shares); the
    Lovasz term takes each pixel's largest share."""
    if hard_fraction >= 1.0:
        loss = F.cross_entropy(logits, labels)
    else:
        per_pixel = F.cross_entropy(logits, labels, reduction="none").flatten()
        loss = per_pixel.topk(max(1, int(hard_fraction * per_pixel.numel())), sorted=False).values.mean()
    if iou_weight > 0:
        if labels.is_floating_point():
            labels = labels.argmax(1)
        loss = loss + iou_weight * lovasz_softmax(logits[:, :, ::iou_stride, ::iou_stride],
                                                  labels[:, ::iou_stride, ::iou_stride])
    return loss


def lovasz_softmax(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """The Lovasz-softmax loss (Berman, Triki, Blaschko, CVPR 2018) of (N, K, H, W) logits
    against (N, H, W) class ids, averaged over the classes present in ``labels``: for each, the
    Lovasz extension of its Jaccard loss (1 - IoU) at the pixels' errors |[label = k] - p_k|.
    0 when every pixel's own class has probability 1; with hard 0/1 probabilities it equals
    1 - IoU of each class, averaged."""
    probabilities = logits.float().softmax(dim=1).permute(0, 2, 3, 1).reshape(-1, logits.shape[1])
    labels = labels.reshape(-1)
    per_class = []
    for k in torch.unique(labels).tolist():
        truth = (labels == k).float()
        errors, order = torch.sort((truth - probabilities[:, k]).abs(), descending=True)
        truth = truth[order]
        # the Jaccard loss of the k pixels with the largest errors taken as wrong, for k = 1..P;
        # its increments weigh the sorted errors
        total = truth.sum()
        jaccard = 1.0 - (total - truth.cumsum(0)) / (total + (1.0 - truth).cumsum(0))
        increments = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
        per_class.append(torch.dot(errors, increments))
    return torch.stack(per_class).mean()


def fit_classifier_rows(features: torch.Tensor, targets: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                        rows: list[int], learnt: set[int], iterations: int = 20,
                        l2: float = 1e-2, start_norm: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """New weights (len(rows), C) and biases (len(rows),) for the classifier ``rows`` from (P, C)
    float32 pixel features and their (P,) class ids; every other row of ``weight`` (K, C) and
    ``bias`` (K,) is held as it is. Every row must have pixels.

    Start: each row's nearest class mean in linear form (logit_k = f.mu_k / v - |mu_k|^2 / 2v +
    log prior_k, v the pooled per-channel variance of a feature around its class mean), scaled
    so that its largest row has norm ``start_norm``; then L-BFGS steps of the cross entropy over the
    pixels of the fitted rows and of the ``learnt`` ones (a class in neither has no row to go to
    yet), plus ``l2`` x the rows' squared norm. The L2 term keeps the rows at the scale SGD's
    weight decay holds trained rows at (norms about 1-2 after 10 minutes): unpenalised, the
    rows one batch separates grow to norms of 15-27 and logits of 100s, and the steps after
    them diverged (loss 0.1 -> 12)."""
    index = torch.as_tensor(list(rows), dtype=torch.long)
    position = torch.full((weight.shape[0],), -1, dtype=torch.long)
    position[index] = torch.arange(len(index))
    of_pixel = position[targets]
    means = torch.stack([features[of_pixel == i].mean(dim=0) for i in range(len(index))])
    counts = torch.bincount(of_pixel[of_pixel >= 0], minlength=len(index)).float()
    own = of_pixel >= 0
    variance = (features[own] - means[of_pixel[own]]).pow(2).mean().clamp_min(1e-6)
    start_weight = means / variance
    start_bias = -means.pow(2).sum(dim=1) / (2 * variance) + torch.log(counts / counts.sum())
    shrink = start_norm / start_weight.norm(dim=1).max()
    start_weight, start_bias = start_weight * shrink, start_bias * shrink
    taking_part = own | torch.isin(targets, torch.as_tensor(sorted(learnt), dtype=torch.long))
    features, targets = features[taking_part], targets[taking_part]
    held_logits = (features @ weight.T + bias).detach()
    fitted_weight = start_weight.clone().requires_grad_(True)
    fitted_bias = start_bias.clone().requires_grad_(True)
    optimizer = torch.optim.LBFGS([fitted_weight, fitted_bias], max_iter=iterations, line_search_fn="strong_wolfe")

    def closure():
        optimizer.zero_grad()
        logits = held_logits.index_copy(1, index, (features @ fitted_weight.T + fitted_bias))
        loss = F.cross_entropy(logits, targets) + l2 * fitted_weight.pow(2).sum()
        loss.backward()
        return loss
    with torch.enable_grad():
        optimizer.step(closure)
    return fitted_weight.detach(), fitted_bias.detach()


# What a resumed trainer keeps from its checkpoint whatever it is asked: the network's shape,
# the optimiser state's, and the training size that the detection scale was chosen for. Every
# other setting says how training goes on from here (ChildTrainer.retune).
FIXED_BY_CHECKPOINT = ("backbone", "head_channels", "train_size", "optimizer", "frozen_stages",
                       "weight_average_iterations", "start_head")


class ChildTrainer:
    def __init__(self, config: Optional[ChildConfig] = None, labels: Optional[dict[int, str]] = None,
                 start_checkpoint: Optional[Path] = None, num_classes: int = 0):
        """``num_classes``: classifier rows beyond the labels' (a checkpoint's rows of forgotten items)."""
        self.config = config = config or ChildConfig()
        self.bf16 = use_bf16() if config.bf16 is None else bool(config.bf16)
        self.state = TrainerState(labels=dict(labels or {}))
        self.model = Segmenter(config.backbone, max(self._num_classes(self.state.labels), num_classes),
                               config.head_channels)
        if start_checkpoint is not None:
            self._start_from(Path(start_checkpoint))
        self.model.freeze_backbone_batchnorm(config.frozen_stages)
        self.model = self.model.to(memory_format=torch.channels_last)
        self.optimizer = self._make_optimizer()
        self._distributed = False
        self._forward = self.model  # the module that runs the training forward pass
        self.model.train()
        # the last batches trained on (copies of the images as given), for refresh_batchnorm
        self._recent_batches: deque = deque(maxlen=max(1, config.precise_bn_batches))
        self._refreshed_at: Optional[int] = None  # the iteration of the last refresh
        # the moving average of the weights that inference reads (weight_average_iterations)
        self._averaged: Optional[Segmenter] = self._copy_for_averaging() if config.weight_average_iterations else None

    def _copy_for_averaging(self) -> Segmenter:
        averaged = copy.deepcopy(self.model).eval()
        for param in averaged.parameters():
            param.requires_grad_(False)
        return averaged

    def inference_network(self) -> Segmenter:
        """The network that checkpoints and evaluations use: the weights' moving average
        (ChildConfig.weight_average_iterations), else the training network itself."""
        return self._averaged if self._averaged is not None else self.model

    @torch.no_grad()
    def _update_average(self) -> None:
        # looked up at each step: moving a module (.to, a grown classifier) can replace its tensors
        live = dict(self.model.named_parameters()) | dict(self.model.named_buffers())
        averaged = dict(self._averaged.named_parameters()) | dict(self._averaged.named_buffers())
        # the floating tensors: weights and batch-norm statistics (not its counters, which only
        # the statistics' recomputation reads)
        names = [name for name, tensor in live.items() if tensor.is_floating_point()]
        # until the horizon the plain mean of every step's weights, so the start weighs no more than a step
        horizon = min(self.config.weight_average_iterations, self.state.iteration)
        torch._foreach_lerp_([averaged[k] for k in names], [live[k] for k in names], 1.0 / max(1.0, horizon))

    def enable_distributed(self) -> None:
        """Replicate training across the processes of the default torch.distributed group
        (the paper ran the child on every GPU; here gloo on CPU processes): gradients are
        averaged, so every replica stays identical. Call after torch.distributed.init_process_group."""
        from torch.nn.parallel import DistributedDataParallel

        self._distributed = True
        self._forward = DistributedDataParallel(self.model)

    @staticmethod
    def _num_classes(labels: dict[int, str]) -> int:
        return max(labels, default=0) + 1

    def _make_optimizer(self) -> torch.optim.Optimizer:
        learning = [p for p in self.model.parameters() if p.requires_grad]
        if self.config.optimizer == "adamw":
            # fused: one kernel over all parameters, a step as cheap as SGD's here (4 against 16 ms)
            return torch.optim.AdamW(learning, lr=self.config.learning_rate, weight_decay=self.config.weight_decay,
                                     fused=True)
        return torch.optim.SGD(learning, lr=self.config.learning_rate, momentum=self.config.momentum,
                               weight_decay=self.config.weight_decay)

    def _start_from(self, path: Path) -> None:
        """Start from a child start pretrained on known items (backbone and head), or from a
        tutor: the paper pretrains the child's backbone for class-agnostic segmentation."""
        payload = load_checkpoint(path, (START_FORMAT, TUTOR_FORMAT))
        architecture = payload.get("architecture", {})
        parts = [("backbone", self.model.backbone, f"a {architecture.get('backbone')} backbone, "
                                                   f"the child a {self.config.backbone}")]
        if self.config.start_head or payload["format"] == START_FORMAT:
            parts.append(("head", self.model.head, f"{architecture.get('head_channels')} head channels, "
                                                   f"the child {self.config.head_channels}"))
        for prefix, module, mismatch in parts:
            state = {k[len(prefix) + 1:]: v.float() if v.is_floating_point() else v
                     for k, v in payload["state_dict"].items() if k.startswith(prefix + ".")}
            try:
                module.load_state_dict(state, strict=True)
            except RuntimeError as error:
                raise CheckpointError(f"start '{path}' has {mismatch}: {str(error).splitlines()[0]}") from None

    # ---------------------------------------------------------------- classes
    def set_labels(self, labels: dict[int, str]) -> list[int]:
        """Adopt the store's class table (it only grows); returns the new class ids. The
        classifier grows in place, keeping old weights and optimiser state."""
        new_ids = sorted(set(labels) - set(self.state.labels))
        forgotten = sorted(set(labels) & self.state.forgotten_classes)
        if forgotten:
            raise ValueError(f"class id(s) {forgotten} were forgotten: they are never learnt again")
        for class_id, label in labels.items():
            known = self.state.labels.get(class_id)
            if known is not None and known != label:
                raise ValueError(f"class id {class_id} is '{known}' here but '{label}' in the new table")
        self.state.labels.update(labels)
        if new_ids and self.config.lr_restart_on_new_class:
            self.state.schedule_start = self.state.iteration
        grown = self._num_classes(self.state.labels) > self.model.num_classes
        old_rows = self.model.num_classes
        self.model.grow_classes(self._num_classes(self.state.labels), self.optimizer,
                                silenced=self.state.forgotten_classes)
        if grown and self._averaged is not None:  # the new rows enter the average as they start
            self._averaged.grow_classes(self.model.num_classes)
            with torch.no_grad():
                for averaged, live in ((self._averaged.classifier.weight, self.model.classifier.weight),
                                       (self._averaged.classifier.bias, self.model.classifier.bias)):
                    averaged[old_rows:] = live[old_rows:]
            self._averaged.classifier.requires_grad_(False)
        if grown:  # an id forgotten before its row existed (taught, never learnt) gets a silenced row too
            self._silence_rows([c for c in self.state.forgotten_classes if old_rows <= c < self.model.num_classes])
        if grown and self._distributed:  # DDP registers parameters when wrapping: wrap the grown model again
            self.enable_distributed()
        return new_ids

    def rename_classes(self, labels: dict[int, str]) -> list[int]:
        """New labels for classes in the table (the store's ``rename``): ids, rows and all that
        was learnt stay. Returns the ids renamed; ids not in the table are left to set_labels."""
        renamed = sorted(c for c, label in labels.items() if self.state.labels.get(c, label) != label)
        for class_id in renamed:
            self.state.labels[class_id] = labels[class_id]
        return renamed

    @torch.no_grad()
    def forget_classes(self, class_ids) -> list[int]:
        """Forgotten items (the store's ``forget``): out of the class table, their rows silenced
        (SILENCED_BIAS) in the training network and its average, their optimiser moments cleared,
        so they are neither learnt nor predicted again. Ids are never reused, so the rows stay
        where they are. Returns the ids that were in the table."""
        ids = sorted({int(c) for c in class_ids} - {0} - self.state.forgotten_classes)
        if not ids:
            return []
        known = [c for c in ids if c in self.state.labels]
        for class_id in ids:
            self.state.labels.pop(class_id, None)
        self.state.forgotten_classes.update(ids)
        self.state.fitted_classes.update(ids)  # never fitted: a held row of the fit, at SILENCED_BIAS
        self._silence_rows([c for c in ids if c < self.model.num_classes])
        return known

    @torch.no_grad()
    def _silence_rows(self, class_ids: list[int]) -> None:
        if not class_ids:
            return
        rows = torch.as_tensor(class_ids, dtype=torch.long)
        for network in [self.model] + ([self._averaged] if self._averaged is not None else []):
            network.classifier.weight[rows] = 0
            network.classifier.bias[rows] = SILENCED_BIAS
        self._clear_moments(rows)

    @torch.no_grad()
    def _clear_moments(self, rows: torch.Tensor) -> None:
        """The optimiser's state of these classifier rows to 0 (SGD's momentum, Adam's moments)."""
        for param in (self.model.classifier.weight, self.model.classifier.bias):
            for buffer in self.optimizer.state.get(param, {}).values():
                if torch.is_tensor(buffer) and buffer.shape == param.shape:
                    buffer[rows] = 0

    # ---------------------------------------------------------------- training
    def learning_rate(self) -> float:
        steps = (self.state.iteration - self.state.schedule_start) // max(1, self.config.lr_step_iterations)
        warmup = min(1.0, (self.state.iteration + 1) / self.config.lr_warmup_iterations) \
            if self.config.lr_warmup_iterations else 1.0
        stepped = max(self.config.lr_gamma ** steps, self.config.lr_min_fraction)
        return self.config.learning_rate * stepped * warmup

    def train_step(self, images: np.ndarray, labels: np.ndarray) -> float:
        """One optimiser step on (N, H, W, 3) uint8 RGB images and (N, H, W) class-id labels."""
        if not self.model.training:  # an evaluation in between (ChildModel) left it in eval mode:
            self.model.train()         # the head's BN must go on learning from batch statistics
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate()
        x = normalise(torch.from_numpy(np.ascontiguousarray(images))).contiguous(memory_format=torch.channels_last)
        y = torch.from_numpy(np.ascontiguousarray(labels).astype(np.int64))
        if int(y.max()) >= self.model.num_classes:
            raise ValueError(f"label {int(y.max())} but the classifier has {self.model.num_classes} classes: "
                             "call set_labels first")
        if self.state.forgotten_classes:  # a silenced row as a target would blow the loss up
            forgotten = torch.as_tensor(sorted(self.state.forgotten_classes))
            if bool(torch.isin(y, forgotten).any()):
                raise ValueError("the labels hold a forgotten class: leave its images and scenes out")
        if self.config.fit_new_classes:
            self._fit_new_classes(x, y)
        stride = self.config.loss_stride
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            logits = self._forward(x, stride)
        targets = y if stride == 1 else class_shares(y, self.model.num_classes, stride)
        loss = pixel_loss(logits.float(), targets, self.config.hard_pixel_fraction,
                          self.config.iou_loss_weight, self.config.iou_loss_stride)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if self.state.forgotten_classes:  # weight decay pulls a silenced bias back to 0 (SGD's by ~2e-5 a step)
            self._silence_rows(sorted(c for c in self.state.forgotten_classes if c < self.model.num_classes))
        self.state.iteration += 1
        self.state.images_seen += len(images)
        if self._averaged is not None:
            self._update_average()
        if self.config.precise_bn_batches:
            self._recent_batches.append(np.array(images, copy=True))
        return float(loss.detach())

    @torch.no_grad()
    def refresh_batchnorm(self) -> bool:
        """Recompute the running statistics of the batch norms that learn (the head's; the
        backbone's are frozen) as the plain mean over the last ``precise_bn_batches`` training
        batches at the current weights. Only inference reads them, so training goes on exactly as
        it would have. Returns whether it ran: not with the option off, before the first step, or
        twice at one iteration. Checkpoints and evaluations call it."""
        if not self.config.precise_bn_batches or not self._recent_batches \
                or self._refreshed_at == self.state.iteration:
            return False
        network = self.inference_network()
        network.train()  # the frozen backbone's BN stays in eval mode (Segmenter.train)
        learning = [m for m in network.modules() if isinstance(m, torch.nn.BatchNorm2d) and m.training]
        momenta = [m.momentum for m in learning]
        for norm in learning:
            norm.reset_running_stats()
            norm.momentum = None  # a cumulative mean over the batches below
        try:
            for images in self._recent_batches:
                x = normalise(torch.from_numpy(images)).contiguous(memory_format=torch.channels_last)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
                    network.logits(x)
        finally:
            for norm, momentum in zip(learning, momenta):
                norm.momentum = momentum
            if network is self._averaged:
                network.eval()
        self._refreshed_at = self.state.iteration
        return True

    @torch.no_grad()
    def _fit_new_classes(self, x: torch.Tensor, y: torch.Tensor) -> list[int]:
        """Fit the rows of the classes that show in this batch for the first time
        (ChildConfig.fit_new_classes); returns their ids. Distributed, every replica fits on its
        own batch and the rows are averaged by pixel count, so the replicas stay identical."""
        fresh = [k for k in range(self.model.num_classes) if k not in self.state.fitted_classes]
        if not fresh:
            return []
        stride = 4  # the head's, where the classifier works
        small = y[:, stride // 2::stride, stride // 2::stride]
        pixels_of = torch.bincount(small.flatten(), minlength=self.model.num_classes).double()
        counts = pixels_of[fresh]
        if self._distributed:
            torch.distributed.all_reduce(counts)
        rows = [k for k, n in zip(fresh, counts.tolist()) if n >= self.config.fit_min_pixels]
        if not rows:
            return []
        classifier = self.model.classifier
        local = pixels_of[rows]
        weight = torch.zeros(len(rows), classifier.in_channels, dtype=torch.float64)
        bias = torch.zeros(len(rows), dtype=torch.float64)
        present = local > 0
        if bool(present.any()):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
                features = self.model.head(self.model.backbone(x))
            features = features.float()
            if features.shape[2:] != small.shape[1:]:
                small = F.interpolate(y[:, None].float(), size=features.shape[2:], mode="nearest")[:, 0].long()
            pixels = features.permute(0, 2, 3, 1).reshape(-1, features.shape[1])
            mine = [k for k, here in zip(rows, present.tolist()) if here]
            fitted_weight, fitted_bias = fit_classifier_rows(
                pixels, small.flatten(), classifier.weight[:, :, 0, 0].float(), classifier.bias.float(), mine,
                self.state.fitted_classes)
            weight[present] = fitted_weight.double()
            bias[present] = fitted_bias.double()
        if self._distributed:  # the count-weighted mean of the replicas' rows
            weight *= local[:, None]
            bias *= local
            for tensor in (weight, bias, local):
                torch.distributed.all_reduce(tensor)
            weight /= local.clamp_min(1)[:, None]
            bias /= local.clamp_min(1)
        index = torch.as_tensor(rows)
        classifier.weight[index, :, 0, 0] = weight.to(classifier.weight.dtype)
        classifier.bias[index] = bias.to(classifier.bias.dtype)
        if self._averaged is not None:  # the average takes the fitted rows as they are
            self._averaged.classifier.weight[index] = classifier.weight[index]
            self._averaged.classifier.bias[index] = classifier.bias[index]
        self._clear_moments(index)  # the rows' old momenta pointed elsewhere
        self.state.fitted_classes.update(rows)
        return rows

    # ---------------------------------------------------------------- checkpoints
    def checkpoint_payload(self) -> dict:
        return {
            "format": CHILD_FORMAT, "version": self.state.version,
            "architecture": {"network": "Segmenter", "backbone": self.config.backbone,
                             "head_channels": self.config.head_channels, "num_classes": self.model.num_classes},
            "config": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.config).items()},
            "labels": {int(k): v for k, v in self.state.labels.items()},
            "iteration": self.state.iteration, "images_seen": self.state.images_seen,
            "schedule_start": self.state.schedule_start,
            "fitted_classes": sorted(self.state.fitted_classes),
            "forgotten_classes": sorted(self.state.forgotten_classes),
            "validation": dict(self.state.validation),
            # what inference loads: the weights' average where there is one, the training
            # network's own weights beside it to train on from
            "state_dict": self.inference_network().state_dict(), "optimizer": self.optimizer.state_dict(),
            **({"training_state_dict": self.model.state_dict()} if self._averaged is not None else {}),
            "created": time.time(),
        }

    def save(self, directory: Path) -> Path:
        """Write the next version atomically as child_<version>.pt; returns its path."""
        self.refresh_batchnorm()
        self.state.version += 1
        path = Path(directory) / checkpoint_name(self.state.version)
        save_checkpoint_atomically(self.checkpoint_payload(), path)
        return path

    @classmethod
    def resume(cls, path: Path, bf16: Optional[bool] = None) -> "ChildTrainer":
        """The trainer of a checkpoint, training on in ``bf16`` (ChildConfig.bf16: None = where
        the CPU has it), whatever the machine that wrote it used."""
        payload = load_checkpoint(path, CHILD_FORMAT)
        try:
            stored = {k: tuple(v) if isinstance(v, list) else v for k, v in payload["config"].items()}
            stored.setdefault("optimizer", "sgd")  # written before the choice existed: SGD's state
            config = ChildConfig(**{**stored, "bf16": bf16})
            trainer = cls(config, {int(k): str(v) for k, v in payload["labels"].items()},
                          num_classes=int(payload["architecture"]["num_classes"]))
            trainer.model.load_state_dict(payload.get("training_state_dict", payload["state_dict"]), strict=True)
            if trainer._averaged is not None:
                trainer._averaged.load_state_dict(payload["state_dict"], strict=True)
            trainer.optimizer.load_state_dict(payload["optimizer"])
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise CheckpointError(f"checkpoint '{path}' does not fit the child network: "
                                  f"{str(error).splitlines()[0]}") from None
        trainer.state.iteration, trainer.state.images_seen = int(payload["iteration"]), int(payload["images_seen"])
        trainer.state.schedule_start = int(payload.get("schedule_start", 0))  # older checkpoints: from the first step
        trainer.state.version = int(payload["version"])
        # a checkpoint from before the fit's time: every row it holds has trained
        fitted = payload.get("fitted_classes", range(trainer.model.num_classes))
        trainer.state.fitted_classes = {int(k) for k in fitted}
        trainer.state.forgotten_classes = {int(k) for k in payload.get("forgotten_classes", ())}
        trainer.state.validation = dict(payload.get("validation", {}))
        return trainer

    def retune(self, **settings) -> dict[str, tuple]:
        """Train on with new training settings (ChildConfig fields: rates, step policy, losses,
        batch), as a restarted cell's parameters ask where its checkpoint stored others. The
        fields that the network and the optimiser's state fix (FIXED_BY_CHECKPOINT) are refused,
        and bf16, which resume() decides. Returns {field: (old, new)} for each setting that changed."""
        trainable = {f.name for f in fields(ChildConfig)} - {"bf16"}
        unknown = sorted(set(settings) - trainable)
        fixed = sorted(set(settings) & set(FIXED_BY_CHECKPOINT))
        if unknown:
            raise ValueError(f"cannot retune {', '.join(unknown)}: no such training setting"
                             + (" (bf16 is chosen when resuming)" if "bf16" in unknown else ""))
        if fixed:
            raise ValueError(f"cannot retune {', '.join(fixed)}: the checkpoint's network and optimiser "
                             f"state fix it; a new child can have another")
        current = asdict(self.config)
        changed = {k: (current[k], v) for k, v in settings.items() if current[k] != v}
        if not changed:
            return changed
        self.config = replace(self.config, **{k: new for k, (_, new) in changed.items()})  # checked again
        for group in self.optimizer.param_groups:  # the optimiser's own copies of its settings
            group["weight_decay"] = self.config.weight_decay
            if "momentum" in group:  # SGD's
                group["momentum"] = self.config.momentum
        if "precise_bn_batches" in changed:
            self._recent_batches = deque(self._recent_batches, maxlen=max(1, self.config.precise_bn_batches))
        if "lr_restart_on_new_class" in changed and not self.config.lr_restart_on_new_class:
            self.state.schedule_start = 0  # the count goes from the first step again, as it does with the restart off
        return changed


def apparent_size_ratio(teach_focal_px: float, teach_distance_m: float, focal_px: float, distance_m: float) -> float:
    """How many times larger an item looks to the turntable cameras (focal length and distance
    to the item) than to a detection camera: a pinhole's image of an object scales with focal
    length / distance. This is the ``detection_scale`` that brings a tote camera's items back
    to the size the child learnt them at."""
    values = (teach_focal_px, teach_distance_m, focal_px, distance_m)
    if not all(np.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"focal lengths and distances must be positive, got {values}")
    return (teach_focal_px / teach_distance_m) / (focal_px / distance_m)


def scale_at_distance(detection_scale: float, reference_distance_m: float, distance_m: float) -> float:
    """The detection scale for items ``distance_m`` from the camera, given ``detection_scale``,
    the one that fits items ``reference_distance_m`` away: an item's image shrinks in
    proportion to its distance (a camera on the arm, or totes at several heights). On the
    rendered tote, whose camera stands 0.6-1.0 m above the floor, each scene's scale from its
    camera's distance gave the 10-minute child +2.3 / +2.4 mIoU over one scale for all (two
    seeds, bench/results/child.md)."""
    for name, value in (("distance", distance_m), ("reference distance", reference_distance_m)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number of metres, got {value:g}")
    return check_detection_scale(detection_scale * distance_m / reference_distance_m)


def check_detection_scale(scale: float) -> float:
    """``scale`` if it is a usable detection scale; else ValueError with the reason."""
    if not np.isfinite(scale) or not 0.25 <= scale <= 4.0:
        raise ValueError(f"detection scale must be within [0.25, 4], got {scale}")
    return float(scale)


def detection_input_size(train_size: tuple[int, int], scale: float, multiple: int = 8) -> tuple[int, int]:
    """The child's input (width, height) for a camera whose items look ``scale`` times smaller
    than the turntable cameras' (see apparent_size_ratio): the training size enlarged by it,
    each side rounded to ``multiple``. Items learnt at one size are missed when they come at
    another: on the rendered tote (items 1.4-2.4x smaller) the 10-minute child's mIoU was 47.2
    at the training size and 54.9 at 1.5x (bench/results/child.md, "Detection scale")."""
    if check_detection_scale(scale) == 1.0:
        return tuple(train_size)
    return tuple(max(multiple, int(round(side * scale / multiple)) * multiple) for side in train_size)


def region_input_size(input_size: tuple[int, int], image_size: tuple[int, int], region_size: tuple[int, int],
                      multiple: int = 8) -> tuple[int, int]:
    """The child's input (width, height) for a region of ``region_size`` pixels cut from an image
    of ``image_size`` that it would see whole at ``input_size``: the same share of it, so that the
    items keep the size they have in the child's input, each side rounded to ``multiple``."""
    return tuple(max(multiple, int(round(side * part / whole / multiple)) * multiple)
                 for side, part, whole in zip(input_size, region_size, image_size))


# Gaussian smoothing of the class probabilities, sigma in the child's input pixels (the
# training scale, whatever the detection scale): a pixel's label takes its neighbours' into
# account, as a CRF would, for 3-4 ms. On the 10-minute children +0.9 mIoU on both test sets
# (0 / 2 / 3 / 4 / 6 px: rendered tote 57.0 / 57.6 / 57.9 / 58.0 / 57.8, novel piles 59.1 /
# 59.7 / 60.0 / 60.0 / 59.3; smoothing the logits instead gave half of that): bench/results/child.md.
SMOOTHING_SIGMA = 3.0


def check_smoothing_sigma(sigma: float) -> float:
    if not np.isfinite(sigma) or not 0.0 <= sigma <= 32.0:
        raise ValueError(f"label smoothing sigma must be within [0, 32] pixels, got {sigma}")
    return float(sigma)


# The class probabilities brought to the image's size along the image's own edges (the fast
# guided filter of He & Sun 2015, in colour): on the logits' grid each class's probability is
# fitted, in every window of EDGE_RADIUS cells around a cell, as a linear function of the
# image's colour there; those coefficients, averaged and brought to the full size, are applied
# to the full-size image. A label edge then follows the colour edge within the window instead
# of the network's stride-4 blur. Chosen on two 10-minute children: radius 2 / 3 / 4 cells
# (eps 1e-2) rendered tote 52.6 / 53.0 / 53.1, novel piles 57.1 / 56.8 / 55.6, against 50.5 /
# 54.2 without; eps 1e-3 at 4 cells 53.3 / 57.2. On the next run's new children 50.5 / 60.8
# against 48.6 / 57.4, for 39 / 26 ms on 2 AVX2 cores (bench/results/child.md, "Where the
# child errs").
EDGE_RADIUS = 4  # logit cells (the head's stride): 16 input pixels at the child's stride 4
EDGE_EPS = 1e-3  # the colour variance (in [0, 1] units) below which a window is taken as flat


def check_edge_radius(radius: int) -> int:
    try:
        whole = isinstance(radius, (int, float, np.integer)) and not isinstance(radius, bool) and radius == int(radius)
    except (ValueError, OverflowError):  # NaN, infinity
        whole = False
    if not whole or not 0 <= radius <= 16:
        raise ValueError(f"the edge radius must be a whole number of logit cells within [0, 16], got {radius!r}")
    return int(radius)


def _by_channel_chunks(function, array: np.ndarray) -> np.ndarray:
    """``function`` (an OpenCV call on an (H, W, K) array; OpenCV's Python binding takes K up to
    128) on an (H, W, K) array of any K, 128 channels at a time (each chunk copied: it takes no
    strided channels either); the channel axis kept even for a single channel."""
    chunks = [function(np.ascontiguousarray(array[..., k:k + 128])) for k in range(0, array.shape[2], 128)]
    chunks = [chunk.reshape(*chunk.shape[:2], -1) for chunk in chunks]
    return chunks[0] if len(chunks) == 1 else np.concatenate(chunks, axis=2)


def _box_mean(array: np.ndarray, radius: int) -> np.ndarray:
    """The mean over a (2r+1)^2 window around each pixel of an (H, W, K) float32 array (the
    window mirrored at the border)."""
    return _by_channel_chunks(lambda chunk: cv2.boxFilter(chunk, -1, (2 * radius + 1, 2 * radius + 1)), array)


def follow_edges(probabilities: np.ndarray, image: np.ndarray, size: tuple[int, int],
                 radius: int = EDGE_RADIUS, eps: float = EDGE_EPS) -> np.ndarray:
    """(h, w, C) float32 class probabilities on the logits' grid + the RGB uint8 image (any
    size) -> (C, H, W) probabilities at ``size`` (H, W) whose label edges follow the image's
    colour edges (see EDGE_RADIUS), each pixel's summing to 1."""
    height, width = size
    h, w, classes = probabilities.shape
    if image.shape[:2] != (height, width):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    full = image.astype(np.float32) * (1 / 255)
    guide = cv2.resize(full, (w, h), interpolation=cv2.INTER_AREA)
    # every window's means, in one box filter: of the colour, of the colour channels' products,
    # of the probabilities and of each probability times each colour channel
    pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    means = _box_mean(np.concatenate([guide, np.stack([guide[..., i] * guide[..., j] for i, j in pairs], axis=2),
                                      probabilities,
                                      (guide[..., :, None] * probabilities[..., None, :]).reshape(h, w, 3 * classes)],
                                     axis=2), radius)
    mean_guide, mean_p = means[..., 0:3], means[..., 9:9 + classes]
    # each window's colour covariance (+ eps), symmetric 3x3, inverted by its cofactors (a
    # batched np.linalg.inv and matmul over the windows took 5x as long)
    a, b, c, d, e, f = (means[..., 3 + n] - mean_guide[..., i] * mean_guide[..., j] + (eps if i == j else 0.0)
                        for n, (i, j) in enumerate(pairs))
    cofactors = ((d * f - e * e, c * e - b * f, b * e - c * d),
                 (c * e - b * f, a * f - c * c, b * c - a * e),
                 (b * e - c * d, b * c - a * e, a * d - b * b))
    inverse_det = 1.0 / (a * cofactors[0][0] + b * cofactors[0][1] + c * cofactors[0][2])
    # the covariance of each probability with each colour channel, (h, w, 3, C)
    cross = means[..., 9 + classes:].reshape(h, w, 3, classes) - mean_guide[..., :, None] * mean_p[..., None, :]
    # slopes (probability per unit of colour channel i, (h, w, C) each) = covariance^-1 cross
    slopes = [(cross[..., 0, :] * (cofactors[i][0] * inverse_det)[..., None]
               + cross[..., 1, :] * (cofactors[i][1] * inverse_det)[..., None]
               + cross[..., 2, :] * (cofactors[i][2] * inverse_det)[..., None]) for i in range(3)]
    offsets = mean_p - sum(slopes[i] * mean_guide[..., i:i + 1] for i in range(3))
    # the coefficients averaged over the windows, brought to the full size channel by channel
    # (OpenCV) and applied there in torch (both cores), all of it class-major, (K, H, W): whole
    # planes at a time, twice as fast as the pixel-major (H, W, K) arrays of one resize call
    coefficients = _box_mean(np.concatenate(slopes + [offsets], axis=2), radius)
    coefficients = np.ascontiguousarray(coefficients.transpose(2, 0, 1))
    full_size = np.empty((4 * classes, height, width), np.float32)
    for k, plane in enumerate(coefficients):
        cv2.resize(plane, (width, height), dst=full_size[k], interpolation=cv2.INTER_LINEAR)
    full_size, colour = torch.from_numpy(full_size), torch.from_numpy(np.ascontiguousarray(full.transpose(2, 0, 1)))
    out = torch.addcmul(full_size[3 * classes:], full_size[:classes], colour[0:1])
    for i in (1, 2):
        out.addcmul_(full_size[i * classes:(i + 1) * classes], colour[i:i + 1])
    # the fit overshoots a little at strong edges: negative probabilities cut to 0, and each
    # pixel's shared out again so that they sum to 1
    out.clamp_(min=0.0)
    out /= out.sum(dim=0, keepdim=True).clamp_(min=1e-6)
    return out.numpy()


def class_probabilities(logits: torch.Tensor, size: Optional[tuple[int, int]] = None,
                        smoothing_sigma: float = SMOOTHING_SIGMA, stride: float = 1.0,
                        edges_of: Optional[np.ndarray] = None, edge_radius: int = EDGE_RADIUS) -> np.ndarray:
    """A network's (N, C, h, w) logits, one per ``stride`` input pixels, for N passes over one
    image (N = 2 with a test-time flip: the mirrored pass already mirrored back) -> (C, H, W)
    float32 probabilities at ``size`` (H, W; None = the logits' own), the passes' softmax
    averaged, smoothed by ``smoothing_sigma`` input pixels. Smoothed where the logits are and
    only then resized: at the child's stride 4 that is 16x fewer pixels to blur, with the same
    labels on 99.5 % of the pixels or more (bench/results/detection_speed.md). ``edges_of``:
    the RGB image the logits are of, whose colour edges the probabilities then follow on their
    way to ``size`` (follow_edges; ``edge_radius`` 0: not)."""
    height, width = logits.shape[2:]
    h, w = size or (height, width)
    softmax = torch.softmax(logits, dim=1)
    softmax = softmax[0] if softmax.shape[0] == 1 else softmax.mean(dim=0)
    following = edges_of is not None and edge_radius > 0
    if not smoothing_sigma and not following:
        if (h, w) != (height, width):
            softmax = F.interpolate(softmax[None], size=(h, w), mode="bilinear", align_corners=False)[0]
        return softmax.numpy()
    # OpenCV blurs (and resizes) the channels of an (H, W, C) array in one call, up to 128 of them
    probabilities = np.ascontiguousarray(softmax.permute(1, 2, 0).numpy())
    if smoothing_sigma:
        probabilities = _by_channel_chunks(
            lambda chunk: cv2.GaussianBlur(chunk, (0, 0), smoothing_sigma / stride), probabilities)
    if following:
        return follow_edges(probabilities, edges_of, (h, w), edge_radius)
    if (h, w) != (height, width):
        probabilities = _by_channel_chunks(
            lambda chunk: cv2.resize(chunk, (w, h), interpolation=cv2.INTER_LINEAR), probabilities)
    return np.ascontiguousarray(probabilities.transpose(2, 0, 1))


@torch.inference_mode()
def network_logits(model: torch.nn.Module, image: np.ndarray, input_size: tuple[int, int],
                   mirrored: bool = False) -> tuple[torch.Tensor, float]:
    """RGB uint8 (H, W, 3) -> (the network's (1, C, h, w) float32 logits for the image resized to
    ``input_size`` (width, height), input pixels per logit): a Segmenter's at its head's stride,
    any other network's as its forward gives them. ``mirrored``: a second pass on the mirrored
    image in the same batch, its logits mirrored back, (2, C, h, w). bf16: a network held in
    bf16 as it is, any other under autocast."""
    width, height = input_size
    resized = np.ascontiguousarray(image) if image.shape[:2] == (height, width) else \
        cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    x = normalise(torch.from_numpy(resized[None]))
    if mirrored:
        x = torch.cat([x, x.flip(3)])
    x = x.contiguous(memory_format=torch.channels_last)
    logits = bf16_forward(model.logits if isinstance(model, Segmenter) else model, model, x).float()
    if mirrored:
        logits = torch.cat([logits[:1], logits[1:].flip(3)])
    return logits, height / logits.shape[2]


class ChildModel:
    """Inference with a child checkpoint (or a live trainer's network)."""

    def __init__(self, model: Segmenter, labels: dict[int, str], input_size: tuple[int, int], version: int = 0,
                 smoothing_sigma: float = SMOOTHING_SIGMA, test_time_flip: bool = False,
                 edge_radius: int = EDGE_RADIUS, train_size: Optional[tuple[int, int]] = None,
                 forgotten: frozenset = frozenset()):
        """``model``: run as it is given (a live trainer's network is evaluated in place);
        ``load`` gives a network of its own, folded, in bf16 where the CPU has it.
        ``test_time_flip``: every image also passes mirrored, in the same batch, and the two
        passes' probabilities are averaged (bench/results/child.md, "Where the child errs, and
        the test-time flip": a little more mIoU for a second pass). ``edge_radius``: the
        probabilities follow the image's colour edges on their way from the network's stride to
        the image (follow_edges; 0: plain bilinear). ``train_size``: what it learnt at (default
        ``input_size``), which ``at_scale`` enlarges. ``forgotten``: class ids whose
        probability is 0 whatever the network says (items forgotten since it was trained)."""
        self.model = model.eval().to(memory_format=torch.channels_last)
        self.forgotten = frozenset(int(c) for c in forgotten) - {0}
        self.labels = {k: v for k, v in labels.items() if k not in self.forgotten}
        self.input_size, self.version = tuple(input_size), version
        self.train_size = tuple(train_size or input_size)
        self.smoothing_sigma = check_smoothing_sigma(smoothing_sigma)
        self.test_time_flip = bool(test_time_flip)
        self.edge_radius = check_edge_radius(edge_radius)

    @classmethod
    def load(cls, path: Path, input_size: Optional[tuple[int, int]] = None,
             detection_scale: float = 1.0, smoothing_sigma: float = SMOOTHING_SIGMA,
             test_time_flip: bool = False, edge_radius: int = EDGE_RADIUS) -> "ChildModel":
        """``input_size``: the network's input (default its training size x ``detection_scale``)."""
        check_detection_scale(detection_scale)  # a bad setting is the caller's error, not the file's
        check_smoothing_sigma(smoothing_sigma)
        check_edge_radius(edge_radius)
        payload = load_checkpoint(path, CHILD_FORMAT)
        try:
            arch = payload["architecture"]
            model = Segmenter(arch["backbone"], int(arch["num_classes"]), int(arch["head_channels"]))
            model.load_state_dict(payload["state_dict"], strict=True)
            # for inference only: batch norm folded into the convolutions, and where the CPU has
            # bf16 the weights held in it (the precision autocast ran them at): up to a tenth
            # less time, the same labels
            model = fold_batchnorm(model.eval())
            if use_bf16():
                model = model.to(torch.bfloat16)
            train_size = tuple(int(v) for v in payload["config"]["train_size"])
            size = tuple(input_size or detection_input_size(train_size, detection_scale))
            labels = {int(k): str(v) for k, v in payload["labels"].items()}
            forgotten = frozenset(int(k) for k in payload.get("forgotten_classes", ()))
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise CheckpointError(f"checkpoint '{path}' does not fit the child network: "
                                  f"{str(error).splitlines()[0]}") from None
        return cls(model, labels, size, int(payload["version"]), smoothing_sigma, test_time_flip, edge_radius,
                   train_size=train_size, forgotten=forgotten)

    def _with(self, input_size: Optional[tuple[int, int]] = None, **changes) -> "ChildModel":
        """The same network and settings but ``changes`` (ChildModel's keyword arguments)."""
        settings = {"smoothing_sigma": self.smoothing_sigma, "test_time_flip": self.test_time_flip,
                    "edge_radius": self.edge_radius, "train_size": self.train_size, "forgotten": self.forgotten,
                    **changes}
        labels = settings.pop("labels", self.labels)
        return ChildModel(self.model, labels, input_size or self.input_size, self.version, **settings)

    def with_item_table(self, labels: dict[int, str], forgotten) -> "ChildModel":
        """The same network and settings as the cell's item table has its classes now: renamed
        ones under their new labels, forgotten ones out (``without_classes``)."""
        renamed = {c: labels.get(c, label) for c, label in self.labels.items()}
        return self._with(labels=renamed, forgotten=self.forgotten | {int(c) for c in forgotten})

    def without_classes(self, class_ids) -> "ChildModel":
        """The same network and settings, these classes forgotten: out of the labels, and their
        probability 0 (another class, or the background, takes their pixels)."""
        return self._with(forgotten=self.forgotten | {int(c) for c in class_ids})

    def at_scale(self, detection_scale: float) -> "ChildModel":
        """The same network and settings, its input the training size enlarged by ``detection_scale``."""
        return self._with(input_size=detection_input_size(self.train_size, detection_scale))

    def at_input_size(self, size: tuple[int, int]) -> "ChildModel":
        """The same network and settings, at the input (width, height) ``size``."""
        return self._with(input_size=tuple(int(v) for v in size))

    def with_test_time_flip(self) -> "ChildModel":
        """The same network and settings, with the test-time flip on."""
        return self._with(test_time_flip=True)

    def with_edge_radius(self, radius: int) -> "ChildModel":
        """The same network and settings, its probabilities following the image's edges over
        ``radius`` cells (0: not)."""
        return self._with(edge_radius=radius)

    def with_settings(self, detection_scale: float, smoothing_sigma: float, test_time_flip: bool,
                      edge_radius: int) -> "ChildModel":
        """The same network with these detection settings (``load``'s): itself where they are
        its own already."""
        size = detection_input_size(self.train_size, check_detection_scale(detection_scale))
        wanted = (size, check_smoothing_sigma(smoothing_sigma), bool(test_time_flip), check_edge_radius(edge_radius))
        if wanted == (self.input_size, self.smoothing_sigma, self.test_time_flip, self.edge_radius):
            return self
        return self._with(input_size=size, smoothing_sigma=wanted[1], test_time_flip=wanted[2],
                          edge_radius=wanted[3])

    def probabilities(self, image: np.ndarray, at_input_size: bool = False) -> np.ndarray:
        """RGB uint8 (H, W, 3) -> (C, H, W) float32 class probabilities at the image's size, or
        at the network's input size with ``at_input_size`` (4x cheaper at 640x480: what the
        instance detector works on); smoothed by ``smoothing_sigma`` input pixels, following
        the image's edges over ``edge_radius`` cells."""
        width, height = self.input_size
        if at_input_size and image.shape[:2] != (height, width):  # resized once, for the network and the edges
            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
        logits, stride = network_logits(self.model, image, self.input_size, mirrored=self.test_time_flip)
        silenced = [c for c in self.forgotten if c < logits.shape[1]]
        if silenced:  # a softmax share of exactly 0 (the background's row always stays)
            logits = logits.index_fill(1, torch.as_tensor(silenced), float("-inf"))
        return class_probabilities(logits, (height, width) if at_input_size else image.shape[:2],
                                   self.smoothing_sigma, stride, edges_of=image, edge_radius=self.edge_radius)

    def probabilities_at_input_size(self, image: np.ndarray) -> np.ndarray:
        return self.probabilities(image, at_input_size=True)


Detector = TypeVar("Detector")


class ScaledDetectors(Generic[Detector]):
    """One child's detectors, one per child input size, all on the same network: the one at the
    child's own input size built at once and always kept, another built when a scale first asks
    for its size (a request's camera distance, the benchmark's per-scene scales), the ``keep``
    most recently used of those kept (None: all). Safe to call from several threads."""

    def __init__(self, child: ChildModel, build_detector: Callable[[ChildModel], Detector],
                 keep: Optional[int] = 8):
        if keep is not None and keep < 1:
            raise ValueError(f"keep must be at least 1 (or None for all), got {keep}")
        self.child, self.keep = child, keep
        self._build = build_detector
        self.detector = build_detector(child)
        self._scaled: OrderedDict[tuple[int, int], tuple[ChildModel, Detector]] = OrderedDict()
        self._lock = threading.Lock()

    def at(self, detection_scale: float) -> tuple[ChildModel, Detector, tuple[int, int]]:
        """The child whose input is the training size x ``detection_scale``, its detector, and that size."""
        return self.at_size(detection_input_size(self.child.train_size, detection_scale))

    def at_size(self, size: tuple[int, int]) -> tuple[ChildModel, Detector, tuple[int, int]]:
        """The child whose input is (width, height) ``size`` (a scale's, or a region's of the
        image: see region_input_size), its detector, and that size."""
        size = tuple(int(v) for v in size)
        if size == self.child.input_size:
            return self.child, self.detector, size
        with self._lock:  # a scaled child only where a detector is built: not on every request
            entry = self._scaled.pop(size, None)
            if entry is None:
                scaled = self.child.at_input_size(size)
                entry = (scaled, self._build(scaled))
            self._scaled[size] = entry
            while self.keep is not None and len(self._scaled) > self.keep:
                self._scaled.popitem(last=False)
        return entry[0], entry[1], size

    @property
    def sizes(self) -> list[tuple[int, int]]:
        """The other sizes kept, least recently used first."""
        with self._lock:
            return list(self._scaled)
