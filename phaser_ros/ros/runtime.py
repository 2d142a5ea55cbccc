"""Runtime helpers shared by the nodes: middleware, process scheduling, executor, main().

Middleware (discovery range, Fast DDS transports, the shared-memory check) and
the loop nodes' scheduling parameters are described in docs/deployment.md.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import rclpy
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from .diagnostics import OK, WARN, Check, Status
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
    "Middleware",
    "MIDDLEWARE",
    "RuntimeCheck",
    "shared_memory_segments",
    "process_nice_spec",
    "rt_priority_spec",
    "LOOP_RT_PRIORITY",
    "apply_process_scheduling",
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


def weight_process(nice: int, source: str = NICE_ENV) -> str:
    """Nice value ``nice`` for every thread of this process and, if the process leads its
    own session, its scheduler autogroup; threads started later inherit it from their
    creator. Before ``rclpy.init`` (:func:`schedule_process`) the calling thread is the only
    one; after the node's construction (:func:`apply_process_scheduling`) the middleware's
    threads exist and get it too. ``source`` names where ``nice`` came from, for the log.

    Why: on two cores, a Python process starting up (a peer importing
    rclpy: about one second of one core) or any other busy neighbour kept the
    normally scheduled loop threads *runnable but not running* for 10-140 ms
    (kernel scheduler trace, ``docs/benchmarks.md``) -- the EEVDF slice gets
    a woken thread an early deadline, but not more than its weight's share
    of the CPU. The middleware's receive threads, which deliver the feedback
    the loop waits for, need the value too. Needs the privilege to lower a
    nice value; without it the node runs at nice 0 and says so. Returns what
    happened, for the log.
    """
    if nice == 0:
        return f"{source} 0: process nice value left alone"
    import threading

    me = threading.get_native_id()
    before = os.getpriority(os.PRIO_PROCESS, me)
    parts = [set_nice(nice)]
    got = os.getpriority(os.PRIO_PROCESS, me)
    if got != before:  # all or (an RLIMIT_NICE floor) part of it: the others get the same
        others = failed = 0
        for name in os.listdir("/proc/self/task"):
            tid = int(name)
            if tid == me:
                continue
            try:
                os.setpriority(os.PRIO_PROCESS, tid, got)
                others += 1
            except ProcessLookupError:
                pass  # a thread that just ended
            except OSError:
                failed += 1
        if others or failed:
            parts.append(f"{others} other threads too" + (f" ({failed} refused)" if failed
                                                          else ""))
        parts.append(set_autogroup_nice(got))
    return "process scheduling: SCHED_OTHER " + "; ".join(parts)


#: parameter of the loop nodes (actuator, controller): their process's nice value
PROCESS_NICE_PARAM = "process_nice"
#: what :func:`run_node` set for this process's scheduling ("" before; read by RuntimeCheck)
PROCESS_SCHEDULING = ""


#: the loop nodes' default ``rt_priority``: SCHED_FIFO 50 for the loop thread, as ros2_control's
#: controller manager asks for its update loop (chosen by ``bench soak --ab 50``: shorter
#: longest periods and fewer skipped cycles than normal scheduling, docs/deployment.md)
LOOP_RT_PRIORITY = 50


def rt_priority_spec(executor: bool = False):
    """The loop nodes' ``rt_priority`` parameter (a ``ParamSpec``; read-only, 0..99).

    Default :data:`LOOP_RT_PRIORITY` (50): the loop thread asks for ``SCHED_FIFO``
    50; without the privilege (no root, no ``CAP_SYS_NICE``, no rtprio limit)
    the request is refused, the loop runs at normal scheduling (nice
    ``process_nice``, the 100 us EEVDF slice) and the node says so at WARN
    and in ``/diagnostics`` (``<node>: runtime``), as ros2_control does.
    ``executor``: the node's executor thread gets ``rt_priority - 1`` (the
    controller: a normally scheduled thread preempted while holding the GIL
    would keep the loop waiting).
    """
    from .params import ParamSpec

    extra = " (the executor thread gets rt_priority - 1)" if executor else ""
    return ParamSpec("rt_priority", LOOP_RT_PRIORITY,
                     f"SCHED_FIFO priority of the loop thread{extra}; default {LOOP_RT_PRIORITY} "
                     "as ros2_control's controller manager; refused without the privilege "
                     "(CAP_SYS_NICE or an rtprio limit): normal scheduling, logged at WARN; "
                     "0 = normal scheduling", range=(0, 99), read_only=True)


def nice_default(env=None) -> int:
    """Default of the loop nodes' ``process_nice``: ``PHASER_ROS_NICE`` if it is a valid
    value, else :data:`DEFAULT_NICE` (an invalid value is reported by :func:`run_node`)."""
    try:
        return process_nice(env)[0]
    except ValueError:
        return DEFAULT_NICE


def process_nice_spec():
    """The ``process_nice`` parameter of the loop nodes (a ``ParamSpec``; read-only).

    Its default is ``PHASER_ROS_NICE`` if set, else -20: on two cores a
    normally scheduled loop at nice 0 was kept runnable but off the CPU for
    10-140 ms by a neighbour starting up (docs/benchmarks.md). The setpoint
    generator and the monitor do not declare it and keep nice 0.
    """
    from .params import ParamSpec

    return ParamSpec(PROCESS_NICE_PARAM, nice_default(),
                     "nice value of the node's process (loop, executor and middleware threads; "
                     "lowering it needs CAP_SYS_NICE or an RLIMIT_NICE limit, refused: the "
                     "node runs on at what it got and says so); 0 = leave it. Default: "
                     f"{NICE_ENV} if set, else {DEFAULT_NICE}", range=(-20, 19), read_only=True)


def apply_process_scheduling(node, prio_granted: bool = False) -> str:
    """Give the process of ``node`` the nice value of its ``process_nice`` parameter.

    Only nodes that declare the parameter (the loop nodes) are reniced;
    ``prio_granted`` (the process already runs ``SCHED_FIFO`` through
    ``PHASER_ROS_RT_PRIORITY``) leaves it alone. Returns the log line ("" if
    nothing was asked for); kept in :data:`PROCESS_SCHEDULING`.
    """
    global PROCESS_SCHEDULING
    if prio_granted or not node.has_parameter(PROCESS_NICE_PARAM):
        return ""
    nice = int(node.get_parameter(PROCESS_NICE_PARAM).value)
    PROCESS_SCHEDULING = (f"{weight_process(nice, PROCESS_NICE_PARAM)} "
                          f"({PROCESS_NICE_PARAM} {nice})")
    return PROCESS_SCHEDULING


def prepare_executor_thread(node, executor) -> None:
    """:func:`run_node`'s ``prepare`` for the controllers: their executor thread (this one)
    at ``SCHED_FIFO`` ``rt_priority - 1`` -- holding the GIL, a normally scheduled thread
    preempted would keep the loop waiting -- and the executor's name for the diagnostics."""
    rt = node.params.values["rt_priority"]
    if rt > 1:
        node.get_logger().info("executor thread: " + realtime_thread(rt - 1))
    node.executor_name = executor_name(executor)


