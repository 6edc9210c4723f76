"""bag_export: a recorded cell's frames as files to label or to detect on, bit for bit where the
bag holds them losslessly; the frames it cannot write skipped with their reasons; calibration
YAML that reads back as the camera_info; a full disk leaves whole files only."""
import csv
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage
from std_msgs.msg import String

from quickseg_ros.bag_export import export_frames, topic_folder
from quickseg_ros.bag_io import BagError, BagWriter
from quickseg_ros.calibration import load_calibration
from quickseg_ros.compressed_images import encode_compressed_image
from quickseg_ros.image_conversion import array_to_image_msg
from test_faults import small_disk  # noqa: F401 (a fixture)

BIN = Path(sys.executable).parent
T0 = 1_700_000_000 * 10**9


def stamped(msg, k):
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1_700_000_000 + k // 4, (k % 4) * 250_000_000
    msg.header.frame_id = "tote_cam_optical"
    return msg


def camera_info(fx):
    info = CameraInfo(width=64, height=48, distortion_model="plumb_bob", d=[0.1, -0.05, 0.0, 0.0, 0.0])
    info.k = [fx, 0.0, 31.5, 0.0, fx, 23.5, 0.0, 0.0, 1.0]
    info.p = [fx, 0.0, 31.5, 0.0, 0.0, fx, 23.5, 0.0, 0.0, 0.0, 1.0, 0.0]
    return info


