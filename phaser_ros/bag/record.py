"""Record the ROS graph's topics into a rosbag2 bag (``phaser-ros record``).

:class:`BagRecorder` discovers topics by polling the graph (every
``polling_interval_s``, as ``ros2 bag record``), subscribes to each selected
topic *serialized* (``raw=True``: the bytes are stored as received, no
decode/encode), with a QoS adapted to the publishers' offers (reliable only
if every publisher is, transient-local only if every publisher is; rosbag2's
rule), and writes a version-9 bag through :class:`phaser_ros.bag.io.BagWriter`:
MCAP by default, the offered QoS profiles and the RIHS01 type hash reported by
the publishers per topic, the message definitions of standard and
``msg_defs`` types.  Timestamps are the times the callback ran (wall clock,
ns since the epoch; rclpy 7.1's EventsExecutor cannot pass the middleware's
MessageInfo), or the node clock with ``use_sim_time``, as rosbag2 does.

In-process use (the demo)::

    rec = BagRecorder("run1", topics=None)        # all topics
    rec.start()                                # own node + executor thread
    ...
    summary = rec.stop()                       # closes the bag

``rclpy`` must be initialised (``rclpy.init()``) in the context used.  As a
child process: ``phaser-ros record BAG`` stops cleanly on SIGINT/SIGTERM, and
on SIGUSR1 logs the messages received so far per topic (a ``counts {json}``
line on stderr), so a parent can wait for it to catch up before stopping it.
"""

from __future__ import annotations

import argparse
import collections
import faulthandler
import importlib
import json
import queue
import re
import signal
import sys
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

from phaser_ros.bag.io import (
    COMPRESSION_MODES,
    STORAGES,
    BagError,
    BagWriter,
)

__all__ = ["BagRecorder", "RecordSummary", "rosbags_qos", "message_class", "main"]


def message_class(msgtype: str):
    """Import the Python class of ``pkg/msg/Name``; None if it is not installed."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        return None
    try:
        module = importlib.import_module(f"{parts[0]}.msg")
        return getattr(module, parts[2])
    except (ImportError, AttributeError):
        return None


def _qos_time(duration) -> "object":
    from rosbags.interfaces import QosTime

    ns = int(duration.nanoseconds)
    return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)


def rosbags_qos(profile):
    """Convert an ``rclpy.qos.QoSProfile`` into a ``rosbags.interfaces.Qos``.

    Durations keep their nanoseconds exactly (infinite = 9223372036 s
    854775807 ns, as Jazzy's ``ros2 bag record`` stores it).
    """
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
    )

    return Qos(
        history=QosHistory[profile.history.name],
        depth=int(profile.depth),
        reliability=QosReliability[profile.reliability.name],
        durability=QosDurability[profile.durability.name],
        deadline=_qos_time(profile.deadline),
        lifespan=_qos_time(profile.lifespan),
        liveliness=QosLiveliness[profile.liveliness.name],
        liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def _request_qos(endpoints, depth: int):
    """Subscription QoS adapted to the publishers' offers (rosbag2's rule)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    profiles = [e.qos_profile for e in endpoints]
    reliable = bool(profiles) and all(p.reliability == ReliabilityPolicy.RELIABLE
                                      for p in profiles)
    latched = bool(profiles) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                     for p in profiles)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                    else DurabilityPolicy.VOLATILE))


def _type_hash(endpoints) -> str:
    """The RIHS01 string all publishers agree on ('' if none or conflicting)."""
    hashes = set()
    for e in endpoints:
        h = e.topic_type_hash
        if getattr(h, "version", 0) == 1:
            hashes.add("RIHS01_" + bytes(h.value).hex())
    return hashes.pop() if len(hashes) == 1 else ""


def _compile(what: str, regex: Optional[str]):
    if not regex:
        return None
    try:
        return re.compile(regex)
    except re.error as exc:
        raise ValueError(f"{what} {regex!r} is not a regular expression: {exc}") from None


def _hidden(name: str) -> bool:
    return any(part.startswith("_") for part in name.split("/") if part)


