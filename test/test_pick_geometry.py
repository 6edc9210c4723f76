"""The 3D pick: depth images in both encodings, the camera model (with distortion), and the
plane fitted to an instance's seat, against surfaces whose every point is known."""
import cv2
import numpy as np
import pytest

from quickseg_ros.image_conversion import array_to_image_msg, image_msg_to_array
from quickseg_ros.instance_detection import pick_point
from quickseg_ros.pick_geometry import (DepthError, PinholeCamera, check_registered, depth_in_metres, fit_plane,
                                        surface_pick)

W, H = 160, 120
CAMERA = PinholeCamera(W, H, 150.0, 152.0, 79.5, 59.5)


def unit(vector):
    vector = np.asarray(vector, np.float64)
    return vector / np.linalg.norm(vector)


def plane_depth(camera, normal, point, shape=(H, W)):
    """Depth (metres, z) at every pixel of the plane through ``point`` with ``normal``."""
    rows, columns = np.mgrid[0:shape[0], 0:shape[1]]
    rays = camera.rays(columns, rows)
    depth = (np.asarray(normal) @ np.asarray(point)) / (rays @ np.asarray(normal))
    return depth.reshape(shape).astype(np.float32)


def true_pick(camera, normal, point, pick):
    ray = camera.rays(np.array([pick[0]]), np.array([pick[1]]))[0]
    return ray * (np.asarray(normal) @ np.asarray(point)) / (ray @ np.asarray(normal))


def angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(unit(a), unit(b)), -1, 1))))


def disc_labels(centre=(80, 60), radius=30, value=3):
    labels = np.zeros((H, W), np.uint16)
    cv2.circle(labels, centre, radius, value, -1)
    return labels


def the_pick(labels, value):
    x, y, clearance = pick_point(labels == value)
    return (x, y), clearance


def test_depth_encodings_in_metres_with_holes_as_nan():
    millimetres = np.array([[0, 750], [1000, 65535]], np.uint16)
    np.testing.assert_array_equal(depth_in_metres(millimetres, "16UC1"),
                                  np.array([[np.nan, 0.75], [1.0, 65.535]], np.float32))
    metres = np.array([[np.nan, np.inf], [-1.0, 0.8]], np.float32)
    np.testing.assert_array_equal(depth_in_metres(metres, "32FC1"), np.array([[np.nan] * 2, [np.nan, 0.8]], np.float32))
    with pytest.raises(DepthError, match="neither 16UC1"):
        depth_in_metres(millimetres, "mono8")
    with pytest.raises(DepthError, match="one channel"):
        depth_in_metres(np.zeros((2, 2, 3), np.uint16), "16UC1")


def test_32fc1_round_trips_as_a_message():
    depth = np.array([[0.5, np.nan], [1.25, 0.0]], np.float32)
    back = image_msg_to_array(array_to_image_msg(depth, "32FC1"))
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, depth)


def test_camera_model_from_camera_info_refuses_what_it_cannot_use():
    camera = PinholeCamera.from_camera_info(640, 480, [500, 0, 320, 0, 510, 240, 0, 0, 1], [0.0] * 5)
    assert (camera.fx, camera.fy, camera.cx, camera.cy, camera.distortion) == (500, 510, 320, 240, ())
    with pytest.raises(DepthError, match="not calibrated"):
        PinholeCamera.from_camera_info(640, 480, [0.0] * 9)
    with pytest.raises(DepthError, match="9"):
        PinholeCamera.from_camera_info(640, 480, [1.0] * 4)
    with pytest.raises(DepthError, match="equidistant"):
        PinholeCamera.from_camera_info(640, 480, [500, 0, 320, 0, 510, 240, 0, 0, 1], [0.1, 0, 0, 0], "equidistant")
    with pytest.raises(DepthError, match="no size"):
        PinholeCamera.from_camera_info(0, 480, [500, 0, 320, 0, 510, 240, 0, 0, 1])


def test_rays_undistort_what_the_lens_bent():
    camera = PinholeCamera(640, 480, 500, 510, 320, 240, (-0.2, 0.05, 0.001, -0.002, 0.0))
    points = np.array([[0.1, -0.05, 0.8], [-0.2, 0.15, 0.9], [0.0, 0.0, 1.0]])
    pixels = cv2.projectPoints(points, np.zeros(3), np.zeros(3), camera.matrix,
                               np.array(camera.distortion))[0].reshape(-1, 2)
    rays = camera.rays(pixels[:, 0], pixels[:, 1])
    np.testing.assert_allclose(rays, points / points[:, 2:], atol=1e-6)


