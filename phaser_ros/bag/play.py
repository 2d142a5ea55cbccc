"""Replay a rosbag2 bag with its recorded timing (``phaser-ros play``).

:class:`Player` republishes the stored serialized messages unchanged
(``publisher.publish(bytes)``; no decode) at the recorded times scaled by
``rate``, in one thread sleeping to absolute deadlines.  Options are named
and behave as ``ros2 bag play``'s:

``-r/--rate R``
    playback speed factor (2 = twice as fast).
``-l/--loop``
    start again at the end.
``--clock [HZ]``
    publish ``rosgraph_msgs/Clock`` on ``/clock`` at HZ (default 40 when
    given without a value) carrying the bag time being played, so nodes
    with ``use_sim_time:=true`` follow the bag's clock.
``--topics T ...``
    play only these topics.
``-m/--remap OLD:=NEW ...``
    publish topic OLD on NEW.
``-d/--delay S``, ``--start-offset S``, ``--wait-for-all-acked MS``
    as in ros2 bag play.

Publishers use the QoS profile the recorded publishers offered (when they
all agree; otherwise the rosbag2 default, reliable and volatile), with keep
last history of depth ``max(recorded depth, 1000)`` so that a slow reliable
subscriber loses nothing in a fast replay.  ``--wait-for-subscribers S``
(not in ros2 bag play) waits up to S seconds until every played topic has a
subscriber, then 0.5 s more for the subscribers to discover the player,
before starting, so that a replay into freshly started nodes does not lose
its first messages to discovery.

Topics whose message type is not installed for Python are skipped with a
note.  The bag is only read.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional

from phaser_ros.bag.io import BagError, BagReader
from phaser_ros.ros.stamps import set_time

__all__ = ["Player", "PlaySummary", "rclpy_qos", "parse_remaps", "main"]

#: ``ros2 bag play --clock`` without a value publishes at this rate (Hz).
DEFAULT_CLOCK_HZ = 40.0
#: minimum keep-last depth of the replay publishers
MIN_DEPTH = 1000
#: with --wait-for-subscribers: time left for the subscribers to discover the
#: player once it sees them (s); see Player._wait_subscribers
SUBSCRIBER_SETTLE_S = 0.5


def parse_remaps(items: Iterable[str]) -> dict[str, str]:
    """Parse ``OLD:=NEW`` remappings into ``{'/old': '/new'}``.

    Raises
    ------
    ValueError
        An item without ``:=`` or with an empty side.
    """
    out: dict[str, str] = {}
    for item in items or ():
        old, sep, new = str(item).partition(":=")
        if not sep or not old.strip() or not new.strip():
            raise ValueError(f"remap {item!r} is not of the form OLD:=NEW")
        old, new = old.strip(), new.strip()
        out[old if old.startswith("/") else "/" + old] = new if new.startswith("/") else "/" + new
    return out


def _duration(t):
    from rclpy.duration import Duration

    return Duration(nanoseconds=int(t.sec) * 1_000_000_000 + int(t.nsec))


def rclpy_qos(offered: list, min_depth: int = MIN_DEPTH):
    """The publisher QoS for replaying a topic recorded with ``offered`` profiles.

    Same rule as rosbag2 (``adapt_offer_to_recorded_offers``): when all
    recorded profiles agree on the policies that affect compatibility
    (reliability, durability, deadline, liveliness and its lease), that
    profile is offered; otherwise the default (reliable, volatile).  History
    is keep-last with depth ``max(recorded depth, min_depth)``.
    """
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    depth = max([min_depth] + [int(q.depth) for q in offered or ()])
    default = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
    if not offered:
        return default

    def key(q):
        return (q.reliability, q.durability, q.deadline, q.liveliness,
                q.liveliness_lease_duration)

    if len({key(q) for q in offered}) != 1:
        return default
    q = offered[0]

    def policy(enum, value, fallback):
        try:
            member = enum[value.name]
        except KeyError:
            return fallback
        return fallback if member.name in ("UNKNOWN", "BEST_AVAILABLE") else member

    profile = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=policy(ReliabilityPolicy, q.reliability, ReliabilityPolicy.RELIABLE),
        durability=policy(DurabilityPolicy, q.durability, DurabilityPolicy.VOLATILE),
        liveliness=policy(LivelinessPolicy, q.liveliness, LivelinessPolicy.SYSTEM_DEFAULT),
        avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions))
    for name in ("deadline", "lifespan", "liveliness_lease_duration"):
        t = getattr(q, name)
        if t.sec or t.nsec:
            setattr(profile, name, _duration(t))
    return profile


@dataclass
class PlaySummary:
    """What a replay published: per-topic counts, loops, wall time, notes."""

    counts: dict[str, int] = field(default_factory=dict)
    loops: int = 0
    clock_messages: int = 0
    wall_s: float = 0.0
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        total = sum(self.counts.values())
        out = [f"published {total} messages on {len(self.counts)} topics in "
               f"{self.wall_s:.2f} s ({self.loops} pass(es))"
               + (f", {self.clock_messages} /clock" if self.clock_messages else "")]
        for name, n in sorted(self.counts.items()):
            out.append(f"  {name}: {n}")
        out.extend(self.notes)
        return out


class Player:
    """Republish a bag's messages with their recorded timing.

    Parameters
    ----------
    bag : str, Path or BagReader
        The bag (opened read-only here if a path).
    rate : float
        Speed factor (> 0).
    loop : bool
        Replay again from the start at the end (until stopped).
    clock_hz : float
        Publish ``/clock`` at this rate (Hz); 0 = no clock.
    topics : iterable of str, optional
        Play only these topics (default all).
    remap : dict or iterable of 'OLD:=NEW', optional
        Topic remappings.
    delay_s : float
        Wait this long before starting, seconds.
    start_offset_s : float
        Skip the first ``start_offset_s`` seconds of the bag.
    wait_for_subscribers_s : float
        Before starting, wait up to this long for every played topic (and
        ``/clock``) to have a subscriber; 0 = do not wait.
    wait_for_all_acked_ms : float
        At the end, wait up to this long for reliable subscribers to
        acknowledge everything (``ros2 bag play --wait-for-all-acked``).
    context : rclpy.context.Context, optional
    node_name : str
    log : callable, optional
        ``log(line)`` for progress lines.

    Raises
    ------
    ValueError
        Bad rate, clock rate, offsets or remappings.
    BagError
        The bag cannot be read, or a requested topic is not in it.
    """

    def __init__(self, bag, *, rate: float = 1.0, loop: bool = False, clock_hz: float = 0.0,
                 topics: Optional[Iterable[str]] = None, remap=None, delay_s: float = 0.0,
                 start_offset_s: float = 0.0, wait_for_subscribers_s: float = 0.0,
                 wait_for_all_acked_ms: float = 0.0, context=None,
                 node_name: str = "phaser_player",
                 log: Optional[Callable[[str], None]] = None) -> None:
        for name, value in (("rate", rate), ("clock_hz", clock_hz), ("delay_s", delay_s),
                            ("start_offset_s", start_offset_s),
                            ("wait_for_subscribers_s", wait_for_subscribers_s),
                            ("wait_for_all_acked_ms", wait_for_all_acked_ms)):
            bad = not math.isfinite(value) or value < 0 or (name == "rate" and value == 0)
            if bad:
                need = "> 0" if name == "rate" else ">= 0"
                raise ValueError(f"{name} must be finite and {need}, got {value!r}")
        self.rate = float(rate)
        self.loop = bool(loop)
        self.clock_hz = float(clock_hz)
        self.delay_s = float(delay_s)
        self.start_offset_s = float(start_offset_s)
        self.wait_for_subscribers_s = float(wait_for_subscribers_s)
        self.wait_for_all_acked_ms = float(wait_for_all_acked_ms)
        self.remap = dict(remap) if isinstance(remap, dict) else parse_remaps(remap or ())
        self.context = context
        self.node_name = node_name
        self._log = log or (lambda line: None)
        self._own_reader = not isinstance(bag, BagReader)
        self.reader = BagReader(bag) if self._own_reader else bag
        if topics is not None:
            wanted = [t if t.startswith("/") else "/" + t for t in topics]
            missing = [t for t in wanted if t not in self.reader.topics]
            if missing:
                have = ", ".join(sorted(self.reader.topics)) or "none"
                self.close()
                raise BagError(f"{self.reader.path}: no topic {', '.join(missing)} in the bag "
                               f"(topics: {have})")
            self.topics = wanted
        else:
            self.topics = sorted(self.reader.topics)
        for old in self.remap:
            if old not in self.topics:
                self._log(f"note: remap of {old}: not a played topic")
        self.stop_event = threading.Event()
        self.summary = PlaySummary()

    def close(self) -> None:
        """Close the bag if this player opened it."""
        if self._own_reader:
            self.reader.close()

    # --------------------------------------------------------------- run
    def run(self) -> PlaySummary:
        """Play the bag (blocking) until its end, or until :meth:`stop`; return a summary."""
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        from phaser_ros.bag.record import message_class

        summary = self.summary
        node = Node(self.node_name, context=self.context, start_parameter_services=False,
                    enable_rosout=False)
        try:
            pubs: dict[str, object] = {}
            for name in self.topics:
                info = self.reader.topics[name]
                cls = message_class(info.msgtype)
                if cls is None:
                    summary.notes.append(f"note: skipping {name}: message type {info.msgtype} "
                                         "is not installed for Python")
                    continue
                out = self.remap.get(name, name)
                pubs[name] = node.create_publisher(cls, out, rclpy_qos(info.offered_qos))
                summary.counts[out] = 0
            clock_pub = None
            if self.clock_hz > 0:
                from rosgraph_msgs.msg import Clock

                clock_pub = node.create_publisher(
                    Clock, "/clock", QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                                reliability=ReliabilityPolicy.RELIABLE,
                                                durability=DurabilityPolicy.VOLATILE))
            self._wait_subscribers(list(pubs.values()) + ([clock_pub] if clock_pub else []))
            if self.delay_s > 0:
                self.stop_event.wait(self.delay_s)
            t_start = time.monotonic()
            while not self.stop_event.is_set():
                self._play_once(pubs, clock_pub)
                summary.loops += 1
                if not self.loop:
                    break
            summary.wall_s = time.monotonic() - t_start
            if self.wait_for_all_acked_ms > 0:
                from rclpy.duration import Duration

                timeout = Duration(nanoseconds=int(self.wait_for_all_acked_ms * 1e6))
                for pub in pubs.values():
                    pub.wait_for_all_acked(timeout)
        finally:
            node.destroy_node()
        return summary

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe)."""
        self.stop_event.set()

    def _wait_subscribers(self, pubs: list) -> None:
        if self.wait_for_subscribers_s <= 0 or not pubs:
            return
        deadline = time.monotonic() + self.wait_for_subscribers_s
        while not self.stop_event.is_set():
            waiting = [p.topic_name for p in pubs if p.get_subscription_count() < 1]
            if not waiting:
                # DDS matching is asymmetric: the publisher sees the subscriber
                # before the subscriber has discovered the publisher, and a
                # reader drops samples of a writer it does not know yet (seen:
                # the first ~100 ms of a replay lost).  There is no event for
                # the far side; give it SUBSCRIBER_SETTLE_S.
                self.stop_event.wait(SUBSCRIBER_SETTLE_S)
                return
            if time.monotonic() >= deadline:
                self.summary.notes.append(
                    f"note: no subscriber on {', '.join(waiting)} after "
                    f"{self.wait_for_subscribers_s:g} s; playing anyway")
                return
            self.stop_event.wait(0.01)

    def _play_once(self, pubs: dict, clock_pub) -> None:
        reader = self.reader
        counts = self.summary.counts
        remap = self.remap
        rate = self.rate
        bag0 = reader.start_ns + int(self.start_offset_s * 1e9)
        wall0 = time.monotonic_ns()
        stop = self.stop_event
        clock_msg = None
        clock_period_ns = 0
        next_clock = 0
        if clock_pub is not None:
            from rosgraph_msgs.msg import Clock

            clock_msg = Clock()
            clock_period_ns = int(1e9 / self.clock_hz)
            next_clock = wall0

        def publish_clock(now_wall: int) -> None:
            bag_t = bag0 + int((now_wall - wall0) * rate)
            set_time(clock_msg.clock, bag_t)
            clock_pub.publish(clock_msg)
            self.summary.clock_messages += 1

        def sleep_until(target_wall: int) -> bool:
            """Sleep until target, publishing /clock ticks on the way; False if stopped."""
            nonlocal next_clock
            while True:
                now = time.monotonic_ns()
                if clock_pub is not None and now >= next_clock:
                    publish_clock(now)
                    next_clock += clock_period_ns
                    if next_clock < now:  # fell behind: do not burst
                        next_clock = now + clock_period_ns
                    continue
                if now >= target_wall:
                    return True
                wake = target_wall if clock_pub is None else min(target_wall, next_clock)
                if stop.wait(max(0.0, (wake - now) / 1e9)):
                    return False

        for topic, ts, data in reader.messages(pubs):
            if ts < bag0:
                continue
            target = wall0 + int((ts - bag0) / rate)
            if not sleep_until(target):
                return
            pubs[topic].publish(bytes(data))
            counts[remap.get(topic, topic)] += 1