class _WriterThread:
    """A :class:`BagWriter` owned by one thread.

    The sqlite3 storage may only be used from the thread that opened it, and
    the subscription callbacks should do as little as possible: they append
    ``(topic, stamp, bytes)`` to a deque (atomic, no lock), which this thread
    drains every ``period_s`` into the storage.  Topic declarations and the
    close go through a queue and are answered with futures.  Write errors
    are kept in :attr:`error` (the first one) and raised at close.
    """

    def __init__(self, path: Path, storage: str, period_s: float = 0.005, **options) -> None:
        self._ops: "queue.SimpleQueue" = queue.SimpleQueue()
        self._pending: "collections.deque" = collections.deque()
        self.append = self._pending.append  # the callbacks' only call
        self.period_s = period_s
        self.error: Optional[BaseException] = None
        ready: Future = Future()
        self._thread = threading.Thread(target=self._run, args=(path, storage, options, ready),
                                        name="phaser-bag-writer", daemon=True)
        self._thread.start()
        ready.result()  # BagError if the bag cannot be created

    def _drain(self, writer: BagWriter) -> None:
        pop = self._pending.popleft
        write = writer.write
        while True:
            try:
                name, ts, data = pop()
            except IndexError:
                return
            try:
                write(name, ts, data)
            except Exception as exc:  # noqa: BLE001 - first one reported at close
                if self.error is None:
                    self.error = exc

    def _run(self, path: Path, storage: str, options: dict, ready: Future) -> None:
        try:
            writer = BagWriter(path, storage, **options)
        except BaseException as exc:  # noqa: BLE001 - handed to the constructor
            ready.set_exception(exc)
            return
        ready.set_result(None)
        while True:
            try:
                op = self._ops.get(timeout=self.period_s)
            except queue.Empty:
                self._drain(writer)
                continue
            self._drain(writer)  # messages before a declaration or the close
            if op[0] == "a":
                fut = op[-1]
                try:
                    fut.set_result(writer.add_topic(*op[1:-1]))
                except BaseException as exc:  # noqa: BLE001
                    fut.set_exception(exc)
            else:
                try:
                    writer.close()
                    op[1].set_result(None)
                except BaseException as exc:  # noqa: BLE001
                    op[1].set_exception(exc)
                return

    def add_topic(self, name: str, msgtype: str, offered, type_hash: str) -> str:
        fut: Future = Future()
        self._ops.put(("a", name, msgtype, offered, type_hash, fut))
        return fut.result()

    def close(self) -> None:
        fut: Future = Future()
        self._ops.put(("c", fut))
        fut.result()
        self._thread.join(timeout=10.0)
        if self.error is not None:
            raise BagError(f"writing the bag failed: {self.error}")


@dataclass
class RecordSummary:
    """What a recording holds: path, per-topic counts, duration, notes."""

    path: Path
    counts: dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        total = sum(self.counts.values())
        out = [f"recorded {total} messages on {len(self.counts)} topics in "
               f"{self.duration_s:.2f} s to {self.path}"]
        for name, n in sorted(self.counts.items()):
            out.append(f"  {name}: {n}")
        out.extend(self.notes)
        return out


