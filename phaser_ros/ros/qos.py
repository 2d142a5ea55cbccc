"""QoS profiles of the phaser_ros topics.

Why these choices
-----------------
``command`` and ``displacement`` (the control path) are **best effort, keep
last, depth 1, volatile**. A control loop only ever wants the *latest* sample:
a retransmitted or queued old sample is worse than none, because acting on it
adds delay (phase lag, exactly what the phaser is fighting) and a reliable
writer that waits for acknowledgements or replays history can stall the 1 kHz
loop behind a slow reader. Depth 1 bounds the queue so nothing stale piles up;
volatile because a late joiner must not get an old command. A lost sample is
simply superseded one period later. (A best-effort subscription also matches a
reliable publisher, so third-party tools can still inject commands.)

``setpoint`` is **reliable, keep last, depth 1**: a setpoint may be a single
message (``ros2 topic pub --once /setpoint ...``) that must not be lost, yet
only the latest one matters. ``setpoint_stamped`` is **best effort, keep
last, depth 20**: a stream stamped ahead of time has a few samples in flight
at once, all needed, and a lost one is superseded a period later.
``controller_state`` is **reliable, depth 100**
so the monitor and ``ros2 bag record`` see every cycle under normal load
(the monitor's loop measures need the samples, not just the latest). The
metrics (``hysteresis_metrics``) and ``/diagnostics`` are **reliable** (depth
10), as every loop result and health report should arrive.
"""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

__all__ = [
    "CONTROL_QOS",
    "SETPOINT_QOS",
    "SETPOINT_STREAM_QOS",
    "STATE_QOS",
    "STATE_READER_QOS",
    "METRICS_QOS",
    "DIAGNOSTICS_QOS",
    "SAMPLES_QOS",
    "PAIR_QOS",
]

#: command / displacement: latest value wins (best effort, depth 1, volatile).
CONTROL_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)

#: setpoint: sparse commands must not be lost, only the latest matters.
SETPOINT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: setpoint_stamped: a stream of samples stamped ahead of their instant; a
#: few may be in flight at once (depth 20), a lost one is not resent.
SETPOINT_STREAM_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=20,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)

#: controller_state: every cycle for the monitor and for bags.
STATE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: controller_state for the project's own readers (monitor, bench probes): best
#: effort, deep. It matches the reliable writer above; a *reliable* reader of a
#: 1 kHz topic costs the writer an acknowledgement exchange per sample: the
#: controller's CPU rose from 21.1 to 26.8 % of a core with one reliable reader
#: instead of a best-effort one (three interleaved 15 s runs each; the commit that made
#: this reader best effort has the figures).
#: A lost sample shows as a gap in ``cycle`` (the monitor counts them); on
#: loopback a sample is only lost when the reader's socket buffer overflows.
STATE_READER_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)

#: hysteresis_metrics: one message per loop, all of them.
METRICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: /diagnostics: reliable, as diagnostic_aggregator expects.
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: the monitor's optional echo of the samples it consumed (tests, debugging):
#: keep all, reliable, so a reader can check it saw every one.
SAMPLES_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: the monitor's subscriptions of an arbitrary input/output pair: best effort
#: (matches best-effort and reliable publishers alike), a deep queue
PAIR_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