def realtime_thread(priority: int) -> str:
    """``SCHED_FIFO`` at ``priority`` for the calling thread only (after ``rclpy.init``).

    For the executor thread of a node whose loop thread runs at a higher FIFO
    priority: the two share the GIL, and a normally scheduled executor thread
    preempted while holding it keeps the loop waiting (priority inversion).
    """
    return set_fifo(priority)


#: environment variable: ``off`` keeps Fast DDS's default transports (shared memory + UDP)
PROFILE_ENV = "PHASER_ROS_FASTDDS_PROFILE"
#: the user's own Fast DDS profile files: when one is set, it wins (the nodes' profile stays out)
USER_PROFILE_ENV = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
#: the Fast DDS variable choosing the builtin transports (``UDPv4`` turns shared memory off)
BUILTIN_TRANSPORTS_ENV = "FASTDDS_BUILTIN_TRANSPORTS"
#: ``FASTDDS_BUILTIN_TRANSPORTS`` values that include the shared-memory transport
SHM_BUILTIN_TRANSPORTS = ("DEFAULT", "DEFAULTV6", "SHM", "LARGE_DATA", "LARGE_DATAV6")
RANGE_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"
#: the range ROS 2 Jazzy uses when ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is unset
ROS_DEFAULT_RANGE = "SUBNET"
_RANGES = ("OFF", "LOCALHOST", "SUBNET", "SYSTEM_DEFAULT")
_PROFILES = {"LOCALHOST": "fastdds_localhost.xml",
             "LOCALHOST+peers": "fastdds_localhost_peers.xml", "SUBNET": "fastdds_udp.xml", "SYSTEM_DEFAULT": "fastdds_udp.xml"}
