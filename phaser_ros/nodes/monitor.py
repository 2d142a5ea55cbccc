"""Hysteresis monitor: online loop measures L and M, and health diagnostics.

Segments the loops (input max -> min -> max) of an input/output pair and
computes the paper's arc-length measure L and average measure M online with
:class:`phaser_ros.core.measures.LoopMeasureAccumulator`, publishing one
``msg_defs/HysteresisMetrics`` per closed loop on ``hysteresis_metrics``
(reliable). Default pair: ``reference`` vs ``feedback`` of
``controller_state`` (one ``msg_defs/ControllerState`` per control cycle,
subscribed best effort: a reliable 1 kHz reader costs the controller ~6 % of
a core in acknowledgements; a lost sample is a gap in ``cycle``, counted as
"Cycles not received (gaps)"). Samples are timed by their header stamps
(``use_stamps``; seconds since the first sample after a reset), so a dropped
message or a skipped controller cycle does not distort the loop's time
fractions. Any other pair: ``input_topic``/``output_topic`` with
``input_type``/``output_type`` ``ControllerState`` (field ``*_field``),
``StampedScalar`` or ``Float64``; with two different topics each output
sample is paired with the latest input sample.

Publishes ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``), status
names ``"<node>: <check>"``: ``hysteresis`` (M normalized by the output
peak-to-peak against ``m_warn``/``m_error``), ``controller loop rate``
(the controller's cycle counter over its stamps, immune to dropped
messages; overruns; WARN/ERROR off by ``rate_warn_fraction`` /
``rate_error_fraction``), ``input`` (STALE after ``stale_timeout_s``
without samples), ``setpoints`` (WARN while the controller's
``rejected_setpoints`` grows). ``~/reset`` (``std_srvs/Trigger``) restarts
the loop count. With ``publish_samples`` the node echoes every sample it fed
to the accumulator on ``~/samples`` (``geometry_msgs/PointStamped``: x =
input, y = output, z = sample index since reset, stamp = the sample's
stamp), reliable keep-all, so the
online measures can be checked against the batch
:func:`phaser_ros.core.measures.loop_measures` on exactly those samples.

Time stamps: each ``hysteresis_metrics`` message carries the stamp of the
sample at which its loop was found closed, i.e. the time base of the inputs
(the host clock of the live loop nodes, or the recorded stamps of a replayed
bag, whatever ``use_sim_time`` says), so metrics and the samples they measure
never mix two clocks. ``Float64`` inputs (no header) are timed by their
arrival on the host clock.

Managed node (docs/lifecycle.md): ``configure`` checks the thresholds and
subscribes; only while *active* are samples measured and
``hysteresis_metrics`` / ``~/samples`` (lifecycle publishers) published;
``/diagnostics`` runs in every state. ``autostart`` (default true) walks it
to active at start.
"""

from __future__ import annotations

import math
import sys

from geometry_msgs.msg import PointStamped
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from msg_defs.msg import ControllerState, HysteresisMetrics, StampedScalar
from phaser_ros.core.loop_monitor import StampedLoopMeasures
from phaser_ros.ros.base import AUTOSTART, PhaserNode, monotonic
from phaser_ros.ros.diagnostics import (
    CounterCheck,
    LoopTimingCheck,
    StalenessCheck,
    ThresholdCheck,
)
from phaser_ros.ros.params import LiveParameters, ParamSpec
from phaser_ros.ros.qos import METRICS_QOS, PAIR_QOS, SAMPLES_QOS, STATE_READER_QOS
from phaser_ros.ros.runtime import now_ns, run_node
from phaser_ros.ros.stamps import set_stamp, stamp_to_ns

__all__ = ["MonitorNode", "PARAMETERS", "main"]

TYPES = ("ControllerState", "StampedScalar", "Float64")
STATE_FIELDS = ("reference", "feedback", "error", "output", "phaser_angle_deg", "magnitude")

