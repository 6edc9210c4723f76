"""Publish the messages of a rosbag2 bag back into the graph, byte for byte.

    bag_play BAG [--rate R] [--topics T ...] [--loop] [--wait-for-subscribers S] [--clock [HZ]]

Messages are published as their recorded serialized bytes at the recorded timing divided by
--rate, on reliable publishers (which best-effort subscribers also receive). Progress (messages,
the bag's time, ETA) is printed every few seconds.

``--clock`` also publishes the bag's time on /clock (rosgraph_msgs/Clock, 40 Hz by default), as
``ros2 bag play --clock`` does: nodes started with ``use_sim_time:=true`` then live in the bag's
time, so what they stamp lines up with the recorded messages.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Optional

import rclpy
from builtin_interfaces.msg import Time
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.utilities import remove_ros_args
from rosgraph_msgs.msg import Clock

from ..bag_io import BagError, open_reader, read_messages
from ..progress import Progress
from ..ros_helpers import import_message_type, prepare_dds, reliable_qos


def clock_msg(stamp_ns: int) -> Clock:
    return Clock(clock=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9))


class BagPlayer(Node):
    def __init__(self, path: str, topics: list[str] | None, clock_hz: float = 0.0, **kwargs):
        super().__init__("bag_player", **kwargs)
        self.path = path
        reader = open_reader(path)  # its topics, and its last stamp: where the clock stops
        available = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        self.end_ns = reader.end_time - 1  # rosbags' end is one past the last stamp
        reader.close()
        missing = sorted(set(topics or []) - set(available))
        if missing:
            raise BagError(f"bag '{path}' has no topic {', '.join(missing)}; it has {', '.join(sorted(available))}")
        self.topics = sorted(topics or available)
        self.message_count = sum(available[t][1] for t in self.topics)
        self.publishers_by_topic = {}
        for topic in self.topics:
            msgtype, _ = available[topic]
            self.publishers_by_topic[topic] = self.create_publisher(import_message_type(msgtype), topic,
                                                                    reliable_qos(1000))
        self.clock_hz = clock_hz
        # as rosbag2's player: the sim-time clock is a plain keep-last-1 topic
        self.clock_pub = self.create_publisher(Clock, "/clock", QoSProfile(depth=1)) if clock_hz > 0 else None
        self._bag_time = None  # (wall monotonic, bag ns, rate): the bag's time now, for the clock
        self._bag_time_lock = threading.Lock()

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p in self.publishers_by_topic.values()):
                return True
            time.sleep(0.05)
        return False

    def bag_time_ns(self) -> Optional[int]:
        """The bag's time now (its first message's stamp plus the time played x the rate), None
        before playing."""
        with self._bag_time_lock:
            if self._bag_time is None:
                return None
            wall, stamp, rate = self._bag_time
        return stamp + int((time.monotonic() - wall) * rate * 1e9)

    def publish_clock(self, stop: threading.Event) -> None:
        """Publish the bag's time on /clock at clock_hz until ``stop``, never past the bag's last
        stamp: time stands at the bag's end, it neither runs on nor steps back to it."""
        while not stop.wait(1.0 / self.clock_hz):
            now = self.bag_time_ns()
            if now is not None:
                self.clock_pub.publish(clock_msg(min(now, self.end_ns)))

    def play(self, rate: float = 1.0, progress: Optional[Progress] = None) -> int:
        """The number of messages published."""
        start_wall, start_stamp, count, stamp = None, None, 0, None
        for message in read_messages(self.path, self.topics):
            if start_wall is None:
                start_wall, start_stamp = time.monotonic(), message.timestamp_ns
                with self._bag_time_lock:
                    self._bag_time = (start_wall, start_stamp, rate)
                if self.clock_pub is not None:  # so the first message already comes at the bag's time
                    self.clock_pub.publish(clock_msg(start_stamp))
                    time.sleep(0.05)
            due = start_wall + (message.timestamp_ns - start_stamp) * 1e-9 / rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.publishers_by_topic[message.topic].publish(message.data)
            count, stamp = count + 1, message.timestamp_ns
            if progress is not None:
                progress.update(count, f"bag time {(stamp - start_stamp) * 1e-9:.1f} s")
        if progress is not None and count:
            progress.update(count, f"bag time {(stamp - start_stamp) * 1e-9:.1f} s", force=True)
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
    parser.add_argument("--clock", type=float, nargs="?", const=40.0, default=None, metavar="HZ",
                        help="publish the bag's time on /clock at HZ (40 when no HZ is given)")
    options = parser.parse_args(remove_ros_args(["bag_play"] + argv)[1:])
    if options.rate <= 0:
        parser.error("--rate must be > 0")
    if options.clock is not None and not 0 < options.clock <= 1000:
        parser.error(f"--clock must be in (0, 1000] Hz, got {options.clock:g}")
    prepare_dds()
    rclpy.init(args=["bag_play"] + argv)
    try:
        node = BagPlayer(options.bag, options.topics, options.clock or 0.0)
    except BagError as error:
        print(f"bag_play: {error}", file=sys.stderr)
        rclpy.try_shutdown()
        sys.exit(2)
    stop_clock = threading.Event()
    clock = None
    if node.clock_pub is not None:
        clock = threading.Thread(target=node.publish_clock, args=(stop_clock,), daemon=True)
        clock.start()
    try:
        if options.wait_for_subscribers and not node.wait_for_subscribers(options.wait_for_subscribers):
            node.get_logger().warning("not every topic has a subscriber; playing anyway")
        while True:
            progress = Progress("play", node.message_count, "messages", interval_s=5.0)
            count = node.play(options.rate, progress)
            node.get_logger().info(f"published {count} messages from {options.bag}")
            if not options.loop:
                break
        time.sleep(options.linger)  # reliable delivery of the last messages needs the writer alive
    except KeyboardInterrupt:
        pass
    stop_clock.set()
    if clock is not None:
        clock.join(timeout=2.0)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
