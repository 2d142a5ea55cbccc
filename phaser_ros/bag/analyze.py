"""Offline loop measures L and M from a rosbag2 bag (``phaser-ros analyze``).

Reads one input and one output signal (``TOPIC[.field]``: any numeric scalar
field of any decodable type -- ``msg_defs`` ControllerState / StampedScalar,
``std_msgs/Float64`` and the like), and computes per loop (input max -> min
-> max) the arc-length measure L, the average measure M and their companions
with :func:`phaser_ros.core.measures.loop_measures`, exactly as the monitor
node does online:

* same samples: one (input, output) pair per message when both fields come
  from one topic; with two topics, each output message paired with the
  latest input message before it (bag time order), outputs before the first
  input dropped -- the monitor's rule;  non-finite pairs are skipped;
* same times: by default (the monitor's ``use_stamps``) each pair is timed by
  the output message's header stamp, in seconds since the first pair's, and a
  pair whose stamp is not after the previous one is skipped; messages
  without a header (``std_msgs/Float64``) are timed by their bag (receive)
  time, as the monitor times them by arrival.  With ``--no-stamps`` pair
  ``k`` is at ``k / sample_rate_hz``;
* same ``dead_band``, ``n_points``, ``max_loop_s`` and ``sample_rate_hz``
  (defaults: the monitor's parameter defaults).

So a bag recorded while the monitor ran gives the monitor's per-loop L and M
to rounding (``LoopMeasureAccumulator`` equals ``loop_measures`` to 1e-12);
when the bag holds the monitor's ``hysteresis_metrics`` the tool checks it
and reports how many of the monitor's loops it reproduced (to 1e-9
relative).  Without ``--input``/``--output`` the pair is the one named in
those metrics, else ``/controller_state.reference`` -> ``.feedback`` (the
monitor's default).

Summary (``--json`` key ``summary``): the mean over loops of L, M and
M normalized (paper eq. 22 over the loops of the record) and of the
per-loop first-harmonic lag ``lag_deg`` (degrees, positive = output lags; a
lock-in over each loop taken as one period, so it follows a varying
frequency or amplitude).

Multi-channel bags (:func:`analyze_channels`): when the pair is two
``msg_defs/ChannelValues`` topics (named, or by default the pair of the
bag's ``multi_monitor`` metrics, else ``/setpoint_stamped`` ->
``/displacement`` in a bag without ``/controller_state``), every channel is
analyzed as above, its samples paired by the ``multi_monitor``'s rule
(:func:`load_channels`), its loops checked against its
``<channel>/hysteresis_metrics``; ``--plots DIR/<channel>/``, ``--json``
``per_channel``. A single-channel bag takes the path above unchanged.

Bad input (missing or corrupt bag, absent topic, non-numeric field, unknown
type, no closed loop) prints one line and exits with status 2.  Nothing is
written into the bag; ``--json`` and ``--plots`` refuse paths inside it.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from phaser_ros.jsonable import jsonable

from phaser_ros.bag.io import (
    BagError,
    BagReader,
    FieldSpec,
    numeric_fields,
    parse_spec,
    resolve_field,
)
from phaser_ros.core.measures import LoopResult, loop_measures
from phaser_ros.ros.stamps import stamp_to_ns

__all__ = [
    "Analysis",
    "ChannelAnalysis",
    "MonitorCheck",
    "analyze_bag",
    "analyze_channels",
    "multichannel_pair",
    "load_channels",
    "load_pair",
    "check_monitor",
    "usable_signals",
    "DEFAULT_INPUT",
    "DEFAULT_OUTPUT",
    "MONITOR_DEFAULTS",
    "main",
]

#: the monitor node's default pair (its input_topic/field, output_topic/field)
DEFAULT_INPUT = "/controller_state.reference"
DEFAULT_OUTPUT = "/controller_state.feedback"
#: the monitor node's parameter defaults that shape the measures
MONITOR_DEFAULTS = {"sample_rate_hz": 1000.0, "use_stamps": True, "dead_band": 0.0,
                    "n_points": 100, "max_loop_s": 120.0}
#: relative tolerance of the monitor check (the task's requirement)
MONITOR_RTOL = 1e-9
_METRICS_TYPE = "msg_defs/msg/HysteresisMetrics"
_STATE_TYPE = "msg_defs/msg/ControllerState"


@dataclass
class MonitorCheck:
    """How the monitor's published loops compare with the offline ones.

    Attributes
    ----------
    topic : str
        The ``HysteresisMetrics`` topic checked.
    published : int
        Monitor loops in the bag (for this input/output pair).
    matched : int
        Of those, how many equal an offline loop (L, M, amplitude, output
        peak-to-peak, period) to ``MONITOR_RTOL`` relative.
    unmatched : list of int
        ``loop_index`` of the monitor loops without an offline twin (a loop
        that began before the recording started, or after a monitor reset,
        has different boundaries).
    pairs : list of (int, int)
        (monitor loop_index, offline index) of the matches, in bag order.
    max_rel_diff : float
        Largest relative difference of L or M over the matches.
    before_recording : list of int
        Of ``unmatched``, the loops that began before the first recorded
        input sample (received less than their period after it).
    after_recording : list of int
        Of ``unmatched``, the loops the monitor closed on a sample the
        recording stopped before (received after the last input sample).
    monitor_gaps : int or None
        Controller cycles the monitor said it did not receive (its
        ``/diagnostics`` value "Cycles not received (gaps)", largest seen in
        the bag); None when the bag holds no such diagnostics.  A monitor loop
        missing samples the bag has cannot be reproduced.
    """

    topic: str
    published: int = 0
    matched: int = 0
    unmatched: list = field(default_factory=list)
    pairs: list = field(default_factory=list)
    max_rel_diff: float = 0.0
    before_recording: list = field(default_factory=list)
    after_recording: list = field(default_factory=list)
    monitor_gaps: Optional[int] = None

    @property
    def unexplained(self) -> list:
        """Unmatched loops not cut by the start or the end of the recording."""
        cut = set(self.before_recording) | set(self.after_recording)
        return [i for i in self.unmatched if i not in cut]

    def line(self) -> str:
        """One-line report."""
        if not self.published:
            return f"monitor check: no loop of this pair in {self.topic}"
        text = (f"monitor check: {self.matched}/{self.published} loops of {self.topic} "
                f"reproduced (L, M to {MONITOR_RTOL:g} relative; largest difference "
                f"{self.max_rel_diff:.1e})")
        if self.before_recording:
            text += (f"; begun before the recording: loop_index "
                     f"{', '.join(str(i) for i in self.before_recording)}")
        if self.after_recording:
            text += (f"; closed after the recording stopped: loop_index "
                     f"{', '.join(str(i) for i in self.after_recording)}")
        other = self.unexplained
        if other:
            shown = ", ".join(str(i) for i in other[:8])
            more = " ..." if len(other) > 8 else ""
            why = "across a monitor reset, or on samples the bag and the monitor do not share"
            if self.monitor_gaps:
                why += (f"; the monitor reported {self.monitor_gaps} controller cycles it did "
                        "not receive")
            text += f"; not reproduced: loop_index {shown}{more} ({why})"
        return text


@dataclass
class Analysis:
    """Result of :func:`analyze_bag`.

    Attributes
    ----------
    bag : Path
    input, output : FieldSpec
    u, y : ndarray
        The paired input and output samples fed to the measures.
    t_ns : ndarray of int64
        Time stamp (ns) of each pair: the output message's header stamp, or
        its bag time for messages without a header.
    loops : list of LoopResult
    summary : dict
        ``L``, ``M``, ``M_normalized``, ``lag_deg`` (means over loops),
        ``loops``, ``samples``.
    params : dict
        sample_rate_hz, dead_band, n_points, max_loop_s used.
    notes : list of str
    monitor : MonitorCheck or None
    """

    bag: Path
    input: FieldSpec
    output: FieldSpec
    u: np.ndarray
    y: np.ndarray
    t_ns: np.ndarray
    loops: list
    summary: dict
    params: dict
    notes: list = field(default_factory=list)
    monitor: Optional[MonitorCheck] = None

    def to_json(self) -> dict:
        """The ``--json`` document."""
        t0 = int(self.t_ns[0]) if self.t_ns.size else 0

        def t_of(i: int) -> float:
            return round((int(self.t_ns[i]) - t0) * 1e-9, 9)

        doc = {
            "bag": str(self.bag),
            "input": str(self.input),
            "output": str(self.output),
            "params": self.params,
            "loops": [{"index": r.index, "L": r.L, "M": r.M,
                       "M_normalized": jsonable(r.M_normalized), "amplitude": r.amplitude,
                       "output_pp": r.output_pp, "period_s": r.period_s,
                       "lag_deg": r.lag_deg, "start": r.start, "turn": r.turn, "end": r.end,
                       "t_start_s": t_of(r.start), "t_end_s": t_of(r.end)}
                      for r in self.loops],
            "summary": {k: jsonable(v) for k, v in self.summary.items()},
            "notes": self.notes,
        }
        if self.monitor is not None:
            m = self.monitor
            doc["monitor_check"] = {"topic": m.topic, "published": m.published,
                                    "matched": m.matched, "unmatched": m.unmatched,
                                    "max_rel_diff": m.max_rel_diff, "rtol": MONITOR_RTOL,
                                    "before_recording": m.before_recording,
                                    "after_recording": m.after_recording,
                                    "monitor_gaps": m.monitor_gaps}
        return doc


# --------------------------------------------------------------------------
# picking the signals


def usable_signals(reader: BagReader) -> list[str]:
    """``TOPIC.field`` of every float scalar signal with messages in the bag."""
    out = []
    for name, t in sorted(reader.topics.items()):
        if not t.decodable or t.count == 0 or t.msgtype == _METRICS_TYPE:
            continue
        store = reader.store_for(name)
        out.extend(f"{name}.{p}" for p, _ in numeric_fields(store, t.msgtype, floats_only=True))
    return out


def _metrics_topics(reader: BagReader) -> list[str]:
    return sorted(n for n, t in reader.topics.items()
                  if t.msgtype == _METRICS_TYPE and t.decodable and t.count)


def _default_pair(reader: BagReader, notes: list) -> tuple[str, str]:
    """The monitor's pair from its recorded metrics, else the monitor's default."""
    for topic in _metrics_topics(reader):
        decode = reader.decoder(topic)
        for _, _, raw in reader.messages([topic]):
            m = decode(raw)
            if m.input_topic and m.output_topic:
                try:
                    a, b = parse_spec(m.input_topic), parse_spec(m.output_topic)
                except BagError:
                    break
                if reader.resolve_topic(a.topic) in reader.topics and \
                        reader.resolve_topic(b.topic) in reader.topics:
                    notes.append(f"input/output from {topic}: {m.input_topic} -> "
                                 f"{m.output_topic}")
                    return m.input_topic, m.output_topic
            break
    return DEFAULT_INPUT, DEFAULT_OUTPUT


def _no_signal_error(reader: BagReader, missing: str) -> BagError:
    signals = usable_signals(reader)
    if not signals:
        def why(t) -> str:
            if not t.decodable:
                return ": skipped (unknown type)"
            return ": no messages" if not t.count else ""

        listed = ", ".join(f"{n} ({t.msgtype}, {t.count}{why(t)})"
                           for n, t in sorted(reader.topics.items())) or "none"
        return BagError(f"{reader.path}: holds no usable numeric topic (no float field in any "
                        f"decodable topic with messages; topics: {listed})")
    shown = ", ".join(signals[:12]) + (" ..." if len(signals) > 12 else "")
    return BagError(f"{reader.path}: no topic {missing}; numeric signals in the bag: {shown} "
                    "(choose with --input/--output)")


def _stamp_getter(store, msgtype: str) -> Optional[Callable[[object], int]]:
    """``msg -> header stamp (ns)`` if ``msgtype`` has a std_msgs/Header ``header``."""
    fields = dict(store.fielddefs.get(msgtype, ((), ()))[1])
    desc = fields.get("header")
    if desc is None or desc[1] != "std_msgs/msg/Header":
        return None

    def stamp(msg) -> int:
        st = msg.header.stamp
        return stamp_to_ns(st)

    return stamp


def load_pair(reader: BagReader, input_spec: FieldSpec, output_spec: FieldSpec,
              *, explicit: bool = True) -> tuple[FieldSpec, FieldSpec, np.ndarray, np.ndarray,
                                                 np.ndarray, list]:
    """Read the paired samples (the monitor's pairing rule; see the module notes).

    Returns
    -------
    (input, output, u, y, t_ns, notes)
        The resolved specs, the float64 sample arrays, the time stamp of each
        pair (int ns: the output message's header stamp, else its bag time),
        and notes (skipped non-finite pairs, controller cycles missing).

    Raises
    ------
    BagError
        Absent topic, no messages, undecodable type, non-numeric field.
    """
    notes: list[str] = []
    # the bag's own spelling of the names (relative names such as ``AAA`` stay relative)
    input_spec = FieldSpec(reader.resolve_topic(input_spec.topic), input_spec.field)
    output_spec = FieldSpec(reader.resolve_topic(output_spec.topic), output_spec.field)
    for spec in (input_spec, output_spec):
        if spec.topic not in reader.topics:
            if not explicit:
                raise _no_signal_error(reader, spec.topic)
            reader.topic(spec.topic)  # raises, naming the bag's topics
        t = reader.topics[spec.topic]
        if not t.decodable:
            raise BagError(f"{reader.path}: cannot decode {spec.topic}: {t.note}")
        if t.count == 0:
            raise BagError(f"{reader.path}: {spec.topic} ({t.msgtype}) has no messages")
    in_t = reader.topics[input_spec.topic]
    out_t = reader.topics[output_spec.topic]
    out_store = reader.store_for(output_spec.topic)
    input_spec, get_u = resolve_field(reader.store_for(input_spec.topic), input_spec,
                                      in_t.msgtype)
    output_spec, get_y = resolve_field(out_store, output_spec, out_t.msgtype)
    get_stamp = _stamp_getter(out_store, out_t.msgtype)
    if get_stamp is None:
        notes.append(f"{output_spec.topic} ({out_t.msgtype}) has no header: its samples are "
                     "timed by their bag (receive) time")
    us: list[float] = []
    ys: list[float] = []
    ts: list[int] = []
    bad = 0
    isfinite = math.isfinite
    if input_spec.topic == output_spec.topic:
        decode = reader.decoder(input_spec.topic)
        cycles = out_t.msgtype == _STATE_TYPE
        last_cycle = None
        missing = 0
        for _, bag_ns, raw in reader.messages([input_spec.topic]):
            m = decode(raw)
            if cycles:
                c = m.cycle
                if last_cycle is not None and c > last_cycle + 1:
                    missing += c - last_cycle - 1
                last_cycle = c
            x, v = float(get_u(m)), float(get_y(m))
            if isfinite(x) and isfinite(v):
                us.append(x)
                ys.append(v)
                ts.append(get_stamp(m) if get_stamp is not None else bag_ns)
            else:
                bad += 1
        if missing:
            notes.append(f"{missing} controller cycles missing from {input_spec.topic} "
                         "(gaps in its cycle counter)")
    else:
        dec_in = reader.decoder(input_spec.topic)
        dec_out = reader.decoder(output_spec.topic)
        x = math.nan
        for topic, bag_ns, raw in reader.messages([input_spec.topic, output_spec.topic]):
            if topic == input_spec.topic:
                x = float(get_u(dec_in(raw)))
                continue
            if math.isnan(x):
                continue  # no input yet
            m = dec_out(raw)
            v = float(get_y(m))
            if isfinite(x) and isfinite(v):
                us.append(x)
                ys.append(v)
                ts.append(get_stamp(m) if get_stamp is not None else bag_ns)
            else:
                bad += 1
        notes.append(f"two topics: each {output_spec.topic} sample paired with the latest "
                     f"{input_spec.topic} sample in bag time order")
    if bad:
        notes.append(f"{bad} non-finite sample pairs skipped")
    return (input_spec, output_spec, np.asarray(us, dtype=float), np.asarray(ys, dtype=float),
            np.asarray(ts, dtype=np.int64), notes)


def _monotonic(u: np.ndarray, y: np.ndarray, t_ns: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Drop pairs whose stamp is not after the previous kept one (as the monitor does)."""
    if t_ns.size == 0:
        return u, y, t_ns, 0
    keep = np.empty(t_ns.size, dtype=bool)
    last = None
    for i, ns in enumerate(t_ns.tolist()):
        ok = last is None or ns > last
        keep[i] = ok
        if ok:
            last = ns
    dropped = int(t_ns.size - keep.sum())
    return u[keep], y[keep], t_ns[keep], dropped


# --------------------------------------------------------------------------
# the monitor check


def _rel(a: np.ndarray, b: float) -> np.ndarray:
    return np.abs(a - b) / np.maximum(np.abs(b), 1e-300)


#: delivery delays allowed when deciding that a loop began before the recording
_START_SLACK_NS = 100_000_000


def check_monitor(reader: BagReader, topic: str, loops: list, input_name: str,
                  output_name: str, input_topic: str = "") -> MonitorCheck:
    """Compare the monitor loops recorded on ``topic`` with the offline ``loops``.

    A monitor loop is reproduced when an offline loop has the same L and M
    (to ``MONITOR_RTOL`` relative) and the same amplitude, output
    peak-to-peak and period (same boundaries).  Only metrics naming the same
    input/output pair are compared.
    """
    check = MonitorCheck(topic)
    if not loops:
        return check
    L = np.array([r.L for r in loops])
    M = np.array([r.M for r in loops])
    A = np.array([r.amplitude for r in loops])
    P = np.array([r.output_pp for r in loops])
    T = np.array([r.period_s for r in loops])
    decode = reader.decoder(topic)
    first_input_ns = last_input_ns = 0
    for _, ts, _ in reader.messages([input_topic]):
        first_input_ns = first_input_ns or ts
        last_input_ns = ts
    for _, recv_ns, raw in reader.messages([topic]):
        m = decode(raw)
        if m.input_topic and (m.input_topic, m.output_topic) != (input_name, output_name):
            continue
        check.published += 1
        dl, dm = _rel(L, m.arc_length), _rel(M, m.average_measure)
        ok = ((dl <= MONITOR_RTOL) & (dm <= MONITOR_RTOL)
              & (_rel(A, m.amplitude) <= MONITOR_RTOL)
              & (_rel(P, m.output_peak_to_peak) <= MONITOR_RTOL)
              & (np.abs(T - m.period_s) <= 1e-9 * max(1.0, abs(m.period_s))))
        hits = np.flatnonzero(ok)
        if hits.size:
            j = int(hits[0])
            check.matched += 1
            check.pairs.append((int(m.loop_index), j))
            check.max_rel_diff = max(check.max_rel_diff, float(dl[j]), float(dm[j]))
        else:
            check.unmatched.append(int(m.loop_index))
            if recv_ns - m.period_s * 1e9 <= first_input_ns + _START_SLACK_NS:
                check.before_recording.append(int(m.loop_index))
            elif recv_ns >= last_input_ns - _START_SLACK_NS:
                check.after_recording.append(int(m.loop_index))
    check.monitor_gaps = _monitor_gaps(reader)
    return check


_GAPS_KEY = "Cycles not received (gaps)"


def _monitor_gaps(reader: BagReader) -> Optional[int]:
    """Largest "Cycles not received (gaps)" in the bag's /diagnostics, or None."""
    found: Optional[int] = None
    for name, t in reader.topics.items():
        if t.msgtype != "diagnostic_msgs/msg/DiagnosticArray" or not t.decodable or not t.count:
            continue
        decode = reader.decoder(name)
        for _, _, raw in reader.messages([name]):
            for status in decode(raw).status:
                if not status.name.endswith("controller loop rate"):
                    continue
                for kv in status.values:
                    if kv.key == _GAPS_KEY:
                        try:
                            value = int(kv.value)
                        except ValueError:
                            continue
                        found = value if found is None else max(found, value)
    return found


# --------------------------------------------------------------------------
# the analysis


def _monitor_name(spec: FieldSpec, msgtype: str) -> str:
    """The name the monitor publishes for a signal (field only for ControllerState)."""
    return str(spec) if msgtype == _STATE_TYPE else spec.topic


def _check_params(sample_rate_hz, dead_band, n_points, max_loop_s) -> None:
    """Refuse bad numeric parameters (``ValueError`` naming the value)."""
    for name, value, ok in (("sample_rate_hz", sample_rate_hz, sample_rate_hz > 0),
                            ("dead_band", dead_band, dead_band >= 0),
                            ("max_loop_s", max_loop_s, max_loop_s is None or max_loop_s >= 0)):
        if value is not None and (not ok or not math.isfinite(value)):
            raise ValueError(f"{name} must be finite and {'> 0' if name == 'sample_rate_hz' else '>= 0'}, "
                             f"got {value!r}")
    if int(n_points) != n_points or n_points < 2:
        raise ValueError(f"n_points must be an integer >= 2, got {n_points!r}")


def _params(sample_rate_hz, use_stamps, dead_band, n_points, max_loop_s) -> dict:
    return {"sample_rate_hz": float(sample_rate_hz), "use_stamps": bool(use_stamps),
            "dead_band": float(dead_band), "n_points": int(n_points),
            "max_loop_s": float(max_loop_s or 0.0)}


def _measure(u: np.ndarray, y: np.ndarray, t_s: Optional[np.ndarray], params: dict,
             notes: list) -> tuple[list, dict]:
    """The loops of one pair and their summary (means over loops; NaN without a loop)."""
    max_loop = params["max_loop_s"] or None
    loops: list[LoopResult] = (
        loop_measures(u, y, params["sample_rate_hz"], params["dead_band"],
                      params["n_points"], t_s=t_s, max_loop_s=max_loop)
        if u.size else [])
    mnorm = [r.M_normalized for r in loops if math.isfinite(r.M_normalized)]
    if len(mnorm) < len(loops):
        notes.append(f"{len(loops) - len(mnorm)} loops with a flat output have no "
                     "normalized M")

    def mean(values) -> float:
        return float(np.mean(values)) if len(values) else math.nan
    summary = {
        "L": mean([r.L for r in loops]),
        "M": mean([r.M for r in loops]),
        "M_normalized": mean(mnorm),
        "lag_deg": mean([r.lag_deg for r in loops]),
        "loops": len(loops),
        "samples": int(u.size),
    }
    return loops, summary


def analyze_bag(path, input: Optional[str] = None, output: Optional[str] = None, *,
                sample_rate_hz: float = MONITOR_DEFAULTS["sample_rate_hz"],
                use_stamps: bool = MONITOR_DEFAULTS["use_stamps"],
                dead_band: float = MONITOR_DEFAULTS["dead_band"],
                n_points: int = MONITOR_DEFAULTS["n_points"],
                max_loop_s: Optional[float] = MONITOR_DEFAULTS["max_loop_s"],
                reader: Optional[BagReader] = None) -> Analysis:
    """Compute L, M and the lag per loop of a bag's input/output pair.

    Parameters
    ----------
    path : str or Path
        Bag directory or ``.mcap`` / ``.db3`` file.
    input, output : str, optional
        ``TOPIC[.field]`` of the input (defines the loops) and the output;
        default: the pair of the bag's recorded monitor metrics, else
        ``/controller_state.reference`` and ``.feedback``.
    sample_rate_hz : float
        Sample rate, Hz (> 0): with ``use_stamps`` false sample ``k`` is at
        ``k / sample_rate_hz``; it also counts ``max_loop_s`` in samples.
    use_stamps : bool
        Time the pairs by their stamps (the monitor's default), else by index.
    dead_band : float
        Reversal dead band, input units (>= 0).
    n_points : int
        Time fractions per path for M (>= 2).
    max_loop_s : float or None
        Discard loops open longer than this, seconds (None or 0: keep all).
    reader : BagReader, optional
        An already open bag (``path`` is then only used in messages).

    Returns
    -------
    Analysis

    Raises
    ------
    BagError
        Unreadable bag, absent topics, non-numeric fields, no closed loop.
    ValueError
        Bad numeric parameters.
    """
    _check_params(sample_rate_hz, dead_band, n_points, max_loop_s)
    own = reader is None
    reader = reader if reader is not None else BagReader(path)
    try:
        notes = [n for n in reader.notes]
        explicit = input is not None or output is not None
        if not explicit:
            input, output = _default_pair(reader, notes)
        else:
            input = input if input is not None else DEFAULT_INPUT
            output = output if output is not None else DEFAULT_OUTPUT
        a, b, u, y, t_ns, more = load_pair(reader, parse_spec(input), parse_spec(output),
                                           explicit=explicit)
        notes.extend(more)
        t_s = None
        if use_stamps:
            u, y, t_ns, dropped = _monotonic(u, y, t_ns)
            if dropped:
                notes.append(f"{dropped} pairs skipped: stamp not after the previous one")
            t_s = (t_ns - t_ns[0]).astype(float) * 1e-9 if t_ns.size else None
        params = _params(sample_rate_hz, use_stamps, dead_band, n_points, max_loop_s)
        loops, summary = _measure(u, y, t_s, params, notes)
        if not loops:
            raise BagError(f"{reader.path}: no closed loop (max -> min -> max of the input "
                           f"beyond dead band {dead_band:g}) in {u.size} samples of {a}")
        check = None
        metrics = _metrics_topics(reader)
        if metrics:
            in_t, out_t = reader.topics[a.topic].msgtype, reader.topics[b.topic].msgtype
            check = check_monitor(reader, metrics[0], loops, _monitor_name(a, in_t),
                                  _monitor_name(b, out_t), a.topic)
        return Analysis(Path(path), a, b, u, y, t_ns, loops, summary, params, notes, check)
    finally:
        if own:
            reader.close()


# --------------------------------------------------------------------------
# multi-channel bags (multi_actuator, multi_controller, multi_monitor)

#: the multi-channel nodes' default pair (the multi_monitor's input_topic, output_topic)
DEFAULT_CHANNEL_INPUT = "/setpoint_stamped"
DEFAULT_CHANNEL_OUTPUT = "/displacement"
_CHANNELS_TYPE = "msg_defs/msg/ChannelValues"
_VALUE_FIELD = re.compile(r"^(?P<topic>[^\[\]]+)\.values\[(?P<index>\d+)\]$")


@dataclass
class ChannelAnalysis:
    """Result of :func:`analyze_channels`: one :class:`Analysis` per channel.

    Attributes
    ----------
    bag : Path
    input, output : str
        The two ``ChannelValues`` topics.
    channels : list of str
        Channel names, in the order of the values.
    per_channel : dict of str to Analysis
        Each channel's pair (``TOPIC.values[i]``), loops, summary and monitor
        check, as a single-channel analysis.
    refused : dict of str to int
        Messages refused whole (number of values not the number of channels)
        per topic.
    notes : list of str
    """

    bag: Path
    input: str
    output: str
    channels: list
    per_channel: dict
    refused: dict
    notes: list = field(default_factory=list)

    def to_json(self) -> dict:
        """The ``--json`` document: the pair, the channels, each channel's analysis."""
        return {"bag": str(self.bag), "input": self.input, "output": self.output,
                "channels": list(self.channels),
                "refused_messages": dict(self.refused), "notes": self.notes,
                "per_channel": {name: a.to_json() for name, a in self.per_channel.items()}}


def _channel_metrics(reader: BagReader) -> dict[str, tuple[int, str, str]]:
    """multi_monitor metrics topics -> (value index, input topic, output topic).

    Recognized by their ``input_topic`` ``TOPIC.values[i]`` (first message)."""
    out: dict[str, tuple[int, str, str]] = {}
    for topic in _metrics_topics(reader):
        decode = reader.decoder(topic)
        for _, _, raw in reader.messages([topic]):
            m = decode(raw)
            a, b = _VALUE_FIELD.match(m.input_topic), _VALUE_FIELD.match(m.output_topic)
            if a and b and a["index"] == b["index"]:
                out[topic] = (int(a["index"]), a["topic"], b["topic"])
            break
    return out


def multichannel_pair(reader: BagReader, input: Optional[str] = None,
                      output: Optional[str] = None) -> Optional[tuple[str, str]]:
    """The ``ChannelValues`` input/output topics to analyze per channel, or None.

    Explicit topics: both ``ChannelValues`` -> that pair; one of them only ->
    ``BagError`` (a per-channel input needs a per-channel output). Without
    them: the pair of the bag's multi_monitor metrics, else
    ``/setpoint_stamped`` -> ``/displacement`` when the bag holds both as
    ``ChannelValues`` and no ``/controller_state`` (a single-channel bag reads
    as before).
    """
    def kind(name: str) -> Optional[str]:
        t = reader.topics.get(reader.resolve_topic(parse_spec(name).topic))
        return None if t is None else t.msgtype

    if input is not None or output is not None:
        if input is None or output is None:
            ins = [n for n in (input, output) if n is not None and kind(n) == _CHANNELS_TYPE]
            if ins:
                raise BagError(f"{ins[0]} is a ChannelValues topic: name both --input and "
                               "--output (two ChannelValues topics, analyzed per channel)")
            return None
        kinds = (kind(input), kind(output))
        if kinds == (_CHANNELS_TYPE, _CHANNELS_TYPE):
            if parse_spec(input).topic == parse_spec(output).topic:
                raise BagError(f"--input and --output are both {input}: a ChannelValues input "
                               "and output are two topics")
            for name in (input, output):
                if parse_spec(name).field:
                    raise BagError(f"{name}: name a ChannelValues topic without a field "
                                   "(every channel is analyzed; --channels names them)")
            return parse_spec(input).topic, parse_spec(output).topic
        if _CHANNELS_TYPE in kinds:
            raise BagError(f"{input} ({kinds[0]}) and {output} ({kinds[1]}): a ChannelValues "
                           "topic pairs only with another ChannelValues topic")
        return None
    for _, (_, a, b) in sorted(_channel_metrics(reader).items()):
        if kind(a) == _CHANNELS_TYPE and kind(b) == _CHANNELS_TYPE:
            return a, b
    if (kind(DEFAULT_INPUT) is None and kind(DEFAULT_CHANNEL_INPUT) == _CHANNELS_TYPE
            and kind(DEFAULT_CHANNEL_OUTPUT) == _CHANNELS_TYPE):
        return DEFAULT_CHANNEL_INPUT, DEFAULT_CHANNEL_OUTPUT
    return None


def load_channels(reader: BagReader, input_topic: str, output_topic: str,
                  use_stamps: bool = True) -> tuple[int, list, dict, list]:
    """Per channel, the paired samples of two ``ChannelValues`` topics (the multi_monitor's rule).

    In bag (receive) order: each input message is queued
    (:class:`~phaser_ros.core.loop_monitor.ChannelInputs`); each output
    message is one sample per channel, paired with that channel's input in
    force at the output's stamp; a non-finite input value is refused for its
    channel (its previous input stays in force), a non-finite output value
    refuses that channel's sample. The number of channels is the first
    output message's number of values; a message of another length is
    refused whole (counted).

    Returns
    -------
    (n, pairs, refused, notes)
        ``pairs[i] = (u, y, t_ns)`` of channel ``i`` (float64, float64, int64
        arrays; with ``use_stamps`` only stamps after the previous kept one),
        ``refused = {topic: count}``, notes (per-channel refusals).
    """
    from phaser_ros.core.loop_monitor import ChannelInputs

    for name in (input_topic, output_topic):
        t = reader.topic(name)  # raises, naming the bag's topics
        if not t.decodable:
            raise BagError(f"{reader.path}: cannot decode {name}: {t.note}")
        if t.count == 0:
            raise BagError(f"{reader.path}: {name} ({t.msgtype}) has no messages")
    dec_in, dec_out = reader.decoder(input_topic), reader.decoder(output_topic)
    n = None
    for _, _, raw in reader.messages([output_topic]):
        n = len(dec_out(raw).values)
        break
    if not n:
        raise BagError(f"{reader.path}: {output_topic} holds ChannelValues without values")
    inputs = ChannelInputs(n)
    refused = {input_topic: 0, output_topic: 0}
    us: list[list] = [[] for _ in range(n)]
    ys: list[list] = [[] for _ in range(n)]
    ts: list[list] = [[] for _ in range(n)]
    last = [None] * n
    bad_out = [0] * n
    late = [0] * n
    isfinite = math.isfinite
    for topic, _, raw in reader.messages([input_topic, output_topic]):
        m = (dec_in if topic == input_topic else dec_out)(raw)
        values = m.values.tolist() if hasattr(m.values, "tolist") else list(m.values)
        if len(values) != n:
            refused[topic] += 1
            continue
        ns = stamp_to_ns(m.header.stamp)
        if topic == input_topic and input_topic != output_topic:
            inputs.add(ns, values)
            continue
        xs = inputs.at(ns)
        for i in range(n):
            x, v = xs[i], values[i]
            if math.isnan(x):
                continue  # no input yet
            if not (isfinite(x) and isfinite(v)):
                bad_out[i] += 1
                continue
            if use_stamps and last[i] is not None and ns <= last[i]:
                late[i] += 1
                continue
            last[i] = ns
            us[i].append(x)
            ys[i].append(v)
            ts[i].append(ns)
    notes = [f"{input_topic} -> {output_topic}: each output sample paired, per channel, with "
             "the input in force at its stamp (the newest input stamped at or before it)"]
    for topic, k in refused.items():
        if k:
            notes.append(f"{k} {topic} messages refused: not {n} values")
    if inputs.late or inputs.overflow:
        notes.append(f"{inputs.late} input messages stamped before one in force, "
                     f"{inputs.overflow} beyond the pending limit: refused")
    pairs = [(np.asarray(us[i], dtype=float), np.asarray(ys[i], dtype=float),
              np.asarray(ts[i], dtype=np.int64)) for i in range(n)]
    per = [(i, inputs.nonfinite[i], bad_out[i], late[i]) for i in range(n)
           if inputs.nonfinite[i] or bad_out[i] or late[i]]
    for i, a, b, c in per:
        notes.append(f"channel {i}: {a} non-finite input values, {b} non-finite samples, "
                     f"{c} samples stamped not after the previous one: refused")
    return n, pairs, refused, notes


def _channel_names(reader: BagReader, n: int, input_topic: str,
                   names: Optional[list], notes: list) -> tuple[list, dict]:
    """Channel names and, per index, the multi_monitor metrics topic of that channel."""
    by_index: dict[int, str] = {}
    for topic, (i, a, _b) in sorted(_channel_metrics(reader).items()):
        if reader.resolve_topic(a) == input_topic and i < n:
            by_index.setdefault(i, topic)
    if names is not None:
        names = [str(x) for x in names]
        if len(names) != n or len(set(names)) != n:
            raise BagError(f"--channels names {len(names)} channels ({', '.join(names)}), the "
                           f"bag's messages hold {n} values (names must be distinct)")
        return names, by_index
    if len(by_index) == n:
        # /<ns>/<channel>/hysteresis_metrics -> <channel>
        derived = [by_index[i].rstrip("/").split("/")[-2] or str(i) for i in range(n)]
        if len(set(derived)) == n:
            notes.append("channel names from the bag's multi_monitor metrics topics")
            return derived, by_index
    notes.append("channel names are their indices (name them with --channels)")
    return [str(i) for i in range(n)], by_index


def analyze_channels(path, input: Optional[str] = None, output: Optional[str] = None, *,
                     channels: Optional[list] = None,
                     sample_rate_hz: float = MONITOR_DEFAULTS["sample_rate_hz"],
                     use_stamps: bool = MONITOR_DEFAULTS["use_stamps"],
                     dead_band: float = MONITOR_DEFAULTS["dead_band"],
                     n_points: int = MONITOR_DEFAULTS["n_points"],
                     max_loop_s: Optional[float] = MONITOR_DEFAULTS["max_loop_s"],
                     reader: Optional[BagReader] = None) -> ChannelAnalysis:
    """Compute L, M and the lag per loop of every channel of a multi-channel bag.

    Parameters
    ----------
    path : str or Path
        Bag directory or ``.mcap`` / ``.db3`` file.
    input, output : str, optional
        The ``ChannelValues`` topics; default as :func:`multichannel_pair`.
    channels : list of str, optional
        Channel names in value order; default from the bag's multi_monitor
        metrics topics (``/<channel>/hysteresis_metrics``), else the indices.
    sample_rate_hz, use_stamps, dead_band, n_points, max_loop_s
        As :func:`analyze_bag` (the monitors' parameters, applied to every
        channel).
    reader : BagReader, optional
        An already open bag.

    Returns
    -------
    ChannelAnalysis
        A channel without a closed loop has an empty loop list (and a note).

    Raises
    ------
    BagError
        No multi-channel pair, absent or undecodable topics, names that do
        not fit, no closed loop in any channel.
    ValueError
        Bad numeric parameters.
    """
    _check_params(sample_rate_hz, dead_band, n_points, max_loop_s)
    own = reader is None
    reader = reader if reader is not None else BagReader(path)
    try:
        notes = list(reader.notes)
        pair = multichannel_pair(reader, input, output)
        if pair is None:
            raise BagError(f"{reader.path}: no pair of ChannelValues topics to analyze per "
                           f"channel (name them with --input/--output)")
        a, b = (reader.resolve_topic(x) for x in pair)
        n, pairs, refused, more = load_channels(reader, a, b, use_stamps)
        notes.extend(more)
        names, metrics = _channel_names(reader, n, a, channels, notes)
        params = _params(sample_rate_hz, use_stamps, dead_band, n_points, max_loop_s)
        per: dict[str, Analysis] = {}
        for i, (name, (u, y, t_ns)) in enumerate(zip(names, pairs)):
            ch_notes: list[str] = []
            t_s = (t_ns - t_ns[0]).astype(float) * 1e-9 if use_stamps and t_ns.size else None
            loops, summary = _measure(u, y, t_s, params, ch_notes)
            if not loops:
                ch_notes.append(f"no closed loop in {u.size} samples of channel {name}")
            fa, fb = FieldSpec(a, f"values[{i}]"), FieldSpec(b, f"values[{i}]")
            check = None
            if i in metrics and loops:
                check = check_monitor(reader, metrics[i], loops, str(fa), str(fb), a)
            per[name] = Analysis(Path(path), fa, fb, u, y, t_ns, loops, summary, params,
                                 ch_notes, check)
        if not any(x.loops for x in per.values()):
            raise BagError(f"{reader.path}: no closed loop (max -> min -> max of the input "
                           f"beyond dead band {dead_band:g}) in any of the {n} channels of {a}")
        return ChannelAnalysis(Path(path), a, b, names, per, refused, notes)
    finally:
        if own:
            reader.close()


# --------------------------------------------------------------------------
# output


def _inside(path: Path, bag: Path) -> bool:
    p = path.resolve()
    b = bag.resolve()
    if b.is_dir():
        return p == b or b in p.parents
    return p == b


def _tracking_slope(u: np.ndarray, y: np.ndarray) -> float | None:
    """The slope of ``y ~ a u + b`` when the pair tracks (``|a - 1| < 0.2``: a reference and
    the output following it, same units), else None: then ``y - u`` means nothing."""
    ok = np.isfinite(u) & np.isfinite(y)
    if ok.sum() < 10 or np.ptp(u[ok]) == 0:
        return None
    a = float(np.polyfit(u[ok], y[ok], 1)[0])
    return a if abs(a - 1.0) < 0.2 else None


def write_plots(result: Analysis, out_dir: Path, max_loops: int = 60) -> list[Path]:
    """Save ``loops.png``, ``measures.png`` and ``signals.png``; return the paths.

    ``loops.png``: the loops in the input/output plane, coloured by loop
    index (at most ``max_loops``, evenly picked), and -- when the pair
    tracks (output ~ input: a reference and the output following it) -- the
    error loops ``output - input`` on their own axes, where a closed loop's
    residual hysteresis is visible; mean M in the title.  ``measures.png``:
    L, M and the first-harmonic lag per loop with their means.
    ``signals.png``: input and output against time (and the error when the
    pair tracks).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.ticker import MaxNLocator

    from phaser_ros.plots import error_scale

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    loops = result.loops
    s = result.summary
    slope = _tracking_slope(result.u, result.y)
    pick = loops if len(loops) <= max_loops else [
        loops[int(i)] for i in np.linspace(0, len(loops) - 1, max_loops)]
    n_ax = 2 if slope is not None else 1
    fig, axes = plt.subplots(1, n_ax, figsize=(6.0 * n_ax + 1.0, 5.0), squeeze=False)
    cmap = plt.get_cmap("viridis")
    idx = [r.index for r in loops] or [0]
    norm = Normalize(vmin=min(idx), vmax=max(max(idx), min(idx) + 1))
    for r in pick:
        sl = slice(r.start, r.end + 1)
        axes[0][0].plot(result.u[sl], result.y[sl], lw=0.8, color=cmap(norm(r.index)))
        if slope is not None:
            axes[0][1].plot(result.u[sl], result.y[sl] - result.u[sl], lw=0.8,
                            color=cmap(norm(r.index)))
    axes[0][0].set_xlabel(f"input {result.input}")
    axes[0][0].set_ylabel(f"output {result.output}")
    axes[0][0].set_title("loops (input, output)", fontsize=10)
    if slope is not None:
        axes[0][1].axhline(0.0, color="k", lw=0.5, alpha=0.5)
        axes[0][1].set_xlabel(f"input {result.input}")
        axes[0][1].set_ylabel("error output - input (units of both)")
        axes[0][1].set_title(f"error loops (the pair tracks: slope {slope:.3f})", fontsize=10)
    for ax in axes[0]:
        ax.grid(True, alpha=0.3)
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=list(axes[0]), label="loop index",
                 fraction=0.04)
    fig.suptitle(f"{result.bag.name}: {len(loops)} loops, mean L {s['L']:.4g}, M {s['M']:.4g} "
                 f"(output units), lag {s['lag_deg']:.3f} deg", fontsize=10)
    p = out_dir / "loops.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6.6), sharex=True)
    for ax, key, label in zip(axes, ("L", "M", "lag_deg"),
                              ("L (input/output units)", "M (output units)", "lag (deg)")):
        vals = [getattr(r, key) for r in loops]
        ax.plot([r.index for r in loops], vals, "o-", ms=3, lw=0.8)
        if vals:
            mean = float(np.nanmean(vals))
            ax.axhline(mean, color="tab:red", lw=0.8, ls="--", label=f"mean {mean:.4g}")
            ax.legend(fontsize=8, loc="upper right")
        ax.set_ylabel(label)
        ax.ticklabel_format(axis="y", style="plain", useOffset=False)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("loop index")
    axes[-1].xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[0].set_title(f"per loop: {result.input} -> {result.output}", fontsize=10)
    fig.tight_layout()
    p = out_dir / "measures.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    if result.params.get("use_stamps", True) and result.t_ns.size == result.u.size:
        t = (result.t_ns - result.t_ns[0]) * 1e-9
        xlabel = "time since the first sample (s, stamps)"
    else:
        t = np.arange(result.u.size) / result.params["sample_rate_hz"]
        xlabel = "sample index / sample_rate_hz (s)"
    step = max(1, result.u.size // 20000)
    rows = 2 if slope is not None else 1
    fig, axes = plt.subplots(rows, 1, figsize=(9.0, 3.4 * rows), sharex=True, squeeze=False)
    ax = axes[0][0]
    ax.plot(t[::step], result.u[::step], lw=0.7, label=f"input {result.input}")
    ax.plot(t[::step], result.y[::step], lw=0.7, label=f"output {result.output}")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_ylabel("value (field units)")
    ax.grid(True, alpha=0.3)
    if slope is not None:
        ax = axes[1][0]
        e = result.y - result.u
        ax.plot(t[::step], e[::step], lw=0.7, color="tab:red")
        ax.axhline(0.0, color="k", lw=0.5, alpha=0.5)
        lim, top = error_scale([e])
        ax.set_ylim(-lim, lim)
        if top > lim:
            ax.text(0.99, 0.03, f"clipped at ±{lim:.3g} (a start-up or a kick reaches {top:.3g})",
                    transform=ax.transAxes, ha="right", va="bottom", fontsize=8)
        ax.set_ylabel("error output - input")
        ax.grid(True, alpha=0.3)
    axes[-1][0].set_xlabel(xlabel)
    axes[0][0].set_title(f"{result.bag.name}: signals", fontsize=10)
    fig.tight_layout()
    p = out_dir / "signals.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def _parser() -> argparse.ArgumentParser:
    d = MONITOR_DEFAULTS
    p = argparse.ArgumentParser(
        prog="phaser-ros analyze",
        description="Offline L and M per loop, their summary and the first-harmonic lag of an "
                    "input/output pair recorded in a rosbag2 bag (same numbers as the monitor "
                    "node).")
    p.add_argument("bag", metavar="BAG", help="bag directory, or a .mcap / .db3 file")
    p.add_argument("--input", metavar="TOPIC[.field]",
                   help=f"input signal (defines the loops); default {DEFAULT_INPUT} or the "
                        "pair of the bag's hysteresis_metrics")
    p.add_argument("--output", metavar="TOPIC[.field]",
                   help=f"output signal; default {DEFAULT_OUTPUT}")
    p.add_argument("--json", metavar="FILE", help="write loops and summary as JSON")
    p.add_argument("--plots", metavar="DIR", help="write loop plots (PNG) into DIR")
    p.add_argument("--sample-rate-hz", type=float, default=d["sample_rate_hz"],
                   help=f"the monitor's sample_rate_hz (default {d['sample_rate_hz']:g}): "
                        "timing with --no-stamps, and max-loop-s in samples")
    p.add_argument("--no-stamps", dest="use_stamps", action="store_false",
                   help="time pair k at k/sample-rate-hz instead of by its header stamp "
                        "(the monitor's use_stamps:=false)")
    p.add_argument("--dead-band", type=float, default=d["dead_band"],
                   help=f"reversal dead band, input units (default {d['dead_band']:g})")
    p.add_argument("--n-points", type=int, default=d["n_points"],
                   help=f"time fractions per path for M (default {d['n_points']})")
    p.add_argument("--max-loop-s", type=float, default=d["max_loop_s"],
                   help=f"discard loops open longer, s; 0 = never (default {d['max_loop_s']:g})")
    p.add_argument("--channels", nargs="+", metavar="NAME",
                   help="multi-channel bag: the channel names in value order (default: from "
                        "the bag's multi_monitor metrics topics, else 0, 1, ...)")
    p.add_argument("-q", "--quiet", action="store_true", help="print the summary only")
    return p


def _print_analysis(result: Analysis, quiet: bool, prefix: str = "") -> None:
    s = result.summary
    print(f"{prefix}{result.bag}: {result.input} -> {result.output}, {s['samples']} samples, "
          f"{s['loops']} loops")
    if not quiet:
        print(f"{'loop':>5} {'L':>12} {'M':>12} {'M/pp':>9} {'amplitude':>10} {'period s':>9} "
              f"{'lag deg':>8}")
        for r in result.loops:
            print(f"{r.index:5d} {r.L:12.6g} {r.M:12.6g} {r.M_normalized:9.5f} "
                  f"{r.amplitude:10.5g} {r.period_s:9.4f} {r.lag_deg:8.3f}")
    print(f"{prefix}summary: L {s['L']:.6g}  M {s['M']:.6g}  M/pp {s['M_normalized']:.5f}  "
          f"lag {s['lag_deg']:.3f} deg")
    if result.monitor is not None:
        print(prefix + result.monitor.line())


def _is_multichannel(reader: BagReader, args) -> bool:
    """True when the bag's pair (explicit or default) is two ChannelValues topics; False
    for a single-channel bag and for other errors (the single-channel path reports them)."""
    try:
        return multichannel_pair(reader, args.input, args.output) is not None
    except BagError as exc:
        if "ChannelValues" in str(exc):  # a mixed or malformed multi-channel request
            return True
        return False


def _main_channels(bag: Path, args, reader: BagReader) -> int:
    """The multi-channel form of :func:`main`: every channel analyzed, printed, written."""
    try:
        result = analyze_channels(bag, args.input, args.output, channels=args.channels,
                                  sample_rate_hz=args.sample_rate_hz,
                                  use_stamps=args.use_stamps, dead_band=args.dead_band,
                                  n_points=args.n_points, max_loop_s=args.max_loop_s,
                                  reader=reader)
    except (BagError, ValueError) as exc:
        print(f"phaser-ros analyze: error: {exc}", file=sys.stderr)
        return 2
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"{result.bag}: {len(result.channels)} channels ({', '.join(result.channels)}), "
          f"{result.input} -> {result.output}")
    for name, a in result.per_channel.items():
        for note in a.notes:
            print(f"note: channel {name}: {note}", file=sys.stderr)
        _print_analysis(a, args.quiet, prefix=f"[{name}] ")
    try:
        if args.json:
            Path(args.json).write_text(json.dumps(result.to_json(), indent=1) + "\n")
            print(f"json: {args.json}")
        if args.plots:
            for name, a in result.per_channel.items():
                if a.loops:
                    for p in write_plots(a, Path(args.plots) / name):
                        print(f"plot: {p}")
    except OSError as exc:
        print(f"phaser-ros analyze: error: cannot write output: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: Optional[list[str]] = None) -> int:
    """``phaser-ros analyze BAG [--input ...] [--output ...] [--json FILE] [--plots DIR]``."""
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    bag = Path(args.bag)
    for what, value in (("--json", args.json), ("--plots", args.plots)):
        if value and bag.exists() and _inside(Path(value), bag):
            print(f"phaser-ros analyze: error: {what} {value} is inside the bag {bag}; "
                  "nothing is written into a bag being read", file=sys.stderr)
            return 2
    try:
        reader = BagReader(bag)
    except BagError as exc:
        print(f"phaser-ros analyze: error: {exc}", file=sys.stderr)
        return 2
    with reader:
        if args.channels is not None or _is_multichannel(reader, args):
            return _main_channels(bag, args, reader)
        try:
            result = analyze_bag(bag, args.input, args.output,
                                 sample_rate_hz=args.sample_rate_hz, use_stamps=args.use_stamps,
                                 dead_band=args.dead_band, n_points=args.n_points,
                                 max_loop_s=args.max_loop_s, reader=reader)
        except (BagError, ValueError) as exc:
            print(f"phaser-ros analyze: error: {exc}", file=sys.stderr)
            return 2
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    _print_analysis(result, args.quiet)
    try:
        if args.json:
            Path(args.json).write_text(json.dumps(result.to_json(), indent=1) + "\n")
            print(f"json: {args.json}")
        if args.plots:
            for p in write_plots(result, Path(args.plots)):
                print(f"plot: {p}")
    except OSError as exc:
        print(f"phaser-ros analyze: error: cannot write output: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
