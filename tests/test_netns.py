"""The graph split over a network: two network namespaces joined by a veth pair.

Each namespace is a "machine" with its own loopback and one interface on a
private /24 (IPv6 off, so nothing but ROS talks on the link); nothing the
nodes send leaves loopback and those two namespaces.

Properties checked (real nodes, real DDS):

* (s) two hosts discover each other with ``ROS_AUTOMATIC_DISCOVERY_RANGE``
  unset -- SUBNET, the ROS 2 default, which the nodes now respect: the
  actuator on one side, the controller and a probe on the other; the loop
  closes over the link (the actuator reports commands, the probe receives
  its displacements), discovery was multicast on the link (SUBNET: the
  participants joined 239.255.0.1 on the veth ends), the nodes logged the range and ``/diagnostics`` ("<node>:
  runtime") says SUBNET, the UDP-only profile and no shared memory; in a
  user namespace (unprivileged) the loop nodes' nice -20 is refused, logged
  at WARN, and they run on;
* (a) with ``LOCALHOST`` plus ``ROS_STATIC_PEERS`` = the other side's address
  (unicast discovery: the ROS 2 "Improved Dynamic Discovery" table,
  different hosts, LOCALHOST with static peers) and
  ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``: actuator + controller on one side,
  monitor + setpoint (+ the probe) on the other; the monitor's
  ``hysteresis_metrics`` arrive, and their steady-state L, M and lag equal
  those of the same run with every node on one side (medians over the
  steady loops) within the run spread (the larger loop-to-loop range of the
  two runs); the traffic crossed the link (packet counters of the veth
  ends) and discovery was unicast (no multicast group joined on the link);
* (b) the actuator alone on the other side, the loop over the link:
  ``phaser-ros bench loop --actuator-netns`` closes the loop and reports its
  figures (rate, latency p50/p99, skipped cycles; docs/nodes.md "Across machines"
  gives the commands to run it by hand).

Two ways to make the namespaces: as root, named ones (``ip netns add``), which
(b) needs (``bench loop --actuator-netns NAME`` runs ``ip netns exec``);
otherwise, unprivileged, a user namespace (``unshare --user --map-root-user
--net``) holding the first network namespace and a second one made inside it,
each held by a sleeping process and entered with ``nsenter`` -- (a) and (s) run
that way, (b) skips saying why. ``PHASER_TEST_NETNS=userns`` forces the user
namespaces also as root. Where neither works (no ``ip``/``unshare``, user
namespaces disabled), every test here skips with the reason. The namespaces
are removed at teardown.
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
#: the RTPS discovery multicast group (spec 9.6.1.4.1) SUBNET participants join
DDS_GROUP = "239.255.0.1"
#: environment variable forcing the namespaces' kind: "ipnetns" (root) or "userns"
BACKEND_ENV = "PHASER_TEST_NETNS"


def _run(cmd: list[str], check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=30, check=check,
                          stdin=subprocess.DEVNULL)


class Link:
    """Two network namespaces ``a`` and ``b`` joined by a veth pair (addresses ``addr``).

    Parameters
    ----------
    backend : {"ipnetns", "userns"}
        Named namespaces (``ip netns``, root) or a user namespace holding two
        network namespaces (no privilege), see the module docstring.
    """

    def __init__(self, backend: str) -> None:
        if backend not in ("ipnetns", "userns"):
            raise ValueError(f"unknown netns backend {backend!r}")
        self.backend = backend
        tag = f"{os.getpid() % 10000}{random.randrange(100):02d}"
        self.ns = {"a": f"phr{tag}a", "b": f"phr{tag}b"}
        self.dev = {"a": f"phv{tag}a", "b": f"phv{tag}b"}
        net = random.randrange(1, 250)
        self.addr = {"a": f"10.213.{net}.1", "b": f"10.213.{net}.2"}
        self._holders: dict[str, subprocess.Popen] = {}

    @property
    def named(self) -> bool:
        """True if ``ns`` names the namespaces for ``ip netns exec`` (root backend)."""
        return self.backend == "ipnetns"

    def prefix(self, side: str) -> list[str]:
        """The command prefix that runs a program on ``side``."""
        if self.named:
            return ["ip", "netns", "exec", self.ns[side]]
        return ["nsenter", "-t", str(self._holders[side].pid), "-U", "-n", "--"]

    def _in(self, side: str, *cmd: str, check: bool = True) -> subprocess.CompletedProcess:
        return _run([*self.prefix(side), *cmd], check=check)

    def _hold(self, cmd: list[str]) -> subprocess.Popen:
        # unshare and nsenter exec the sleep: the holder's pid is in the namespaces
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, start_new_session=True)
        ns_net = os.readlink("/proc/self/ns/net")
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise OSError(f"{' '.join(cmd)} exited {proc.returncode}: "
                              f"{proc.stderr.read().strip()}")
            try:
                if os.readlink(f"/proc/{proc.pid}/ns/net") != ns_net:
                    return proc
            except OSError:
                pass
            time.sleep(0.02)
        proc.kill()
        raise OSError(f"{' '.join(cmd)} did not enter a new network namespace in 10 s")

    def up(self) -> None:
        if self.named:
            for side in "ab":
                _run(["ip", "netns", "add", self.ns[side]])
            _run(["ip", "link", "add", self.dev["a"], "netns", self.ns["a"], "type", "veth",
                  "peer", "name", self.dev["b"], "netns", self.ns["b"]])
        else:
            self._holders["a"] = self._hold(["unshare", "--user", "--map-root-user", "--net",
                                             "--", "sleep", "86400"])
            self._holders["b"] = self._hold([*self.prefix("a"), "unshare", "--net", "--",
                                             "sleep", "86400"])
            self._in("a", "ip", "link", "add", self.dev["a"], "type", "veth", "peer", "name",
                     self.dev["b"], "netns", str(self._holders["b"].pid))
        for side in "ab":
            self._in(side, "sysctl", "-qw", "net.ipv6.conf.all.disable_ipv6=1",
                     "net.ipv6.conf.default.disable_ipv6=1")
            self._in(side, "ip", "addr", "add", f"{self.addr[side]}/24", "dev", self.dev[side])
            self._in(side, "ip", "link", "set", "lo", "up")
            self._in(side, "ip", "link", "set", self.dev[side], "up")

    def down(self) -> None:
        if self.named:
            for side in "ab":
                _run(["ip", "netns", "del", self.ns[side]], check=False)  # the veth end too
        for proc in self._holders.values():  # the last process in a namespace removes it
            proc.kill()
            proc.wait(timeout=10)
        self._holders.clear()

    def peer(self, side: str) -> str:
        return self.addr["b" if side == "a" else "a"]

    def counters(self, side: str) -> dict:
        """RX/TX packets and RX multicast of the side's veth end (``ip -s -j link``)."""
        done = self._in(side, "ip", "-s", "-j", "link", "show", self.dev[side])
        stats = json.loads(done.stdout)[0]["stats64"]
        return {"rx": stats["rx"]["packets"], "tx": stats["tx"]["packets"],
                "rx_multicast": stats["rx"]["multicast"]}

    def groups(self, side: str) -> set[str]:
        """IPv4 multicast groups joined on the side's veth end (``ip maddr``): a participant
        with multicast discovery (SUBNET) joins 239.255.0.1; unicast discovery joins none.
        (The veth driver does not count received multicast packets: its rx multicast
        counter stays 0 whatever arrives.)"""
        done = self._in(side, "ip", "-4", "maddr", "show", "dev", self.dev[side])
        return {w.split()[1] for w in done.stdout.splitlines() if w.strip().startswith("inet ")}

    def env(self, side: str, domain_id: int | None = None) -> dict:
        """LOCALHOST with the other side as static peer, UDPv4 builtin transports (test a)."""
        extra = {"ROS_STATIC_PEERS": self.peer(side), "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
        if domain_id is not None:
            extra["ROS_DOMAIN_ID"] = str(domain_id)
        return ros_env(extra)


def _backend() -> tuple[str | None, str]:
    """The namespaces' kind to use here and why (None: neither works, with the reason)."""
    forced = os.environ.get(BACKEND_ENV, "").strip()
    if forced and forced not in ("ipnetns", "userns"):
        return None, f"{BACKEND_ENV}={forced!r}: use ipnetns or userns"
    if shutil.which("ip") is None:
        return None, "iproute2 ('ip') is not installed"
    tried = []
    for kind in ([forced] if forced else ["ipnetns", "userns"]):
        if kind == "ipnetns" and os.geteuid() != 0:
            tried.append("ip netns: needs root (not root here)")
            continue
        if kind == "userns" and (shutil.which("unshare") is None or shutil.which("nsenter")
                                 is None):
            tried.append("user namespaces: unshare/nsenter (util-linux) not installed")
            continue
        probe = Link(kind)
        try:
            probe.up()
        except (subprocess.CalledProcessError, OSError, subprocess.TimeoutExpired) as exc:
            detail = getattr(exc, "stderr", "") or str(exc)
            tried.append(f"{kind}: cannot create the namespaces / a veth pair: {detail.strip()}")
            continue
        finally:
            probe.down()
        return kind, ""
    return None, "; ".join(tried)


@pytest.fixture(scope="module")
def link():
    kind, reason = _backend()
    if kind is None:
        pytest.skip(f"no network namespaces here: {reason}")
    net = Link(kind)
    net.up()
    sys.stdout.write(f"\nnetwork namespaces: {kind}\n")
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
            registry: list, domain_id: int | None = None, env: dict | None = None
            ) -> NodeProcess:
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"{name}-{side}-{time.monotonic_ns()}.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([*link.prefix(side), sys.executable, *argv],
                                env=env if env is not None else link.env(side, domain_id),
                                stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, cwd=str(REPO), start_new_session=True)
    node = NodeProcess(f"{name}@{side}", proc, log_path)
    registry.append(node)
    return node


def _node(link, side, name, params, log_dir, registry, domain_id, env=None) -> NodeProcess:
    code = f"import sys\nfrom phaser_ros.nodes.{name} import main\nsys.exit(main())\n"
    args = ["--ros-args"]
    for key, value in params.items():
        value = ("true" if value else "false") if isinstance(value, bool) else value
        args += ["-p", f"{key}:={value}"]
    return _run_in(link, side, name, ["-c", code, *args], log_dir, registry, domain_id, env)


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


SUBNET_PROBE = r"""
import json, sys
from phaser_ros.ros.runtime import configure_middleware
print(configure_middleware(), flush=True)  # the nodes' transports for the probe too
from msg_defs.msg import StampedScalar
from phaser_ros.ros.qos import CONTROL_QOS
from phaser_ros.ros.testing import RosProbe

timeout = float(sys.argv[1])
with RosProbe("netns_subnet_probe") as probe:
    disp = probe.record(StampedScalar, "displacement", CONTROL_QOS)
    diags = probe.diagnostics()
    def closed():
        act, ctl = diags.latest.get("actuator: command"), diags.latest.get("controller: feedback")
        return (len(disp) > 500 and act is not None and act[0] == "OK" and "fresh" in act[1]
                and ctl is not None and ctl[0] == "OK"
                and "actuator: runtime" in diags.latest and "controller: runtime" in diags.latest)
    probe.wait_for(closed, timeout, "the loop closed over the link")
    names = ("actuator: command", "controller: feedback", "actuator: runtime", "controller: runtime")
    print("RESULT " + json.dumps({"displacements": len(disp),
                                  **{n: list(diags.latest[n]) for n in names}}), flush=True)
"""


