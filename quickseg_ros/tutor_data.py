"""Training and test data for the class-agnostic tutor: item cut-outs composited on
platform, tote and surface backgrounds with the paper's augmentations. Plain Python.

Sources (only `known` items may train a shipped tutor):
  * rendered turntable views with exact masks (the modality the cell sees);
  * ARC 2017 product photos on black, cut out by thresholding;
  * empty-platform backgrounds made by inpainting the item out of rendered views.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from .fusion import mask_box


@dataclass
class Cutout:
    image: np.ndarray  # RGB crop around the item
    mask: np.ndarray  # uint8 0/1, same size


@dataclass
class View:
    image: np.ndarray  # RGB full frame
    mask: np.ndarray  # uint8 0/1
    label: str
    camera: str


def read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read image '{path}'")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def crop_to_mask(image: np.ndarray, mask: np.ndarray, margin: int = 2) -> Optional[Cutout]:
    box = mask_box(mask)
    if box is None:
        return None
    x, y, w, h = box
    x0, y0 = max(0, x - margin), max(0, y - margin)
    x1, y1 = min(image.shape[1], x + w + margin), min(image.shape[0], y + h + margin)
    return Cutout(image[y0:y1, x0:x1].copy(), mask[y0:y1, x0:x1].copy())


def largest_filled_component(binary: np.ndarray, close: int = 7) -> np.ndarray:
    """The largest blob of a binary image after a morphological closing, holes filled (bool)."""
    binary = binary.astype(np.uint8)
    if close:
        binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, np.ones((close, close), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(binary)
    if count < 2:
        return np.zeros(binary.shape, bool)
    largest = (labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)
    contours, _ = cv2.findContours(largest, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    filled = np.zeros_like(largest)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    return filled > 0


def photo_cutout(path: Path, threshold: int = 28) -> Optional[Cutout]:
    """Item photo on a black background -> cut-out: threshold, close, keep the largest blob, fill holes."""
    image = read_rgb(path)
    mask = largest_filled_component(image.max(axis=2) > threshold)
    return crop_to_mask(image, mask.astype(np.uint8)) if mask.any() else None


def load_split(data_root: Path) -> dict[str, list[str]]:
    return json.loads((data_root / "arc2017" / "split.json").read_text())


def load_views(data_root: Path, items: Sequence[str]) -> list[View]:
    views = []
    teach = data_root / "rendered_dev" / "teach"
    for item in items:
        if not (teach / item).is_dir():
            continue
        for cam_dir in sorted(teach.glob(f"{item}/cam*")):
            for path in sorted(cam_dir.glob("[0-9][0-9].jpg")):
                mask = cv2.imread(str(path.with_name(f"{path.stem}_mask.png")), cv2.IMREAD_GRAYSCALE)
                views.append(View(read_rgb(path), (mask > 127).astype(np.uint8), item, cam_dir.name))
    return views


def load_photo_cutouts(data_root: Path, items: Sequence[str]) -> list[Cutout]:
    """The cut-out of each item's photo, in the order of ``items``; an item whose photo is
    missing or cannot be cut out is an error (a skipped one would shift every label after it)."""
    cutouts = []
    for item in items:
        path = data_root / "arc2017" / "items" / item / "top.jpg"
        cutout = photo_cutout(path) if path.is_file() else None
        if cutout is None:
            raise ValueError(f"item '{item}': no photo to cut out at '{path}'")
        cutouts.append(cutout)
    return cutouts


def item_longest_dimension_m(data_root: Path, item: str, default: float = 0.15) -> float:
    """The item's longest dimension in metres from its info.json (``default`` where it has none)."""
    info = data_root / "arc2017" / "items" / item / "info.json"
    try:
        dims = json.loads(info.read_text()).get("dimensions") or []
        return float(max(dims)) if dims else default
    except (OSError, ValueError, TypeError):
        return default


def platform_centre(view: View) -> tuple[int, int]:
    """Where items stand in a view: the centre of its item's mask."""
    ys, xs = np.nonzero(view.mask)
    return int(xs.mean()), int(ys.mean())


def empty_platforms(views: Sequence[View]) -> list[np.ndarray]:
    """Rendered views with the item inpainted away: the platform as the cameras see it empty."""
    platforms = []
    for view in views:
        # Generous: the item's edge and shadow must go too, or their colours smear into the fill.
        hole = cv2.dilate(view.mask, np.ones((25, 25), np.uint8))
        platforms.append(cv2.inpaint(view.image, hole, 7, cv2.INPAINT_TELEA))
    return platforms