class BagRecorder:
    """Record topics of the ROS graph into a new rosbag2 bag.

    Parameters
    ----------
    path : str or Path
        Bag directory to create (must not exist).
    topics : iterable of str, optional
        Topics to record (absolute or relative to the root namespace);
        default all topics (hidden ones only with ``include_hidden``).
    regex : str, optional
        Also record topics matching this regex (``re.fullmatch``); with
        ``regex`` and no ``topics``, only matching topics are recorded.
    storage : {'mcap', 'sqlite3'}
        Storage plugin.
    exclude_regex : str, optional
        Topics matching this regex (``re.fullmatch``) are not recorded.
    include_hidden : bool
        Also record hidden topics (a name part starting with ``_``).
    compression_mode, storage_preset : str
        See :class:`~phaser_ros.bag.io.BagWriter`.
    polling_interval_s : float
        Period of topic discovery, seconds (> 0).
    depth : int
        Subscription queue depth (>= 1); large, so a burst is not lost.
    use_sim_time : bool
        Stamp messages with the node's clock following ``/clock``.
    context : rclpy.context.Context, optional
        Context of the recorder's node (default: the global one).
    node_name : str
        Name of the recorder's node.
    log : callable, optional
        ``log(line)`` for progress lines (default: none).

    Raises
    ------
    ValueError
        Bad storage, interval, depth or regex.
    BagError
        The bag cannot be created (exists already, bad parent directory).
    """

    def __init__(self, path, topics: Optional[Iterable[str]] = None, *,
                 storage: str = "mcap", regex: Optional[str] = None,
                 exclude_regex: Optional[str] = None,
                 include_hidden: bool = False, compression_mode: str = "none",
                 storage_preset: str = "none", polling_interval_s: float = 0.1,
                 depth: int = 1000, use_sim_time: bool = False, context=None,
                 node_name: str = "phaser_recorder",
                 log: Optional[Callable[[str], None]] = None) -> None:
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
        if not (polling_interval_s > 0):
            raise ValueError(f"polling_interval_s must be > 0, got {polling_interval_s!r}")
        if int(depth) < 1:
            raise ValueError(f"depth must be >= 1, got {depth!r}")
        self._regex = _compile("regex", regex)
        self._exclude = _compile("exclude_regex", exclude_regex)
        self.path = Path(path)
        self.topics = None if topics is None else {
            t if t.startswith("/") else "/" + t for t in topics}
        self.storage = storage
        self.include_hidden = include_hidden
        self.polling_interval_s = float(polling_interval_s)
        self.depth = int(depth)
        self.use_sim_time = use_sim_time
        self.context = context
        self.node_name = node_name
        self._log = log or (lambda line: None)
        self._writer = _WriterThread(self.path, storage, compression_mode=compression_mode,
                                     storage_preset=storage_preset)
        self._lock = threading.Lock()
        self._open_gate = [True]
        self._subs: dict[str, object] = {}
        self._skipped: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        self.notes: list[str] = []
        self._node = None
        self._executor = None
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._t0 = 0.0
        self._t1 = 0.0
        self._closed = False
        self.error: Optional[BaseException] = None

    # ------------------------------------------------------------ lifecycle
    def start(self) -> "BagRecorder":
        """Create the node and start discovery and recording on a background thread."""
        from rclpy.node import Node

        from phaser_ros.ros.runtime import make_executor
        from rclpy.parameter import Parameter

        if self._node is not None:
            raise RuntimeError("BagRecorder already started")
        overrides = [Parameter("use_sim_time", Parameter.Type.BOOL, True)] \
            if self.use_sim_time else []
        self._node = Node(self.node_name, context=self.context,
                          parameter_overrides=overrides,
                          start_parameter_services=False, enable_rosout=False)
        # EventsExecutor: ~2.5x less CPU per message than SingleThreadedExecutor
        # (measured: 4 topics x 1 kHz); PHASER_ROS_EXECUTOR=single forces the latter.
        self._executor = make_executor(context=self._node.context)
        self._executor.add_node(self._node)
        self._t0 = time.monotonic()
        self._discover()
        self._node.create_timer(self.polling_interval_s, self._discover)
        self._thread = threading.Thread(target=self._spin, name="phaser-recorder", daemon=True)
        self._thread.start()
        self._log(f"recording to {self.path} ({self.storage})")
        return self

    def _spin(self) -> None:
        ctx = self._node.context
        try:
            while not self._stop.is_set() and ctx.ok():
                self._executor.spin_once(timeout_sec=0.05)
        except BaseException as exc:  # noqa: BLE001 - reported by stop()
            if ctx.ok() and not self._stop.is_set():
                self.error = exc

    def stop(self) -> RecordSummary:
        """Stop recording, close the bag (writes ``metadata.yaml``), return a summary.

        Idempotent; safe after the context was shut down.
        """
        self._stop.set()
        spinning = False
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            spinning = self._thread.is_alive()
        with self._lock:
            if not self._closed:
                self._closed = True
                self._open_gate[0] = False
                self._t1 = time.monotonic()
                if spinning:  # destroying entities under a running executor can deadlock
                    self.notes.append("note: the recorder's executor did not return within "
                                      "10 s; the bag is closed, the node left to the exit")
                elif self._node is not None:
                    try:
                        for sub in self._subs.values():
                            self._node.destroy_subscription(sub)
                        self._executor.shutdown(timeout_sec=1.0)
                        self._node.destroy_node()
                    except Exception:  # noqa: BLE001 - context already gone: nothing to free
                        pass
                try:
                    self._writer.close()
                except BagError as exc:
                    self.error = exc
                for name in sorted(self.topics or ()):
                    if name not in self._subs:
                        why = self._skipped.get(name, "no publisher appeared")
                        self.notes.append(f"note: {name} not recorded: {why}")
        if self.error is not None:
            self.notes.append(f"note: recorder thread stopped: {self.error!r}")
        return RecordSummary(self.path, dict(self.counts), max(0.0, self._t1 - self._t0),
                             list(self.notes))

    def counts_now(self) -> dict[str, int]:
        """Messages received so far per topic (a copy, taken while the callbacks run)."""
        while True:
            try:
                return dict(self.counts)
            except RuntimeError:  # a topic was added during the copy: take it again
                continue

    def __enter__(self) -> "BagRecorder":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------ discovery
    def _wanted(self, name: str) -> bool:
        if self.topics is not None or self._regex is not None:
            return (name in (self.topics or ())
                    or (self._regex is not None and bool(self._regex.fullmatch(name))))
        if not self.include_hidden and _hidden(name):
            return False
        return True

    def _discover(self) -> None:
        node = self._node
        if self._stop.is_set() or node is None:
            return
        try:
            names_types = node.get_topic_names_and_types()
        except Exception:  # noqa: BLE001 - context shutting down
            return
        for name, types in names_types:
            if name in self._subs or name in self._skipped or not self._wanted(name):
                continue
            if self._exclude is not None and self._exclude.fullmatch(name):
                continue
            self._try_subscribe(name, types)

    def _try_subscribe(self, name: str, types: list[str]) -> None:
        node = self._node
        if len(types) != 1:
            self._skip(name, f"several types on the topic ({', '.join(types)})")
            return
        msgtype = types[0]
        endpoints = node.get_publishers_info_by_topic(name)
        if not endpoints:
            return  # subscribers only so far: retry at the next poll
        cls = message_class(msgtype)
        if cls is None:
            self._skip(name, f"message type {msgtype} is not installed for Python")
            return
        offered = [rosbags_qos(e.qos_profile) for e in endpoints]
        type_hash = _type_hash(endpoints)
        with self._lock:
            if self._closed:
                return
            try:
                note = self._writer.add_topic(name, msgtype, offered, type_hash)
            except BagError as exc:
                self._skip(name, str(exc))
                return
            if note:
                self.notes.append(f"note: {note}")
            self.counts[name] = 0
        qos = _request_qos(endpoints, self.depth)
        sim = self.use_sim_time
        clock = node.get_clock()
        append = self._writer.append
        counts = self.counts
        now_ns = time.time_ns
        gate = self._open_gate  # [True] until stop(): no lock per message

        def on_message(data: bytes, _name=name) -> None:
            if gate[0]:
                append((_name, clock.now().nanoseconds if sim else now_ns(), data))
                counts[_name] += 1

        self._subs[name] = node.create_subscription(cls, name, on_message, qos, raw=True)
        self._log(f"subscribed to {name} ({msgtype}, "
                  f"{qos.reliability.name.lower()}, {len(endpoints)} publisher(s))")

    def _skip(self, name: str, why: str) -> None:
        self._skipped[name] = why
        self.notes.append(f"note: skipping {name}: {why}")
        self._log(f"skipping {name}: {why}")

    # ---------------------------------------------------------------- waits
    @property
    def subscribed(self) -> list[str]:
        """Topics being recorded."""
        return sorted(self._subs)


