"""Small runtime helpers shared by the nodes: executor choice, stamps, logging."""

from __future__ import annotations

import os
import signal
import time

import rclpy
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from .loop import set_fifo

__all__ = [
    "init",
    "ShutdownRequest",
    "make_executor",
    "executor_name",
    "spin",
    "set_stamp",
    "stamp_to_ns",
    "now_ns",
    "default_discovery",
    "realtime_thread",
]

#: wall clock in ns, the same clock as ROS time when use_sim_time is false.
now_ns = time.time_ns


def make_executor(context=None) -> Executor:
    """``rclpy.experimental.EventsExecutor`` if it can be built, else SingleThreadedExecutor.

    The events executor dispatches subscription callbacks with much less
    Python overhead per message, which matters for 1 kHz topics. The
    environment variable ``PHASER_ROS_EXECUTOR=single`` forces the standard
    single-threaded executor (for comparisons).
    """
    if os.environ.get("PHASER_ROS_EXECUTOR", "").lower() == "single":
        return SingleThreadedExecutor(context=context)
    try:
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    except Exception:  # noqa: BLE001 - any failure: fall back to the standard executor
        return SingleThreadedExecutor(context=context)


class ShutdownRequest:
    """SIGINT/SIGTERM handlers that *request* a clean shutdown.

    rclpy's own handlers shut the context down at once, so a node can no
    longer log its shutdown summary to ``/rosout``, and the
    ``KeyboardInterrupt`` lands inside whatever callback is running. These
    handlers only set :attr:`requested`; :func:`spin` then returns, ``main()``
    stops the loop, logs, destroys the node and shuts rclpy down. A second
    signal raises ``KeyboardInterrupt`` (an impatient Ctrl-C still works).
    """

    def __init__(self) -> None:
        self.requested = False
        self.signal_name = ""
        self.rt_status = ""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.signal_name = signal.Signals(signum).name


#: environment variable: SCHED_FIFO priority for the whole node process
RT_ENV = "PHASER_ROS_RT_PRIORITY"


def realtime_process(priority: int) -> str:
    """Try ``SCHED_FIFO`` at ``priority`` for the calling thread and the threads it starts.

    Called before ``rclpy.init`` so that the middleware's threads (Fast DDS
    receive and event threads) and the executor inherit it. Needs the
    privilege (root or ``CAP_SYS_NICE`` / an rtprio limit); returns what
    happened, for the log.
    """
    status = set_fifo(priority)
    return status if "refused" in status else f"process scheduling {status}"


def realtime_thread(priority: int) -> str:
    """``SCHED_FIFO`` at ``priority`` for the calling thread only (after ``rclpy.init``).

    For the executor thread of a node whose loop thread runs at a higher FIFO
    priority: the two share the GIL, and a normally scheduled executor thread
    preempted while holding it keeps the loop waiting (priority inversion).
    """
    return set_fifo(priority)


def default_discovery() -> str:
    """Set ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` if unset (call before rclpy.init).

    Returns the line to log: localhost-only discovery is the default, an
    explicit value (``SUBNET``, ``OFF``, ...) is respected.
    """
    value = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "")
    if value:
        return f"ROS_AUTOMATIC_DISCOVERY_RANGE={value} (set by the environment)"
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return ("ROS_AUTOMATIC_DISCOVERY_RANGE was unset: discovery restricted to LOCALHOST "
            "(set it to SUBNET to reach other hosts)")


def init(args=None) -> ShutdownRequest:
    """``rclpy.init(args)`` without rclpy's signal handlers; install ours instead.

    If ``PHASER_ROS_RT_PRIORITY`` is set to a positive integer the whole
    process asks for ``SCHED_FIFO`` at that priority first (see
    :func:`realtime_process`); the outcome is in :attr:`ShutdownRequest.rt_status`.
    """
    rt_status = ""
    value = os.environ.get(RT_ENV, "").strip()
    if value:
        try:
            prio = int(value)
        except ValueError:
            rt_status = f"{RT_ENV}={value!r} is not an integer; normal scheduling"
        else:
            if prio > 0:
                rt_status = realtime_process(prio)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = ShutdownRequest()
    stop.rt_status = rt_status
    return stop


def spin(executor: Executor, stop: ShutdownRequest | None = None, context=None,
         poll_s: float = 0.1) -> None:
    """Spin ``executor`` until ``stop`` is requested or the context shuts down.

    ``executor.spin()`` of rclpy 7.1's EventsExecutor does not return after
    the context shuts down (SIGINT/SIGTERM or ``rclpy.shutdown()``): it keeps
    a core busy forever. ``spin_once`` with a timeout in a loop that checks
    the context (and the shutdown request) does return.
    """
    context = context if context is not None else rclpy.get_default_context()
    while context.ok() and not (stop is not None and stop.requested):
        executor.spin_once(timeout_sec=poll_s)


def executor_name(executor: Executor) -> str:
    """``"EventsExecutor"`` or the executor's class name."""
    name = type(executor).__name__
    return "EventsExecutor" if "Events" in name else name


def set_stamp(header, ns: int) -> None:
    """Write ``ns`` (int nanoseconds since the epoch) into ``header.stamp`` in place."""
    stamp = header.stamp
    stamp.sec = ns // 1_000_000_000
    stamp.nanosec = ns % 1_000_000_000


def stamp_to_ns(stamp) -> int:
    """``builtin_interfaces/Time`` -> int nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec

