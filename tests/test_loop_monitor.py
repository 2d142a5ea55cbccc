"""The monitors' shared core and ``phaser-ros analyze`` of multi-channel bags (no DDS).

Properties checked
------------------
* :class:`~phaser_ros.core.loop_monitor.StampedLoopMeasures` fed sample by
  sample (jittered ns stamps, non-finite and out-of-order samples among
  them) reports the loops :func:`~phaser_ros.core.measures.loop_measures`
  finds on the accepted samples (``t_s`` = stamps since the first), every
  field to 1e-12 relative; the refusals are counted, never pushed;
* :class:`~phaser_ros.core.loop_monitor.ChannelInputs`: an input stamped
  ahead waits for its instant; a non-finite value is that channel's refusal
  (its previous input stays in force, the other channels take theirs); late
  and overflowing messages and a wrong length are refused;
* ``analyze`` of a multi-channel bag (``setpoint_stamped`` at 100 Hz stamped
  ahead, ``displacement`` at 1 kHz, three ellipses of known lag): per
  channel, the pairs are the held reference and the output (checked against
  an independent computation), L, M and lag equal ``loop_measures`` on them
  to 1e-12, the lag is the ellipse's less the hold's delay (0.5 deg) and M
  equals ``(4/pi) B sin(lag)`` to 1 %; NaN displacements of
  channel y are y's refusals only (x and z: every sample); messages of the
  wrong length are refused and counted; the bag's multi_monitor metrics
  (computed by the streaming core) are all reproduced and give the channel
  names; the command line writes JSON and plots per channel;
* a single-channel bag (``tests/data/sample_bag``) still reads exactly as
  before (the single-channel tests in test_bag_analyze.py check its numbers).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import REPO
from phaser_ros.bag import analyze
from phaser_ros.bag.io import BagReader, BagWriter, make_typestore
from phaser_ros.core.loop_monitor import ChannelInputs, StampedLoopMeasures
from phaser_ros.core.measures import loop_measures

REL = 1e-12
FIELDS = ("L", "M", "M_normalized", "amplitude", "output_pp", "period_s", "lag_deg")
SAMPLE_BAG = REPO / "tests" / "data" / "sample_bag"


def _assert_same_loops(online, batch) -> None:
    assert len(online) == len(batch) > 0
    for a, b in zip(online, batch):
        assert (a.index, a.start, a.turn, a.end) == (b.index, b.start, b.turn, b.end)
        for name in FIELDS:
            assert getattr(a, name) == pytest.approx(getattr(b, name), rel=REL, abs=REL,
                                                     nan_ok=True), name


# ------------------------------------------------------------------ the core
def test_stamped_measures_equal_the_batch_on_the_accepted_samples():
    rng = np.random.default_rng(3)
    n = 4000
    ns = 10**18 + np.cumsum(rng.integers(700_000, 1_300_000, n))  # 1 kHz +- 30 %
    t = (ns - ns[0]) * 1e-9
    x = np.sin(2 * np.pi * 2.0 * t)
    y = 0.8 * np.sin(2 * np.pi * 2.0 * t - np.radians(12.0))
    x[100], y[205], x[333] = math.nan, math.inf, -math.inf  # refused: non-finite
    stamps = ns.tolist()
    stamps[500] = stamps[499]  # refused: not after the previous accepted one
    stamps[800] = stamps[790]
    m = StampedLoopMeasures(1000.0)
    online = [r for k in range(n) if (r := m.push(float(x[k]), float(y[k]), stamps[k])[1])]
    keep = np.ones(n, dtype=bool)
    keep[[100, 205, 333, 500, 800]] = False
    assert (m.accepted, m.nonfinite, m.out_of_order) == (n - 5, 3, 2)
    kept_ns = np.asarray(stamps)[keep]
    batch = loop_measures(x[keep], y[keep], 1000.0, t_s=(kept_ns - kept_ns[0]) * 1e-9)
    _assert_same_loops(online, batch)
    # reset: index 0 and time 0 at the next sample, counters kept
    m.reset()
    assert m.count == 0 and m.push(0.0, 0.0, 5)[0] and m.accepted == n - 4


def test_stamped_measures_without_stamps_time_by_index():
    """use_stamps false: sample k at k / fs_hz whatever its stamp (a stamp going back is
    not refused), as LoopMeasureAccumulator without times."""
    k = np.arange(1200)
    x = np.sin(2 * np.pi * k / 200.0)
    y = 0.5 * np.sin(2 * np.pi * k / 200.0 - 0.3)
    m = StampedLoopMeasures(1000.0, use_stamps=False)
    stamps = [int(v) for v in (k * 1_000_000)[::-1]]  # decreasing: ignored
    online = [r for i in range(k.size) if (r := m.push(float(x[i]), float(y[i]), stamps[i])[1])]
    assert m.out_of_order == 0
    _assert_same_loops(online, loop_measures(x, y, 1000.0))


def test_channel_inputs_in_force_per_channel():
    inp = ChannelInputs(3, max_pending=3)
    assert inp.at(0) == [math.nan] * 3 or all(math.isnan(v) for v in inp.at(0))
    assert inp.add(100, [1.0, 2.0, 3.0])
    assert inp.add(300, [4.0, math.nan, 6.0])  # ahead of the next outputs
    assert inp.at(99) != inp.at(99) or all(math.isnan(v) for v in inp.at(99))
    assert inp.at(100) == [1.0, 2.0, 3.0]
    assert inp.at(299) == [1.0, 2.0, 3.0]  # 300 not due yet
    assert inp.at(300) == [4.0, 2.0, 6.0]  # y's NaN refused: its 2.0 stays in force
    assert inp.nonfinite == [0, 1, 0]
    assert not inp.add(250, [0.0, 0.0, 0.0]) and inp.late == 1  # before one in force
    for k in range(3):
        assert inp.add(1000 + k, [0.0, 0.0, 0.0])
    assert not inp.add(2000, [0.0, 0.0, 0.0]) and inp.overflow == 1
    with pytest.raises(ValueError, match="2 values for 3 channels"):
        inp.add(3000, [1.0, 2.0])
    with pytest.raises(ValueError, match="n >= 1"):
        ChannelInputs(0)


# -------------------------------------------------------------- a multi-channel bag
T0_NS = 1_767_225_600_000_000_000
FS = 1000.0
F_HZ = 2.0
LAGS = {"x": 5.0, "y": 10.0, "z": 20.0}
GAINS = {"x": 1.0, "y": 1.3, "z": 0.8}
Y_NAN_EVERY = 97  # displacement messages with y = NaN
AHEAD_NS = 20_000_000  # the setpoints are published 20 ms ahead of their instant


def _reference(t):
    return -np.cos(2 * np.pi * F_HZ * t)  # starts at its minimum


def _write_multichannel_bag(path, seconds: float = 2.6, metrics: bool = True):
    """setpoint_stamped (100 Hz, ahead) and displacement (1 kHz) of three channels; the
    multi_monitor's metrics computed by the streaming core (its rule) when ``metrics``."""
    store = make_typestore()
    T = store.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    CV, HM = T["msg_defs/msg/ChannelValues"], T["msg_defs/msg/HysteresisMetrics"]
    ser = store.serialize_cdr
    chans = list(LAGS)

    def hdr(ns):
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="")

    w = BagWriter(path, "mcap", typestore=store)
    w.add_topic("/setpoint_stamped", "msg_defs/msg/ChannelValues")
    w.add_topic("/displacement", "msg_defs/msg/ChannelValues")
    if metrics:
        for c in chans:
            w.add_topic(f"/{c}/hysteresis_metrics", "msg_defs/msg/HysteresisMetrics")
    inputs = ChannelInputs(3)
    meas = [StampedLoopMeasures(FS) for _ in chans]
    n = int(seconds * FS)
    published = 0
    for k in range(n):
        ns = T0_NS + k * 1_000_000
        if k % 10 == 0:  # the setpoint for 20 ms later, sent now
            sns = ns + AHEAD_NS
            r = _reference((sns - T0_NS) * 1e-9)
            vals = [float(r)] * 3
            data = ser(CV(header=hdr(sns), values=np.array(vals)), "msg_defs/msg/ChannelValues")
            w.write("/setpoint_stamped", ns, data)
            inputs.add(sns, vals)
        t = (ns - T0_NS) * 1e-9
        ys = [GAINS[c] * float(-np.cos(2 * np.pi * F_HZ * t - np.radians(LAGS[c])))
              for c in chans]
        if k % Y_NAN_EVERY == 5:
            ys[1] = math.nan
        w.write("/displacement", ns + 100_000,
                ser(CV(header=hdr(ns), values=np.array(ys)), "msg_defs/msg/ChannelValues"))
        if k == 777:  # a message of the wrong length: refused whole
            w.write("/displacement", ns + 200_000,
                    ser(CV(header=hdr(ns + 1), values=np.array([0.0, 0.0])),
                        "msg_defs/msg/ChannelValues"))
        xs = inputs.at(ns)
        for i, c in enumerate(chans):
            if math.isnan(xs[i]):
                continue
            ok, res = meas[i].push(xs[i], ys[i], ns)
            if res is not None and metrics:
                m = HM(header=hdr(ns), loop_index=res.index, arc_length=res.L,
                       average_measure=res.M, average_measure_normalized=res.M_normalized,
                       amplitude=res.amplitude, output_peak_to_peak=res.output_pp,
                       period_s=res.period_s, lag_deg=res.lag_deg,
                       input_topic=f"/setpoint_stamped.values[{i}]",
                       output_topic=f"/displacement.values[{i}]")
                w.write(f"/{c}/hysteresis_metrics", ns + 300_000,
                        ser(m, "msg_defs/msg/HysteresisMetrics"))
                published += 1
    w.close()
    return published


