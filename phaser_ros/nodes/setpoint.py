"""Setpoint generator node: sine, triangle, steps, Fig. 18, sweeps, stepped-sine plans.

Publishes ``setpoint`` (``std_msgs/Float64``, reliable depth 1, plant output
units) at ``rate_hz`` from a fixed-rate thread, evaluating
:class:`phaser_ros.core.signals.SetpointGenerator` at the elapsed real time
since the signal started. With ``stamped`` true it publishes
``setpoint_stamped`` (``msg_defs/StampedScalar``, best effort depth 20)
instead: at each cycle the signal's value ``preview_periods`` periods ahead,
stamped with that instant (wall clock; values on the loop's deadline grid),
so the controller has every period's sample before its period comes, even
when a sample is a period or two late in transit (an unstamped 1 kHz stream
that misses a period makes the loop run on the previous reference: an error
step that rings the plant's resonance). Kinds: ``sine``, ``triangle`` (``amplitude``,
``frequency_hz``, ``offset``, ``phase_deg``); ``steps`` (``levels``,
``hold_s``); ``fig18`` (the paper's Fig. 18 signal of decreasing amplitude
and increasing frequency as plateaus: ``amplitudes``, ``frequencies_hz``,
``periods_per_plateau``); ``fig18_continuous`` (``amplitude`` ->
``amplitude_end``, ``frequency_hz`` -> ``f_end_hz`` over ``duration_s``);
``sweep`` (log sine sweep ``frequency_hz`` -> ``f_end_hz`` over
``duration_s``); ``stepped_sine`` (plan over ``amplitudes`` x
``frequencies_hz``, ``periods`` measured after ``settle_periods``).
Finite kinds hold their final value at the end (or restart if ``repeat``).

Periodic signals start at their minimum ``offset - amplitude`` (a reversal,
so every later max -> min -> max cycle is a clean loop). With
``start_signal`` false, or after ``~/stop`` (``std_srvs/Trigger``: stop and
rewind), the node publishes the signal's value at t = 0 -- a step to it, so
the plant can settle there -- until ``~/start`` (``std_srvs/Trigger``), which
(re)starts the signal from t = 0. Changing any signal parameter builds a new
generator in the on-set callback (refused with the reason if invalid) and
restarts it (immediately if ``start_signal``, else at ``~/start``).

Managed node (docs/lifecycle.md): ``configure`` builds the generator and
starts the loop; the setpoint publisher is a lifecycle publisher, so only an
*active* node publishes; ``activate`` (re)starts the signal from t = 0 if
``start_signal`` (else holds its t = 0 value until ``~/start``),
``deactivate`` stops and rewinds it. ``autostart`` (default true) walks the
node to active at start. (``start_signal`` was called ``autostart`` before
the nodes were managed; ``autostart`` is now the lifecycle parameter.)
"""

from __future__ import annotations

import sys

from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from msg_defs.msg import StampedScalar

from phaser_ros.core.signals import SetpointGenerator
from phaser_ros.ros.base import AUTOSTART, PhaserNode, check_phase, monotonic
from phaser_ros.ros.diagnostics import OK, FunctionCheck, LoopTimingCheck, Status
from phaser_ros.ros.params import LiveParameters, ParamSpec
from phaser_ros.ros.qos import SETPOINT_QOS, SETPOINT_STREAM_QOS
from phaser_ros.ros.runtime import now_ns, run_node
from phaser_ros.ros.stamps import set_stamp, stamp_to_ns

__all__ = ["SetpointNode", "PARAMETERS", "SIGNAL_PARAMETERS", "build_generator", "main"]

