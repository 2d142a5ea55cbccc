"""Phase-control closed loops for several channels in one node, one fixed-rate loop.

The ``channels`` parameter (read-only, a string array, ros2_control's
``joints`` convention) names the channels; each has its own controller
design, mode, limits, safe command and model file as ``<channel>.<name>``
parameters of the *same names* as the single-channel ``controller`` node's
(:data:`CHANNEL_PARAMETERS`: every design parameter but ``rate_hz``, and
``setpoint_min``, ``setpoint_max``, ``safe_command``,
``displacement_timeout_s``, ``stale_hold_s``, ``reference_timeout_s``,
``reference_timeout_action``), so the ``ros__parameters`` of a YAML that
``phaser-ros identify`` writes can be pasted under a channel's key. The loop
rate and scheduling are the node's (``rate_hz``, ``phase_us``, ...).

Each cycle of the loop thread (:class:`phaser_ros.ros.loop.FixedRateLoop`,
absolute deadlines) takes this period's ``displacement``
(``msg_defs/ChannelValues``, best effort depth 1, one per cycle for all
channels) from the middleware itself (the single-channel node's default
``input_mode`` ``loop``, the only one here: :mod:`phaser_ros.ros.direct`),
waiting for it up to ``feedback_wait_us`` as the single-channel node does
(a sample stamped after this period's boundary; otherwise the previous one,
or with ``feedback_timeout_action`` ``extrapolate`` each channel's last two
samples extrapolated one period), steps every channel's
:class:`~phaser_ros.core.supervisor.LoopSupervisor` around its
:class:`~phaser_ros.core.control.PhaserController`
(:class:`phaser_ros.core.multichannel.ChannelLoops`) and publishes one
``command`` ``ChannelValues`` (a lifecycle publisher: silent unless active).

Setpoints, per channel, stamped as today: ``setpoint_stamped``
(``ChannelValues``, best effort depth 20: each message stamped with the
instant all its values apply at, taken by the first cycle due then, as the
single-channel node's ``setpoint_stamped``) and, for the command line,
``<channel>/setpoint`` (``std_msgs/Float64``, reliable depth 1, in force
from its arrival; ``ros2 topic pub /x/setpoint std_msgs/msg/Float64 "{data:
0.5}"``). The newest event of the two is a channel's reference.

Faults are per channel. A non-finite setpoint value, or one outside the
channel's ``[setpoint_min, setpoint_max]``, is refused for that channel (its
previous setpoint stays in force) and counted for it; the other values of a
``setpoint_stamped`` message are taken. A non-finite displacement value is
ignored for that channel (counted); if it persists that channel's feedback
goes stale: it holds its command for ``stale_hold_s``, then commands its
``safe_command``, and resumes bumplessly when fresh values return, as the
single-channel node does; the others go on. A ``displacement``,
``command_applied`` or ``setpoint_stamped`` message whose number of values
is not the number of channels is refused whole and counted
(``<node>: messages``), never truncated. Each channel reports in
``/diagnostics`` as ``<node>: channel <name>``.

Services. ``~/enable`` (``std_srvs/SetBool``) opens or closes every
channel's loop, as the single-channel node's ``~/enable``; ``~/switch_channels``
(``msg_defs/SwitchChannels``: ``enable`` and ``disable``, lists of channel
names) those of the channels named, strictly -- a name not in ``channels``,
or in both lists, refuses the whole request and nothing changes -- as
ros2_control's ``controller_manager/switch_controller`` does for
controllers. Opening a channel's loop holds its command in force (bumpless);
closing it resumes from that command (filters and integrator re-initialized
from the feedback and it, :meth:`LoopSupervisor.enable`); the other
channels' loops are not touched. Both act inside *active*; called while not
active they record what the next ``activate`` does per channel, and
``deactivate`` keeps each channel's state for the next ``activate``
(``start_enabled`` is every channel's initial one). ``~/reset``
(``std_srvs/Trigger``) resets every channel's filters and integrator
bumplessly and clears its refused-setpoint counters, as the single-channel
node's.

Managed node (docs/lifecycle.md), as the single-channel controller:
``configure`` validates every channel's parameters, reads its model file and
designs its controller (channels with equal parameters share one design,
deep-copied), then starts the loop; *inactive* -- ``command`` silent, each
channel's command in force follows the actuator's ``command_applied``;
``activate`` closes every loop bumplessly from that command;
``deactivate`` opens them (the actuator applies its safe commands after its
``command_timeout_s``); ``cleanup`` / ``shutdown`` stop the loop.
Live changes, as the single-channel node: the supervisory per-channel
parameters (limits, safe command, timeouts) apply at once; a change of a
channel's design parameters is validated in the on-set callback (refused
with the reason), then that channel's new controller is designed in a worker
process (:mod:`phaser_ros.ros.design_worker`; one design at a time, the
channels' requests queued, a newer request for a channel replacing its
queued one) and swapped in bumplessly at the next cycle; the running
controller stays in force meanwhile. A design that fails is logged, shown in
the channel's diagnostics (WARN) and its parameters are set back.
"""