@pytest.fixture(scope="module")
def multi_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("multi") / "bag"
    published = _write_multichannel_bag(path)
    return path, published


def test_multichannel_bag_per_channel_equals_the_single_channel_measures(multi_bag):
    path, published = multi_bag
    res = analyze.analyze_channels(path)
    assert (res.input, res.output) == ("/setpoint_stamped", "/displacement")
    assert res.channels == ["x", "y", "z"]  # from the metrics topics
    assert res.refused == {"/setpoint_stamped": 0, "/displacement": 1}
    n = int(2.6 * FS)
    for i, name in enumerate(res.channels):
        a = res.per_channel[name]
        assert str(a.input) == f"/setpoint_stamped.values[{i}]"
        # the pairs: from the first setpoint's instant on, the held reference (100 Hz)
        ns = a.t_ns
        k = (ns - T0_NS) // 1_000_000
        assert k[0] == AHEAD_NS // 1_000_000
        held = _reference((k // 10) * 10 * 1_000_000 * 1e-9)  # the bag's own arithmetic
        assert np.array_equal(a.u, held)
        nans = int(np.sum((np.arange(k[0], n) % Y_NAN_EVERY) == 5))
        assert a.u.size == n - k[0] - (nans if name == "y" else 0)
        # the single-channel measures of those samples, to 1e-12
        batch = loop_measures(a.u, a.y, FS, t_s=(ns - ns[0]) * 1e-9)
        _assert_same_loops(a.loops, batch)
        assert len(a.loops) >= 3
        # the ellipse: the output lags the held input by its lag less the hold's delay
        # (half the 10 ms hold: 3.6 deg at 2 Hz), and M = (4/pi) B sin(lag)
        for r in a.loops:
            assert r.lag_deg == pytest.approx(LAGS[name] - 360.0 * F_HZ * 0.005, abs=0.5)
            assert r.M == pytest.approx(4 / np.pi * GAINS[name] * np.sin(np.radians(r.lag_deg)),
                                        rel=0.01)
        # every monitor loop of this channel reproduced
        assert a.monitor is not None and a.monitor.unexplained == [], a.monitor.line()
        assert a.monitor.matched == len(a.loops)
    assert sum(x.monitor.matched for x in res.per_channel.values()) == published


def test_a_faulty_channel_leaves_the_others_measures_intact(tmp_path, multi_bag):
    """x's and z's loops are the same with and without y's NaNs (and y's own are y's)."""
    path, _ = multi_bag
    res = analyze.analyze_channels(path)
    x, z = res.per_channel["x"], res.per_channel["z"]
    u = _reference(((x.t_ns - T0_NS) // 10_000_000) * 10_000_000 * 1e-9)
    t = (x.t_ns - x.t_ns[0]) * 1e-9
    for name, a in (("x", x), ("z", z)):
        tt = (a.t_ns - T0_NS) * 1e-9
        clean = GAINS[name] * -np.cos(2 * np.pi * F_HZ * tt - np.radians(LAGS[name]))
        assert np.array_equal(a.y, clean)
        _assert_same_loops(a.loops, loop_measures(u, clean, FS, t_s=t))
    assert any("channel 1: 0 non-finite input values, " in n for n in res.notes), res.notes


def test_analyze_command_line_on_a_multichannel_bag(tmp_path, multi_bag, capsys):
    path, _ = multi_bag
    out, plots = tmp_path / "a.json", tmp_path / "plots"
    assert analyze.main([str(path), "-q", "--json", str(out), "--plots", str(plots)]) == 0
    text = capsys.readouterr().out
    assert "3 channels (x, y, z)" in text and "[y] summary: L" in text
    doc = json.loads(out.read_text())
    assert doc["channels"] == ["x", "y", "z"] and set(doc["per_channel"]) == {"x", "y", "z"}
    assert doc["per_channel"]["z"]["monitor_check"]["unmatched"] == []
    for c in "xyz":
        assert {p.name for p in (plots / c).iterdir()} == {"loops.png", "measures.png",
                                                           "signals.png"}
    # explicit topics and names; names that do not fit are one line, exit 2
    assert analyze.main([str(path), "-q", "--input", "/setpoint_stamped", "--output",
                         "/displacement", "--channels", "a", "b", "c"]) == 0
    assert "[b] summary" in capsys.readouterr().out
    assert analyze.main([str(path), "--channels", "a", "b"]) == 2
    assert "--channels names 2 channels" in capsys.readouterr().err
    assert analyze.main([str(path), "--input", "/setpoint_stamped"]) == 2
    assert "name both --input and --output" in capsys.readouterr().err
    assert analyze.main([str(path), "--input", "/displacement", "--output",
                         "/x/hysteresis_metrics.arc_length"]) == 2
    assert "pairs only with another ChannelValues" in capsys.readouterr().err


def test_multichannel_bag_without_metrics_names_channels_by_index(tmp_path):
    path = tmp_path / "bag"
    _write_multichannel_bag(path, seconds=1.6, metrics=False)
    res = analyze.analyze_channels(path)
    assert res.channels == ["0", "1", "2"]
    assert all(a.monitor is None and len(a.loops) >= 2 for a in res.per_channel.values())


def test_single_channel_sample_bag_reads_as_before(capsys):
    """The sample bag is not multi-channel: the single-channel analysis, its monitor check."""
    with BagReader(SAMPLE_BAG) as reader:
        assert analyze.multichannel_pair(reader) is None
    assert analyze.main([str(SAMPLE_BAG), "-q"]) == 0
    out = capsys.readouterr().out
    assert "/controller_state.reference -> /controller_state.feedback" in out
    assert "monitor check: 4/4 loops of /hysteresis_metrics reproduced" in out
