"""The multi-channel monitor over real DDS (loopback, private domain; nothing mocked).

Properties checked
------------------
* per channel, the ``multi_monitor``'s online loop measures
  (``<channel>/hysteresis_metrics``) equal the single-channel batch
  :func:`~phaser_ros.core.measures.loop_measures` run on exactly the samples
  it consumed (echoed on ``~/samples``, reliable keep-all; timed by their
  stamps, as the node does), every field to 1e-12 relative; on the test's
  ellipses (three channels, lags 5, 10 and 20 deg) M equals
  ``(4/pi) B sin(phi)`` to 1 % and the lag is phi to 0.3 deg;
* a fault in one channel is that channel's: y's displacement NaN in every
  37th message is y's counted refusal (``Non-finite outputs``, WARN for y
  only), a NaN input value of z is z's (its previous input stays in force);
  x's and z's echo holds every message the node received, and their
  measures are those of their clean signals; messages of the wrong length
  are refused whole and counted (``multi_monitor: messages``), the node
  goes on;
* the synthetic run recorded by ``phaser-ros record`` (reliable publishers:
  a lossless bag) and read by ``analyze`` per channel: the pairs are the
  ones the monitor consumed, exactly, and every monitor loop is reproduced;
* a real multi-channel run (``multi_actuator``, ``multi_controller``,
  ``multi_monitor``, a stamped sine setpoint) recorded by ``phaser-ros
  record`` and read by ``phaser-ros analyze``: every channel analyzed with
  its loops, JSON and plots per channel, the monitor's loops reproduced per
  channel: every monitor loop whose samples (stamp, input in force,
  output) the bag holds all of and no others, to 1e-9 (the displacement is
  best effort: on a loaded machine the recorder or the monitor may lose a
  sample, and the loop around it).
No timed assertions: every wait is "until, at most".
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from msg_defs.msg import ChannelValues, HysteresisMetrics  # noqa: E402
from phaser_ros.bag.analyze import analyze_channels  # noqa: E402
from phaser_ros.bag.analyze import main as analyze_main  # noqa: E402
from phaser_ros.bag.io import BagReader  # noqa: E402
from phaser_ros.core.measures import loop_measures  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from phaser_ros.ros.qos import METRICS_QOS, SAMPLES_QOS, SETPOINT_STREAM_QOS  # noqa: E402
from phaser_ros.ros.stamps import set_stamp, stamp_to_ns  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402
from test_bag_ros import _cli, _stop  # noqa: E402

START_S = 90.0
REL = 1e-12
CHANNELS = ("x", "y", "z")
CHANNELS_ARG = 'channels:=["x", "y", "z"]'  # quoted: YAML reads a bare y as a boolean
FS = 250.0  # the synthetic stream's rate, Hz
F_HZ = 2.0
LAGS = {"x": 5.0, "y": 10.0, "z": 20.0}
GAINS = {"x": 1.0, "y": 1.3, "z": 0.8}
N = 1500  # 12 periods
AHEAD = 10  # the inputs are published this many samples ahead of their stamp
Y_NAN_EVERY = 37
Z_NAN_INPUT = 600  # the input message at this index has z = NaN
SHORT_OUTPUTS = (400, 900)  # extra output messages of two values
LONG_INPUT = 700  # an extra input message of four values
T0_NS = 1_767_225_600_000_000_000


def _msg(ns: int, values) -> ChannelValues:
    m = ChannelValues()
    set_stamp(m.header, ns)
    m.values = [float(v) for v in values]
    return m


def _ns(k: int) -> int:
    return T0_NS + int(round(k * 1e9 / FS))


def _ref(k: int) -> float:
    return -math.cos(2 * math.pi * F_HZ * k / FS)


def _out(k: int, ch: str) -> float:
    return GAINS[ch] * -math.cos(2 * math.pi * F_HZ * k / FS - math.radians(LAGS[ch]))


def _inputs(k: int) -> list:
    v = [_ref(k)] * 3
    if k == Z_NAN_INPUT:
        v[2] = math.nan
    return v


def _outputs(k: int) -> list:
    v = [_out(k, ch) for ch in CHANNELS]
    if k % Y_NAN_EVERY == 3:
        v[1] = math.nan
    return v


def _echo_pairs(echo, i: int):
    """Channel i's consumed samples from the echo: (x, y, ns) arrays of the finite ones."""
    xs, ys, ts = [], [], []
    for ns, v in echo:
        x, y = v[2 * i], v[2 * i + 1]
        if math.isfinite(x) and math.isfinite(y):
            xs.append(x)
            ys.append(y)
            ts.append(ns)
    return np.array(xs), np.array(ys), np.array(ts, dtype=np.int64)


