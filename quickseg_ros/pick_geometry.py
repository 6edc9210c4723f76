"""Each instance's pick in 3D, from a depth image registered to the colour image. Plain Python.

The pick pixel (instance_detection.pick_point) says where on the image a suction cup should go;
an arm needs that point in metres and the direction to approach it from. One depth pixel gives
a point, but a depth camera's pixel is noisy, often missing on shiny or dark print, and wrong at
an item's edge (the mixed depths of two surfaces). So the depth of the instance's own pixels
round the pick, the seat a cup would press on, is fitted with a plane; the pick is where the
pick pixel's ray meets that plane and the approach is against its normal. The fit drops the
points far off the plane (a neighbour's surface leaking in through a loose mask, a depth
edge) and says how flat the rest is, so a planner can refuse a crumpled bag. Numbers:
bench/results/pick_3d.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import cv2
import numpy as np

# units per metre of each depth encoding (REP 118: 16UC1 in millimetres, 32FC1 in metres)
DEPTH_UNITS = {"16UC1": 1000.0, "mono16": 1000.0, "32FC1": 1.0}
# the fewest valid depth points a plane is fitted to, and the most (evenly thinned beyond it)
MIN_POINTS = 12
MAX_POINTS = 1000
# the seat's radius in pixels when the clearance is smaller (a thin item): its own pixels within it
MIN_SEAT_RADIUS_PX = 4.0
# points farther from the plane than this many robust standard deviations are dropped, but never
# those within OUTLIER_FLOOR_M (a flat seat's noise would otherwise cut its own points)
OUTLIER_SIGMAS = 3.0
OUTLIER_FLOOR_M = 0.002
# planes of three points tried for the robust start, and the points each is judged on: with a
# third of the seat off the plane, a triple is all on it with odds (2/3)^3, and 64 triples all
# miss it about once in 6 billion
HYPOTHESES = 64
JUDGED_POINTS = 256


class DepthError(ValueError):
    """A depth image or camera model that cannot be used; the message says why."""


def depth_in_metres(depth: np.ndarray, encoding: str) -> np.ndarray:
    """float32 metres of a depth image (16UC1 / mono16 millimetres, 32FC1 metres), NaN where it
    has no depth (0, NaN, infinite or negative, as depth cameras mark holes)."""
    if encoding not in DEPTH_UNITS:
        raise DepthError(f"depth encoding '{encoding}' is neither 16UC1 (millimetres) nor 32FC1 (metres)")
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise DepthError(f"a depth image has one channel, this one has shape {depth.shape}")
    metres = depth.astype(np.float32) / np.float32(DEPTH_UNITS[encoding])
    metres[~(np.isfinite(metres) & (metres > 0))] = np.nan
    return metres


@dataclass(frozen=True)
class PinholeCamera:
    """The colour camera's intrinsics (a CameraInfo's K and D), which the depth is registered to."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()  # OpenCV's order (k1, k2, p1, p2[, k3...]); empty = none

    @classmethod
    def from_camera_info(cls, width: int, height: int, k: Sequence[float], d: Sequence[float] = (),
                         distortion_model: str = "plumb_bob") -> "PinholeCamera":
        """From a sensor_msgs/CameraInfo's fields; DepthError for an uncalibrated camera (K = 0)."""
        k = [float(v) for v in k]
        if len(k) != 9:
            raise DepthError(f"camera K has {len(k)} values, expected 9")
        fx, fy, cx, cy = k[0], k[4], k[2], k[5]
        if not all(np.isfinite(k)) or fx <= 0 or fy <= 0:
            raise DepthError("the camera is not calibrated (its K has no positive focal length): give the camera "
                             "driver a camera_info_file")
        if int(width) <= 0 or int(height) <= 0:
            raise DepthError(f"camera_info has no size ({width}x{height})")
        d = tuple(float(v) for v in d)
        if any(d) and distortion_model not in ("plumb_bob", "rational_polynomial"):
            raise DepthError(f"distortion model '{distortion_model}' is not supported (plumb_bob, "
                             f"rational_polynomial)")
        return cls(int(width), int(height), fx, fy, cx, cy, d if any(d) else ())

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    def rays(self, columns: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """(N, 3) directions (x/z, y/z, 1) of the rays through pixel centres, undistorted."""
        columns, rows = np.asarray(columns, np.float64).ravel(), np.asarray(rows, np.float64).ravel()
        if not self.distortion:
            return np.stack([(columns - self.cx) / self.fx, (rows - self.cy) / self.fy, np.ones_like(columns)], 1)
        points = np.stack([columns, rows], 1).reshape(-1, 1, 2)
        normalised = cv2.undistortPoints(points, self.matrix, np.array(self.distortion, np.float64)).reshape(-1, 2)
        return np.concatenate([normalised, np.ones((len(normalised), 1))], 1)


def check_registered(depth: np.ndarray, camera: PinholeCamera, image_size: tuple[int, int]) -> None:
    """DepthError unless the depth image and the camera model are both of the colour image's
    size (w, h): depth is read at the colour image's pixels, so it must be registered to it."""
    width, height = image_size
    if depth.shape != (height, width):
        raise DepthError(f"depth image is {depth.shape[1]}x{depth.shape[0]}, the colour image {width}x{height}: "
                         f"depth must be registered to the colour image (a depth camera's aligned_depth_to_color)")
    if (camera.width, camera.height) != (width, height):
        raise DepthError(f"camera_info is for {camera.width}x{camera.height} images, the colour image is "
                         f"{width}x{height}")


@dataclass(frozen=True)
class SurfacePick:
    """The pick on the item's surface, in the camera's optical frame (x right, y down, z forward)."""

    position: tuple[float, float, float]  # metres
    normal: tuple[float, float, float]  # unit, pointing from the surface towards the camera
    clearance_m: float  # the pick's clearance in metres at its depth: a lower bound on a tilted surface
    flatness_m: float  # RMS distance of the seat's kept depth points to the plane
    points: int  # depth points the plane was fitted to


def fit_plane(rays: np.ndarray, depth: np.ndarray) -> Optional[np.ndarray]:
    """The least-squares plane of depth points: ``rays`` (N, 3) their rays (x/z, y/z, 1),
    ``depth`` (N,) their z. A plane w.p = 1 has 1 / z = w.ray, linear in the ray, so it is fitted
    to the inverse depth: a stereo camera's error is in its disparity, which is proportional to
    1 / z and constant in size, so this is the fit its noise asks for. An orthogonal fit (the
    smallest axis of the points' spread) is not: a depth camera's noise lies along the rays, and on
    a seat a few times wider than that noise the smallest axis turns steep. Returns w, or None
    where the rays do not span a plane."""
    solution, _, rank, _ = np.linalg.lstsq(rays, 1.0 / depth, rcond=None)
    return solution if rank == 3 else None


def depth_residuals(planes: np.ndarray, rays: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Each point's depth minus the plane's along its ray (metres; infinite where the ray misses
    it). ``planes``: one w (3,), giving (N,), or several as columns (3, K), giving (N, K)."""
    inverse = rays @ planes
    with np.errstate(divide="ignore"):
        return np.where(inverse > 0, depth.reshape((-1,) + (1,) * (inverse.ndim - 1)) - 1.0 / inverse, np.inf)


def robust_plane(rays: np.ndarray, depth: np.ndarray, hypotheses: int = HYPOTHESES,
                 rounds: int = 3) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """The plane most of the depth points lie on: (w of fit_plane, the points kept on it as a
    mask), or None when fewer than MIN_POINTS are left. A least-median-of-squares start (the
    plane of three points, of ``hypotheses`` triples drawn with a fixed seed, whose median depth
    residual is least) holds while under half the points lie elsewhere, with no threshold to
    guess; then least squares, each round dropping the points beyond OUTLIER_SIGMAS robust
    deviations (never those within OUTLIER_FLOOR_M)."""
    count = len(depth)
    if count < MIN_POINTS:
        return None
    rng = np.random.default_rng(0)
    triples = rng.integers(0, count, (hypotheses, 3))
    matrices = rays[triples]
    usable = np.abs(np.linalg.det(matrices)) > 1e-12  # not three points on one line of the image
    kept = np.ones(count, bool)
    if usable.any():
        planes = np.linalg.solve(matrices[usable], (1.0 / depth[triples[usable]])[..., None])[..., 0]
        judged = np.arange(count) if count <= JUDGED_POINTS else rng.choice(count, JUDGED_POINTS, replace=False)
        residuals = np.abs(depth_residuals(planes.T, rays[judged], depth[judged]))
        best = planes[int(np.argmin(np.median(residuals, axis=0)))]
        distance = np.abs(depth_residuals(best, rays, depth))
        kept = distance <= max(OUTLIER_SIGMAS * 1.4826 * float(np.median(distance)), OUTLIER_FLOOR_M)
    for _ in range(rounds + 1):
        if kept.sum() < MIN_POINTS:
            return None
        plane = fit_plane(rays[kept], depth[kept])
        if plane is None:
            return None
        residual = depth_residuals(plane, rays, depth)
        spread = 1.4826 * float(np.median(np.abs(residual[kept] - np.median(residual[kept]))))
        inside = np.abs(residual) <= max(OUTLIER_SIGMAS * spread, OUTLIER_FLOOR_M)
        if (inside == kept).all():
            return plane, kept
        kept = inside
    if kept.sum() < MIN_POINTS:  # still dropping points after the last round: the plane of those kept
        return None
    plane = fit_plane(rays[kept], depth[kept])
    return None if plane is None else (plane, kept)


def seat_pixels(instance_labels: np.ndarray, instance_id: int, pick: tuple[int, int],
                clearance_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows, columns) of an instance's seat: its own pixels nearer the pick than its clearance
    (or MIN_SEAT_RADIUS_PX). The clearance is a distance between pixel centres, the root of a
    whole number, so the disc is taken on that number: OpenCV's float distances differ in their
    last bits from call to call, and a ring of pixels at exactly the clearance came and went."""
    column, row = int(pick[0]), int(pick[1])
    limit = max(round(float(clearance_px) ** 2), MIN_SEAT_RADIUS_PX ** 2)  # squared pixels, exact
    reach = int(np.ceil(np.sqrt(limit)))
    height, width = instance_labels.shape
    x0, x1 = max(0, column - reach), min(width, column + reach + 1)
    y0, y1 = max(0, row - reach), min(height, row + reach + 1)
    rows, columns = np.mgrid[y0:y1, x0:x1]
    seat = ((rows - row) ** 2 + (columns - column) ** 2 < limit) & (instance_labels[y0:y1, x0:x1] == instance_id)
    return rows[seat], columns[seat]


def surface_pick(depth_m: np.ndarray, instance_labels: np.ndarray, instance_id: int, pick: tuple[int, int],
                 clearance_px: float, camera: PinholeCamera) -> tuple[Optional[SurfacePick], str]:
    """The 3D pick of one instance: ``depth_m`` (float32 metres, NaN = none, registered to the
    colour image), ``instance_labels`` (the detection's), the instance's pick pixel and its
    clearance. The seat is the instance's own pixels within max(clearance, MIN_SEAT_RADIUS_PX)
    of the pick. Returns (the pick, "") or (None, the reason: too few depth points, the surface
    seen edge-on)."""
    column, row = int(pick[0]), int(pick[1])
    rows, columns = seat_pixels(instance_labels, instance_id, pick, clearance_px)
    depth = depth_m[rows, columns]
    valid = np.isfinite(depth)
    rows, columns, depth = rows[valid], columns[valid], depth[valid]
    if len(depth) < MIN_POINTS:
        return None, f"{len(depth)} depth point(s) on its seat, fewer than {MIN_POINTS}"
    if len(depth) > MAX_POINTS:  # evenly thinned: the fit's cost stays flat on a large seat
        every = np.linspace(0, len(depth) - 1, MAX_POINTS).astype(int)
        rows, columns, depth = rows[every], columns[every], depth[every]
    rays = camera.rays(columns, rows)
    found = robust_plane(rays, depth.astype(np.float64))
    if found is None:
        return None, f"fewer than {MIN_POINTS} depth points lie on one plane"
    plane, kept = found
    normal, offset = -plane / np.linalg.norm(plane), 1.0 / np.linalg.norm(plane)  # normal.p = -offset
    ray = camera.rays(np.array([column]), np.array([row]))[0]
    facing = float(-(normal @ ray)) / float(np.linalg.norm(ray))
    if facing < 0.1:  # within 6 degrees of edge-on: the ray's meeting point is ill-defined
        return None, "its surface is seen edge-on"
    position = ray / float(plane @ ray)
    points = rays[kept] * depth[kept, None]
    flatness = float(np.sqrt(np.mean((points @ normal + offset) ** 2)))
    clearance_m = float(clearance_px) * float(position[2]) / ((camera.fx + camera.fy) / 2)
    return SurfacePick(tuple(float(v) for v in position), tuple(float(v) for v in normal), clearance_m,
                       flatness, int(kept.sum())), ""


def surface_picks(instances, instance_labels: np.ndarray, depth_m: np.ndarray,
                  camera: PinholeCamera) -> list[tuple[Optional[SurfacePick], str]]:
    """surface_pick for every instance of a detection (instance_detection.DetectedInstance:
    instance_id, pick, pick_clearance), in their order."""
    return [surface_pick(depth_m, instance_labels, found.instance_id, found.pick, found.pick_clearance, camera)
            for found in instances]


def approach_orientation(normal: Sequence[float]) -> tuple[float, float, float, float]:
    """A quaternion (x, y, z, w) for a suction tool at the pick: its z axis along -``normal``
    (into the surface, the approach), its x axis the camera's x laid onto the surface (the
    camera's y where x is nearly along the normal), y completing a right-handed frame."""
    approach = -np.asarray(normal, np.float64) / np.linalg.norm(normal)
    across = np.array([1.0, 0.0, 0.0]) if abs(approach[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x_axis = across - (across @ approach) * approach
    x_axis /= np.linalg.norm(x_axis)
    rotation = np.stack([x_axis, np.cross(approach, x_axis), approach], axis=1)  # columns: the tool's axes
    return _quaternion(rotation)


def _quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method: the largest of the four first)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > max(m[0, 0], m[1, 1], m[2, 2]):
        s = 2.0 * np.sqrt(1.0 + trace)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
    return tuple(float(v) for v in q)