def test_two_hosts_discover_each_other_with_the_range_unset(link, tmp_path, started):
    """SUBNET, the ROS 2 default, with nothing set: multicast discovery over the link."""
    env = ros_env({"ROS_AUTOMATIC_DISCOVERY_RANGE": None, "ROS_STATIC_PEERS": None,
                   "FASTDDS_BUILTIN_TRANSPORTS": None, "ROS_DOMAIN_ID": "13"})
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE" not in env
    before = {side: link.counters(side) for side in "ab"}
    assert not any(DDS_GROUP in link.groups(side) for side in "ab")  # no participant yet
    actuator = _node(link, "a", "actuator", {}, tmp_path, started, None, env)
    controller = _node(link, "b", "controller", {"mode": "fixed"}, tmp_path, started, None, env)
    probe = _run_in(link, "b", "probe", ["-c", SUBNET_PROBE, str(TIMEOUT_S)], tmp_path, started,
                    env=env)
    result = _probe_result(probe, context=actuator.output()[-2000:])
    after = {side: link.counters(side) for side in "ab"}
    groups = {side: link.groups(side) for side in "ab"}
    for node in (actuator, controller):
        assert node.alive(), f"{node.name} exited:\n{node.output()[-3000:]}"
        text = node.output()
        assert "ROS_AUTOMATIC_DISCOVERY_RANGE unset: SUBNET, the ROS 2 default" in text, text[-2000:]
        assert "fastdds_udp.xml" in text, text[-2000:]
        if not link.named:  # a user namespace: no CAP_SYS_NICE; the fallback is told, not fatal
            assert "nice -20 refused" in text and "WARN" in text, text[-2000:]
    for name in ("actuator: runtime", "controller: runtime"):
        level, message, values = result[name]
        assert level == "OK" and values["Discovery range"] == "SUBNET", result[name]
        assert values["Fast DDS profile"] == "fastdds_udp.xml", result[name]
        assert values["Shared-memory segments mapped"] == "0", result[name]
    # the loop's traffic crossed the link both ways; discovery multicast on it (SUBNET)
    for side in "ab":
        assert after[side]["rx"] - before[side]["rx"] > 500, (before, after)
        assert DDS_GROUP in groups[side], groups
    sys.stdout.write(f"\nrange unset across the link ({link.backend}): {result['displacements']} "
                     f"displacements at the probe; veth counters {before} -> {after}\n")