from __future__ import annotations

import math
import sys
import time

from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger

from msg_defs.msg import ChannelValues
from msg_defs.srv import SwitchChannels
from phaser_ros.core.design import make_controller
from phaser_ros.core.multichannel import ChannelLoops, design_channels
from phaser_ros.core.supervisor import (LoopSupervisor, ScheduledReference,
                                        extrapolate_missing_sample)
from phaser_ros.ros.base import AUTOSTART, PhaserNode, check_phase, monotonic, wall_ns
from phaser_ros.ros.channels import (channel_specs, channel_values, declare_channels,
                                     pack_channel_values, read_channel_values,
                                     split_channel_name)
from phaser_ros.ros.design_worker import DesignWorker
from phaser_ros.ros.diagnostics import ERROR, OK, WARN, CounterCheck, FunctionCheck, LoopTimingCheck
from phaser_ros.ros.direct import DirectSubscription
from phaser_ros.ros.feedback import TIMED_OUT, take_all, wait_for_sample
from phaser_ros.ros.loop import RingStats
from phaser_ros.ros.params import LiveParameters, set_back_parameters
from phaser_ros.ros.qos import CONTROL_QOS, SETPOINT_QOS, SETPOINT_STREAM_QOS
from phaser_ros.ros.runtime import now_ns, prepare_executor_thread, run_node

from .controller import CONTROLLER_PARAMETERS, NODE_PARAMETERS as _SINGLE_NODE, validate_config

__all__ = ["MultiControllerNode", "NODE_PARAMETERS", "CHANNEL_PARAMETERS", "main"]

_NODE_BY_NAME = {p.name: p for p in _SINGLE_NODE}

#: per-channel supervisory parameters (the single-channel node's, same names and meaning)
SUPERVISORY_NAMES = ("setpoint_min", "setpoint_max", "safe_command", "displacement_timeout_s",
                     "stale_hold_s", "reference_timeout_s", "reference_timeout_action")

#: the design parameters of a channel (every ControllerConfig field but the node's rate_hz)
DESIGN_NAMES = tuple(p.name for p in CONTROLLER_PARAMETERS if p.name != "rate_hz")

#: per-channel parameters, declared as ``<channel>.<name>``
CHANNEL_PARAMETERS = (tuple(p for p in CONTROLLER_PARAMETERS if p.name != "rate_hz")
                      + tuple(_NODE_BY_NAME[n] for n in SUPERVISORY_NAMES))

#: node-level parameters
NODE_PARAMETERS = (
    next(p for p in CONTROLLER_PARAMETERS if p.name == "rate_hz"),
    *(_NODE_BY_NAME[n] for n in ("start_enabled", "spin_us", "phase_us", "feedback_wait_us",
                                 "feedback_timeout_action", "rt_priority", "process_nice",
                                 "loop_cpu", "diagnostics_period_s")),
    AUTOSTART,
)

_CHANNEL_NAMES = tuple(p.name for p in CHANNEL_PARAMETERS)