@pytest.fixture
def cell_bag(tmp_path, request):
    """A tote camera's bag: colour raw and compressed, depth in both encodings, camera_info, and
    frames that no file can be made of; returns (bag, what was written per topic)."""
    rng = np.random.default_rng(0)
    bag = tmp_path / "cell_bag"
    written = {"colour": [], "jpeg": [], "depth_mm": None, "depth_m": None}
    with BagWriter(bag, getattr(request, "param", "sqlite3")) as writer:
        for topic, msgtype in (("/tote_cam/image_raw", "sensor_msgs/msg/Image"),
                               ("/tote_cam/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
                               ("/tote_cam/depth/image_raw", "sensor_msgs/msg/Image"),
                               ("/tote_cam/depth/metres", "sensor_msgs/msg/Image"),
                               ("/tote_cam/camera_info", "sensor_msgs/msg/CameraInfo"),
                               ("/chatter", "std_msgs/msg/String")):
            writer.add_topic(topic, msgtype)
        for k in range(6):
            image = rng.integers(0, 256, (48, 64, 3), np.uint8)
            written["colour"].append(image)
            raw = stamped(array_to_image_msg(image, "rgb8"), k)
            writer.write("/tote_cam/image_raw", T0 + k, serialize_message(raw))
            fmt, data = encode_compressed_image(image, "rgb8", "jpeg")
            written["jpeg"].append(data)
            writer.write("/tote_cam/image_raw/compressed", T0 + k,
                         serialize_message(stamped(CompressedImage(format=fmt, data=data), k)))
        truncated = array_to_image_msg(written["colour"][0], "rgb8")
        truncated.data = truncated.data[:-64]
        writer.write("/tote_cam/image_raw", T0 + 6, serialize_message(stamped(truncated, 6)))
        yuv = array_to_image_msg(written["colour"][0], "rgb8")
        yuv.encoding = "yuv422"
        writer.write("/tote_cam/image_raw", T0 + 7, serialize_message(stamped(yuv, 7)))
        writer.write("/tote_cam/image_raw", T0 + 8, b"\x00\x01\x00\x00 not a message")
        writer.write("/tote_cam/image_raw/compressed", T0 + 6,
                     serialize_message(stamped(CompressedImage(format="jpeg", data=b"\xff\xd8 cut"), 6)))
        written["depth_mm"] = rng.integers(300, 2000, (48, 64)).astype(np.uint16)
        writer.write("/tote_cam/depth/image_raw", T0 + 1,
                     serialize_message(stamped(array_to_image_msg(written["depth_mm"], "16UC1"), 1)))
        written["depth_m"] = rng.uniform(0.3, 2.0, (48, 64)).astype(np.float32)
        writer.write("/tote_cam/depth/metres", T0 + 1,
                     serialize_message(stamped(array_to_image_msg(written["depth_m"], "32FC1"), 1)))
        writer.write("/tote_cam/camera_info", T0, serialize_message(camera_info(60.0)))
        writer.write("/tote_cam/camera_info", T0 + 5, serialize_message(camera_info(61.0)))
        writer.write("/tote_cam/camera_info", T0 + 6, b"\x00\x01\x00\x00 cut")
        writer.write("/chatter", T0, serialize_message(String(data="not a frame")))
    return bag, written


@pytest.mark.parametrize("cell_bag", ["sqlite3", "mcap"], indirect=True)
def test_every_frame_becomes_a_file_that_reads_back_as_recorded(cell_bag, tmp_path):
    bag, written = cell_bag
    out = tmp_path / "frames"
    report = export_frames(bag, out)
    colour = sorted((out / "tote_cam_image_raw").iterdir())
    assert [p.name for p in colour] == [f"{k:06d}_{1_700_000_000 + k // 4}.{(k % 4) * 250_000_000:09d}.png"
                                        for k in range(6)], "index on the topic, header stamp"
    for path, image in zip(colour, written["colour"]):
        assert np.array_equal(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB), image), "PNG: lossless"
    jpegs = sorted((out / "tote_cam_image_raw_compressed").iterdir())
    assert [p.read_bytes() for p in jpegs] == written["jpeg"], "the recorded JPEG bytes, not compressed again"
    depth, = (out / "tote_cam_depth_image_raw").iterdir()
    assert depth.suffix == ".png" and np.array_equal(cv2.imread(str(depth), cv2.IMREAD_UNCHANGED), written["depth_mm"])
    metres, = (out / "tote_cam_depth_metres").iterdir()
    assert metres.suffix == ".npy" and np.array_equal(np.load(metres), written["depth_m"])
    calibration = load_calibration(out / "tote_cam_camera_info.yaml")
    assert (calibration.width, calibration.height, calibration.k[0], calibration.d) == (64, 48, 60.0,
                                                                                        [0.1, -0.05, 0.0, 0.0, 0.0])
    assert calibration.p == camera_info(60.0).p.tolist()
    assert "/tote_cam/camera_info: changed during the bag; the first one was written" in report.notes
    assert not (out / "chatter").exists(), "only image and camera_info topics by default"
    skipped = report.skipped["/tote_cam/image_raw"]
    assert sum(skipped.values()) == 3 and any("truncated" in r for r in skipped)
    assert any("unsupported image encoding 'yuv422'" in r for r in skipped)
    assert any(r.startswith("not a readable sensor_msgs/msg/Image: ") for r in skipped)
    assert sum(report.skipped["/tote_cam/image_raw/compressed"].values()) == 1
    reason, = report.skipped["/tote_cam/camera_info"]
    assert reason.startswith("not a readable sensor_msgs/msg/CameraInfo: ")
    with open(out / "frames.csv") as index:
        rows = list(csv.DictReader(index))
    frames = {str(p.relative_to(out)) for p in out.rglob("*")
              if p.is_file() and p.suffix != ".yaml" and p.name != "frames.csv"}
    assert len(rows) == 6 + 6 + 1 + 1 and {r["file"] for r in rows} == frames
    first = next(r for r in rows if r["file"] == "tote_cam_depth_image_raw/000000_1700000000.250000000.png")
    assert (first["topic"], first["stamp"], first["bag_time_ns"], first["frame_id"], first["encoding"],
            first["width"], first["height"]) == ("/tote_cam/depth/image_raw", "1700000000.250000000", str(T0 + 1),
                                                 "tote_cam_optical", "16UC1", "64", "48")
    jpeg_row = next(r for r in rows if r["topic"] == "/tote_cam/image_raw/compressed")
    assert (jpeg_row["encoding"], jpeg_row["width"], jpeg_row["height"]) == ("bgr8", "64", "48")