# ------------------------------------------------------------------ command


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="phaser-ros record",
        description="Record the ROS graph's topics to a rosbag2 bag (metadata version 9; "
                    "MCAP by default, as Jazzy's ros2 bag record). Stops on Ctrl-C / SIGTERM; "
                    "on SIGUSR1 logs the messages received so far per topic "
                    "('counts {json}' on stderr).")
    p.add_argument("bag", metavar="BAG", help="bag directory to create (must not exist)")
    p.add_argument("--topics", nargs="+", metavar="TOPIC",
                   help="topics to record (default: all topics, as ros2 bag record -a)")
    p.add_argument("-a", "--all", action="store_true",
                   help="record all topics (the default without --topics)")
    p.add_argument("-e", "--regex", metavar="RE",
                   help="record topics matching RE (re.fullmatch), with --topics if given")
    p.add_argument("-x", "--exclude-regex", "--exclude", dest="exclude", metavar="RE",
                   help="do not record topics matching RE")
    p.add_argument("-s", "--storage", choices=STORAGES, default="mcap",
                   help="storage plugin (default mcap)")
    p.add_argument("--compression-mode", choices=COMPRESSION_MODES, default="none",
                   help="zstd compression of whole files or of each message")
    p.add_argument("--compression-format", choices=("zstd",), default="zstd")
    p.add_argument("--storage-preset-profile", choices=("none", "zstd_fast", "zstd_small"),
                   default="none", help="mcap: zstd-compressed chunks")
    p.add_argument("--include-hidden-topics", action="store_true")
    p.add_argument("--use-sim-time", action="store_true",
                   help="stamp messages with /clock time")
    p.add_argument("-p", "--polling-interval", type=float, default=100.0, metavar="MS",
                   help="topic discovery period, ms (default 100)")
    p.add_argument("--max-duration", type=float, default=0.0, metavar="S",
                   help="stop after S seconds (default: until interrupted)")
    return p