class _Channel:
    """One channel's inputs and counters (handed from the loop thread to diagnostics)."""

    def __init__(self, name: str, values: dict, period_ns: int) -> None:
        self.name = name
        self.values = values
        self.lo, self.hi = values["setpoint_min"], values["setpoint_max"]
        self.scheduled = ScheduledReference(period_ns)
        self.rejected_nonfinite = 0
        self.rejected_out_of_range = 0
        self.bad_displacements = 0
        self.setpoints_received = 0
        self.reported_rejected = 0  # refused setpoints at the last diagnostics report
        self.refused_base = 0  # stamped refusals before the last ~/reset

    def clear_refusals(self) -> None:
        """``~/reset``: the refused-setpoint counters back to 0 (executor thread)."""
        self.rejected_nonfinite = self.rejected_out_of_range = 0
        self.refused_base = self.scheduled.refused
        self.reported_rejected = 0

    @property
    def stamped_refused(self) -> int:
        """Stamped setpoints refused since the start or the last ``~/reset``."""
        return self.scheduled.refused - self.refused_base

    def setpoint_ok(self, r: float) -> bool:
        """Finite and inside [setpoint_min, setpoint_max]; else counted as rejected."""
        if not math.isfinite(r):
            self.rejected_nonfinite += 1
            return False
        if r < self.lo or r > self.hi:
            self.rejected_out_of_range += 1
            return False
        return True