PARAMETERS = (
    ParamSpec("input_topic", "controller_state", "topic of the input signal (defines the loops)",
              read_only=True),
    ParamSpec("input_type", "ControllerState", "message type of input_topic", choices=TYPES,
              read_only=True),
    ParamSpec("input_field", "reference", "ControllerState field used as input",
              choices=STATE_FIELDS, read_only=True),
    ParamSpec("output_topic", "controller_state", "topic of the output signal",
              read_only=True),
    ParamSpec("output_type", "ControllerState", "message type of output_topic", choices=TYPES,
              read_only=True),
    ParamSpec("output_field", "feedback", "ControllerState field used as output",
              choices=STATE_FIELDS, read_only=True),
    ParamSpec("sample_rate_hz", 1000.0, "rate of the input samples (the controller rate); "
              "without use_stamps sample k is at k/sample_rate_hz", units="Hz",
              range=(1e-3, 1e6), read_only=True),
    ParamSpec("use_stamps", True, "time the samples by their header stamps (robust to dropped "
              "messages and skipped cycles); else by their index at sample_rate_hz",
              read_only=True),
    ParamSpec("dead_band", 0.0, "reversal dead band of the loop segmentation (noise)",
              units="input units", range=(0.0, 1e6), read_only=True),
    ParamSpec("n_points", 100, "time fractions per path for M", range=(2, 100000),
              read_only=True),
    ParamSpec("max_loop_s", 120.0, "discard a loop still open after this long (bounds memory); "
              "0 = never", units="s", range=(0.0, 1e6), read_only=True),
    ParamSpec("m_warn", 0.02, "WARN when M / output peak-to-peak exceeds this "
              "(0.02 ~ an ellipse with 1.8 deg lag)", range=(0.0, 10.0),
              constraints="<= m_error"),
    ParamSpec("m_error", 0.1, "ERROR when M / output peak-to-peak exceeds this "
              "(0.1 ~ 9 deg lag)", range=(0.0, 10.0), constraints=">= m_warn"),
    ParamSpec("expected_rate_hz", 1000.0, "expected controller loop rate", units="Hz",
              range=(1e-3, 1e6)),
    ParamSpec("rate_warn_fraction", 0.05, "WARN when the controller rate is off by more than "
              "this fraction", range=(1e-6, 10.0), constraints="<= rate_error_fraction"),
    ParamSpec("rate_error_fraction", 0.5, "ERROR when the controller rate is off by more than "
              "this fraction", range=(1e-6, 10.0)),
    ParamSpec("stale_timeout_s", 1.0, "input silent longer than this is STALE", units="s",
              range=(1e-3, 3600.0)),
    ParamSpec("publish_samples", False, "echo every consumed sample on ~/samples "
              "(geometry_msgs/PointStamped; for tests and debugging)", read_only=True),
    ParamSpec("diagnostics_period_s", 1.0, "period of /diagnostics reports", units="s",
              range=(0.05, 60.0), read_only=True),
    AUTOSTART,
)


def _check(values: dict, changed: set):
    if values["m_warn"] > values["m_error"]:
        raise ValueError(f"m_warn {values['m_warn']!r} must be <= m_error {values['m_error']!r}")
    if values["rate_warn_fraction"] > values["rate_error_fraction"]:
        raise ValueError(f"rate_warn_fraction {values['rate_warn_fraction']!r} must be <= "
                         f"rate_error_fraction {values['rate_error_fraction']!r}")
    return None


