"""Controller loop benchmark: the fixed-rate loop thread against a ``create_timer`` baseline.

``phaser-ros bench loop [--rate-hz 1000] [--seconds 20] [--json FILE]``
(``--channels N ...``: the channel scaling benchmark instead,
:mod:`phaser_ros.apps.bench.channels`)
starts the actuator, the monitor and a setpoint generator as separate
processes on a private ROS domain, then closes the loop twice over ROS 2, one
phase after the other (never both at once), against the same actuator
process:

``ours``
    the controller node (:mod:`phaser_ros.nodes.controller`): its loop on
    its own thread sleeping to absolute deadlines
    (:class:`phaser_ros.ros.loop.FixedRateLoop`); with ``--input-mode loop``
    (default, the node's default) the loop thread takes setpoint and
    displacement itself and waits, bounded, for this period's sample; with
    ``--input-mode executor`` subscriptions are served by the events executor
    on another thread with a latest-value handoff. Services and parameters
    are on the executor in both.
``baseline``
    the same controller computation (:class:`~phaser_ros.core.control.
    PhaserController` built from the controller node's default parameters by
    :func:`phaser_ros.core.design.make_controller`, as the node builds it, and
    the same per-cycle work: the node's supervisory logic
    (:class:`~phaser_ros.core.supervisor.LoopSupervisor`: stale feedback,
    self-stall, reference timeout), ``step``, publish ``command`` and
    ``controller_state``) in an ``rclpy`` ``create_timer``
    callback on a ``SingleThreadedExecutor`` that also serves the
    subscriptions, in its own process (:func:`baseline_main`).

Figures (each phase; the window starts ``--warmup-s`` after the controller's
first ``controller_state`` on fresh feedback -- a finite ``latency_us``: its
displacement subscription has matched the actuator, which discovery can take
seconds to do -- and lasts ``--seconds``)
--------------------------------------------------------------------------
achieved_hz
    controller cycles per second from the loop's own cycle counter and
    stamps in ``controller_state``: (last cycle - first cycle) / (last stamp
    - first stamp); immune to messages the probe did not receive.
overruns
    skipped cycles in the window, as counted by the loop
    (``controller_state.overruns``; the baseline counts them the same way
    against its own absolute deadline grid: a callback that starts one or
    more whole periods late skips those cycles).
period_err_p50_us, period_err_p99_us, period_err_max_us
    percentiles of ``|measured period - nominal period|`` in microseconds,
    from the loop's own timestamps (``controller_state.period_error_us``,
    start of one cycle to the start of the next, ``time.perf_counter``).
    Cross-checked (``details``) from the receive times of
    ``controller_state`` at an independent subscriber (this process), which
    adds DDS and the subscriber's own scheduling jitter.
latency_p50_us, latency_p99_us
    displacement -> command latency: command publish time (the command's
    ``header.stamp``, wall clock, taken just before ``publish``) minus the
    ``header.stamp`` of the actuator's displacement sample the cycle used
    (stamped just before the actuator publishes it; same machine, same
    clock). It contains the transport actuator -> controller, the wait for
    the controller's next cycle (the two loops are not phase-locked) and the
    computation. Values are the loop's own ``controller_state.latency_us``;
    cross-checked (``details``) by matching each cycle's ``feedback`` value
    to the displacement sample with that value seen by this process and
    subtracting that sample's stamp from the cycle's stamp. A cycle on stale
    feedback (no displacement sample yet, or one older than
    ``displacement_timeout_s``) has no latency (NaN, in both phases): it is
    counted (``latency_missing``), not in the percentiles.
cpu_percent
    CPU of the controller process (``ours``: the controller node;
    ``baseline``: the baseline process) over the window, from
    ``/proc/<pid>/stat`` utime + stime, in percent of one core. The other
    processes' CPU is in ``details.cpu_percent``. After both phases, with the
    rest of the graph still up, :func:`bare_loop_cpu` measures the floor
    under it (``bare_loop.cpu_percent``): the same ``FixedRateLoop`` and
    scheduling with an empty cycle and no ROS, for ``min(--seconds, 10)`` s.

Machines are shared and noisy: compare the two phases of one run, not runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from phaser_ros.jsonable import jsonable
from phaser_ros.ros.processes import (NodeProcess, child_env, node_command, pick_domain_id,
                                      ros_args, spawn)
from phaser_ros.ros.stamps import set_stamp, stamp_to_ns

__all__ = [
    "main",
    "baseline_main",
    "RESULT_KEYS",
    "cpu_seconds",
    "machine_info",
    "period_figures",
]

#: keys of ``ours`` and ``baseline`` in the JSON output
RESULT_KEYS = ("rate_hz", "achieved_hz", "overruns", "period_err_p50_us", "period_err_p99_us",
               "period_err_max_us", "latency_p50_us", "latency_p99_us", "cpu_percent",
               "host_steal_percent")

_CLK_TCK = os.sysconf("SC_CLK_TCK")


# ----------------------------------------------------------------- utilities
def _descendants(pid: int) -> list[int]:
    """``pid`` and all its descendant processes (via /proc/<pid>/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo.extend(int(c) for c in f.read().split())
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
    return out


def cpu_seconds(pid: int, children: bool = True) -> float:
    """User + system CPU time (s) of process ``pid`` (all threads), from /proc/<pid>/stat.

    With ``children``, its live descendants are added (in case a launcher
    runs the node as a child rather than exec'ing it).
    """
    total = 0
    for p in (_descendants(pid) if children else [pid]):
        try:
            with open(f"/proc/{p}/stat") as f:
                stat = f.read()
        except (FileNotFoundError, ProcessLookupError):
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15)
    return total / _CLK_TCK


