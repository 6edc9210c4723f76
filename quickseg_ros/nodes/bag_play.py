"""Publish the messages of a rosbag2 bag back into the graph, byte for byte.

    bag_play BAG [--rate R] [--topics T ...] [--loop] [--wait-for-subscribers S]

Messages are published as their recorded serialized bytes at the recorded timing divided by
--rate, on reliable publishers (which best-effort subscribers also receive).
"""
from __future__ import annotations

import argparse
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.utilities import remove_ros_args

from ..bag_io import BagError, bag_topics, read_messages
from ..ros_helpers import import_message_type, prepare_dds, reliable_qos


class BagPlayer(Node):
    def __init__(self, path: str, topics: list[str] | None, **kwargs):
        super().__init__("bag_player", **kwargs)
        self.path = path
        available = bag_topics(path)
        missing = sorted(set(topics or []) - set(available))
        if missing:
            raise BagError(f"bag '{path}' has no topic {', '.join(missing)}; it has {', '.join(sorted(available))}")
        self.topics = sorted(topics or available)
        self.publishers_by_topic = {}
        for topic in self.topics:
            msgtype, _ = available[topic]
            self.publishers_by_topic[topic] = self.create_publisher(import_message_type(msgtype), topic,
                                                                    reliable_qos(1000))

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p in self.publishers_by_topic.values()):
                return True
            time.sleep(0.05)
        return False

    def play(self, rate: float = 1.0) -> int:
        start_wall, start_stamp, count = None, None, 0
        for message in read_messages(self.path, self.topics):
            if start_wall is None:
                start_wall, start_stamp = time.monotonic(), message.timestamp_ns
            due = start_wall + (message.timestamp_ns - start_stamp) * 1e-9 / rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.publishers_by_topic[message.topic].publish(message.data)
            count += 1
        return count


def main(args=None) -> None:
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(prog="bag_play", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag")
    parser.add_argument("-r", "--rate", type=float, default=1.0, help="speed factor (2 = twice as fast)")
    parser.add_argument("--topics", nargs="+", help="only these topics")
    parser.add_argument("-l", "--loop", action="store_true")
    parser.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="S",
                        help="wait up to S seconds for a subscriber on every topic before playing")
    parser.add_argument("--linger", type=float, default=1.0, metavar="S",
                        help="keep the publishers alive S seconds after the last message")
    options = parser.parse_args(remove_ros_args(["bag_play"] + argv)[1:])
    if options.rate <= 0:
        parser.error("--rate must be > 0")
    prepare_dds()
    rclpy.init(args=["bag_play"] + argv)
    try:
        node = BagPlayer(options.bag, options.topics)
    except BagError as error:
        print(f"bag_play: {error}", file=sys.stderr)
        rclpy.try_shutdown()
        sys.exit(2)
    try:
        if options.wait_for_subscribers and not node.wait_for_subscribers(options.wait_for_subscribers):
            node.get_logger().warning("not every topic has a subscriber; playing anyway")
        while True:
            count = node.play(options.rate)
            node.get_logger().info(f"published {count} messages from {options.bag}")
            if not options.loop:
                break
        time.sleep(options.linger)  # reliable delivery of the last messages needs the writer alive
    except KeyboardInterrupt:
        pass
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
