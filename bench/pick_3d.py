"""The pick in 3D: how close the detection server's 3D pick comes to the item's surface, with a
depth camera's noise, holes and mixed edge pixels, against the obvious ways of reading depth.

    python bench/pick_3d.py [--cells rendered_tote,novel_clutter] [--retrain] [--images 10000]

The test scenes have no depth, so each is given one made up from what is known of it, the same
for every method:
- the rendered tote: each instance's top face as a plane, from the scene's camera pose and the
  item's pose (its up axis, at its smallest extent above its origin), the tote's floor beneath;
- the novel piles: each item a plane tilted up to 20 degrees, stacked in the order they were
  dropped (1-5 cm above the last), over a floor 0.75 m from the camera.

Each visible pixel takes its true instance's plane. On top of that, as a stereo depth camera
sees it (two levels: sigma 1.5 and 5 mm at 0.75 m, growing with the square of the depth):
Gaussian noise, mixed depths on a pixel either side of each step of more than 1 cm, holes in a
band along those steps, 5 % of pixels missing at random and a few missing blobs (dark or shiny
print), then millimetres (16UC1).

Each test set's child (bench/pick_points.py's, kept under reports/bench_pick/) detects as the
server does, and every item asked for is picked at the best instance's pick point, as there.
Three ways to get that pick in 3D are scored against the true surface under the pick pixel
(whatever item or floor lies there: what the cup meets):
- the depth at the pick pixel (the nearest valid pixel within 2), the normal of the 5x5 pixels
  round it (a plane fitted by least squares, whatever instance they belong to);
- a least-squares plane of the seat (the instance's own pixels within its clearance);
- the server's: that plane fitted robustly (pick_geometry.surface_pick).
Also on the true masks, to show the depth's share of the error apart from the masks'. Writes
bench/results/pick_3d.md and .json, and pick_3d_<test set>.png.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import child_learning as bench  # noqa: E402
import pick_points  # noqa: E402
from novel_clutter import make_scenes  # noqa: E402

from quickseg_ros.child_eval import InstanceScene, asked_items, load_rendered_clutter  # noqa: E402
from quickseg_ros.fusion import mask_box  # noqa: E402
from quickseg_ros.instance_detection import InstanceDetector, pick_point  # noqa: E402
from quickseg_ros.networks import cpu_model_name  # noqa: E402
from quickseg_ros.pick_geometry import (MIN_POINTS, PinholeCamera, depth_in_metres, fit_plane,  # noqa: E402
                                        seat_pixels, surface_pick)

METHODS = ("the pick pixel's depth, 5x5 normal", "least-squares plane of the seat",
           "robust plane of the seat (the server's)")
NOISE_SIGMA_MM = {"sigma 1.5 mm": 1.5, "sigma 5 mm": 5.0}  # at 0.75 m, growing with depth squared
PILE_FLOOR_M = 0.75
STEP_M = 0.01  # a depth step larger than this is an edge: mixed pixels and holes along it
WITHIN_MM = (5, 10)
WITHIN_DEG = 10


def unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def plane_depth(camera: PinholeCamera, planes: dict[int, tuple[np.ndarray, np.ndarray]],
                labels: np.ndarray) -> np.ndarray:
    """Depth (metres) of every pixel on its label's plane (normal, point), NaN where it has none."""
    rows, columns = np.mgrid[0:labels.shape[0], 0:labels.shape[1]]
    rays = camera.rays(columns, rows).reshape(labels.shape + (3,))
    depth = np.full(labels.shape, np.nan)
    for value, (normal, point) in planes.items():
        here = labels == value
        facing = rays[here] @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            depth[here] = np.where(np.abs(facing) > 1e-6, (normal @ point) / facing, np.nan)
    depth[~(depth > 0)] = np.nan
    return depth


def tote_planes(meta: dict, extents: dict[str, list[float]]) -> tuple[PinholeCamera, dict]:
    """The scene's camera and each instance's top-face plane (and the floor's, as 0) in the
    camera's frame: the item's up axis at its smallest extent above its origin."""
    K = meta["intrinsics"]
    camera = PinholeCamera(K["width"], K["height"], K["fx"], K["fy"], K["cx"], K["cy"])
    world_to_camera = np.linalg.inv(np.array(meta["T_world_camera"]))
    rotation, shift = world_to_camera[:3, :3], world_to_camera[:3, 3]

    def in_camera(normal_w, point_w):
        normal = rotation @ normal_w
        point = rotation @ point_w + shift
        return (normal if normal @ point < 0 else -normal), point

    planes = {0: in_camera(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, meta["tote"]["inner_floor_z_m"]]))}
    for instance in meta["instances"]:
        pose = np.array(instance["T_world_item"])
        up = pose[:3, 2]
        planes[int(instance["id"])] = in_camera(up, pose[:3, 3] + min(extents[instance["item"]]) * up)
    return camera, planes