class MultiControllerNode(PhaserNode):
    """The multi-channel closed-loop phase controller (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("multi_controller", **kwargs)
        self.channels = declare_channels(self)
        self.n = len(self.channels)
        self._worker = DesignWorker()
        self.params = LiveParameters(
            self, NODE_PARAMETERS + channel_specs(self.channels, CHANNEL_PARAMETERS),
            build=self._build, apply=self._apply, build_initial=False)
        p = self.params.values
        self.rate_hz = float(p["rate_hz"])
        period_us = 1e6 / self.rate_hz
        check_phase(p["phase_us"], self.rate_hz)
        if p["feedback_wait_us"] > 0.0 and max(p["phase_us"], 0.0) + p["feedback_wait_us"] >= \
                period_us:
            raise ValueError(f"phase_us {p['phase_us']:g} + feedback_wait_us "
                             f"{p['feedback_wait_us']:g} must be below the period "
                             f"{period_us:g} us")
        self.executor_name = "?"
        self.loops: ChannelLoops | None = None
        self.ch: list[_Channel] = []
        self.cmd_pub = None
        self._disp_sub = self._sps_sub = self._applied_sub = None
        self._sp_subs: list[DirectSubscription] = []
        #: per channel: close its loop at activate (~/enable, ~/switch_channels; the executor)
        self._wanted = [bool(p["start_enabled"])] * self.n
        self._active = False
        self.malformed: dict[str, int] = {"displacement": 0, "command_applied": 0,
                                          "setpoint_stamped": 0}
        #: live redesigns: queued (channel, config, names), the one building
        #: (generation, channel, config, names, t0), the last outcome per channel
        self._queue: list[tuple[str, object, list[str]]] = []
        self._building = None
        self.design_outcome: dict[str, str] = {}
        self._poll_timer = None
        self.start_diagnostics(p["diagnostics_period_s"])
        self._constructing = True
        self.autostart()
        self._constructing = False
        # after autostart: a client that waits for these services finds the node active
        self.create_service(SetBool, "~/enable", self._on_enable)
        self.create_service(SwitchChannels, "~/switch_channels", self._on_switch)
        self.create_service(Trigger, "~/reset", self._on_reset)

    # ---------------------------------------------------------------- design
    def _channel_config(self, values: dict, ch: str):
        """Channel ``ch``'s ControllerConfig from the node's ``values`` (``ValueError`` names it)."""
        v = channel_values(values, ch, _CHANNEL_NAMES)
        v["rate_hz"] = values["rate_hz"]
        try:
            return validate_config(v)
        except ValueError as exc:
            raise ValueError(f"channel {ch}: {exc}") from None

    def _design_in_worker(self, config):
        """Design ``config`` in the worker process and wait (a configure after the start:
        the executor thread may run at SCHED_FIFO, a design there would hold a CPU)."""
        gen = self._worker.submit(config)
        while True:
            r = self._worker.result()
            if r is not None and r.generation == gen:
                break
            time.sleep(0.02)
        if r.error:
            raise ValueError(f"design failed: {r.error}")
        return r.controller

    def configure_node(self) -> None:
        p = self.params.values
        configs = [self._channel_config(p, ch) for ch in self.channels]
        t0 = monotonic()
        design = make_controller if self._constructing else self._design_in_worker
        ctrls = design_channels(configs, design=design)
        self.get_logger().info(f"{self.n} channel controllers designed in "
                               f"{monotonic() - t0:.2f} s ({len(set(map(repr, configs)))} "
                               "distinct designs)")
        self.configs = configs
        self._period_ns = int(round(1e9 / self.rate_hz))
        self.ch = [_Channel(ch, channel_values(p, ch, _CHANNEL_NAMES), self._period_ns)
                   for ch in self.channels]
        t_start = monotonic()
        sups = []
        for c, ctrl in zip(self.ch, ctrls):
            v = c.values
            sups.append(LoopSupervisor(
                ctrl, safe_command=v["safe_command"],
                displacement_timeout_s=v["displacement_timeout_s"], t_start=t_start,
                reference_timeout_s=v["reference_timeout_s"],
                reference_action=v["reference_timeout_action"], enabled=False,
                stale_hold_s=v["stale_hold_s"]))
        self.loops = ChannelLoops(sups)
        n = self.n
        # latest-value handoff per channel (loop thread; read by diagnostics)
        self._r = [0.0] * n
        self._r_t = [-math.inf] * n
        self._y = [0.0] * n
        self._y_t = [-math.inf] * n
        self._real = [(0.0, 0)] * n  # last two real samples per channel (value, stamp ns)
        self._real_prev = [(0.0, 0)] * n
        self._disp_ns = 0  # stamp of the newest displacement message taken
        self._newest_ns = lambda: self._disp_ns
        self._wait_s = p["feedback_wait_us"] * 1e-6
        self._extrapolate = p["feedback_timeout_action"] == "extrapolate"
        self._phase_s = p["phase_us"] * 1e-6 if p["phase_us"] >= 0 else -1.0
        self._prev_pub_ns = 0
        self.feedback_wait_timeouts = 0
        self.extrapolated_cycles = 0
        self.latency_us = RingStats(10000)
        self.malformed = dict.fromkeys(self.malformed, 0)
        if self.cmd_pub is None:  # created once and kept (events executor, rclpy 7.1)
            self.cmd_pub = self.create_lifecycle_publisher(ChannelValues, "command", CONTROL_QOS)
        dec = read_channel_values
        self._disp_sub = DirectSubscription(self, ChannelValues, "displacement", CONTROL_QOS,
                                            decoder=dec)
        self._applied_sub = DirectSubscription(self, ChannelValues, "command_applied",
                                               CONTROL_QOS, decoder=dec)
        self._sps_sub = DirectSubscription(self, ChannelValues, "setpoint_stamped",
                                           SETPOINT_STREAM_QOS, decoder=dec)
        self._sp_subs = [DirectSubscription(self, Float64, f"{ch}/setpoint", SETPOINT_QOS)
                         for ch in self.channels]
        self.timing = self.updater.add(LoopTimingCheck("loop timing", self.rate_hz))
        self.messages = self.updater.add(CounterCheck("messages", "refused messages"))
        for i, c in enumerate(self.ch):
            self.updater.add(FunctionCheck(
                f"channel {c.name}", lambda stat, now, i=i: self._channel_status(i, stat, now)))
        self._queue = []
        self._building = None
        self.design_outcome = {}
        if self._poll_timer is None:  # created once and kept (events executor, rclpy 7.1)
            self._poll_timer = self.create_timer(0.05, self._poll_build)
        self.params.live = True
        self.start_loop(self.rate_hz, self._cycle, spin_s=p["spin_us"] * 1e-6,
                        rt_priority=p["rt_priority"], cpu=p["loop_cpu"], phase_us=p["phase_us"],
                        stall_threshold_s=min(c.values["displacement_timeout_s"]
                                              for c in self.ch))
        self.get_logger().info(
            f"{n} channels {self.channels} at {self.rate_hz:g} Hz: " + ", ".join(
                f"{c.name}: {cfg.mode} K={cfg.loop_gain:g}" for c, cfg in zip(self.ch, configs)))

    def activate_node(self) -> None:
        for s, on in zip(self.loops.supervisors, self._wanted):
            s.resume_cycles()
            if on:
                s.enable(True)
        self._active = True

    def deactivate_node(self) -> None:
        self._active = False
        sups = self.loops.supervisors
        self._wanted = [s.enabled for s in sups]  # the next activate closes these again
        for s in sups:
            s.enable(False)

    def release_node(self) -> None:
        self._active = False
        self.params.live = False
        ended = self.stop_loop()
        self._worker.close()
        self._queue = []
        self._building = None
        if ended:
            for sub in (self._disp_sub, self._applied_sub, self._sps_sub, *self._sp_subs):
                if sub is not None:
                    sub.destroy()
            self._disp_sub = self._applied_sub = self._sps_sub = None
            self._sp_subs = []
        if self.loops is not None:
            self._wanted = [w or s.enabled for w, s in zip(self._wanted, self.loops.supervisors)]
        self.loops = None
        self.drop_node_checks()

    def lifecycle_summary(self) -> str:
        state = self.lifecycle_state
        if state == "active":
            return "commanding every channel"
        if state == "inactive":
            return "not commanding (command silent), following the applied commands"
        return "no controllers" if state == "unconfigured" else ""

    # ------------------------------------------------------------- parameters
    def _build(self, values: dict, changed: set):
        """Cross-check the changed channels; a design change: validate its new config (fast;
        the design itself is made in the worker, :meth:`_apply`)."""
        touched: dict[str, tuple[object | None, list[str]]] = {}
        for name in changed:
            split = split_channel_name(name)
            if split is None:
                continue
            ch, pname = split
            design, names = touched.get(ch, (None, []))
            names.append(name)
            touched[ch] = (design or (pname in DESIGN_NAMES), names)
        out = {}
        for ch, (design, names) in touched.items():
            v = channel_values(values, ch, _CHANNEL_NAMES)
            cfg = self._channel_config(values, ch) if design else \
                self.configs[self.channels.index(ch)]
            if not v["setpoint_min"] < v["setpoint_max"]:
                raise ValueError(f"{ch}.setpoint_min {v['setpoint_min']!r} must be < "
                                 f"{ch}.setpoint_max {v['setpoint_max']!r}")
            if not cfg.command_min <= v["safe_command"] <= cfg.command_max:
                raise ValueError(f"{ch}.safe_command {v['safe_command']!r} outside "
                                 f"[command_min, command_max] = [{cfg.command_min!r}, "
                                 f"{cfg.command_max!r}]")
            out[ch] = (cfg if design else None, sorted(names))
        return out

    def _apply(self, touched, values: dict, changed: set) -> None:
        for ch, (cfg, names) in (touched or {}).items():
            i = self.channels.index(ch)
            c = self.ch[i]
            c.values = v = channel_values(values, ch, _CHANNEL_NAMES)
            c.lo, c.hi = v["setpoint_min"], v["setpoint_max"]
            self.loops.supervisors[i].configure(
                safe_command=v["safe_command"], displacement_timeout_s=v["displacement_timeout_s"],
                reference_timeout_s=v["reference_timeout_s"],
                reference_action=v["reference_timeout_action"], stale_hold_s=v["stale_hold_s"])
            if cfg is None:
                continue
            self._queue = [q for q in self._queue if q[0] != ch]  # the newest request wins
            if cfg == self.configs[i] and (self._building is None or self._building[1] != ch):
                continue  # back to the running design: nothing to build
            self._queue.append((ch, cfg, names))
            self.get_logger().info(f"channel {ch}: parameters {names} changed: designing its "
                                   "new controller in a worker process (the running one stays "
                                   "in force until it is ready)")
        self._next_build()

    def _next_build(self) -> None:
        if self._building is not None or not self._queue:
            return
        ch, cfg, names = self._queue.pop(0)
        self._building = (self._worker.submit(cfg), ch, cfg, names, monotonic())

    def _poll_build(self) -> None:
        """Executor timer: swap in a finished channel design (bumplessly), or revert a failed one."""
        building = self._building
        if building is None or self.loops is None:
            return
        r = self._worker.result()
        if r is None or r.generation != building[0]:
            return
        _gen, ch, cfg, names, _t0 = building
        self._building = None
        i = self.channels.index(ch)
        if r.error:
            self.design_outcome[ch] = (f"design for parameters {names} failed ({r.error}); "
                                       "parameters set back to the running controller's")
            self.get_logger().error(f"channel {ch}: " + self.design_outcome[ch])
            back = set_back_parameters(self.configs[i], cfg, DESIGN_NAMES, prefix=f"{ch}.")
            if back:
                result = self.set_parameters_atomically(back)
                if not result.successful:
                    self.get_logger().error(f"channel {ch}: parameters not set back: "
                                            f"{result.reason}")
        else:
            self.configs[i] = cfg
            self.loops.supervisors[i].swap(r.controller)  # bumpless, at the next cycle
            self.design_outcome[ch] = f"design for parameters {names} in force"
            self.get_logger().info(f"channel {ch}: new {cfg.mode!r} controller for parameters "
                                   f"{names} designed in {r.seconds:.2f} s, swapped in "
                                   "bumplessly")
        self._next_build()

    def _switch(self, on_off: dict[int, bool]) -> str:
        """Close (True) or open (False) the loops of the channels ``on_off`` names by index.

        Active: each channel's :meth:`LoopSupervisor.enable` (bumpless, the
        loop thread sees it at its next cycle; the other channels are not
        touched). Otherwise: what the next ``activate`` does for them.
        """
        for i, on in on_off.items():
            self._wanted[i] = on
        if self.loops is None or not self._active:
            return (f"{self.lifecycle_state}: the loops stay open until activate, which will "
                    + ", ".join(f"{'close' if on else 'not close'} {self.channels[i]}'s"
                                for i, on in on_off.items()))
        sups = self.loops.supervisors
        return "; ".join(f"{self.channels[i]}: {sups[i].enable(on)}" for i, on in on_off.items())

    def _on_enable(self, request, response):
        """``~/enable`` (std_srvs/SetBool): every channel's loop, as the single-channel node's."""
        response.success = True
        response.message = self._switch(dict.fromkeys(range(self.n), bool(request.data)))
        self.get_logger().info(f"~/enable {bool(request.data)}: {response.message}")
        return response

    def _on_switch(self, request, response):
        """``~/switch_channels`` (msg_defs/SwitchChannels): some channels' loops, strictly."""
        enable, disable = list(request.enable), list(request.disable)
        unknown = sorted({c for c in enable + disable if c not in self.channels})
        both = sorted(set(enable) & set(disable))
        if unknown or both or not (enable or disable):
            response.success = False
            response.message = ("refused, nothing changed: " + (
                f"no channel(s) {unknown} (channels: {self.channels})" if unknown else
                f"channel(s) {both} in both enable and disable" if both else
                "no channel named (enable and disable both empty)"))
            self.get_logger().warning(f"~/switch_channels {response.message}")
            return response
        order = {c: i for i, c in enumerate(self.channels)}
        on_off = {order[c]: True for c in enable}
        on_off.update({order[c]: False for c in disable})
        response.success = True
        response.message = self._switch(dict(sorted(on_off.items())))
        self.get_logger().info(f"~/switch_channels: {response.message}")
        return response

    def _on_reset(self, request, response):
        """``~/reset`` (std_srvs/Trigger): every channel's filters and integrator, bumplessly,
        and its refused-setpoint counters, as the single-channel node's ``~/reset``."""
        if self.loops is None:
            response.success = False
            response.message = f"{self.lifecycle_state}: no controllers to reset (configure first)"
            return response
        for c, s in zip(self.ch, self.loops.supervisors):
            s.request_reset()
            c.clear_refusals()
        response.success = True
        response.message = (f"{self.n} channel controllers reset (bumpless) and their "
                            "rejected-setpoint counters cleared")
        self.get_logger().info(response.message)
        return response

    # ------------------------------------------------------------- loop side
    def _refuse(self, topic: str, got: int) -> None:
        self.malformed[topic] += 1
        k = self.malformed[topic]
        if k == 1 or k % 1000 == 0:
            self.get_logger().warning(f"{topic} refused: {got} values for {self.n} channels "
                                      f"({k} so far)")

    def _on_displacement(self, sample) -> None:
        sec, nsec, values = sample
        if len(values) != self.n:
            self._refuse("displacement", len(values))
            return
        ns = sec * 1_000_000_000 + nsec
        t = monotonic()
        y, y_t, real, real_prev = self._y, self._y_t, self._real, self._real_prev
        for i, v in enumerate(values):
            if not math.isfinite(v):
                self.ch[i].bad_displacements += 1  # ignored: that channel goes stale if it persists
                continue
            if ns != real[i][1]:
                real_prev[i] = real[i]
                real[i] = (v, ns)
            y[i] = v
            y_t[i] = t
        self._disp_ns = ns

    def _on_stamped(self, sample) -> None:
        sec, nsec, values = sample
        if len(values) != self.n:
            self._refuse("setpoint_stamped", len(values))
            return
        ns = sec * 1_000_000_000 + nsec
        arrival = now_ns()
        for c, v in zip(self.ch, values):
            if c.setpoint_ok(v):
                c.scheduled.add(v, ns, arrival)

    def _on_applied(self, sample) -> None:
        """Inactive: each channel's command in force is the one the actuator applies."""
        _sec, _nsec, values = sample
        if len(values) != self.n:
            self._refuse("command_applied", len(values))
            return
        for s, u in zip(self.loops.supervisors, values):
            if math.isfinite(u):
                s.command = u

    def _take_displacement(self) -> None:
        """Take the newest displacement; wait for this period's if the newest is older
        (:func:`phaser_ros.ros.feedback.wait_for_sample`, as the single-channel node)."""
        d = self._disp_sub
        take_all(d, self._on_displacement)
        if self._wait_s <= 0.0 or all(s.stale for s in self.loops.supervisors):
            return
        if self._phase_s >= 0.0:
            boundary_ns = wall_ns(self.loop.deadline - self._phase_s)
        else:
            boundary_ns = self._prev_pub_ns  # not aligned: newer than the last command
        if wait_for_sample(d, self._on_displacement, self._newest_ns, boundary_ns,
                           self._wait_s) != TIMED_OUT:
            return
        self.feedback_wait_timeouts += 1
        if self._extrapolate and self._phase_s >= 0.0:
            extrapolated = False
            for i in range(self.n):
                y1, ns1 = self._real[i]
                y0, ns0 = self._real_prev[i]
                if self._y_t[i] == -math.inf:
                    continue
                y = extrapolate_missing_sample(y1, ns1, y0, ns0, boundary_ns, self._period_ns)
                if y is not None:
                    self._y[i] = y
                    extrapolated = True
            self.extrapolated_cycles += extrapolated

    def _take_setpoints(self) -> None:
        for i, sub in enumerate(self._sp_subs):
            msg = sub.take()
            while msg is not None:
                c = self.ch[i]
                if c.setpoint_ok(msg.data):
                    c.setpoints_received += 1
                    self._r[i] = msg.data
                    self._r_t[i] = monotonic()
                msg = sub.take()
        self._sps_sub.drain(self._on_stamped)
        when = None
        for i, c in enumerate(self.ch):
            if c.scheduled.pending:
                if when is None:
                    when = wall_ns(self.loop.deadline)
                r = c.scheduled.take(when)
                if r is not None:
                    c.setpoints_received += 1
                    self._r[i] = r
                    self._r_t[i] = monotonic()

    def _cycle(self, t: float) -> float:
        self._take_displacement()
        t_ready = monotonic()
        self._take_setpoints()
        loops = self.loops
        if self._active:
            u = loops.cycle(t, self._r, self._r_t, self._y, self._y_t)
        else:
            self._applied_sub.drain(self._on_applied)
            u = [s.command for s in loops.supervisors]
        ns = now_ns()
        self._prev_pub_ns = ns
        sec, nsec = divmod(ns, 1_000_000_000)
        self.cmd_pub.publish(pack_channel_values(sec, nsec, u))  # lifecycle: silent unless active
        if self._active and self._disp_ns and not all(s.stale for s in loops.supervisors):
            self.latency_us.add((ns - self._disp_ns) * 1e-3)
        return t_ready

    # ------------------------------------------------------------ diagnostics
    def publish_diagnostics(self):
        if self.loops is None:
            return super().publish_diagnostics()
        stats = self.loop.stats if self.loop is not None else None
        if stats is not None:
            lat = self.latency_us
            self.timing.update(
                stats.cycles, stats.t_last, stats.overruns, stalls=self.take_loop_stalls(),
                **{"Cycles": stats.cycles,
                   "Channels": self.n,
                   "Period max in window (us)": self.window_period_max_us(),
                   "Period p99 (us)": stats.period_us.percentile(99),
                   "Feedback wait mean (us)": stats.input_wait_us.mean,
                   "Feedback wait timeouts": self.feedback_wait_timeouts,
                   "Cycles on an extrapolated displacement": self.extrapolated_cycles,
                   "Compute mean (us)": stats.compute_us.mean,
                   "Compute p99 (us)": stats.compute_us.percentile(99),
                   "Latency displacement->command p50 (us)": lat.percentile(50),
                   "Latency displacement->command p99 (us)": lat.percentile(99),
                   "Executor": self.executor_name})
            self.messages.update(**{f"{k} of the wrong length": v
                                    for k, v in self.malformed.items()})
        for c, s in zip(self.ch, self.loops.supervisors):
            while s.stale_ended:
                ep = s.stale_ended.popleft()
                if not ep.initial:
                    self.get_logger().warning(
                        f"channel {c.name}: displacement was stale for {ep.length_s:.3f} s "
                        f"({'went safe' if ep.went_safe else 'command held'}); resumed from "
                        f"command {ep.command!r}")
        return super().publish_diagnostics()

    def _channel_status(self, i: int, stat, now_s: float) -> None:
        c = self.ch[i]
        s = self.loops.supervisors[i]
        cfg = self.configs[i]
        age = now_s - self._y_t[i]
        stat.add("Mode", cfg.mode)
        stat.add("Loop gain", cfg.loop_gain)
        stat.add("Enabled", s.enabled)
        stat.add("Setpoint", self._r[i])
        stat.add("Feedback", self._y[i])
        stat.add("Command", s.command)
        stat.add("Safe command", s.safe_command)
        stat.add("Feedback age (s)", age)
        stat.add("Setpoints received", c.setpoints_received)
        stat.add("Rejected setpoints non-finite", c.rejected_nonfinite)
        stat.add("Rejected setpoints out of range", c.rejected_out_of_range)
        stat.add("Stamped setpoints refused", c.stamped_refused)
        stat.add("Non-finite displacements", c.bad_displacements)
        stat.add("Stale events", s.stale_events)
        stat.add("Stale cycles", s.stale_cycles)
        stat.add("Saturated cycles", s.saturated_cycles)
        building = self._building
        stat.add("Design in progress", "yes" if building is not None and building[1] == c.name
                 else ("queued" if any(q[0] == c.name for q in self._queue) else "no"))
        outcome = self.design_outcome.get(c.name, "")
        stat.add("Last live design", outcome or "none")
        total = c.rejected_nonfinite + c.rejected_out_of_range + c.stamped_refused
        rejected, c.reported_rejected = total - c.reported_rejected, total  # since the last report
        if math.isinf(age):
            stat.summary(ERROR, f"no displacement: commanding safe value {s.safe_command:g}")
        elif age > s.displacement_timeout_s:
            stat.summary(ERROR, f"displacement stale for {age:.3f} s")
        elif rejected:
            stat.summary(WARN, f"{rejected} setpoint(s) refused since the last report "
                               f"({total} in all)")
        elif "failed" in outcome:
            stat.summary(WARN, outcome)
        else:
            stat.summary(OK, f"{cfg.mode}, loop {'closed' if s.enabled else 'open (held)'}")

    def log_extra_summary(self) -> None:
        lat = self.latency_us
        self.get_logger().info(
            f"displacement->command latency p50 {lat.percentile(50):.0f} us, p99 "
            f"{lat.percentile(99):.0f} us; feedback wait timeouts {self.feedback_wait_timeouts}; "
            f"refused messages {self.malformed}; per channel: " + "; ".join(
                f"{c.name}: setpoints refused {c.rejected_nonfinite} non-finite, "
                f"{c.rejected_out_of_range} out of range; {c.bad_displacements} non-finite "
                f"displacements; stale events {s.stale_events}"
                for c, s in zip(self.ch, self.loops.supervisors)))

    def destroy_node(self):
        self.shutdown()
        self._worker.close()
        return super().destroy_node()


def main(args=None) -> int:
    """Run the multi-channel controller node (``ros2 run phaser_ros multi_controller``)."""
    return run_node("multi_controller", MultiControllerNode, args, prepare=prepare_executor_thread)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
