"""Small runtime helpers shared by the nodes: executor choice, stamps, logging."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import rclpy
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from .loop import set_autogroup_nice, set_fifo, set_nice
from .stamps import set_stamp, stamp_to_ns  # noqa: F401  (re-exported for the nodes)

__all__ = [
    "init",
    "schedule_process",
    "ShutdownRequest",
    "make_executor",
    "executor_name",
    "spin",
    "set_stamp",
    "stamp_to_ns",
    "now_ns",
    "run_node",
    "configure_middleware",
    "fastdds_profile_path",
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


#: environment variable: nice value of a loop node's process (default -20; 0 = leave it)
NICE_ENV = "PHASER_ROS_NICE"
#: the loop nodes' nice value when ``PHASER_ROS_NICE`` is unset
DEFAULT_NICE = -20


def process_nice(env=None) -> tuple[int, str]:
    """The nice value asked for by ``PHASER_ROS_NICE`` (default -20) and a note for the log.

    Raises
    ------
    ValueError
        A value that is not an integer in -20..19.
    """
    env = os.environ if env is None else env
    text = env.get(NICE_ENV, "").strip()
    if not text:
        return DEFAULT_NICE, f"{NICE_ENV} unset: nice {DEFAULT_NICE}"
    try:
        nice = int(text)
    except ValueError:
        raise ValueError(f"{NICE_ENV}={text!r} is not an integer (-20..19)") from None
    if not -20 <= nice <= 19:
        raise ValueError(f"{NICE_ENV}={text!r} must be in -20..19")
    return nice, f"{NICE_ENV}={nice}"


def weight_process(nice: int) -> str:
    """Nice value ``nice`` for the calling thread, the threads it starts and, if the process
    leads its own session, its scheduler autogroup (call before ``rclpy.init``).

    Why: on two cores, a Python process starting up (a peer importing
    rclpy: about one second of one core) or any other busy neighbour kept the
    normally scheduled loop threads *runnable but not running* for 10-140 ms
    (kernel scheduler trace, ``docs/benchmarks.md``) -- the EEVDF slice gets
    a woken thread an early deadline, but not more than its weight's share
    of the CPU. The middleware's receive threads, which deliver the feedback
    the loop waits for, inherit the value too. Needs the privilege to lower a
    nice value; without it the node runs at nice 0 and says so.
    """
    if nice == 0:
        return f"{NICE_ENV}=0: process nice value left alone"
    import threading

    tid = threading.get_native_id()
    before = os.getpriority(os.PRIO_PROCESS, tid)
    parts = [set_nice(nice)]
    got = os.getpriority(os.PRIO_PROCESS, tid)
    if got != before:  # all or (an RLIMIT_NICE floor) part of it: the autogroup gets the same
        parts.append(set_autogroup_nice(got))
    return "process scheduling: SCHED_OTHER " + "; ".join(parts)


def realtime_thread(priority: int) -> str:
    """``SCHED_FIFO`` at ``priority`` for the calling thread only (after ``rclpy.init``).

    For the executor thread of a node whose loop thread runs at a higher FIFO
    priority: the two share the GIL, and a normally scheduled executor thread
    preempted while holding it keeps the loop waiting (priority inversion).
    """
    return set_fifo(priority)


#: environment variable: ``off`` keeps Fast DDS's default transports (shared memory + UDP)
PROFILE_ENV = "PHASER_ROS_FASTDDS_PROFILE"
#: the user's own Fast DDS configuration: when any is set, the nodes' profile stays out
USER_FASTDDS_ENV = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE",
                    "FASTDDS_BUILTIN_TRANSPORTS", "ROS_STATIC_PEERS")
_PROFILES = {"LOCALHOST": "fastdds_localhost.xml", "SUBNET": "fastdds_udp.xml"}


def fastdds_profile_path(discovery_range: str) -> Path:
    """The Fast DDS XML profile shipped for ``discovery_range`` (``LOCALHOST`` or ``SUBNET``)."""
    try:
        name = _PROFILES[discovery_range]
    except KeyError:
        raise ValueError(f"no phaser_ros Fast DDS profile for discovery range "
                         f"{discovery_range!r} (known: {sorted(_PROFILES)})") from None
    return Path(__file__).resolve().with_name(name)


def configure_middleware(env=None) -> str:
    """Discovery range and Fast DDS transports of a node (call before ``rclpy.init``).

    * ``ROS_AUTOMATIC_DISCOVERY_RANGE`` unset: discovery restricted to the
      local host; an explicit value is respected.
    * Transports: UDPv4 only, no shared memory, through the XML profile
      shipped beside this module (``fastdds_localhost.xml`` /
      ``fastdds_udp.xml``, pointed to by ``FASTRTPS_DEFAULT_PROFILES_FILE``).
      Fast DDS's shared-memory transport lets a writer wait ~333 ms for the
      port health check of a peer that exited abruptly (eProsima/Fast-DDS
      issue 6535) -- a loop stall in the node that publishes. rmw_fastrtps
      8.4 replaces a profile's transports by UDP + shared memory for
      ``LOCALHOST``, so localhost discovery is done by the profile itself and
      rmw is handed ``SUBNET`` (the profile keeps discovery and traffic on
      127.0.0.1).
    * Left alone (Fast DDS defaults, shared memory included) when the user
      configured Fast DDS (``FASTRTPS_DEFAULT_PROFILES_FILE``,
      ``FASTDDS_DEFAULT_PROFILES_FILE``, ``FASTDDS_BUILTIN_TRANSPORTS``),
      set ``ROS_STATIC_PEERS``, uses another RMW, another range (``OFF``,
      ``SYSTEM_DEFAULT``), or ``PHASER_ROS_FASTDDS_PROFILE=off``.

    Parameters
    ----------
    env : MutableMapping, optional
        The environment to edit; default ``os.environ``.

    Returns
    -------
    str
        The line to log (what was set and why).
    """
    env = os.environ if env is None else env
    value = env.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "")
    if value:
        line = f"ROS_AUTOMATIC_DISCOVERY_RANGE={value} (set by the environment)"
        wanted = value.upper()
    else:
        line = ("ROS_AUTOMATIC_DISCOVERY_RANGE was unset: discovery restricted to LOCALHOST "
                "(set it to SUBNET to reach other hosts)")
        wanted = "LOCALHOST"
    rmw = env.get("RMW_IMPLEMENTATION", "") or "rmw_fastrtps_cpp"
    user = [k for k in USER_FASTDDS_ENV if env.get(k)]
    if env.get(PROFILE_ENV, "").lower() == "off":
        why = f"{PROFILE_ENV}=off"
    elif rmw != "rmw_fastrtps_cpp":
        why = f"RMW_IMPLEMENTATION={rmw}"
    elif user:
        why = ", ".join(user) + " set by the environment"
    elif wanted not in _PROFILES:
        why = f"no phaser_ros profile for range {wanted}"
    else:
        path = fastdds_profile_path(wanted)
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(path)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"  # the profile does LOCALHOST itself
        return (f"{line}; Fast DDS transports: UDPv4 only"
                f"{' on 127.0.0.1' if wanted == 'LOCALHOST' else ''} ({path.name}: no shared "
                "memory, whose port health check stalls a publisher ~333 ms when a peer "
                f"exits abruptly; {PROFILE_ENV}=off restores the defaults)")
    if wanted == "LOCALHOST" and not value:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return (f"{line}; Fast DDS transports left to the middleware ({why}): with shared memory "
            "a peer that exits abruptly can stall the loop ~333 ms")


def run_node(name: str, make_node, args=None, prepare=None, weight: bool = True) -> int:
    """The nodes' ``main()``: middleware set-up, init, construct, spin, clean stop.

    Parameters
    ----------
    name : str
        Node name for the error line (``"controller"``).
    make_node : callable
        Builds the node (after ``rclpy.init``); a ``ValueError`` it raises is
        a bad configuration (parameters, model file): printed as one line,
        exit code 2.  Errors after construction are not caught here: they
        print their traceback (after the clean-up below).
    args : list of str, optional
        ``sys.argv``-like arguments (``--ros-args ...``) for ``rclpy.init``.
    prepare : callable, optional
        ``prepare(node, executor)`` before spinning (extra logs, thread set-up).
    weight : bool
        Ask for the loop nodes' nice value (``PHASER_ROS_NICE``, default -20;
        see :func:`init`); False for a node without a fixed-rate loop.

    Returns
    -------
    int
        0 on a requested stop (SIGINT/SIGTERM), 1 if the node reports
        ``failed``, 2 on a bad configuration.
    """
    import sys

    from rclpy.executors import ExternalShutdownException

    discovery = configure_middleware()  # before rclpy.init: it reads the environment
    stop = init(args, weight=weight)  # rclpy.init; SIGINT/SIGTERM request a clean stop
    node = None
    try:
        try:
            node = make_node()
        except ValueError as exc:  # bad parameters: say which, exit non-zero
            print(f"{name}: {exc}", file=sys.stderr)
            return 2
        node.get_logger().info(discovery)
        if stop.rt_status:
            node.get_logger().info(stop.rt_status)
        executor = make_executor()
        if prepare is not None:
            prepare(node, executor)
        executor.add_node(node)
        spin(executor, stop)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    return 1 if node is not None and node.failed else 0


def schedule_process(weight: bool = True, env=None) -> tuple[str, int]:
    """The process scheduling the environment asks for (call before ``rclpy.init``).

    ``PHASER_ROS_RT_PRIORITY`` set to a positive integer: ``SCHED_FIFO`` at
    that priority (:func:`realtime_process`). Otherwise, or if that is
    refused, and with ``weight`` (the nodes that run a fixed-rate loop): the
    nice value of ``PHASER_ROS_NICE`` (default -20, :func:`weight_process`).
    The scheduling is set for the calling thread and the threads it starts.

    Parameters
    ----------
    weight : bool
        Fall back to the nice value; False leaves normal scheduling alone.
    env : Mapping, optional
        The environment to read; default ``os.environ``.

    Returns
    -------
    status : str
        What was asked for and got, for the log ("" if nothing was asked).
    priority : int
        The ``SCHED_FIFO`` priority asked for by ``PHASER_ROS_RT_PRIORITY``
        (whether or not it was granted); 0 if none.
    """
    env = os.environ if env is None else env
    status, prio = "", 0
    value = env.get(RT_ENV, "").strip()
    if value:
        try:
            prio = max(int(value), 0)
        except ValueError:
            status = f"{RT_ENV}={value!r} is not an integer; normal scheduling"
        else:
            if prio > 0:
                status = realtime_process(prio)
    if weight and ("SCHED_FIFO priority" not in status or "refused" in status):
        try:
            nice, why = process_nice(env)
        except ValueError as exc:
            status = "; ".join(filter(None, [status, f"{exc}; nice value left alone"]))
        else:
            status = "; ".join(filter(None, [status, f"{weight_process(nice)} ({why})"]))
    return status, prio


def init(args=None, weight: bool = False) -> ShutdownRequest:
    """``rclpy.init(args)`` without rclpy's signal handlers; install ours instead.

    First the process scheduling of :func:`schedule_process` (``SCHED_FIFO``
    if ``PHASER_ROS_RT_PRIORITY`` asks for it, else with ``weight`` the nice
    value of ``PHASER_ROS_NICE``); the outcome is in
    :attr:`ShutdownRequest.rt_status`.
    """
    rt_status = schedule_process(weight)[0]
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