def _assert_online_equals_batch(metrics, x, y, ns, min_loops: int) -> list:
    batch = loop_measures(x, y, 1000.0, t_s=(ns - ns[0]) * 1e-9)
    assert len(metrics) >= min_loops and len(batch) >= len(metrics)
    for m, b in zip(metrics, batch):
        assert m.loop_index == b.index
        for got, want in ((m.arc_length, b.L), (m.average_measure, b.M),
                          (m.average_measure_normalized, b.M_normalized),
                          (m.amplitude, b.amplitude), (m.output_peak_to_peak, b.output_pp),
                          (m.period_s, b.period_s), (m.lag_deg, b.lag_deg)):
            assert got == pytest.approx(want, rel=REL, abs=REL, nan_ok=True)
    return batch


def _count(diags, name: str, key: str) -> int:
    v = diags.value(name, key)
    return -1 if v is None else int(float(v))


#: the synthetic streams: reliable, a history deeper than the whole run, so the recorder
#: (reliable, as every publisher is) loses nothing; the monitor reads them best effort
STREAM_QOS = QoSProfile(depth=2 * N, reliability=ReliabilityPolicy.RELIABLE)


def test_per_channel_measures_equal_the_single_channel_ones_and_faults_stay_in_their_channel(
        spawn_node, tmp_path):
    ns_ = "/mmon"
    spawn_node("multi_monitor", "-r", f"__ns:={ns_}", "-p", CHANNELS_ARG,
               "-p", "publish_samples:=true", "-p", "m_warn:=0.5", "-p", "m_error:=1.0")
    with RosProbe("test_multi_monitor_probe") as probe:
        diags = probe.diagnostics()
        echo = probe.record(ChannelValues, f"{ns_}/multi_monitor/samples", SAMPLES_QOS,
                            lambda m: (stamp_to_ns(m.header.stamp), tuple(m.values)))
        metrics = {ch: probe.record(HysteresisMetrics, f"{ns_}/{ch}/hysteresis_metrics",
                                    METRICS_QOS) for ch in CHANNELS}
        inp = probe.publisher(ChannelValues, f"{ns_}/setpoint_stamped", STREAM_QOS)
        out = probe.publisher(ChannelValues, f"{ns_}/displacement", STREAM_QOS)
        probe.wait_for(lambda: diags.level("multi_monitor: channel z") is not None
                       and inp.get_subscription_count() >= 1
                       and out.get_subscription_count() >= 1
                       and probe.node.count_publishers(f"{ns_}/multi_monitor/samples") >= 1
                       and all(probe.node.count_publishers(f"{ns_}/{c}/hysteresis_metrics")
                               for c in CHANNELS), START_S, "the monitor configured, matched")
        bag, log = tmp_path / "synthetic", tmp_path / "record.log"
        topics = [f"{ns_}/{t}" for t in ("setpoint_stamped", "displacement",
                                          *(f"{c}/hysteresis_metrics" for c in CHANNELS))]
        recorder = _cli("record", str(bag), "--topics", *topics, log=log)
        try:
            probe.wait_for(lambda: all(f"subscribed to {t} " in log.read_text() for t in topics)
                           and inp.get_subscription_count() >= 2
                           and out.get_subscription_count() >= 2, 60.0,
                           "the recorder subscribed")
            _publish_and_check(probe, ns_, inp, out, diags, echo, metrics)
        finally:
            code = _stop(recorder)
        assert code == 0, log.read_text()
        _check_synthetic_bag(bag, ns_, echo.items, metrics)