def host_steal_seconds() -> float:
    """CPU time (s, all CPUs) the hypervisor gave to others while this VM wanted it
    (``steal`` of /proc/stat's ``cpu`` line); NaN where the kernel does not count it."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) / _CLK_TCK
    except (OSError, IndexError, ValueError):
        return math.nan


def thread_cpu_seconds(pid: int) -> dict[str, float]:
    """CPU time (s) of each thread of ``pid``, keyed ``"<comm>/<tid>"`` (from /proc)."""
    out = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except FileNotFoundError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                stat = f.read()
        except (FileNotFoundError, ProcessLookupError):
            continue
        comm = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2:].split()
        out[f"{comm}/{tid}"] = (int(fields[11]) + int(fields[12])) / _CLK_TCK
    return out


def kernel_preemption() -> str:
    """The kernel's preemption model, e.g. ``"none (dynamic: none voluntary full)"``.

    Under ``none`` a task in a long kernel stretch (another process starting
    or exiting, say) is not preempted by a waking loop thread until it
    reaches a rescheduling point, whatever the priorities. Read from
    ``/sys/kernel/debug/sched/preempt`` (PREEMPT_DYNAMIC kernels, root) or
    ``/proc/config.gz``; ``"unknown"`` if neither is readable.
    """
    try:
        with open("/sys/kernel/debug/sched/preempt") as f:
            modes = f.read().split()
        current = next(m.strip("()") for m in modes if m.startswith("("))
        return f"{current} (dynamic: {' '.join(m.strip('()') for m in modes)})"
    except (OSError, StopIteration):
        pass
    try:
        import gzip

        with gzip.open("/proc/config.gz", "rt") as f:
            config = f.read()
        for model in ("PREEMPT_RT", "PREEMPT", "PREEMPT_VOLUNTARY", "PREEMPT_NONE"):
            if f"\nCONFIG_{model}=y" in config:
                dynamic = " (the build default of a PREEMPT_DYNAMIC kernel; preempt= may differ)" \
                    if "\nCONFIG_PREEMPT_DYNAMIC=y" in config else ""
                return {"PREEMPT_RT": "rt", "PREEMPT": "full", "PREEMPT_VOLUNTARY": "voluntary",
                        "PREEMPT_NONE": "none"}[model] + dynamic
    except (OSError, EOFError, ValueError):
        pass
    return "unknown"


def machine_info() -> dict:
    """nproc, CPU model, kernel, load averages, Python: what the figures ran on."""
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = (math.nan,) * 3
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = os.cpu_count()
    return {"nproc": affinity, "cpu_count": os.cpu_count(), "cpu_model": model,
            "kernel": platform.release(), "kernel_preemption": kernel_preemption(),
            "machine": platform.machine(),
            "python": platform.python_version(), "loadavg_1_5_15": list(load),
            "rmw": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp (default)")}


def _percentiles(values, qs=(50, 99)) -> list[float]:
    import numpy as np

    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return [math.nan for _ in qs]
    return [float(v) for v in np.percentile(a, qs)]


def period_figures(period_error_us) -> dict:
    """p50/p99/max of ``|period error|`` (us) of a sequence of period errors (NaN ignored)."""
    import numpy as np

    a = np.abs(np.asarray(period_error_us, dtype=float))
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    p50, p99 = np.percentile(a, (50, 99))
    return {"p50": float(p50), "p99": float(p99), "max": float(a.max()), "n": int(a.size)}


# ----------------------------------------------------------------- processes
def _spawn_node(name: str, params: dict, env: dict, log_dir: Path,
                prefix: tuple[str, ...] = ()) -> NodeProcess:
    """Start node ``name`` with ``params`` (behind ``prefix``, e.g. ``ip netns exec``)."""
    return spawn(name, [*prefix, *node_command(name, ros_args(params))], env,
                 log_dir / f"{name}.log")


def bare_loop_cpu(seconds: float, rate_hz: float, env: dict) -> dict:
    """The machine's floor for the loop's CPU: a bare loop's CPU, in a process of its own.

    :func:`phaser_ros.apps.bench.soak.bare_loop` (the nodes' ``FixedRateLoop``
    and scheduling, an empty cycle, no ROS) for ``seconds`` at ``rate_hz``,
    run while the rest of the graph is still up. What the controller uses
    above it is its cycle's cost (inputs, control, publishing, the middleware
    threads). Returns the loop's result (``cpu_percent``, ``cycles``,
    ``scheduling``) with ``seconds``, or ``{"error": ...}``.
    """
    code = ("import json, sys\nfrom phaser_ros.apps.bench.soak import bare_loop\n"
            "r = bare_loop(float(sys.argv[1]), rate_hz=float(sys.argv[2]))\n"
            "r.pop('windows', None)\nprint(json.dumps(r), flush=True)\n")
    try:
        done = subprocess.run([sys.executable, "-c", code, repr(seconds), repr(rate_hz)],
                              env=env, capture_output=True, text=True,
                              timeout=seconds + 60.0)
        out = json.loads(done.stdout.strip().splitlines()[-1])
    except (subprocess.TimeoutExpired, ValueError, IndexError) as exc:
        return {"error": f"the bare loop gave no result ({exc!r})"}
    out["seconds"] = seconds
    return out


def bare_loop_line(bare: dict) -> str:
    """One report line for :func:`bare_loop_cpu`'s result."""
    if "error" in bare:
        return f"bare loop: {bare['error']}"
    return (f"bare FixedRateLoop, empty cycle, no ROS, the nodes' scheduling "
            f"({bare['seconds']:g} s beside the rest of the graph, after both phases): "
            f"{bare['cpu_percent']:.1f} % -- the machine's cost of a 1 kHz Python loop thread")