SIGNAL_PARAMETERS = (
    ParamSpec("kind", "sine", "signal family", choices=SetpointGenerator.KINDS),
    ParamSpec("amplitude", 1.0, "peak amplitude (sine, triangle, sweep; start of "
              "fig18_continuous)", units="output units", range=(0.0, 1e6)),
    ParamSpec("frequency_hz", 1.0, "frequency (sine, triangle; start of sweep and "
              "fig18_continuous)", units="Hz", range=(1e-6, 1e4)),
    ParamSpec("offset", 0.0, "mean value added to every kind", units="output units",
              range=(-1e6, 1e6)),
    ParamSpec("phase_deg", 0.0, "phase of sine/triangle (0 = start at the minimum)",
              units="deg", range=(-360.0, 360.0)),
    ParamSpec("levels", [0.0, 1.0], "steps: successive levels", units="output units",
              range=(-1e6, 1e6), min_length=1),
    ParamSpec("hold_s", 1.0, "steps: time each level is held", units="s", range=(1e-3, 1e6)),
    ParamSpec("amplitudes", [4.2, 3.0, 2.0, 1.2, 0.6],
              "fig18 / stepped_sine: peak amplitudes (fig18: decreasing)",
              units="output units", range=(0.0, 1e6), min_length=1),
    ParamSpec("frequencies_hz", [0.5, 0.707, 1.0, 1.414, 2.0],
              "fig18 / stepped_sine: frequencies (fig18: one per amplitude, increasing)",
              units="Hz", range=(1e-6, 1e4), min_length=1),
    ParamSpec("periods_per_plateau", 3, "fig18: whole periods per plateau", range=(3, 100000)),
    ParamSpec("periods", 3, "stepped_sine: measured periods per segment", range=(1, 100000)),
    ParamSpec("settle_periods", 2, "stepped_sine: settling periods per segment",
              range=(0, 100000)),
    ParamSpec("amplitude_end", 0.5, "fig18_continuous: final amplitude",
              units="output units", range=(1e-9, 1e6)),
    ParamSpec("f_end_hz", 10.0, "sweep / fig18_continuous: final frequency", units="Hz",
              range=(1e-6, 1e4)),
    ParamSpec("duration_s", 20.0, "sweep / fig18_continuous: duration", units="s",
              range=(1e-3, 1e6)),
    ParamSpec("repeat", False, "finite kinds: restart at the end instead of holding"),
)

PARAMETERS = SIGNAL_PARAMETERS + (
    ParamSpec("stamped", False, "publish setpoint_stamped (msg_defs/StampedScalar, each "
              "sample stamped with its instant, preview_periods ahead) instead of setpoint "
              "(std_msgs/Float64)", read_only=True),
    ParamSpec("preview_periods", 2, "stamped: how many periods ahead each sample is sent",
              range=(0, 1000), read_only=True),
    ParamSpec("start_signal", True, "start the signal at activation and after a signal "
              "change (else hold its t=0 value until ~/start)"),
    ParamSpec("rate_hz", 1000.0, "publishing rate", units="Hz", range=(1.0, 20000.0),
              read_only=True),
    ParamSpec("spin_us", 0.0, "busy-wait before each deadline", units="us",
              range=(0.0, 500.0), read_only=True),
    ParamSpec("phase_us", 0.0,
              "loop phase: deadlines phase_us after each multiple of the period on the "
              "host's CLOCK_MONOTONIC; -1 = not aligned", units="us", range=(-1.0, 1e6),
              read_only=True),
    ParamSpec("rt_priority", 0, "SCHED_FIFO priority of the loop thread; 0 = normal scheduling",
              range=(0, 99), read_only=True),
    ParamSpec("loop_cpu", -1, "pin the loop thread to this CPU; -1 = no affinity",
              range=(-1, 1023), read_only=True),
    ParamSpec("diagnostics_period_s", 1.0, "period of /diagnostics reports", units="s",
              range=(0.05, 60.0), read_only=True),
    AUTOSTART,
)