#: what an abrupt peer costs a publisher over Fast DDS shared memory (for the messages)
STALL_TEXT = ("a peer that exits abruptly can stall this node's publishers (its loop) ~333 ms "
              "(Fast DDS shared-memory port health check, eProsima/Fast-DDS issue 6535)")


@dataclass
class Middleware:
    """What :func:`configure_middleware` decided for this process (read by :class:`RuntimeCheck`).

    Attributes
    ----------
    line : str
        The log line: discovery range and transports, and why.
    discovery_range : str
        The range the user asked for (``SUBNET`` when unset, as ROS 2 says).
    profile : str
        File name of the phaser_ros Fast DDS profile applied, "" if none.
    risk : str
        Why the configuration may keep Fast DDS's shared memory (a ~333 ms
        stall possible), "" if it does not (the mapped segments are checked
        too, by :func:`shared_memory_segments`).
    """

    line: str
    discovery_range: str
    profile: str = ""
    risk: str = ""


#: this process's middleware decision (None before :func:`configure_middleware` ran)
MIDDLEWARE: Middleware | None = None


def fastdds_profile_path(discovery_range: str) -> Path:
    """The Fast DDS XML profile shipped for ``discovery_range``.

    ``LOCALHOST``, ``LOCALHOST+peers`` (localhost discovery plus
    ``ROS_STATIC_PEERS``), ``SUBNET`` or ``SYSTEM_DEFAULT``.
    """
    try:
        name = _PROFILES[discovery_range]
    except KeyError:
        raise ValueError(f"no phaser_ros Fast DDS profile for discovery range "
                         f"{discovery_range!r} (known: {sorted(_PROFILES)})") from None
    return Path(__file__).resolve().with_name(name)


