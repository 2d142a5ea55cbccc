"""The identify node: runs an excitation plan on an actuator over ROS 2.

:class:`RosIdentifier` publishes the plan's commands (``msg_defs/StampedScalar``,
each labelled with its segment) in reply to the actuator's displacement
samples, received by a thread of its own (:mod:`phaser_ros.ros.direct`),
pairs them (:func:`phaser_ros.core.actuator_id.pair_samples`), watches the
safety limits and ramps to rest at the end, on abort or on Ctrl-C.  The
protocol is described in :mod:`phaser_ros.apps.identify`.

With ``channel`` it identifies one channel of a multi-channel actuator
(``multi_actuator``): the commands are ``msg_defs/ChannelValues`` holding
every other channel at its rest value, and the channel's value is taken from
each ``displacement`` / ``command_applied`` ``ChannelValues``; a message
whose number of values is not the actuator's is skipped and counted
(``DirectSubscription.undecodable``).
"""

from __future__ import annotations

import gc
import math
import sys
import threading
import time

import numpy as np

from ..core.actuator_id import IdentificationError, Record, margin_runs_to_remeasure, pair_samples
from ..core.excitation import (LABEL_PREFIX, ExcitationPlan, ExcitationSegment, segment_label,
                               with_repeats)
from .stamps import set_stamp, stamp_to_ns

__all__ = ["RosIdentifier", "format_hms", "ChannelSample"]


class _Stamp:
    __slots__ = ("sec", "nanosec")

    def __init__(self, sec: int, nanosec: int) -> None:
        self.sec, self.nanosec = sec, nanosec


class _Header:
    __slots__ = ("stamp", "frame_id")

    def __init__(self, sec: int, nanosec: int) -> None:
        self.stamp, self.frame_id = _Stamp(sec, nanosec), ""


class ChannelSample:
    """One channel's value of a ``ChannelValues`` sample, shaped as a ``StampedScalar``
    (``header.stamp``, ``header.frame_id`` empty, ``value``)."""

    __slots__ = ("header", "value")

    def __init__(self, sec: int, nanosec: int, value: float) -> None:
        self.header, self.value = _Header(sec, nanosec), value

    @staticmethod
    def decoder(index: int, count: int):
        """CDR bytes of a ``ChannelValues`` of ``count`` values -> the sample of channel
        ``index``; ``ValueError`` for another number of values."""
        from .channels import read_channel_values

        def decode(data: bytes) -> "ChannelSample":
            sec, nsec, values = read_channel_values(data)
            if len(values) != count:
                raise ValueError(f"{len(values)} values, the actuator has {count} channels")
            return ChannelSample(sec, nsec, values[index])

        return decode


# ---------------------------------------------------------------------------
# ROS run
# ---------------------------------------------------------------------------
class _Progress:
    """A progress bar with the time left, on stderr (in place on a terminal)."""

    def __init__(self, total_s: float, stream=None, width: int = 30) -> None:
        self.total = max(total_s, 1e-9)
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = width
        self._last_line = ""
        self._last_seg = None
        self._t_wall0 = time.monotonic()

    def update(self, t_s: float, seg: ExcitationSegment | None, extra: str = "") -> None:
        frac = min(max(t_s / self.total, 0.0), 1.0)
        n = int(round(frac * self.width))
        wall = time.monotonic() - self._t_wall0
        # the excitation advances slower than the wall clock when the actuator holds
        pace = wall / t_s if t_s > 1.0 else 1.0
        left = max(self.total - t_s, 0.0) * max(pace, 1.0)
        what = (f"{seg.kind} A={seg.amplitude:g} f={seg.frequency_hz:g} Hz" if seg is not None
                else "rest")
        line = (f"[{'#' * n}{'-' * (self.width - n)}] {100 * frac:5.1f} %  {what:<34s} "
                f"elapsed {format_hms(time.monotonic() - self._t_wall0)}  left ~{format_hms(left)}{extra}")
        if self.tty:
            self.stream.write("\r" + line[:150].ljust(len(self._last_line)))
            self.stream.flush()
        elif seg is not None and (self._last_seg is None or seg.index != self._last_seg):
            self.stream.write(line + "\n")
            self.stream.flush()
        self._last_line = line[:150]
        self._last_seg = None if seg is None else seg.index

    def close(self) -> None:
        if self.tty and self._last_line:
            self.stream.write("\n")
            self.stream.flush()


