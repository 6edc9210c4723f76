"""Record camera topics from the live graph into rosbag2 bags, play them back, bit for bit."""
import numpy as np
import pytest
import yaml
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import UInt32

from conftest import wait_until
from quickseg_ros.bag_io import bag_topics, open_reader, read_messages
from quickseg_ros.image_conversion import image_msg_to_array
from quickseg_ros.nodes.camera_driver import CameraDriver
from quickseg_ros.ros_helpers import reliable_qos
from rclpy.parameter import Parameter


def publish_the_folder_into(ros, processes, recorder, folder) -> str:
    """cam1's driver publishes the folder's 12 frames at 20 Hz; the recorder's output once it is stopped."""
    cam = ros.add(CameraDriver("cam1_driver", context=ros.context, parameter_overrides=[
        Parameter("camera_name", value="cam1"), Parameter("source_type", value="folder"),
        Parameter("source", value=str(folder)), Parameter("rate_hz", value=20.0),
        Parameter("wait_for_subscribers_s", value=20.0)]))
    assert wait_until(cam.finished.is_set, timeout=40)
    wait_until(lambda: False, timeout=1.0)  # let the last frames reach the recorder
    output = processes.stop(recorder)
    assert recorder.returncode == 0, output
    return output


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_record_then_play_reproduces_the_frames_bit_for_bit(ros, processes, image_folder, tmp_path, storage):
    folder, frames = image_folder
    bag = tmp_path / f"bag_{storage}"
    recorder = processes.start("bag_record", "-o", str(bag), "-s", storage, "/cam1/image_raw", "/cam1/camera_info")
    output = publish_the_folder_into(ros, processes, recorder, folder)
    assert f"wrote 24 messages to {bag}" in output, output

    # The bag holds every frame, exactly as published, with full type information.
    assert bag_topics(bag) == {"/cam1/image_raw": ("sensor_msgs/msg/Image", 12),
                               "/cam1/camera_info": ("sensor_msgs/msg/CameraInfo", 12)}
    recorded = [m.data for m in read_messages(bag, ["/cam1/image_raw"])]
    for data, expected in zip(recorded, frames):
        np.testing.assert_array_equal(image_msg_to_array(deserialize_message(data, Image)), expected[:, :, ::-1])
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["version"] == 9 and metadata["storage_identifier"] == storage
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in metadata["topics_with_message_count"]}
    assert topics["/cam1/image_raw"]["type_description_hash"].startswith("RIHS01_")
    reader = open_reader(bag)
    try:
        definitions = {c.topic: c.msgdef.data for c in reader.connections}
    finally:
        reader.close()
    assert "uint32 height" in definitions["/cam1/image_raw"] and "MSG: std_msgs/Header" in definitions["/cam1/image_raw"]

    # Played back into the graph, a subscriber receives the same bytes in the same order.
    received, infos = [], []
    listener = ros.node("replay_listener")
    listener.create_subscription(Image, "/cam1/image_raw", received.append, reliable_qos(100), raw=True)
    listener.create_subscription(CameraInfo, "/cam1/camera_info", infos.append, reliable_qos(100), raw=True)
    player = processes.start("bag_play", str(bag), "--rate", "4", "--wait-for-subscribers", "20")
    assert wait_until(lambda: len(received) == 12 and len(infos) == 12, timeout=40), (len(received), len(infos))
    output = processes.stop(player, timeout=30)
    assert received == recorded
    assert infos == [m.data for m in read_messages(bag, ["/cam1/camera_info"])]