def test_check_registered_names_the_mismatch():
    check_registered(np.zeros((H, W), np.float32), CAMERA, (W, H))
    with pytest.raises(DepthError, match="registered"):
        check_registered(np.zeros((H // 2, W // 2), np.float32), CAMERA, (W, H))
    with pytest.raises(DepthError, match="camera_info is for 160x120"):
        check_registered(np.zeros((2 * H, 2 * W), np.float32), CAMERA, (2 * W, 2 * H))


@pytest.mark.parametrize("normal", [(0, 0, -1), (0.0, -0.34, -0.94), (0.3, 0.2, -0.93), (-0.5, 0.1, -0.86)])
def test_the_pick_lies_on_a_known_tilted_plane(normal):
    normal = unit(normal)
    point = np.array([0.02, -0.01, 0.8])
    labels = disc_labels(radius=16)  # a seat of fewer than MAX_POINTS pixels: every one of them is fitted
    pick, clearance = the_pick(labels, 3)
    found, reason = surface_pick(plane_depth(CAMERA, normal, point), labels, 3, pick, clearance, CAMERA)
    assert reason == ""
    np.testing.assert_allclose(found.position, true_pick(CAMERA, normal, point, pick), atol=1e-5)
    np.testing.assert_allclose(found.normal, normal, atol=1e-5)  # towards the camera, as given
    assert found.flatness_m < 1e-5
    assert found.clearance_m == pytest.approx(clearance * found.position[2] / 151.0)
    assert found.points == np.count_nonzero((np.hypot(*(np.mgrid[0:H, 0:W] - np.array(pick[::-1])[:, None, None]))
                                             < clearance) & (labels == 3))


def test_the_normal_faces_the_camera_whichever_way_the_fit_turns_it():
    point = np.array([0.0, 0.0, 0.7])
    labels = disc_labels()
    pick, clearance = the_pick(labels, 3)
    for given in (unit((0.2, 0.1, -0.97)), -unit((0.2, 0.1, -0.97))):
        found, _ = surface_pick(plane_depth(CAMERA, given, point), labels, 3, pick, clearance, CAMERA)
        assert found.normal[2] < 0
        assert angle_deg(found.normal, (0.2, 0.1, -0.97)) < 1e-3


def test_a_noisy_seat_with_holes_and_a_neighbour_leaking_in():
    """Depth-camera noise, a fifth of the pixels missing (the pick pixel too), and a loose mask
    that takes in a strip of the item lying 4 cm above: the fit keeps to the item's own
    surface, where a plain least-squares fit of every point does not."""
    rng = np.random.default_rng(1)
    normal, point = unit((0.15, -0.25, -0.95)), np.array([0.0, 0.0, 0.75])
    depth = plane_depth(CAMERA, normal, point)
    labels = disc_labels(radius=32)
    pick, clearance = the_pick(labels, 3)
    above = np.zeros((H, W), bool)
    above[:, pick[0] + int(clearance * 0.55):] = True  # the neighbour's strip, inside the seat
    depth[above] -= 0.04
    depth += rng.normal(0, 0.0015, depth.shape).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = np.nan
    depth[pick[1] - 1:pick[1] + 2, pick[0] - 1:pick[0] + 2] = np.nan
    found, reason = surface_pick(depth, labels, 3, pick, clearance, CAMERA)
    assert reason == ""
    truth = true_pick(CAMERA, normal, point, pick)
    assert np.linalg.norm(np.subtract(found.position, truth)) < 0.002
    assert angle_deg(found.normal, normal) < 2.0
    assert 0.001 < found.flatness_m < 0.0025  # the noise, not the step
    # the same points fitted plainly tilt towards the neighbour
    rows, columns = np.nonzero((np.hypot(*(np.mgrid[0:H, 0:W] - np.array(pick[::-1])[:, None, None])) < clearance)
                               & (labels == 3) & np.isfinite(depth))
    plain = fit_plane(CAMERA.rays(columns, rows), depth[rows, columns].astype(np.float64))
    assert angle_deg(-plain, normal) > 5.0


def test_millimetre_depth_is_good_to_its_step():
    normal, point = unit((0.1, 0.0, -1.0)), np.array([0.0, 0.0, 0.9])
    labels = disc_labels()
    pick, clearance = the_pick(labels, 3)
    millimetres = np.round(plane_depth(CAMERA, normal, point) * 1000).astype(np.uint16)
    found, _ = surface_pick(depth_in_metres(millimetres, "16UC1"), labels, 3, pick, clearance, CAMERA)
    assert np.linalg.norm(np.subtract(found.position, true_pick(CAMERA, normal, point, pick))) < 0.001
    assert angle_deg(found.normal, normal) < 1.0


def test_the_seat_is_the_instance_s_own_pixels_only():
    """Two instances side by side at different depths: each pick's plane is its own."""
    labels = np.zeros((H, W), np.uint16)
    labels[20:100, 10:75] = 1
    labels[20:100, 85:150] = 2
    depth = np.where(labels == 1, 0.80, 0.70).astype(np.float32)
    for value, z in ((1, 0.80), (2, 0.70)):
        pick, clearance = the_pick(labels, value)
        found, _ = surface_pick(depth, labels, value, pick, clearance, CAMERA)
        assert found.position[2] == pytest.approx(z, abs=1e-6)


def test_a_thin_instance_seats_on_its_own_pixels_within_the_least_radius():
    labels = np.zeros((H, W), np.uint16)
    labels[58:61, 20:140] = 5  # three pixels wide: clearance 2
    depth = np.full((H, W), 0.6, np.float32)
    pick, clearance = the_pick(labels, 5)
    assert clearance == 2.0
    found, _ = surface_pick(depth, labels, 5, pick, clearance, CAMERA)
    assert found.position[2] == pytest.approx(0.6) and found.points >= 12


def test_without_enough_depth_or_seen_edge_on_there_is_no_pick():
    labels = disc_labels()
    pick, clearance = the_pick(labels, 3)
    found, reason = surface_pick(np.full((H, W), np.nan, np.float32), labels, 3, pick, clearance, CAMERA)
    assert found is None and "fewer than 12" in reason
    # a plane at 87 degrees to the pick's ray: seen edge-on
    ray = unit(CAMERA.rays(np.array([pick[0]]), np.array([pick[1]]))[0])
    across = unit(np.cross(ray, (0.0, 1.0, 0.0)))
    normal = np.cos(np.radians(87)) * -ray + np.sin(np.radians(87)) * across
    depth = plane_depth(CAMERA, normal, 0.8 * ray / ray[2])
    depth[~((depth > 0) & (depth < 10))] = np.nan
    found, reason = surface_pick(depth, labels, 3, pick, clearance, CAMERA)
    assert found is None and reason == "its surface is seen edge-on"


def test_a_depth_cameras_noise_along_the_rays_does_not_turn_a_small_seat_steep():
    """A seat only a few times wider than the depth noise: an orthogonal fit (the smallest axis
    of the points' spread) turns steep there; the fit in inverse depth keeps the tilt."""
    rng = np.random.default_rng(3)
    camera = PinholeCamera(W, H, 1000.0, 1000.0, 79.5, 59.5)  # a long lens: 9 pixels are 7 mm at 0.75 m
    normal, point = unit((0.1, 0.1, -1.0)), np.array([0.0, 0.0, 0.75])
    labels = disc_labels(radius=9)
    pick, clearance = the_pick(labels, 3)
    rows, columns = np.nonzero(labels == 3)
    errors, orthogonal = [], []
    for _ in range(20):
        depth = plane_depth(camera, normal, point) + rng.normal(0, 0.005, (H, W)).astype(np.float32)
        found, _ = surface_pick(depth, labels, 3, pick, clearance, camera)
        errors.append(angle_deg(found.normal, normal))
        points = camera.rays(columns, rows) * depth[rows, columns][:, None]
        axis = np.linalg.svd(points - points.mean(0))[2][2]
        orthogonal.append(min(angle_deg(axis, normal), angle_deg(-axis, normal)))
    assert np.median(errors) < 10.0 and np.median(orthogonal) > 4 * np.median(errors), (errors, orthogonal)


def rotation_of(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.mark.parametrize("normal", [(0, 0, -1), (0.3, -0.2, -0.93), (-0.99, 0.1, -0.1), (0.0, 0.98, -0.2),
                                    (0.0, 0.0, 1.0), (0.6, 0.6, -0.53)])
def test_the_approach_orientation_points_the_tools_z_into_the_surface(normal):
    from quickseg_ros.pick_geometry import approach_orientation

    q = approach_orientation(normal)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    rotation = rotation_of(q)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation[:, 2], -unit(normal), atol=1e-9)  # the approach
    if abs(unit(normal)[0]) < 0.9:
        # the camera's x laid onto the surface: in the plane of that x and the approach, on its side
        assert abs(rotation[:, 0] @ np.cross(rotation[:, 2], (1.0, 0.0, 0.0))) < 1e-9 and rotation[0, 0] > 0
    assert approach_orientation((0, 0, -1)) == pytest.approx((0.0, 0.0, 0.0, 1.0))  # looking straight down on it


def test_the_seat_is_the_same_whatever_the_last_bits_of_the_clearance():
    """OpenCV's float distances differ in their last bits from call to call: the seat, taken on
    the clearance's whole squared number of pixels, must not."""
    from quickseg_ros.pick_geometry import seat_pixels

    labels = np.zeros((H, W), np.uint16)
    labels[30:90, 40:120] = 2
    exact = float(np.float32(np.sqrt(125.0)))  # the distance from (80, 60) to the pixel (91, 58)
    seats = [seat_pixels(labels, 2, (80, 60), clearance)
             for clearance in (exact, np.nextafter(exact, 0, dtype=np.float32), np.nextafter(exact, 20, dtype=np.float32))]
    for rows, columns in seats[1:]:
        assert np.array_equal(rows, seats[0][0]) and np.array_equal(columns, seats[0][1])
    squared = (seats[0][0] - 60) ** 2 + (seats[0][1] - 80) ** 2
    rows, columns = np.mgrid[0:H, 0:W]
    assert squared.max() == 122  # 125 (the clearance's own pixel distance) is left out, and nothing else
    assert len(squared) == np.count_nonzero(((rows - 60) ** 2 + (columns - 80) ** 2 < 125) & (labels == 2))
    thin, _ = seat_pixels(labels, 2, (80, 60), 1.0)  # a thin seat: its own pixels within MIN_SEAT_RADIUS_PX
    assert len(thin) == np.count_nonzero((rows - 60) ** 2 + (columns - 80) ** 2 < 16)