def format_hms(s: float) -> str:
    """``m:ss`` or ``h:mm:ss`` of ``s`` seconds."""
    s = int(round(s))
    if s >= 3600:
        return f"{s // 3600:d}:{(s % 3600) // 60:02d}:{s % 60:02d}"
    return f"{s // 60:d}:{s % 60:02d}"


class RosIdentifier:
    """Runs a plan on an actuator over ROS 2 (see the module docstring).

    Parameters
    ----------
    plan : ExcitationPlan
        What to play; its ``fs_hz`` is the actuator's rate.
    command_topic, displacement_topic, applied_topic : str
        Topics; ``applied_topic`` is used if something publishes it.
    max_displacement : float or None
        Abort limit on ``|y - y_rest|`` (output units).
    rest_command : float
        Command at rest (input units).
    ramp_s : float
        Ramp to rest (s).
    stall_timeout_s : float
        Abort when no displacement arrives for this long (s).
    discovery_timeout_s : float
        Wait this long for the actuator (s).
    progress : bool
        Show the progress bar.
    margin_retries : int
        At the plan's end, margin runs in which the applied commands departed
        from the plan (:func:`~phaser_ros.core.actuator_id.margin_runs_to_remeasure`)
        are played again, after a pause at rest, up to this many rounds.
    channel : int, optional
        Identify this channel (index into ``channel_rest``) of a multi-channel
        actuator: the topics carry ``msg_defs/ChannelValues``.
    channel_rest : sequence of float
        With ``channel``: every channel's value while this one is excited (the
        others stay there; input units); ``rest_command`` replaces the
        channel's own.
    lead_ticks : int
        0: reply to each displacement sample with the next command (the
        excitation pauses while replies are late). N > 0: the excitation runs
        on the actuator's ticks, each command sent N ticks ahead, stamped for
        its tick (the actuator must queue them: its ``command_queue``); a
        late or lost delivery is then a command the actuator estimates, not a
        pause, and the analysis pairs by the tick stamps.
    """

    def __init__(self, plan: ExcitationPlan, command_topic: str = "command",
                 displacement_topic: str = "displacement", applied_topic: str = "command_applied",
                 max_displacement: float | None = None, rest_command: float = 0.0,
                 ramp_s: float = 0.5, stall_timeout_s: float = 1.0,
                 discovery_timeout_s: float = 20.0,
                 progress: bool = True, rest_probe_s: float = 0.5, node_name: str = "identify",
                 log=None, margin_retries: int = 3, channel: int | None = None,
                 channel_rest=(), lead_ticks: int = 0) -> None:
        if not (isinstance(lead_ticks, int) and lead_ticks >= 0):
            raise ValueError(f"lead_ticks must be an integer >= 0, got {lead_ticks!r}")
        self.lead_ticks = lead_ticks
        self._next_i = 0  # lead_ticks: the next tick (from the plan start) without a command
        if not (isinstance(margin_retries, int) and margin_retries >= 0):
            raise ValueError(f"margin_retries must be an integer >= 0, got {margin_retries!r}")
        self.channel = channel
        self.channel_rest = [float(v) for v in channel_rest]
        if channel is not None:
            if not 0 <= channel < len(self.channel_rest):
                raise ValueError(f"channel {channel!r} is not an index into the "
                                 f"{len(self.channel_rest)} channels")
            if not all(math.isfinite(v) for v in self.channel_rest):
                raise ValueError(f"channel_rest must be finite, got {self.channel_rest!r}")
            self.channel_rest[channel] = float(rest_command)
        self.plan = plan
        self.margin_retries = margin_retries
        self.remeasured: list[list[tuple[float, float]]] = []  # per round: (amplitude, f)
        self.topics = (command_topic, displacement_topic, applied_topic)
        if max_displacement is not None and not (math.isfinite(max_displacement)
                                                 and max_displacement > 0):
            raise ValueError(f"max_displacement must be finite and > 0, got {max_displacement!r}")
        self.max_displacement = max_displacement
        self.rest_command = float(rest_command)
        self.ramp_s = float(ramp_s)
        self.stall_timeout_s = float(stall_timeout_s)
        self.discovery_timeout_s = float(discovery_timeout_s)
        self.show_progress = progress
        self.rest_probe_s = float(rest_probe_s)
        self.node_name = node_name
        self.log = log if log is not None else (lambda text: print(text, file=sys.stderr))
        self.period_ns = int(round(1e9 / plan.fs_hz))
        # logs (appended by the receive thread only)
        self.disp: list[tuple[int, int, float]] = []  # (stamp, receive, value)
        self.applied: list[tuple[int, float, int]] = []  # (stamp, value, receive)
        self.sent: list[tuple[int, int, float, int]] = []  # (publish, target stamp, value, seg)
        self.state = "waiting"
        self.abort_reason: str | None = None
        self.start_ns: int | None = None
        self.y_rest = math.nan
        self.frame_id = ""
        #: the segment label of each plan segment (the command's frame_id), from the start
        self.labels: dict[int, str] = {}
        self._last_rx = time.monotonic()
        self._ramp_from = 0.0
        self._ramp_t0: int | None = None
        self._last_u = self.rest_command
        self.stale = 0
        self.keep_alive_sent = 0
        self._pub_lock = threading.Lock()
        # commands sent ahead: the receive thread advances the tick counters (_n, _next_i);
        # the main thread moves them when it appends margin runs to play again or rests
        self._ahead_lock = threading.Lock()
        self._last_pub = None
        self._lat_floor = 10**9
        self._n = 0
        fs = float(plan.fs_hz)
        self._fs_int = int(fs) if fs == int(fs) and 1_000_000_000 % int(fs) == 0 else 0
        self._stop = threading.Event()

    def _tau_ns(self, n: int) -> int:
        """Excitation time of plan sample ``n`` (ns from the plan start)."""
        if self._fs_int:
            return (n * 1_000_000_000) // self._fs_int
        return int(round(n * 1e9 / self.plan.fs_hz))

    # -------------------------------------------------------------- callbacks
    def _publish(self, value: float, target_ns: int, seg: int, label: str,
                 stamp_ns: int | None = None) -> None:
        """Publish ``value`` stamped ``stamp_ns`` (default ``target_ns``); log it with
        ``target_ns`` (the excitation time of a plan command)."""
        with self._pub_lock:
            msg = self._msg
            if self.channel is None:
                msg.value = float(value)
            else:
                self._values[self.channel] = float(value)
                msg.values = self._values
            set_stamp(msg.header, target_ns if stamp_ns is None else stamp_ns)
            msg.header.frame_id = label
            t_pub = time.time_ns()
            self.pub.publish(msg)
            self._last_u = value
            self._last_pub = (value, target_ns, seg, label, time.monotonic(), stamp_ns)
            self.sent.append((t_pub, target_ns, float(value), seg))

    def _keep_alive(self) -> None:
        """Re-send the last command while the actuator sends no samples (its loop stalled).

        The reactive excitation publishes only in reply to samples; an
        actuator whose loop stalls longer than its command timeout would then
        apply its safe command when it resumes -- a jump that rewrites the
        hysteresis memory.  Re-sending the same command (same excitation
        time) keeps it fresh: to the plant that is a hold.
        """
        period = max(0.02, 4.0 / self.plan.fs_hz)
        while not self._stop.wait(period):
            last = self._last_pub
            if last is None or self.state not in ("probing", "running", "ramping", "checking"):
                continue
            if time.monotonic() - last[4] >= period:
                self._publish(last[0], last[1], last[2], last[3], last[5])
                self.keep_alive_sent += 1

    def _on_applied(self, msg) -> None:
        st = msg.header.stamp
        self.applied.append((stamp_to_ns(st), msg.value, time.time_ns()))

    def abort(self, reason: str) -> None:
        """Stop the plan: ramp to rest (callable from any thread)."""
        if self.abort_reason is None and self.state not in ("done",):
            self.abort_reason = reason
        if self.state in ("waiting", "probing"):
            self.state = "done"
        elif self.state in ("running", "checking"):
            self._begin_ramp()

    def _begin_ramp(self) -> None:
        if self.lead_ticks and self.start_ns is not None:
            # the commands already sent ahead are replaced: the ramp starts at the next tick
            # from the command now applied, not after the queued plan has played out
            self._resend_outstanding(self._applied_now())
        self._ramp_from = self._last_u
        self._ramp_t0 = None
        self.state = "ramping"

    # ------------------------------------------------------- commands sent ahead
    def _tick_ns(self, i: int) -> int:
        """Deadline of tick ``i`` from the plan start (lead_ticks; ns, wall clock)."""
        return self.start_ns + self._tau_ns(i)

    def _applied_now(self) -> float:
        """The command the actuator applied last (its echo), else the last one sent."""
        return self.applied[-1][1] if self.applied else self._last_u

    def _current_tick(self) -> int:
        """The tick (from the plan start) of the newest displacement sample."""
        return int((self.disp[-1][0] - self.start_ns) // self.period_ns) if self.disp else -1

    def _resend_outstanding(self, value: float) -> None:
        """Replace every command sent ahead for a tick not yet run by ``value`` (the actuator
        replaces a queued command by one with its stamp)."""
        half = self.period_ns // 2
        for i in range(max(0, self._current_tick() + 1), self._next_i):
            t = self._tick_ns(i)
            self._publish(value, t, -1, f"{LABEL_PREFIX}:rest", t - half)
        self._next_i = max(self._next_i, self._current_tick() + 1)

    def _send_ahead(self, t_k: int) -> None:
        """Commands for every tick up to ``lead_ticks`` after the sample stamped ``t_k``."""
        half = self.period_ns // 2
        horizon = t_k + self.lead_ticks * self.period_ns
        while self.state in ("running", "checking", "ramping"):
            i = self._next_i
            t = self._tick_ns(i)
            if t > horizon:
                return
            tau_ns = self._tau_ns(i)
            if self.state == "running" and tau_ns * 1e-9 >= self.plan.duration_s:
                if len(self.remeasured) < self.margin_retries and self.plan.of_kind("margin"):
                    self._check_from = time.monotonic()
                    self.state = "checking"
                else:
                    self._ramp_from, self._ramp_t0, self.state = self._last_u, None, "ramping"
            if self.state == "running":
                u, si = self.plan.command(tau_ns * 1e-9)
                self._publish(self.rest_command + u, t, si,
                              self.labels.get(si, f"{LABEL_PREFIX}:rest"), t - half)
            elif self.state == "checking":
                self._publish(self.rest_command, t, -1, f"{LABEL_PREFIX}:rest", t - half)
            else:
                if self._ramp_t0 is None:
                    self._ramp_t0 = t
                dt = (t - self._ramp_t0) * 1e-9
                w = min(1.0, dt / self.ramp_s) if self.ramp_s > 0 else 1.0
                u = self._ramp_from + (self.rest_command - self._ramp_from) * w
                self._publish(u, t, -1, f"{LABEL_PREFIX}:rest", t - half)
                if dt >= self.ramp_s + 0.2:
                    self.state = "done"
            self._next_i = i + 1
            self._n = self._next_i

    def _on_disp(self, msg) -> None:
        st = msg.header.stamp
        t_k = stamp_to_ns(st)
        rx = time.time_ns()
        y = msg.value
        self.disp.append((t_k, rx, y))
        self._last_rx = time.monotonic()
        if not self.frame_id:
            self.frame_id = msg.header.frame_id
        state = self.state
        if state == "waiting":
            return
        if not math.isfinite(y):
            self.abort(f"non-finite displacement {y!r}")
            state = self.state
        elif (self.max_displacement is not None and math.isfinite(self.y_rest)
              and abs(y - self.y_rest) > self.max_displacement):
            self.abort(f"displacement {y:.6g} is {abs(y - self.y_rest):.6g} from rest "
                       f"({self.y_rest:.6g}), beyond --max-displacement {self.max_displacement:g}")
            state = self.state
        # reply only to a fresh sample, early enough for the reply to reach the actuator
        # before its next cycle (twice the transport-latency floor plus 50 us of margin);
        # otherwise the actuator holds its command one more cycle -- a hold, detected and
        # harmless -- rather than receiving a late command it might apply a cycle late
        lat = rx - t_k
        if 0 <= lat < self._lat_floor:
            self._lat_floor = lat
        if (lat >= self.period_ns - 2 * self._lat_floor - 50_000 and state != "ramping"
                and not (self.lead_ticks and state in ("running", "checking"))):
            self.stale += 1
            return
        target = t_k + self.period_ns
        if self.lead_ticks and state in ("running", "checking", "ramping"):
            with self._ahead_lock:
                self._send_ahead(t_k)
            return
        if state == "checking":  # the plan has ended at zero: hold the rest command
            self._publish(self.rest_command, target, -1, f"{LABEL_PREFIX}:rest")
            return
        if state == "probing":
            self._publish(self.rest_command, target, -1, f"{LABEL_PREFIX}:rest")
            if t_k - self._probe_t0 >= self.rest_probe_s * 1e9 and len(self.disp) > 10:
                ys = [v for (_, _, v) in self.disp[self._probe_i0:]]
                self.y_rest = float(np.median(ys)) if ys else math.nan
                if self.lead_ticks:
                    # the actuator's tick grid: its earliest-stamped samples lie just after
                    # their deadlines; the plan starts at the tick after the next one
                    st = np.array([d[0] for d in self.disp[self._probe_i0:]], dtype=np.int64)
                    per = self.period_ns
                    phase = int(np.min((st - st[0] + per // 2) % per))
                    ref = int(st[0]) - per // 2 + phase
                    target = ref + ((t_k - ref) // per + 2) * per
                self.labels = {sg.index: segment_label(sg, target) for sg in self.plan.segments}
                self._n = self._next_i = 0
                self.start_ns = target
                self.state = "running"
                if self.lead_ticks:
                    with self._ahead_lock:
                        self._send_ahead(t_k)
            return
        if state == "running":
            # the excitation's own clock: sample n of the plan, one per reply, so that a
            # late reply or an actuator stall holds the excitation instead of skipping it
            tau_ns = self._tau_ns(self._n)
            tau = tau_ns * 1e-9
            if tau >= self.plan.duration_s:
                if len(self.remeasured) < self.margin_retries and self.plan.of_kind("margin"):
                    # at rest while the main thread looks for margin runs to play again
                    self._check_from = time.monotonic()
                    self.state = "checking"
                    self._publish(self.rest_command, target, -1, f"{LABEL_PREFIX}:rest")
                    return
                self._begin_ramp()
                state = "ramping"
            else:
                u, si = self.plan.command(tau)  # (0, -1) outside every segment
                self._publish(self.rest_command + u, self.start_ns + tau_ns, si,
                              self.labels.get(si, f"{LABEL_PREFIX}:rest"))
                self._n += 1
                return
        if state == "ramping":
            if self._ramp_t0 is None:
                self._ramp_t0 = target
            dt = (target - self._ramp_t0) * 1e-9
            if dt < self.ramp_s:
                w = dt / self.ramp_s if self.ramp_s > 0 else 1.0
                u = self._ramp_from + (self.rest_command - self._ramp_from) * w
            else:
                u = self.rest_command
                if dt >= self.ramp_s + 0.2:
                    self.state = "done"
            self._publish(u, target, -1, f"{LABEL_PREFIX}:rest")

    # -------------------------------------------------------------------- run
    def run(self) -> Record:
        """Play the plan; return the paired record (also after an abort).

        Raises
        ------
        IdentificationError
            No actuator found, or the run was aborted (``abort_reason``), after
            the actuator was returned to rest.
        """
        import rclpy
        from rclpy.context import Context
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions

        from msg_defs.msg import ChannelValues, StampedScalar
        from .direct import DirectSubscription
        from .qos import CONTROL_QOS

        ctx = Context()
        rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node(self.node_name, context=ctx)
        msg_type = StampedScalar if self.channel is None else ChannelValues
        self._msg = msg_type()
        self._values = list(self.channel_rest)
        self.pub = node.create_publisher(msg_type, self.topics[0], CONTROL_QOS)
        # same reliability/durability as CONTROL_QOS (matches the actuator's best-effort
        # publisher); a deeper queue so that a busy moment does not drop samples
        sub_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                             reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)
        # taken by a receive thread that sleeps in rcl_wait (GIL released) and replies the
        # moment a sample is there: an executor adds ~140 us of CPU per message and its
        # scheduling jitter, and every reply later than the actuator's next tick is a hold
        decoder = None if self.channel is None else ChannelSample.decoder(
            self.channel, len(self.channel_rest))
        self._disp_sub = DirectSubscription(node, msg_type, self.topics[1], sub_qos,
                                            decoder=decoder)
        self._applied_sub = DirectSubscription(node, msg_type, self.topics[2], sub_qos,
                                               decoder=decoder)
        spinner = threading.Thread(target=self._receive, args=(ctx,), daemon=True,
                                   name="identify-receive")
        spinner.start()
        keeper = threading.Thread(target=self._keep_alive, daemon=True, name="identify-keep-alive")
        keeper.start()
        progress = _Progress(self.plan.duration_s) if self.show_progress else None
        interrupted = 0
        # the reply to each sample must leave within a fraction of a period: a full
        # collection over the growing sample logs (10^5..10^6 tuples) stalls all threads for
        # milliseconds, i.e. held commands. The run creates no reference cycles: collect
        # once, freeze what exists, and collect again after the run.
        gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            self._wait_for_actuator(node)
            self._probe_i0 = len(self.disp)
            self._probe_t0 = self.disp[-1][0]
            self.state = "probing"
            while self.state != "done":
                try:
                    self._watch(progress)
                except KeyboardInterrupt:
                    interrupted += 1
                    if interrupted == 1:
                        self.log("\ninterrupted: returning the actuator to rest (Ctrl-C again to "
                                 "send the rest command at once)")
                        self.abort("interrupted (SIGINT)")
                    else:
                        break
        finally:
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            if progress is not None:
                progress.close()
            self.state = "done"  # no more replies or keep-alive re-sends: rest only
            self._rest_now()
            self._stop.set()
            spinner.join(2.0)
            keeper.join(2.0)
            if not spinner.is_alive():
                self._drain()  # the echoes of the last samples
                self._disp_sub.destroy()
                self._applied_sub.destroy()
            node.destroy_node()
            rclpy.try_shutdown(context=ctx)
        if interrupted and self.abort_reason is None:
            self.abort_reason = "interrupted (SIGINT)"
        record = self.record()
        if self.abort_reason:
            raise IdentificationError(f"identification aborted: {self.abort_reason}; the actuator "
                                      f"was returned to rest ({self.rest_command:g})")
        return record

    def _receive(self, ctx) -> None:
        """Receive thread: wait for displacement samples, reply to each, log the echoes."""
        while not self._stop.is_set() and ctx.ok():
            try:
                self._disp_sub.wait(0.05)
                self._drain()
            except Exception as exc:  # noqa: BLE001 - stop the run, report it
                self.abort(f"receive error: {exc!r}")
                if self.state != "ramping":
                    self.state = "done"
                time.sleep(0.01)

    def _drain(self) -> None:
        """Handle every displacement sample and applied-command echo waiting."""
        self._disp_sub.drain(self._on_disp, limit=10**6)
        self._applied_sub.drain(self._on_applied, limit=10**6)

    def _wait_for_actuator(self, node) -> None:
        end = time.monotonic() + self.discovery_timeout_s
        while time.monotonic() < end:
            if self.pub.get_subscription_count() > 0 and len(self.disp) >= 20:
                self._check_rate()
                return
            time.sleep(0.05)
        raise IdentificationError(
            f"no actuator: after {self.discovery_timeout_s:g} s, {len(self.disp)} samples on "
            f"{self.topics[1]!r} and {self.pub.get_subscription_count()} subscriber(s) of "
            f"{self.topics[0]!r} (is the actuator running on this ROS_DOMAIN_ID?)")

    def _check_rate(self) -> None:
        """The actuator's sample period (median of recent stamps) must match the plan's rate."""
        st = np.array([d[0] for d in self.disp[-20:]], dtype=float)
        per = float(np.median(np.diff(st))) * 1e-9
        if per > 0 and abs(per * self.plan.fs_hz - 1.0) > 0.2:
            raise IdentificationError(
                f"the actuator samples every {per * 1e3:.3g} ms ({1 / per:.4g} Hz), the plan "
                f"expects {self.plan.fs_hz:g} Hz: pass --rate-hz")

    def _remeasure_or_finish(self) -> None:
        """At the plan's end (state ``checking``): append the margin runs to play again, or ramp.

        Runs on the main thread while the receive thread holds the actuator
        at rest; waits a few cycles first, for the echoes of the last samples.
        """
        if time.monotonic() - self._check_from < max(0.1, 20.0 / self.plan.fs_hz):
            return
        rec = pair_samples(list(self.disp), list(self.applied), list(self.sent), self.start_ns,
                           self.plan.fs_hz, "ros")
        again = margin_runs_to_remeasure(rec, self.plan)
        if not again or self.state != "checking":
            if self.state == "checking":
                self._begin_ramp()
            return
        with self._ahead_lock:  # the receive thread sends nothing meanwhile (lead_ticks)
            self._append_runs(again)

    def _append_runs(self, again) -> None:
        """Append the margin runs ``again`` to the plan (state ``checking``: the actuator at
        rest) and run them."""
        self.remeasured.append([(s.amplitude, s.frequency_hz) for s in again])
        if self.lead_ticks:  # at the next tick not yet sent; on the plan's own sample grid
            self._n = self._next_i = self._next_i + self.lead_ticks
        start_s = self._tau_ns(self._n) * 1e-9  # the excitation clock resumes at its next sample
        plan = with_repeats(self.plan, again, start_s)
        labels = dict(self.labels)
        for seg in plan.segments[len(self.plan.segments):]:
            labels[seg.index] = segment_label(seg, self.start_ns)
        runs: dict[float, list[str]] = {}
        for s in again:
            runs.setdefault(s.amplitude, []).append(f"{s.frequency_hz:g}")
        self.log("identify: re-measuring the margin runs whose commands departed from the plan: "
                 + "; ".join(f"A={a:g} at {', '.join(fs)} Hz" for a, fs in runs.items())
                 + f" (round {len(self.remeasured)} of at most {self.margin_retries})")
        self.labels = labels
        self.plan = plan
        if self.state == "checking":
            self.state = "running"

    def _watch(self, progress) -> None:
        time.sleep(0.1)
        if self.state == "checking":
            self._remeasure_or_finish()
        if self.state in ("running", "ramping", "probing", "checking") and (
                time.monotonic() - self._last_rx > self.stall_timeout_s):
            self.abort(f"no displacement for {self.stall_timeout_s:g} s (stalled stream)")
            self.state = "done"
        if progress is not None and self.start_ns is not None:
            tau = self._n / self.plan.fs_hz
            progress.update(tau, self.plan.segment_at(tau))

    def _rest_now(self) -> None:
        """Publish the rest command directly, a few times (best effort); commands sent ahead
        for later ticks are replaced by it first."""
        try:
            if self.lead_ticks and self.start_ns is not None:
                with self._ahead_lock:
                    self._next_i += self.lead_ticks  # also the ticks a late stream might reach
                    self._resend_outstanding(self.rest_command)
            for _ in range(10):
                self._publish(self.rest_command, time.time_ns(), -1, f"{LABEL_PREFIX}:rest")
                time.sleep(0.01)
        except Exception as exc:  # noqa: BLE001 - shutting down anyway
            self.log(f"could not publish the rest command: {exc!r}")

    # ------------------------------------------------------------- pairing
    def record(self) -> Record:
        """Pair the logs into a :class:`Record` (see "Pairing" in the module docstring)."""
        rec = pair_samples(self.disp, self.applied, self.sent, self.start_ns, self.plan.fs_hz,
                           "ros")
        rec.stats["stale_replies_skipped"] = self.stale
        rec.stats["keep_alive_resent"] = self.keep_alive_sent
        if self.channel is not None:
            rec.stats["channel"] = self.channel
            rec.stats["channel_messages_refused"] = self.undecodable
        return rec

    @property
    def undecodable(self) -> int:
        """Received messages skipped because they did not decode (or, with ``channel``, held
        another number of values)."""
        return sum(getattr(self, name).undecodable for name in ("_disp_sub", "_applied_sub")
                   if hasattr(self, name))
