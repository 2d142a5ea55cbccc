"""The graph split over a network: two network namespaces joined by a veth pair.

Each namespace is a "machine" with its own loopback and one interface on a
private /24 (IPv6 off, so nothing but ROS talks on the link). All nodes run
with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` plus ``ROS_STATIC_PEERS`` =
the other side's address (discovery is unicast: the ROS 2 "Improved Dynamic
Discovery" table, different hosts, LOCALHOST with static peers) and
``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` (no shared memory, which would bypass
the link between processes of one host).

Properties checked (real nodes, real DDS):

* (a) actuator + controller on one side, monitor + setpoint (+ the probe)
  on the other: the monitor's ``hysteresis_metrics`` arrive, and their
  steady-state L, M and lag equal those of the same run with every node on
  one side (medians over the steady loops) within the run spread (the larger
  loop-to-loop range of the two runs); the traffic crossed the link
  (packet counters of the veth ends) and none of it was multicast;
* (b) the actuator alone on the other side, the loop over the link:
  ``phaser-ros bench loop --actuator-netns`` closes the loop and reports its
  figures (rate, latency p50/p99, skipped cycles; docs/nodes.md "Across machines"
  has them beside the one-host figures).

Skipped, saying why, where the process is not root or ``ip netns`` /
veth pairs are not available. The namespaces are removed at teardown.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO, NodeProcess, ros_env

LOOPS = 12  # loops collected per run: 2 start-up loops dropped, 10 compared
SKIP_LOOPS = 2
#: run-to-run spread (relative) of the steady-state medians between identical one-host runs
#: here: 12 runs of this graph (sine 2.0 at 4 Hz, mode fixed) gave M 0.051..0.084, L 11.7..15.6,
#: lag 1.22..1.33 deg: the loop's timing (feedback waits, overruns) depends on the machine's load
RUN_TO_RUN = 0.3
TIMEOUT_S = 60.0
SINE = {"kind": "sine", "amplitude": 2.0, "frequency_hz": 4.0, "start_signal": False,
        # tick 500 us after each ms: the sample crosses the link (~200-250 us) and reaches the
        # controller (ticks at 200 us) a whole tick early, never just after its tick
        "phase_us": 500.0}


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


class Link:
    """Two network namespaces ``a`` and ``b`` joined by a veth pair (addresses ``addr``)."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 10000}{random.randrange(100):02d}"
        self.ns = {"a": f"phr{tag}a", "b": f"phr{tag}b"}
        self.dev = {"a": f"phv{tag}a", "b": f"phv{tag}b"}
        net = random.randrange(1, 250)
        self.addr = {"a": f"10.213.{net}.1", "b": f"10.213.{net}.2"}

    def up(self) -> None:
        for side in "ab":
            _ip("netns", "add", self.ns[side])
        _ip("link", "add", self.dev["a"], "netns", self.ns["a"], "type", "veth",
            "peer", "name", self.dev["b"], "netns", self.ns["b"])
        for side in "ab":
            ns = self.ns[side]
            subprocess.run(["ip", "netns", "exec", ns, "sysctl", "-qw",
                            "net.ipv6.conf.all.disable_ipv6=1",
                            "net.ipv6.conf.default.disable_ipv6=1"],
                           capture_output=True, text=True, timeout=30, check=True)
            _ip("-n", ns, "addr", "add", f"{self.addr[side]}/24", "dev", self.dev[side])
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", self.dev[side], "up")

    def down(self) -> None:
        for side in "ab":
            _ip("netns", "del", self.ns[side], check=False)  # removes the veth end too

    def peer(self, side: str) -> str:
        return self.addr["b" if side == "a" else "a"]

    def counters(self, side: str) -> dict:
        """RX/TX packets and RX multicast of the side's veth end (``ip -s -j link``)."""
        done = _ip("-n", self.ns[side], "-s", "-j", "link", "show", self.dev[side])
        stats = json.loads(done.stdout)[0]["stats64"]
        return {"rx": stats["rx"]["packets"], "tx": stats["tx"]["packets"],
                "rx_multicast": stats["rx"]["multicast"]}

    def env(self, side: str, domain_id: int | None = None) -> dict:
        extra = {"ROS_STATIC_PEERS": self.peer(side), "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
        if domain_id is not None:
            extra["ROS_DOMAIN_ID"] = str(domain_id)
        return ros_env(extra)


def _why_no_netns() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); not root here"
    if shutil.which("ip") is None:
        return "iproute2 ('ip') is not installed"
    probe = Link()
    try:
        probe.up()
    except (subprocess.CalledProcessError, OSError) as exc:
        detail = getattr(exc, "stderr", "") or str(exc)
        return f"cannot create network namespaces / a veth pair here: {detail.strip()}"
    finally:
        probe.down()
    return None