def configure_middleware(env=None) -> str:
    """Discovery range and Fast DDS transports of a node (call before ``rclpy.init``).

    * Discovery: ``ROS_AUTOMATIC_DISCOVERY_RANGE`` as the user set it; unset
      means ``SUBNET``, the ROS 2 Jazzy default (other hosts on the subnet
      discover the nodes). Nothing is restricted behind the user's back.
    * Transports: UDPv4 only, no shared memory, through the XML profile
      shipped beside this module, for every range: ``fastdds_udp.xml`` for
      ``SUBNET`` (and ``SYSTEM_DEFAULT``), ``fastdds_localhost.xml`` for
      ``LOCALHOST`` (``fastdds_localhost_peers.xml`` with ``ROS_STATIC_PEERS``),
      pointed to by ``FASTRTPS_DEFAULT_PROFILES_FILE``. Fast DDS's
      shared-memory transport lets a writer wait ~333 ms for the port health
      check of a peer that exited abruptly (eProsima/Fast-DDS issue 6535) --
      a loop stall in the node that publishes. rmw_fastrtps 8.4 adds shared
      memory back for ``LOCALHOST`` (also when ``FASTDDS_BUILTIN_TRANSPORTS=
      UDPv4`` is set: measured, the segments are mapped), so for
      ``LOCALHOST`` the profile does localhost discovery itself and rmw is
      handed ``SUBNET`` (the profile keeps discovery and traffic on
      127.0.0.1 and the static peers).
    * The user's settings win: their own profile file
      (``FASTRTPS_DEFAULT_PROFILES_FILE``, ``FASTDDS_DEFAULT_PROFILES_FILE``),
      ``FASTDDS_BUILTIN_TRANSPORTS`` with shared memory (``DEFAULT``, ``SHM``,
      ``LARGE_DATA``), another RMW, or ``PHASER_ROS_FASTDDS_PROFILE=off``
      leave the middleware alone; ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` with a
      range other than ``LOCALHOST`` does what the user asked by itself. Where
      that keeps shared memory, the returned line says a stall is possible
      (:attr:`Middleware.risk`; the node logs it at WARN and ``/diagnostics``
      reports it, :class:`RuntimeCheck`).

    Parameters
    ----------
    env : MutableMapping, optional
        The environment to edit; default ``os.environ``.

    Returns
    -------
    str
        The line to log (what was set and why); the decision is also kept in
        :data:`MIDDLEWARE`.
    """
    global MIDDLEWARE
    env = os.environ if env is None else env
    raw = env.get(RANGE_ENV, "").strip()
    wanted = raw.upper()
    if raw:
        line = f"{RANGE_ENV}={raw} (set by the environment)"
    else:
        wanted = ROS_DEFAULT_RANGE
        line = (f"{RANGE_ENV} unset: {ROS_DEFAULT_RANGE}, the ROS 2 default (other hosts of the "
                "subnet discover this node; set it to LOCALHOST to stay on this host)")
    rmw = env.get("RMW_IMPLEMENTATION", "") or "rmw_fastrtps_cpp"
    files = [k for k in USER_PROFILE_ENV if env.get(k)]
    builtin = env.get(BUILTIN_TRANSPORTS_ENV, "").strip()
    peers = env.get("ROS_STATIC_PEERS", "").strip()
    risk = ""
    if env.get(PROFILE_ENV, "").lower() == "off":
        why = f"{PROFILE_ENV}=off"
        if rmw == "rmw_fastrtps_cpp" and wanted != "OFF" and not (builtin and not files):
            risk = f"{PROFILE_ENV}=off: Fast DDS's default transports, shared memory included"
    elif rmw != "rmw_fastrtps_cpp":
        why = f"RMW_IMPLEMENTATION={rmw}, not Fast DDS"
    elif files:
        why = ", ".join(f"{k}={env[k]}" for k in files) + " set by the environment (it wins)"
    elif wanted == "OFF":
        why = "no automatic discovery"
    elif wanted not in _RANGES:
        why = f"unknown range {raw!r}"
    elif builtin.upper() in SHM_BUILTIN_TRANSPORTS:
        why = f"{BUILTIN_TRANSPORTS_ENV}={builtin} set by the environment"
        risk = f"{BUILTIN_TRANSPORTS_ENV}={builtin} keeps Fast DDS's shared-memory transport"
    elif builtin and (wanted != "LOCALHOST" or builtin.upper() != "UDPV4"):
        why = f"{BUILTIN_TRANSPORTS_ENV}={builtin} set by the environment"
        if wanted == "LOCALHOST":
            risk = (f"rmw_fastrtps adds shared memory back for LOCALHOST whatever "
                    f"{BUILTIN_TRANSPORTS_ENV} says")
    else:
        key = "LOCALHOST+peers" if wanted == "LOCALHOST" and peers else wanted
        path = fastdds_profile_path(key)
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(path)
        where = {"LOCALHOST": " on 127.0.0.1",
                 "LOCALHOST+peers": " (localhost discovery plus ROS_STATIC_PEERS)"}.get(key, "")
        note = ""
        if wanted == "LOCALHOST":
            env[RANGE_ENV] = "SUBNET"  # the profile does LOCALHOST itself (see above)
            if builtin:
                note = (f"; {BUILTIN_TRANSPORTS_ENV}={builtin} alone would not do it with "
                        "LOCALHOST: rmw_fastrtps adds shared memory back")
        MIDDLEWARE = Middleware(
            f"{line}; Fast DDS transports: UDPv4 only{where} ({path.name}: no shared memory, "
            f"whose port health check stalls a publisher ~333 ms when a peer exits abruptly; "
            f"your own FASTRTPS_DEFAULT_PROFILES_FILE wins, {PROFILE_ENV}=off restores the "
            f"defaults){note}", wanted, path.name)
        return MIDDLEWARE.line
    text = f"{line}; Fast DDS transports left to the middleware ({why})"
    if risk:
        text += f": {risk}, so {STALL_TEXT}"
    MIDDLEWARE = Middleware(text, wanted, "", risk)
    return text


