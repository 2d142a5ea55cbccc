"""Channel scaling benchmark: N channels in one node pair against N single-channel pairs.

``phaser-ros bench loop --channels 1 3 16 [--seconds 20] [--rate-hz 1000]``
measures, for each N, in one run on a private ROS domain, one after the
other (never two graphs at once):

``multi``
    one ``multi_actuator`` and one ``multi_controller`` process with N
    simulated piezo channels (``c0`` ... ``c<N-1>``, the shipped design on
    each), one ``ChannelValues`` per direction per cycle;
``separate`` (N <= ``--separate-max``, default 3)
    today's way: N ``actuator`` / ``controller`` process pairs, pair k in
    namespace ``/c<k>`` (nodes ``actuator_c<k>``, ``controller_c<k>``).

Both run with the nodes' shipped scheduling (``rt_priority`` 50 where
granted, else nice -20: the nodes log which) unless ``--rt-priority`` is
given; this process publishes a 1 Hz sine setpoint of amplitude 1 at
``--setpoint-rate-hz`` to every channel (``setpoint_stamped`` for the multi
node, ``/c<k>/setpoint`` for the pairs).

Figures (per layout and N; the window starts ``--warmup-s`` after every
controller reports a finite displacement->command latency and lasts
``--seconds``), all from the controllers' own ``/diagnostics`` ``loop
timing`` reports (one per second per node) and ``/proc``:

rate_hz
    mean of the reports' "Actual frequency (Hz)" in the window (the
    separate pairs: the mean over the pairs).
skipped, skipped_percent
    the increase of "Overruns (skipped cycles)" over the window (summed over
    the pairs) and its share of the cycles due in the window.
period_p99_us, latency_p50_us
    "Period p99 (us)" and "Latency displacement->command p50 (us)" of the
    last report in the window: over the loop's last 10 000 cycles (10 s at
    1 kHz); the pairs: the worst pair's.
cpu_controller_percent, cpu_actuator_percent
    ``/proc/<pid>/stat`` utime + stime of the controller and the actuator
    process(es) over the window, in percent of one core (the pairs: summed).
"""

from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path

from phaser_ros.ros.processes import NodeProcess, node_command, ros_args, spawn

__all__ = ["run_channels", "channel_table", "make_diag", "LAYOUT_KEYS"]

#: keys of one measured layout
LAYOUT_KEYS = ("channels", "layout", "processes", "rate_hz", "skipped", "skipped_percent",
               "period_p99_us", "latency_p50_us", "cpu_controller_percent",
               "cpu_actuator_percent", "cpu_both_percent")


def _yaml(names: list[str], rate_hz: float, noise_std: float) -> str:
    quoted = ", ".join(f'"{n}"' for n in names)
    lines = ["/**/multi_actuator:", "  ros__parameters:", f"    channels: [{quoted}]",
             f"    rate_hz: {float(rate_hz)!r}"]
    for i, n in enumerate(names):
        lines += [f'    "{n}":', f"      noise_std: {float(noise_std)!r}", f"      seed: {i + 1}"]
    lines += ["/**/multi_controller:", "  ros__parameters:", f"    channels: [{quoted}]",
              f"    rate_hz: {float(rate_hz)!r}"]
    return "\n".join(lines) + "\n"


class _Diag:
    """``/diagnostics`` ``loop timing`` reports of the controllers: (receive time, values)."""

    def __init__(self, node) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        from phaser_ros.ros.qos import DIAGNOSTICS_QOS

        self.reports: dict[str, list[tuple[float, dict]]] = {}
        self.sub = node.create_subscription(DiagnosticArray, "/diagnostics", self._on,
                                            DIAGNOSTICS_QOS)

    def _on(self, arr) -> None:
        t = time.monotonic()
        for s in arr.status:
            if s.name.endswith(": loop timing"):
                self.reports.setdefault(s.name[:-len(": loop timing")], []).append(
                    (t, {kv.key: kv.value for kv in s.values}))

    def latest(self, name: str) -> dict | None:
        r = self.reports.get(name)
        return r[-1][1] if r else None


def make_diag(node) -> None:
    """Subscribe ``node`` to ``/diagnostics`` for :func:`run_channels` (before spinning it)."""
    node.bench_diag = _Diag(node)


def _float(values: dict | None, key: str) -> float:
    try:
        return float(values[key])
    except (TypeError, KeyError, ValueError):
        return math.nan