class MonitorNode(PhaserNode):
    """The hysteresis monitor (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("monitor", **kwargs)
        self.params = LiveParameters(self, PARAMETERS, build=_check, apply=self._apply,
                                     build_initial=False)
        p = self.params.values
        self.acc = None
        self._active = False  # lifecycle active: samples fed to the accumulator
        self._subs = []
        self.metrics_pub = self.samples_pub = None
        self.rate = self.setpoints = None
        self.samples = 0
        self.loops = 0
        self.dropped_cycles = 0
        self.bad_samples = 0
        self._last_state = None
        self.start_diagnostics(p["diagnostics_period_s"])
        self.autostart()
        # after autostart: a client that waits for this service finds the node active
        self.create_service(Trigger, "~/reset", self._on_reset)

    # ---------------------------------------------------------------- lifecycle
    def configure_node(self) -> None:
        self.params.build_all()  # the cross-checks (m_warn <= m_error, ...)
        p = self.params.values
        self.acc = StampedLoopMeasures(
            p["sample_rate_hz"], dead_band=p["dead_band"], n_points=p["n_points"],
            max_loop_s=p["max_loop_s"] if p["max_loop_s"] > 0 else None,
            use_stamps=p["use_stamps"])
        in_topic, out_topic = p["input_topic"], p["output_topic"]
        self.input_name = self._resolve(in_topic, p["input_type"], p["input_field"])
        self.output_name = self._resolve(out_topic, p["output_type"], p["output_field"])
        self._last_cycle = None
        self._last_state = None
        self._x = math.nan
        self._metrics = HysteresisMetrics(input_topic=self.input_name,
                                          output_topic=self.output_name)
        # publishers and subscriptions: created at the first configure and kept (the events
        # executor must not see entities destroyed under it, rclpy 7.1); silent or ignored
        # unless active
        first = self.metrics_pub is None
        if first:
            self.metrics_pub = self.create_lifecycle_publisher(HysteresisMetrics,
                                                               "hysteresis_metrics", METRICS_QOS)
        if p["publish_samples"] and self.samples_pub is None:
            self.samples_pub = self.create_lifecycle_publisher(PointStamped, "~/samples",
                                                               SAMPLES_QOS)
            self._point = PointStamped()

        self.hysteresis = self.updater.add(
            ThresholdCheck("hysteresis", p["m_warn"], p["m_error"], label="M normalized"))
        self.rate = None
        self.setpoints = None
        same = in_topic == out_topic and p["input_type"] == p["output_type"]
        if same and p["input_type"] == "ControllerState":
            if first:
                self._subs.append(self.create_subscription(ControllerState, in_topic,
                                                           self._on_state, STATE_READER_QOS))
            self.rate = self.updater.add(LoopTimingCheck(
                "controller loop rate", p["expected_rate_hz"], p["rate_warn_fraction"],
                p["rate_error_fraction"]))
            self.setpoints = self.updater.add(CounterCheck("setpoints", "rejected setpoints"))
        elif first:
            self._sub_pair(in_topic, p["input_type"], p["input_field"], self._on_input)
            self._sub_pair(out_topic, p["output_type"], p["output_field"], self._on_output)
        self.freshness = self.updater.add(
            StalenessCheck("input", p["stale_timeout_s"], what="input samples"))
        self.params.live = True
        self.get_logger().info(f"loops of {self.input_name} -> {self.output_name}")

    def activate_node(self) -> None:
        self._active = True

    def deactivate_node(self) -> None:
        self._active = False

    def release_node(self) -> None:
        self._active = False
        self.params.live = False
        self.rate = self.setpoints = None
        self.acc = None
        self.drop_node_checks()

    def lifecycle_summary(self) -> str:
        return {"active": "measuring loops, publishing hysteresis_metrics",
                "inactive": "configured, samples ignored",
                "unconfigured": "not configured"}.get(self.lifecycle_state, "")

    # ----------------------------------------------------------------- set-up
    def _resolve(self, topic: str, typ: str, field: str) -> str:
        name = self.resolve_topic_name(topic)
        return f"{name}.{field}" if typ == "ControllerState" else name

    def _sub_pair(self, topic: str, typ: str, field: str, handler) -> None:
        if typ == "ControllerState":
            sub = self.create_subscription(ControllerState, topic,
                                           lambda m: handler(getattr(m, field), _ns(m)),
                                           STATE_READER_QOS)
        elif typ == "StampedScalar":
            # best effort: matches the best-effort command/displacement publishers too
            sub = self.create_subscription(StampedScalar, topic,
                                           lambda m: handler(m.value, _ns(m)), PAIR_QOS)
        else:  # no header: time of arrival
            sub = self.create_subscription(Float64, topic, lambda m: handler(m.data, now_ns()),
                                           PAIR_QOS)
        self._subs.append(sub)

    def _apply(self, _built, values: dict, changed: set) -> None:
        self.hysteresis.set_thresholds(values["m_warn"], values["m_error"])
        if self.rate is not None:
            self.rate.expected_hz = values["expected_rate_hz"]
            self.rate.warn_fraction = values["rate_warn_fraction"]
            self.rate.error_fraction = values["rate_error_fraction"]
        self.freshness.timeout_s = values["stale_timeout_s"]

    # ------------------------------------------------------------ samples in
    def _on_state(self, msg: ControllerState) -> None:
        if not self._active:
            return
        p = self.params.values
        cycle = msg.cycle
        if self._last_cycle is not None and cycle > self._last_cycle + 1:
            self.dropped_cycles += cycle - self._last_cycle - 1
        self._last_cycle = cycle
        self._last_state = msg  # read by the diagnostics report (only the latest counts)
        st = msg.header.stamp
        self._push(getattr(msg, p["input_field"]), getattr(msg, p["output_field"]),
                   stamp_to_ns(st))

    def publish_diagnostics(self):
        """Hand the latest controller state to its checks, then report (once per
        report instead of once per 1 kHz sample)."""
        msg = self._last_state
        if msg is not None and self.rate is not None:
            st = msg.header.stamp
            self.rate.update(msg.cycle, st.sec + st.nanosec * 1e-9, msg.overruns,
                             **{"Controller mode": msg.mode,
                                "Controller latency (us)": msg.latency_us,
                                "Controller compute time (us)": msg.compute_time_us,
                                "Cycles not received (gaps)": self.dropped_cycles})
            self.setpoints.update(rejected_setpoints=msg.rejected_setpoints)
        return super().publish_diagnostics()

    def _on_input(self, x: float, ns: int) -> None:
        if self._active:
            self._x = x

    def _on_output(self, y: float, ns: int) -> None:
        if not self._active or math.isnan(self._x):
            return  # no input yet
        self._push(self._x, y, ns)

    def _push(self, x: float, y: float, ns: int) -> None:
        k = self.acc.count
        ok, result = self.acc.push(x, y, ns)  # refuses non-finite and out-of-order samples
        if not ok:
            self.bad_samples += 1
            return
        self.samples += 1
        self.freshness.touch(monotonic())
        if self.samples_pub is not None:
            pt = self._point
            pt.point.x, pt.point.y, pt.point.z = x, y, float(k)
            set_stamp(pt.header, ns)
            self.samples_pub.publish(pt)
        if result is not None:
            self._publish(result, ns)

    def _publish(self, r, ns: int) -> None:
        m = self._metrics
        # the stamp of the sample that closed the loop: the inputs' time base
        # (live: the host clock the loop nodes stamp with; replay: the bag's)
        set_stamp(m.header, ns)
        m.loop_index = r.index
        m.arc_length = r.L
        m.average_measure = r.M
        m.average_measure_normalized = r.M_normalized
        m.amplitude = r.amplitude
        m.output_peak_to_peak = r.output_pp
        m.period_s = r.period_s
        m.lag_deg = r.lag_deg
        self.metrics_pub.publish(m)
        self.loops += 1
        self.hysteresis.update(r.M_normalized, ("Loops", self.loops), ("Last L", r.L),
                               ("Last M", r.M), ("Last lag (deg)", r.lag_deg),
                               ("Last amplitude", r.amplitude))

    def _on_reset(self, request, response):
        if self.acc is None:
            response.success = False
            response.message = f"{self.lifecycle_state}: no accumulator (configure first)"
            return response
        self.acc.reset()
        self.hysteresis.reset()
        self.loops = 0
        response.success = True
        response.message = "loop accumulator reset: next sample is index 0, next loop 0"
        return response

    def shutdown(self) -> None:
        super().shutdown()
        self.get_logger().info(
            f"{self.samples} samples, {self.loops} loops since the last reset, "
            f"{self.dropped_cycles} controller cycles not received, {self.bad_samples} "
            "non-finite samples ignored")


def _ns(msg) -> int:
    st = msg.header.stamp
    return stamp_to_ns(st)



def main(args=None) -> int:
    """Run the monitor node (``ros2 run phaser_ros monitor``)."""
    return run_node("monitor", MonitorNode, args, weight=False)  # no loop: nice 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