def _publish_and_check(probe, ns_, inp, out, diags, echo, metrics) -> None:
    """Publish the synthetic streams; check the per-channel measures and the faults."""
    for k in range(AHEAD):
        inp.publish(_msg(_ns(k), _inputs(k)))
    for k in range(N):
        if k + AHEAD < N:
            inp.publish(_msg(_ns(k + AHEAD), _inputs(k + AHEAD)))
        if k + AHEAD == LONG_INPUT:
            inp.publish(_msg(_ns(k + AHEAD) + 1, [0.0] * 4))
        out.publish(_msg(_ns(k), _outputs(k)))
        if k in SHORT_OUTPUTS:
            out.publish(_msg(_ns(k) + 1, [0.0, 0.0]))
        if k % 5 == 4:
            probe.spin_for(0.004)

    # until the echo stops growing (every message the node received is in), at most 30 s
    seen = [-1, time.monotonic()]

    def settled():
        if len(echo) != seen[0]:
            seen[0], seen[1] = len(echo), time.monotonic()
        return len(echo) > 0 and time.monotonic() - seen[1] > 1.5
    probe.wait_for(settled, 30.0, "the echo of every consumed sample")
    probe.wait_for(lambda: _count(diags, "multi_monitor: channel y", "Samples")
                   == sum(1 for _, v in echo.items if math.isfinite(v[3])), 10.0,
                   "a report after the last sample")

    stamps = [ns for ns, _ in echo.items]
    published = [_ns(k) for k in range(N)]
    index = {ns: k for k, ns in enumerate(published)}
    assert all(s in index for s in stamps) and stamps == sorted(stamps), \
        "the echo holds other samples than the test's"
    received = [index[s] for s in stamps]
    print(f"{len(received)} of {N} displacement messages received by the monitor")
    assert len(received) > 0.9 * N

    for i, ch in enumerate(CHANNELS):
        x, y, t = _echo_pairs(echo.items, i)
        batch = _assert_online_equals_batch(metrics[ch].items, x, y, t, min_loops=8)
        for r in batch:  # the ellipse: the lag and M of the channel's own signal
            assert r.lag_deg == pytest.approx(LAGS[ch], abs=0.3)
            want = 4 / np.pi * GAINS[ch] * math.sin(math.radians(LAGS[ch]))
            assert r.M == pytest.approx(want, rel=0.01)
        if ch != "y":  # every received sample, the clean signal
            assert [index[s] for s in t] == received
            assert np.array_equal(y, [_out(k, ch) for k in received])

    # y's NaNs are y's alone
    y_nans = sum(1 for k in received if k % Y_NAN_EVERY == 3)
    assert y_nans > 30
    name = "multi_monitor: channel {}"
    assert _count(diags, name.format("y"), "Non-finite outputs") == y_nans
    assert _count(diags, name.format("x"), "Non-finite outputs") == 0
    assert _count(diags, name.format("z"), "Non-finite outputs") == 0
    history = {(n, lv) for n, lv, _ in diags.history}
    assert (name.format("y"), "WARN") in history
    assert (name.format("x"), "WARN") not in history
    # z's NaN input: refused for z (its previous input in force), x took the message
    xs_echo = dict(echo.items)
    got = xs_echo.get(_ns(Z_NAN_INPUT))
    if got is not None:
        z_received = got[0] == _ref(Z_NAN_INPUT)  # x's input in force is that message's
        assert _count(diags, name.format("z"), "Non-finite inputs") == int(z_received)
        if z_received:
            assert got[4] == _ref(Z_NAN_INPUT - 1)
    assert _count(diags, name.format("x"), "Non-finite inputs") == 0
    assert _count(diags, name.format("y"), "Non-finite inputs") == 0
    # wrong lengths: refused whole, counted
    key = "output (/mmon/displacement) of the wrong length or unreadable"
    assert 1 <= _count(diags, "multi_monitor: messages", key) <= len(SHORT_OUTPUTS)
    assert _count(diags, "multi_monitor: messages",
                  "input (/mmon/setpoint_stamped) of the wrong length or unreadable") <= 1