def pile_planes(scene: InstanceScene, rng) -> tuple[PinholeCamera, dict]:
    """A camera 0.75 m above the piles' floor at their scale, each item a tilted plane above the
    items dropped before it."""
    focal = scene.pixels_per_metre * PILE_FLOOR_M
    height, width = scene.instance_labels.shape
    camera = PinholeCamera(width, height, focal, focal, (width - 1) / 2, (height - 1) / 2)
    planes = {0: (np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, PILE_FLOOR_M]))}
    above = 0.0
    for value in sorted(scene.instance_items):
        above += rng.uniform(0.01, 0.05)
        rows, columns = np.nonzero(scene.instance_labels == value)
        centre = camera.rays(np.array([columns.mean()]), np.array([rows.mean()]))[0] * (PILE_FLOOR_M - above)
        tilt, turn = np.radians(rng.uniform(0, 20)), rng.uniform(0, 2 * np.pi)
        planes[value] = (unit([np.sin(tilt) * np.cos(turn), np.sin(tilt) * np.sin(turn), -np.cos(tilt)]), centre)
    return camera, planes


def as_a_depth_camera_sees_it(depth: np.ndarray, sigma_mm: float, rng) -> np.ndarray:
    """The true depth with a stereo camera's faults, in millimetres (16UC1, 0 = none)."""
    seen = depth.copy()
    seen += rng.normal(0, 1, depth.shape) * sigma_mm / 1000 * (np.nan_to_num(depth, nan=PILE_FLOOR_M) / 0.75) ** 2
    filled = np.nan_to_num(depth, nan=0.0).astype(np.float32)
    local_max = cv2.dilate(filled, np.ones((3, 3), np.uint8))
    local_min = cv2.erode(filled, np.ones((3, 3), np.uint8))
    edges = (local_max - local_min) > STEP_M
    mixed = cv2.blur(filled, (3, 3))
    seen[edges] = mixed[edges]  # a pixel on an edge averages both surfaces
    band = cv2.dilate(edges.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    seen[band & (rng.random(depth.shape) < 0.5)] = np.nan
    seen[rng.random(depth.shape) < 0.05] = np.nan
    for _ in range(int(rng.integers(3, 8))):  # dark or shiny print: no depth at all
        centre = (int(rng.integers(0, depth.shape[1])), int(rng.integers(0, depth.shape[0])))
        holes = np.zeros(depth.shape, np.uint8)
        cv2.ellipse(holes, centre, (int(rng.integers(4, 20)), int(rng.integers(4, 20))), rng.uniform(0, 180), 0, 360,
                    1, -1)
        seen[holes > 0] = np.nan
    return np.where(np.isfinite(seen), np.round(seen * 1000), 0).clip(0, 65535).astype(np.uint16)


def naive_pick(depth_m: np.ndarray, pick: tuple[int, int], camera: PinholeCamera):
    """The pick pixel's depth (the nearest valid pixel within 2) and the normal of its 5x5 pixels."""
    x, y = pick
    height, width = depth_m.shape
    best = None
    for radius in range(3):
        window = depth_m[max(0, y - radius):y + radius + 1, max(0, x - radius):x + radius + 1]
        if np.isfinite(window).any():
            rows, columns = np.nonzero(np.isfinite(window))
            nearest = np.argmin((rows + max(0, y - radius) - y) ** 2 + (columns + max(0, x - radius) - x) ** 2)
            best = float(window[rows[nearest], columns[nearest]])
            break
    if best is None:
        return None
    rows, columns = np.mgrid[max(0, y - 2):min(height, y + 3), max(0, x - 2):min(width, x + 3)]
    valid = np.isfinite(depth_m[rows, columns])
    plane = fit_plane(camera.rays(columns[valid], rows[valid]), depth_m[rows, columns][valid].astype(np.float64))
    if plane is None:
        return None
    return camera.rays(np.array([x]), np.array([y]))[0] * best, -plane / np.linalg.norm(plane)


def plain_seat_pick(depth_m, labels, instance_id, pick, clearance, camera):
    """A least-squares plane of the seat (no points dropped), met by the pick pixel's ray."""
    x, y = pick
    rows, columns = seat_pixels(labels, instance_id, pick, clearance)
    near = np.isfinite(depth_m[rows, columns])
    if near.sum() < MIN_POINTS:
        return None
    plane = fit_plane(camera.rays(columns[near], rows[near]), depth_m[rows[near], columns[near]].astype(np.float64))
    ray = camera.rays(np.array([x]), np.array([y]))[0]
    if plane is None or plane @ ray <= 0:
        return None
    return ray / (plane @ ray), -plane / np.linalg.norm(plane)


def errors(found, truth_position, truth_normal):
    if found is None:
        return None
    position, normal = found
    # signed: a normal turned away from the camera would send the tool in from behind the surface
    angle = np.degrees(np.arccos(np.clip(float(unit(normal) @ truth_normal), -1, 1)))
    return 1000 * float(np.linalg.norm(np.asarray(position) - truth_position)), float(angle)


def score_cell(name: str, detector: InstanceDetector, scenes: list[InstanceScene], geometry: list, seed: int,
               picture: bool = True) -> dict:
    """geometry: each scene's (camera, planes); ``picture``: write pick_3d_<name>.png."""
    rng = np.random.default_rng(seed)
    results = {f"{masks}/{noise}/{method}": [] for masks in ("child", "truth") for noise in NOISE_SIGMA_MM
               for method in METHODS}
    server_ms, asked, pictured = [], 0, None
    for k, (scene, (camera, planes)) in enumerate(zip(scenes, geometry)):
        true_depth = plane_depth(camera, planes, scene.instance_labels)
        detection = detector.detect(scene.image)
        depths = {noise: depth_in_metres(as_a_depth_camera_sees_it(true_depth, sigma, rng), "16UC1")
                  for noise, sigma in NOISE_SIGMA_MM.items()}
        for item, largest in asked_items(scene, detector.min_pixels):
            asked += 1
            theirs = [i for i in detection.instances if i.label == item]
            best = max(theirs, key=lambda i: i.score, default=None)
            true_mask = scene.instance_labels == largest
            box = mask_box(true_mask)
            tx, ty, tclear = pick_point(true_mask[box[1]:box[1] + box[3], box[0]:box[0] + box[2]])
            picks = {"child": None if best is None else (detection.instance_labels, best.instance_id, best.pick,
                                                         best.pick_clearance),
                     "truth": (scene.instance_labels, largest, (tx + box[0], ty + box[1]), tclear)}
            for masks, chosen in picks.items():
                if chosen is None:
                    continue  # nothing found: pick_points.md counts those
                labels, value, (x, y), clearance = chosen
                under = int(scene.instance_labels[y, x])  # what the cup meets
                normal, point = planes[under]
                ray = camera.rays(np.array([x]), np.array([y]))[0]
                truth_position = ray * (normal @ point) / (normal @ ray)
                for noise, depth in depths.items():
                    start = time.perf_counter()
                    surface, _ = surface_pick(depth, labels, value, (x, y), clearance, camera)
                    if masks == "child":
                        server_ms.append(1000 * (time.perf_counter() - start))
                    found = {METHODS[0]: naive_pick(depth, (x, y), camera),
                             METHODS[1]: plain_seat_pick(depth, labels, value, (x, y), clearance, camera),
                             METHODS[2]: None if surface is None else (surface.position, surface.normal)}
                    for method, answer in found.items():
                        results[f"{masks}/{noise}/{method}"].append(errors(answer, truth_position, normal))
        if pictured is None and detection.instances:
            pictured = (scene, detection, depths["sigma 5 mm"], camera)
        print(f"  {name}: scene {k + 1}/{len(scenes)}, {len(detection.instances)} instances", flush=True)
    if picture and pictured is not None:
        save_picture(bench.RESULTS / f"pick_3d_{name}.png", *pictured)
    return {"asked": asked, "server_ms_p50": float(np.median(server_ms)), "server_ms_max": float(np.max(server_ms)),
            "summary": {key: summarise(values) for key, values in results.items()}}


def summarise(values: list) -> dict:
    answered = [v for v in values if v is not None]
    position = np.array([v[0] for v in answered]) if answered else np.zeros(0)
    angle = np.array([v[1] for v in answered]) if answered else np.zeros(0)
    share = (lambda hits: 100.0 * hits / len(values) if values else float("nan"))
    return {"picks": len(values), "answered": len(answered),
            "position_mm_p50": float(np.median(position)) if answered else float("nan"),
            "position_mm_p90": float(np.percentile(position, 90)) if answered else float("nan"),
            **{f"within_{mm}_mm": share(int((position <= mm).sum())) for mm in WITHIN_MM},
            "normal_deg_p50": float(np.median(angle)) if answered else float("nan"),
            "normal_deg_p90": float(np.percentile(angle, 90)) if answered else float("nan"),
            f"normal_within_{WITHIN_DEG}_deg": share(int((angle <= WITHIN_DEG).sum()))}


def save_picture(path: Path, scene: InstanceScene, detection, depth_m: np.ndarray, camera: PinholeCamera) -> None:
    """The scene with each instance's 3D pick: a dot at its pick pixel and a line 4 cm along its
    normal, projected | the depth the picks were read from (sigma 5 mm), holes black."""
    left = scene.image.copy()
    for found in detection.instances:
        surface, _ = surface_pick(depth_m, detection.instance_labels, found.instance_id, found.pick,
                                  found.pick_clearance, camera)
        if surface is None:
            cv2.drawMarker(left, found.pick, (230, 30, 30), cv2.MARKER_TILTED_CROSS, 10, 2)
            continue
        tip = np.asarray(surface.position) + 0.04 * np.asarray(surface.normal)
        end = (int(round(camera.fx * tip[0] / tip[2] + camera.cx)), int(round(camera.fy * tip[1] / tip[2] + camera.cy)))
        cv2.line(left, found.pick, end, (255, 255, 0), 2, cv2.LINE_AA)
        cv2.circle(left, found.pick, 4, (40, 220, 40), -1, cv2.LINE_AA)
    valid = np.isfinite(depth_m)
    low, high = np.percentile(depth_m[valid], [1, 99])
    scaled = np.clip((np.nan_to_num(depth_m, nan=high) - low) / max(high - low, 1e-6) * 255, 0, 255).astype(np.uint8)
    right = cv2.cvtColor(cv2.applyColorMap(255 - scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    right[~valid] = 0
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.hstack([left, right]), cv2.COLOR_RGB2BGR))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="pick_3d", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    pick_points.child_arguments(parser, seed_help="the training stream's and the depth's seed")
    args = parser.parse_args(argv)
    cells = pick_points.chosen_cells(parser, args)
    rendered, novel = bench.item_lists()
    result = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": cpu_model_name(), "cells": {}}
    for name in cells:
        if name == "rendered_tote":
            folder = bench.DATA / "rendered_dev" / "clutter"
            items, scenes = sorted(rendered), load_rendered_clutter(folder)
            manifest = json.loads((bench.DATA / "rendered_dev" / "manifest.json").read_text())
            extents = {item: spec["extent_m"] for item, spec in manifest["item_preparation"].items()}
            geometry = [tote_planes(json.loads(path.read_text()), extents)
                        for path in sorted(folder.glob("[0-9][0-9][0-9][0-9].json"))]
        else:
            items, scenes = sorted(novel), make_scenes(bench.DATA, count=30)
            rng = np.random.default_rng(args.seed + 1)
            geometry = [pile_planes(scene, rng) for scene in scenes]
        detector, _, images_seen = pick_points.served_detector(name, items, scenes, args)
        result["cells"][name] = {**score_cell(name, detector, scenes, geometry, args.seed),
                                 "images_seen": images_seen}
    bench.save_results("pick_3d", result, report_lines(result))
    return 0


def report_lines(result: dict) -> list[str]:
    lines = [f"# The pick in 3D on the test scenes ({result['date']}, {result['machine']})", "",
             "Depth made up for each scene (bench/pick_3d.py's docstring: each instance a plane, from the tote's "
             "poses or stacked in the piles), seen as a stereo depth camera would (noise growing with depth "
             "squared, mixed depths and holes along the steps, 5 % of pixels and a few blobs missing, "
             "millimetres). Every item asked for is picked at its best instance's pick point, as in "
             "pick_points.md; each way of reading the pick in 3D is scored against the true surface under that "
             "pixel (what the cup meets). \"Truth\" rows: the true instance's own pick point and pixels (a perfect "
             "mask). Position error in mm, the normal's error in degrees; the shares are of the picks made.", ""]
    header = ("| test set | masks | depth noise (at 0.75 m) | how the pick is read | picks | answered | position "
              "mm p50 / p90 | " + " | ".join(f"within {mm} mm" for mm in WITHIN_MM)
              + f" | normal deg p50 / p90 | normal within {WITHIN_DEG} deg |")
    lines += [header, "|" + "---|" * (8 + len(WITHIN_MM))]
    for name, cell in result["cells"].items():
        for key, row in cell["summary"].items():
            masks, noise, method = key.split("/")
            bold = "**" if method == METHODS[2] else ""
            source = "the child" if masks == "child" else "truth"
            lines.append(f"| {name} | {source} | {noise} | {bold}{method}{bold} | "
                         f"{row['picks']} | {row['answered']} | {row['position_mm_p50']:.1f} / "
                         f"{row['position_mm_p90']:.1f} | "
                         + " | ".join(f"{row[f'within_{mm}_mm']:.1f} %" for mm in WITHIN_MM)
                         + f" | {row['normal_deg_p50']:.1f} / {row['normal_deg_p90']:.1f} | "
                         f"{row[f'normal_within_{WITHIN_DEG}_deg']:.1f} % |")
    lines += ["", "| test set | child | items asked for | the server's 3D pick, ms per instance p50 (max) |",
              "|---|---|---|---|"]
    for name, cell in result["cells"].items():
        lines.append(f"| {name} | {cell['images_seen']} images | {cell['asked']} | {cell['server_ms_p50']:.2f} "
                     f"({cell['server_ms_max']:.1f}) |")
    return lines + [""]


if __name__ == "__main__":
    sys.exit(main())
