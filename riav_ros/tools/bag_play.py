"""riav-bag-play: live playback of an MCAP or sqlite3 bag into DDS, a small stand-in for ``ros2 bag play``.

    riav-bag-play INPUT [--rate 1.0] [--clock [--clock-hz 40]] [--loop] [--topics /a /b]
                  [--remap /old:=/new ...] [--start-paused | --delay SEC] [--wait-for-subscribers [--wait-timeout 30]]
                  [--ros-args ...]

It publishes the recorded CDR bytes unchanged (raw publish: no deserialisation, bit-identical on the wire)
with each topic's recorded QoS (``riav_ros.bag.playback_qos``; reliable/volatile/depth 10 if the bag has
none), paced by the messages' log times divided by ``--rate`` (0 = as fast as possible).

* ``--clock`` publishes ``/clock`` (rosgraph_msgs/Clock, the bag's log time) before every message and at
  ``--clock-hz`` in between, for nodes running with ``use_sim_time:=true``.
* Starting: DDS drops messages sent before a subscriber has matched (VOLATILE has no late joiners).
  ``--start-paused`` waits for Enter on stdin (EOF counts: with stdin at /dev/null it starts at once);
  ``--delay SEC`` waits SEC seconds; ``--wait-for-subscribers`` then waits until every played topic has
  a subscriber, at most ``--wait-timeout`` seconds (default 30, 0 = forever; then exit 1 naming the topics
  without one). They combine in that order.
* ``--remap /old:=/new`` renames a bag topic (``--ros-args -r /old:=/new`` works as well).
* INPUT is an MCAP or a sqlite3 (``.db3``) bag (riav_ros.bag.open_bag); topics whose type is not installed
  here (e.g. ``/tf``: no tf2_msgs wheel) are not played.
* Exit status 0 at the end of the bag and on SIGINT/SIGTERM; 1 if the bag cannot be opened or the
  subscribers never came; 2 for usage. A signal only sets a stop request (riav_core.stop_signal), which
  every wait and the playback loop poll within SLICE_S; rclpy installs no signal handlers, so nothing
  shuts the context down under a publish.
"""
from __future__ import annotations

import argparse
import logging
import os
import select
import sys
import threading
import time
from typing import Sequence

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from riav_core.stop_signal import StopRequest
from riav_core.text import clip_repr
from riav_ros.bag import BagError, BagReaderBase, message_class, open_bag, playback_qos

SLICE_S = 0.02  # longest sleep between checks for shutdown and clock ticks


def _parse_args(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="riav-bag-play", description="Play an MCAP or sqlite3 bag into ROS 2 (raw CDR).",
                                 epilog="Everything after --ros-args goes to rclpy.")
    ap.add_argument("input", help="bag directory or .mcap file")
    ap.add_argument("--rate", type=float, default=1.0, help="playback speed factor; 0 = as fast as possible")
    ap.add_argument("--clock", action="store_true", help="publish /clock (rosgraph_msgs/Clock) from the bag")
    ap.add_argument("--clock-hz", type=float, default=40.0, help="/clock rate between messages (default 40)")
    ap.add_argument("--loop", action="store_true", help="play again from the start until interrupted")
    ap.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these (bag) topics")
    ap.add_argument("--remap", action="append", default=[], metavar="OLD:=NEW", help="rename a topic")
    ap.add_argument("--start-paused", action="store_true", help="wait for Enter on stdin before playing")
    ap.add_argument("--delay", type=float, default=0.0, help="seconds to wait before playing")
    ap.add_argument("--wait-for-subscribers", action="store_true",
                    help="before playing, wait until every played topic has a subscriber")
    ap.add_argument("--wait-timeout", type=float, default=30.0, metavar="SEC",
                    help="--wait-for-subscribers gives up after SEC seconds and exits 1 (default 30; 0 = forever)")
    args = ap.parse_args(argv)
    if args.rate < 0 or args.delay < 0 or args.clock_hz <= 0 or args.wait_timeout < 0:
        ap.error("--rate, --delay and --wait-timeout must be >= 0 and --clock-hz > 0")
    remaps = {}
    for item in args.remap:
        old, sep, new = item.partition(":=")
        if not sep or not old or not new:
            ap.error(f"--remap expects OLD:=NEW, got {clip_repr(item)}")
        remaps[old] = new
    args.remap = remaps
    return args


