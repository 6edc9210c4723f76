"""Record topics of the live graph into a rosbag2 bag (version 9, sqlite3 or mcap).

    bag_record -o OUTPUT [--storage sqlite3|mcap] (--all | TOPIC ...) [--duration S]
               [--compress jpeg|png [--jpeg-quality Q]]

Messages are stored as received (serialized bytes), stamped with the receive time, with
their full definitions, so `ros2 bag info/play` on a Jazzy machine read the bag. Topics may
appear after the recorder starts; it subscribes as soon as they have a publisher, with a QoS
that matches their publishers. Ctrl-C or SIGTERM closes the bag properly. What is recorded goes to disk
every second, so a recorder killed outright (SIGKILL, power) loses that second: ``bag_recover``
copies the rest into a complete bag.

``--compress`` stores each sensor_msgs/Image topic as image_transport's compressed topic
(``<topic>/compressed``, sensor_msgs/CompressedImage, JPEG or lossless PNG), as a cell's
recorder usually does: a JPEG at quality 95 is 18-23x smaller than the raw frame. The camera driver replays
such a bag decoded. A frame that cannot be encoded (malformed) is left out with an error.
"""
from __future__ import annotations

import argparse
import sys
import threading

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import serialize_message
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CompressedImage, Image

from ..bag_io import STORAGES, BagError, BagWriter, per_topic
from ..camera_sources import COMPRESSED_MSGTYPE, IMAGE_MSGTYPE
from ..compressed_images import COMPRESSIONS, encode_compressed_image
from ..image_conversion import ImageConversionError, image_msg_to_array
from ..ros_helpers import import_message_type, prepare_dds, spin_until_shutdown, subscription_qos_for


class BagRecorder(Node):
    def __init__(self, writer: BagWriter, topics: list[str], record_all: bool, compress: str = "",
                 jpeg_quality: int = 95, **kwargs):
        super().__init__("bag_recorder", **kwargs)
        self.writer = writer
        self.wanted = set(topics)
        self.record_all = record_all
        self.compress, self.jpeg_quality = compress, jpeg_quality
        self.left_out: dict[str, int] = {}  # frames that could not be compressed, per topic
        self.write_failures: dict[str, int] = {}  # messages the bag refused (a full disk), per topic
        self._compressed: set[str] = set()  # the raw topics stored as <topic>/compressed
        self._lock = threading.Lock()
        self._recorded_topics = {}
        self.create_timer(0.2, self._discover)
        self.create_timer(5.0, self._report)
        # on disk every second: a recorder killed (power, SIGKILL) loses that second, not the bag
        self.create_timer(1.0, self._flush)
        self._discover()

    def _discover(self) -> None:
        graph = dict(self.get_topic_names_and_types())
        for topic, types in graph.items():
            if topic in self._recorded_topics or not (self.record_all or topic in self.wanted):
                continue
            if self.record_all and topic in ("/rosout", "/parameter_events"):
                continue
            # A topic seen only through its subscribers (the annotator's on a camera not yet up)
            # waits for a publisher: its QoS decides ours, and a reliable reader of a best-effort
            # camera would receive nothing (a test's recorder, up before the driver, got no frame)
            if not self.count_publishers(topic):
                continue
            compressing = topic.endswith("/compressed") and topic[:-len("/compressed")] in self._compressed
            if compressing:  # this recorder writes it from the raw topic: two streams in one topic would mix
                self.get_logger().warning(f"not recording {topic}: it is written from "
                                          f"{topic[:-len('/compressed')]}, compressed here", once=True)
                self._recorded_topics[topic] = None
                continue
            msgtype = types[0]
            # a topic whose compressed one the graph already has is kept raw: two streams in one topic would mix
            compressed = self.compress and msgtype == IMAGE_MSGTYPE and f"{topic}/compressed" not in graph
            stored, stored_type = (f"{topic}/compressed", COMPRESSED_MSGTYPE) if compressed else (topic, msgtype)
            try:
                msg_class = import_message_type(msgtype)
                with self._lock:
                    self.writer.add_topic(stored, stored_type)
            except (ValueError, BagError) as error:
                self.get_logger().error(f"not recording {topic}: {error}", once=True)
                self._recorded_topics[topic] = None
                continue
            if compressed:
                self._compressed.add(topic)
                self._recorded_topics[topic] = self.create_subscription(
                    Image, topic, lambda msg, t=topic: self._store_compressed(t, msg),
                    subscription_qos_for(self, topic))
                self.get_logger().info(f"recording {topic} as {stored} ({self.compress}, {stored_type})")
                continue
            self._recorded_topics[topic] = self.create_subscription(
                msg_class, topic, lambda data, t=topic: self._store(t, data),
                subscription_qos_for(self, topic), raw=True)
            self.get_logger().info(f"recording {topic} ({msgtype})")

    def _store(self, topic: str, data: bytes, received_ns: int | None = None) -> None:
        stamp = self.get_clock().now().nanoseconds if received_ns is None else received_ns
        with self._lock:
            try:
                self.writer.write(topic, stamp, data)
            except Exception as error:  # a full disk: keep what is on it, say so, go on when there is room
                self.write_failures[topic] = self.write_failures.get(topic, 0) + 1
                goes_on = "; its messages are dropped until there is room" if self.writer.storage == "sqlite3" \
                    else ""
                self.get_logger().error(f"cannot write {topic} to the bag: {error}{goes_on}",
                                        throttle_duration_sec=5.0)

    def _store_compressed(self, topic: str, msg: Image) -> None:
        received = self.get_clock().now().nanoseconds
        try:
            format, data = encode_compressed_image(image_msg_to_array(msg), msg.encoding, self.compress,
                                                   self.jpeg_quality)
        except (ImageConversionError, ValueError) as error:
            self.left_out[topic] = self.left_out.get(topic, 0) + 1
            self.get_logger().error(f"a frame of {topic} left out of the bag: {error}", throttle_duration_sec=5.0)
            return
        self._store(f"{topic}/compressed",
                    serialize_message(CompressedImage(header=msg.header, format=format, data=data)), received)

    def _flush(self) -> None:
        with self._lock:
            try:
                self.writer.flush()
            except Exception as error:  # a full disk: say so; the next flush tries again
                self.get_logger().error(str(error), throttle_duration_sec=10.0)

    def _report(self) -> None:
        counts = per_topic(self.writer.counts) or "nothing yet"
        missing = sorted(self.wanted - set(self._recorded_topics))
        left_out, failed, lost = per_topic(self.left_out), per_topic(self.write_failures), per_topic(self.writer.lost)
        self.get_logger().info(f"recorded {counts}" + (f"; waiting for {', '.join(missing)}" if missing else "")
                               + (f"; frames left out (malformed) {left_out}" if left_out else "")
                               + (f"; not written (write failed) {failed}" if failed else "")
                               + (f"; lost with a failed write {lost}" if lost else ""))

    def close(self) -> dict[str, int]:
        """Close the bag and return its message counts; BagError if it cannot be finished (a
        full disk): what was flushed stays in its storage file, for bag_recover."""
        with self._lock:
            self.writer.close()  # BagError, with what to do, if it cannot be finished
            return dict(self.writer.counts)


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="bag_record", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("topics", nargs="*", help="topics to record")
    parser.add_argument("-a", "--all", action="store_true", help="record every topic")
    parser.add_argument("-o", "--output", required=True, help="bag folder to create")
    parser.add_argument("-s", "--storage", choices=sorted(STORAGES), default="sqlite3")
    parser.add_argument("-d", "--duration", type=float, default=0.0, help="stop after S seconds (0 = until Ctrl-C)")
    parser.add_argument("-c", "--compress", choices=COMPRESSIONS, default="",
                        help="store Image topics as <topic>/compressed (CompressedImage), JPEG or lossless PNG")
    parser.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality 1..100 with --compress jpeg")
    options = parser.parse_args(argv)
    if not options.topics and not options.all:
        parser.error("name topics to record, or --all")
    if not 1 <= options.jpeg_quality <= 100:
        parser.error(f"--jpeg-quality must be in 1..100, got {options.jpeg_quality}")
    return options