def _wait(pred, timeout_s: float, children: list[NodeProcess], what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return
        dead = [c for c in children if not c.alive()]
        if dead:
            raise RuntimeError(f"{dead[0].name} exited while waiting for {what}:\n"
                               f"{dead[0].output()[-3000:]}")
        time.sleep(0.1)
    raise TimeoutError(f"no {what} within {timeout_s:g} s")


def _measure(diag: _Diag, ctl_names: list[str], ctls: list[NodeProcess],
             acts: list[NodeProcess], args, cpu_seconds) -> dict:
    """The window's figures (module docstring) for one layout."""
    lat_key = "Latency displacement->command p50 (us)"
    children = ctls + acts
    _wait(lambda: all(math.isfinite(_float(diag.latest(n), lat_key)) for n in ctl_names),
          args.startup_timeout_s, children, "a finite latency from every controller")
    time.sleep(args.warmup_s)
    t0 = time.monotonic()
    cpu0 = [cpu_seconds(p.pid) for p in children]
    first = {n: len(diag.reports[n]) for n in ctl_names}
    time.sleep(args.seconds)
    t1 = time.monotonic()
    cpu1 = [cpu_seconds(p.pid) for p in children]
    wall = t1 - t0
    for c in children:
        if not c.alive():
            raise RuntimeError(f"{c.name} exited during the measurement:\n{c.output()[-3000:]}")
    rates, skipped, due, p99, lat = [], 0, 0.0, [], []
    for n in ctl_names:
        window = diag.reports[n][first[n] - 1:]  # the report before the window, then its own
        if len(window) < 2:
            raise RuntimeError(f"{n}: fewer than two diagnostics reports in the window")
        (ta, va), (tb, vb) = window[0], window[-1]
        rates += [_float(v, "Actual frequency (Hz)") for _, v in window[1:]]
        k = int(_float(vb, "Overruns (skipped cycles)") - _float(va, "Overruns (skipped cycles)"))
        skipped += k
        due += (tb - ta) * args.rate_hz
        p99.append(_float(vb, "Period p99 (us)"))
        lat.append(_float(vb, lat_key))
    rates = [r for r in rates if math.isfinite(r)]
    n_ctl = len(ctls)
    cpu = [100.0 * (b - a) / wall for a, b in zip(cpu0, cpu1)]
    out = {"rate_hz": sum(rates) / len(rates) if rates else math.nan,
           "skipped": skipped, "skipped_percent": 100.0 * skipped / due if due else math.nan,
           "period_p99_us": max(p99), "latency_p50_us": max(lat),
           "cpu_controller_percent": sum(cpu[:n_ctl]),
           "cpu_actuator_percent": sum(cpu[n_ctl:]), "window_s": wall,
           "processes": len(children)}
    out["cpu_both_percent"] = out["cpu_controller_percent"] + out["cpu_actuator_percent"]
    return out


def _stop(children: list[NodeProcess]) -> None:
    for c in children:
        c.interrupt()
    for c in children:
        c.stop()


class _Setpoints:
    """A thread publishing ``tick()`` at ``rate_hz`` (publish is thread-safe; no executor)."""

    def __init__(self, tick, rate_hz: float) -> None:
        self._tick, self._period = tick, 1.0 / rate_hz
        self._running = True
        self._thread = threading.Thread(target=self._run, name="bench-setpoints", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t = time.monotonic()
        while self._running:
            self._tick()
            t += self._period
            time.sleep(max(0.0, t - time.monotonic()))

    def stop(self) -> None:
        self._running = False
        self._thread.join(2.0)


def run_channels(args, node, env: dict, log_dir: Path, cpu_seconds) -> list[dict]:
    """Measure every ``args.channels`` N (multi, and separate for N <= ``args.separate_max``).

    ``node``: this process's rclpy node, spun by the caller's executor thread
    (its ``/diagnostics`` subscription is created here, before the spinning
    starts: call :func:`make_diag` first); ``cpu_seconds(pid)``: CPU seconds
    of a process and its children.
    """
    from std_msgs.msg import Float64

    from msg_defs.msg import ChannelValues
    from phaser_ros.ros.channels import pack_channel_values
    from phaser_ros.ros.qos import SETPOINT_QOS, SETPOINT_STREAM_QOS

    diag = node.bench_diag
    loop_params = {} if args.rt_priority == 0 else {"rt_priority": args.rt_priority}
    results = []
    for n_ch in args.channels:
        names = [f"c{i}" for i in range(n_ch)]
        layouts = ["multi"] + (["separate"] if n_ch <= args.separate_max else [])
        for layout in layouts:
            children: list[NodeProcess] = []
            pubs: list = []
            timer = None
            try:
                if layout == "multi":
                    path = log_dir / f"channels_{n_ch}.yaml"
                    path.write_text(_yaml(names, args.rate_hz, args.noise_std))
                    extra = ["--params-file", str(path)]
                    acts = [spawn("multi_actuator", node_command(
                        "multi_actuator", ros_args(loop_params, *extra)), env,
                        log_dir / f"multi_actuator_{n_ch}.log")]
                    ctls = [spawn("multi_controller", node_command(
                        "multi_controller", ros_args(loop_params, *extra)), env,
                        log_dir / f"multi_controller_{n_ch}.log")]
                    ctl_names = ["multi_controller"]
                    pub = node.create_publisher(ChannelValues, "setpoint_stamped",
                                                SETPOINT_STREAM_QOS)
                    pubs.append(pub)

                    def tick(pub=pub, n=n_ch):
                        ns = time.time_ns()
                        r = math.sin(2.0 * math.pi * ns * 1e-9)
                        pub.publish(pack_channel_values(ns // 1_000_000_000,
                                                        ns % 1_000_000_000, [r] * n))
                else:
                    acts, ctls, ctl_names = [], [], []
                    for i, ch in enumerate(names):
                        common = ("-r", f"__ns:=/{ch}")
                        acts.append(spawn(f"actuator_{ch}", node_command("actuator", ros_args(
                            {"rate_hz": args.rate_hz, "noise_std": args.noise_std,
                             "seed": i + 1, **loop_params}, *common, "-r",
                            f"__node:=actuator_{ch}")), env,
                            log_dir / f"actuator_{ch}_{n_ch}.log"))
                        ctls.append(spawn(f"controller_{ch}", node_command("controller", ros_args(
                            {"rate_hz": args.rate_hz, **loop_params}, *common, "-r",
                            f"__node:=controller_{ch}")), env,
                            log_dir / f"controller_{ch}_{n_ch}.log"))
                        ctl_names.append(f"controller_{ch}")
                        pubs.append(node.create_publisher(Float64, f"/{ch}/setpoint",
                                                          SETPOINT_QOS))

                    def tick(pubs=tuple(pubs)):
                        r = math.sin(2.0 * math.pi * time.time_ns() * 1e-9)
                        for p in pubs:
                            p.publish(Float64(data=r))
                children = acts + ctls
                timer = _Setpoints(tick, args.setpoint_rate_hz)
                print(f"channels {n_ch}, {layout}: {len(children)} processes, measuring "
                      f"{args.seconds:g} s ...", flush=True)
                fig = _measure(diag, ctl_names, ctls, acts, args, cpu_seconds)
                fig.update(channels=n_ch, layout=layout)
                results.append(fig)
                print("  " + _row(fig), flush=True)
            finally:
                if timer is not None:
                    timer.stop()
                _stop(children)
                for p in pubs:
                    node.destroy_publisher(p)
                for name in list(diag.reports):
                    diag.reports.pop(name)
                time.sleep(1.0)
    return results


def _row(f: dict) -> str:
    return (f"| {f['channels']} | {f['layout']} | {f['processes']} | {f['rate_hz']:.1f} | "
            f"{f['skipped']} ({f['skipped_percent']:.3f} %) | {f['period_p99_us']:.1f} | "
            f"{f['latency_p50_us']:.0f} | {f['cpu_controller_percent']:.1f} | "
            f"{f['cpu_actuator_percent']:.1f} | {f['cpu_both_percent']:.1f} |")


def channel_table(results: list[dict]) -> str:
    """The Markdown table of :func:`run_channels`' results."""
    head = ("| N | layout | processes | rate (Hz) | skipped (count, %) | period p99 (us) | "
            "latency p50 (us) | CPU controller(s) (% of a core) | CPU actuator(s) (%) | "
            "CPU both (%) |\n|---|---|---|---|---|---|---|---|---|---|")
    return "\n".join([head] + [_row(f) for f in results])


def main_channels(args, env: dict, log_dir: Path, command: str, info: dict) -> int:
    """``phaser-ros bench loop --channels N ...``: run, print the table, write ``--json``."""
    import json

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from phaser_ros.jsonable import jsonable

    from .loop import SpinThread, cpu_seconds

    bad = [n for n in args.channels if n < 1]
    if bad:
        raise SystemExit(f"--channels: each N must be >= 1, got {bad}")
    rclpy.init(args=None, domain_id=args.domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("bench_channels_probe")
    make_diag(node)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = SpinThread(executor)
    print(f"channel scaling on ROS_DOMAIN_ID {args.domain_id} (logs in {log_dir})", flush=True)
    try:
        results = run_channels(args, node, env, log_dir, cpu_seconds)
    finally:
        spinner.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    text = channel_table(results)
    print()
    print(f"{command}\n{info.get('nproc', '?')} CPUs ({info.get('cpu_model', '?')}), "
          f"load average 1/5/15 min before: {info.get('loadavg_1_5_15', '?')}; after: "
          f"{list(os.getloadavg())}\n")
    print(text)
    if args.json:
        doc = {"results": results, "command": command, "machine": info,
               "settings": {"rate_hz": args.rate_hz, "seconds": args.seconds,
                            "warmup_s": args.warmup_s, "channels": args.channels,
                            "separate_max": args.separate_max,
                            "rt_priority": args.rt_priority or "the nodes' default",
                            "setpoint_rate_hz": args.setpoint_rate_hz,
                            "noise_std": args.noise_std}, "logs": str(log_dir)}
        Path(args.json).write_text(json.dumps(jsonable(doc), indent=2) + "\n")
        print(f"\nwrote {args.json}")
    return 0
