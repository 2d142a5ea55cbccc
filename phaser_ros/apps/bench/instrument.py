"""The instrument path against the simulated one: ``phaser-ros bench instrument``.

``phaser-ros bench instrument [--seconds 20] [--repeats 1] [--json FILE]``
closes the loop over ROS 2 on the same graph twice per repeat, one phase
after the other (never both at once), on a private ROS domain:

``sim``
    ``actuator driver:=sim`` (the simulated transducer, stepped in the node);
``visa``
    ``phaser-ros emulator`` (the same transducer behind the emulated
    instrument, its own process on loopback TCP) and ``actuator
    driver:=visa visa.resource:=TCPIP::127.0.0.1::<port>::SOCKET``.

Each phase starts its own actuator, controller (``--params-file``, default
``config/piezo.yaml``, in ``--mode``, default the design's recommended mode
with the identification JSON beside the file as its model), monitor and
setpoint (the demo's sine, A = 3, 1 Hz, stamped), waits until the
controller runs on fresh feedback, warms up ``--warmup-s`` and records
``--seconds``. Repeats alternate the order (sim, visa, visa, sim, ...).

Figures per phase (controller side, from ``controller_state``, as ``bench
loop`` computes them): ``achieved_hz``, ``overruns`` (skipped controller
cycles), ``latency_p50_us`` / ``latency_p99_us`` (displacement stamp ->
command stamp); actuator side, from its ``/diagnostics``: loop rate and
skipped cycles, and for ``visa`` the driver's exchanges, late replies,
ticks without a new sample, exchange time p50/p99; the monitor's M
(``hysteresis_metrics``) per loop closed in the window: mean and spread.
The ratio M(visa)/M(sim) over the medians of the repeats is printed beside
the target (1.5). Machines are shared and noisy: compare the phases of one
run, not runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from phaser_ros.ros.processes import (
    NodeProcess,
    child_env,
    node_command,
    pick_domain_id,
    ros_args,
    spawn,
)

from .loop import Probe, SpinThread, _wait, analyse

__all__ = ["main", "M_RATIO_TARGET"]

#: the target: M through the emulator within this factor of the sim driver's
M_RATIO_TARGET = 1.5

REPO = Path(__file__).resolve().parents[3]


def _emulator_resource(emu: NodeProcess, timeout_s: float) -> str:
    """The TCP resource the emulator printed on its first line."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        for line in emu.output().splitlines():
            if line.startswith("emulator: instrument "):
                return line.split()[2]
        if not emu.alive():
            break
        time.sleep(0.05)
    raise RuntimeError(f"the emulator did not start: {emu.output()[-2000:]}")


def _emulator_stats(emu: NodeProcess) -> dict:
    for line in reversed(emu.output().splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                break
    return {}


class _Extra:
    """hysteresis_metrics and the actuator's /diagnostics, recorded beside the Probe."""

    def __init__(self, node) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        from msg_defs.msg import HysteresisMetrics
        from phaser_ros.ros.qos import METRICS_QOS

        self.recording = False
        self.metrics: list[float] = []
        self.diag: dict[str, tuple[int, str, dict]] = {}
        self.instrument_errors: list[str] = []
        node.create_subscription(HysteresisMetrics, "hysteresis_metrics", self._on_metrics,
                                 METRICS_QOS)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)

    def _on_metrics(self, m) -> None:
        if self.recording:
            self.metrics.append(m.average_measure)

    def _on_diag(self, arr) -> None:
        for s in arr.status:
            if s.name.startswith("actuator: "):
                level = s.level if isinstance(s.level, int) else int.from_bytes(s.level, "little")
                values = {kv.key: kv.value for kv in s.values}
                if self.recording:
                    self.diag[s.name] = (level, s.message, values)
                    if s.name == "actuator: instrument" and level >= 2:
                        self.instrument_errors.append(s.message)

    def clear(self) -> None:
        self.metrics, self.diag, self.instrument_errors = [], {}, []


