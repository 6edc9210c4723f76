"""Networks: ResNet backbones (no torchvision), the paper's segmentation head, the tutor.

The head follows Kumar & Behera: Feature Smoothing Blocks (1x1 conv, BN, ReLU) on the
conv2_x..conv5_x features, Feature Interpolator Blocks (bilinear upsampling to the conv2_x
resolution, no deconvolution) and a Context Extraction Block (concatenation), then a last
smoothing block. The tutor puts two class-agnostic heads on it: a foreground mask and a
CenterNet-style box head (centre heatmap, size, offset) that finds every instance.
"""
from __future__ import annotations

import os
from functools import lru_cache
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 3, stride, dilation, dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, dilation, dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or cin != planes:
            self.downsample = nn.Sequential(nn.Conv2d(cin, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        return F.relu(self.bn2(self.conv2(out)) + identity, inplace=True)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        out = planes * 4
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, dilation, dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.downsample = None
        if stride != 1 or cin != out:
            self.downsample = nn.Sequential(nn.Conv2d(cin, out, 1, stride, bias=False), nn.BatchNorm2d(out))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = F.relu(self.bn2(self.conv2(out)), inplace=True)
        return F.relu(self.bn3(self.conv3(out)) + identity, inplace=True)


BACKBONES = {
    # name: (block, blocks per stage, base width)
    "resnet18": (BasicBlock, (2, 2, 2, 2), 64),
    "resnet18_half": (BasicBlock, (2, 2, 2, 2), 32),
    "resnet34": (BasicBlock, (3, 4, 6, 3), 64),
    "resnet50": (Bottleneck, (3, 4, 6, 3), 64),
}


class ResNet(nn.Module):
    """Returns the conv2_x .. conv5_x feature maps (strides 4, 8, 16, 32; with ``dilated``,
    conv4_x and conv5_x keep stride 8 and dilate instead, as PSPNet's backbone does)."""

    def __init__(self, name: str = "resnet18_half", dilated: bool = False):
        super().__init__()
        if name not in BACKBONES:
            raise ValueError(f"unknown backbone '{name}'; choose one of {', '.join(BACKBONES)}")
        block, layers, width = BACKBONES[name]
        self.name = name
        self.stem = nn.Sequential(nn.Conv2d(3, width, 7, 2, 3, bias=False), nn.BatchNorm2d(width),
                                  nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        stages, cin = [], width
        for index, count in enumerate(layers):
            planes = width * 2 ** index
            dilation = 2 ** (index - 1) if dilated and index >= 2 else 1
            blocks = []
            for b in range(count):
                stride = 2 if (b == 0 and index > 0 and dilation == 1) else 1
                blocks.append(block(cin, planes, stride=stride, dilation=dilation))
                cin = planes * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.ModuleList(stages)
        self.out_channels = [width * 2 ** i * block.expansion for i in range(4)]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x):
        x = self.stem(x)
        features = []
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        return features


@lru_cache(maxsize=64)
def _bilinear_weights(n_in: int, n_out: int) -> torch.Tensor:
    """(n_out, n_in) float32: row i holds the two taps F.interpolate(mode="bilinear",
    align_corners=False) gives output i (half-pixel centres, clamped at the edges)."""
    source = ((torch.arange(n_out, dtype=torch.float64) + 0.5) * (n_in / n_out) - 0.5).clamp(min=0)
    low = source.floor().long().clamp(max=n_in - 1)
    high = torch.where(low < n_in - 1, low + 1, low)
    weight_high = source - low
    weights = torch.zeros(n_out, n_in, dtype=torch.float64)
    rows = torch.arange(n_out)
    weights[rows, low] += 1 - weight_high
    weights[rows, high] += weight_high
    return weights.float()


def upsample_bilinear(x: torch.Tensor, size) -> torch.Tensor:
    """F.interpolate(x, size, mode="bilinear", align_corners=False); where it will be back-
    propagated, as two matrix products, rows then columns: the same numbers, and on this CPU
    forward + backward took a third of the time or less (F.interpolate's backward scatters). With
    no backward to come F.interpolate itself, which is the faster forward (no layout copies)."""
    height, width = int(size[0]), int(size[1])
    if not (torch.is_grad_enabled() and x.requires_grad):
        return F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)
    rows = _bilinear_weights(x.shape[-2], height).to(x.dtype)
    columns = _bilinear_weights(x.shape[-1], width).to(x.dtype)
    if x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous():
        # channels_last, as the child runs: worked on as (N, H, W, C), which is its memory, so
        # that no layout copy is made (those cost more than the upsampling)
        n, c, h, _ = x.shape
        along_width = (columns @ x.permute(0, 2, 3, 1)).reshape(n, h, width * c)
        return (rows @ along_width).view(n, height, width, c).permute(0, 3, 1, 2)
    return rows @ (x @ columns.T)


def smoothing_block(cin: int, cout: int) -> nn.Sequential:
    """Feature Smoothing Block: 1x1 convolution, batch norm, ReLU."""
    return nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class PaperHead(nn.Module):
    """FSB on each backbone stage -> FIB (bilinear upsampling to stride 4) -> CEB (concat) -> FSB."""

    def __init__(self, in_channels: list[int], channels: int = 64):
        super().__init__()
        self.smooth = nn.ModuleList(smoothing_block(c, channels) for c in in_channels)
        self.merge = smoothing_block(channels * len(in_channels), channels)
        self.out_channels = channels

    def forward(self, features):
        size = features[0].shape[-2:]
        interpolated = [block(f) if i == 0 else upsample_bilinear(block(f), size)
                        for i, (block, f) in enumerate(zip(self.smooth, features))]
        return self.merge(torch.cat(interpolated, dim=1))


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """Each batch norm that follows a convolution folded into it (in place; returns ``model``):
    the same function in eval mode, one pass over the activations fewer, for inference only (a
    folded network has no batch statistics left to train)."""
    for module in list(model.modules()):  # a list: the loop replaces modules as it goes
        if isinstance(module, nn.Sequential):
            layers = list(module)
            for k in range(len(layers) - 1):
                if isinstance(layers[k], nn.Conv2d) and isinstance(layers[k + 1], nn.BatchNorm2d):
                    module[k] = fuse_conv_bn_eval(layers[k].eval(), layers[k + 1].eval())
                    module[k + 1] = nn.Identity()
        elif isinstance(module, (BasicBlock, Bottleneck)):
            for k in (1, 2, 3):
                conv, norm = getattr(module, f"conv{k}", None), getattr(module, f"bn{k}", None)
                if isinstance(conv, nn.Conv2d) and isinstance(norm, nn.BatchNorm2d):
                    setattr(module, f"conv{k}", fuse_conv_bn_eval(conv.eval(), norm.eval()))
                    setattr(module, f"bn{k}", nn.Identity())
    return model


BF16_ENV = "QUICKSEG_BF16"  # "1" / "0" force bf16 on or off for every network of the process


def cpuinfo_field(name: str) -> str:
    """The first ``name : value`` of /proc/cpuinfo ("" where there is none)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as info:
            for line in info:
                if line.split(":", 1)[0].strip() == name:
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def cpu_flags() -> set[str]:
    return set(cpuinfo_field("flags").split())


def cpu_model_name() -> str:
    """The CPU's model name, for benchmark reports."""
    return cpuinfo_field("model name") or "unknown CPU"


@lru_cache(maxsize=None)
def cpu_has_bf16() -> bool:
    """Whether this CPU computes bf16 in hardware (AVX512-BF16 or AMX). Without it, oneDNN
    emulates bf16 and a network runs about 10x slower than in fp32 (an AVX2 AMD EPYC here: the
    child's training step 0.2 against 3.1 images/s, bench/results/precision.md)."""
    probe = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    if all(callable(f) for f in probe):
        try:
            return any(bool(f()) for f in probe)
        except RuntimeError:
            pass
    return bool(cpu_flags() & {"avx512_bf16", "amx_bf16"})


def use_bf16() -> bool:
    """bf16 where the CPU has it, fp32 elsewhere; ``QUICKSEG_BF16`` = 1 or 0 overrides."""
    forced = os.environ.get(BF16_ENV, "").strip().lower()
    if forced in ("1", "true", "yes", "on"):
        return True
    if forced in ("0", "false", "no", "off"):
        return False
    if forced not in ("", "auto"):
        raise ValueError(f"{BF16_ENV} must be 1, 0 or auto, got {forced!r}")
    return cpu_has_bf16()


def weight_precision(network: nn.Module) -> str:
    """'bf16' or 'fp32': what a network's weights are held in (for the nodes' logs)."""
    weight = next(network.parameters(), None)
    return "bf16" if weight is not None and weight.dtype == torch.bfloat16 else "fp32"


def bf16_forward(forward, network: nn.Module, x: torch.Tensor, autocast: Optional[bool] = None):
    """``forward(x)`` for inference: a network whose weights are held in bf16 (folded at load)
    gets its input cast to it; any other runs under bf16 autocast if ``autocast`` (None: where
    the CPU has bf16, ``use_bf16``), else in fp32."""
    if weight_precision(network) == "bf16":
        return forward(x.to(torch.bfloat16))
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16() if autocast is None else autocast):
        return forward(x)


