"""CLI use beside the loops: the longest loop period per discovery range and transport setting.

``phaser-ros bench stall [--seconds 40] [--calls 24] [--json FILE]`` runs, for
each combination of ``ROS_AUTOMATIC_DISCOVERY_RANGE`` and
``FASTDDS_BUILTIN_TRANSPORTS`` below, the actuator, the controller and a
setpoint generator (sine, 1 kHz loops) and, beside them for ``--seconds``,
``--calls`` command-line-like peers one after the other: in turn a
``ros2 param get /controller loop_gain`` and a ``ros2 topic echo --once
/controller_state`` done with rclpy as the CLI does them (a new process
creates a node, gets the parameter or takes one message, destroys the node,
shuts rclpy down and exits). The peers use the combination's environment
as it is (they are not phaser_ros nodes: Fast DDS's default transports,
shared memory included).

Combinations: nothing set (SUBNET, the ROS 2 default), LOCALHOST, SUBNET,
the last two also with ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``, and a reference
run with shared memory on (``LOCALHOST`` and ``PHASER_ROS_FASTDDS_PROFILE=off``:
the middleware's defaults, where the ~333 ms port health-check stall of
eProsima/Fast-DDS issue 6535 is expected) -- the reference shows the bench
can see the stall it is looking for. Each combination runs in a network
namespace of its own with only a loopback interface (``unshare --net``; an
unprivileged user gets a user namespace too, and then no SCHED_FIFO or nice
-20 in any combination), so a SUBNET or unset range's multicast discovery
never leaves it, and on a private ``ROS_DOMAIN_ID``.

Figures per combination (after the graph is up, over the CLI phase): the
longest loop period of the actuator and the controller (their
``/diagnostics`` "Period max in window (us)", ~1 s windows), windows over
20 ms, loop stalls over 250 ms (a defect, not noise: the health-check wait
is 333 ms), the nodes' Fast DDS shared-memory segments (mapped in
``/proc/<pid>/maps``) and their ``<node>: runtime`` diagnostics level, and
the calls that did their job. Timing depends on the machine's load: compare
the rows of one run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from phaser_ros.jsonable import jsonable
from phaser_ros.ros.processes import child_env, node_command, pick_domain_id, ros_args, spawn

__all__ = ["main", "COMBINATIONS", "CLI_CODE"]

RANGE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
BUILTIN = "FASTDDS_BUILTIN_TRANSPORTS"
#: (name, environment changes; None removes a variable), in the order printed
COMBINATIONS: tuple[tuple[str, dict], ...] = (
    ("nothing set (SUBNET)", {RANGE: None, BUILTIN: None}),
    ("LOCALHOST", {RANGE: "LOCALHOST", BUILTIN: None}),
    ("LOCALHOST + UDPv4", {RANGE: "LOCALHOST", BUILTIN: "UDPv4"}),
    ("SUBNET", {RANGE: "SUBNET", BUILTIN: None}),
    ("SUBNET + UDPv4", {RANGE: "SUBNET", BUILTIN: "UDPv4"}),
    ("reference: shared memory on", {RANGE: "LOCALHOST", BUILTIN: None,
                                     "PHASER_ROS_FASTDDS_PROFILE": "off"}),
)
#: a loop period longer than this is the defect looked for (ms)
STALL_MS = 250.0
#: the target: no loop period longer than this beside CLI use (ms)
TARGET_MS = 20.0

#: the CLI-like peers (``python -c CODE kind``): what ``ros2 param get`` / ``ros2 topic echo
#: --once`` do with rclpy, ending as they do (node destroyed, rclpy shut down, exit 0)
CLI_CODE = r"""
import sys, rclpy
kind = sys.argv[1]
rclpy.init()
node = rclpy.create_node("cli_" + kind)
try:
    if kind == "param":
        from rcl_interfaces.srv import GetParameters
        c = node.create_client(GetParameters, "/controller/get_parameters")
        assert c.wait_for_service(20.0), "no parameter service"
        f = c.call_async(GetParameters.Request(names=["loop_gain"]))
        rclpy.spin_until_future_complete(node, f, timeout_sec=20.0)
        print("loop_gain", f.result().values[0].double_value, flush=True)
    else:
        from msg_defs.msg import ControllerState
        from rclpy.qos import qos_profile_sensor_data
        got = []
        node.create_subscription(ControllerState, "/controller_state", got.append,
                                 qos_profile_sensor_data)
        import time
        t0 = time.monotonic()
        while not got and time.monotonic() - t0 < 20.0:
            rclpy.spin_once(node, timeout_sec=0.05)
        print("cycle", got[0].cycle if got else None, flush=True)
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


def _cli_ok(kind: str, code: int, out: str) -> bool:
    if code != 0:
        return False
    return ("loop_gain" in out) if kind == "param" else ("cycle" in out and "None" not in out)