def _phase(driver: str, args, env: dict, log_dir: Path, probe: Probe, extra: _Extra) -> dict:
    params_file = str(Path(args.params_file).resolve())
    procs: list[NodeProcess] = []
    act_params = {"driver": driver}
    emu = None
    try:
        if driver == "visa":
            emu = spawn("emulator", [sys.executable, "-m", "phaser_ros.emulator.cli",
                                     "--port", "0", "--control-port", "-1", "--no-pty",
                                     "--preset", "piezo", "--rate-hz", str(args.rate_hz),
                                     "--delay-ms", str(args.delay_ms),
                                     "--jitter-ms", str(args.jitter_ms), "--stats"],
                        env, log_dir / f"emulator-{driver}.log")
            procs.append(emu)
            act_params["visa.resource"] = _emulator_resource(emu, args.startup_timeout_s)
        ctl_params = {"mode": args.mode}
        if args.model_file:
            ctl_params["model_file"] = str(Path(args.model_file).resolve())
        specs = [
            ("actuator", ros_args(act_params, "--params-file", params_file)),
            ("controller", ros_args(ctl_params, "--params-file", params_file)),
            ("monitor", []),
            ("setpoint", ros_args({"kind": "sine", "amplitude": 3.0, "frequency_hz": 1.0,
                                   "stamped": True})),
        ]
        for name, ra in specs:
            procs.append(spawn(name, node_command(name, ra), env,
                               log_dir / f"{name}-{driver}-{time.monotonic_ns()}.log"))
        n0 = probe.n_fed
        _wait(lambda: probe.n_fed > n0 + 10, args.startup_timeout_s, procs,
              f"controller_state on fresh feedback ({driver})")
        time.sleep(args.warmup_s)
        probe.clear()
        extra.clear()
        probe.recording = extra.recording = True
        time.sleep(args.seconds)
        probe.recording = extra.recording = False
        time.sleep(min(1.5, args.seconds))  # the last /diagnostics of the window
        for p in procs:
            if not p.alive():
                raise RuntimeError(f"{p.name} exited ({p.proc.returncode}) during the "
                                   f"measurement:\n{p.output()[-2000:]}")
        fig = analyse(probe.states, probe.disps, args.rate_hz)
        ms = extra.metrics
        fig["loops"] = len(ms)
        fig["M_mean"] = statistics.fmean(ms) if ms else math.nan
        fig["M_median"] = statistics.median(ms) if ms else math.nan
        fig["M_std"] = statistics.stdev(ms) if len(ms) > 1 else math.nan
        fig["actuator"] = {k: {"level": v[0], "message": v[1], **v[2]}
                           for k, v in extra.diag.items()}
        fig["instrument_errors"] = extra.instrument_errors[:5]
    finally:
        for p in procs[::-1]:
            if p is not emu:
                p.interrupt()
        for p in procs[::-1]:
            if p is not emu:
                p.stop()
        if emu is not None:
            emu.interrupt()
            emu.stop()
    if emu is not None:
        fig["emulator"] = {k: v for k, v in _emulator_stats(emu).items() if k != "faults"}
    return fig


def _num(d: dict, key: str, fmt: str = ".1f") -> str:
    v = d.get(key)
    try:
        return format(float(v), fmt)
    except (TypeError, ValueError):
        return "-"


def _line(driver: str, fig: dict) -> str:
    act = fig.get("actuator", {})
    timing = act.get("actuator: loop timing", {})
    inst = act.get("actuator: instrument", {})
    text = (f"{driver:>4}: controller {_num(fig, 'achieved_hz')} Hz, {fig.get('overruns', '-')} "
            f"skipped; latency p50 {_num(fig, 'latency_p50_us')} us, p99 "
            f"{_num(fig, 'latency_p99_us')} us; actuator loop "
            f"'{timing.get('message', '-')}'; M {_num(fig, 'M_mean', '.5f')} "
            f"(median {_num(fig, 'M_median', '.5f')}, sd {_num(fig, 'M_std', '.5f')}, "
            f"{fig.get('loops', 0)} loops)")
    if inst:
        text += (f"\n      instrument: exchanges {inst.get('Exchanges', '-')}, exchange p50 "
                 f"{inst.get('Exchange p50 (us)', '-')} us, p99 "
                 f"{inst.get('Exchange p99 (us)', '-')} us, replies later than the wait "
                 f"{inst.get('Replies later than the wait', '-')}, ticks without a new sample "
                 f"{inst.get('Ticks without a new sample', '-')}, reply timeouts "
                 f"{inst.get('Reply timeouts', '-')}, fault episodes "
                 f"{inst.get('Fault episodes', '-')}; '{inst.get('message', '')}'")
    return text