def test_a_bag_recorded_compressed_replays_through_a_camera_driver(ros, processes, image_folder, tmp_path):
    import re

    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CompressedImage

    from quickseg_ros.compressed_images import decode_compressed_image

    folder, frames = image_folder
    bag = tmp_path / "compressed_bag"
    recorder = processes.start("bag_record", "-o", str(bag), "--compress", "png", "/cam1/image_raw",
                               "/cam1/camera_info")
    # a malformed frame (its data a tenth of what its size says) first: left out with an error, not recorded
    sender = ros.node("bad_sender").create_publisher(Image, "/cam1/image_raw", qos_profile_sensor_data)
    assert wait_until(lambda: sender.get_subscription_count() > 0, timeout=20)
    wait_until(lambda: False, timeout=1.0)  # discovery is two-way: let the recorder match the sender too
    for _ in range(3):
        sender.publish(Image(encoding="rgb8", width=64, height=48, step=192, data=bytes(900)))
        wait_until(lambda: False, timeout=0.1)
    output = publish_the_folder_into(ros, processes, recorder, folder)
    assert f"wrote 24 messages to {bag}" in output, output
    assert re.search(r"left out [1-3] malformed frames \(/cam1/image_raw: [1-3]\)", output), output
    assert "a frame of /cam1/image_raw left out of the bag: data holds 900 bytes" in output, output

    # stored as image_transport's compressed topic, lossless: every frame decodes to its pixels
    assert bag_topics(bag) == {"/cam1/image_raw/compressed": ("sensor_msgs/msg/CompressedImage", 12),
                               "/cam1/camera_info": ("sensor_msgs/msg/CameraInfo", 12)}
    stored = [deserialize_message(m.data, CompressedImage) for m in read_messages(bag, ["/cam1/image_raw/compressed"])]
    for msg, expected in zip(stored, frames):
        assert (msg.format, msg.header.frame_id) == ("rgb8; png compressed bgr8", "cam1_optical_frame")
        np.testing.assert_array_equal(decode_compressed_image(msg.format, msg.data)[0], expected)
    infos = [deserialize_message(m.data, CameraInfo) for m in read_messages(bag, ["/cam1/camera_info"])]
    assert [m.header.stamp for m in stored] == [i.header.stamp for i in infos]  # the camera's stamps kept

    # another camera's driver replays it as Images, with the recorded headers
    replayed = []
    every_frame = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)  # as the drivers publish
    ros.node("replay_listener").create_subscription(Image, "/cam5/image_raw", replayed.append, every_frame)
    replay = ros.add(CameraDriver("cam5_driver", context=ros.context, parameter_overrides=[
        Parameter("camera_name", value="cam5"), Parameter("source_type", value="bag"),
        Parameter("source", value=str(bag)),
        Parameter("bag_topic", value="/cam1/image_raw/compressed"), Parameter("restamp", value=False),
        Parameter("rate_factor", value=4.0), Parameter("wait_for_subscribers_s", value=20.0)]))
    assert wait_until(replay.finished.is_set, timeout=40)
    assert wait_until(lambda: len(replayed) == 12, timeout=10), len(replayed)
    for msg, original, expected in zip(replayed, stored, frames):
        assert msg.encoding == "rgb8" and msg.header == original.header
        np.testing.assert_array_equal(image_msg_to_array(msg), expected[:, :, ::-1])