def shared_memory_segments(pid: int | str = "self") -> list[str]:
    """Fast DDS shared-memory files mapped by process ``pid`` (``/dev/shm/fastrtps_*`` or
    ``fastdds_*``, sorted; [] if none or unreadable): the transport whose port health check
    can stall a publisher, in use or not."""
    found = set()
    try:
        with open(f"/proc/{pid}/maps") as f:
            for line in f:
                i = line.find("/dev/shm/fast")
                if i >= 0:  # a segment unlinked since keeps its mapping: " (deleted)"
                    path = line[i:].rstrip("\n").removesuffix(" (deleted)")
                    if path.startswith(("/dev/shm/fastrtps_", "/dev/shm/fastdds_")):
                        found.add(path)
    except OSError:
        return []
    return sorted(found)


class RuntimeCheck(Check):
    """``<node>: runtime``: Fast DDS transports (shared memory or not) and scheduling.

    WARN while the process maps Fast DDS shared memory (the user's settings
    kept it, :data:`MIDDLEWARE`), saying plainly that an abrupt peer can
    stall the node ~333 ms; OK otherwise. The values say the discovery
    range, the profile, the process scheduling and what the loop thread got
    (a refused ``SCHED_FIFO`` is reported here, the node runs on).

    Parameters
    ----------
    loop_status : callable() -> str, optional
        The loop thread's scheduling (``FixedRateLoop.rt_status``), or None.
    """

    name = "runtime"

    def __init__(self, loop_status: Callable[[], str | None] | None = None) -> None:
        self._loop_status = loop_status
        self._segments: list[str] | None = None

    def run(self, stat: Status, now_s: float) -> None:
        mw = MIDDLEWARE
        if self._segments is None or not self._segments:  # mapped once, at participant creation
            self._segments = shared_memory_segments()
        shm = self._segments
        stat.add("Process id", os.getpid())
        stat.add("Discovery range", mw.discovery_range if mw else os.environ.get(RANGE_ENV, ""))
        stat.add("Fast DDS profile", (mw.profile or "none (left to the middleware)")
                 if mw else "not configured by phaser_ros")
        stat.add("Shared-memory segments mapped", len(shm))
        stat.add("Process scheduling", PROCESS_SCHEDULING or "left alone")
        loop = self._loop_status() if self._loop_status is not None else None
        if loop:
            stat.add("Loop thread scheduling", loop)
        if shm:
            why = (mw.risk or "kept by the middleware's configuration") if mw else "not checked"
            stat.summary(WARN, f"Fast DDS shared memory in use ({why}): {STALL_TEXT}")
        else:
            stat.summary(OK, "Fast DDS without shared memory"
                         + (f" ({mw.profile})" if mw and mw.profile else ""))
        if loop and "refused" in loop:
            stat.merge(OK, "SCHED_FIFO refused: loop at normal scheduling")


