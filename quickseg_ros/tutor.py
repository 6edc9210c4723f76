"""The tutor at run time: load a checkpoint safely, predict masks and boxes for images.

Checkpoints are plain dicts of tensors and primitives, loaded with
``torch.load(weights_only=True)``, so a file carrying code is refused, never executed.
"""
from __future__ import annotations

import datetime
import io
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .fusion import best_tutor_box, mask_box
from .networks import Tutor, bf16_forward, decode_boxes, fold_batchnorm, normalise, use_bf16
from .tutor_data import crop_region, zoom_region

CHECKPOINT_FORMAT = "quickseg-tutor"
SHIPPED_TUTOR = Path(__file__).resolve().parent / "data" / "tutor.pt"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message says why."""


def save_checkpoint_atomically(payload: dict, path: Path) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buffer.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def half_precision(state_dict: dict, drop_prefix: str | None = None) -> dict:
    """Weights for shipping: floating tensors in fp16 (half the size), ``drop_prefix`` keys left out.
    A tensor with a value beyond fp16's range (a batch norm's running variance can reach 1e5)
    stays fp32: in fp16 it would become inf, and every output through it NaN."""
    limit = torch.finfo(torch.float16).max

    def shipped(value: torch.Tensor) -> torch.Tensor:
        value = value.detach()
        if not value.is_floating_point():
            return value
        return value.float() if bool((value.abs() > limit).any()) else value.half()
    return {k: shipped(v) for k, v in state_dict.items() if drop_prefix is None or not k.startswith(drop_prefix)}


def training_metadata(training_data: dict, history, **counts) -> dict:
    """A shipped checkpoint's provenance: its data, counts, every 10th (seconds, loss), when."""
    return {"training_data": training_data, **counts,
            "loss_history": [[float(t), float(v)] for t, v in history[::10]],  # enough to redraw the curve
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def load_checkpoint(path: Path, expected_format: str | tuple[str, ...]) -> dict:
    """A checkpoint's payload, loaded with weights_only; ``expected_format``: one or several."""
    path = Path(path)
    formats = (expected_format,) if isinstance(expected_format, str) else tuple(expected_format)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint '{path}' does not exist") from None
    except Exception as error:  # truncated zip, pickle with code (refused by weights_only), ...
        raise CheckpointError(f"checkpoint '{path}' cannot be loaded safely: {type(error).__name__}: "
                              f"{str(error).splitlines()[0] if str(error) else ''}") from None
    if not isinstance(payload, dict) or payload.get("format") not in formats:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"checkpoint '{path}' is not a {' or '.join(formats)} checkpoint (format: {found!r})")
    return payload


@dataclass
class TutorPrediction:
    mask_probability: np.ndarray  # float32 (H, W) at the input image size
    boxes: np.ndarray  # (K, 4) x, y, w, h in input pixels, by descending score
    scores: np.ndarray  # (K,)


