"""Frame sources without ROS: ordering, bad files in the middle, missing inputs, live capture."""
import cv2
import numpy as np
import pytest

from conftest import make_image_folder, numbered_image
from quickseg_ros.bag_io import BagWriter
from quickseg_ros.camera_sources import (COMPRESSED_MSGTYPE, BagSource, FolderSource, OpenCVSource, SourceError,
                                         parse_camera_uri)
from quickseg_ros.recording import SAMPLE_RECORDING, RecordingError, load_recording


def drain(source):
    frames = []
    while (frame := source.next_frame()) is not None:
        frames.append(frame)
    return frames


def test_folder_replays_in_natural_order_once(image_folder):
    folder, images = image_folder
    source = FolderSource(folder)
    frames = drain(source)
    assert source.ended
    assert [f.index for f in frames] == list(range(12))
    assert [f.origin.rsplit("/", 1)[1] for f in frames][:3] == ["frame_1.png", "frame_2.png", "frame_3.png"]
    for frame, image in zip(frames, images):
        assert frame.encoding == "bgr8"
        np.testing.assert_array_equal(frame.image, image)


def test_folder_loops(image_folder):
    folder, images = image_folder
    source = FolderSource(folder, loop=True)
    frames = [source.next_frame() for _ in range(30)]
    np.testing.assert_array_equal(frames[12].image, images[0])
    assert not source.ended


