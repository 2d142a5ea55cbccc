"""Soak test: the whole graph at 1 kHz for N minutes; memory growth, overruns, rejected inputs.

``phaser-ros bench soak --minutes N [--json FILE]`` starts the actuator, the
controller, the monitor and a setpoint generator (``fig18_continuous``,
repeating: amplitude and frequency change all the time) as separate
processes on a private ROS domain (localhost discovery), lets them run for
``--warmup-s`` and then ``--minutes``, and stops them with SIGINT.

Figures, per node
-----------------
rss_first_mib, rss_last_mib, rss_growth_mib
    ``VmRSS`` of the node process from ``/proc/<pid>/status``, sampled every
    ``--sample-s`` after the warm-up. Growth = mean of the samples of the
    last window minus mean of the first window, the window being one minute
    (or a third of the run, if the run is shorter than three minutes).
cycles, achieved_hz, overruns
    the fixed-rate loop's own shutdown statistics (whole run including the
    warm-up; the monitor has no loop: its samples and loops instead).
rejected_inputs
    controller: refused setpoints (non-finite + out of range); actuator:
    refused non-finite commands; monitor: non-finite samples ignored.
exit_code
    the node's exit status after SIGINT (0 = clean shutdown).
scheduling
    what the node's process and loop thread got (its log's "process
    scheduling" and "loop thread scheduling" lines: nice value, autogroup,
    EEVDF slice, SCHED_FIFO), None if not logged.

max_period_ms, loop_stalls (controller, actuator)
    the longest loop period after the warm-up (from each node's
    ``/diagnostics`` "Period max in window (us)") and the loop stalls --
    periods longer than the stall threshold (50 ms) -- counted after the
    warm-up ("Stalls total").
safe_episodes (actuator)
    safe-command episodes after the first command (a controller silent for
    longer than the actuator's ``command_timeout_s``).
stale_episodes, stale_safe_episodes (controller)
    stale-feedback episodes after the warm-up (displacement older than
    ``displacement_timeout_s``: command held), and those of them that
    outlasted ``stale_hold_s`` (the controller's safe command).

Peer churn (``--churn-s``, default 3 s; 0 = none): every that many seconds
a peer process joins the graph and leaves abruptly, in turn one that
publishes one setpoint (the value the generator published last) and
``os._exit``s, one that reads a controller parameter and ``os._exit``s, and
one that subscribes ``command`` and ``controller_state`` and is killed by
SIGKILL -- ordinary ROS use (command-line tools, scripts that just end).
``peers`` counts them, ``peer_failures`` those that did not do their job.

skipped_cycles (controller, actuator)
    cycles the loop skipped after the warm-up (its ``/diagnostics``
    "Overruns (skipped cycles)", last report minus the one at the warm-up's end).

``--rt-priority P`` gives the loop nodes (actuator, controller) ``rt_priority``
P (their loop thread at ``SCHED_FIFO`` P; the bare loop too); unset, their
default. ``--ab P`` is the scheduling A/B: the soak run in blocks that
alternate ``rt_priority`` 0 (normal scheduling) and P (ABBA order,
``--ab-blocks`` blocks per arm, ``--minutes`` per arm in all), each block a
fresh graph, and the max period and skipped cycles of each arm side by side.

``crashes`` counts nodes that exited before the end, or did not exit 0.
``setpoints_changed`` counts changes of value seen on ``setpoint`` by this
process (it subscribes to ``setpoint`` at the generator's rate, 100 Hz by
default, and to nothing at 1 kHz).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

from phaser_ros.jsonable import jsonable
from phaser_ros.ros.processes import NodeProcess, child_env, pick_domain_id

from .loop import _spawn_node, host_steal_seconds, machine_info

__all__ = ["main", "rss_kib", "rss_growth", "parse_log", "scheduling", "PEER_CODE",
           "PEER_KINDS", "ab_order", "ab_summary"]

#: peers that join and leave abruptly (run as ``python -c CODE [arg]``); each prints what
#: it did before it goes
PEER_CODE = {
    "setpoint": """
import os, sys, time, rclpy
from std_msgs.msg import Float64
rclpy.init(); n = rclpy.create_node("peer_setpoint_once")
pub = n.create_publisher(Float64, "setpoint", 10)
t0 = time.monotonic()
while pub.get_subscription_count() == 0 and time.monotonic() - t0 < 30: time.sleep(0.01)
pub.publish(Float64(data=float(sys.argv[1]) if len(sys.argv) > 1 else 0.5))
time.sleep(0.2)  # let the reliable sample be acknowledged, then vanish without cleanup
print("published", flush=True)
os._exit(0)
""",
    "param": """
import os, rclpy
from rcl_interfaces.srv import GetParameters
rclpy.init(); n = rclpy.create_node("peer_param_read")
c = n.create_client(GetParameters, "controller/get_parameters")
assert c.wait_for_service(30.0)
f = c.call_async(GetParameters.Request(names=["loop_gain"]))
rclpy.spin_until_future_complete(n, f, timeout_sec=30.0)
print("loop_gain", f.result().values[0].double_value, flush=True)
os._exit(0)
""",
    "sub": """
