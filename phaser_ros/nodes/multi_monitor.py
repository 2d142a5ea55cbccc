"""Hysteresis monitor for several channels in one node: L, M and lag per channel online.

The multi-channel counterpart of :mod:`phaser_ros.nodes.monitor`, as
``multi_controller`` is of ``controller``. The ``channels`` parameter
(read-only string array, the multi-channel nodes' convention) names the
channels, in the order of the values of every ``msg_defs/ChannelValues``.
Each channel's loops (input max -> min -> max) are measured with the
single-channel monitor's own code
(:class:`phaser_ros.core.loop_monitor.StampedLoopMeasures` around
:class:`~phaser_ros.core.measures.LoopMeasureAccumulator`, the same
parameters), so a channel's L, M and lag are what ``monitor`` reports for
the same samples.

Inputs: two ``ChannelValues`` streams, ``input_topic`` (default
``setpoint_stamped``: the setpoints, stamped with the instant they apply
at) and ``output_topic`` (default ``displacement``), both subscribed best
effort, depth 100. Each output message is one sample per channel; its input
is, per channel, the input *in force at the output's stamp*
(:class:`phaser_ros.core.loop_monitor.ChannelInputs`: the newest input
message stamped at or before it; setpoints published ahead of time wait for
their instant). ``input_topic:=command_applied`` measures each plant's own
(open-loop) hysteresis: the actuator stamps it with its displacement's stamp.
Samples are timed by the output's header stamp (``use_stamps``).

Faults are per channel: a non-finite input value is refused for its channel
(its previous input stays in force) and a non-finite output value refuses
that channel's sample, each counted for that channel only; a sample stamped
not after the channel's previous one is refused and counted too. A message
whose number of values is not the number of channels is refused whole,
counted (``<node>: messages``) and logged, never truncated.

Publishes, per channel, one ``msg_defs/HysteresisMetrics`` per closed loop
on ``<channel>/hysteresis_metrics`` (reliable; ``input_topic`` /
``output_topic`` fields ``<topic>.values[<index>]``), stamped with the
stamp of the sample that closed the loop; ``/diagnostics``:
``<node>: channel <name>`` per channel (the last loop's L, M, M normalized,
lag; WARN/ERROR when M / output peak-to-peak exceeds ``m_warn`` /
``m_error`` or when samples were refused since the last report; STALE
after ``stale_timeout_s`` without a sample), ``<node>: messages``.
``~/reset`` (``std_srvs/Trigger``) restarts every channel's loop count.
With ``publish_samples`` every output message consumed is echoed on
``~/samples`` (``ChannelValues``, reliable keep-all, the output's stamp,
values ``[x_0, y_0, x_1, y_1, ...]``: each channel's input and output, NaN
for both where that channel refused the sample), so the online measures can
be checked against the batch
:func:`~phaser_ros.core.measures.loop_measures` on exactly those samples.

Managed node (docs/lifecycle.md), as ``monitor``: ``configure`` checks the
thresholds and subscribes; only while *active* are samples measured and the
metrics published; ``/diagnostics`` runs in every state.
"""

from __future__ import annotations

import math
import sys

from std_srvs.srv import Trigger

from msg_defs.msg import ChannelValues, HysteresisMetrics
from phaser_ros.core.loop_monitor import ChannelInputs, StampedLoopMeasures
from phaser_ros.ros.base import AUTOSTART, PhaserNode, monotonic
from phaser_ros.ros.channels import declare_channels, read_channel_values
from phaser_ros.ros.diagnostics import ERROR, OK, STALE, WARN, CounterCheck, FunctionCheck
from phaser_ros.ros.params import LiveParameters, ParamSpec
from phaser_ros.ros.qos import METRICS_QOS, PAIR_QOS, SAMPLES_QOS
from phaser_ros.ros.runtime import run_node
from phaser_ros.ros.stamps import set_stamp

from .monitor import PARAMETERS as _SINGLE

__all__ = ["MultiMonitorNode", "PARAMETERS", "main"]

_BY_NAME = {p.name: p for p in _SINGLE}

#: the single-channel monitor's parameters that apply here (same names, meaning, defaults)
_SHARED = ("sample_rate_hz", "use_stamps", "dead_band", "n_points", "max_loop_s", "m_warn",
           "m_error", "stale_timeout_s", "publish_samples", "diagnostics_period_s")

PARAMETERS = (
    ParamSpec("input_topic", "setpoint_stamped", "ChannelValues topic of the inputs (defines "
              "the loops); per channel the input in force at each output's stamp",
              read_only=True),
    ParamSpec("output_topic", "displacement", "ChannelValues topic of the outputs (one "
              "sample per channel per message)", read_only=True),
    *(_BY_NAME[n] for n in _SHARED),
    AUTOSTART,
)


def _check(values: dict, changed: set):
    if values["m_warn"] > values["m_error"]:
        raise ValueError(f"m_warn {values['m_warn']!r} must be <= m_error {values['m_error']!r}")
    return None