@pytest.fixture(scope="module")
def link():
    reason = _why_no_netns()
    if reason:
        pytest.skip(reason)
    net = Link()
    net.up()
    yield net
    net.down()


@pytest.fixture
def started(tmp_path):
    procs: list[NodeProcess] = []
    yield procs
    for p in reversed(procs):
        code = p.stop(timeout_s=10.0)
        sys.stdout.write(f"\n--- {p!r} exit {code}; output:\n{p.output()[-3000:]}\n")


def _run_in(link: Link, side: str, name: str, argv: list[str], log_dir: Path,
            registry: list, domain_id: int | None = None) -> NodeProcess:
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"{name}-{side}-{time.monotonic_ns()}.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(["ip", "netns", "exec", link.ns[side], sys.executable, *argv],
                                env=link.env(side, domain_id), stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, cwd=str(REPO), start_new_session=True)
    node = NodeProcess(f"{name}@{side}", proc, log_path)
    registry.append(node)
    return node


def _node(link, side, name, params, log_dir, registry, domain_id) -> NodeProcess:
    code = f"import sys\nfrom phaser_ros.nodes.{name} import main\nsys.exit(main())\n"
    args = ["--ros-args"]
    for key, value in params.items():
        value = ("true" if value else "false") if isinstance(value, bool) else value
        args += ["-p", f"{key}:={value}"]
    return _run_in(link, side, name, ["-c", code, *args], log_dir, registry, domain_id)


PROBE = r"""
import json, sys
from msg_defs.msg import HysteresisMetrics
from std_srvs.srv import Trigger
from phaser_ros.ros.qos import METRICS_QOS
from phaser_ros.ros.testing import RosProbe

loops, timeout = int(sys.argv[1]), float(sys.argv[2])
with RosProbe("netns_probe") as probe:
    metrics = probe.record(HysteresisMetrics, "hysteresis_metrics", METRICS_QOS)
    for service in ("/controller/reset", "/monitor/reset", "/setpoint/start"):
        probe.client.wait_for_service(Trigger, service, timeout)
    probe.wait_for(lambda: metrics.subscription.get_publisher_count() > 0, timeout,
                   "the monitor's hysteresis_metrics")
    probe.spin_for(1.0)  # the controller holding the initial setpoint, feedback flowing
    for service in ("/monitor/reset", "/setpoint/start"):
        ok, msg = probe.client.trigger(service)
        assert ok, (service, msg)
    probe.wait_for(lambda: len(metrics) >= loops, timeout, f"{loops} loops")
    print("RESULT " + json.dumps([[m.loop_index, m.arc_length, m.average_measure, m.lag_deg]
                                  for m in metrics.items[:loops]]), flush=True)
"""


def _start_graph(link: Link, placement: dict[str, str], domain_id: int, log_dir: Path,
                 registry: list) -> tuple[list, NodeProcess]:
    """Start the four nodes where ``placement`` says and the probe beside the monitor."""
    params = {"actuator": {}, "controller": {"mode": "fixed"}, "monitor": {}, "setpoint": SINE}
    nodes = [_node(link, placement[n], n, params[n], log_dir, registry, domain_id) for n in params]
    probe = _run_in(link, placement["monitor"], "probe", ["-c", PROBE, str(LOOPS), str(TIMEOUT_S)],
                    log_dir, registry, domain_id)
    return nodes, probe