def _start_graph(link: Link, placement: dict[str, str], domain_id: int, log_dir: Path,
                 registry: list) -> tuple[list, NodeProcess]:
    """Start the four nodes where ``placement`` says and the probe beside the monitor."""
    params = {"actuator": {}, "controller": {"mode": "fixed"}, "monitor": {}, "setpoint": SINE}
    nodes = [_node(link, placement[n], n, params[n], log_dir, registry, domain_id) for n in params]
    probe = _run_in(link, placement["monitor"], "probe", ["-c", PROBE, str(LOOPS), str(TIMEOUT_S)],
                    log_dir, registry, domain_id)
    return nodes, probe


def _probe_result(probe: NodeProcess, nodes: tuple = (), context: str = ""):
    """The probe's last ``RESULT`` line (JSON), once it ended or timed out; ``nodes`` alive."""
    try:
        probe.proc.wait(timeout=TIMEOUT_S + 30)
    except subprocess.TimeoutExpired:
        pass
    out = probe.output()
    lines = [line for line in out.splitlines() if line.startswith("RESULT ")]
    assert lines, f"no result from the probe:\n{out[-3000:]}\n{context}"
    for n in nodes:
        assert n.alive(), f"{n.name} exited:\n{n.output()[-3000:]}"
    return json.loads(lines[-1][len("RESULT "):])


def _loops(nodes: list, probe: NodeProcess) -> list:
    return _probe_result(probe, tuple(nodes))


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
    # unicast discovery (LOCALHOST + static peers): no participant joined the multicast group
    assert not any(DDS_GROUP in link.groups(side) for side in "ab")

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
    if not link.named:
        pytest.skip("bench loop --actuator-netns runs `ip netns exec NAME`: it needs named "
                    "namespaces (ip netns add, root); these are user namespaces")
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
    assert after["rx"] - before["rx"] > 1000, (before, after)
    assert not any(DDS_GROUP in link.groups(side) for side in "ab")  # unicast discovery
    sys.stdout.write(f"\nbench loop, actuator across the link: {json.dumps(ours)}\n")