IMAGE_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGE_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def normalise(images_uint8: torch.Tensor) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H, W) float, normalised."""
    x = images_uint8.permute(0, 3, 1, 2).float().div_(255.0)
    return (x - IMAGE_MEAN) / IMAGE_STD


class Tutor(nn.Module):
    """Class-agnostic mask and multi-instance box network on one shared backbone."""

    STRIDE = 4

    def __init__(self, backbone: str = "resnet18_half", head_channels: int = 64):
        super().__init__()
        self.backbone = ResNet(backbone)
        self.head = PaperHead(self.backbone.out_channels, head_channels)
        c = head_channels
        self.mask_out = nn.Conv2d(c, 1, 1)
        self.box_trunk = nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c),
                                       nn.ReLU(inplace=True))
        self.heatmap_out = nn.Conv2d(c, 1, 1)
        self.size_out = nn.Conv2d(c, 2, 1)  # log(width), log(height) in stride-4 cells
        self.offset_out = nn.Conv2d(c, 2, 1)  # sub-cell centre offset
        nn.init.constant_(self.heatmap_out.bias, -2.19)  # prior 0.1: stable focal-loss start

    def forward(self, x):
        shared = self.head(self.backbone(x))
        boxes = self.box_trunk(shared)
        return {"mask": self.mask_out(shared), "heatmap": self.heatmap_out(boxes),
                "size": self.size_out(boxes), "offset": self.offset_out(boxes)}


def decode_boxes(heatmap_logits: torch.Tensor, size: torch.Tensor, offset: torch.Tensor, stride: int,
                 threshold: float = 0.3, max_boxes: int = 50):
    """Peaks of each image's centre heatmap -> list of (boxes (K, 4) x, y, w, h, scores (K,))."""
    heat = torch.sigmoid(heatmap_logits.float())
    peaks = heat == F.max_pool2d(heat, 3, 1, 1)
    results = []
    for n in range(heat.shape[0]):
        scores = (heat[n, 0] * peaks[n, 0]).flatten()
        k = min(max_boxes, scores.numel())
        top, index = scores.topk(k)
        keep = top >= threshold
        top, index = top[keep], index[keep]
        width = heat.shape[-1]
        cy, cx = (index // width).float(), (index % width).float()
        ox, oy = offset[n, 0].flatten()[index].float(), offset[n, 1].flatten()[index].float()
        w = size[n, 0].flatten()[index].float().clamp(-4, 6).exp() * stride
        h = size[n, 1].flatten()[index].float().clamp(-4, 6).exp() * stride
        centre_x, centre_y = (cx + ox + 0.5) * stride, (cy + oy + 0.5) * stride
        boxes = torch.stack([centre_x - w / 2, centre_y - h / 2, w, h], dim=1)
        results.append((boxes, top))
    return results


class Segmenter(nn.Module):
    """The child: backbone + the paper's head + a per-pixel classifier over background + items.

    ``num_classes`` counts background (index 0): index k is the item of class id k."""

    def __init__(self, backbone: str = "resnet18", num_classes: int = 1, head_channels: int = 128):
        super().__init__()
        self.backbone = ResNet(backbone)
        self.head = PaperHead(self.backbone.out_channels, head_channels)
        self.classifier = nn.Conv2d(head_channels, num_classes, 1)

    @property
    def num_classes(self) -> int:
        return self.classifier.out_channels

    def logits(self, x):
        """The classifier's logits at the head's stride (4): what inference works on, as the
        probabilities are smoothed and brought to any size more cheaply there."""
        return self.classifier(self.head(self.backbone(x)))

    def forward(self, x, stride: int = 1):
        """Logits at 1/``stride`` of the input's size: 1 = the input's (the paper's), 4 = the
        head's own grid, where nothing is upsampled."""
        logits = self.logits(x)
        size = (x.shape[-2] // stride, x.shape[-1] // stride)
        return logits if tuple(logits.shape[-2:]) == size else upsample_bilinear(logits, size)

    def freeze_backbone_batchnorm(self, frozen_stages: int = 0) -> None:
        """As the paper: the backbone's BN statistics and affine parameters stay as pretrained
        (small CPU batches would ruin them); the head's BN learns. ``frozen_stages`` also freezes
        the stem and that many early stages entirely (cheaper steps, fewer weights to move)."""
        for module in self.backbone.modules():
            if isinstance(module, nn.BatchNorm2d):
                module.eval()
                for p in module.parameters():
                    p.requires_grad_(False)
        frozen = [self.backbone.stem] + list(self.backbone.stages[:frozen_stages]) if frozen_stages else []
        for module in frozen:
            for p in module.parameters():
                p.requires_grad_(False)
        self._frozen_stages = frozen_stages

    def train(self, mode: bool = True):
        super().train(mode)
        if mode and hasattr(self, "_frozen_stages"):  # keep the backbone's BN in eval mode while training
            for module in self.backbone.modules():
                if isinstance(module, nn.BatchNorm2d):
                    module.eval()
        return self

    @torch.no_grad()
    def grow_classes(self, num_classes: int, optimizer: torch.optim.Optimizer | None = None,
                     silenced=()) -> None:
        """Widen the classifier in place: old rows and their optimiser state are kept, new rows
        start near zero (so the new class starts learning at once without disturbing the others),
        their bias the mean of the old items' biases but the ``silenced`` rows' (forgotten items)."""
        old = self.classifier
        if num_classes <= old.out_channels:
            return
        new = nn.Conv2d(old.in_channels, num_classes, 1).to(old.weight.device)
        new.weight.normal_(0.0, 0.01)
        items = [k for k in range(1, old.out_channels) if k not in set(silenced)]
        new.bias.fill_(float(old.bias[items].mean()) if items else 0.0)
        new.weight[:old.out_channels] = old.weight
        new.bias[:old.out_channels] = old.bias
        if optimizer is not None:
            for old_param, new_param in ((old.weight, new.weight), (old.bias, new.bias)):
                state = optimizer.state.pop(old_param, None)
                if state:
                    grown = {}
                    for key, value in state.items():
                        if torch.is_tensor(value) and value.shape == old_param.shape:
                            buffer = torch.zeros_like(new_param)
                            buffer[:old.out_channels] = value
                            grown[key] = buffer
                        else:
                            grown[key] = value
                    optimizer.state[new_param] = grown
                for group in optimizer.param_groups:
                    group["params"] = [new_param if p is old_param else p for p in group["params"]]
        self.classifier = new


class PSPNet(nn.Module):
    """The paper's baseline: dilated ResNet (output stride 8) + pyramid pooling (1, 2, 3, 6)."""

    def __init__(self, backbone: str = "resnet50", num_classes: int = 1, bins=(1, 2, 3, 6)):
        super().__init__()
        self.backbone = ResNet(backbone, dilated=True)
        channels = self.backbone.out_channels[-1]
        reduced = channels // len(bins)
        self.pyramid = nn.ModuleList(nn.Sequential(nn.AdaptiveAvgPool2d(b), smoothing_block(channels, reduced))
                                     for b in bins)
        self.bottleneck = nn.Sequential(nn.Conv2d(channels + reduced * len(bins), 512, 3, padding=1, bias=False),
                                        nn.BatchNorm2d(512), nn.ReLU(inplace=True), nn.Dropout2d(0.1))
        self.classifier = nn.Conv2d(512, num_classes, 1)

    @property
    def num_classes(self) -> int:
        return self.classifier.out_channels

    def forward(self, x):
        top = self.backbone(x)[-1]
        size = top.shape[-2:]
        pooled = [F.interpolate(level(top), size=size, mode="bilinear", align_corners=False) for level in self.pyramid]
        logits = self.classifier(self.bottleneck(torch.cat([top, *pooled], dim=1)))
        return F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)