class _Channel:
    """One channel's measures, its last loop and its counters."""

    def __init__(self, name: str, index: int, measures: StampedLoopMeasures,
                 metrics: HysteresisMetrics) -> None:
        self.name = name
        self.index = index
        self.measures = measures
        self.msg = metrics
        self.pub = None
        self.loops = 0
        self.last = None  # the last LoopResult
        self.no_input = 0  # output samples before this channel's first finite input
        self.last_sample_s: float | None = None  # monotonic time of the last accepted sample
        self.reported = 0  # refusals at the last diagnostics report


class MultiMonitorNode(PhaserNode):
    """The multi-channel hysteresis monitor (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("multi_monitor", **kwargs)
        self.channels = declare_channels(self)
        self.n = len(self.channels)
        self.params = LiveParameters(self, PARAMETERS, build=_check, apply=self._apply,
                                     build_initial=False)
        p = self.params.values
        self.ch: list[_Channel] = []
        self.inputs: ChannelInputs | None = None
        self._active = False
        self._subs = []
        self._pubs: list = []
        self.samples_pub = None
        self.malformed = {"input": 0, "output": 0}
        self.messages = None
        self.start_diagnostics(p["diagnostics_period_s"])
        self.autostart()
        self.create_service(Trigger, "~/reset", self._on_reset)

    # ---------------------------------------------------------------- lifecycle
    def configure_node(self) -> None:
        self.params.build_all()  # m_warn <= m_error
        p = self.params.values
        max_loop = p["max_loop_s"] if p["max_loop_s"] > 0 else None
        self.in_name = self.resolve_topic_name(p["input_topic"])
        self.out_name = self.resolve_topic_name(p["output_topic"])
        first = not self._pubs
        if first:  # created once and kept (events executor, rclpy 7.1), silent unless active
            self._pubs = [self.create_lifecycle_publisher(
                HysteresisMetrics, f"{c}/hysteresis_metrics", METRICS_QOS)
                for c in self.channels]
        self.ch = []
        for i, name in enumerate(self.channels):
            m = StampedLoopMeasures(p["sample_rate_hz"], dead_band=p["dead_band"],
                                    n_points=p["n_points"], max_loop_s=max_loop,
                                    use_stamps=p["use_stamps"])
            msg = HysteresisMetrics(input_topic=f"{self.in_name}.values[{i}]",
                                    output_topic=f"{self.out_name}.values[{i}]")
            c = _Channel(name, i, m, msg)
            c.pub = self._pubs[i]
            self.ch.append(c)
        self.inputs = ChannelInputs(self.n)
        self.malformed = dict.fromkeys(self.malformed, 0)
        if p["publish_samples"] and self.samples_pub is None:
            self.samples_pub = self.create_lifecycle_publisher(ChannelValues, "~/samples",
                                                               SAMPLES_QOS)
        self._echo = [math.nan] * (2 * self.n)
        if first:
            # raw: the CDR bytes read by phaser_ros.ros.channels (no typed deserialization)
            self._subs.append(self.create_subscription(ChannelValues, p["input_topic"],
                                                       self._on_input, PAIR_QOS, raw=True))
            self._subs.append(self.create_subscription(ChannelValues, p["output_topic"],
                                                       self._on_output, PAIR_QOS, raw=True))
        self.messages = self.updater.add(CounterCheck("messages", "refused messages"))
        for i, c in enumerate(self.ch):
            self.updater.add(FunctionCheck(
                f"channel {c.name}", lambda stat, now, i=i: self._channel_status(i, stat, now)))
        self.params.live = True
        self.get_logger().info(f"{self.n} channels {self.channels}: loops of {self.in_name} -> "
                               f"{self.out_name}")

    def activate_node(self) -> None:
        self._active = True

    def deactivate_node(self) -> None:
        self._active = False

    def release_node(self) -> None:
        self._active = False
        self.params.live = False
        self.ch = []
        self.inputs = None
        self.messages = None
        self.drop_node_checks()

    def lifecycle_summary(self) -> str:
        return {"active": "measuring every channel's loops, publishing hysteresis_metrics",
                "inactive": "configured, samples ignored",
                "unconfigured": "not configured"}.get(self.lifecycle_state, "")

    def _apply(self, _built, values: dict, changed: set) -> None:
        pass  # m_warn, m_error, stale_timeout_s: read from self.params.values at each report

    # ------------------------------------------------------------ samples in
    def _read(self, data: bytes, topic: str):
        """``(stamp ns, values)``, or None for a refused message (counted, logged)."""
        try:
            sec, nsec, values = read_channel_values(data)
        except ValueError as exc:
            self._refuse(topic, str(exc))
            return None
        if len(values) != self.n:
            self._refuse(topic, f"{len(values)} values for {self.n} channels")
            return None
        return sec * 1_000_000_000 + nsec, values

    def _refuse(self, topic: str, why: str) -> None:
        self.malformed[topic] += 1
        k = self.malformed[topic]
        if k == 1 or k % 1000 == 0:
            name = self.in_name if topic == "input" else self.out_name
            self.get_logger().warning(f"{name} refused: {why} ({k} so far)")

    def _on_input(self, data: bytes) -> None:
        if not self._active:
            return
        got = self._read(data, "input")
        if got is not None:
            self.inputs.add(*got)

    def _on_output(self, data: bytes) -> None:
        if not self._active:
            return
        got = self._read(data, "output")
        if got is None:
            return
        ns, ys = got
        xs = self.inputs.at(ns)
        echo = self._echo
        now = None
        for c, x, y in zip(self.ch, xs, ys):
            i2 = 2 * c.index
            echo[i2] = echo[i2 + 1] = math.nan
            if math.isnan(x):  # no input yet for this channel
                c.no_input += 1
                continue
            ok, result = c.measures.push(x, y, ns)
            if not ok:
                continue
            echo[i2], echo[i2 + 1] = x, y
            if now is None:
                now = monotonic()
            c.last_sample_s = now
            if result is not None:
                self._publish(c, result, ns)
        if self.samples_pub is not None:
            msg = ChannelValues()
            set_stamp(msg.header, ns)
            msg.values = echo
            self.samples_pub.publish(msg)

    def _publish(self, c: _Channel, r, ns: int) -> None:
        m = c.msg
        set_stamp(m.header, ns)  # the closing sample's stamp: the inputs' time base
        m.loop_index = r.index
        m.arc_length = r.L
        m.average_measure = r.M
        m.average_measure_normalized = r.M_normalized
        m.amplitude = r.amplitude
        m.output_peak_to_peak = r.output_pp
        m.period_s = r.period_s
        m.lag_deg = r.lag_deg
        c.pub.publish(m)
        c.loops += 1
        c.last = r

    def _on_reset(self, request, response):
        if not self.ch:
            response.success = False
            response.message = f"{self.lifecycle_state}: no accumulators (configure first)"
            return response
        for c in self.ch:
            c.measures.reset()
            c.loops = 0
            c.last = None
        response.success = True
        response.message = (f"{self.n} loop accumulators reset: next sample of each channel is "
                            "index 0, next loop 0")
        return response

    # ------------------------------------------------------------ diagnostics
    def publish_diagnostics(self):
        if self.messages is not None:
            self.messages.update(**{f"{k} ({self.in_name if k == 'input' else self.out_name}) "
                                    "of the wrong length or unreadable": v
                                    for k, v in self.malformed.items()},
                                 **{"inputs late (stamped before one in force)": self.inputs.late,
                                    "inputs beyond the pending limit": self.inputs.overflow})
        return super().publish_diagnostics()

    def _channel_status(self, i: int, stat, now_s: float) -> None:
        c = self.ch[i]
        p = self.params.values
        m = c.measures
        bad_in = self.inputs.nonfinite[i]
        stat.add("Index in ChannelValues", i)
        stat.add("Loops", c.loops)
        stat.add("Samples", m.accepted)
        stat.add("Non-finite inputs", bad_in)
        stat.add("Non-finite outputs", m.nonfinite)
        stat.add("Samples out of order", m.out_of_order)
        stat.add("Samples before the first input", c.no_input)
        stat.add("M normalized warn threshold", p["m_warn"])
        stat.add("M normalized error threshold", p["m_error"])
        r = c.last
        if r is not None:
            stat.add("Last L", r.L)
            stat.add("Last M", r.M)
            stat.add("Last M normalized", r.M_normalized)
            stat.add("Last lag (deg)", r.lag_deg)
            stat.add("Last amplitude", r.amplitude)
        total = bad_in + m.nonfinite + m.out_of_order
        refused, c.reported = total - c.reported, total  # since the last report
        age = math.inf if c.last_sample_s is None else now_s - c.last_sample_s
        stat.add("Sample age (s)", age)
        if math.isinf(age):
            stat.summary(STALE, "no samples received")
            return
        if age > p["stale_timeout_s"]:
            stat.summary(STALE, f"samples stale for {age:.3f} s")
            return
        mn = None if r is None else r.M_normalized
        if mn is not None and (not math.isfinite(mn) or mn > p["m_error"]):
            stat.summary(ERROR, f"M normalized {mn:.4g} above {p['m_error']:g}")
        elif mn is not None and mn > p["m_warn"]:
            stat.summary(WARN, f"M normalized {mn:.4g} above {p['m_warn']:g}")
        elif refused:
            stat.summary(WARN, f"{refused} sample(s) refused since the last report "
                               f"({total} in all)")
        else:
            stat.summary(OK, "no loop yet" if r is None else f"M normalized {mn:.4g}")

    def shutdown(self) -> None:
        summary = "; ".join(
            f"{c.name}: {c.measures.accepted} samples, {c.loops} loops since the last reset, "
            f"{self.inputs.nonfinite[c.index]} non-finite inputs, {c.measures.nonfinite} "
            f"non-finite outputs, {c.measures.out_of_order} out of order" for c in self.ch)
        super().shutdown()
        if summary:
            self.get_logger().info(f"per channel: {summary}; refused messages {self.malformed}")


def main(args=None) -> int:
    """Run the multi-channel monitor node (``ros2 run phaser_ros multi_monitor``)."""
    return run_node("multi_monitor", MultiMonitorNode, args, weight=False)  # no loop: nice 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