# ------------------------------------------------------------------ command


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="phaser-ros play",
        description="Replay a rosbag2 bag with its recorded timing (options as ros2 bag play's).")
    p.add_argument("bag", metavar="BAG", help="bag directory, or a .mcap / .db3 file")
    p.add_argument("-r", "--rate", type=float, default=1.0, help="speed factor (default 1)")
    p.add_argument("-l", "--loop", action="store_true", help="loop the playback")
    p.add_argument("--clock", type=float, nargs="?", const=DEFAULT_CLOCK_HZ, default=0.0,
                   metavar="HZ", help=f"publish /clock at HZ (default {DEFAULT_CLOCK_HZ:g} "
                   "when given without a value)")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics")
    p.add_argument("-m", "--remap", nargs="+", metavar="OLD:=NEW", default=[],
                   help="topic remappings")
    p.add_argument("-d", "--delay", type=float, default=0.0, metavar="S",
                   help="sleep S seconds before playing")
    p.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                   help="start S seconds into the bag")
    p.add_argument("--wait-for-all-acked", type=float, default=0.0, metavar="MS",
                   help="at the end, wait up to MS ms for reliable subscribers to acknowledge")
    p.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="S",
                   help="(phaser_ros) wait up to S s for a subscriber on every played topic")
    return p