def test_play_with_clock_publishes_the_bags_time_for_nodes_on_sim_time(ros, processes, tmp_path):
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    from quickseg_ros.bag_io import BagWriter

    bag = tmp_path / "timed"
    first_ns = 1_700_000_000 * 10**9  # a recording's own time, far from now
    with BagWriter(bag, "sqlite3") as writer:
        writer.add_topic("/chatter", "std_msgs/msg/String")
        for i in range(20):  # 2 s of bag time, played in 1 s
            writer.write("/chatter", first_ns + i * 10**8, serialize_message(String(data=f"m{i}")))
    last_ns = first_ns + 19 * 10**8
    ticks, heard = [], []
    listener = ros.node("sim_time_listener")
    listener.set_parameters([Parameter("use_sim_time", value=True)])
    listener.create_subscription(Clock, "/clock", lambda m: ticks.append(m.clock.sec * 10**9 + m.clock.nanosec), 50)
    listener.create_subscription(String, "/chatter", lambda m: heard.append(listener.get_clock().now().nanoseconds),
                                 reliable_qos(100))
    player = processes.start("bag_play", str(bag), "--rate", "2", "--clock", "50", "--wait-for-subscribers", "20")
    output, _ = player.communicate(timeout=60)
    assert player.returncode == 0, output
    assert "[play]  20/20 messages (100%)" in output and "bag time 1.9 s" in output, output
    assert wait_until(lambda: len(heard) == 20, timeout=10), len(heard)
    assert len(ticks) >= 20, len(ticks)  # 50 Hz for a second of playing, and the linger
    assert all(first_ns <= t <= last_ns for t in ticks), (ticks[0], ticks[-1])
    assert ticks == sorted(ticks) and ticks[-1] == last_ns  # it stands at the bag's end
    # the node on sim time lives in the bag's time: each message came at a moment of the recording,
    # the first one too (the bag's first moment is on /clock before it)
    assert all(first_ns <= t <= last_ns for t in heard), heard


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_recorder_killed_outright_loses_only_its_last_second(ros, processes, image_folder, tmp_path, storage):
    # rosbags commits sqlite3 only at close and writes no metadata.yaml before it: a SIGKILLed
    # recorder (power lost) left a bag with no readable message at all
    import signal

    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from quickseg_ros.camera_sources import BagSource, SourceError

    folder, frames = image_folder
    bag = tmp_path / f"killed_{storage}"
    recorder = processes.start("bag_record", "-o", str(bag), "-s", storage, "/cam1/image_raw")
    published = []
    every_frame = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)  # as the drivers publish
    listener = ros.node("raw_listener")
    listener.create_subscription(Image, "/cam1/image_raw", published.append, every_frame, raw=True)
    # stepped, once the recorder too has subscribed: a driver waiting for a subscriber starts
    # with this listener, and a recorder still starting on loaded cores got no frame (a local run)
    cam = ros.add(CameraDriver("cam1_driver", context=ros.context, parameter_overrides=[
        Parameter("camera_name", value="cam1"), Parameter("source_type", value="folder"),
        Parameter("source", value=str(folder)), Parameter("trigger", value="platform_step")]))
    assert wait_until(lambda: listener.count_subscribers("/cam1/image_raw") >= 2, timeout=30)
    steps = listener.create_publisher(UInt32, "/platform/step", reliable_qos(20))
    assert wait_until(lambda: steps.get_subscription_count() >= 1, timeout=10)
    wait_until(lambda: False, timeout=0.5)  # both readers matched by the driver
    for step in range(len(frames) + 1):  # the last step finds the folder's end
        steps.publish(UInt32(data=step))
        wait_until(lambda: False, timeout=0.05)
    assert wait_until(cam.finished.is_set, timeout=40)
    wait_until(lambda: False, timeout=2.5)  # two of the recorder's flushes after the last frame
    recorder.send_signal(signal.SIGKILL)
    recorder.wait(timeout=10)
    assert not (bag / "metadata.yaml").exists()

    # what a replay of it says
    with pytest.raises(SourceError, match=f"never closed .*`bag_recover {bag}` copies what it holds"):
        BagSource(bag, "/cam1/image_raw")
    recover = processes.start("bag_recover", str(bag))
    output, _ = recover.communicate(timeout=60)
    assert recover.returncode == 0, output
    recovered = tmp_path / f"killed_{storage}_recovered"
    assert f"bag_recover: 12 messages into {recovered} (/cam1/image_raw: 12)" in output, output
    assert bag_topics(recovered) == {"/cam1/image_raw": ("sensor_msgs/msg/Image", 12)}
    assert [m.data for m in read_messages(recovered)] == published[:12]  # bit for bit, in order
    assert not (bag / "metadata.yaml").exists()  # the killed bag is left as it was
    again = processes.start("bag_recover", str(recovered))
    output, _ = again.communicate(timeout=60)
    assert again.returncode == 2 and "is complete (it has its metadata.yaml): nothing to recover" in output


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_recovery_keeps_what_was_flushed_wherever_the_writer_was_stopped(tmp_path, storage):
    # the storage file as a writer killed at each of these moments leaves it, and cut short at
    # every 997th byte besides (a write torn by the kill): never a wrong message, never a crash
    import shutil

    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from quickseg_ros.bag_io import BagError, BagWriter, recover_bag

    writer = BagWriter(tmp_path / "live", storage)
    writer.add_topic("/chatter", "std_msgs/msg/String")
    messages = [serialize_message(String(data=f"message {i} " + "x" * (i * 37 % 500))) for i in range(30)]
    snapshots = []
    for i, data in enumerate(messages):
        writer.write("/chatter", 1000 + i, data)
        if i % 10 == 9:
            writer.flush()
            live = next((tmp_path / "live").glob("live.*"))
            snapshot = tmp_path / f"killed_{i + 1}"
            snapshot.mkdir()
            shutil.copy(live, snapshot / f"killed_{i + 1}{live.suffix}")
            snapshots.append((i + 1, snapshot))
    writer.close()
    for flushed, snapshot in snapshots:
        output, counts = recover_bag(snapshot)
        assert counts == {"/chatter": flushed}
        assert [m.data for m in read_messages(output)] == messages[:flushed]
        assert [m.timestamp_ns for m in read_messages(output)] == list(range(1000, 1000 + flushed))
    flushed, snapshot = snapshots[-1]
    whole = next(snapshot.glob("killed_*.*")).read_bytes()
    for cut in range(0, len(whole), 997):
        torn = tmp_path / f"torn_{cut}"
        torn.mkdir()
        (torn / f"torn_{cut}{next(snapshot.glob('killed_*.*')).suffix}").write_bytes(whole[:cut])
        try:
            output, counts = recover_bag(torn)
        except BagError as error:
            assert "nothing" in str(error) or "cannot read" in str(error), error
            assert not (tmp_path / f"torn_{cut}_recovered").exists()
            continue
        kept = [m.data for m in read_messages(output)]
        assert kept == messages[:len(kept)]  # a prefix of what was written
    with pytest.raises(BagError, match="is complete"):
        recover_bag(tmp_path / "live")