def _check_synthetic_bag(bag, ns_, echo, metrics) -> None:
    """The bag of the synthetic run, analyzed per channel: the monitor's pairs exactly, every
    monitor loop reproduced (a lossless reliable recording)."""
    with BagReader(bag) as reader:
        assert reader.topics[f"{ns_}/displacement"].count == N + len(SHORT_OUTPUTS)
    res = analyze_channels(bag)
    assert res.channels == list(CHANNELS)  # from the metrics topics
    assert res.refused == {f"{ns_}/setpoint_stamped": 1, f"{ns_}/displacement": 2}
    for i, ch in enumerate(CHANNELS):
        a = res.per_channel[ch]
        mx, my, mt = _echo_pairs(echo, i)
        if np.array_equal(mt, a.t_ns):  # the monitor received every message too
            assert np.array_equal(mx, a.u) and np.array_equal(my, a.y)
            assert a.monitor.matched == a.monitor.published == len(metrics[ch].items)
            assert len(a.loops) >= len(metrics[ch].items)
        else:  # a best-effort sample lost on the way to the monitor: the loops around differ
            print(f"{ch}: the monitor lost {a.t_ns.size - mt.size} samples")
            assert a.monitor.matched >= 1, a.monitor.line()
        assert a.monitor.max_rel_diff <= 1e-9


# ------------------------------------------------------------ record + analyze
def _params_file(tmp_path) -> str:
    # 500 Hz, not the default 1 kHz: less load on a shared 2-core machine
    lines = ["/**/multi_actuator:", "  ros__parameters:", '    channels: ["x", "y", "z"]',
             "    rate_hz: 500.0", '    "x": {preset: piezo}',
             '    "y": {preset: piezo, gain: 1.3, weights_seed: 1}',
             '    "z": {preset: piezo, gain: 0.8, weights_seed: 2}',
             "/**/multi_controller:", "  ros__parameters:", '    channels: ["x", "y", "z"]',
             "    rate_hz: 500.0",
             '    "x": {mode: fixed, angle_deg: 3.0}',
             '    "y": {mode: gain_only, loop_gain: 10.0}',
             '    "z": {mode: fixed, angle_deg: 2.0}',
             "/**/multi_monitor:", "  ros__parameters:", '    channels: ["x", "y", "z"]',
             "    publish_samples: true", "    sample_rate_hz: 500.0"]
    path = tmp_path / "three_axes.yaml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


TOPICS = ["/setpoint_stamped", "/displacement", "/x/hysteresis_metrics",
          "/y/hysteresis_metrics", "/z/hysteresis_metrics", "/diagnostics"]


