"""Occlusion-aware clutter synthesis (Kumar & Behera, Sec. III-C). Plain Python.

A base image (a tote, bin or surface photo, or a dataset image) is split into an M x M grid,
M drawn from a configured set (default 3, 4, 5). At every cell centre a random view of a
random class is pasted along its mask, with scale, rotation and position jitter, and the
class label image is updated alongside. Then every object whose visible fraction (visible
pixels / pasted pixels) is below the threshold is removed, and the scene is composed again
without it, so its pixels show what lies beneath, in the image and in the labels. Removing
objects only uncovers the others, so one removal pass is enough: nobody's visibility drops.
"""
from __future__ import annotations

import math
import sys
import threading
from dataclasses import dataclass, field
from typing import Optional, Sequence

import cv2
import numpy as np

from .fusion import mask_box


# A view is stored turned when that shrinks its box to this share of its pixels or less (see ItemView.turn)
TURN_WHEN_BOX_SHRINKS_TO = 0.85


@dataclass
class ItemView:
    """One view of an item, cropped to its mask's box: what synthesis pastes."""
    class_id: int
    image: np.ndarray  # RGB crop
    mask: np.ndarray  # uint8 0/1 crop, same size
    # RGB + alpha (mask x 255), padded by 2 pixels (colours replicated, alpha 0), warped in one
    # pass: the pad keeps the crop's outside from bleeding into the item's edge pixels.
    rgba: np.ndarray = field(init=False, repr=False)
    # How far the item's mask reaches from the padded view's centre in each whole-degree
    # direction (its support function, widened to hold for any direction within half a degree):
    # a placed item is warped only into the box that its turned outline needs, not the box
    # around the turned crop, whose corners hold no item (on the rendered items: 0.65 of the area).
    reach: list = field(init=False, repr=False)
    # ``rgba`` holds the crop turned by this many degrees (getRotationMatrix2D's sense), so that the
    # item's smallest enclosing rectangle lies along its axes: a paste costs per pixel of the crop
    # it samples, and the rendered items' boxes are 58 % item, their turned boxes 72 %. ``place``
    # turns it back (and puts the crop's centre where it was): the pasted item is the same, bar a
    # resampling (one cubic turn, PSNR 50 dB on the rendered items). 0 = stored as given.
    turn: float = field(init=False, repr=False)
    offset: tuple = field(init=False, repr=False)  # the crop's centre from rgba's, in rgba's pixels
    extent: int = field(init=False, repr=False)  # the crop's longer side: what the item's size is measured by

    def __post_init__(self):
        padded = cv2.copyMakeBorder(self.image, 2, 2, 2, 2, cv2.BORDER_REPLICATE)
        alpha = cv2.copyMakeBorder(self.mask * np.uint8(255), 2, 2, 2, 2, cv2.BORDER_CONSTANT, value=0)
        self.rgba = np.ascontiguousarray(np.dstack([padded, alpha]))
        self.turn, self.offset, self.extent = 0.0, (0.0, 0.0), max(self.mask.shape)
        hull = convex_hull(alpha)
        if hull is not None:
            self._turn_to_smallest_box(hull)
            if self.turn:
                hull = convex_hull(self.rgba[:, :, 3])
        self.reach = support_function(hull, self.rgba.shape[:2])

    def _turn_to_smallest_box(self, hull: np.ndarray) -> None:
        """Store ``rgba`` turned so that the hull's smallest enclosing rectangle lies along the axes,
        when that saves enough pixels. The turned alpha is kept soft (not thresholded): ``place``
        thresholds once, after its own warp, as for a view stored as given."""
        angle = cv2.minAreaRect(hull.astype(np.float32))[2]
        best = None
        for turn in {angle, angle - 90.0, -angle, 90.0 - angle}:  # whichever sense minAreaRect means
            matrix = cv2.getRotationMatrix2D((0.0, 0.0), turn, 1.0)
            corners = hull @ matrix[:, :2].T
            # the pad (2 pixels, as a view stored as given) and the cubic kernel's reach (2)
            low, high = corners.min(axis=0) - 4.0, corners.max(axis=0) + 4.0
            size = tuple(int(v) for v in np.ceil(high - low))
            if best is None or size[0] * size[1] < best[0][0] * best[0][1]:
                best = (size, turn, matrix, low)
        size, turn, matrix, low = best
        ph, pw = self.rgba.shape[:2]
        if size[0] * size[1] > TURN_WHEN_BOX_SHRINKS_TO * ph * pw:
            return
        matrix[:, 2] = -low
        # cubic: the paste's bilinear warp follows, and two bilinear passes would soften the print
        turned = cv2.warpAffine(self.rgba, matrix, size, flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        centre = matrix @ (pw / 2, ph / 2, 1.0)
        self.rgba, self.turn = turned, float(turn)
        self.offset = (float(centre[0] - size[0] / 2), float(centre[1] - size[1] / 2))

    @classmethod
    def from_annotation(cls, class_id: int, image: np.ndarray, mask: np.ndarray,
                        scale: float = 1.0) -> Optional["ItemView"]:
        """The item cut out along its mask, resized by ``scale`` (a camera's crop brought to the
        scenes' resolution); None for an empty mask."""
        box = mask_box(mask > 0)
        if box is None:
            return None
        x, y, w, h = box
        crop, crop_mask = image[y:y + h, x:x + w], (mask[y:y + h, x:x + w] > 0).astype(np.uint8)
        if scale != 1.0:
            crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            crop_mask = cv2.resize(crop_mask, crop.shape[1::-1], interpolation=cv2.INTER_NEAREST)
        return cls(class_id, np.ascontiguousarray(crop), crop_mask)


def convex_hull(alpha: np.ndarray) -> Optional[np.ndarray]:
    """The convex hull (N x 2 int points) of the nonzero pixels of ``alpha``; None for none. Taken
    from the outer contours: the hull of every pixel, for a fraction of the points."""
    contours, _ = cv2.findContours(alpha, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)  # nonzero = inside
    if not contours:
        return None
    return cv2.convexHull(np.concatenate(contours)).reshape(-1, 2)


def support_function(hull: Optional[np.ndarray], shape: tuple[int, int]) -> list:
    """For each whole degree k, the largest (x, y) . (cos k, sin k) over the ``hull``'s points,
    taken from the centre (w / 2, h / 2) of an image of ``shape``, plus the most it can grow for
    a direction within half a degree of k; all 0 for no hull. A list: placing reads four entries."""
    if hull is None:
        return [0.0] * 360
    h, w = shape
    hull = hull - (w / 2, h / 2)
    radians = np.radians(np.arange(360))
    reach = (hull @ np.stack([np.cos(radians), np.sin(radians)])).max(axis=0)
    slack = np.hypot(hull[:, 0], hull[:, 1]).max() * 2 * math.sin(math.radians(0.25))
    return (reach + slack).tolist()


class ItemBank:
    """Item views by class, in RAM; grows while synthesis runs (thread-safe)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._views: dict[int, list[ItemView]] = {}

    def add(self, view: ItemView) -> None:
        with self._lock:
            self._views.setdefault(view.class_id, []).append(view)

    def remove_classes(self, class_ids) -> None:
        """Forgotten items: no scene pastes them from now on."""
        with self._lock:
            for class_id in class_ids:
                self._views.pop(int(class_id), None)

    def class_ids(self) -> list[int]:
        with self._lock:
            return sorted(self._views)

    def __len__(self) -> int:
        with self._lock:
            return sum(len(v) for v in self._views.values())

    def pick_many(self, rng: np.random.Generator, count: int) -> list[ItemView]:
        """``count`` random views, each of a random class: every class equally likely, however
        many views it has."""
        with self._lock:
            classes = sorted(self._views)
            if not classes:
                raise LookupError("the item bank is empty: teach an item first")
            chosen = rng.integers(len(classes), size=count)
            where = rng.random(count)
            picks = []
            for c, u in zip(chosen.tolist(), where.tolist()):
                views = self._views[classes[c]]
                picks.append(views[min(int(u * len(views)), len(views) - 1)])
            return picks


@dataclass(frozen=True)
class ClutterConfig:
    grid_sizes: tuple[int, ...] = (3, 4, 5)
    size: tuple[int, int] = (640, 480)  # output width, height
    scale_range: tuple[float, float] = (0.7, 1.3)  # x the size the item is given (see size_from)
    cell_fill: float = 1.5  # an item's longer side, before jitter, in cell sizes: items overlap, as in a tote
    # "view": items keep the size the cameras saw them at (x scale_range), so a small item stays
    # small beside a big one, as in a tote; "cell": sized to the grid cell (x cell_fill), the
    # paper's grid. On the rendered tote "view" and the two settings below took the child from
    # 28 to 37 mIoU after 5 minutes (bench/results/child.md).
    size_from: str = "view"
    # Each scene leaves a random share (up to this) of its cells empty: a tote shows its floor
    # and walls, and a child that never saw background between items labels them as items.
    max_empty_cell_fraction: float = 0.5
    # Each pasted item's colours scaled by a random brightness (1 +- this) and per-channel gain
    # (1 +- half this): the cell's platform lighting is not the tote's.
    item_colour_jitter: float = 0.35
    rotation_deg: float = 180.0  # rotation jitter, +-
    # Each pasted item squashed along the frame's vertical by a factor drawn from this range
    # (after its rotation): the foreshortening of a camera that looks down into a tote at a
    # slant, which the turntable's views do not show. (1, 1) = no squash, the scene stream
    # unchanged. Measured and not kept: 0.6-1 was within the noise on both test sets at 2 and
    # 5 minutes (the rendered tote's camera looks straight down; bench/HISTORY.md)
    squash_range: tuple[float, float] = (1.0, 1.0)
    # Each pasted item casts a soft shadow on what lies beneath it (the base and the items under
    # it), darkening it by a factor drawn from this range at the shadow's core: a tote's items
    # lie in each other's shadows, the turntable's cut-outs carry none. (0, 0) = no shadows, the
    # scene stream unchanged. The shadow is the item's mask blurred by ``shadow_softness`` x its
    # longer side, shifted up to ``shadow_offset`` x its longer side away from one light per scene.
    # Measured and not kept: (0.4, 0.7) on the rendered tote, three seeds paired at 3500 images,
    # +2.3 / -1.4 / -0.6 mIoU at the detection scale (bench/results/child.md); ~5 ms more a scene.
    shadow_opacity: tuple[float, float] = (0.0, 0.0)
    shadow_softness: float = 0.04
    shadow_offset: float = 0.08
    position_jitter: float = 0.25  # of a cell, +-
    # The grid spans a share of the frame's width and height drawn from this range (one draw
    # per scene), at a random place in it: the items gathered in a pile with the base around
    # them, as a tote's walls and floor surround its items (the rendered tote's items fill the
    # middle of its frame). (1, 1) = the whole frame, the paper's grid, the scene stream unchanged.
    # Measured and not kept: 0.5-1 on the rendered tote, two seeds paired, at its detection scale
    # -6.6 / -5.6 mIoU at 2000 images, +3.5 / +9.2 at 5000, -3.6 / -3.3 at 10000 (bench/results/child.md)
    grid_extent: tuple[float, float] = (1.0, 1.0)
    min_visible_fraction: float = 0.3
    # Share of pasted items whose edge is blended (their mask softened by a Gaussian of 0.5-1.5
    # px) instead of cut hard, as rendered and photographed items' edges are soft. Measured and
    # not kept (bench/results/child.md): half of them took the rendered tote from 43.0 / 43.7 to
    # 45.8 / 47.1 mIoU after 4 minutes (all of them: 41.2), but the whole quick curve came out
    # lower at 10 minutes on both test sets (42.0 against 44.9, 55.7 against 58.0), and it costs
    # synthesis time (bench/results/synthesis_speed.md).
    edge_blend_fraction: float = 0.0
    # Base images varied per scene (crop, flip, colour) and some made up (colour gradients), so
    # the child learns that anything that is not a taught item is background; with a handful of
    # fixed photos it took a tote it had never seen for items (bench/results/child.md).
    vary_bases: bool = True
    made_up_base_fraction: float = 0.25

    def __post_init__(self):
        if self.size_from not in ("view", "cell"):
            raise ValueError(f"size_from must be 'view' or 'cell', got {self.size_from!r}")
        if not 0.0 <= self.edge_blend_fraction <= 1.0:
            raise ValueError(f"edge_blend_fraction must be in [0, 1], got {self.edge_blend_fraction}")
        if not 0.0 <= self.max_empty_cell_fraction < 1.0 or not 0.0 <= self.item_colour_jitter < 1.0:
            raise ValueError("max_empty_cell_fraction and item_colour_jitter must be in [0, 1)")
        if len(self.scale_range) != 2 or not 0.0 < self.scale_range[0] <= self.scale_range[1]:
            raise ValueError(f"scale_range must be [low, high] with 0 < low <= high, got {list(self.scale_range)}")
        if len(self.squash_range) != 2 or not 0.0 < self.squash_range[0] <= self.squash_range[1] <= 1.0:
            raise ValueError(f"squash_range must be [low, high] with 0 < low <= high <= 1, "
                             f"got {list(self.squash_range)}")
        if len(self.shadow_opacity) != 2 or not 0.0 <= self.shadow_opacity[0] <= self.shadow_opacity[1] <= 1.0:
            raise ValueError(f"shadow_opacity must be [low, high] with 0 <= low <= high <= 1, "
                             f"got {list(self.shadow_opacity)}")
        if len(self.grid_extent) != 2 or not 0.0 < self.grid_extent[0] <= self.grid_extent[1] <= 1.0:
            raise ValueError(f"grid_extent must be [low, high] with 0 < low <= high <= 1, got {list(self.grid_extent)}")
        if not 0.0 < self.shadow_softness <= 1.0 or not 0.0 <= self.shadow_offset <= 1.0:
            raise ValueError(f"shadow_softness must be in (0, 1] and shadow_offset in [0, 1], "
                             f"got {self.shadow_softness} and {self.shadow_offset}")


@dataclass
class PastedObject:
    """A placed view: its patch of the frame, clipped to the frame (all work stays in the patch)."""
    class_id: int
    x: int  # frame column of the patch's left edge
    y: int  # frame row of the patch's top edge
    mask: np.ndarray  # uint8, nonzero on the pasted pixels before occlusion (255 from ``place``)
    image: np.ndarray  # RGB, valid where mask
    pasted_pixels: int
    alpha: Optional[np.ndarray] = None  # float32 0..1 to blend the patch with what lies beneath, or a hard paste
    # (dx, dy, sigma, opacity): the soft shadow it casts on what lies beneath, in pixels; or none
    shadow: Optional[tuple[float, float, float, float]] = None

    def region(self):
        h, w = self.mask.shape
        return slice(self.y, self.y + h), slice(self.x, self.x + w)


@dataclass
class Scene:
    image: np.ndarray  # RGB
    class_labels: np.ndarray  # uint16, 0 = background
    instance_labels: np.ndarray  # uint8 below 256 objects, else uint16; 0 = none, k = objects[k - 1]
    grid_size: int
    objects: list[PastedObject] = field(default_factory=list)  # the kept ones, bottom to top
    removed: int = 0  # objects dropped by the visibility rule

    @property
    def class_ids(self) -> list[int]:
        return sorted(int(c) for c in np.unique(self.class_labels) if c)


def place(view: ItemView, width: int, height: int, cx: float, cy: float, longer_side: float,
          angle: float, colour_matrix: Optional[np.ndarray] = None, squash: float = 1.0) -> Optional[PastedObject]:
    """The view scaled so its longer side is ``longer_side`` pixels, rotated, then its rows
    squashed by ``squash`` (<= 1) about (cx, cy) where it is centred, warped straight into its
    patch of a width x height frame; its RGB mapped by ``colour_matrix`` (3x3)."""
    ph, pw = view.rgba.shape[:2]  # the padded view: its centre is the item's centre
    scale = longer_side / view.extent
    angle -= view.turn  # a view stored turned is turned back (see ItemView.turn)
    radians = math.radians(angle)  # math, not numpy: its scalar calls cost more than they compute
    a, b = scale * math.cos(radians), scale * math.sin(radians)
    if view.turn:  # and its crop's centre put at (cx, cy)
        ox, oy = view.offset
        cx, cy = cx - (a * ox + b * oy), cy - squash * (a * oy - b * ox)
    # The patch: the box that the item's turned outline needs (getRotationMatrix2D's convention:
    # a point q from the centre lands at scale x (q . (cos a, sin a), q . (-sin a, cos a))),
    # widened by how far bilinear sampling spreads an edge (a source pixel each way, turned and
    # scaled: at most 1.42 x scale) and a pixel for rounding. Outside it no warped alpha passes.
    # The squash scales the rows' reach about the centre and leaves the columns'.
    k, reach = round(angle), view.reach
    margin = 1.5 * scale + 1
    x0 = max(0, int(cx - scale * reach[(k + 180) % 360] - margin))
    x1 = min(width, math.ceil(cx + scale * reach[k % 360] + margin))
    y0 = max(0, int(cy - squash * scale * reach[(k + 270) % 360] - margin))
    y1 = min(height, math.ceil(cy + squash * scale * reach[(k + 90) % 360] + margin))
    if x1 <= x0 or y1 <= y0:
        return None
    c, d = squash * a, squash * b  # the second row, squashed
    # the padded view's centre (pw / 2, ph / 2) to (cx, cy), in the patch's own coordinates
    matrix = np.array([[a, b, cx - x0 - a * pw / 2 - b * ph / 2],
                       [-d, c, cy - y0 + d * pw / 2 - c * ph / 2]])
    warped = cv2.warpAffine(view.rgba, matrix, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR)
    mask = alpha_above_half(warped)
    pixels = cv2.countNonZero(mask)
    if pixels == 0:
        return None
    rgb = cv2.cvtColor(warped, cv2.COLOR_RGBA2RGB)
    if colour_matrix is not None:  # on RGB: cv2.transform of the RGBA with a 3x4 took 7x longer
        rgb = cv2.transform(rgb, colour_matrix)
    return PastedObject(view.class_id, x0, y0, mask, rgb, pixels)


def alpha_above_half(rgba: np.ndarray) -> np.ndarray:
    """uint8, 255 where the alpha of a contiguous RGBA uint8 image is 128 or more, else 0. Each
    pixel read as a little-endian int32 has its alpha as the top byte, so alpha >= 128 is a
    negative number: one vectorised compare, against a channel copy and a threshold that took
    twice as long (and more than numpy's strided views)."""
    if sys.byteorder == "little" and rgba.flags.c_contiguous:
        return cv2.compare(rgba.view(np.int32).reshape(rgba.shape[:2]), 0, cv2.CMP_LT)
    return cv2.threshold(cv2.extractChannel(rgba, 3), 127, 255, cv2.THRESH_BINARY)[1]


def paint_instances(shape: tuple[int, int], objects: Sequence[PastedObject]) -> np.ndarray:
    """Instance labels (k = objects[k-1]) of objects painted bottom to top: uint8 while it can (a
    5x5 grid pastes 25: cheaper to paint and look up), else uint16."""
    if len(objects) >= 256:
        instance_labels = np.zeros(shape, np.uint16)
        for index, obj in enumerate(objects, start=1):
            rows, cols = obj.region()
            cv2.copyTo(np.full(obj.mask.shape, index, np.uint16), obj.mask, instance_labels[rows, cols])
        return instance_labels
    instance_labels = np.zeros(shape, np.uint8)
    for index, obj in enumerate(objects, start=1):
        # indices grow bottom to top, so the larger label is the upper object: a pixel-wise max
        # paints it (half the time of filling a patch with the index and copying it along the mask)
        rows, cols = obj.region()
        patch = instance_labels[rows, cols]
        cv2.max(patch, cv2.threshold(obj.mask, 0, index, cv2.THRESH_BINARY)[1], dst=patch)
    return instance_labels


def compose(base: np.ndarray, objects: Sequence[PastedObject], instance_labels: Optional[np.ndarray] = None,
            in_place: bool = False):
    """Paint objects bottom to top; returns image, class labels (uint16), instance labels (k =
    objects[k-1]; uint8 below 256 objects, else uint16). ``instance_labels``: these objects'
    own, already painted; ``in_place``: paint on ``base`` itself (a base made for this scene)."""
    image = base if in_place else base.copy()
    for obj in objects:
        if obj.shadow is not None:
            cast_shadow(image, obj)
        rows, cols = obj.region()
        if obj.alpha is None:
            cv2.copyTo(obj.image, obj.mask, image[rows, cols])
        else:
            beneath = image[rows, cols]
            beneath[:] = cv2.blendLinear(obj.image, beneath, obj.alpha, 1.0 - obj.alpha)
    if instance_labels is None:
        instance_labels = paint_instances(base.shape[:2], objects)
    small = instance_labels.dtype == np.uint8
    class_of_instance = np.zeros(256 if small else len(objects) + 1, np.uint16)
    class_of_instance[1:len(objects) + 1] = [obj.class_id for obj in objects]
    class_labels = cv2.LUT(instance_labels, class_of_instance) if small else class_of_instance[instance_labels]
    return image, class_labels, instance_labels


def cast_shadow(image: np.ndarray, obj: PastedObject) -> None:
    """Darken ``image`` in place by the soft shadow of ``obj`` (painted before the object itself,
    so it falls on what lies beneath): the object's mask shifted by (dx, dy), blurred by sigma,
    the image scaled by 1 - opacity x that. Labels are not touched: a shadow is no item."""
    dx, dy, sigma, opacity = obj.shadow
    h, w = obj.mask.shape
    pad = math.ceil(3 * sigma + max(abs(dx), abs(dy))) + 1
    frame_h, frame_w = image.shape[:2]
    x0, y0 = max(0, obj.x - pad), max(0, obj.y - pad)
    x1, y1 = min(frame_w, obj.x + w + pad), min(frame_h, obj.y + h + pad)
    if x1 <= x0 or y1 <= y0:
        return
    # the mask, shifted into the widened patch (a sub-pixel shift: the blur smooths it anyway)
    shift = np.array([[1.0, 0.0, obj.x - x0 + dx], [0.0, 1.0, obj.y - y0 + dy]])
    shadow = cv2.warpAffine((obj.mask > 0).astype(np.float32), shift, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR)
    shadow = cv2.GaussianBlur(shadow, (0, 0), sigma)
    keep = 1.0 - opacity * shadow  # float32, the share of light left
    patch = image[y0:y1, x0:x1]
    patch[:] = cv2.blendLinear(patch, np.zeros_like(patch), keep, 1.0 - keep)


def visible_pixels(objects: Sequence[PastedObject], instance_labels: np.ndarray) -> list[int]:
    """Each object's pixels left visible in ``instance_labels``: counted in its own patch, and
    only where a later object's patch overlaps it (else all it pasted is visible). A count over
    the whole frame took a tenth of a scene's time (and one cv2.calcHist of the frame, back to
    back with this, 0.35 ms more per scene)."""
    if not objects:
        return []
    boxes = np.array([(o.x, o.y, o.x + o.mask.shape[1], o.y + o.mask.shape[0]) for o in objects])
    x0, y0, x1, y1 = boxes.T
    overlaps = (x0[None, :] < x1[:, None]) & (x0[:, None] < x1[None, :]) & \
        (y0[None, :] < y1[:, None]) & (y0[:, None] < y1[None, :])
    covered = np.triu(overlaps, 1).any(axis=1)  # by an object pasted after it
    counts = []
    for index, (obj, hidden) in enumerate(zip(objects, covered), start=1):
        if hidden:
            rows, cols = obj.region()
            counts.append(cv2.countNonZero(cv2.compare(instance_labels[rows, cols], index, cv2.CMP_EQ)))
        else:
            counts.append(obj.pasted_pixels)
    return counts


def synthesise(bank: ItemBank, bases: Sequence[np.ndarray], rng: np.random.Generator,
               config: ClutterConfig = ClutterConfig()) -> Scene:
    """One cluttered scene; ``bases`` are RGB images (resized to config.size)."""
    width, height = config.size
    if config.vary_bases:
        base = varied_base(bases, width, height, rng, config.made_up_base_fraction)
    else:
        base = bases[rng.integers(len(bases))]
        if base.shape[1] != width or base.shape[0] != height:
            base = cv2.resize(base, (width, height), interpolation=cv2.INTER_AREA)
    grid = int(config.grid_sizes[rng.integers(len(config.grid_sizes))])
    extent, left, top = 1.0, 0.0, 0.0
    if tuple(config.grid_extent) != (1.0, 1.0):  # drawn only when asked for, as the squash
        extent = rng.uniform(*config.grid_extent)
        left, top = rng.uniform(0.0, 1.0 - extent, 2) * (width, height)
    cell_w, cell_h = extent * width / grid, extent * height / grid
    empty_fraction = rng.uniform(0.0, config.max_empty_cell_fraction) if config.max_empty_cell_fraction else 0.0
    # Every cell's draws at once: drawn one by one, the generator's calls cost a tenth of a scene.
    rows, cols = np.divmod(np.arange(grid * grid), grid)
    filled = rng.random(grid * grid) >= empty_fraction
    rows, cols = rows[filled], cols[filled]
    count = len(rows)
    views = bank.pick_many(rng, count)
    jitter_xy = rng.uniform(-config.position_jitter, config.position_jitter, (2, count))
    centres_x = (left + (cols + 0.5 + jitter_xy[0]) * cell_w).tolist()
    centres_y = (top + (rows + 0.5 + jitter_xy[1]) * cell_h).tolist()
    scales = rng.uniform(*config.scale_range, count).tolist()
    angles = rng.uniform(-config.rotation_deg, config.rotation_deg, count).tolist()
    blended = (rng.random(count) < config.edge_blend_fraction).tolist()
    # drawn only when asked for: with no squash the scenes of a seed stay what they were
    squashes = ([1.0] * count if tuple(config.squash_range) == (1.0, 1.0)
                else rng.uniform(*config.squash_range, count).tolist())
    shadows = [None] * count
    if tuple(config.shadow_opacity) != (0.0, 0.0):  # drawn only when asked for, as the squash
        light = rng.uniform(0.0, 2 * math.pi)  # one light per scene: every shadow falls the same way
        reach = rng.uniform(0.0, config.shadow_offset, count).tolist()
        opacities = rng.uniform(*config.shadow_opacity, count).tolist()
        shadows = [(math.cos(light) * r, math.sin(light) * r, o) for r, o in zip(reach, opacities)]
    gains = [None] * count
    if config.item_colour_jitter:  # a brightness x a per-channel gain, as diagonal matrices
        jitter = config.item_colour_jitter
        gains = np.zeros((count, 3, 3), np.float32)  # float32: cv2.transform takes it a little faster
        gains[:, [0, 1, 2], [0, 1, 2]] = (rng.uniform(1 - jitter, 1 + jitter, (count, 1))
                                          * rng.uniform(1 - jitter / 2, 1 + jitter / 2, (count, 3)))
    cell_longer = config.cell_fill * max(cell_w, cell_h)
    objects = []
    for k, view in enumerate(views):
        longer = (view.extent if config.size_from == "view" else cell_longer) * scales[k]
        obj = place(view, width, height, centres_x[k], centres_y[k], longer, angles[k], gains[k], squashes[k])
        if obj is None:
            continue
        if blended[k]:
            obj.alpha = cv2.GaussianBlur((obj.mask > 0).astype(np.float32), (0, 0), rng.uniform(0.5, 1.5))
        if shadows[k] is not None:
            ux, uy, opacity = shadows[k]
            obj.shadow = (ux * longer, uy * longer, max(0.5, config.shadow_softness * longer), opacity)
        objects.append(obj)
    # a varied base was made for this scene alone: painted on, not copied
    return drop_occluded(base, objects, config.min_visible_fraction, grid, base_is_own=config.vary_bases)


def varied_base(bases: Sequence[np.ndarray], width: int, height: int, rng: np.random.Generator,
                made_up_fraction: float = 0.25) -> np.ndarray:
    """A base for one scene: a random crop of a random base (half its size or more), mirrored
    or flipped at random, its colours shifted; or, with ``made_up_fraction``, a smooth field of
    random colours (what no photo shows)."""
    if not bases or rng.random() < made_up_fraction:
        # a gradient between random corner colours plus smooth noise, made at 1/16 of the size
        # and enlarged once: one full-size pass instead of three
        small = (width // 16 + 1, height // 16 + 1)
        corners = rng.integers(0, 256, (2, 2, 3)).astype(np.float32)
        field = cv2.resize(corners, small, interpolation=cv2.INTER_LINEAR)
        field += rng.integers(-20, 21, field.shape).astype(np.float32)
        return enlarge(np.clip(field, 0, 255).astype(np.uint8), width, height)
    base = bases[rng.integers(len(bases))]
    h, w = base.shape[:2]
    scale = rng.uniform(0.5, 1.0)
    cw, ch = max(8, int(w * scale)), max(8, int(h * scale))
    x, y = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    flip = int(rng.integers(-1, 3))  # -1 both, 0 vertical, 1 horizontal, 2 none
    # colours shifted on the crop, before it is enlarged: on fewer pixels (the two commute but for clipping)
    crop = scale_channels(base[y:y + ch, x:x + cw], rng.uniform(0.7, 1.3, 3), rng.uniform(-30, 30, 3))
    return enlarge(crop, width, height, mirror=flip in (-1, 1), upside_down=flip in (-1, 0))


def enlarge(image: np.ndarray, width: int, height: int, mirror: bool = False, upside_down: bool = False) -> np.ndarray:
    """``image`` brought to width x height by bilinear interpolation, mirrored and/or turned
    upside down in the same pass. The sampling grid is cv2.resize's (pixel centres aligned), but
    cv2.warpAffine does it: on one core it enlarged a crop to 640x480 in half of cv2.resize's
    time, and the flip costs no pass of its own."""
    h, w = image.shape[:2]
    sx, sy = w / width, h / height
    # destination -> source: x_src = (x_dst + 0.5) * sx - 0.5, or from the far edge when flipped
    matrix = np.array([[-sx if mirror else sx, 0.0, (w - 0.5 - 0.5 * sx) if mirror else (0.5 * sx - 0.5)],
                       [0.0, -sy if upside_down else sy, (h - 0.5 - 0.5 * sy) if upside_down else (0.5 * sy - 0.5)]])
    return cv2.warpAffine(image, matrix, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def scale_channels(image: np.ndarray, gains, offsets=0.0) -> np.ndarray:
    """RGB uint8 with each channel c mapped to clip(round(c x gain + offset)). cv2.transform with
    a diagonal matrix: 5x faster than a 3-channel cv2.LUT (which was a third of a scene's time)
    and 20x faster than cv2.multiply, in one-core micro-benchmarks at 640x480."""
    matrix = np.zeros((3, 4))
    matrix[:, :3] = np.diag(np.broadcast_to(np.asarray(gains, np.float64), 3))
    matrix[:, 3] = np.broadcast_to(np.asarray(offsets, np.float64), 3)
    return cv2.transform(image, matrix)


def drop_occluded(base: np.ndarray, objects: Sequence[PastedObject], min_visible_fraction: float,
                  grid_size: int = 0, base_is_own: bool = False) -> Scene:
    """Remove every object whose visible fraction is below the threshold (all judged in the full
    scene, together, from the labels alone), then paint the image once, without them."""
    instance_labels = paint_instances(base.shape[:2], objects)
    visible = visible_pixels(objects, instance_labels)
    kept = [obj for obj, seen in zip(objects, visible) if seen >= min_visible_fraction * obj.pasted_pixels]
    # none dropped (most scenes): the labels just painted are the scene's
    image, class_labels, instance_labels = compose(base, kept, instance_labels if len(kept) == len(objects) else None,
                                                   in_place=base_is_own)
    return Scene(image, class_labels, instance_labels, grid_size, kept, len(objects) - len(kept))


@dataclass(frozen=True)
class ForgetClasses:
    """A worker's inbox message: remove these classes from its bank."""
    class_ids: tuple[int, ...]


def _worker_main(inbox, scenes, stop, bases, config, seed_sequence, views=()) -> None:
    """A synthesis process: starts from ``views``, grows its own bank from ``inbox`` (and takes
    forgotten classes out of it) and fills ``scenes`` until ``stop``."""
    import queue as queue_module

    cv2.setNumThreads(1)  # one core per worker; the trainer has the others
    bank, rng = ItemBank(), np.random.default_rng(seed_sequence)
    for view in views:
        bank.add(view)
    while not stop.is_set():
        try:
            while True:  # take every view that arrived since the last scene
                message = inbox.get(block=len(bank) == 0, timeout=0.1)
                if isinstance(message, ForgetClasses):
                    bank.remove_classes(message.class_ids)
                else:
                    bank.add(message)
        except queue_module.Empty:
            pass
        if len(bank) == 0:
            continue
        scene = synthesise(bank, bases, rng, config)
        scene.objects = []  # the patches stay here; the labels say everything the trainer needs
        while not stop.is_set():
            try:
                scenes.put(scene, timeout=0.1)  # bounded: a slow trainer slows synthesis, not memory
                break
            except queue_module.Full:
                continue


class ClutterWorkers:
    """Clutter synthesis in worker processes for as long as training runs.

    Views added with ``add_view`` reach every worker's bank before its next scene. Each worker
    draws from its own spawned seed stream, so no two scenes are the same. ``views`` is the bank
    every worker starts with: with one worker and a seed, the scenes from it are the same in
    every run (views sent with ``add_view`` land between scenes as they arrive, which no seed
    fixes: a benchmark's paired arms start from ``views``)."""

    def __init__(self, bases: Sequence[np.ndarray], config: ClutterConfig = ClutterConfig(), workers: int = 1,
                 queue_size: int = 8, seed: int = 0, views: Sequence[ItemView] = ()):
        import multiprocessing

        context = multiprocessing.get_context("spawn")  # never fork a process that runs ROS or torch threads
        self._stop = context.Event()
        self._scenes = context.Queue(maxsize=queue_size)
        self._inboxes = [context.Queue() for _ in range(workers)]
        seeds = np.random.SeedSequence(seed).spawn(workers)
        self._processes = [context.Process(target=_worker_main, name=f"clutter-{k}", daemon=True,
                                           args=(inbox, self._scenes, self._stop, list(bases), config, seeds[k],
                                                 list(views)))
                           for k, inbox in enumerate(self._inboxes)]
        for process in self._processes:
            process.start()

    def add_view(self, view: ItemView) -> None:
        for inbox in self._inboxes:
            inbox.put(view)

    def forget_classes(self, class_ids) -> None:
        """Every worker drops these classes before its next scene; scenes already made may
        still hold them (the caller filters those: ``Scene.class_ids``)."""
        message = ForgetClasses(tuple(int(c) for c in class_ids))
        for inbox in self._inboxes:
            inbox.put(message)

    def get(self, timeout: Optional[float] = None) -> Scene:
        """The next scene; raises queue.Empty after ``timeout`` seconds without one."""
        return self._scenes.get(timeout=timeout)

    def close(self) -> None:
        import queue as queue_module

        self._stop.set()
        for process in self._processes:
            deadline = 50
            while process.is_alive() and deadline:
                try:  # a worker blocked on a full queue needs room to see the stop flag
                    self._scenes.get_nowait()
                except queue_module.Empty:
                    pass
                process.join(timeout=0.1)
                deadline -= 1
            if process.is_alive():
                process.terminate()
                process.join()
        for q in (*self._inboxes, self._scenes):
            q.cancel_join_thread()
            q.close()

    def __enter__(self) -> "ClutterWorkers":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