def test_recovery_refuses_what_is_no_bag_with_the_reason(tmp_path):
    import struct

    from quickseg_ros.bag_io import BagError, recover_bag

    magic = b"\x89MCAP0\r\n"
    cases = {"empty": b"", "not_mcap": b"PK\x03\x04" + bytes(40),
             "huge_length": magic + struct.pack("<BQ", 6, 2**60) + bytes(50),  # never allocated
             "short_channel": magic + struct.pack("<BQ", 4, 3) + b"abc"}
    reasons = {"empty": "holds nothing: its writer was killed before it wrote anything",
               "not_mcap": "is not an MCAP file", "huge_length": "holds no whole message: nothing to recover",
               "short_channel": "holds a malformed record"}
    for name, content in cases.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / f"{name}.mcap").write_bytes(content)
        with pytest.raises(BagError, match=reasons[name]):
            recover_bag(tmp_path / name)
        assert not (tmp_path / f"{name}_recovered").exists()
    (tmp_path / "no_storage").mkdir()
    with pytest.raises(BagError, match="holds no bag storage file"):
        recover_bag(tmp_path / "no_storage")
    with pytest.raises(BagError, match="does not exist"):
        recover_bag(tmp_path / "missing")


def test_bag_info_says_what_a_bag_holds_and_names_the_fix_for_an_unclosed_one(processes, tmp_path):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from quickseg_ros.bag_io import BagWriter

    bag = tmp_path / "session"
    with BagWriter(bag, "mcap") as writer:
        writer.add_topic("/chatter", "std_msgs/msg/String")
        writer.add_topic("/cam0/camera_info", "sensor_msgs/msg/CameraInfo")
        for i in range(4):  # 2023-11-14T22:13:20 UTC plus 0.5 s steps
            writer.write("/chatter", 1_700_000_000 * 10**9 + i * 5 * 10**8, serialize_message(String(data="hi")))
        writer.write("/cam0/camera_info", 1_700_000_000 * 10**9 + 10**8, serialize_message(CameraInfo()))
    info = processes.start("bag_info", str(bag))
    output, _ = info.communicate(timeout=30)
    assert info.returncode == 0, output
    assert output.splitlines() == [
        f"bag:      {bag}", "storage:  mcap",
        "duration: 1.500 s, 2023-11-14T22:13:20.000+00:00 to 2023-11-14T22:13:21.500+00:00", "messages: 5",
        "topics:", "  /cam0/camera_info  sensor_msgs/msg/CameraInfo  1 messages",
        "  /chatter           std_msgs/msg/String  4 messages"]
    (bag / "metadata.yaml").unlink()  # as a killed recorder leaves it
    info = processes.start("bag_info", str(bag))
    output, _ = info.communicate(timeout=30)
    assert info.returncode == 2 and f"`bag_recover {bag}` copies what it holds into a new bag" in output, output


