"""Record topics of the live graph into a rosbag2 bag (version 9, sqlite3 or mcap).

    bag_record -o OUTPUT [--storage sqlite3|mcap] (--all | TOPIC ...) [--duration S]

Messages are stored as received (serialized bytes), stamped with the receive time, with
their full definitions, so `ros2 bag info/play` on a Jazzy machine read the bag. Topics may
appear after the recorder starts; it subscribes as soon as they do, with a QoS that matches
their publishers. Ctrl-C or SIGTERM closes the bag properly.
"""
from __future__ import annotations

import argparse
import sys
import threading

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.utilities import remove_ros_args

from ..bag_io import STORAGES, BagError, BagWriter
from ..ros_helpers import import_message_type, prepare_dds, spin_until_shutdown, subscription_qos_for


class BagRecorder(Node):
    def __init__(self, writer: BagWriter, topics: list[str], record_all: bool, **kwargs):
        super().__init__("bag_recorder", **kwargs)
        self.writer = writer
        self.wanted = set(topics)
        self.record_all = record_all
        self._lock = threading.Lock()
        self._recorded_topics = {}
        self.create_timer(0.2, self._discover)
        self.create_timer(5.0, self._report)
        self._discover()

    def _discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self._recorded_topics or not (self.record_all or topic in self.wanted):
                continue
            if self.record_all and topic in ("/rosout", "/parameter_events"):
                continue
            msgtype = types[0]
            try:
                msg_class = import_message_type(msgtype)
                with self._lock:
                    self.writer.add_topic(topic, msgtype)
            except (ValueError, BagError) as error:
                self.get_logger().error(f"not recording {topic}: {error}", once=True)
                self._recorded_topics[topic] = None
                continue
            self._recorded_topics[topic] = self.create_subscription(
                msg_class, topic, lambda data, t=topic: self._store(t, data),
                subscription_qos_for(self, topic), raw=True)
            self.get_logger().info(f"recording {topic} ({msgtype})")

    def _store(self, topic: str, data: bytes) -> None:
        with self._lock:
            if self.writer is not None:
                self.writer.write(topic, self.get_clock().now().nanoseconds, data)

    def _report(self) -> None:
        counts = ", ".join(f"{t}: {n}" for t, n in sorted(self.writer.counts.items())) or "nothing yet"
        missing = sorted(self.wanted - set(self._recorded_topics))
        self.get_logger().info(f"recorded {counts}" + (f"; waiting for {', '.join(missing)}" if missing else ""))

    def close(self) -> dict[str, int]:
        with self._lock:
            counts = dict(self.writer.counts)
            self.writer.close()
        return counts


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="bag_record", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("topics", nargs="*", help="topics to record")
    parser.add_argument("-a", "--all", action="store_true", help="record every topic")
    parser.add_argument("-o", "--output", required=True, help="bag folder to create")
    parser.add_argument("-s", "--storage", choices=sorted(STORAGES), default="sqlite3")
    parser.add_argument("-d", "--duration", type=float, default=0.0, help="stop after S seconds (0 = until Ctrl-C)")
    options = parser.parse_args(argv)
    if not options.topics and not options.all:
        parser.error("name topics to record, or --all")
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
    node = BagRecorder(writer, options.topics, options.all)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    if options.duration > 0:
        node.create_timer(options.duration, lambda: executor.shutdown(timeout_sec=0))
    spin_until_shutdown(executor)
    counts = node.close()
    node.destroy_node()
    rclpy.try_shutdown()
    print(f"bag_record: wrote {sum(counts.values())} messages to {options.output} "
          f"({', '.join(f'{t}: {n}' for t, n in sorted(counts.items())) or 'no topics'})")


if __name__ == "__main__":
    main()