def build_generator(values: dict, fs_hz: float) -> SetpointGenerator:
    """The :class:`SetpointGenerator` that ``values`` (the signal parameters) describe.

    Raises
    ------
    ValueError
        Invalid combination (e.g. fig18 amplitudes and frequencies of unequal
        length, a frequency above the Nyquist rate of ``fs_hz``).
    """
    kind = values["kind"]
    common = dict(amplitude=values["amplitude"], frequency_hz=values["frequency_hz"],
                  offset=values["offset"])
    if kind in ("sine", "triangle"):
        return SetpointGenerator(kind, phase_deg=values["phase_deg"], fs_hz=fs_hz, **common)
    repeat = values["repeat"]
    if kind == "steps":
        return SetpointGenerator(kind, levels=list(values["levels"]), hold_s=values["hold_s"],
                                 fs_hz=fs_hz, offset=values["offset"], repeat=repeat)
    if kind == "fig18":
        return SetpointGenerator(kind, amplitudes=list(values["amplitudes"]),
                                 frequencies_hz=list(values["frequencies_hz"]),
                                 periods_per_plateau=values["periods_per_plateau"],
                                 fs_hz=fs_hz, offset=values["offset"], repeat=repeat)
    if kind == "stepped_sine":
        return SetpointGenerator(kind, amplitudes=list(values["amplitudes"]),
                                 frequencies_hz=list(values["frequencies_hz"]),
                                 periods=values["periods"],
                                 settle_periods=values["settle_periods"],
                                 fs_hz=fs_hz, offset=values["offset"], repeat=repeat)
    if kind == "sweep":
        return SetpointGenerator(kind, f2_hz=values["f_end_hz"],
                                 duration_s=values["duration_s"], fs_hz=fs_hz,
                                 repeat=repeat, **common)
    return SetpointGenerator(kind, amplitude_end=values["amplitude_end"],
                             f_end_hz=values["f_end_hz"], duration_s=values["duration_s"],
                             fs_hz=fs_hz, repeat=repeat, **common)