def _arm_main() -> None:
    """One combination, run inside its network namespace (``python -c``; argv: seconds, calls,
    log dir, startup timeout): the graph, the probe, the CLI peers; one JSON line."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from phaser_ros.ros.qos import DIAGNOSTICS_QOS
    from phaser_ros.ros.runtime import make_executor, shared_memory_segments

    seconds, calls, log_dir, startup_s = (float(sys.argv[1]), int(sys.argv[2]),
                                          Path(sys.argv[3]), float(sys.argv[4]))
    env = dict(os.environ)
    params = {"actuator": {}, "controller": {"mode": "fixed"},
              "setpoint": {"kind": "sine", "amplitude": 1.0, "frequency_hz": 2.0}}
    nodes = {n: spawn(n, node_command(n, ros_args(p)), env, log_dir / f"{n}.log")
             for n, p in params.items()}
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    probe = rclpy.create_node("stall_probe", context=ctx)
    latest: dict[str, tuple[int, dict]] = {}
    measuring = [False]
    periods: dict[str, list[float]] = {"actuator": [], "controller": []}

    def on_diag(arr) -> None:
        for st in arr.status:
            values = {kv.key: kv.value for kv in st.values}
            latest[st.name] = (st.level[0] if isinstance(st.level, bytes) else st.level, values)
            node, _, check = st.name.partition(": ")
            if measuring[0] and check == "loop timing" and node in periods:
                try:
                    v = float(values.get("Period max in window (us)", "nan"))
                except ValueError:
                    v = math.nan
                if math.isfinite(v):
                    periods[node].append(v / 1e3)

    probe.create_subscription(DiagnosticArray, "/diagnostics", on_diag, DIAGNOSTICS_QOS)
    executor = make_executor(context=ctx)
    executor.add_node(probe)
    spinning = [True]

    def spin_probe() -> None:
        while spinning[0] and ctx.ok():
            executor.spin_once(timeout_sec=0.1)

    spin = threading.Thread(target=spin_probe, name="stall-probe", daemon=True)
    spin.start()

    def stalls() -> dict[str, int]:
        return {n: int(float(latest.get(f"{n}: loop timing", (0, {}))[1].get("Stalls total", 0)))
                for n in params}

    result: dict = {"error": None}
    try:
        deadline = time.monotonic() + startup_s
        while not (all(f"{n}: loop timing" in latest for n in params)
                   and latest.get("controller: feedback", (9, {}))[0] == 0):
            if time.monotonic() > deadline:
                raise RuntimeError("the graph did not come up (controller feedback OK) in "
                                   f"{startup_s:g} s")
            for n, p in nodes.items():
                if not p.alive():
                    raise RuntimeError(f"{n} exited ({p.proc.returncode}): {p.output()[-1500:]}")
            time.sleep(0.2)
        time.sleep(2.0)  # a settled window first
        stalls0 = stalls()
        measuring[0] = True
        done = []
        t0 = time.monotonic()
        for i in range(calls):
            kind = ("param", "echo")[i % 2]
            proc = subprocess.run([sys.executable, "-c", CLI_CODE, kind], env=env,
                                  stdin=subprocess.DEVNULL, capture_output=True, text=True,
                                  timeout=60)
            done.append(_cli_ok(kind, proc.returncode, proc.stdout + proc.stderr))
            next_t = t0 + (i + 1) * seconds / calls
            time.sleep(max(0.0, next_t - time.monotonic()))
        n_reports = sum(len(v) for v in periods.values())
        deadline = time.monotonic() + 10.0  # two more reports: a stall that just ended is in them
        while sum(len(v) for v in periods.values()) < n_reports + 4 and time.monotonic() < deadline:
            time.sleep(0.1)
        measuring[0] = False
        result.update({
            "cli_calls": len(done), "cli_ok": sum(done),
            "cli_seconds": time.monotonic() - t0,
            "max_period_ms": {n: max(v) if v else math.nan for n, v in periods.items()},
            "windows": {n: len(v) for n, v in periods.items()},
            "windows_over_target": {n: sum(1 for x in v if x > TARGET_MS)
                                    for n, v in periods.items()},
            "periods_over_stall": {n: sum(1 for x in v if x > STALL_MS)
                                   for n, v in periods.items()},
            "loop_stalls": {n: stalls()[n] - stalls0[n] for n in params},
            "shm_segments": {n: len(shared_memory_segments(p.pid)) for n, p in nodes.items()},
            "runtime_level": {n: latest.get(f"{n}: runtime", (None, {}))[0] for n in params},
            "transports_line": next((line.split("]: ", 1)[-1] for line in
                                     nodes["actuator"].output().splitlines()
                                     if RANGE in line), None),
        })
    except (RuntimeError, subprocess.TimeoutExpired) as exc:
        result["error"] = str(exc)
    finally:
        for p in nodes.values():
            p.interrupt()
        result["exit_codes"] = {n: p.stop() for n, p in nodes.items()}
        spinning[0] = False
        spin.join(timeout=5.0)
        probe.destroy_node()
        rclpy.try_shutdown(context=ctx)
    print("RESULT " + json.dumps(jsonable(result)), flush=True)


class _Namespace:
    """A network namespace with only loopback, held by a sleeping process; ``prefix`` runs a
    command in it (root: ``unshare --net``; otherwise a user namespace too)."""

    def __init__(self) -> None:
        user = ["--user", "--map-root-user"] if os.geteuid() != 0 else []
        self.proc = subprocess.Popen(["unshare", *user, "--net", "--", "sleep", "86400"],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True, start_new_session=True)
        mine = os.readlink("/proc/self/ns/net")
        deadline = time.monotonic() + 10.0
        while True:
            if self.proc.poll() is not None:
                raise OSError(f"unshare failed: {self.proc.stderr.read().strip()}")
            try:
                if os.readlink(f"/proc/{self.proc.pid}/ns/net") != mine:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                self.close()
                raise OSError("unshare did not make a network namespace in 10 s")
            time.sleep(0.02)
        self.prefix = ["nsenter", "-t", str(self.proc.pid), *(["-U"] if user else []), "-n",
                       "--"]
        subprocess.run([*self.prefix, "ip", "link", "set", "lo", "up"], check=True,
                       capture_output=True, timeout=30)
        self.privileged = not user

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=10)


def run_combination(name: str, changes: dict, seconds: float, calls: int, log_dir: Path,
                    startup_s: float = 120.0) -> dict:
    """Run one combination in a fresh network namespace; its figures (see the module doc)."""
    ns = _Namespace()
    try:
        env = child_env(pick_domain_id(), changes)
        log_dir.mkdir(parents=True, exist_ok=True)
        code = "from phaser_ros.apps.bench.stall import _arm_main\n_arm_main()"
        proc = subprocess.run([*ns.prefix, sys.executable, "-c", code, repr(seconds), str(calls),
                               str(log_dir), repr(startup_s)], env=env,
                              stdin=subprocess.DEVNULL, capture_output=True, text=True,
                              timeout=startup_s + seconds + 240)
        lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
        if not lines:
            return {"name": name, "error": f"no result (exit {proc.returncode}): "
                                           f"{(proc.stdout + proc.stderr)[-1500:]}"}
        out = json.loads(lines[-1][len("RESULT "):])
        out.update(name=name, environment=changes, privileged=ns.privileged)
        return out
    finally:
        ns.close()


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run every combination (see the module docstring); 0 if each produced its figures."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--seconds", type=float, default=40.0, help="CLI use per combination")
    ap.add_argument("--calls", type=int, default=24, help="CLI-like calls per combination")
    ap.add_argument("--only", action="append", default=None, metavar="NAME",
                    help="run only the combinations whose name starts with NAME (repeatable)")
    ap.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    ap.add_argument("--log-dir", default=None, help="node logs (default: a temp dir)")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.seconds) and args.seconds > 0) or args.calls < 1:
        ap.error("--seconds must be > 0 and --calls >= 1")
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="phaser-bench-stall-"))
    combos = [c for c in COMBINATIONS
              if not args.only or any(c[0].startswith(o) for o in args.only)]
    rows, status = [], 0
    for i, (name, changes) in enumerate(combos):
        print(f"stall: {name}: {args.calls} CLI calls in {args.seconds:g} s beside actuator, "
              f"controller, setpoint", flush=True)
        row = run_combination(name, changes, args.seconds, args.calls, log_dir / f"combo{i}")
        if row.get("error"):
            print(f"stall: {name}: {row['error']}", file=sys.stderr)
            status = 1
        rows.append(row)
    print(f"\nmax loop period beside CLI use (target <= {TARGET_MS:g} ms; a period over "
          f"{STALL_MS:g} ms is the shared-memory stall)")
    print(f"{'combination':<30}{'act max ms':>11}{'ctl max ms':>11}{'>20ms win':>10}"
          f"{'>250ms':>7}{'shm seg':>8}{'runtime':>8}{'CLI ok':>8}")
    for r in rows:
        if r.get("error"):
            print(f"{r['name']:<30} error: {r['error'][:60]}")
            continue
        m, w = r["max_period_ms"], r["windows_over_target"]
        lvl = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
        levels = sorted({lvl.get(v, "-") for v in r["runtime_level"].values()})
        print(f"{r['name']:<30}{m['actuator']:>11.2f}{m['controller']:>11.2f}"
              f"{w['actuator'] + w['controller']:>10d}"
              f"{sum(r['periods_over_stall'].values()):>7d}"
              f"{sum(r['shm_segments'].values()):>8d}{'/'.join(levels):>8}"
              f"{r['cli_ok']:>5d}/{r['cli_calls']:<2d}")
    if rows and not rows[0].get("privileged", True):
        print("(unprivileged: user namespaces, the loops at normal scheduling in every row)")
    if args.json:
        Path(args.json).write_text(json.dumps(jsonable(
            {"command": " ".join(["phaser-ros bench stall", *(argv or sys.argv[1:])]),
             "rows": rows}), indent=2) + "\n")
        print(f"wrote {args.json}")
    return status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