def _loops(nodes: list, probe: NodeProcess) -> list:
    try:
        probe.proc.wait(timeout=TIMEOUT_S + 30)
    except subprocess.TimeoutExpired:
        pass
    out = probe.output()
    lines = [line for line in out.splitlines() if line.startswith("RESULT ")]
    assert lines, f"no result from the probe:\n{out[-3000:]}"
    for n in nodes:
        assert n.alive(), f"{n.name} exited:\n{n.output()[-3000:]}"
    return json.loads(lines[-1][len("RESULT "):])


def _steady(loops: list) -> dict[str, list[float]]:
    rows = [r for r in loops if r[0] >= SKIP_LOOPS]
    return {"L": [r[1] for r in rows], "M": [r[2] for r in rows], "lag": [r[3] for r in rows]}


def test_metrics_across_the_link_equal_the_one_host_run(link, tmp_path, started):
    """Both arrangements run at the same time (two ROS domains), so they share the load."""
    before = {side: link.counters(side) for side in "ab"}
    split = _start_graph(link, {"actuator": "a", "controller": "a", "monitor": "b",
                                "setpoint": "b"}, 11, tmp_path / "split", started)
    one_host = _start_graph(link, {n: "a" for n in ("actuator", "controller", "monitor",
                                                    "setpoint")}, 12, tmp_path / "one_host", started)
    split, one_host = _loops(*split), _loops(*one_host)
    after = {side: link.counters(side) for side in "ab"}
    # the split run's traffic crossed the link (controller_state at 1 kHz: thousands of
    # packets into b), all of it unicast
    assert after["b"]["rx"] - before["b"]["rx"] > 1000, (before, after)
    assert after["a"]["rx"] - before["a"]["rx"] > 10, (before, after)
    assert after["a"]["rx_multicast"] == 0 and after["b"]["rx_multicast"] == 0, after

    net, host = _steady(split), _steady(one_host)
    assert len(net["M"]) >= LOOPS - SKIP_LOOPS and len(host["M"]) >= LOOPS - SKIP_LOOPS
    report = []
    for key in ("L", "M", "lag"):
        a, b = net[key], host[key]
        assert all(math.isfinite(v) for v in a + b), (key, a, b)
        mid_a, mid_b = statistics.median(a), statistics.median(b)
        # the run spread: the larger loop-to-loop range of the two runs (a single glitch
        # moves a loop's L or M, not the median) plus the run-to-run spread of identical
        # one-host runs on this shared 2-core machine (RUN_TO_RUN, measured)
        spread = max(max(a) - min(a), max(b) - min(b)) + RUN_TO_RUN * abs(mid_b)
        report.append(f"{key}: split median {mid_a:.6g} (range {max(a) - min(a):.3g}), one-host "
                      f"{mid_b:.6g} (range {max(b) - min(b):.3g})")
        assert abs(mid_a - mid_b) <= spread, report[-1] + f"; split {a}, one-host {b}"
    sys.stdout.write("\n" + "\n".join(report) + "\n")


def test_bench_loop_with_the_actuator_across_the_link(link, tmp_path, started):
    out = tmp_path / "bench.json"
    before = link.counters("a")
    bench = _run_in(link, "a", "bench", [
        "-m", "phaser_ros.cli", "bench", "loop", "--seconds", "2", "--warmup-s", "1",
        "--actuator-netns", link.ns["b"], "--static-peers", link.addr["b"],
        "--actuator-static-peers", link.addr["a"], "--json", str(out),
        "--log-dir", str(tmp_path / "bench-logs")], tmp_path, started)
    bench.proc.wait(timeout=180)
    assert bench.proc.returncode == 0, bench.output()[-4000:]
    doc = json.loads(out.read_text())
    assert doc["settings"]["actuator_netns"] == link.ns["b"]
    ours = doc["ours"]
    # the loop closed over the link: cycles counted, every latency finite and positive
    assert ours["achieved_hz"] > 0 and ours["overruns"] >= 0
    assert 0 < ours["latency_p50_us"] <= ours["latency_p99_us"] < 1e6
    assert doc["baseline"]["latency_p50_us"] > 0
    after = link.counters("a")
    # displacements (1 kHz) came over the link into a; nothing multicast
    assert after["rx"] - before["rx"] > 1000 and after["rx_multicast"] == 0, (before, after)
    sys.stdout.write(f"\nbench loop, actuator across the link: {json.dumps(ours)}\n")