class SetpointNode(PhaserNode):
    """The setpoint generator (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("setpoint", **kwargs)
        self.params = LiveParameters(self, PARAMETERS, build=self._build, apply=self._apply,
                                     build_initial=False)
        p = self.params.values
        self.rate_hz = p["rate_hz"]
        check_phase(p["phase_us"], self.rate_hz)  # read-only: a refusal here is final (exit 2)
        self.stamped = bool(p["stamped"])
        self._ahead_s = p["preview_periods"] / self.rate_hz
        self._gen = None
        self.pub = None
        self.starts = 0
        # handoff executor thread -> loop thread
        self._pending = None
        self._start_requested = False
        self._stop_requested = False
        self.start_diagnostics(p["diagnostics_period_s"])
        self.autostart()
        # after autostart: a client that waits for this service finds the node active
        self.create_service(Trigger, "~/start", self._on_start)
        self.create_service(Trigger, "~/stop", self._on_stop)

    # ---------------------------------------------------------------- lifecycle
    def configure_node(self) -> None:
        p = self.params.values
        gen = build_generator(p, self.rate_hz)  # refused with the reason if invalid
        self._pending = None
        self._start_requested = self._stop_requested = False
        # loop-thread state
        self._gen = gen
        self._t0 = None  # start time of the running signal (monotonic s); None = holding
        self._hold = gen.value(0.0)
        self._value = self._hold
        # per-cycle trace for offline timing analysis (PHASER_ROS_TRACE_DIR; phaser_ros.ros.trace)
        self.start_trace(("deadline_ns", "t_ns", "stamp_ns", "pub_ns"), ("r",))
        # the reference the loop follows: a lifecycle publisher, silent unless active; made at
        # the first configure and kept (the events executor must not see it destroyed)
        self._msg = StampedScalar() if self.stamped else Float64()
        if self.pub is None and self.stamped:
            self.pub = self.create_lifecycle_publisher(StampedScalar, "setpoint_stamped",
                                                       SETPOINT_STREAM_QOS)
        elif self.pub is None:
            self.pub = self.create_lifecycle_publisher(Float64, "setpoint", SETPOINT_QOS)
        self.timing = self.updater.add(LoopTimingCheck("loop timing", self.rate_hz))
        self.updater.add(FunctionCheck("signal", self._signal_status))
        self.params.live = True
        self.start_loop(self.rate_hz, self._cycle, spin_s=p["spin_us"] * 1e-6,
                        rt_priority=p["rt_priority"], cpu=p["loop_cpu"],
                        phase_us=p["phase_us"])
        self.get_logger().info(
            f"{self._describe()} at {self.rate_hz:g} Hz on "
            + (f"setpoint_stamped, {p['preview_periods']} periods ahead" if self.stamped
               else "setpoint"))

    def activate_node(self) -> None:
        if self.params.values["start_signal"]:
            self._start_requested = True

    def deactivate_node(self) -> None:
        self._stop_requested = True

    def release_node(self) -> None:
        self.params.live = False
        self.stop_loop()
        self._gen = None
        self.drop_node_checks()

    def lifecycle_summary(self) -> str:
        state = self.lifecycle_state
        if state == "active":
            return "publishing " + ("setpoint_stamped" if self.stamped else "setpoint")
        return {"inactive": "configured, not publishing",
                "unconfigured": "not configured"}.get(state, "")

    def _describe(self) -> str:
        g = self._gen
        d = "" if g.duration_s is None else f", {g.duration_s:.3f} s"
        return f"signal {g.kind!r}{d}"

    # ------------------------------------------------------------- parameters
    def _build(self, values: dict, changed: set):
        if changed & {s.name for s in SIGNAL_PARAMETERS}:
            fs = values["rate_hz"]
            return build_generator(values, fs)
        return None

    def _apply(self, built, values: dict, changed: set) -> None:
        if built is not None:
            self._pending = built
            if values["start_signal"]:
                self._start_requested = True
            self.get_logger().info(f"new {built.kind!r} signal from {sorted(changed)}")

    # --------------------------------------------------------- executor side
    def _on_start(self, request, response):
        if self._gen is None:
            response.success = False
            response.message = f"{self.lifecycle_state}: no signal (configure first)"
            return response
        self._start_requested = True
        response.success = True
        g = self._pending or self._gen
        response.message = f"{g.kind} (re)started" + (
            "" if g.duration_s is None else f", duration {g.duration_s:.6g} s")
        return response

    def _on_stop(self, request, response):
        self._stop_requested = True
        response.success = True
        response.message = "stopped: holding the signal's start value until ~/start"
        return response

    # ------------------------------------------------------------- loop side
    def _cycle(self, t: float) -> None:
        pending = self._pending
        if pending is not None:
            self._pending = None
            self._gen = pending
            self._t0 = None
            self._hold = pending.value(0.0)
        if self._stop_requested:
            self._stop_requested = False
            self._t0 = None
            self._hold = self._gen.value(0.0)
        if self._start_requested:
            self._start_requested = False
            self._t0 = self.loop.deadline if self.stamped else t
            self.starts += 1
        t0 = self._t0
        msg = self._msg
        if self.stamped:  # the value at, stamped with, the instant preview_periods ahead
            at = self.loop.deadline + self._ahead_s
            r = self._hold if t0 is None else self._gen.value(at - t0)
            msg.value = r
            set_stamp(msg.header, now_ns() + int((at - monotonic()) * 1e9))
        else:
            r = self._hold if t0 is None else self._gen.value(t - t0)
            msg.data = r
        self._value = r
        self.pub.publish(msg)
        if self._trace is not None:
            self._trace.add((int(self.loop.deadline * 1e9), int(t * 1e9),
                             stamp_to_ns(msg.header.stamp) if self.stamped else 0, now_ns()),
                            (r,))

    # ------------------------------------------------------------ diagnostics
    def publish_diagnostics(self):
        st = self.loop.stats if self.loop is not None else None
        if st is not None:
            self.timing.update(st.cycles, st.t_last, st.overruns, stalls=self.take_loop_stalls(),
                               **{"Period p99 (us)": st.period_us.percentile(99)})
        return super().publish_diagnostics()

    def _signal_status(self, stat: Status, now_s: float) -> None:
        g, t0 = self._gen, self._t0
        stat.add("Kind", g.kind)
        stat.add("Value", self._value)
        stat.add("Starts", self.starts)
        if g.duration_s is not None:
            stat.add("Duration (s)", g.duration_s)
        if t0 is None:
            stat.summary(OK, "holding")
            return
        elapsed = monotonic() - t0
        stat.add("Elapsed (s)", elapsed)
        if g.duration_s is not None and elapsed >= g.duration_s and not g.repeat:
            stat.summary(OK, "finished, holding the final value")
        else:
            stat.summary(OK, "running")


def main(args=None) -> int:
    """Run the setpoint node (``ros2 run phaser_ros setpoint``)."""
    return run_node("setpoint", SetpointNode, args)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