import os, signal, time, rclpy
from msg_defs.msg import ControllerState, StampedScalar
from phaser_ros.ros.qos import CONTROL_QOS, STATE_QOS
rclpy.init(); n = rclpy.create_node("peer_subscriber")
got = {"command": 0, "controller_state": 0}
def count(key):
    def cb(msg): got[key] += 1
    return cb
n.create_subscription(StampedScalar, "command", count("command"), CONTROL_QOS)
n.create_subscription(ControllerState, "controller_state", count("controller_state"), STATE_QOS)
t0 = time.monotonic()
while min(got.values()) < 50 and time.monotonic() - t0 < 30: rclpy.spin_once(n, timeout_sec=0.05)
print("received", got["command"], got["controller_state"], flush=True)
os.kill(os.getpid(), signal.SIGKILL)
""",
}
PEER_KINDS = ("setpoint", "param", "sub")


def peer_ok(kind: str, returncode: int, output: str) -> bool:
    """Did a peer of ``kind`` do its job (and leave the way it should)?"""
    if kind == "sub":
        return returncode == -9 and "received" in output and int(output.split()[-1]) >= 50
    if kind == "param":
        return returncode == 0 and "loop_gain" in output
    return returncode == 0 and "published" in output


class PeerChurn:
    """A thread starting one abrupt peer every ``period_s`` (kinds in turn) until stopped."""

    def __init__(self, period_s: float, env: dict, value=lambda: 0.5) -> None:
        self.period_s = period_s
        self.env = env
        self.value = value
        self.peers = 0
        self.started: list[float] = []  # time.monotonic() of each peer's start
        self.failures: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="peer-churn", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=60.0)

    def _run(self) -> None:
        import subprocess

        i = 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            kind = PEER_KINDS[i % len(PEER_KINDS)]
            extra = [repr(float(self.value()))] if kind == "setpoint" else []
            self.started.append(time.monotonic())
            proc = subprocess.Popen([sys.executable, "-c", PEER_CODE[kind], *extra],
                                    env=self.env, stdin=subprocess.DEVNULL,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            try:
                out = proc.communicate(timeout=60.0)[0]
            except subprocess.TimeoutExpired:
                proc.kill()
                out = proc.communicate()[0] + " (timed out)"
            self.peers += 1
            if not peer_ok(kind, proc.returncode, out):
                self.failures.append(f"{kind}: exit {proc.returncode}: {out[-300:]}")
            i += 1
            next_t += self.period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))

NODES = ("actuator", "controller", "monitor", "setpoint")

_CYCLES = re.compile(r"cycles (\d+) in ([\d.]+) s: ([\d.]+) Hz .*?overruns \(skipped cycles\) "
                     r"(\d+)")
_CTL_REJECTED = re.compile(r"rejected setpoints: (\d+) non-finite, (\d+) out of range")
_ACT_REJECTED = re.compile(r"commands: (\d+) non-finite refused")
_MON = re.compile(r"(\d+) samples, (\d+) loops since the last reset, (\d+) controller cycles "
                  r"not received, (\d+) non-finite samples ignored")


#: a loop-timing window whose longest period exceeds this counts as long (ms): half the
#: soak target (10 ms), so that there are enough of them to tell where they come from
LONG_PERIOD_MS = 5.0
#: a long window counts as "after a peer" if a peer started this long before its report (s):
#: the report covers the second before it, and a peer's start-up (importing rclpy) takes ~1 s
PEER_LOOKBACK_S = 2.5


def long_periods(reports, peer_starts, steal, threshold_ms: float = LONG_PERIOD_MS,
                 lookback_s: float = PEER_LOOKBACK_S) -> dict:
    """Where the long loop periods of a soak were: per node, together, after a peer, with steal.

    Parameters
    ----------
    reports : sequence of (float, str, float)
        (receive time s, node, longest period in the report's window us), one
        per loop-timing report (about 1 s windows).
    peer_starts : sequence of float
        Start time (s, same clock) of each churn peer.
    steal : sequence of (float, float)
        (time s, the host's steal time so far, s; NaN if unreadable), about one per second
        (:func:`~phaser_ros.apps.bench.loop.host_steal_seconds`).
    threshold_ms, lookback_s : float
        What counts as long; how far before a report a peer start counts.

    Returns
    -------
    dict
        ``windows`` / ``reports`` per node (long / all), ``both`` (long windows of
        the controller with a long actuator window reported within 1 s),
        ``after_peer``, ``with_steal`` (long windows of either node with a peer
        start in the lookback / steal time in the second before the report), and
        ``periods_ms`` (the long ones, with their times relative to the first report).
    """
    import bisect

    nodes = ("controller", "actuator")
    long = [(t, n, v / 1e3) for t, n, v in reports if v / 1e3 > threshold_ms]
    starts = sorted(peer_starts)
    st_t = [t for t, _ in steal]

    def steal_in(t0: float, t1: float) -> float:
        i, j = bisect.bisect_left(st_t, t0), bisect.bisect_right(st_t, t1)
        if j - i < 1 or i == 0:
            i = max(i - 1, 0)
        vals = [v for _, v in steal[i:j + 1] if math.isfinite(v)]
        return (vals[-1] - vals[0]) if len(vals) >= 2 else 0

    after_peer = with_steal = 0
    for t, _, _ in long:
        k = bisect.bisect_right(starts, t)
        if k and t - starts[k - 1] <= lookback_s:
            after_peer += 1
        if steal_in(t - 1.5, t + 0.5) > 0:
            with_steal += 1
    ctl = [t for t, n, _ in long if n == "controller"]
    act = [t for t, n, _ in long if n == "actuator"]
    both = sum(1 for t in ctl if any(abs(t - a) <= 1.0 for a in act))
    t_first = reports[0][0] if reports else 0.0
    return {
        "threshold_ms": threshold_ms,
        "peer_lookback_s": lookback_s,
        "reports": {n: sum(1 for _, m, _ in reports if m == n) for n in nodes},
        "windows": {n: sum(1 for _, m, _ in long if m == n) for n in nodes},
        "both": both,
        "after_peer": after_peer,
        "with_steal": with_steal,
        "periods_ms": [(round(t - t_first, 3), n, v) for t, n, v in long],
    }


def bare_loop(seconds: float, rate_hz: float = 1000.0, stop: threading.Event | None = None
              ) -> dict:
    """The soak's baseline: the nodes' fixed-rate loop with an empty cycle, no ROS, no DDS.

    Same process scheduling as the loop nodes
    (:func:`~phaser_ros.ros.runtime.schedule_process`: ``PHASER_ROS_NICE``,
    default nice -20 with its own autogroup; ``PHASER_ROS_RT_PRIORITY`` if set) and
    the same :class:`~phaser_ros.ros.loop.FixedRateLoop` (absolute
    ``clock_nanosleep``, EEVDF slice, catch-up); whatever long periods it has
    come from the machine (scheduler, host), not from the middleware or the GIL.

    Returns
    -------
    dict
        ``scheduling`` (what the process and the loop thread got), ``cycles``,
        ``cpu_percent`` (the process's CPU while the loop ran, % of one core:
        the machine's cost of a 1 kHz Python loop thread that does nothing),
        and ``windows``: ``[t_s, longest period in the window ms]`` per 1 s
        window, ``t_s`` on ``time.monotonic`` (shared by every process of the
        host) at the window's end.
    """
    from phaser_ros.ros.loop import FixedRateLoop
    from phaser_ros.ros.runtime import schedule_process

    sched, prio = schedule_process()  # what init() gives the loop nodes
    windows: list[list[float]] = []
    state = {"prev": math.nan, "max": 0.0, "end": time.monotonic() + 1.0}

    def cycle(t: float) -> None:
        gap = t - state["prev"]
        state["prev"] = t
        if gap > state["max"]:
            state["max"] = gap
        now = time.monotonic()
        if now >= state["end"]:
            windows.append([now, state["max"] * 1e3])
            state["max"] = 0.0
            state["end"] = now + 1.0

    loop = FixedRateLoop(rate_hz, cycle, name="bare-loop",
                         rt_priority=prio)
    t0, c0 = time.monotonic(), time.process_time()
    loop.start()
    (stop or threading.Event()).wait(seconds)
    loop.stop()
    cpu = 100.0 * (time.process_time() - c0) / max(time.monotonic() - t0, 1e-9)
    return {"scheduling": f"{sched} | loop thread: {loop.rt_status}",
            "cycles": loop.stats.cycles, "cpu_percent": cpu, "windows": windows}


def _bare_loop_main() -> None:
    """``python -c`` entry of the baseline child: :func:`bare_loop` for at most ``argv[1]`` s
    or until SIGTERM, then its result as one JSON line."""
    import signal

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(json.dumps(bare_loop(float(sys.argv[1]), stop=stop)), flush=True)


def bare_loop_summary(result: dict, t_from: float, t_to: float) -> dict:
    """The baseline's longest period and long windows between ``t_from`` and ``t_to``.

    Parameters
    ----------
    result : dict
        What :func:`bare_loop` returned.
    t_from, t_to : float
        The soak's measured span (``time.monotonic``, s).
    """
    w = [v for t, v in result.get("windows", []) if t_from <= t <= t_to + 1.0]
    return {"scheduling": result.get("scheduling"), "windows": len(w),
            "cpu_percent": result.get("cpu_percent", math.nan),
            "max_period_ms": max(w) if w else math.nan,
            "windows_over_ms": {str(LONG_PERIOD_MS): sum(1 for v in w if v > LONG_PERIOD_MS),
                                "10.0": sum(1 for v in w if v > 10.0)}}


def rss_kib(pid: int) -> float:
    """``VmRSS`` of process ``pid`` in KiB (NaN if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return float(line.split()[1])
    except (FileNotFoundError, ProcessLookupError):
        pass
    return math.nan


def rss_growth(samples: list[tuple[float, float]], window_s: float) -> float:
    """Mean RSS of the last ``window_s`` minus the mean of the first ``window_s`` (same units).

    ``samples`` are ``(t_s, rss)`` in time order; NaN if fewer than two.
    """
    good = [(t, v) for t, v in samples if math.isfinite(v)]
    if len(good) < 2:
        return math.nan
    t0, t1 = good[0][0], good[-1][0]
    first = [v for t, v in good if t <= t0 + window_s] or [good[0][1]]
    last = [v for t, v in good if t >= t1 - window_s] or [good[-1][1]]
    return sum(last) / len(last) - sum(first) / len(first)


def parse_log(name: str, text: str) -> dict:
    """Shutdown statistics of node ``name`` from its log (missing figures: None)."""
    out: dict = {"cycles": None, "achieved_hz": None, "overruns": None,
                 "rejected_inputs": None}
    m = _CYCLES.search(text)
    if m:
        out.update(cycles=int(m.group(1)), achieved_hz=float(m.group(3)),
                   overruns=int(m.group(4)))
    if name == "controller":
        m = _CTL_REJECTED.search(text)
        if m:
            out["rejected_inputs"] = int(m.group(1)) + int(m.group(2))
    elif name == "actuator":
        m = _ACT_REJECTED.search(text)
        if m:
            out["rejected_inputs"] = int(m.group(1))
    elif name == "monitor":
        m = _MON.search(text)
        if m:
            out.update(samples=int(m.group(1)), loops=int(m.group(2)),
                       cycles_not_received=int(m.group(3)), rejected_inputs=int(m.group(4)))
    elif name == "setpoint":
        out["rejected_inputs"] = 0  # no inputs
    return out


_SCHED = re.compile(r"\]: ((?:process|loop thread) scheduling: [^\n]*)")


def scheduling(text: str) -> str | None:
    """The node log's scheduling lines joined with " | " (None if there are none)."""
    found = _SCHED.findall(text)
    return " | ".join(found) if found else None


def _stalls(loops: dict, name: str) -> int:
    """'Stalls total' of ``name``'s latest loop-timing report (0 if none yet)."""
    v = loops[name].get("loop timing", {}).get("Stalls total")
    return int(float(v)) if v is not None else 0


def _episodes(loops: dict) -> int:
    """The actuator's safe-command episodes after its first command (latest report)."""
    v = loops["actuator"].get("command", {}).get("Safe-command episodes after the first command")
    return int(float(v)) if v is not None else 0


def _stale(loops: dict) -> tuple[int, int]:
    """The controller's stale-feedback episodes and those that went safe (latest report)."""
    fb = loops["controller"].get("feedback", {})
    return tuple(int(float(fb.get(k) or 0)) for k in ("Stale events",
                                                      "Stale episodes that went safe"))


def _overruns(loops: dict, name: str) -> int:
    """'Overruns (skipped cycles)' of ``name``'s latest loop-timing report (0 if none yet)."""
    v = loops[name].get("loop timing", {}).get("Overruns (skipped cycles)")
    return int(float(v)) if v is not None else 0


def ab_order(blocks: int) -> list[int]:
    """Arm (0 or 1) of each of ``2 * blocks`` blocks, in ABBA order (a drift in the
    machine's load falls on both arms alike): 0 1 1 0 0 1 ..."""
    return [(i + i // 2) % 2 for i in range(2 * blocks)]


def ab_summary(reports: list[dict]) -> dict:
    """One arm's figures over its blocks (soak reports): the longest period and the sums.

    Returns
    -------
    dict
        ``minutes``; per loop node ``max_period_ms`` (over the blocks),
        ``skipped_cycles`` (sum) and ``skipped_per_minute``; ``loop_stalls``,
        ``peers``, ``crashes`` (sums); ``bare_loop_max_ms`` (over the blocks).
    """
    minutes = sum(r["duration_s"] for r in reports) / 60.0
    out: dict = {"blocks": len(reports), "minutes": minutes,
                 "crashes": sum(r["crashes"] for r in reports),
                 "peers": sum(r["peers"] for r in reports)}
    for n in ("controller", "actuator"):
        skipped = sum(r["skipped_cycles"][n] for r in reports)
        out[n] = {"max_period_ms": max(r["max_period_ms"][n] for r in reports),
                  "max_period_ms_per_block": [r["max_period_ms"][n] for r in reports],
                  "skipped_cycles": skipped,
                  "skipped_per_minute": skipped / minutes if minutes > 0 else math.nan,
                  "loop_stalls": sum(r["loop_stalls"][n] for r in reports)}
    bare = [r["bare_loop"]["max_period_ms"] for r in reports if r.get("bare_loop")]
    out["bare_loop_max_ms"] = max(bare) if bare else math.nan
    return out


def _ab_main(args, argv: list[str]) -> int:
    """``--ab P``: the soak in alternating blocks, rt_priority 0 and P; print both arms."""
    import subprocess

    from phaser_ros.nodes.controller import NODE_PARAMETERS

    shipped = next(s.default for s in NODE_PARAMETERS if s.name == "rt_priority")
    arms = (0, args.ab)
    block_min = args.minutes / args.ab_blocks
    # the same options for every block, without the A/B's own
    keep, skip = [], {"--ab", "--ab-blocks", "--minutes", "--json", "--rt-priority", "--log-dir"}
    it = iter(argv)
    for a in it:
        key = a.split("=", 1)[0]
        if key in skip:
            if "=" not in a:
                next(it, None)
            continue
        keep.append(a)
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="phaser-bench-soak-ab-"))
    reports: dict[int, list[dict]] = {0: [], 1: []}
    status = 0
    for i, arm in enumerate(ab_order(args.ab_blocks)):
        prio = arms[arm]
        out = log_dir / f"block{i}-rt{prio}.json"
        cmd = [sys.executable, "-c", "import sys\nfrom phaser_ros.apps.bench.soak import main\n"
               "sys.exit(main(sys.argv[1:]))", *keep, "--minutes", repr(block_min),
               "--rt-priority", str(prio), "--json", str(out),
               "--log-dir", str(log_dir / f"block{i}")]
        print(f"soak A/B: block {i + 1}/{2 * args.ab_blocks}, rt_priority {prio}, "
              f"{block_min:g} min", flush=True)
        code = subprocess.run(cmd, stdin=subprocess.DEVNULL).returncode
        if code != 0 or not out.exists():
            print(f"soak A/B: block {i + 1} failed (exit {code})", file=sys.stderr)
            status = 1
            if not out.exists():
                continue
        reports[arm].append(json.loads(out.read_text()))
    if not (reports[0] and reports[1]):
        return 1
    summary = {str(arms[a]): ab_summary(reports[a]) for a in (0, 1)}
    print(f"\nsoak A/B (same run, ABBA blocks of {block_min:g} min; shipped default "
          f"rt_priority {shipped}):")
    print(f"{'rt_priority':<13}{'minutes':>8}{'ctl max ms':>12}{'act max ms':>12}"
          f"{'ctl skipped':>13}{'act skipped':>13}{'/min ctl':>10}{'/min act':>10}"
          f"{'stalls':>8}{'bare max':>10}{'crashes':>9}")
    for a in (0, 1):
        v = summary[str(arms[a])]
        c, t = v["controller"], v["actuator"]
        print(f"{arms[a]:<13}{v['minutes']:>8.2f}{c['max_period_ms']:>12.2f}"
              f"{t['max_period_ms']:>12.2f}{c['skipped_cycles']:>13d}{t['skipped_cycles']:>13d}"
              f"{c['skipped_per_minute']:>10.1f}{t['skipped_per_minute']:>10.1f}"
              f"{c['loop_stalls'] + t['loop_stalls']:>8d}{v['bare_loop_max_ms']:>10.2f}"
              f"{v['crashes']:>9d}")
    for a in (0, 1):
        v = summary[str(arms[a])]
        print(f"rt_priority {arms[a]} per block, max period ms: controller "
              f"{v['controller']['max_period_ms_per_block']}, actuator "
              f"{v['actuator']['max_period_ms_per_block']}")
    if args.json:
        Path(args.json).write_text(json.dumps(jsonable(
            {"command": " ".join(["phaser-ros bench soak", *argv]), "shipped_rt_priority": shipped,
             "block_minutes": block_min, "order": [arms[a] for a in ab_order(args.ab_blocks)],
             "arms": summary, "blocks": {str(arms[a]): reports[a] for a in (0, 1)}}),
            indent=2) + "\n")
        print(f"wrote {args.json}")
    return status


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run the soak (see the module docstring); return 0 if nothing crashed."""
    ap = _parser(prog)
    args = ap.parse_args(argv)
    for name, v in (("rt-priority", args.rt_priority), ("ab", args.ab)):
        if v is not None and not 0 <= v <= 99:
            ap.error(f"--{name} must be in 0..99, got {v!r}")
    if args.ab is not None:
        if args.ab < 1 or args.ab_blocks < 1:
            ap.error("--ab needs a priority >= 1 and --ab-blocks >= 1")
        return _ab_main(args, list(argv if argv is not None else sys.argv[1:]))
    _check_args(ap, args)
    if args.domain_id is None:
        args.domain_id = pick_domain_id()
    command = " ".join(["phaser-ros bench soak", *(argv if argv is not None else sys.argv[1:])])
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="phaser-bench-soak-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env = child_env(args.domain_id)
    probe = _SoakProbe(args.domain_id)
    run = _run_soak(args, env, log_dir, probe)
    if run["status"]:
        return run["status"]
    report = _soak_report(args, command, probe, run)
    _print_report(args, report)
    return 0 if report["crashes"] == 0 else 1


def _parser(prog: str | None) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0, help="measured duration")
    ap.add_argument("--warmup-s", type=float, default=10.0,
                    help="run this long before the first RSS sample")
    ap.add_argument("--sample-s", type=float, default=1.0, help="RSS sampling period")
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="controller and actuator rate")
    ap.add_argument("--setpoint-rate-hz", type=float, default=100.0)
    ap.add_argument("--churn-s", type=float, default=3.0,
                    help="a peer joins and leaves abruptly every this many seconds (0 = none)")
    ap.add_argument("--json", metavar="FILE", help="write the report as JSON")
    ap.add_argument("--startup-timeout-s", type=float, default=60.0)
    ap.add_argument("--domain-id", type=int, default=None)
    ap.add_argument("--log-dir", default=None, help="node logs (default: a temp dir)")
    ap.add_argument("--no-baseline", dest="baseline", action="store_false",
                    help="do not run the bare-loop baseline beside the graph (the nodes' "
                         "fixed-rate loop with an empty cycle, same scheduling, no ROS)")
    ap.add_argument("--rt-priority", type=int, default=None, metavar="P",
                    help="rt_priority of the loop nodes (SCHED_FIFO P for their loop thread; "
                         "0 = normal scheduling); default: the nodes' own default")
    ap.add_argument("--ab", type=int, default=None, metavar="P",
                    help="scheduling A/B: alternate blocks at rt_priority 0 and P (ros2_control "
                         "asks SCHED_FIFO 50), --minutes per arm")
    ap.add_argument("--ab-blocks", type=int, default=2, help="blocks per arm with --ab")
    return ap


def _check_args(ap: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse (``ap.error``, exit 2) a non-finite or non-positive duration, period or rate."""
    for name in ("minutes", "sample_s", "rate_hz", "setpoint_rate_hz"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            ap.error(f"--{name.replace('_', '-')} must be > 0, got {v!r}")
    if not (math.isfinite(args.churn_s) and args.churn_s >= 0):
        ap.error(f"--churn-s must be >= 0, got {args.churn_s!r}")
    if not (math.isfinite(args.warmup_s) and args.warmup_s >= 0):
        ap.error(f"--warmup-s must be >= 0, got {args.warmup_s!r}")


class _SoakProbe:
    """The soak's own node, spun on a thread: counts the setpoints it sees and keeps the
    nodes' latest diagnostics values; while :attr:`measuring`, the longest loop period
    (us) of each loop-timing report, and every report with its receive time."""

    def __init__(self, domain_id: int) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Float64

        from phaser_ros.ros.qos import DIAGNOSTICS_QOS, SETPOINT_QOS
        from phaser_ros.ros.runtime import make_executor

        rclpy.init(args=None, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("soak_probe")
        self.seen = {"n": 0, "changes": 0, "last": None}
        self.loops = {"controller": {}, "actuator": {}}  # latest loop-timing / command values
        self.measuring = False
        self.max_period_us = {"controller": 0.0, "actuator": 0.0}
        # (receive time, node, "Period max in window (us)") of every loop-timing report measured
        self.period_reports: list[tuple[float, str, float]] = []
        self.node.create_subscription(Float64, "setpoint", self._on_setpoint, SETPOINT_QOS)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics,
                                      DIAGNOSTICS_QOS)
        self.executor = make_executor()
        self.executor.add_node(self.node)
        self._spinning = True
        self._thread = threading.Thread(target=self._spin, name="soak-probe", daemon=True)
        self._thread.start()

    def _on_setpoint(self, msg) -> None:
        seen = self.seen
        seen["n"] += 1
        if seen["last"] is not None and msg.data != seen["last"]:
            seen["changes"] += 1
        seen["last"] = msg.data

    def _on_diagnostics(self, arr) -> None:
        for st in arr.status:
            name, _, check = st.name.partition(": ")
            if name not in self.loops:
                continue
            values = {kv.key: kv.value for kv in st.values}
            self.loops[name][check] = values
            if check == "loop timing" and self.measuring:
                try:
                    v = float(values.get("Period max in window (us)", "nan"))
                except ValueError:
                    v = math.nan
                if math.isfinite(v):
                    self.max_period_us[name] = max(self.max_period_us[name], v)
                    self.period_reports.append((time.monotonic(), name, v))

    def _spin(self) -> None:
        import rclpy

        while self._spinning and rclpy.ok():
            self.executor.spin_once(timeout_sec=0.1)

    def close(self) -> None:
        import rclpy

        self._spinning = False
        self._thread.join(timeout=5.0)
        self.node.destroy_node()
        rclpy.try_shutdown()


def _node_params(args: argparse.Namespace) -> dict[str, dict]:
    """The four nodes' parameters for the soak's options."""
    rate = args.rate_hz
    params = {
        "actuator": {"rate_hz": rate},
        "controller": {"rate_hz": rate},
        "monitor": {"sample_rate_hz": rate, "expected_rate_hz": rate},
        "setpoint": {"kind": "fig18_continuous", "repeat": True,
                     "rate_hz": args.setpoint_rate_hz},
    }
    if args.rt_priority is not None:
        for name in ("actuator", "controller"):
            params[name]["rt_priority"] = args.rt_priority
    return params


def _start_bare_loop(args: argparse.Namespace, env: dict):
    """The bare-loop baseline process (the nodes' FixedRateLoop, an empty cycle, no ROS)."""
    import subprocess

    bare_env = env if not args.rt_priority else dict(
        env, PHASER_ROS_RT_PRIORITY=str(args.rt_priority))  # the loop at FIFO P too
    return subprocess.Popen(
        [sys.executable, "-c", "from phaser_ros.apps.bench.soak import _bare_loop_main\n"
         "_bare_loop_main()", repr(args.startup_timeout_s + args.warmup_s
                                  + args.minutes * 60.0 + 20.0)],
        env=bare_env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, start_new_session=True)


def _stop_bare_loop(bare) -> dict:
    """SIGTERM the baseline and return its JSON result ({} if it gave none)."""
    import signal
    import subprocess

    bare.send_signal(signal.SIGTERM)
    try:
        out = bare.communicate(timeout=10.0)[0]
        return json.loads(out.strip().splitlines()[-1])
    except (subprocess.TimeoutExpired, ValueError, IndexError) as exc:
        bare.kill()
        bare.communicate()
        print(f"soak: the bare-loop baseline gave no result ({exc!r})", file=sys.stderr)
        return {}


def _wait_for_graph(args: argparse.Namespace, probe: _SoakProbe,
                    children: dict[str, NodeProcess]) -> None:
    """Until the probe has 10 setpoints; ``RuntimeError`` on a timeout or a node's exit."""
    deadline = time.monotonic() + args.startup_timeout_s
    while probe.seen["n"] < 10:
        if time.monotonic() > deadline:
            raise RuntimeError("no setpoint received from the graph within "
                               f"{args.startup_timeout_s:g} s")
        for name, c in children.items():
            if not c.alive():
                raise RuntimeError(f"{name} exited during start-up ({c.proc.returncode}):\n"
                                   f"{c.output()[-2000:]}")
        time.sleep(0.1)


def _sample(args: argparse.Namespace, children: dict[str, NodeProcess], out: dict) -> None:
    """The measured span: every ``--sample-s`` each live node's RSS and the host's steal
    time, for ``--minutes``; a node that exits is noted with its time."""
    samples, steal, died_early = out["samples"], out["steal"], out["died_early"]
    duration_s = args.minutes * 60.0
    t0 = time.monotonic()
    next_t = t0
    while True:
        now = time.monotonic()
        for name, c in children.items():
            if name in died_early:
                continue
            if not c.alive():
                died_early[name] = now - t0
                print(f"soak: {name} exited after {now - t0:.1f} s "
                      f"({c.proc.returncode})", file=sys.stderr, flush=True)
                continue
            samples[name].append((now - t0, rss_kib(c.pid)))
        steal.append((now, host_steal_seconds()))
        if now - t0 >= duration_s:
            break
        next_t += args.sample_s
        time.sleep(max(0.0, min(next_t, t0 + duration_s) - time.monotonic()))
    out["measured_s"] = time.monotonic() - t0
    out["t_measured"] = (t0, t0 + out["measured_s"])


def _run_soak(args: argparse.Namespace, env: dict, log_dir: Path, probe: _SoakProbe) -> dict:
    """Start the graph (and the baseline), warm up, measure with peers churning, stop every
    child and the probe (whatever happened); the raw figures, ``status`` 1 on a failure."""
    params = _node_params(args)
    children: dict[str, NodeProcess] = {}
    out = {"status": 0, "children": children, "samples": {n: [] for n in NODES},
           "steal": [],  # (time.monotonic(), host steal time so far, s)
           "died_early": {}, "t_measured": (math.nan, math.nan), "churn": None,
           "bare_result": {}}
    loops = probe.loops
    t_start = time.monotonic()
    churn = None
    bare = None
    try:
        print(f"soak: {' '.join(NODES)} on ROS_DOMAIN_ID {args.domain_id} (logs in {log_dir})",
              flush=True)
        for name in NODES:
            children[name] = _spawn_node(name, params[name], env, log_dir)
        if args.baseline:
            bare = _start_bare_loop(args, env)
        _wait_for_graph(args, probe, children)
        time.sleep(args.warmup_s)
        probe.measuring = True
        stalls0 = {n: _stalls(loops, n) for n in loops}
        overruns0 = {n: _overruns(loops, n) for n in loops}
        episodes0 = _episodes(loops)
        stale0 = _stale(loops)
        if args.churn_s > 0:
            churn = out["churn"] = PeerChurn(args.churn_s, env,
                                             value=lambda: probe.seen["last"] or 0.0)
            churn.start()
        _sample(args, children, out)
        if churn is not None:
            churn.stop()
        time.sleep(2.5)  # two more diagnostics reports: stalls that just ended are in them
        out["stalls"] = {n: _stalls(loops, n) - stalls0[n] for n in loops}
        out["skipped"] = {n: _overruns(loops, n) - overruns0[n] for n in loops}
        out["episodes"] = _episodes(loops) - episodes0
        out["stale"] = [a - b for a, b in zip(_stale(loops), stale0)]
    except RuntimeError as exc:
        print(f"soak: {exc}", file=sys.stderr)
        out["status"] = 1
        out["measured_s"] = time.monotonic() - t_start
    finally:
        if churn is not None:
            churn.stop()
        # stop in dependency order: inputs first, then the loop, the plant last
        codes = out["codes"] = {}
        for name in ("setpoint", "monitor", "controller", "actuator"):
            if name in children:
                codes[name] = children[name].stop()
        if bare is not None:
            out["bare_result"] = _stop_bare_loop(bare)
        probe.close()
    return out


def _soak_report(args: argparse.Namespace, command: str, probe: _SoakProbe, run: dict) -> dict:
    """The report (``--json``): per node RSS, loop and log figures; the graph's episodes,
    stalls and long periods; the baseline; the machine."""
    measured_s, children, samples = run["measured_s"], run["children"], run["samples"]
    died_early, codes, churn = run["died_early"], run["codes"], run["churn"]
    window_s = min(60.0, measured_s / 3.0)
    nodes = {}
    for name in NODES:
        s = samples[name]
        rss = [v for _, v in s if math.isfinite(v)]
        figures = {
            "pid": children[name].pid,
            "exit_code": codes.get(name),
            "died_after_s": died_early.get(name),
            "rss_samples": len(rss),
            "rss_first_mib": rss[0] / 1024.0 if rss else math.nan,
            "rss_last_mib": rss[-1] / 1024.0 if rss else math.nan,
            "rss_max_mib": max(rss) / 1024.0 if rss else math.nan,
            "rss_growth_mib": rss_growth(s, window_s) / 1024.0,
            "log": str(children[name].log_path),
        }
        figures.update(parse_log(name, children[name].output()))
        figures["scheduling"] = scheduling(children[name].output())
        nodes[name] = figures
    crashes = sum(1 for name in NODES
                  if name in died_early or nodes[name]["exit_code"] != 0)
    max_period_us, stale = probe.max_period_us, run["stale"]
    return {
        "command": command,
        "duration_s": measured_s,
        "warmup_s": args.warmup_s,
        "rss_window_s": window_s,
        "rate_hz": args.rate_hz,
        "crashes": crashes,
        "setpoints_received": probe.seen["n"],
        "setpoints_changed": probe.seen["changes"],
        "churn_s": args.churn_s,
        "peers": churn.peers if churn is not None else 0,
        "peer_failures": churn.failures if churn is not None else [],
        "max_period_ms": {n: max_period_us[n] / 1e3 for n in max_period_us},
        "bare_loop": (bare_loop_summary(run["bare_result"], *run["t_measured"])
                      if run["bare_result"] else None),
        "long_periods": long_periods(probe.period_reports,
                                     churn.started if churn is not None else [], run["steal"]),
        "loop_stalls": run["stalls"],
        "skipped_cycles": run["skipped"],
        "rt_priority": args.rt_priority,
        "safe_episodes": run["episodes"],
        "stale_episodes": stale[0],
        "stale_safe_episodes": stale[1],
        "nodes": nodes,
        "machine": machine_info(),
    }


def _print_report(args: argparse.Namespace, report: dict) -> None:
    """The report's summary lines and node table on stdout; the JSON file with ``--json``."""
    measured_s, rate, crashes = report["duration_s"], report["rate_hz"], report["crashes"]
    window_s, nodes = report["rss_window_s"], report["nodes"]
    skipped, stalls = report["skipped_cycles"], report["loop_stalls"]
    episodes = report["safe_episodes"]
    stale = (report["stale_episodes"], report["stale_safe_episodes"])
    print(f"soak: {measured_s:.1f} s measured after {args.warmup_s:g} s warm-up at "
          f"{rate:g} Hz; crashes {crashes}; setpoint changes seen {report['setpoints_changed']}")
    print(f"soak: peers joined and left abruptly: {report['peers']} (every {args.churn_s:g} s; "
          f"{len(report['peer_failures'])} did not do their job); after the warm-up: max loop "
          f"period controller {report['max_period_ms']['controller']:.2f} ms, actuator "
          f"{report['max_period_ms']['actuator']:.2f} ms; skipped cycles controller "
          f"{skipped['controller']}, actuator {skipped['actuator']}; loop stalls (> 50 ms) "
          f"controller "
          f"{stalls['controller']}, actuator {stalls['actuator']}; actuator safe-command "
          f"episodes {episodes}; controller stale-feedback episodes {stale[0]} (safe command "
          f"in {stale[1]})")
    lp = report["long_periods"]
    print(f"soak: 1 s windows with a period over {lp['threshold_ms']:g} ms: controller "
          f"{lp['windows']['controller']}, actuator {lp['windows']['actuator']} (of "
          f"{lp['reports']['controller']} / {lp['reports']['actuator']}); in the same window "
          f"as the other loop's: {lp['both']}; a peer started in the {lp['peer_lookback_s']:g} s "
          f"before: {lp['after_peer']}; host steal time in that second: {lp['with_steal']}")
    bl = report["bare_loop"]
    if bl is not None:
        print(f"soak: baseline, the same fixed-rate loop with an empty cycle and no ROS "
              f"(same scheduling, beside the graph): max period {bl['max_period_ms']:.2f} ms; "
              f"1 s windows over {LONG_PERIOD_MS:g} ms: {bl['windows_over_ms'][str(LONG_PERIOD_MS)]}"
              f", over 10 ms: {bl['windows_over_ms']['10.0']} (of {bl['windows']}); CPU "
              f"{bl.get('cpu_percent', math.nan):.1f} % of one core")
    print(f"{'node':<11}{'RSS first':>11}{'last':>9}{'growth':>9}{'cycles':>9}{'Hz':>8}"
          f"{'overruns':>10}{'rejected':>10}{'exit':>6}")

    def f(v, spec):
        return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) \
            else format(v, spec)

    for name, n in nodes.items():
        print(f"{name:<11}{f(n['rss_first_mib'], '.1f'):>11}{f(n['rss_last_mib'], '.1f'):>9}"
              f"{f(n['rss_growth_mib'], '+.2f'):>9}{f(n['cycles'], 'd'):>9}"
              f"{f(n['achieved_hz'], '.1f'):>8}{f(n['overruns'], 'd'):>10}"
              f"{f(n['rejected_inputs'], 'd'):>10}{f(n['exit_code'], 'd'):>6}")
    print(f"(RSS in MiB; growth = mean of the last {window_s:.0f} s minus mean of the first "
          f"{window_s:.0f} s; cycles/overruns over the whole run incl. warm-up)")
    for name in ("actuator", "controller"):
        print(f"{name} scheduling: {nodes[name]['scheduling']}")
    print(f"kernel preemption: {report['machine']['kernel_preemption']}")
    if args.json:
        Path(args.json).write_text(json.dumps(jsonable(report), indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