class TutorModel:
    def __init__(self, network: Tutor, input_size: tuple[int, int], metadata: dict):
        self.network = network.eval()
        self.input_size = tuple(input_size)  # width, height the network runs at
        self.metadata = metadata
        self.use_bf16 = use_bf16()  # where the CPU computes bf16; emulated it is 10x slower than fp32
        self.network = self.network.to(memory_format=torch.channels_last)

    @classmethod
    def load(cls, path: Path = SHIPPED_TUTOR) -> "TutorModel":
        payload = load_checkpoint(path, CHECKPOINT_FORMAT)
        try:
            arch = payload["architecture"]
            network = Tutor(arch["backbone"], int(arch["head_channels"]))
            state = {k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
            network.load_state_dict(state, strict=True)
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise CheckpointError(f"checkpoint '{path}' does not fit the tutor network: "
                                  f"{str(error).splitlines()[0]}") from None
        # for inference only: batch norm folded into the convolutions, and where the CPU has
        # bf16, weights held in it (the precision autocast ran them at) instead of cast per call
        network = fold_batchnorm(network.eval())
        model = cls(network, tuple(payload["input_size"]), payload.get("metadata", {}))
        if model.use_bf16:
            model.network = model.network.to(torch.bfloat16)
        return model

    def _forward(self, batch: np.ndarray) -> dict:
        """(N, H, W, 3) uint8, H and W multiples of 32 -> the network's raw outputs (bf16 where it can)."""
        x = normalise(torch.from_numpy(batch)).contiguous(memory_format=torch.channels_last)
        return bf16_forward(self.network, self.network, x, autocast=self.use_bf16)

    @torch.inference_mode()
    def _run(self, batch: np.ndarray, box_threshold: float):
        """(N, H, W, 3) uint8 at the input size -> mask probabilities (N, H, W), decoded boxes."""
        H, W = batch.shape[1:3]
        out = self._forward(batch)
        mask_prob = torch.sigmoid(F.interpolate(out["mask"].float(), size=(H, W), mode="bilinear",
                                                align_corners=False))[:, 0].numpy()
        return mask_prob, decode_boxes(out["heatmap"], out["size"], out["offset"], Tutor.STRIDE, box_threshold)

    def predict(self, images: Sequence[np.ndarray], box_threshold: float = 0.3) -> list[TutorPrediction]:
        """One batched pass over whole images (any sizes): coarse masks and every instance's box,
        at each image's own size, the image resized to the network's input size first."""
        if not images:
            return []
        W, H = self.input_size
        batch = np.stack([cv2.resize(im, (W, H), interpolation=cv2.INTER_AREA) for im in images])
        mask_prob, decoded = self._run(batch, box_threshold)
        predictions = []
        for image, prob, (boxes, scores) in zip(images, mask_prob, decoded):
            h, w = image.shape[:2]
            sx, sy = w / W, h / H
            boxes = boxes.numpy() * np.array([sx, sy, sx, sy], np.float32)
            predictions.append(TutorPrediction(cv2.resize(prob, (w, h), interpolation=cv2.INTER_LINEAR),
                                               boxes, scores.numpy()))
        return predictions

    @torch.inference_mode()
    def find_boxes(self, images: Sequence[np.ndarray],
                   box_threshold: float = 0.3) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every instance's box in each image, run at the image's own size (padded with black to
        a multiple of 32), so items keep their pixel scale: what the instance detector's mosaic
        of masked regions needs. Images of one size share one batched pass."""
        padded = [cv2.copyMakeBorder(im, 0, -im.shape[0] % 32, 0, -im.shape[1] % 32, cv2.BORDER_CONSTANT, value=0)
                  for im in images]
        results: list = [None] * len(images)
        for shape in dict.fromkeys(p.shape for p in padded):
            members = [k for k, p in enumerate(padded) if p.shape == shape]
            out = self._forward(np.stack([padded[k] for k in members]))
            decoded = decode_boxes(out["heatmap"], out["size"], out["offset"], Tutor.STRIDE, box_threshold)
            for k, (boxes, scores) in zip(members, decoded):
                results[k] = (boxes.numpy(), scores.numpy())
        return results

    def annotate(self, images: Sequence[np.ndarray], zoom: float = 1.6,
                 box_threshold: float = 0.3) -> list[TutorPrediction]:
        """Single-item images -> a precise mask and box each: a first pass finds the item, a
        second pass on a crop zoomed around the best box segments it at higher resolution.
        Both passes are batched over all images (for example the five cameras' frames)."""
        coarse = self.predict(images, box_threshold)
        W, H = self.input_size
        regions, crops = [], []
        for image, prediction in zip(images, coarse):
            h, w = image.shape[:2]
            if len(prediction.boxes):
                # the box around the item's parts where the box head sees it as several (a long
                # toilet brush: its head alone); zoomed on one part, the fine pass saw only that
                # part, and the gate threw the image out (bench/HISTORY.md, 2026-12-17, sixth)
                box, _ = best_tutor_box(prediction.boxes, prediction.scores, prediction.mask_probability > 0.5)
            else:  # no box: zoom on the coarse mask, or on the whole frame
                box = mask_box(prediction.mask_probability > 0.5) or (0, 0, w, h)
            region = zoom_region(box, zoom, W / H)
            regions.append(region)
            crops.append(crop_region(image, region, W, H))
        fine_prob, fine_boxes = self._run(np.stack(crops), box_threshold)
        results = []
        for image, prediction, region, prob, (boxes, scores) in zip(images, coarse, regions, fine_prob, fine_boxes):
            h, w = image.shape[:2]
            x, y, rw, rh = region
            # Back from the crop to the image: the crop's probabilities replace the coarse ones
            # inside the region.
            to_image = np.array([[rw / W, 0, x], [0, rh / H, y]], np.float64)
            mask = prediction.mask_probability.copy()
            inside = cv2.warpAffine(np.ones((H, W), np.float32), to_image, (w, h), flags=cv2.INTER_NEAREST)
            warped = cv2.warpAffine(prob, to_image, (w, h), flags=cv2.INTER_LINEAR)
            mask[inside > 0] = warped[inside > 0]
            boxes = boxes.numpy()
            if len(boxes):
                boxes = boxes * np.array([rw / W, rh / H, rw / W, rh / H], np.float32) + \
                    np.array([x, y, 0, 0], np.float32)
                results.append(TutorPrediction(mask, boxes, scores.numpy()))
            else:
                results.append(TutorPrediction(mask, prediction.boxes, prediction.scores))
        return results