def load_backgrounds(data_root: Path) -> list[np.ndarray]:
    return [read_rgb(p) for p in sorted((data_root / "arc2017" / "backgrounds").glob("*.jpg"))]


@dataclass(frozen=True)
class Augmentations:
    """The paper's augmentations (Table III rows switch them on one after the other)."""
    colour: bool = True  # hue, saturation, brightness, contrast, each with probability 0.5
    scale: bool = True
    mirror: bool = True
    blur: bool = True
    rotate: bool = True  # within +-10 degrees

    @staticmethod
    def ablation_rows() -> list[tuple[str, "Augmentations"]]:
        names = ["none", "+colour", "+scale", "+mirror", "+blur", "+rotate"]
        flags = ["colour", "scale", "mirror", "blur", "rotate"]
        rows = []
        for i, name in enumerate(names):
            rows.append((name, Augmentations(**{f: j < i for j, f in enumerate(flags)})))
        return rows


def colour_jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.float32)
    if rng.random() < 0.5:
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-8, 8)) % 180
    if rng.random() < 0.5:
        hsv[..., 1] *= rng.uniform(0.7, 1.3)
    if rng.random() < 0.5:
        hsv[..., 2] *= rng.uniform(0.7, 1.3)
    out = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    if rng.random() < 0.5:
        mean = out.mean()
        out = (out - mean) * rng.uniform(0.7, 1.3) + mean
    return np.clip(out, 0, 255).astype(np.uint8)