class SubscriberTimeout(RuntimeError):
    """--wait-for-subscribers ran out of --wait-timeout with a played topic still unsubscribed."""


class Player:
    """Publishers for the bag's topics and the paced publishing loop (no executor needed: publish only)."""

    def __init__(self, node: Node, reader: BagReaderBase, args: argparse.Namespace,
                 stop_event: threading.Event | None = None) -> None:
        self.node, self.reader, self.args = node, reader, args
        self.stop_event = stop_event or threading.Event()  # set by SIGINT/SIGTERM: playback ends
        self.log = node.get_logger()
        self.pubs: dict[str, Publisher] = {}
        wanted = set(args.topics) if args.topics else None
        for name, info in reader.topics.items():
            if wanted is not None and name not in wanted:
                continue
            cls = message_class(info.type)
            if cls is None:
                self.log.warning(f"{name}: type {clip_repr(info.type)} is not installed here; not played")
                continue
            qos = playback_qos(info.qos)
            self.pubs[name] = node.create_publisher(cls, args.remap.get(name, name), qos)
            self.log.info(f"{name} -> {self.pubs[name].topic_name} [{info.type}] {info.count} msgs, "
                          f"{qos.reliability.name.lower()}/{qos.durability.name.lower()}/depth {qos.depth}")
        if wanted is not None and (missing := wanted - set(reader.topics)):
            self.log.warning(f"not in the bag: {sorted(missing)}")
        self.clock_pub = None
        if args.clock:
            from rosgraph_msgs.msg import Clock
            self._clock_cls = Clock
            self.clock_pub = node.create_publisher(Clock, "/clock", QoSProfile(depth=1))
        self.published = 0

    @property
    def ok(self) -> bool:
        return self.node.context.ok() and not self.stop_event.is_set()

    def _sleep(self, seconds: float) -> bool:
        """Sleep in slices so a stop request is noticed; False once stopping."""
        end = time.monotonic() + seconds
        while self.ok:
            left = end - time.monotonic()
            if left <= 0:
                return True
            time.sleep(min(SLICE_S, left))
        return False

    def _publish_clock(self, t_ns: float) -> None:
        msg = self._clock_cls()
        msg.clock.sec, msg.clock.nanosec = divmod(int(t_ns), 1_000_000_000)
        self.clock_pub.publish(msg)

    def wait_to_start(self) -> bool:
        """--start-paused, --delay, --wait-for-subscribers, in that order; False if shut down meanwhile."""
        if self.args.start_paused:
            print("riav-bag-play: paused, press Enter to start", file=sys.stderr, flush=True)
            try:
                fd = sys.stdin.fileno()
            except (AttributeError, ValueError, OSError):  # no usable stdin: nothing to wait for
                fd = -1
            while self.ok and fd >= 0:
                ready, _, _ = select.select([fd], [], [], 0.1)
                if ready:
                    os.read(fd, 4096)  # any input, or EOF, resumes (bounded read: stdin may be endless)
                    break
        if self.args.delay and not self._sleep(self.args.delay):
            return False
        if self.args.wait_for_subscribers:
            started = last_note = time.monotonic()
            timeout = self.args.wait_timeout
            while self.ok and (waiting := [p.topic_name for p in self.pubs.values()
                                           if p.get_subscription_count() == 0]):
                if timeout and time.monotonic() - started > timeout:
                    raise SubscriberTimeout(
                        f"no subscriber on {', '.join(waiting[:10])}{' ...' if len(waiting) > 10 else ''} after "
                        f"{timeout:g} s; not playing (check the topic names and remaps, play fewer topics with "
                        "--topics, or wait longer with --wait-timeout, 0 = forever)")
                if time.monotonic() - last_note > 5.0:
                    self.log.info(f"waiting for subscribers on {waiting}")
                    last_note = time.monotonic()
                time.sleep(SLICE_S)
        return self.ok

    def play_once(self) -> bool:
        """One pass over the bag; False if interrupted by shutdown."""
        rate, wall0, bag0 = self.args.rate, time.monotonic(), None
        clock_period = 1.0 / self.args.clock_hz
        next_clock = wall0
        for raw in self.reader.raw_messages(topics=list(self.pubs)):
            if bag0 is None:
                bag0 = raw.log_time_ns
            if rate > 0:
                due = wall0 + (raw.log_time_ns - bag0) / 1e9 / rate
                while (now := time.monotonic()) < due:
                    if not self.ok:
                        return False
                    step = min(SLICE_S, due - now)
                    if self.clock_pub is not None:
                        if now >= next_clock:
                            self._publish_clock(bag0 + (now - wall0) * rate * 1e9)
                            next_clock = now + clock_period
                        step = min(step, max(next_clock - now, 1e-3))
                    time.sleep(step)
            if not self.ok:
                return False
            if self.clock_pub is not None:
                self._publish_clock(raw.log_time_ns)
            self.pubs[raw.topic].publish(raw.data)
            self.published += 1
        return True

    def drain(self, timeout_s: float = 2.0) -> None:
        """Give reliable subscribers the last samples before the writers go away."""
        for pub in self.pubs.values():
            if pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE and self.ok:
                pub.wait_for_all_acked(Duration(seconds=timeout_s))


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(ours, rclpy's): the ``--ros-args ... [--]`` blocks go to rclpy, everything else to us.

    ``rclpy.utilities.remove_ros_args`` alone is not enough: rcl still takes a bare ``a:=b`` outside
    --ros-args as a (deprecated) remap rule, so it would swallow the value of ``--remap OLD:=NEW``.
    """
    ours, ros, inside = [], [], False
    for tok in argv:
        if tok == "--ros-args":
            inside = True
        elif inside and tok == "--":
            inside = False
        else:
            (ros if inside else ours).append(tok)
            continue
        ros.append(tok)
    return ours, ros


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="riav-bag-play: %(message)s")
    argv = list(sys.argv if argv is None else argv)
    ours, ros = split_ros_args(argv)
    args = _parse_args(ours[1:])
    try:
        reader = open_bag(args.input)
    except (BagError, OSError) as exc:
        print(f"riav-bag-play: cannot open {args.input}: {exc}", file=sys.stderr)
        return 1
    rclpy_args = [argv[0] if argv else "riav-bag-play", *ros]
    if leftover := remove_ros_args(rclpy_args)[1:]:
        print(f"riav-bag-play: not ROS arguments inside --ros-args: {leftover}", file=sys.stderr)
        return 2
    stop = StopRequest()
    with stop.installed(), stop.deferred():  # a signal only sets stop.event, which the player polls
        return _play(reader, args, rclpy_args, stop.event)


def _play(reader: BagReaderBase, args: argparse.Namespace, rclpy_args: list[str],
          stop_event: threading.Event) -> int:
    """rclpy up, the bag played until its end or ``stop_event``, everything released; the exit status."""
    rclpy.init(args=rclpy_args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = rclpy.create_node("riav_bag_play")
        player = Player(node, reader, args, stop_event)
        if not player.pubs:
            node.get_logger().error("nothing to play")
            return 1
        try:
            started = player.wait_to_start()
        except SubscriberTimeout as err:
            node.get_logger().error(str(err))
            return 1
        if started:
            node.get_logger().info(f"playing {args.input} at rate {args.rate:g}" + (" (loop)" if args.loop else ""))
            while player.play_once() and args.loop and player.published:
                pass  # (an empty pass ends the loop instead of spinning)
            player.drain()
        node.get_logger().info(f"published {player.published} messages")
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        reader.close()
        if node is not None:
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001 - the context may already be shut down by a signal
                pass
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
