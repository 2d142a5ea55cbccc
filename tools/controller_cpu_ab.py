#!/usr/bin/env python3
"""Controller CPU under interleaved variants of the graph or of its parameters (A/B).

Each run starts a private graph on a random free ``ROS_DOMAIN_ID`` (localhost
discovery): the actuator, a 100 Hz sine setpoint, optionally the monitor and
extra best-effort readers of ``controller_state``, then the controller with
the variant's parameters. After ``--warmup`` s it measures the controller
process's CPU (all threads, ``/proc/<pid>/stat``) over ``--seconds`` and
stops the graph. Variants are interleaved ``--repeats`` times, so a drift of
the machine falls on all of them alike; the spread between repeats of the
same variant is the noise to compare a difference with.

Examples (from the repository root, after ``make venv``)::

    .venv/bin/python tools/controller_cpu_ab.py --readers 0 1 3
    .venv/bin/python tools/controller_cpu_ab.py --variant "" --variant loop_cpu:=1
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from tempfile import mkdtemp

from phaser_ros.apps.bench.loop import cpu_seconds
from phaser_ros.ros.processes import child_env, node_command, pick_domain_id, ros_args, spawn

#: an extra reader of controller_state, as the monitor reads it (best effort)
READER = """
from phaser_ros.ros.runtime import configure_middleware
configure_middleware()
import rclpy
rclpy.init()
from msg_defs.msg import ControllerState
from phaser_ros.ros.qos import STATE_READER_QOS
node = rclpy.create_node("cpu_ab_reader")
node.create_subscription(ControllerState, "controller_state", lambda m: None, STATE_READER_QOS)
rclpy.spin(node)
"""


def parse_variant(text: str) -> dict:
    """``"a:=1 b:=2.5 c:=x"`` -> ``{"a": 1, "b": 2.5, "c": "x"}`` (the ROS parameter types:
    an integer parameter refuses ``1.0``)."""
    out = {}
    for item in text.split():
        key, sep, value = item.partition(":=")
        if not sep or not key:
            raise ValueError(f"variant item {item!r} is not NAME:=VALUE")
        for kind in (int, float, str):
            try:
                out[key] = kind(value)
                break
            except ValueError:
                continue
    return out


def run_once(readers: int, monitor: bool, params: dict, warmup_s: float, seconds: float,
             log_dir: Path) -> float:
    """Controller CPU (% of one core) for one graph; the graph is stopped on return."""
    env = child_env(pick_domain_id())
    procs = [spawn("actuator", node_command("actuator", ros_args({"rate_hz": 1000.0})), env,
                   log_dir / "actuator.log"),
             spawn("setpoint", node_command("setpoint", ros_args(
                 {"kind": "sine", "amplitude": 1.0, "frequency_hz": 1.0, "rate_hz": 100.0})),
                 env, log_dir / "setpoint.log")]
    if monitor:
        procs.append(spawn("monitor", node_command("monitor", ros_args(
            {"sample_rate_hz": 1000.0, "expected_rate_hz": 1000.0})), env,
            log_dir / "monitor.log"))
    procs += [spawn(f"reader{i}", [sys.executable, "-c", READER], env,
                    log_dir / f"reader{i}.log") for i in range(readers)]
    ctl = spawn("controller", node_command("controller", ros_args(
        {"rate_hz": 1000.0, **params})), env, log_dir / "controller.log")
    procs.append(ctl)
    try:
        time.sleep(warmup_s)
        if ctl.proc.poll() is not None:
            raise RuntimeError(f"the controller exited ({ctl.proc.returncode}); see "
                               f"{log_dir / 'controller.log'}")
        t0, c0 = time.monotonic(), cpu_seconds(ctl.proc.pid)
        time.sleep(seconds)
        t1, c1 = time.monotonic(), cpu_seconds(ctl.proc.pid)
        return 100.0 * (c1 - c0) / (t1 - t0)
    finally:
        for p in reversed(procs):
            p.stop()  # SIGINT to its process group, SIGKILL if it does not exit


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readers", type=int, nargs="+", default=[0],
                    help="extra controller_state readers, one variant per count")
    ap.add_argument("--variant", action="append", default=None,
                    help="controller parameters of one variant, 'NAME:=VALUE ...' "
                         "('' = the defaults); repeatable")
    ap.add_argument("--no-monitor", action="store_true", help="no monitor node")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=float, default=8.0, help="s before measuring")
    ap.add_argument("--seconds", type=float, default=15.0, help="measured window (s)")
    args = ap.parse_args(argv)
    variants = [(n, v) for n in args.readers for v in (args.variant or [""])]
    parsed = {v: parse_variant(v) for _, v in variants}
    log_dir = Path(mkdtemp(prefix="cpu_ab_"))
    results: dict = {key: [] for key in variants}
    for rep in range(args.repeats):
        for key in variants:
            n, v = key
            cpu = run_once(n, not args.no_monitor, parsed[v], args.warmup, args.seconds,
                           log_dir)
            results[key].append(cpu)
            print(f"repeat {rep + 1}: readers +{n} {v or '(defaults)'}: controller "
                  f"{cpu:.1f} %", flush=True)
    print(f"\ncontroller CPU (% of one core), {args.repeats} interleaved repeats of "
          f"{args.seconds:g} s, monitor {'off' if args.no_monitor else 'on'}:")
    for (n, v), cpus in results.items():
        sd = statistics.stdev(cpus) if len(cpus) > 1 else float("nan")
        print(f"  readers +{n} {v or '(defaults)':30s} mean {statistics.mean(cpus):5.1f}  "
              f"sd {sd:4.1f}  runs " + " ".join(f"{c:.1f}" for c in cpus))
    return 0


if __name__ == "__main__":
    sys.exit(main())