#: a node's exit path (lifecycle shutdown, destroy, rclpy shutdown) that takes longer than this
#: dumps every thread's traceback to stderr (s; the demo and the tests SIGKILL after 10-30 s)
EXIT_TRACEBACK_S = 5.0


def run_node(name: str, make_node, args=None, prepare=None, weight: bool = True) -> int:
    """The nodes' ``main()``: middleware set-up, init, construct, spin, clean stop.

    Parameters
    ----------
    name : str
        Node name for the error line (``"controller"``).
    make_node : callable
        Builds the node (after ``rclpy.init``).  A configuration the managed
        node can refuse (a bad model file, a parameter its ``configure``
        checks) does not reach here: the node stays up unconfigured and says
        why (:mod:`phaser_ros.ros.base`).  A ``ValueError`` the constructor
        itself raises (read-only parameters that contradict each other, which
        no retry in the process can fix) is printed as one line, exit code 2.
        Errors after construction are not caught here: they print their
        traceback (after the clean-up below).
    args : list of str, optional
        ``sys.argv``-like arguments (``--ros-args ...``) for ``rclpy.init``.
    prepare : callable, optional
        ``prepare(node, executor)`` before spinning (extra logs, thread set-up).
    weight : bool
        Give the process the nice value of the node's ``process_nice``
        parameter if it declares one (the loop nodes: actuator, controller;
        :func:`apply_process_scheduling`); False leaves it alone whatever the
        node declares.

    Returns
    -------
    int
        0 on a requested stop (SIGINT/SIGTERM), 1 if the node reports
        ``failed``, 2 on a bad configuration.
    """
    import sys

    from rclpy.executors import ExternalShutdownException

    global PROCESS_SCHEDULING
    discovery = configure_middleware()  # before rclpy.init: it reads the environment
    # rclpy.init; SIGINT/SIGTERM request a clean stop; SCHED_FIFO if PHASER_ROS_RT_PRIORITY
    try:
        stop = init(args, weight=False)
    except RuntimeError as exc:  # rcl's RCLError: bad --ros-args, an unparsable --params-file
        print(f"{name}: cannot start: {exc}", file=sys.stderr)
        return 2
    PROCESS_SCHEDULING = stop.rt_status
    node = None
    try:
        try:
            node = make_node()
        except ValueError as exc:  # bad parameters: say which, exit non-zero
            print(f"{name}: {exc}", file=sys.stderr)
            return 2
        log = node.get_logger()
        shm = shared_memory_segments()  # the participant exists: its transports are set up
        if shm and MIDDLEWARE is not None and MIDDLEWARE.risk:
            log.warning(f"{discovery} ({len(shm)} shared-memory segments mapped)")
        elif shm:
            log.warning(f"{discovery}; but Fast DDS shared memory is in use ({len(shm)} "
                        f"segments mapped): {STALL_TEXT}")
        else:
            log.info(discovery)
        if stop.rt_status:
            log.info(stop.rt_status)
        if weight:
            try:
                process_nice(os.environ)
            except ValueError as exc:
                log.warning(f"{exc}: ignored, {PROCESS_NICE_PARAM} default {DEFAULT_NICE}")
            granted = "SCHED_FIFO priority" in stop.rt_status and "refused" not in stop.rt_status
            sched = apply_process_scheduling(node, granted)
            if sched:
                (log.warning if "refused" in sched else log.info)(sched)
        executor = make_executor()
        if prepare is not None:
            prepare(node, executor)
        executor.add_node(node)
        spin(executor, stop)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # an exit that hangs leaves every thread's traceback in the log (then goes on waiting)
        faulthandler.dump_traceback_later(EXIT_TRACEBACK_S, exit=False)
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
        faulthandler.cancel_dump_traceback_later()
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



