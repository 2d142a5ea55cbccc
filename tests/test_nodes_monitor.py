"""The monitor node over real DDS: online L and M equal the batch measures.

Properties checked
------------------
* the monitor's online loop measures (``hysteresis_metrics``, from
  :class:`~phaser_ros.core.measures.LoopMeasureAccumulator`) equal
  :func:`phaser_ros.core.measures.loop_measures` run on exactly the samples
  the monitor consumed (echoed on ``~/samples``, reliable keep-all; the echo
  is checked gapless; samples timed by their stamps, as the monitor does), for
  every field, to 1e-12 relative -- for a synthetic
  ``controller_state`` stream published by the test (the piezo preset driven
  by a sine) and for the real closed loop (actuator, controller, setpoint;
  the setpoint node in its ``stamped`` mode, so the sine reaches the
  controller only on ``setpoint_stamped`` -- it publishes no ``setpoint``);
* each ``hysteresis_metrics`` message is stamped with the stamp of the sample
  that closed its loop (the inputs' time base, not the monitor's clock);
* the monitor publishes ``/diagnostics`` statuses ``"monitor: <check>"``;
  its ``input`` check is STALE once the stream stops.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from geometry_msgs.msg import PointStamped  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from msg_defs.msg import ControllerState, HysteresisMetrics  # noqa: E402
from phaser_ros.core.measures import loop_measures  # noqa: E402
from phaser_ros.core.transducer import make_transducer  # noqa: E402
from phaser_ros.ros.qos import METRICS_QOS, SAMPLES_QOS, STATE_QOS  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402

START_S = 90.0  # node start-up on a loaded 2-core machine (imports, discovery)
FS = 1000.0
REL = 1e-12


@pytest.fixture
def probe():
    p = RosProbe("test_monitor_probe")
    yield p
    p.close()


def _since_last_reset(items, index):
    """The items from the last one whose index is 0 (the monitor's last reset) on."""
    starts = [i for i, it in enumerate(items) if index(it) == 0]
    return items[starts[-1]:] if starts else []


def _assert_online_equals_batch(samples, metrics, min_loops: int) -> None:
    echo = _since_last_reset(samples.items, lambda p: int(p.point.z))
    idx = [int(p.point.z) for p in echo]
    assert idx and idx == list(range(len(idx))), \
        "the sample echo has gaps: comparison not exact"
    x = np.array([p.point.x for p in echo])
    y = np.array([p.point.y for p in echo])
    ns = [p.header.stamp.sec * 1_000_000_000 + p.header.stamp.nanosec for p in echo]
    t = np.array([(v - ns[0]) * 1e-9 for v in ns])  # the monitor's use_stamps timing
    batch = loop_measures(x, y, FS, t_s=t)
    online = _since_last_reset(metrics.items, lambda m: m.loop_index)
    assert len(online) >= min_loops
    # every loop the monitor reported closed within the echoed samples
    assert len(batch) >= len(online)
    for m, b in zip(online, batch):
        assert m.loop_index == b.index
        for got, want in ((m.arc_length, b.L), (m.average_measure, b.M),
                          (m.average_measure_normalized, b.M_normalized),
                          (m.amplitude, b.amplitude), (m.output_peak_to_peak, b.output_pp),
                          (m.period_s, b.period_s), (m.lag_deg, b.lag_deg)):
            # NaN where the loop has no defined value (e.g. the lag of a start-up loop):
            # online and batch must agree on that too
            assert got == pytest.approx(want, rel=REL, abs=REL, nan_ok=True), \
                (m.loop_index, got, want)


def _wait_matched(probe, samples, metrics, pub=None) -> None:
    probe.client.wait_for_service(Trigger, "/monitor/reset", START_S)
    probe.wait_for(lambda: samples.subscription.get_publisher_count() > 0
                   and metrics.subscription.get_publisher_count() > 0
                   and (pub is None or pub.get_subscription_count() > 0),
                   START_S, "the monitor's topics to match")
    ok, msg = probe.client.trigger("/monitor/reset")
    assert ok, msg


def test_online_measures_equal_batch_on_synthetic_stream(spawn_node, probe):
    metrics = probe.record(HysteresisMetrics, "hysteresis_metrics", METRICS_QOS)
    samples = probe.record(PointStamped, "/monitor/samples", SAMPLES_QOS)
    diags = probe.diagnostics()
    pub = probe.publisher(ControllerState, "controller_state", STATE_QOS)
    spawn_node("monitor", params={"publish_samples": True})
    _wait_matched(probe, samples, metrics, pub)

    plant = make_transducer("piezo")
    f_hz, amp, n = 5.0, 2.0, 1400  # 200 samples per loop: 6 loops after the first rise
    msg = ControllerState(mode="synthetic")
    for k in range(n):
        r = -amp * math.cos(2.0 * math.pi * f_hz * k / FS)  # starts at a minimum
        msg.reference = r
        msg.feedback = plant.step(r / 1.1)
        msg.cycle = k
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(1_000_000_000 + k * 1_000_000,
                                                                1_000_000_000)
        pub.publish(msg)
        if k % 20 == 19:
            probe.spin_for(0.01)  # pace the stream (~1 kHz) and serve the echo
    probe.wait_for(lambda: len(metrics) >= 6, 20.0, "6 loops from the monitor")
    probe.wait_for(lambda: len(samples) >= n - 50 and samples.items[-1].point.z >= n - 100,
                   20.0, "the sample echo")
    probe.spin_for(0.3)
    _assert_online_equals_batch(samples, metrics, min_loops=6)
    # each metrics message carries the stamp of the sample that closed its loop: the
    # stream's time base (year 2001 here), not the monitor's clock
    echoed = {(p.header.stamp.sec, p.header.stamp.nanosec) for p in samples.items}
    for m in metrics.items:
        assert (m.header.stamp.sec, m.header.stamp.nanosec) in echoed, m.header.stamp
    # the measured loop is the piezo's: a small positive lag, M > 0
    assert all(0.0 < m.lag_deg < 10.0 and m.average_measure > 0.0 for m in metrics.items)

    probe.wait_for(lambda: diags.level("monitor: input") == "STALE", 10.0,
                   "input STALE after the stream stopped")
    for check in ("hysteresis", "controller loop rate", "input", "setpoints"):
        assert f"monitor: {check}" in diags.latest


def test_online_measures_equal_batch_in_closed_loop(spawn_node, probe):
    metrics = probe.record(HysteresisMetrics, "hysteresis_metrics", METRICS_QOS)
    samples = probe.record(PointStamped, "/monitor/samples", SAMPLES_QOS)
    spawn_node("monitor", params={"publish_samples": True})
    spawn_node("actuator")
    spawn_node("controller", params={"mode": "fixed"})
    spawn_node("setpoint", params={"kind": "sine", "amplitude": 2.0, "frequency_hz": 4.0,
                                   "start_signal": False, "stamped": True})
    _wait_matched(probe, samples, metrics)
    probe.client.wait_for_service(Trigger, "/setpoint/start", START_S)
    probe.wait_for(lambda: probe.node.count_publishers("/setpoint_stamped") == 1, START_S,
                   "the setpoint node's setpoint_stamped publisher")
    assert probe.node.count_publishers("/setpoint") == 0
    ok, msg = probe.client.trigger("/monitor/reset")
    assert ok, msg
    ok, msg = probe.client.trigger("/setpoint/start")
    assert ok, msg
    probe.wait_for(lambda: len(metrics) >= 5, 30.0, "5 loops from the monitor")
    ok, msg = probe.client.trigger("/setpoint/stop")
    assert ok, msg
    n_metrics = len(metrics)
    probe.spin_for(0.5)  # the echo of the last samples
    del metrics.items[n_metrics:]
    _assert_online_equals_batch(samples, metrics, min_loops=5)
    assert all(m.input_topic == "/controller_state.reference" and
               m.output_topic == "/controller_state.feedback" for m in metrics.items)