def test_record_and_play_refuse_bad_arguments(processes, tmp_path):
    existing = tmp_path / "exists"
    existing.mkdir()
    process = processes.start("bag_record", "-o", str(existing), "/x")
    output, _ = process.communicate(timeout=20)
    assert process.returncode == 2 and "already exists; choose a new output path" in output
    process = processes.start("bag_record", "-o", str(tmp_path / "new"), "-s", "zip", "/x")
    output, _ = process.communicate(timeout=20)
    assert process.returncode == 2 and "invalid choice: 'zip'" in output
    process = processes.start("bag_record", "-o", str(tmp_path / "new"), "--compress", "png", "--jpeg-quality", "0",
                              "/x")
    output, _ = process.communicate(timeout=20)
    assert process.returncode == 2 and "--jpeg-quality must be in 1..100, got 0" in output
    process = processes.start("bag_record", "-o", str(tmp_path / "new"), "--compress", "webp", "/x")
    output, _ = process.communicate(timeout=20)
    assert process.returncode == 2 and "invalid choice: 'webp'" in output
    process = processes.start("bag_play", str(tmp_path / "missing"), "--clock", "0")
    output, _ = process.communicate(timeout=20)
    assert process.returncode == 2 and "--clock must be in (0, 1000] Hz, got 0" in output
    process = processes.start("bag_play", str(tmp_path / "missing"))
    output, _ = process.communicate(timeout=20)
    assert process.returncode == 2 and "does not exist" in output


def test_a_topic_seen_only_through_its_subscribers_is_recorded_once_a_best_effort_camera_publishes_it(
        ros, processes, tmp_path):
    # The annotator subscribes to the cameras before their drivers are up: the recorder took the
    # topic at once, with no publisher to match, as reliable; the camera publishes best effort,
    # so no frame ever reached the bag
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    every_frame = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    node = ros.node("annotator_like")
    node.create_subscription(Image, "/cam3/image_raw", lambda msg: None, every_frame)
    bag = tmp_path / "early_bag"
    recorder = processes.start("bag_record", "-o", str(bag), "/cam3/image_raw")
    assert wait_until(lambda: "bag_recorder" in node.get_node_names(), timeout=30)
    wait_until(lambda: False, timeout=1.0)  # five of its looks at the graph, the topic in it all along
    camera = node.create_publisher(Image, "/cam3/image_raw", every_frame)
    assert wait_until(lambda: camera.get_subscription_count() >= 2, timeout=30)
    wait_until(lambda: False, timeout=0.5)  # matched both ways
    for k in range(5):
        camera.publish(Image(height=1, width=1, encoding="mono8", step=1, data=[k]))
        wait_until(lambda: False, timeout=0.05)
    wait_until(lambda: False, timeout=1.0)
    output = processes.stop(recorder)
    assert recorder.returncode == 0 and f"wrote 5 messages to {bag}" in output, output