def test_corrupt_and_truncated_images_are_skipped_with_a_warning(tmp_path):
    folder = tmp_path / "frames"
    images = make_image_folder(folder, 6)
    jpeg = cv2.imencode(".jpg", numbered_image(50))[1].tobytes()
    (folder / "frame_2.png").write_bytes(b"this is not an image")
    (folder / "frame_3b.jpg").write_bytes(jpeg[: len(jpeg) // 2])  # truncated JPEG
    (folder / "frame_4.png").write_bytes(b"")
    warnings = []
    frames = drain(FolderSource(folder, on_warning=warnings.append))
    assert [f.origin.rsplit("/", 1)[1] for f in frames] == ["frame_1.png", "frame_3.png", "frame_5.png", "frame_6.png"]
    for frame, image in zip(frames, [images[0], images[2], images[4], images[5]]):
        np.testing.assert_array_equal(frame.image, image)
    assert len(warnings) == 3
    assert any("frame_2.png" in w and "not a decodable image" in w for w in warnings)
    assert any("frame_3b.jpg" in w and "truncated" in w for w in warnings)
    assert any("frame_4.png" in w and "empty" in w for w in warnings)


def test_folder_errors(tmp_path):
    with pytest.raises(SourceError, match="does not exist"):
        FolderSource(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="holds no images"):
        FolderSource(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "a.jpg").write_bytes(b"junk")
    with pytest.raises(SourceError, match="no image in .* could be read"):
        FolderSource(tmp_path / "bad", loop=True, on_warning=lambda _w: None).next_frame()


def test_bag_source_reports_missing_topics_and_wrong_types(tmp_path):
    from quickseg_ros.image_conversion import array_to_image_msg
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    bag = tmp_path / "bag"
    with BagWriter(bag, "sqlite3") as writer:
        writer.add_topic("/cam0/image_raw", "sensor_msgs/msg/Image")
        writer.add_topic("/chatter", "std_msgs/msg/String")
        for i in range(3):
            writer.write("/cam0/image_raw", 1000 + i, serialize_message(array_to_image_msg(numbered_image(i), "bgr8")))
        writer.write("/chatter", 5, serialize_message(String(data="hi")))
    with pytest.raises(SourceError, match=r"has no topic '/cam9/image_raw'; its image topics: /cam0/image_raw"):
        BagSource(bag, "/cam9/image_raw")
    with pytest.raises(SourceError, match="carries std_msgs/msg/String, not sensor_msgs/msg/Image or "
                                          "sensor_msgs/msg/CompressedImage"):
        BagSource(bag, "/chatter")
    with pytest.raises(SourceError, match="does not exist"):
        BagSource(tmp_path / "nothing", "/cam0/image_raw")
    frames = drain(BagSource(bag, "/cam0/image_raw"))
    assert [f.timestamp_ns for f in frames] == [1000, 1001, 1002]


def test_bag_source_takes_a_cameras_compressed_topic_when_it_has_no_raw_one(tmp_path):
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import CompressedImage

    bag = tmp_path / "compressed"
    with BagWriter(bag, "mcap") as writer:
        writer.add_topic("/cam2/image_raw/compressed", COMPRESSED_MSGTYPE)
        for i in range(3):
            png = cv2.imencode(".png", numbered_image(i))[1].tobytes()
            msg = CompressedImage(format="bgr8; png compressed bgr8", data=png)
            writer.write("/cam2/image_raw/compressed", 2000 + i, serialize_message(msg))
    source = BagSource(bag, ["/cam2/image_raw", "/cam2/image_raw/compressed"])
    assert (source.topic, source.msgtype) == ("/cam2/image_raw/compressed", COMPRESSED_MSGTYPE)
    frames = drain(source)
    assert [(f.timestamp_ns, f.msgtype) for f in frames] == [(2000 + i, COMPRESSED_MSGTYPE) for i in range(3)]
    with pytest.raises(SourceError, match=r"has no topic '/cam0/image_raw' or '/cam0/image_raw/compressed'; "
                                          r"its image topics: /cam2/image_raw/compressed"):
        BagSource(bag, ["/cam0/image_raw", "/cam0/image_raw/compressed"])


def test_opencv_source_reads_a_video_file(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(5):
        writer.write(numbered_image(i * 11))
    writer.release()
    source = OpenCVSource(str(path))
    frames = drain(source)
    assert len(frames) == 5 and source.ended
    assert frames[0].image.shape == (48, 64, 3) and frames[0].encoding == "bgr8"
    # MJPG is lossy: compare the blue level that encodes the index.
    assert [int(round(f.image[40, 60, 0] / 20)) for f in frames] == [0, 1, 2, 3, 4]


def test_camera_uris_are_checked(tmp_path):
    assert parse_camera_uri("0") == 0
    assert parse_camera_uri("/dev/video2") == "/dev/video2"
    assert parse_camera_uri("rtsp://192.0.2.7:554/videoMain") == "rtsp://192.0.2.7:554/videoMain"
    for bad in ("/etc/passwd-nope", "file:///dev/mem", "../../x", "video0"):
        with pytest.raises(SourceError, match="neither a device index"):
            parse_camera_uri(bad)


def test_sample_recording_layout():
    recording = load_recording(SAMPLE_RECORDING)
    assert recording.cameras == [f"cam{k}" for k in range(5)]
    assert len(recording.items) == 8 and recording.steps_per_revolution == 12
    assert {i.split for i in recording.items} == {"known", "novel"}
    for camera in recording.cameras:
        for item in recording.items:
            images = recording.images(camera, item)
            assert len(images) == 12
            assert recording.mask(camera, item, images[0]) is not None
        assert recording.calibration_file(camera) is not None
    assert recording.frames_per_camera == 96
    assert (SAMPLE_RECORDING / "LICENSE-jsk_apc.txt").is_file()
    assert "JSK" in (SAMPLE_RECORDING / "ATTRIBUTION.md").read_text()


def test_malformed_recordings_are_refused(tmp_path):
    with pytest.raises(RecordingError, match="has no recording.yaml"):
        load_recording(tmp_path)
    (tmp_path / "recording.yaml").write_text("cameras: [cam0]\nitems: []\n")
    with pytest.raises(RecordingError, match="has no folder for it"):
        load_recording(tmp_path)
    (tmp_path / "recording.yaml").write_text("cameras: [cam0\n")
    with pytest.raises(RecordingError, match="malformed"):
        load_recording(tmp_path)