def geometric(image: np.ndarray, masks: list[np.ndarray], aug: Augmentations, rng: np.random.Generator):
    """Scale, rotation and mirror applied to the image and its instance masks together."""
    h, w = image.shape[:2]
    angle = rng.uniform(-10, 10) if aug.rotate else 0.0
    scale = rng.uniform(0.75, 1.3) if aug.scale else 1.0
    if angle or scale != 1.0:
        matrix = cv2.getRotationMatrix2D((w / 2, h / 2), angle, scale)
        image = cv2.warpAffine(image, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        masks = [cv2.warpAffine(m, matrix, (w, h), flags=cv2.INTER_NEAREST, borderValue=0) for m in masks]
    if aug.mirror and rng.random() < 0.5:
        image = image[:, ::-1].copy()
        masks = [m[:, ::-1].copy() for m in masks]
    return image, masks


def paste(canvas: np.ndarray, instance_masks: list[np.ndarray], cutout: Cutout, scale: float, cx: int, cy: int,
          angle: float, squash: float = 1.0, shadow: float = 0.0) -> None:
    """Paste a cut-out centred at (cx, cy): rotated by ``angle``, scaled, its height further
    scaled by ``squash`` (an item seen from a low camera), with an optional soft shadow of
    opacity ``shadow`` below it. Earlier instance masks lose the pixels it covers."""
    h, w = cutout.mask.shape
    size = int(np.ceil(np.hypot(h, w) * scale)) + 2
    rotation = np.vstack([cv2.getRotationMatrix2D((w / 2, h / 2), angle, scale), [0, 0, 1]])
    # squash about the cut-out's centre, then move it to the middle of a size x size patch
    # (whole pixels: no resampling when neither rotated nor squashed)
    squashing = np.array([[1, 0, 0], [0, squash, (1 - squash) * h / 2], [0, 0, 1]], np.float64)
    shift = np.array([[1, 0, (size - w) // 2], [0, 1, (size - h) // 2], [0, 0, 1]], np.float64)
    matrix = (shift @ squashing @ rotation)[:2]
    image = cv2.warpAffine(cutout.image, matrix, (size, size), flags=cv2.INTER_LINEAR)
    mask = cv2.warpAffine(cutout.mask, matrix, (size, size), flags=cv2.INTER_NEAREST)
    x0, y0 = cx - size // 2, cy - size // 2
    H, W = canvas.shape[:2]
    sx0, sy0 = max(0, -x0), max(0, -y0)
    dx0, dy0 = max(0, x0), max(0, y0)
    dx1, dy1 = min(W, x0 + size), min(H, y0 + size)
    if dx1 <= dx0 or dy1 <= dy0:
        return
    region = mask[sy0:sy0 + dy1 - dy0, sx0:sx0 + dx1 - dx0]
    full = np.zeros((H, W), np.uint8)
    full[dy0:dy1, dx0:dx1] = region
    if shadow > 0:  # background, darkened: the tutor must learn that a shadow is not the item
        offset = max(2, size // 12)
        dark = cv2.GaussianBlur(np.roll(full, offset, axis=0).astype(np.float32), (0, 0), max(2.0, size / 20))
        canvas[:] = (canvas * (1 - shadow * np.clip(dark, 0, 1))[..., None]).astype(np.uint8)
    cv2.copyTo(image[sy0:sy0 + dy1 - dy0, sx0:sx0 + dx1 - dx0], region, canvas[dy0:dy1, dx0:dx1])
    for other in instance_masks:
        other[full > 0] = 0
    instance_masks.append(full)


def platform_composite(platforms: Sequence[np.ndarray], cutout: Cutout, rng: np.random.Generator,
                       longer_side_px: Optional[tuple[float, float]] = None):
    """A 640x480 single-item image for an item with no rendering: its photo cut out, placed near
    the middle of a random empty platform at a random turn, its longer side drawn from
    ``longer_side_px`` (the item's real size as a calibrated camera sees it) or, by default,
    at 0.18-0.4 of the frame's height whatever its size. Returns (image, mask), mask None when
    the paste fell outside the frame."""
    canvas = platforms[rng.integers(len(platforms))].copy()
    masks: list[np.ndarray] = []
    low, high = longer_side_px if longer_side_px is not None else (0.18 * 480, 0.4 * 480)
    scale = rng.uniform(low, high) / max(cutout.mask.shape)
    paste(canvas, masks, cutout, scale, int(rng.uniform(0.35, 0.65) * 640), int(rng.uniform(0.4, 0.7) * 480),
          rng.uniform(-180, 180))
    return canvas, (masks[0] if masks else None)


def zoom_region(box, factor: float, aspect: float) -> tuple[int, int, int, int]:
    """A region of the given aspect (w/h) around ``box``, ``factor`` times its size, as (x, y, w, h).
    It may extend past the image; crop_region pads."""
    x, y, w, h = box
    region_w = max(w, h * aspect) * factor
    region_w = max(region_w, 32.0)
    region_h = region_w / aspect
    cx, cy = x + w / 2, y + h / 2
    return int(round(cx - region_w / 2)), int(round(cy - region_h / 2)), int(round(region_w)), int(round(region_h))


def crop_region(image: np.ndarray, region, out_w: int, out_h: int, interpolation=cv2.INTER_LINEAR) -> np.ndarray:
    """Crop ``region`` (which may leave the image: zero padding) and resize it to out_w x out_h,
    with one affine warp."""
    x, y, w, h = region
    matrix = np.array([[out_w / w, 0, -x * out_w / w], [0, out_h / h, -y * out_h / h]], np.float64)
    return cv2.warpAffine(image, matrix, (out_w, out_h), flags=interpolation, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0)


@dataclass
class TutorSampler:
    """Draws tutor training samples: (RGB image, foreground mask, visible boxes) at ``size``.

    Scenes are made at the cameras' 640x480, augmented, then either shrunk whole to ``size``
    (the tutor's first pass: find the item) or cropped around one item and zoomed to ``size``
    (its second pass: a precise mask)."""

    views: list[View]
    cutouts: list[Cutout]
    backgrounds: list[np.ndarray]
    size: tuple[int, int] = (320, 240)  # width, height
    augmentations: Augmentations = field(default_factory=Augmentations)
    # (x, y) where items stand on each background at 640x480 (an empty platform's centre), or
    # None to place them anywhere; missing entries count as None.
    anchors: list[Optional[tuple[int, int]]] = field(default_factory=list)
    view_fraction: float = 0.4  # real rendered views; the rest are composites
    # Scenes like the instance detector's masked images: several copies of one item, on black.
    masked_fraction: float = 0.15
    zoom_fraction: float = 0.5
    scene_size: tuple[int, int] = (640, 480)
    min_visible_pixels: int = 30

    def scene(self, rng: np.random.Generator):
        W, H = self.scene_size
        draw = rng.random()
        if draw < self.masked_fraction:
            image = np.zeros((H, W, 3), np.uint8)
            masks = []
            cutout = self.cutouts[rng.integers(len(self.cutouts))]
            target = rng.uniform(0.12, 0.35) * min(W, H)
            cx0, cy0 = rng.uniform(0.3, 0.7) * W, rng.uniform(0.3, 0.7) * H
            for _ in range(int(rng.integers(1, 5))):  # copies close together: they touch and overlap
                paste(image, masks, cutout, target * rng.uniform(0.85, 1.15) / max(cutout.mask.shape),
                      int(cx0 + rng.normal(0, target * 0.6)), int(cy0 + rng.normal(0, target * 0.6)),
                      rng.uniform(-180, 180), squash=rng.uniform(0.6, 1.0))
        elif self.views and draw < self.masked_fraction + self.view_fraction:
            view = self.views[rng.integers(len(self.views))]
            image = cv2.resize(view.image, (W, H), interpolation=cv2.INTER_AREA)
            masks = [cv2.resize(view.mask, (W, H), interpolation=cv2.INTER_NEAREST)]
        else:
            index = int(rng.integers(len(self.backgrounds)))
            background = self.backgrounds[index]
            anchor = self.anchors[index] if index < len(self.anchors) else None
            sx, sy = W / background.shape[1], H / background.shape[0]
            image = cv2.resize(background, (W, H), interpolation=cv2.INTER_AREA)
            masks = []
            for n in range(int(rng.integers(1, 4))):
                cutout = self.cutouts[rng.integers(len(self.cutouts))]
                target = rng.uniform(0.12, 0.45) * min(W, H)
                scale = target / max(cutout.mask.shape)
                if anchor is not None and n == 0:  # the item on the platform, as the cell shows it
                    cx, cy = anchor[0] * sx + rng.normal(0, 0.05 * W), anchor[1] * sy + rng.normal(0, 0.05 * H)
                else:
                    cx, cy = rng.uniform(0.2, 0.8) * W, rng.uniform(0.2, 0.8) * H
                paste(image, masks, cutout, scale, int(cx), int(cy), rng.uniform(-180, 180),
                      squash=rng.uniform(0.45, 1.0), shadow=rng.uniform(0.0, 0.5))
        image, masks = geometric(image, masks, self.augmentations, rng)
        if self.augmentations.colour:
            image = colour_jitter(image, rng)
        if self.augmentations.blur and rng.random() < 0.5:
            k = int(rng.choice([3, 5, 7]))
            image = cv2.GaussianBlur(image, (k, k), 0)
        return image, [m for m in masks if int(m.sum()) >= self.min_visible_pixels]

    def sample(self, rng: np.random.Generator):
        image, masks = self.scene(rng)
        out_w, out_h = self.size
        H, W = image.shape[:2]
        if masks and rng.random() < self.zoom_fraction:
            chosen = masks[rng.integers(len(masks))]
            region = zoom_region(mask_box(chosen), rng.uniform(1.25, 2.2), out_w / out_h)
            x, y, w, h = region
            jitter = 0.1 * w
            region = (int(x + rng.uniform(-jitter, jitter)), int(y + rng.uniform(-jitter, jitter)), w, h)
            image = crop_region(image, region, out_w, out_h)
            masks = [crop_region(m, region, out_w, out_h, cv2.INTER_NEAREST) for m in masks]
        else:
            image = cv2.resize(image, (out_w, out_h), interpolation=cv2.INTER_AREA)
            masks = [cv2.resize(m, (out_w, out_h), interpolation=cv2.INTER_NEAREST) for m in masks]
        masks = [m for m in masks if int(m.sum()) >= self.min_visible_pixels // 4]
        foreground = np.zeros((out_h, out_w), np.uint8)
        for m in masks:
            foreground |= m
        return image, foreground, [mask_box(m) for m in masks]


def gaussian_radius(w: float, h: float) -> float:
    return max(1.0, 0.15 * np.hypot(w, h))


def centernet_targets(boxes, out_w: int, out_h: int, stride: int):
    """Heatmap (1, h, w), size (2, h, w) as log cells, offset (2, h, w), and the weight (1, h, w)
    marking the centre cells where size and offset are learnt."""
    heat = np.zeros((1, out_h, out_w), np.float32)
    size = np.zeros((2, out_h, out_w), np.float32)
    offset = np.zeros((2, out_h, out_w), np.float32)
    weight = np.zeros((1, out_h, out_w), np.float32)
    ys, xs = np.mgrid[0:out_h, 0:out_w]
    for x, y, w, h in boxes:
        cx, cy = (x + w / 2) / stride - 0.5, (y + h / 2) / stride - 0.5
        ix, iy = int(np.clip(round(cx), 0, out_w - 1)), int(np.clip(round(cy), 0, out_h - 1))
        sigma = gaussian_radius(w / stride, h / stride) / 2
        g = np.exp(-((xs - ix) ** 2 + (ys - iy) ** 2) / (2 * sigma ** 2))
        heat[0] = np.maximum(heat[0], g)
        size[:, iy, ix] = np.log(max(w, 1) / stride), np.log(max(h, 1) / stride)
        offset[:, iy, ix] = cx - ix, cy - iy
        weight[0, iy, ix] = 1.0
    return heat, size, offset, weight
