"""A cell's own labelled images, and how well the served model does on them. Plain Python.

Before a cell goes live, or after it has learnt more items, a team labels a few of its own totes
in a labelling tool (CVAT, Label Studio, ...), exports COCO instances JSON, and `quickseg_score`
asks the detection server for each image as a planner would. This module reads those labels
and scores the server's answers against them by item name: the items' IoU, mask and box AP50,
and where each item's pick lands. It knows nothing of ROS: an answer comes in as an instance
label image and its instances.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from .child_eval import (PICK_OUTCOMES, Confusion, InstanceScene, ap_from_matches, asked_items, load_rendered_clutter,
                         match_at_50, pick_outcome)
from .item_store import LabelError, normalise_label
from .paths import file_in_folder
from .tutor_data import read_rgb


class AnnotationError(ValueError):
    """Labels that cannot be scored against, with the reason (and where in the file)."""


# ---------------------------------------------------------------------------------------- masks

def decode_rle(counts, height: int, width: int) -> np.ndarray:
    """A COCO run-length mask (``counts`` a list of run lengths, or the compressed string of
    pycocotools) as a bool (height, width) array. Runs go down the columns, the first one
    background; ValueError where the runs do not cover the image exactly."""
    if isinstance(counts, str):
        runs = _runs_from_string(counts)
    elif isinstance(counts, (list, tuple)) and all(isinstance(c, int) and not isinstance(c, bool) for c in counts):
        runs = list(counts)
    else:
        raise ValueError("RLE counts must be a list of integers or a compressed string")
    if any(r < 0 for r in runs):
        raise ValueError("RLE counts hold a negative run")
    if sum(runs) != height * width:
        raise ValueError(f"RLE runs cover {sum(runs)} pixels, the image has {height} x {width} = {height * width}")
    values = np.zeros(len(runs), bool)
    values[1::2] = True
    flat = np.repeat(values, runs)
    return flat.reshape(width, height).T.copy()  # column-major, as COCO stores it


def encode_rle(mask: np.ndarray) -> dict:
    """A bool mask as COCO's compressed RLE: {"size": [h, w], "counts": str} (pycocotools' own)."""
    flat = np.asarray(mask, bool).T.ravel()
    changes = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    edges = np.concatenate([[0], changes, [flat.size]])
    runs = np.diff(edges).tolist()
    if flat.size and flat[0]:
        runs.insert(0, 0)  # the first run is background, here an empty one
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": _runs_to_string(runs)}


def _runs_from_string(text: str) -> list[int]:
    # pycocotools' rleFrString: 5 bits a character (offset 48), 0x20 = more to come, 0x10 on the
    # last one = negative; from the fourth run on, each is stored as its difference to the run
    # two before it
    runs: list[int] = []
    position = 0
    while position < len(text):
        value, shift, more = 0, 0, True
        while more:
            if position >= len(text):
                raise ValueError("RLE string ends inside a number")
            c = ord(text[position]) - 48
            if not 0 <= c < 64:
                raise ValueError(f"RLE string holds {text[position]!r}, not a run-length character")
            value |= (c & 0x1F) << shift
            more = bool(c & 0x20)
            position += 1
            shift += 5
            if not more and c & 0x10:
                value |= -1 << shift
        if len(runs) > 2:
            value += runs[-2]
        runs.append(value)
    return runs


def _runs_to_string(runs: Sequence[int]) -> str:
    out = []
    for i, run in enumerate(runs):
        value = int(run) - (int(runs[i - 2]) if i > 2 else 0)
        more = True
        while more:
            c = value & 0x1F
            value >>= 5
            more = value != -1 if c & 0x10 else value != 0
            out.append(chr((c | 0x20 if more else c) + 48))
    return "".join(out)


def polygon_mask(polygons: Sequence[Sequence[float]], height: int, width: int) -> np.ndarray:
    """COCO polygons (each a flat [x0, y0, x1, y1, ...] in pixel-edge coordinates: pixel (c, r)
    spans [c, c+1) x [r, r+1)) as a bool mask: a pixel is in where its centre lies inside a
    polygon (even-odd rule), the parts of an item joined. A rectangle from 10 to 40 covers
    columns 10..39, its area exactly (cv2.fillPoly takes both edges' pixels)."""
    mask = np.zeros((height, width), bool)
    centres = np.arange(height) + 0.5
    for polygon in polygons:
        points = np.asarray(polygon, np.float64).reshape(-1, 2)
        x0, y0 = points[:, 0], points[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        low, high = np.minimum(y0, y1), np.maximum(y0, y1)
        crosses = (centres[:, None] >= low) & (centres[:, None] < high)  # half-open: a vertex counts once
        with np.errstate(divide="ignore", invalid="ignore"):
            at = np.where(crosses, x0 + (centres[:, None] - y0) / (y1 - y0) * (x1 - x0), np.inf)
        at.sort(axis=1)
        # per row, the crossings in pairs; pixel c is inside where a <= c + 0.5 < b
        fill = np.zeros((height, width + 1), np.int32)
        for row in np.flatnonzero(crosses.any(axis=1)):
            xs = at[row][np.isfinite(at[row])]
            starts = np.clip(np.ceil(xs[0::2] - 0.5), 0, width).astype(int)
            ends = np.clip(np.ceil(xs[1::2] - 0.5), 0, width).astype(int)
            np.add.at(fill[row], starts, 1)
            np.add.at(fill[row], ends, -1)
        mask |= np.cumsum(fill, axis=1)[:, :width] > 0
    return mask


# ------------------------------------------------------------------------------------- loading

@dataclass
class LabelledImages:
    """Scenes to score against, each with the name it is reported by, and what loading noticed."""
    scenes: list[InstanceScene]
    names: list[str]
    notes: list[str] = field(default_factory=list)


def load_labelled(path: Path, image_folder: Optional[Path] = None) -> LabelledImages:
    """Labelled images from a COCO instances JSON file (images under ``image_folder``, by default
    the file's own folder) or from a folder of this package's scenes (NNNN.jpg, NNNN_inst.png,
    NNNN.json, as in quickseg_ros/data/tote_scenes and rendered_dev/clutter)."""
    path = Path(path)
    if path.is_dir():
        if image_folder is not None:
            raise AnnotationError("a scene folder holds its own images: give no image folder with it")
        try:
            scenes = load_rendered_clutter(path)
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise AnnotationError(f"cannot read the scenes in '{path}': {error}") from None
        if not scenes:
            raise AnnotationError(f"'{path}' holds no scenes (NNNN.json with NNNN.jpg and NNNN_inst.png), "
                                  "and is not a COCO JSON file")
        names = sorted(p.stem for p in path.glob("[0-9][0-9][0-9][0-9].json"))
        for name, scene in zip(names, scenes):  # labels as the server gives them
            try:
                scene.instance_items = {k: normalise_label(v) for k, v in scene.instance_items.items()}
            except LabelError as error:
                raise AnnotationError(f"{name}.json: an item's name cannot be an item's label: {error}") from None
        return LabelledImages(scenes, names)
    return load_coco(path, image_folder)


def load_coco(path: Path, image_folder: Optional[Path] = None) -> LabelledImages:
    """COCO instances JSON (``images``, ``categories``, ``annotations``) as scenes. A category's
    name is the item's label, normalised as teach_item normalises it ("Duct Tape" is duct_tape).
    A mask is a polygon list or RLE (a list of runs or the compressed string); ``iscrowd`` is not
    read, since CVAT writes every brush mask as a crowd RLE. Where masks overlap, the annotation
    later in the file takes the pixel (a note counts them). An image with no annotation is a tote
    holding none of the items."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as error:
        raise AnnotationError(f"cannot read '{path}': {error.strerror or error}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise AnnotationError(f"'{path}' is not COCO JSON: {error}") from None
    if not isinstance(data, dict) or not all(isinstance(data.get(k), list) for k in ("images", "categories")):
        raise AnnotationError(f"'{path}' is not COCO instances JSON: it needs lists 'images' and 'categories'")
    folder = Path(image_folder) if image_folder is not None else path.parent
    notes: list[str] = []
    labels: dict[int, str] = {}
    for category in data["categories"]:
        where = f"category {category.get('id')!r}" if isinstance(category, dict) else "a category"
        if not isinstance(category, dict) or not isinstance(category.get("id"), int):
            raise AnnotationError(f"{where}: a category needs an integer 'id' and a 'name'")
        try:
            label = normalise_label(category.get("name", ""))
        except LabelError as error:
            raise AnnotationError(f"{where}: its name cannot be an item's label: {error}") from None
        if label in labels.values():
            notes.append(f"categories {[c for c, v in labels.items() if v == label][0]} and {category['id']} "
                         f"are both '{label}': scored as one item")
        labels[category["id"]] = label
    images: dict[int, dict] = {}
    for entry in data["images"]:
        if not isinstance(entry, dict) or not isinstance(entry.get("id"), int):
            raise AnnotationError("an image entry needs an integer 'id' and a 'file_name'")
        if entry["id"] in images:
            raise AnnotationError(f"image id {entry['id']} is given twice")
        images[entry["id"]] = entry
    # per image, painted as its annotations come: its pixels, instance labels, the pixels already
    # taken, and each instance's item (masks are not kept: a few hundred images would fill RAM)
    painted: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, str]]] = {}
    overlapping = 0
    for annotation in data.get("annotations", []):
        where = f"annotation {annotation.get('id')!r}" if isinstance(annotation, dict) else "an annotation"
        if not isinstance(annotation, dict):
            raise AnnotationError(f"{where} is not an object")
        image_id, category_id = annotation.get("image_id"), annotation.get("category_id")
        if image_id not in images:
            raise AnnotationError(f"{where}: image_id {image_id!r} is not among the images")
        if category_id not in labels:
            raise AnnotationError(f"{where}: category_id {category_id!r} is not among the categories")
        if image_id not in painted:
            image = _read_image(folder, images[image_id])
            painted[image_id] = (image, np.zeros(image.shape[:2], np.uint16), np.zeros(image.shape[:2], bool), {})
        image, instance_labels, covered, items = painted[image_id]
        mask = _annotation_mask(annotation.get("segmentation"), *image.shape[:2], where)
        if not mask.any():
            notes.append(f"{where} ({labels[category_id]}) covers no pixel: left out")
            continue
        if len(items) == np.iinfo(np.uint16).max:
            raise AnnotationError(f"{where}: image {image_id} holds more than 65535 annotations")
        overlapping += int(np.count_nonzero(covered & mask))
        covered |= mask
        items[len(items) + 1] = labels[category_id]
        instance_labels[mask] = len(items)
    scenes, names = [], []
    for image_id, entry in images.items():
        if image_id not in painted:  # a tote holding none of the items
            image = _read_image(folder, entry)
            painted[image_id] = (image, np.zeros(image.shape[:2], np.uint16), None, {})
        image, instance_labels, _, items = painted.pop(image_id)
        kept = set(np.unique(instance_labels).tolist()) - {0}
        hidden = sorted(set(items) - kept)
        if hidden:
            notes.append(f"{entry['file_name']}: {len(hidden)} annotation(s) wholly under later ones: left out")
        scenes.append(InstanceScene(image, instance_labels, {k: v for k, v in items.items() if k in kept}))
        names.append(str(entry["file_name"]))
    if overlapping:
        notes.append(f"{overlapping} pixel(s) lie in more than one annotation: each went to the later one")
    if not scenes:
        raise AnnotationError(f"'{path}' lists no images")
    return LabelledImages(scenes, names, notes)


def _read_image(folder: Path, entry: dict) -> np.ndarray:
    where = f"image {entry['id']}"
    try:
        image_path = file_in_folder(folder, entry.get("file_name"), where)
    except ValueError as error:
        raise AnnotationError(str(error)) from None
    if not image_path.is_file():
        raise AnnotationError(f"{where}: '{image_path}' is not a file (give the images' folder)")
    try:
        image = read_rgb(image_path)
    except (OSError, ValueError) as error:
        raise AnnotationError(f"{where}: cannot read '{image_path}' as an image: {error}") from None
    size = entry.get("width"), entry.get("height")
    if all(isinstance(s, int) for s in size) and size != (image.shape[1], image.shape[0]):
        raise AnnotationError(f"{where}: '{image_path}' is {image.shape[1]}x{image.shape[0]}, "
                              f"the labels say {size[0]}x{size[1]}")
    return image


def _annotation_mask(segmentation, height: int, width: int, where: str) -> np.ndarray:
    if isinstance(segmentation, dict):
        size = segmentation.get("size")
        if list(size or []) != [height, width]:
            raise AnnotationError(f"{where}: its RLE is of size {size}, the image is [{height}, {width}]")
        try:
            return decode_rle(segmentation.get("counts"), height, width)
        except ValueError as error:
            raise AnnotationError(f"{where}: {error}") from None
    if isinstance(segmentation, list) and segmentation:
        for polygon in segmentation:
            if (not isinstance(polygon, list) or len(polygon) < 6 or len(polygon) % 2
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                               for v in polygon)):
                raise AnnotationError(f"{where}: a polygon must be a flat list of at least 3 x, y pairs of numbers")
        return polygon_mask(segmentation, height, width)
    raise AnnotationError(f"{where}: it has no mask (segmentation is {type(segmentation).__name__}"
                          f"{' and empty' if segmentation == [] else ''}); scoring needs each instance's mask")


# ------------------------------------------------------------------------------------- scoring

@dataclass(frozen=True)
class ServedInstance:
    """One instance of a served answer: its item's label, score, instance id and pick point."""
    label: str
    score: float
    instance_id: int
    pick: tuple[int, int]


# each pixel of an error picture: what the answer made of it
ERROR_KINDS = ("background", "right item", "item missed", "false item", "another item")
ERROR_COLOURS = np.array([[0, 0, 0], [40, 200, 40], [40, 90, 255], [255, 210, 0], [230, 30, 30]], np.uint8)


def error_codes(truth: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """Per pixel, the index into ERROR_KINDS of an answer's label ids against the true ones
    (0 = background in both, the same id = the same item)."""
    codes = np.where(truth == predicted, np.where(truth > 0, 1, 0), 4).astype(np.uint8)
    codes[(truth > 0) & (predicted == 0)] = 2
    codes[(truth == 0) & (predicted > 0)] = 3
    return codes


class AnswerScores:
    """The server's answers scored against exact instance masks, by item name, one image at a
    time (only a scene's summary is kept, so a thousand images cost no more memory than one)."""

    def __init__(self):
        self.names = [""]  # label index -> item label; 0 = background
        self.confusion = Confusion(1)  # true label index x answered label index, pixels
        self.matches: dict[str, dict] = {"mask": {}, "box": {}}  # kind -> label -> [(score, hit)]
        self.truths: dict[str, int] = {}  # label -> true instances
        self.picks: dict[str, dict[str, int]] = {}  # label -> outcome -> count
        self.images: list[dict] = []  # per image: name, its items' mIoU, wrong pixels, times
        self.refused: list[tuple[str, str]] = []

    def _index(self, label: str) -> int:
        if label not in self.names:
            self.names.append(label)
            grown = Confusion(len(self.names))
            grown.matrix[:-1, :-1] = self.confusion.matrix
            self.confusion = grown
        return self.names.index(label)

    def label_maps(self, scene: InstanceScene, instance_labels: np.ndarray,
                   instances: Sequence[ServedInstance]) -> tuple[np.ndarray, np.ndarray]:
        """The truth's and the answer's label index per pixel."""
        truth_lut = np.zeros(int(scene.instance_labels.max()) + 1, np.int64)
        for instance_id, item in scene.instance_items.items():
            if instance_id < len(truth_lut):  # an instance with no pixel left has none to map
                truth_lut[instance_id] = self._index(item)
        answer_lut = np.zeros(max([int(instance_labels.max())] + [i.instance_id for i in instances]) + 1, np.int64)
        for instance in instances:
            answer_lut[instance.instance_id] = self._index(instance.label)
        return truth_lut[scene.instance_labels], answer_lut[instance_labels]

    def add(self, name: str, scene: InstanceScene, instance_labels: np.ndarray,
            instances: Sequence[ServedInstance], round_trip_ms: float = float("nan"),
            inference_ms: float = float("nan")) -> np.ndarray:
        """Score one answer (its instance label image at the scene's size, and its instances by
        descending score); returns the error codes per pixel (ERROR_KINDS) for a picture."""
        if instance_labels.shape != scene.instance_labels.shape:
            raise ValueError(f"{name}: the answer's labels are {instance_labels.shape[1]}x{instance_labels.shape[0]}, "
                             f"the image {scene.instance_labels.shape[1]}x{scene.instance_labels.shape[0]}")
        truth, answer = self.label_maps(scene, instance_labels, instances)
        scene_confusion = Confusion(len(self.names))
        scene_confusion.add(truth, answer)
        self.confusion.matrix += scene_confusion.matrix
        present = sorted(set(np.unique(truth).tolist()) - {0})
        truth_masks = scene.item_masks()
        for item, item_masks in truth_masks.items():
            self.truths[item] = self.truths.get(item, 0) + len(item_masks)
        predictions = [(i.label, i.score, instance_labels == i.instance_id) for i in instances]
        for kind, hits in match_at_50(truth_masks, predictions).items():
            for label, score, hit in hits:
                self.matches[kind].setdefault(label, []).append((score, hit))
        for item, _ in asked_items(scene):
            best = next((i for i in instances if i.label == item), None)  # the answer is by descending score
            outcome = pick_outcome(scene, item, None if best is None else best.pick)
            counts = self.picks.setdefault(item, dict.fromkeys(PICK_OUTCOMES, 0))
            counts[outcome] += 1
        codes = error_codes(truth, answer)
        self.images.append({"name": name, "miou": scene_confusion.mean_iou(present),
                            "wrong_percent": 100.0 * float(np.count_nonzero(codes > 1)) / codes.size,
                            "instances": len(instances), "round_trip_ms": round_trip_ms, "inference_ms": inference_ms})
        return codes

    def refuse(self, name: str, reason: str) -> None:
        self.refused.append((name, reason))

    def summary(self) -> dict:
        """Everything scored, as plain numbers (percent) for a report or a JSON file."""
        matrix = self.confusion.matrix
        ious = self.confusion.iou()
        truth_pixels = matrix.sum(1)
        taught = [k for k in range(1, len(self.names)) if truth_pixels[k] > 0]
        items = {}
        for k in taught:
            label = self.names[k]
            picks = self.picks.get(label, dict.fromkeys(PICK_OUTCOMES, 0))
            items[label] = {"iou": 100.0 * float(ious[k]), "true_pixels": int(truth_pixels[k]),
                            "answered_pixels": int(matrix[:, k].sum()),
                            "true_instances": self.truths.get(label, 0),
                            "mask_ap50": 100.0 * ap_from_matches(self.matches["mask"].get(label, []),
                                                                 self.truths.get(label, 0)),
                            "box_ap50": 100.0 * ap_from_matches(self.matches["box"].get(label, []),
                                                                self.truths.get(label, 0)),
                            "picks": picks,
                            "taken_for": {self.names[j] or "background": int(matrix[k, j])
                                          for j in np.argsort(-matrix[k]) if j != k and matrix[k, j] > 0}}
        picks = dict.fromkeys(PICK_OUTCOMES, 0)
        for counts in self.picks.values():
            for outcome, count in counts.items():
                picks[outcome] += count
        asked = sum(picks.values())
        items_px = matrix[1:].sum() if len(matrix) > 1 else 0
        wrong = matrix.sum() - np.trace(matrix)
        split = {"item missed": int(matrix[1:, 0].sum()), "false item": int(matrix[0, 1:].sum()),
                 "another item": int(wrong - matrix[1:, 0].sum() - matrix[0, 1:].sum())}
        times = {key: [i[key] for i in self.images if math.isfinite(i[key])]
                 for key in ("round_trip_ms", "inference_ms")}
        return {
            "images": len(self.images), "refused": [{"image": n, "reason": r} for n, r in self.refused],
            "miou": float(np.mean([items[label]["iou"] for label in items])) if items else float("nan"),
            "mask_ap50": _mean([i["mask_ap50"] for i in items.values()]),
            "box_ap50": _mean([i["box_ap50"] for i in items.values()]),
            "picks": picks, "picks_asked": asked,
            "pick_on_item_percent": 100.0 * picks["on the item"] / asked if asked else float("nan"),
            "wrong_pixel_percent": 100.0 * wrong / matrix.sum() if matrix.sum() else float("nan"),
            "item_pixel_percent": 100.0 * items_px / matrix.sum() if matrix.sum() else float("nan"),
            "wrong_pixels": {kind: 100.0 * n / wrong if wrong else 0.0 for kind, n in split.items()},
            "items": items,
            "answered_not_labelled": {self.names[k]: int(matrix[:, k].sum()) for k in range(1, len(self.names))
                                      if truth_pixels[k] == 0 and matrix[:, k].sum() > 0},
            "times_ms": {key: {"p50": _percentile(values, 50), "p90": _percentile(values, 90),
                               "max": max(values) if values else float("nan")} for key, values in times.items()},
            "per_image": self.images,
        }


def strict_json(value):
    """``value`` with every NaN or infinity as None, for JSON that every reader takes (NaN is not
    JSON: jq and most parsers outside Python refuse it)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    return value


def _mean(values) -> float:
    values = [v for v in values if math.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def _percentile(values, q) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def error_picture(image: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """The image with each pixel's error kind tinted (ERROR_COLOURS; the background greyed)."""
    grey = cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    tinted = (0.4 * grey + 0.6 * ERROR_COLOURS[codes]).astype(np.uint8)
    out = np.where(codes[..., None] > 0, tinted, (0.6 * grey).astype(np.uint8))
    y = 16
    for kind, colour in zip(ERROR_KINDS[1:], ERROR_COLOURS[1:]):
        cv2.rectangle(out, (6, y - 10), (16, y), tuple(int(c) for c in colour), -1)
        cv2.putText(out, kind, (22, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        y += 16
    return np.ascontiguousarray(out)


def report_markdown(summary: dict, source: str, server: str) -> str:
    """The summary as the markdown report quickseg_score writes (score.md)."""
    def number(value, digits=1):
        return "-" if not math.isfinite(value) else f"{value:.{digits}f}"

    lines = [f"# quickseg_score: {source}", "", f"{summary['images']} image(s) answered by {server}"
             + (f", {len(summary['refused'])} refused" if summary["refused"] else "") + ".", "",
             f"- **mIoU {number(summary['miou'])}** over the {len(summary['items'])} labelled item(s); "
             f"mask AP50 {number(summary['mask_ap50'])}, box AP50 {number(summary['box_ap50'])}",
             f"- picks: of {summary['picks_asked']} item(s) asked for (each item in each image whose largest "
             f"instance shows 80 pixels or more), the best instance's pick point lands "
             + ", ".join(f"{o} {number(100.0 * n / summary['picks_asked']) if summary['picks_asked'] else '-'} %"
                         for o, n in summary["picks"].items()),
             f"- pixels answered wrong: {number(summary['wrong_pixel_percent'])} % of all; of those "
             + ", ".join(f"{kind} {number(share)} %" for kind, share in summary["wrong_pixels"].items()),
             f"- time per image: round trip {number(summary['times_ms']['round_trip_ms']['p50'], 0)} ms p50, "
             f"{number(summary['times_ms']['round_trip_ms']['p90'], 0)} p90; the server's own "
             f"{number(summary['times_ms']['inference_ms']['p50'], 0)} ms p50", "",
             "| item | IoU | mask AP50 | box AP50 | true instances | pick on the item | most taken for |",
             "|---|---|---|---|---|---|---|"]
    for label, item in sorted(summary["items"].items(), key=lambda kv: kv[1]["iou"]):
        asked = sum(item["picks"].values())
        on = f"{item['picks']['on the item']} / {asked}" if asked else "-"
        taken = next(iter(item["taken_for"].items()), None)
        taken_for = "-" if taken is None else f"{taken[0]} ({100.0 * taken[1] / item['true_pixels']:.0f} %)"
        lines.append(f"| {label} | {number(item['iou'])} | {number(item['mask_ap50'])} | {number(item['box_ap50'])} "
                     f"| {item['true_instances']} | {on} | {taken_for} |")
    if summary["answered_not_labelled"]:
        lines += ["", "Answered but labelled in no image (false items; not in the mIoU): "
                  + ", ".join(f"{label} ({pixels} px)" for label, pixels in summary["answered_not_labelled"].items())]
    if summary["refused"]:
        lines += ["", "Refused by the server:"] + [f"- {r['image']}: {r['reason']}" for r in summary["refused"]]
    worst = sorted(summary["per_image"], key=lambda i: -i["wrong_percent"])[:10]
    if worst:
        lines += ["", "Images with the most pixels answered wrong:", "", "| image | wrong pixels % | its items' mIoU |"
                  " instances answered |", "|---|---|---|---|"]
        lines += [f"| {i['name']} | {number(i['wrong_percent'])} | {number(i['miou'])} | {i['instances']} |"
                  for i in worst]
    return "\n".join(lines) + "\n"