#: a stop (bag closed, node destroyed) that takes longer than this dumps every thread's
#: traceback to stderr (s)
STOP_TRACEBACK_S = 15.0


def main(argv: Optional[list[str]] = None) -> int:
    """``phaser-ros record BAG [--topics ...] [--storage mcap|sqlite3]``; exit code."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from phaser_ros.ros.processes import split_ros_args

    argv, ros_args = split_ros_args(list(sys.argv[1:] if argv is None else argv))
    args = _parser().parse_args(argv)
    if args.polling_interval <= 0:
        print(f"phaser-ros record: error: --polling-interval must be > 0, got "
              f"{args.polling_interval!r}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum, frame) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)
    report = threading.Event()
    signal.signal(signal.SIGUSR1, lambda signum, frame: report.set())

    def log(line: str) -> None:
        print(f"[record] {line}", file=sys.stderr, flush=True)

    rclpy.init(args=["phaser-ros-record", *ros_args],
               signal_handler_options=SignalHandlerOptions.NO)
    rec = None
    try:
        try:
            rec = BagRecorder(args.bag, args.topics, storage=args.storage, regex=args.regex,
                           exclude_regex=args.exclude,
                           include_hidden=args.include_hidden_topics,
                           compression_mode=args.compression_mode,
                           storage_preset=args.storage_preset_profile,
                           polling_interval_s=args.polling_interval / 1000.0,
                           use_sim_time=args.use_sim_time, log=log)
        except (BagError, ValueError) as exc:
            print(f"phaser-ros record: error: {exc}", file=sys.stderr)
            return 2
        rec.start()
        deadline = time.monotonic() + args.max_duration if args.max_duration > 0 else None
        while not stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            if rec.error is not None:
                break
            if report.is_set():
                report.clear()
                log("counts " + json.dumps(rec.counts_now(), sort_keys=True))
            stop.wait(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        # a stop that hangs leaves every thread's traceback in the log (then goes on waiting)
        faulthandler.dump_traceback_later(STOP_TRACEBACK_S, exit=False)
        if rec is not None:
            summary = rec.stop()
            for line in summary.lines():
                log(line)
        rclpy.try_shutdown()
        faulthandler.cancel_dump_traceback_later()
    return 1 if rec is not None and rec.error is not None else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