def main(argv: list[str] | None = None, prog: str = "phaser-ros bench instrument") -> int:
    """Run the benchmark; print the figures; return 0 (1 if a phase failed)."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement window per phase")
    ap.add_argument("--warmup-s", type=float, default=4.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--rate-hz", type=float, default=1000.0,
                    help="the emulator's plant rate (the actuator's rate comes from the file)")
    ap.add_argument("--params-file", default=str(REPO / "config" / "piezo.yaml"))
    ap.add_argument("--mode", default=None,
                    help="controller mode (default: the recommended_mode of the identification "
                         "JSON beside the parameter file, else the file's)")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="emulator reply delay")
    ap.add_argument("--jitter-ms", type=float, default=0.0, help="emulator reply jitter")
    ap.add_argument("--startup-timeout-s", type=float, default=90.0)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--log-dir", default=None)
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.seconds <= 0:
        print(f"{prog}: --repeats >= 1 and --seconds > 0 needed", file=sys.stderr)
        return 2
    side = Path(args.params_file).with_suffix(".identification.json")
    args.model_file = None
    if args.mode is None:
        try:
            data = json.loads(side.read_text())
            args.mode = (data.get("design_notes") or {}).get("recommended_mode") or \
                data.get("recommended_mode")
        except (OSError, ValueError):
            args.mode = None
        if not args.mode:
            import yaml

            doc = yaml.safe_load(Path(args.params_file).read_text())
            args.mode = doc["controller"]["ros__parameters"]["mode"]
    if args.mode.startswith("inverse_preisach") and side.exists():
        args.model_file = str(side)
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="phaser-bench-instrument-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    domain = pick_domain_id()
    env = child_env(domain)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})

    import rclpy

    from phaser_ros.ros.runtime import configure_middleware, make_executor

    configure_middleware()
    rclpy.init(args=[sys.argv[0]])
    node = rclpy.create_node("bench_instrument")
    probe = Probe(node)
    extra = _Extra(node)
    executor = make_executor()
    executor.add_node(node)
    spinner = SpinThread(executor)
    print(f"{prog}: mode {args.mode}, {args.params_file}, ROS_DOMAIN_ID {domain}, "
          f"logs in {log_dir}", flush=True)
    results: dict[str, list[dict]] = {"sim": [], "visa": []}
    status = 0
    try:
        for rep in range(args.repeats):
            order = ("sim", "visa") if rep % 2 == 0 else ("visa", "sim")
            for driver in order:
                try:
                    fig = _phase(driver, args, env, log_dir, probe, extra)
                except RuntimeError as exc:
                    print(f"{prog}: phase {driver} failed: {exc}", file=sys.stderr)
                    status = 1
                    continue
                results[driver].append(fig)
                print(_line(driver, fig), flush=True)
    finally:
        spinner.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    med = {d: statistics.median([f["M_mean"] for f in figs]) if figs else math.nan
           for d, figs in results.items()}
    ratio = med["visa"] / med["sim"] if med["sim"] > 0 else math.nan
    lat = {d: statistics.median([f.get("latency_p50_us", math.nan) for f in figs])
           if figs else math.nan for d, figs in results.items()}
    print(f"M visa/sim {ratio:.3f} (median of {args.repeats} repeat(s): visa {med['visa']:.5f}, "
          f"sim {med['sim']:.5f}; target <= {M_RATIO_TARGET}: "
          f"{'met' if ratio <= M_RATIO_TARGET else 'NOT met'}); latency p50 visa "
          f"{lat['visa']:.1f} us vs sim {lat['sim']:.1f} us", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"mode": args.mode, "results": results,
                                               "M_ratio": ratio}, indent=1, default=str))
    return status