def test_every_nth_frame_at_most_n_of_a_chosen_topic_and_leftovers_of_a_killed_export_removed(cell_bag, tmp_path):
    bag, _ = cell_bag
    out = tmp_path / "frames"
    (out / "tote_cam_image_raw").mkdir(parents=True)
    (out / "tote_cam_image_raw" / ".000001_x.png.tmp").write_bytes(b"half a file")
    report = export_frames(bag, out, ["/tote_cam/image_raw"], every=2, max_per_topic=2)
    assert [f.file for f in report.files] == ["tote_cam_image_raw/000000_1700000000.000000000.png",
                                              "tote_cam_image_raw/000002_1700000000.500000000.png"]
    assert sorted(p.name for p in (out / "tote_cam_image_raw").iterdir()) == [
        "000000_1700000000.000000000.png", "000002_1700000000.500000000.png"]
    assert topic_folder("/a/b_c/d") == "a_b_c_d" and topic_folder("/") == "root"
    alone = export_frames(bag, tmp_path / "calibration", ["/tote_cam/camera_info"])  # no frame folder made
    assert alone.files == [] and load_calibration(tmp_path / "calibration" / "tote_cam_camera_info.yaml").k[0] == 60.0
    with pytest.raises(BagError, match="has no topic /nope; its image and camera_info topics: /tote_cam/camera_info"):
        export_frames(bag, out, ["/nope"])
    with pytest.raises(BagError, match=r"not image or camera_info topics: /chatter \(std_msgs/msg/String\)"):
        export_frames(bag, out, ["/chatter"])
    with pytest.raises(ValueError, match="every must be 1 or more"):
        export_frames(bag, out, every=0)


def test_two_topics_that_would_share_a_folder_are_refused(tmp_path):
    bag = tmp_path / "clash"
    with BagWriter(bag) as writer:
        for topic in ("/cam/a_b", "/cam/a/b"):
            writer.add_topic(topic, "sensor_msgs/msg/Image")
            writer.write(topic, T0, serialize_message(array_to_image_msg(np.zeros((4, 4), np.uint8), "mono8")))
    with pytest.raises(BagError, match="would share the folder 'cam_a_b': export them one at a time"):
        export_frames(bag, tmp_path / "frames")
    assert len(export_frames(bag, tmp_path / "frames", ["/cam/a/b"]).files) == 1


def test_the_command_says_what_it_wrote_and_refuses_what_it_cannot_read(cell_bag, tmp_path):
    bag, _ = cell_bag
    out = tmp_path / "frames"
    done = subprocess.run([str(BIN / "bag_export"), str(bag), "-o", str(out)], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert f"/tote_cam/image_raw: 6 file(s) in {out / 'tote_cam_image_raw'}" in done.stdout
    assert "/tote_cam/image_raw: 1 frame(s) skipped: unsupported image encoding 'yuv422'" in done.stdout
    assert "/tote_cam/camera_info: calibration 64x48 -> tote_cam_camera_info.yaml" in done.stdout
    assert f"wrote {out / 'frames.csv'} (14 files)" in done.stdout
    assert "[export]" in done.stdout and "messages/s" in done.stdout, "progress with a rate"
    for words, reason in (([str(tmp_path / "absent"), "-o", str(out)], "absent"),
                          ([str(bag), "-o", str(out), "--topics", "/chatter"], "not image or camera_info topics"),
                          ([str(bag), "-o", str(out), "--every", "0"], "--every and --max must be 1 or more")):
        refused = subprocess.run([str(BIN / "bag_export"), *words], capture_output=True, text=True, timeout=60)
        assert refused.returncode == 2 and reason in refused.stderr, refused.stderr


def test_a_full_disk_stops_the_export_with_whole_files_only(small_disk, tmp_path):  # noqa: F811
    rng = np.random.default_rng(1)
    bag = tmp_path / "big"
    with BagWriter(bag) as writer:
        writer.add_topic("/cam0/image_raw", "sensor_msgs/msg/Image")
        for k in range(60):  # noise does not compress: 60 PNGs of about 900 kB for a 4 MB disk
            image = rng.integers(0, 256, (480, 640, 3), np.uint8)
            writer.write("/cam0/image_raw", T0 + k, serialize_message(stamped(array_to_image_msg(image, "rgb8"), k)))
    done = subprocess.run([str(BIN / "bag_export"), str(bag), "-o", str(small_disk / "frames")], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2 and "No space left on device" in done.stderr, done.stderr
    files = list((small_disk / "frames" / "cam0_image_raw").iterdir())
    assert 0 < len(files) < 60 and not [f for f in files if f.name.endswith(".tmp")], "no half-written file"
    for path in files:
        assert cv2.imread(str(path)).shape == (480, 640, 3), f"{path.name} is whole"