def main(args=None) -> None:
    argv = sys.argv[1:] if args is None else list(args)
    options = parse_args(remove_ros_args(["bag_record"] + argv)[1:])
    try:
        writer = BagWriter(options.output, options.storage)
    except BagError as error:
        print(f"bag_record: {error}", file=sys.stderr)
        sys.exit(2)
    prepare_dds()
    rclpy.init(args=["bag_record"] + argv)
    node = BagRecorder(writer, options.topics, options.all, options.compress, options.jpeg_quality)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    if options.duration > 0:
        node.create_timer(options.duration, lambda: executor.shutdown(timeout_sec=0))
    spin_until_shutdown(executor)
    try:
        counts, unfinished = node.close(), None
    except BagError as error:
        counts, unfinished = dict(node.writer.counts), error
    left_out, failed, lost = node.left_out, node.write_failures, node.writer.lost
    node.destroy_node()
    rclpy.try_shutdown()
    for what, by_topic in (("could not be written", failed), ("were written, then lost with a failed write", lost)):
        if by_topic:
            print(f"bag_record: {sum(by_topic.values())} messages {what} (see the log): "
                  f"{per_topic(by_topic)}", file=sys.stderr)
    if unfinished is not None:
        # at least: the chunk being written when the disk filled may have reached it whole
        print(f"bag_record: at least {sum(counts.values())} messages are on disk in {options.output}; "
              f"{unfinished}", file=sys.stderr)
        sys.exit(1)
    print(f"bag_record: wrote {sum(counts.values())} messages to {options.output} "
          f"({per_topic(counts) or 'no topics'})"
          + (f"; left out {sum(left_out.values())} malformed frames "
             f"({per_topic(left_out)})" if left_out else ""))


if __name__ == "__main__":
    main()