# --------------------------------------------------------------------- probe
class SpinThread:
    """A probe node's executor spun on a thread of its own (``spin_once`` every 0.1 s at
    most) until :meth:`stop`; started at construction."""

    def __init__(self, executor, name: str = "probe-executor") -> None:
        import rclpy

        self._running = True

        def spin() -> None:
            while self._running and rclpy.ok():
                executor.spin_once(timeout_sec=0.1)

        self._thread = threading.Thread(target=spin, name=name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._running = False
        self._thread.join(timeout_s)


class Probe:
    """Independent subscriber (this process): receive times of the loop's messages.

    Records, while :attr:`recording`, every ``controller_state`` (receive
    time and the loop's own figures) and every ``displacement`` (receive time,
    stamp, value). Callbacks only append a tuple. :attr:`n_fed` counts the
    ``controller_state`` messages on fresh feedback (finite latency), recorded or not.
    """

    def __init__(self, node, displacements: bool = True) -> None:
        from msg_defs.msg import ControllerState, StampedScalar
        from phaser_ros.ros.qos import CONTROL_QOS, STATE_READER_QOS

        self.recording = False
        self.states: list[tuple] = []
        self.disps: list[tuple] = []
        self.n_states = 0
        self.n_fed = 0
        self.n_disps = 0
        # best effort, as the monitor: a reliable reader would add its acknowledgements to the
        # controller CPU measured here
        node.create_subscription(ControllerState, "controller_state", self._on_state,
                                 STATE_READER_QOS)
        if displacements:
            node.create_subscription(StampedScalar, "displacement", self._on_disp, CONTROL_QOS)

    def _on_state(self, m) -> None:
        t = time.perf_counter()
        self.n_states += 1
        if math.isfinite(m.latency_us):
            self.n_fed += 1
        if self.recording:
            st = m.header.stamp
            self.states.append((t, m.cycle, stamp_to_ns(st),
                                m.period_error_us, m.compute_time_us, m.overruns,
                                m.latency_us, m.feedback))

    def _on_disp(self, m) -> None:
        ns = time.time_ns()
        self.n_disps += 1
        if self.recording:
            st = m.header.stamp
            self.disps.append((ns, stamp_to_ns(st), m.value))

    def clear(self) -> None:
        self.states = []
        self.disps = []


def analyse(states: list[tuple], disps: list[tuple], rate_hz: float) -> dict:
    """Figures of one phase from the probe's records (see the module docstring)."""
    import numpy as np

    nominal_us = 1e6 / rate_hz
    out: dict = {"states_received": len(states), "displacements_received": len(disps)}
    if len(states) < 3:
        return out
    s = np.array(states, dtype=float)
    recv, cycle, stamp = s[:, 0], s[:, 1], s[:, 2]
    span_s = (stamp[-1] - stamp[0]) * 1e-9
    cycles = cycle[-1] - cycle[0]
    out["cycles"] = int(cycles)
    out["window_s"] = float(span_s)
    out["achieved_hz"] = float(cycles / span_s) if span_s > 0 else math.nan
    out["overruns"] = int(s[-1, 5] - s[0, 5])
    # cycles the probe did not see (reliable depth 100: should be none)
    out["states_missing"] = int(cycles + 1 - len(states))
    out["skipped_from_counter"] = int(round(span_s * rate_hz) - cycles)
    pf = period_figures(s[:, 3])
    out.update(period_err_p50_us=pf["p50"], period_err_p99_us=pf["p99"],
               period_err_max_us=pf["max"])
    # cross-check: receive times of consecutive cycles at this subscriber
    dc = np.diff(cycle)
    dr = np.diff(recv) * 1e6
    consecutive = dc == 1
    rx = period_figures(dr[consecutive] - nominal_us)
    out["rx_period_err_p50_us"], out["rx_period_err_p99_us"], out["rx_period_err_max_us"] = (
        rx["p50"], rx["p99"], rx["max"])
    comp = s[:, 4]
    out["compute_mean_us"] = float(np.nanmean(comp))
    out["compute_p99_us"], = _percentiles(comp, (99,))
    out["compute_max_us"] = float(np.nanmax(comp))
    lat = s[:, 6]  # NaN: a cycle on stale feedback (none yet, or too old), no latency
    has_lat = np.isfinite(lat)
    out["latency_missing"] = int(lat.size - has_lat.sum())
    out["latency_p50_us"], out["latency_p99_us"] = _percentiles(lat)
    out["latency_max_us"] = float(lat[has_lat].max()) if has_lat.any() else math.nan
    # latency cross-check: feedback value -> stamp of the displacement carrying it
    if disps:
        by_value = {}
        for _, st, v in disps:
            by_value[v] = st  # latest sample with this value
        xs = [(cs - by_value[fb]) * 1e-3 for _, _, cs, _, _, _, lat_us, fb in states
              if fb in by_value and math.isfinite(lat_us)]
        out["latency_xcheck_matched"] = len(xs)
        out["latency_xcheck_p50_us"], out["latency_xcheck_p99_us"] = _percentiles(xs)
        d = np.array(disps, dtype=float)
        transport = (d[:, 0] - d[:, 1]) * 1e-3
        out["transport_p50_us"], out["transport_p99_us"] = _percentiles(transport)
        if len(d) > 2:
            dspan = (d[-1, 1] - d[0, 1]) * 1e-9
            out["displacement_rx_hz"] = float((len(d) - 1) / dspan) if dspan > 0 else math.nan
    return out


# ------------------------------------------------------------------ baseline
def baseline_main(argv: list[str] | None = None) -> int:
    """Run the baseline controller: ``create_timer`` on a ``SingleThreadedExecutor``.

    Same topics, QoS and messages as the controller node, the same
    :class:`PhaserController` (built from the node's default parameters with
    ``--rate-hz``) and the same per-cycle work. It counts skipped cycles
    against its own absolute deadline grid, like :class:`FixedRateLoop`, and
    prints a summary at shutdown (SIGINT).
    """
    # One function (~110 lines) on purpose: the baseline is the plain create_timer node a
    # user would write, in one piece, so that its cost is what the benchmark compares against.
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Float64

    from msg_defs.msg import ControllerState, StampedScalar
    from phaser_ros.core.design import ROS_PARAMETERS, ControllerConfig, make_controller
    from phaser_ros.core.supervisor import LoopSupervisor
    from phaser_ros.nodes.controller import PARAMETERS
    from phaser_ros.ros.qos import CONTROL_QOS, SETPOINT_QOS, STATE_QOS
    from phaser_ros.ros.runtime import configure_middleware, schedule_process

    argv = list(sys.argv if argv is None else argv)
    ap = argparse.ArgumentParser(prog="phaser_ros.apps.bench.loop baseline")
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    args, ros_args = ap.parse_known_args(argv[1:])
    values = {spec.name: spec.default for spec in PARAMETERS}
    values["rate_hz"] = args.rate_hz
    config = ControllerConfig.from_ros_params({k: values[k] for k in ROS_PARAMETERS})
    ctrl = make_controller(config)
    timeout_s = values["displacement_timeout_s"]
    safe = values["safe_command"]
    sp_lo, sp_hi = values["setpoint_min"], values["setpoint_max"]
    rate = config.rate_hz
    period = 1.0 / rate
    nominal_us = 1e6 / rate

    print("baseline: " + configure_middleware(), flush=True)  # the nodes' transports
    # the loop nodes' process scheduling too (PHASER_ROS_NICE, default -20; SCHED_FIFO if
    # PHASER_ROS_RT_PRIORITY): the comparison is of the loop mechanism, under the same scheduling
    print(f"baseline: {schedule_process()[0]}", flush=True)
    rclpy.init(args=[argv[0], *ros_args])
    node = Node("controller_baseline")
    cmd_pub = node.create_publisher(StampedScalar, "command", CONTROL_QOS)
    state_pub = node.create_publisher(ControllerState, "controller_state", STATE_QOS)
    # the node's supervisory logic (stale feedback, self-stall, reference timeout)
    sup = LoopSupervisor(ctrl, safe_command=safe, displacement_timeout_s=timeout_s,
                         t_start=time.perf_counter(),
                         reference_timeout_s=values["reference_timeout_s"],
                         reference_action=values["reference_timeout_action"],
                         enabled=bool(values["start_enabled"]),
                         stale_hold_s=values["stale_hold_s"])
    st = {"r": 0.0, "r_t": -math.inf, "disp": (0.0, 0, -math.inf), "cycles": 0,
          "overruns": 0, "deadline": math.nan, "t_prev": math.nan, "compute_us": 0.0,
          "periods": [], "lat": []}
    cmd = StampedScalar()
    state = ControllerState()
    clock = time.perf_counter
    now_ns = time.time_ns

    def on_setpoint(msg):
        r = msg.data
        if math.isfinite(r) and sp_lo <= r <= sp_hi:
            st["r"] = r
            st["r_t"] = clock()

    def on_displacement(msg):
        y = msg.value
        if math.isfinite(y):
            s = msg.header.stamp
            st["disp"] = (y, stamp_to_ns(s), clock())

    def on_timer():
        t = clock()
        if st["cycles"] == 0:
            st["deadline"] = t
        late = t - st["deadline"]
        if late >= period:  # same rule as FixedRateLoop: whole periods late = skipped
            missed = int(late / period)
            st["overruns"] += missed
            st["deadline"] += missed * period
        y, y_ns, y_t = st["disp"]
        r = st["r"]
        u = sup.cycle(t, r, st["r_t"], y, y_t)
        ns = now_ns()
        cmd.value = u
        set_stamp(cmd.header, ns)
        cmd_pub.publish(cmd)
        # as the node: none on stale feedback (before the first sample its stamp is 0)
        latency = math.nan if sup.stale else (ns - y_ns) * 1e-3
        p_us = (t - st["t_prev"]) * 1e6
        set_stamp(state.header, ns)
        state.reference = r
        state.feedback = y
        state.error = r - y
        state.output = u
        state.phaser_angle_deg = ctrl.angle_deg
        state.magnitude = ctrl.magnitude
        state.saturated = ctrl.saturated
        state.enabled = sup.closed
        state.mode = config.mode
        state.cycle = st["cycles"]
        state.cycle_period_us = p_us
        state.period_error_us = p_us - nominal_us
        state.compute_time_us = st["compute_us"]
        state.overruns = st["overruns"]
        state.latency_us = latency
        state.rejected_setpoints = 0
        state_pub.publish(state)
        st["cycles"] += 1
        st["t_prev"] = t
        st["deadline"] += period
        st["compute_us"] = (clock() - t) * 1e6

    node.create_subscription(Float64, "setpoint", on_setpoint, SETPOINT_QOS)
    node.create_subscription(StampedScalar, "displacement", on_displacement, CONTROL_QOS)
    node.create_timer(period, on_timer)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    print(f"baseline: {config.mode!r} PhaserController at {rate:g} Hz in a create_timer "
          "callback on a SingleThreadedExecutor", flush=True)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        print(f"baseline: {st['cycles']} cycles, {st['overruns']} skipped", flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# ---------------------------------------------------------------- benchmark
@dataclass
class Phase:
    """One measured phase: its figures and the CPU of every process."""

    name: str
    figures: dict = field(default_factory=dict)
    cpu_percent: dict = field(default_factory=dict)
    summary_lines: list = field(default_factory=list)


def _wait(pred, timeout_s: float, children: list[NodeProcess], what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not pred():
        for c in children:
            if not c.alive():
                raise RuntimeError(f"{c.name} exited ({c.proc.returncode}) while waiting for "
                                   f"{what}; its output:\n{c.output()[-3000:]}")
        if time.monotonic() > t_end:
            raise RuntimeError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.05)


def _measure(phase: Phase, probe: Probe, ctl: NodeProcess, others: list[NodeProcess], args) -> None:
    """Warm up, then record ``args.seconds`` of messages and CPU of every process.

    The warm-up starts once the controller runs on fresh feedback (not from its first
    message: until its subscription matches the actuator it has no displacement).
    """
    everyone = [ctl, *others]
    n0 = probe.n_fed
    _wait(lambda: probe.n_fed > n0 + 10, args.startup_timeout_s, everyone,
          f"controller_state on fresh feedback from {ctl.name}")
    time.sleep(args.warmup_s)
    probe.clear()
    pids = {c.name: c.pid for c in everyone}
    pids["bench (probe)"] = os.getpid()
    c0 = {k: cpu_seconds(p, children=(p != os.getpid())) for k, p in pids.items()}
    th0 = thread_cpu_seconds(ctl.pid)
    steal0 = host_steal_seconds()
    t0 = time.monotonic()
    probe.recording = True
    time.sleep(args.seconds)
    probe.recording = False
    t1 = time.monotonic()
    steal1 = host_steal_seconds()
    c1 = {k: cpu_seconds(p, children=(p != os.getpid())) for k, p in pids.items()}
    th1 = thread_cpu_seconds(ctl.pid)
    for c in everyone:
        if not c.alive():
            raise RuntimeError(f"{c.name} exited ({c.proc.returncode}) during the measurement; "
                               f"its output:\n{c.output()[-3000:]}")
    phase.cpu_percent = {k: 100.0 * (c1[k] - c0[k]) / (t1 - t0) for k in pids}
    phase.figures = analyse(probe.states, probe.disps, args.rate_hz)
    phase.figures["cpu_percent"] = phase.cpu_percent[ctl.name]
    threads = {k: 100.0 * (th1[k] - th0.get(k, 0.0)) / (t1 - t0) for k in th1}
    phase.figures["controller_threads_cpu_percent"] = {
        k: round(v, 2) for k, v in sorted(threads.items(), key=lambda kv: -kv[1]) if v > 0.0}
    phase.figures["rate_hz"] = args.rate_hz
    ncpu = os.cpu_count() or 1
    phase.figures["host_steal_percent"] = 100.0 * (steal1 - steal0) / ((t1 - t0) * ncpu)


def combine_phases(phases: list[Phase]) -> Phase:
    """One phase from repeats of it: each figure's median over the repeats.

    Counts (integers) take the lower median, so they stay counts; the
    controller's per-thread CPU and the summary lines come from the repeat
    whose controller CPU is the median. ``figures["per_repeat"]`` keeps each
    repeat's :data:`RESULT_KEYS`.
    """
    import statistics

    if len(phases) == 1:
        return phases[0]
    out = Phase(phases[0].name)
    keys = [k for k in phases[0].figures if all(k in ph.figures for ph in phases)]
    for k in keys:
        vals = [ph.figures[k] for ph in phases]
        if all(isinstance(v, bool) for v in vals) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            continue  # dicts, flags: below
        finite = [v for v in vals if math.isfinite(v)]
        if not finite:
            out.figures[k] = math.nan
        elif all(isinstance(v, int) for v in finite):
            out.figures[k] = statistics.median_low(finite)
        else:
            out.figures[k] = statistics.median(finite)
    cpus = [ph.figures.get("cpu_percent", math.nan) for ph in phases]
    mid = phases[sorted(range(len(phases)), key=lambda i: (not math.isfinite(cpus[i]), cpus[i]))
                 [(len(phases) - 1) // 2]]
    out.figures["controller_threads_cpu_percent"] = mid.figures.get(
        "controller_threads_cpu_percent", {})
    out.cpu_percent = {k: statistics.median(ph.cpu_percent[k] for ph in phases)
                       for k in phases[0].cpu_percent
                       if all(k in ph.cpu_percent for ph in phases)}
    out.summary_lines = list(mid.summary_lines)
    out.figures["per_repeat"] = [{k: ph.figures.get(k) for k in RESULT_KEYS} for ph in phases]
    return out


def _stop_and_collect(phase: Phase, ctl: NodeProcess, keywords: tuple[str, ...]) -> None:
    code = ctl.stop()
    phase.figures["exit_code"] = code
    for line in ctl.output().splitlines():
        if any(k in line for k in keywords):
            phase.summary_lines.append(line.strip())


def _fmt(v, spec=".1f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return format(v, spec)


def _ratio(a, b) -> str:
    try:
        if not (math.isfinite(a) and math.isfinite(b)) or b == 0:
            return "n/a"
        return f"{a / b:.2f}"
    except TypeError:
        return "n/a"


ROWS = (
    ("achieved rate (Hz)", "achieved_hz", ".1f"),
    ("skipped cycles (overruns)", "overruns", "d"),
    ("|period error| p50 (us)", "period_err_p50_us", ".1f"),
    ("|period error| p99 (us)", "period_err_p99_us", ".1f"),
    ("|period error| max (us)", "period_err_max_us", ".1f"),
    ("latency disp->cmd p50 (us)", "latency_p50_us", ".0f"),
    ("latency disp->cmd p99 (us)", "latency_p99_us", ".0f"),
    ("stale-feedback cycles (no latency)", "latency_missing", "d"),
    ("controller CPU (% of 1 core)", "cpu_percent", ".1f"),
    ("compute per cycle mean (us)", "compute_mean_us", ".1f"),
    ("compute per cycle p99 (us)", "compute_p99_us", ".1f"),
    ("x-check rx |period err| p99 (us)", "rx_period_err_p99_us", ".1f"),
    ("x-check rx |period err| max (us)", "rx_period_err_max_us", ".1f"),
    ("x-check latency p50 (us)", "latency_xcheck_p50_us", ".0f"),
    ("x-check latency p99 (us)", "latency_xcheck_p99_us", ".0f"),
    ("transport actuator->probe p50 (us)", "transport_p50_us", ".0f"),
    ("controller_state msgs not received", "states_missing", "d"),
    ("host steal (% of all cpus)", "host_steal_percent", ".2f"),
)


def targets(ours: dict, base: dict, rate_hz: float,
            seconds: float) -> list[tuple[str, bool, str]]:
    """The issue's targets (benchmark figures, not test assertions): (name, met, value).

    Skipped cycles are judged as a fraction of the window's ``rate_hz * seconds`` cycles.
    """
    out = []
    a = ours.get("achieved_hz", math.nan)
    out.append((f"achieved >= {rate_hz * 0.999:g} Hz", a >= rate_hz * 0.999, f"{a:.1f} Hz"))
    o = ours.get("overruns", -1)
    frac = o / (rate_hz * seconds) if seconds > 0 else math.nan
    out.append(("skipped cycles <= 0.05 %", 0 <= frac <= 5e-4, f"{o} ({100 * frac:.3f} %)"))
    p, pb = ours.get("period_err_p99_us", math.nan), base.get("period_err_p99_us", math.nan)
    out.append(("p99 period error <= 0.5 x baseline", p <= 0.5 * pb,
                f"{p:.1f} vs 0.5 x {pb:.1f} us (ratio {_ratio(p, pb)})"))
    lat = ours.get("latency_p50_us", math.nan)
    out.append(("latency p50 <= 500 us", lat <= 500.0, f"{lat:.0f} us"))
    cpu = ours.get("cpu_percent", math.nan)
    out.append(("controller CPU <= 20 % of one core", cpu <= 20.0, f"{cpu:.1f} %"))
    return out


def report(ours: Phase, base: Phase, info: dict, args, command: str,
           extra: tuple[Phase, ...] = (), bare: dict | None = None,
           per_repeat: list | None = None) -> str:
    """The side-by-side text report (``extra``: more shutdown summaries to show; ``bare``:
    what :func:`bare_loop_cpu` measured; ``per_repeat``: :func:`targets` of each repeat)."""
    o, b = ours.figures, base.figures
    lines = [
        f"phaser-ros bench loop: {args.rate_hz:g} Hz, {args.seconds:g} s per phase, "
        f"ROS_DOMAIN_ID {args.domain_id}",
        f"machine: {info['nproc']} cpus, {info['cpu_model']}, kernel {info['kernel']}, "
        f"load average {' '.join(f'{x:.2f}' for x in info['loadavg_1_5_15'])} (at start)",
        f"command: {command}",
    ]
    n_rep = len(per_repeat or ()) or 1
    if n_rep > 1:
        lines.append(f"figures: the median of {n_rep} repeats of each phase (order alternating); "
                     "each repeat's targets below")
    load = info["loadavg_1_5_15"][0]
    if load > 0.25 * info["nproc"]:
        lines.append(f"NOTE: the machine is not idle (1-min load {load:.2f} on {info['nproc']} "
                     "cpus before this benchmark's own processes): the targets stated for an "
                     "idle machine cannot be judged from this run.")
    lines += [
        "",
        f"{'':36s} {'ours':>14s} {'baseline':>14s} {'ours/baseline':>14s}",
        f"{'':36s} {'FixedRateLoop':>14s} {'create_timer':>14s}",
    ]
    for label, key, spec in ROWS:
        vo, vb = o.get(key, math.nan), b.get(key, math.nan)
        lines.append(f"{label:36s} {_fmt(vo, spec):>14s} {_fmt(vb, spec):>14s} "
                     f"{_ratio(vo, vb):>14s}")
    lines.append("")
    lines.append("CPU per process over the window (% of one core):")
    for phase in (ours, base):
        cells = ", ".join(f"{k} {v:.1f}" for k, v in phase.cpu_percent.items())
        lines.append(f"  {phase.name:9s} {cells}")
    for phase in (ours, base):
        th = phase.figures.get("controller_threads_cpu_percent", {})
        cells = ", ".join(f"{k} {v:.1f}" for k, v in list(th.items())[:6])
        lines.append(f"  {phase.name:9s} threads of the controller process: {cells}")
    if bare is not None:
        lines.append(f"  floor     {bare_loop_line(bare)}")
    lines.append("")
    lines.append("targets (benchmark figures on this machine, this run"
                 + (f", on the medians of {n_rep} repeats" if n_rep > 1 else "") + "):")
    for name, met, value in targets(o, b, args.rate_hz, args.seconds):
        lines.append(f"  [{'met' if met else 'MISSED':6s}] {name}: {value}")
    if n_rep > 1:
        lines.append("per repeat:")
        for i, (name, _, _) in enumerate(per_repeat[0]):
            cells = "; ".join(t[i][2] for t in per_repeat)
            lines.append(f"  {name}: met in {sum(bool(t[i][1]) for t in per_repeat)} of "
                         f"{n_rep} ({cells})")
    lines.append("")
    lines.append("definitions: period error = |start-to-start period - nominal| from the loop's "
                 "own timestamps;")
    lines.append("  latency = command header.stamp (publish) - header.stamp of the displacement "
                 "sample used (actuator publish);")
    lines.append("  x-check rows: receive times / matched displacement stamps seen by this "
                 "process (independent subscriber).")
    for phase in (ours, base, *extra):
        if phase.summary_lines:
            lines.append(f"{phase.name} shutdown summary:")
            lines.extend(f"  {line}" for line in phase.summary_lines)
    return "\n".join(lines)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run the loop benchmark (see the module docstring); return the exit code."""
    # One function (~165 lines): argument parsing, then the two phases (ours, baseline)
    # against the same actuator inside one try/finally that stops every child; the figures
    # come from Probe, period_figures and cpu_seconds (tested alone).
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="controller and actuator rate")
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement window per phase")
    ap.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    ap.add_argument("--warmup-s", type=float, default=2.0,
                    help="settling time after the controller's first message on fresh feedback")
    ap.add_argument("--startup-timeout-s", type=float, default=60.0)
    ap.add_argument("--order", choices=("ours-first", "baseline-first"), default="ours-first")
    ap.add_argument("--repeats", type=int, default=1,
                    help="pairs of phases, the order alternating (ours, baseline, baseline, "
                         "ours, ...); the figures are each one's median over the repeats, and "
                         "every target is also judged per repeat")
    ap.add_argument("--spin-us", type=float, default=0.0,
                    help="busy-wait before each deadline (controller and actuator loops)")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority of the controller and actuator loop threads")
    ap.add_argument("--input-mode", choices=("loop", "executor"), default="loop",
                    help="controller and actuator input_mode (executor: phase_us 600 for the "
                         "controller, its documented setting)")
    ap.add_argument("--setpoint-rate-hz", type=float, default=100.0,
                    help="rate of the sine setpoint (1 Hz, amplitude 1)")
    ap.add_argument("--noise-std", type=float, default=1e-4,
                    help="actuator sensor noise (makes displacement values unique for the "
                         "latency cross-check)")
    ap.add_argument("--no-xcheck", action="store_true",
                    help="do not subscribe to displacement here (drops the latency cross-check "
                         "and the probe's 1 kHz displacement load)")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID (default: a free one picked at random)")
    ap.add_argument("--log-dir", default=None, help="node logs (default: a temp dir)")
    ap.add_argument("--actuator-netns", metavar="NS", default=None,
                    help="run the actuator in network namespace NS (`ip netns exec NS`, root): "
                         "the loop over a network link; see docs/nodes.md, 'Across machines'")
    ap.add_argument("--static-peers", metavar="ADDRS", default=None,
                    help="ROS_STATIC_PEERS of this side (probe, controller, monitor, setpoint): "
                         "the actuator's address, for unicast discovery across the link")
    ap.add_argument("--actuator-static-peers", metavar="ADDRS", default=None,
                    help="ROS_STATIC_PEERS of the actuator: this side's address")
    ap.add_argument("--channels", type=int, nargs="+", metavar="N", default=None,
                    help="channel scaling instead (phaser_ros.apps.bench.channels): for each N, "
                         "one multi_actuator + multi_controller pair with N channels, and N "
                         "single-channel pairs for N <= --separate-max")
    ap.add_argument("--separate-max", type=int, default=3,
                    help="--channels: the largest N also run as N separate process pairs")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.rate_hz) and args.rate_hz > 0):
        ap.error(f"--rate-hz must be > 0, got {args.rate_hz!r}")
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        ap.error(f"--seconds must be > 0, got {args.seconds!r}")
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats!r}")
    if args.domain_id is None:
        args.domain_id = pick_domain_id()
    command = " ".join(["phaser-ros bench loop", *(argv if argv is not None else sys.argv[1:])])
    info = machine_info()
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="phaser-bench-loop-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    peers = {"ROS_STATIC_PEERS": args.static_peers} if args.static_peers else {}
    os.environ.update(peers)
    env = child_env(args.domain_id, peers)
    act_env = child_env(args.domain_id, {"ROS_STATIC_PEERS": args.actuator_static_peers}
                        if args.actuator_static_peers else None)
    act_prefix = ("ip", "netns", "exec", args.actuator_netns) if args.actuator_netns else ()
    if args.channels:
        from .channels import main_channels

        return main_channels(args, env, log_dir, command, info)

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from phaser_ros.ros.runtime import make_executor

    loop_params = {"spin_us": args.spin_us, "rt_priority": args.rt_priority}
    children: list[NodeProcess] = []
    rclpy.init(args=None, domain_id=args.domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("bench_probe")
    probe = Probe(node, displacements=not args.no_xcheck)
    executor = make_executor()
    executor.add_node(node)
    spinner = SpinThread(executor)
    phases: dict[str, list[Phase]] = {}
    try:
        where = f" (actuator in network namespace {args.actuator_netns})" if args.actuator_netns else ""
        print(f"starting actuator{where}, monitor, setpoint on ROS_DOMAIN_ID {args.domain_id} "
              f"(logs in {log_dir})", flush=True)
        act = _spawn_node("actuator", {"rate_hz": args.rate_hz, "noise_std": args.noise_std,
                                       "seed": 1, "input_mode": args.input_mode, **loop_params},
                          act_env, log_dir, act_prefix)
        mon = _spawn_node("monitor", {"sample_rate_hz": args.rate_hz,
                                      "expected_rate_hz": args.rate_hz}, env, log_dir)
        spt = _spawn_node("setpoint", {"kind": "sine", "amplitude": 1.0, "frequency_hz": 1.0,
                                       "rate_hz": args.setpoint_rate_hz}, env, log_dir)
        children += [act, mon, spt]
        _wait(lambda: args.no_xcheck or probe.n_disps > 100, args.startup_timeout_s, children,
              "displacement")
        if args.no_xcheck:
            time.sleep(1.0)
        order = ["ours", "baseline"] if args.order == "ours-first" else ["baseline", "ours"]
        # repeats alternate the order (ABBA...): a drift of the machine falls on both alike
        sequence = [(rep, name) for rep in range(args.repeats)
                    for name in (order if rep % 2 == 0 else order[::-1])]
        for rep, name in sequence:
            phase = Phase(name)
            if name == "ours":
                extra = {"input_mode": args.input_mode}
                if args.input_mode == "executor":
                    extra["phase_us"] = 600.0
                ctl = _spawn_node("controller", {"rate_hz": args.rate_hz, **loop_params, **extra},
                                  env, log_dir)
                keys = ("cycles ", "period mean", "period error", "compute mean", "input wait",
                        "latency", "scheduling", "SCHED")
            else:
                code = ("import sys\nfrom phaser_ros.apps.bench.loop import baseline_main\n"
                        "sys.exit(baseline_main(sys.argv))\n")
                ctl = spawn("baseline", [sys.executable, "-c", code, "--rate-hz",
                                         str(args.rate_hz)], env, log_dir / "baseline.log")
                keys = ("baseline:",)
            children.append(ctl)
            rep_text = f" (repeat {rep + 1}/{args.repeats})" if args.repeats > 1 else ""
            print(f"phase {name}{rep_text}: {ctl.name} pid {ctl.pid}, measuring "
                  f"{args.seconds:g} s ...", flush=True)
            _measure(phase, probe, ctl, [act, mon, spt], args)
            _stop_and_collect(phase, ctl, keys)
            phases.setdefault(name, []).append(phase)
            time.sleep(0.5)  # let the last messages of this phase drain
        bare_s = min(args.seconds, 10.0)
        print(f"bare loop (the CPU floor): {bare_s:g} s ...", flush=True)
        bare = bare_loop_cpu(bare_s, args.rate_hz, env)
    finally:
        for c in reversed(children):
            c.stop()
        spinner.stop()
        node.destroy_node()
        rclpy.try_shutdown()

    ours, base = combine_phases(phases["ours"]), combine_phases(phases["baseline"])
    per_repeat = [targets(o.figures, b.figures, args.rate_hz, args.seconds)
                  for o, b in zip(phases["ours"], phases["baseline"])]
    actuator = Phase("actuator (whole run, both phases)")
    for line in children[0].output().splitlines() if children else ():
        if any(k in line for k in ("cycles ", "period mean", "compute mean", "SCHED")):
            actuator.summary_lines.append(line.strip())
    text = report(ours, base, info, args, command, extra=(actuator,), bare=bare,
                  per_repeat=per_repeat)
    print()
    print(text)
    if args.json:
        doc = {
            "ours": {k: ours.figures.get(k) for k in RESULT_KEYS},
            "baseline": {k: base.figures.get(k) for k in RESULT_KEYS},
            "ratio_ours_over_baseline": {
                k: (ours.figures[k] / base.figures[k]
                    if isinstance(ours.figures.get(k), (int, float))
                    and isinstance(base.figures.get(k), (int, float)) and base.figures[k]
                    else None)
                for k in RESULT_KEYS if k != "rate_hz"},
            "details": {"ours": ours.figures, "baseline": base.figures,
                        "cpu_percent": {"ours": ours.cpu_percent,
                                        "baseline": base.cpu_percent},
                        "summary_lines": {"ours": ours.summary_lines,
                                          "baseline": base.summary_lines,
                                          "actuator": actuator.summary_lines}},
            "bare_loop": bare,
            "repeats": args.repeats,
            "targets_per_repeat": [[{"target": n, "met": bool(m), "value": v} for n, m, v in t]
                                   for t in per_repeat],
            "targets": [{"target": n, "met": bool(m), "value": v}
                        for n, m, v in targets(ours.figures, base.figures, args.rate_hz, args.seconds)],
            "settings": {"rate_hz": args.rate_hz, "seconds": args.seconds,
                         "warmup_s": args.warmup_s, "order": args.order,
                         "repeats": args.repeats,
                         "spin_us": args.spin_us, "rt_priority": args.rt_priority,
                         "input_mode": args.input_mode,
                         "setpoint_rate_hz": args.setpoint_rate_hz,
                         "noise_std": args.noise_std, "domain_id": args.domain_id,
                         "xcheck": not args.no_xcheck,
                         "actuator_netns": args.actuator_netns,
                         "static_peers": args.static_peers,
                         "actuator_static_peers": args.actuator_static_peers,
                         "fastdds_builtin_transports":
                             os.environ.get("FASTDDS_BUILTIN_TRANSPORTS", "")},
            "machine": info,
            "command": command,
            "logs": str(log_dir),
        }
        Path(args.json).write_text(json.dumps(jsonable(doc), indent=2) + "\n")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