def main(argv: Optional[list[str]] = None) -> int:
    """``phaser-ros play BAG [--rate R] [--loop] [--clock HZ] [--topics ...] [--remap ...]``."""
    from phaser_ros.ros.processes import split_ros_args

    argv, ros_args = split_ros_args(list(sys.argv[1:] if argv is None else argv))
    args = _parser().parse_args(argv)

    def log(line: str) -> None:
        print(f"[play] {line}", file=sys.stderr, flush=True)

    try:
        player = Player(args.bag, rate=args.rate, loop=args.loop, clock_hz=args.clock,
                        topics=args.topics, remap=args.remap, delay_s=args.delay,
                        start_offset_s=args.start_offset,
                        wait_for_subscribers_s=args.wait_for_subscribers,
                        wait_for_all_acked_ms=args.wait_for_all_acked, log=log)
    except (BagError, ValueError) as exc:
        print(f"phaser-ros play: error: {exc}", file=sys.stderr)
        return 2
    for note in player.reader.notes:
        log(f"note: {note}")
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    def _on_signal(signum, frame) -> None:
        if player.stop_event.is_set():
            raise KeyboardInterrupt
        player.stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)
    rclpy.init(args=["phaser-ros-play", *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    try:
        info = player.reader
        log(f"playing {info.path} ({info.storage}, {info.message_count} messages, "
            f"{(info.end_ns - info.start_ns) / 1e9:.2f} s) at rate {args.rate:g}"
            + (f", /clock at {args.clock:g} Hz" if args.clock else ""))
        summary = player.run()
        for line in summary.lines():
            log(line)
    except BagError as exc:
        print(f"phaser-ros play: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    finally:
        player.close()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

