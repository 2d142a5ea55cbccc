"""Record and replay over real DDS (``phaser-ros record`` / ``play``).

One live run (actuator, controller, 4 Hz sine setpoint, monitor as child
processes) is recorded twice at once: by ``phaser-ros record`` in a child
process (MCAP, all topics) and by an in-process :class:`BagRecorder`
(sqlite3, the control topics).  Properties checked:

* Round trip: ``analyze`` of each bag reproduces the monitor's published
  loops -- every loop the monitor published while the recording ran, except
  those cut by the start or the end of the recording, has an offline twin with L and
  M equal to 1e-9 relative, consecutive loops on both sides.  (When the
  monitor itself lost controller_state samples on a starved machine -- it
  says so in /diagnostics, recorded too -- its loops around the loss hold
  other data; then at least half must match.)
* What was recorded is what the graph offered: metadata version 9, the
  publishers' reliability per topic, the type hashes the publishers report
  (== rosidl's for msg_defs), msg_defs and standard types alike.
* Replay: ``phaser-ros play BAG --clock`` into a fresh monitor running with
  ``use_sim_time:=true`` gives the offline loops index for index (hence the
  live ones), and the monitor's stamps are bag time (it followed /clock).
  (If that monitor reports in /diagnostics that it lost samples -- a starved
  machine -- at least half the loops must still be equal.)
* ``play`` options on the sample bag: ``--topics``, ``--remap``, ``--rate``
  (no faster than the recorded timing / rate), ``--clock``, ``--loop``.
* Bad input to record / play: one line, exit status 2.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from conftest import REPO, ros_env, spawn_node  # noqa: E402
from msg_defs.msg import HysteresisMetrics  # noqa: E402
from phaser_ros.bag.analyze import analyze_bag  # noqa: E402
from phaser_ros.bag.io import BagReader  # noqa: E402
from phaser_ros.bag.play import Player  # noqa: E402
from phaser_ros.bag.record import BagRecorder  # noqa: E402
from test_bag_io import (  # noqa: E402
    SAMPLE,
    _installed_type_hashes,
    _rosbag2_decode_metadata,
    _yaml,
    tree_state,
)

START_S = 90.0  # node start-up on a loaded 2-core machine
#: the probe does not spin while recorders stop: keep every metric meanwhile
DEEP = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
RTOL = 1e-9
CONTROL_TOPICS = ["/controller_state", "/setpoint", "/displacement", "/command",
                  "/hysteresis_metrics"]
SINE = {"kind": "sine", "amplitude": 2.0, "frequency_hz": 4.0, "rate_hz": 250.0}
#: the loop at 500 Hz (not the default 1 kHz): less load on a shared 2-core machine
RATE = {"rate_hz": 500.0}


class Probe:
    """A node in a private context, spun by whoever waits."""

    def __init__(self, name: str) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def collect(self, msg_type, topic: str, qos) -> list:
        items: list = []
        self.node.create_subscription(msg_type, topic, items.append, qos)
        return items

    def wait_for(self, cond, timeout_s: float, what: str, check=None) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if check is not None:
                check()
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _cli(*args: str, log: Path) -> subprocess.Popen:
    with open(log, "wb") as fh:
        return subprocess.Popen([sys.executable, "-m", "phaser_ros.cli", *args],
                                env=ros_env(), stdin=subprocess.DEVNULL, stdout=fh,
                                stderr=subprocess.STDOUT, cwd=str(REPO),
                                start_new_session=True)


def _stop(proc: subprocess.Popen, timeout_s: float = 20.0) -> int:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
    return proc.returncode


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """Record one live run into two bags; the graph is stopped afterwards."""
    base = tmp_path_factory.mktemp("live")
    logs = base / "logs"
    logs.mkdir()
    nodes: list = []
    keep: list = []
    probe = Probe("bag_test_probe")
    child = None
    rec = None
    try:
        metrics = probe.collect(HysteresisMetrics, "/hysteresis_metrics", DEEP)
        replayed = probe.collect(HysteresisMetrics, "/replay/hysteresis_metrics", DEEP)
        diagnostics = probe.collect(DiagnosticArray, "/diagnostics", DEEP)
        for name, params in (("actuator", RATE), ("controller", RATE), ("setpoint", SINE),
                             ("monitor", {"expected_rate_hz": RATE["rate_hz"]})):
            spawn_node(name, params=params, log_dir=logs, registry=nodes)
        # the monitor the bag will be replayed into, started now to save time:
        # sim time, on topics of its own (the replay remaps /controller_state)
        replay_monitor = spawn_node(
            "monitor", "-r", "__node:=replay_monitor",
            "-r", "controller_state:=/replay/controller_state",
            "-r", "hysteresis_metrics:=/replay/hysteresis_metrics",
            params={"use_sim_time": True}, log_dir=logs, registry=keep)

        def alive():
            for n in nodes + keep:
                if not n.alive():
                    raise AssertionError(f"{n.name} exited: {n.output()[-2000:]}")

        probe.wait_for(lambda: len(metrics) >= 1, START_S, "the monitor's first loop", alive)
        mcap_bag, sqlite_bag = base / "live_mcap", base / "live_sqlite3"
        child_log = logs / "record.log"
        child = _cli("record", str(mcap_bag), log=child_log)  # all topics, MCAP (default)
        rec = BagRecorder(sqlite_bag, CONTROL_TOPICS + ["/diagnostics"], storage="sqlite3",
                       context=probe.context)
        rec.start()

        def child_subscribed():
            text = child_log.read_text(errors="replace")
            if child.poll() is not None:
                raise AssertionError(f"phaser-ros record exited: {text}")
            return all(f"subscribed to {t} " in text for t in CONTROL_TOPICS)

        probe.wait_for(lambda: child_subscribed() and len(rec.subscribed) == len(CONTROL_TOPICS) + 1,
                       60.0, "both recorders to subscribe", alive)
        endpoints = {t: probe.node.get_publishers_info_by_topic(t) for t in CONTROL_TOPICS}
        n0 = len(metrics)
        probe.wait_for(lambda: len(metrics) >= n0 + 6, 60.0, "6 more monitor loops", alive)
        # SIGUSR1: the child logs what it has received so far (a parent waits on it)
        os.kill(child.pid, signal.SIGUSR1)
        probe.wait_for(lambda: "] counts {" in child_log.read_text(errors="replace"), 20.0,
                       "the recorder's counts line", alive)
        counts_line = next(ln for ln in child_log.read_text(errors="replace").splitlines()
                           if "] counts {" in ln)
        summary = rec.stop()
        code = _stop(child)
        assert code == 0, child_log.read_text()
        # six loops of the 4 Hz sine at 500 Hz are 750 controller cycles; the Python recorder
        # may miss some on a loaded machine
        assert summary.counts["/controller_state"] > 0.8 * 6 * RATE["rate_hz"] / SINE["frequency_hz"]
        # the probe takes what the monitor published while the recorders stopped
        recorded = set()
        for bag in (mcap_bag, sqlite_bag):
            with BagReader(bag) as reader:
                dec = reader.decoder("/hysteresis_metrics")
                recorded |= {dec(d).loop_index for _, _, d in
                             reader.messages(["/hysteresis_metrics"])}
        probe.wait_for(lambda: recorded <= {m.loop_index for m in metrics}, 20.0,
                       "the probe to receive every recorded monitor loop", alive)
        for n in reversed(nodes):  # less load for the replay
            n.stop()
        # the probe must know the replay monitor's metrics writer before its first loop
        probe.wait_for(lambda: probe.node.count_publishers("/replay/hysteresis_metrics") >= 1,
                       START_S, "the replay monitor's hysteresis_metrics publisher", alive)
        yield {"mcap": mcap_bag, "sqlite3": sqlite_bag, "metrics": list(metrics),
               "replayed": replayed, "replay_monitor": replay_monitor,
               "diagnostics": diagnostics,
               "endpoints": endpoints, "record_log": child_log.read_text(), "probe": probe,
               "counts_line": counts_line,
               "logs": logs}
    finally:
        if child is not None:
            _stop(child)
        if rec is not None:
            rec.stop()
        for n in reversed(nodes + keep):
            n.stop()
        probe.close()


def _assert_reproduces_monitor(bag: Path, live_metrics: list) -> None:
    res = analyze_bag(bag)
    check = res.monitor
    assert check is not None and check.published >= 6, check
    assert len(check.after_recording) <= 1, check.line()
    assert check.monitor_gaps is not None, "the monitor's /diagnostics were not recorded"
    bag_gaps = any("cycles missing" in n for n in res.notes)
    if check.monitor_gaps == 0 and not bag_gaps:
        # monitor and bag saw every cycle: every loop not begun before the
        # recording is reproduced
        assert check.unexplained == [], check.line()
    else:
        # on a starved machine the monitor (it says so in /diagnostics) or the
        # recorder (the cycle counter shows it) lost controller_state samples:
        # loops around a loss hold other data on the two sides
        assert check.matched >= 3, check.line()
    offline = [j for _, j in check.pairs]
    monitor = [i for i, _ in check.pairs]
    assert [b - a for a, b in zip(offline, offline[1:])] == \
        [b - a for a, b in zip(monitor, monitor[1:])], "matches out of step"
    assert check.max_rel_diff <= RTOL
    # the metrics in the bag are those the monitor published (to the probe)
    by_index = {m.loop_index: m for m in live_metrics}
    for i, j in check.pairs:
        m = by_index[i]
        assert math.isclose(res.loops[j].L, m.arc_length, rel_tol=RTOL)
        assert math.isclose(res.loops[j].M, m.average_measure, rel_tol=RTOL)


def test_record_reports_its_counts_on_sigusr1(live):
    """The counts a running recorder reports are all in the bag it closes."""
    reported = json.loads(live["counts_line"].split("] counts ", 1)[1])
    assert reported["/hysteresis_metrics"] >= 6 and reported["/controller_state"] > 0, reported
    with BagReader(live["mcap"]) as reader:
        for topic, n in reported.items():
            assert sum(1 for _ in reader.messages([topic])) >= n, (topic, n)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_record_analyze_equals_monitor(live, storage):
    _assert_reproduces_monitor(live[storage], live["metrics"])


def test_recorded_metadata_is_what_the_graph_offered(live):
    info = _yaml(live["mcap"] / "metadata.yaml")
    _rosbag2_decode_metadata(info)
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"]
              for t in info["topics_with_message_count"]}
    assert set(CONTROL_TOPICS) <= set(topics)  # recorded with no --topics: all of them
    assert "/rosout" in topics and topics["/rosout"]["type"] == "rcl_interfaces/msg/Log"
    rosidl = _installed_type_hashes()
    for name in CONTROL_TOPICS:
        tm = topics[name]
        eps = live["endpoints"][name]
        assert eps, name
        assert tm["type"] == eps[0].topic_type
        graph_hash = "RIHS01_" + bytes(eps[0].topic_type_hash.value).hex()
        assert tm["type_description_hash"] == graph_hash, name
        if tm["type"] in rosidl:
            assert graph_hash == rosidl[tm["type"]]
        offered = {e.qos_profile.reliability.name.lower() for e in eps}
        assert {q["reliability"] for q in tm["offered_qos_profiles"]} == offered, name
    assert topics["/displacement"]["offered_qos_profiles"][0]["reliability"] == "best_effort"
    assert topics["/controller_state"]["offered_qos_profiles"][0]["reliability"] == "reliable"
    assert topics["/setpoint"]["type"] == "std_msgs/msg/Float64"
    with BagReader(live["sqlite3"]) as bag:
        assert bag.storage == "sqlite3" and bag.version == 9
        assert set(bag.topics) == set(CONTROL_TOPICS) | {"/diagnostics"}
        for name in CONTROL_TOPICS:
            t = bag.topics[name]
            assert t.type_hash == topics[name]["type_description_hash"]
            assert t.offered_qos[0].reliability.name.lower() == \
                topics[name]["offered_qos_profiles"][0]["reliability"]


def test_replay_with_clock_into_sim_time_monitor(live):
    probe = live["probe"]
    bag = live["mcap"]
    offline = analyze_bag(bag)
    replayed = live["replayed"]
    monitor = live["replay_monitor"]
    assert replayed == []  # nothing reached it during the live run
    before = tree_state(bag)
    log = live["logs"] / "play.log"
    player = _cli("play", str(bag), "--clock", "100", "--topics", "/controller_state",
                  "--remap", "/controller_state:=/replay/controller_state",
                  "--wait-for-subscribers", str(START_S), "--wait-for-all-acked", "5000",
                  log=log)

    def running():
        if not monitor.alive():
            raise AssertionError(f"replay monitor exited: {monitor.output()[-2000:]}")

    probe.wait_for(lambda: player.poll() is not None, START_S + 60.0, "the replay", running)
    assert player.returncode == 0, log.read_text()
    assert "no subscriber" not in log.read_text()
    def gaps() -> int:
        """Controller cycles the replay monitor says it did not receive."""
        return max([int(kv.value) for a in live["diagnostics"] for st in a.status
                    if st.name == "replay_monitor: controller loop rate"
                    for kv in st.values if kv.key == "Cycles not received (gaps)"] or [0])

    seen = [len(replayed), time.monotonic()]

    def done() -> bool:
        if len(replayed) != seen[0]:
            seen[:] = [len(replayed), time.monotonic()]
        if len(replayed) >= len(offline.loops):
            return True
        # a starved monitor that lost samples closes fewer loops: stop waiting
        return gaps() > 0 and time.monotonic() - seen[1] > 3.0

    try:
        probe.wait_for(done, 20.0, f"{len(offline.loops)} replayed loops", running)
    except AssertionError as exc:
        raise AssertionError(f"{exc}: got {[(m.loop_index, m.arc_length) for m in replayed]}"
                             f", offline {[(r.index, r.L) for r in offline.loops]}; "
                             f"monitor: {monitor.output()[-1500:]}; play: "
                             f"{log.read_text()[-1500:]}") from None
    with BagReader(bag) as reader:
        start, end = reader.start_ns, reader.end_ns
    for m in replayed:
        stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        assert start <= stamp <= end, "the replay monitor did not run on the bag's /clock"

    def same(m, r) -> bool:
        return (m.loop_index == r.index and math.isclose(m.arc_length, r.L, rel_tol=RTOL)
                and math.isclose(m.average_measure, r.M, rel_tol=RTOL))

    equal = [same(m, r) for m, r in zip(replayed, offline.loops)]
    lost = gaps()
    if lost == 0:  # the replay monitor received every sample: index for index
        assert len(replayed) == len(offline.loops) and all(equal), \
            [(m.loop_index, m.arc_length, r.L) for m, r in zip(replayed, offline.loops)]
    else:  # it says it lost some (starved machine): the loops around a loss differ
        assert sum(equal) >= len(offline.loops) // 2, (lost, equal)
    # hence the live loops: each one reproduced offline is in the replay too
    check = offline.monitor
    live_by_index = {m.loop_index: m for m in live["metrics"]}
    for i, j in check.pairs:
        if j < len(equal) and equal[j]:
            assert math.isclose(replayed[j].arc_length, live_by_index[i].arc_length,
                                rel_tol=RTOL)
            assert math.isclose(replayed[j].average_measure,
                                live_by_index[i].average_measure, rel_tol=RTOL)
    assert sum(equal[j] for _, j in check.pairs if j < len(equal)) >= 3
    assert tree_state(bag) == before
    assert all(m.input_topic == "/replay/controller_state.reference" for m in replayed)


def test_play_options_on_the_sample_bag(live, tmp_path):
    probe = live["probe"]
    got: list = []
    probe.node.create_subscription(
        Float64, "/bagtest/sp", lambda m: got.append((time.monotonic(), m.data)),
        QoSProfile(depth=2000))
    clocks = probe.collect(Clock, "/clock", QoSProfile(depth=200,
                                                       reliability=ReliabilityPolicy.BEST_EFFORT))
    with BagReader(SAMPLE) as bag:
        dec = bag.decoder("/setpoint")
        values = [dec(d).data for _, _, d in bag.messages(["/setpoint"])]
        duration_s = (bag.end_ns - bag.start_ns) / 1e9
    rate = 2.0  # a faster replay can outrun this Python probe (keep-last history)
    log = tmp_path / "play.log"
    proc = _cli("play", str(SAMPLE), "--topics", "/setpoint", "--remap",
                "/setpoint:=/bagtest/sp", "--rate", str(rate), "--clock", "50",
                "--wait-for-subscribers", "60", "--wait-for-all-acked", "5000", log=log)
    probe.wait_for(lambda: proc.poll() is not None, 90.0, "phaser-ros play")
    assert proc.returncode == 0, log.read_text()
    probe.wait_for(lambda: len(got) >= len(values), 10.0, "all setpoints")
    assert [v for _, v in got] == values  # every message, in order, remapped
    span = got[-1][0] - got[0][0]
    assert span >= 0.8 * duration_s / rate, span  # recorded timing, scaled
    assert span < 10.0 * duration_s / rate + 2.0, span
    stamps = [c.clock.sec * 1_000_000_000 + c.clock.nanosec for c in clocks]
    assert len(stamps) >= 3 and stamps == sorted(stamps)
    with BagReader(SAMPLE) as bag:
        # bag time; a tick may land after the last message by its lateness x rate
        assert bag.start_ns <= stamps[0] and stamps[-1] <= bag.end_ns + int(0.25e9 * rate)

    # --loop (in-process Player, sharing this process with the probe: real
    # time, so the probe keeps up): the sequence starts again
    looped: list = []
    probe.node.create_subscription(Float64, "/bagtest/loop", lambda m: looped.append(m.data),
                                   QoSProfile(depth=5000))
    player = Player(SAMPLE, topics=["/setpoint"], remap=["/setpoint:=/bagtest/loop"],
                    rate=1.0, loop=True, wait_for_subscribers_s=60.0, context=probe.context)
    thread = threading.Thread(target=player.run, daemon=True)
    thread.start()
    try:
        probe.wait_for(lambda: len(looped) > len(values) + 10, 60.0, "a second pass")
    finally:
        player.stop()
        thread.join(timeout=10.0)
        player.close()
    assert looped[:len(values)] == values
    assert looped[len(values):len(values) + 10] == values[:10]
    assert player.summary.loops >= 1


@pytest.mark.parametrize("args, words", [
    (["record", str(SAMPLE)], "already exists"),
    (["record", "/nonexistent_dir/bag"], "no such directory"),
    (["play", "/nonexistent_bag"], "no such file or directory"),
    (["play", str(SAMPLE), "--topics", "/nope"], "no topic /nope in the bag"),
    (["play", str(SAMPLE), "--remap", "/setpoint=/x"], "is not of the form OLD:=NEW"),
    (["play", str(SAMPLE), "--rate", "0"], "rate must be finite and > 0"),
])
def test_bad_input_to_record_and_play(args, words):
    before = tree_state(SAMPLE)
    proc = subprocess.run([sys.executable, "-m", "phaser_ros.cli", *args], env=ros_env(),
                          capture_output=True, text=True, timeout=120, cwd=str(REPO))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in proc.stderr, lines
    assert tree_state(SAMPLE) == before