@pytest.mark.timeout(400)
def test_record_and_analyze_a_multichannel_run(spawn_node, tmp_path):
    path = _params_file(tmp_path)
    for name in ("multi_actuator", "multi_controller", "multi_monitor"):
        spawn_node(name, "--params-file", path)
    bag = tmp_path / "run"
    log = tmp_path / "record.log"
    child = None
    with RosProbe("test_multi_monitor_run") as probe:
        try:
            diags = probe.diagnostics()
            echo = probe.record(ChannelValues, "/multi_monitor/samples", SAMPLES_QOS,
                                lambda m: (stamp_to_ns(m.header.stamp), tuple(m.values)))
            metrics = {ch: probe.record(HysteresisMetrics, f"/{ch}/hysteresis_metrics",
                                        METRICS_QOS) for ch in CHANNELS}
            sp = probe.publisher(ChannelValues, "setpoint_stamped", SETPOINT_STREAM_QOS)
            t_sp = [0.0]

            def publish_setpoint():  # a 1 Hz sine, amplitude 0.5, at 100 Hz, 20 ms ahead
                now = time.monotonic()
                if now - t_sp[0] >= 0.01:
                    t_sp[0] = now
                    ns = probe.node.get_clock().now().nanoseconds + 20_000_000
                    r = 0.5 * math.sin(2 * math.pi * 1.0 * ns * 1e-9)
                    sp.publish(_msg(ns, [r, 0.8 * r, -r]))

            def until(cond):
                def step():
                    publish_setpoint()
                    probe.spin_for(0.002)
                    return cond()
                return step
            probe.wait_for(until(lambda: all(diags.level(f"{n}: channel z") is not None
                                             for n in ("multi_actuator", "multi_controller",
                                                       "multi_monitor"))
                                 and all(len(metrics[c]) >= 1 for c in CHANNELS)),
                           START_S, "the three nodes up, a first loop per channel")
            child = _cli("record", str(bag), "--topics", *TOPICS, log=log)
            probe.wait_for(until(lambda: all(f"subscribed to {t} " in log.read_text()
                                             for t in TOPICS)), 60.0, "the recorder subscribed")
            n0 = {c: len(metrics[c]) for c in CHANNELS}
            probe.wait_for(until(lambda: all(len(metrics[c]) >= n0[c] + 5 for c in CHANNELS)),
                           120.0, "5 more loops per channel")
            assert _stop(child) == 0, log.read_text()
            child = None
        finally:
            if child is not None:
                _stop(child)
        # the command line: every channel, JSON and plots per channel
        out, plots = tmp_path / "run.json", tmp_path / "plots"
        assert analyze_main([str(bag), "-q", "--sample-rate-hz", "500", "--json", str(out),
                             "--plots", str(plots)]) == 0
        doc = json.loads(out.read_text())
        assert doc["channels"] == list(CHANNELS)
        assert (doc["input"], doc["output"]) == ("/setpoint_stamped", "/displacement")
        for ch in CHANNELS:
            assert len(doc["per_channel"][ch]["loops"]) >= 3
            assert (plots / ch / "loops.png").is_file()
        res = analyze_channels(bag, sample_rate_hz=500.0)
        with BagReader(bag) as reader:
            recorded = {}
            for ch in CHANNELS:
                mdec = reader.decoder(f"/{ch}/hysteresis_metrics")
                recorded[ch] = [mdec(d) for _, _, d in
                                reader.messages([f"/{ch}/hysteresis_metrics"])]
        shared = []  # per channel, the monitor loops whose samples the bag holds all of
        for i, ch in enumerate(CHANNELS):
            a = res.per_channel[ch]
            mx, my, mt = _echo_pairs(echo.items, i)  # the monitor's pairs
            check = a.monitor
            assert check is not None and check.published == len(recorded[ch]) >= 3, ch
            assert check.max_rel_diff <= 1e-9
            matched = {i for i, _ in check.pairs}
            whole = []
            for m in recorded[ch]:
                # the samples a loop reads: from 65 samples before its start to the one that
                # closed it (its stamp); 0.2 s covers the 65 at 500 Hz
                end = stamp_to_ns(m.header.stamp)
                lo = end - int((m.period_s + 0.2) * 1e9)
                on = (mt >= lo) & (mt <= end)
                got = (a.t_ns >= lo) & (a.t_ns <= end)
                # the same pairs (stamp, input in force, output) on both sides, from before
                # the loop's window on (the bag's first pairs wait for a recorded input)
                if (a.t_ns.size and a.t_ns[0] < lo and np.array_equal(mt[on], a.t_ns[got])
                        and np.array_equal(mx[on], a.u[got])
                        and np.array_equal(my[on], a.y[got])):
                    whole.append(m.loop_index)
                    assert m.loop_index in matched, (ch, m.loop_index, check.line())
            shared.append(f"{ch}: {len(whole)} of {len(recorded[ch])} loops wholly in the "
                          f"bag, {check.matched} reproduced")
        # on a loaded machine the best-effort displacement loses samples on either side: a
        # loop with a loss on one side cannot be reproduced; every other one is
        print(f"{res.per_channel['x'].u.size} x samples in the bag, {len(echo)} at the "
              "monitor; " + "; ".join(shared))
