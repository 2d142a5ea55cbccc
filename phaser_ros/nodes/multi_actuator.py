"""Multi-channel actuator node: one plant per channel (simulated or a driver's), one loop.

The ``channels`` parameter (read-only, a string array, ros2_control's
``joints`` convention) names the channels. Each channel drives what its
``<channel>.driver`` (read-only) names, as the single-channel ``actuator``'s
``driver`` does (:mod:`phaser_ros.drivers`, docs/instruments.md): ``sim``
(the default) -- a simulated transducer
(:func:`phaser_ros.core.transducer.make_transducer`) with its own
``<channel>.preset``, ``.gain`` (output scale), ``.weights_seed`` (varied
Preisach weights, -1 = the preset's), ``.noise_std`` and ``.seed`` (noise);
``visa`` -- an instrument through PyVISA, its parameters under the channel
key (``<channel>.visa.resource``, ...); another name -- a plug-in of the
entry-point group ``phaser_ros.drivers`` (``<channel>.<driver>.*``). A
driver's parameters are declared for a channel whose ``<channel>.driver``
override names it (``-p x.driver:=visa``, a parameter file); a channel
parameter given but not declared (another driver's, a misspelling) is logged
at WARN at start, not dropped silently. Every channel
has its ``.safe_command`` and ``.command_limit`` (0 = the preset's limit).
Every cycle of the fixed-rate loop (:class:`phaser_ros.ros.loop.FixedRateLoop`,
absolute deadlines, ``phase_us`` as the single-channel actuator) steps every
channel in ``channels`` order and publishes one ``displacement`` and one
``command_applied`` (``msg_defs/ChannelValues``, best effort depth 1, one
stamp: the sample time; values in ``channels`` order). Commands come as one
``command`` ``ChannelValues`` per cycle, taken by the loop thread itself from
the middleware (:mod:`phaser_ros.ros.direct`; no executor thread per message).

An instrument channel (:class:`phaser_ros.ros.instrument.InstrumentPlant`,
the single-channel actuator's rules): a tick without a new sample gives NaN
for that channel in ``displacement`` and ``command_applied`` (never its old
value; a tick where no channel has a new sample publishes nothing), a sample
carries the command it followed; while its driver reports a fault (no valid
reading for ``fault_timeout_s``, garbled replies, the connection lost) the
channel applies its ``safe_command``, the fault episodes and ticks are
counted and its ``<node>: channel <name>`` entry is ERROR saying what is
wrong (and once more after it ended); the other channels go on untouched.
The drivers' bounded waits (``<channel>.visa.wait_us``) run one after the
other in a tick: ``configure`` refuses them if they add up to the period.
``gain`` and ``weights_seed`` shape the simulation only: set with another
driver they are refused at ``configure``, as are an unknown driver and an
instrument that does not open (the reason names the channel; every
instrument already opened is closed again).

Per channel, as the single-channel ``actuator`` node does for its one: a
non-finite command value is refused (that channel's previous command stays
applied) and counted for that channel; a command beyond the channel's
``command_limit`` is passed on (the plant saturates physically) and counted;
a channel whose last valid command is older than ``command_timeout_s`` gets
its ``safe_command`` until valid commands return (counted, logged when it
ends); ``missing_command_action`` ``trend`` moves a channel's newest command
on by its bounded trend when this tick's command is missing
(:class:`phaser_ros.core.supervisor.MissingCommandEstimator`), ``hold``
keeps it. The other channels go on untouched. A ``command`` message whose
number of values is not the number of channels is refused whole and counted
(``multi_actuator: messages``); nothing is truncated. Each channel reports in
``/diagnostics`` as ``<node>: channel <name>``. ``~/reset``
(``std_srvs/Trigger``) puts every simulated plant back to its initial
hysteresis state at the next cycle (an instrument channel asks its driver;
one that cannot is counted in the channel's entry).

Managed node (docs/lifecycle.md): *inactive* -- the loop runs and publishes,
every channel at its safe command, commands discarded; ``activate`` --
commands applied (timeouts counted from then); ``deactivate`` -- every
channel at its safe command from the next tick (the transition returns once
a tick applied it); ``cleanup`` / ``shutdown`` -- the loop stops, each plant
is stepped once more with its safe command (published) and released (an
instrument: the safe command written, disconnected).
"""

from __future__ import annotations

import math
import sys

from std_srvs.srv import Trigger

from msg_defs.msg import ChannelValues
from phaser_ros.core.supervisor import MissingCommandEstimator, command_for_tick
from phaser_ros.core.transducer import PRESETS, make_transducer
from phaser_ros.ros.base import AUTOSTART, PhaserNode, check_phase, monotonic, wall_ns
from phaser_ros.ros.channels import (channel_specs, channel_values, declare_channels,
                                     pack_channel_values, read_channel_values)
from phaser_ros.ros.diagnostics import (ERROR, OK, WARN, CounterCheck, FunctionCheck,
                                        LoopTimingCheck, Status)
from phaser_ros.ros.direct import DirectSubscription
from phaser_ros.ros.instrument import InstrumentPlant, driver_specs, driver_values, open_driver
from phaser_ros.ros.params import LiveParameters, ParamSpec
from phaser_ros.ros.qos import CONTROL_QOS
from phaser_ros.ros.runtime import now_ns, process_nice_spec, rt_priority_spec, run_node

from .actuator import PARAMETERS as _SINGLE

__all__ = ["MultiActuatorNode", "NODE_PARAMETERS", "CHANNEL_PARAMETERS", "main"]

_BY_NAME = {p.name: p for p in _SINGLE}

#: node-level parameters (the single-channel actuator's, same meaning)
NODE_PARAMETERS = (
    ParamSpec("rate_hz", 0.0, "plant stepping rate of every channel; 0 = the presets' rate "
              "(all channels' presets must then share it)", units="Hz", range=(0.0, 20000.0),
              read_only=True),
    _BY_NAME["command_timeout_s"],
    _BY_NAME["spin_us"],
    _BY_NAME["phase_us"],
    rt_priority_spec(),
    process_nice_spec(),
    _BY_NAME["loop_cpu"],
    _BY_NAME["missing_command_action"],
    _BY_NAME["diagnostics_period_s"],
    AUTOSTART,
)

#: per-channel parameters, declared as ``<channel>.<name>``
CHANNEL_PARAMETERS = (
    _BY_NAME["preset"],
    ParamSpec("gain", 1.0, "output gain of this channel's plant (its output is gain times "
              "the preset's)", units="output units per preset output unit",
              range=(1e-3, 1e3), read_only=True),
    ParamSpec("weights_seed", -1, "seed of varied Preisach weights (weight, spread, "
              "coercivity scale each times a factor in [0.75, 1.25]); -1 = the preset's",
              range=(-1, 2**31 - 1), read_only=True),
    _BY_NAME["noise_std"],
    _BY_NAME["seed"],
    _BY_NAME["safe_command"],
    ParamSpec("command_limit", 0.0, "driver limit of this channel: commands beyond it are "
              "passed on and counted; 0 = the preset's", units="input units",
              range=(0.0, 1e6), read_only=True),
    ParamSpec("driver", "sim",
              "what this channel drives: 'sim' (its simulated transducer), 'visa' (an "
              "instrument through PyVISA, the <channel>.visa.* parameters) or a plug-in of the "
              "entry-point group phaser_ros.drivers (its parameters <channel>.<driver>.*)",
              read_only=True),
)

#: parameters of the sim driver only (refused with another driver unless at their defaults)
SIM_ONLY = ("gain", "weights_seed")

_CHANNEL_NAMES = tuple(p.name for p in CHANNEL_PARAMETERS)


class _Channel:
    """One channel's plant and its command bookkeeping (loop thread; counters read by diagnostics)."""

    def __init__(self, name: str, values: dict, rate_hz: float, period_ns: int,
                 trend: bool) -> None:
        self.name = name
        self.info = PRESETS[values["preset"]]
        self.limit = values["command_limit"] or self.info.command_limit
        self.driver = values["driver"]
        self.instrument: InstrumentPlant | None = None  # set by open_instrument
        ws = values["weights_seed"]
        if self.driver == "sim":
            self.plant = make_transducer(values["preset"], fs_hz=rate_hz,
                                         noise_std=values["noise_std"],
                                         seed=None if values["seed"] < 0 else values["seed"],
                                         gain=values["gain"], weights_seed=None if ws < 0 else ws)
        else:
            self.plant = None
            spec = {s.name: s.default for s in CHANNEL_PARAMETERS}
            odd = [f"{name}.{k}" for k in SIM_ONLY if values[k] != spec[k]]
            if odd:
                raise ValueError(f"{', '.join(odd)} set, but channel {name} drives "
                                 f"{self.driver!r}: {', '.join(SIM_ONLY)} shape the simulated "
                                 "transducer only")
        self.safe = float(values["safe_command"])
        self.estimator = (MissingCommandEstimator(period_ns, lo=-self.limit, hi=self.limit)
                          if trend else None)
        self.applied = self.safe
        self.y = math.nan
        self.reset_state()
        self.rejected = 0
        self.beyond_limit = 0
        self.timeouts = 0
        self.safe_cycles = 0
        self.reported_timeouts = 0
        self.reported_rejected = 0  # non-finite commands at the last diagnostics report

    def open_instrument(self, values: dict, rate_hz: float, rt_priority: int, logger) -> None:
        """Open this channel's driver (not ``sim``); ``ValueError`` names the channel and why."""
        try:
            driver = open_driver(self.driver, driver_values(self.driver, values),
                                 preset=self.info.name, rate_hz=rate_hz,
                                 noise_std=values["noise_std"],
                                 seed=None if values["seed"] < 0 else values["seed"],
                                 rt_priority=rt_priority)
        except ValueError as exc:
            raise ValueError(f"channel {self.name}: {exc}") from None
        self.plant = self.instrument = InstrumentPlant(
            driver, safe=lambda: self.safe, logger=logger, label=f"channel {self.name} instrument")

    def close(self) -> None:
        """Release the instrument (its safe command written, bounded), if any."""
        inst, self.instrument = self.instrument, None
        if inst is not None:
            inst.close()

    def reset_state(self) -> None:
        self.newest = self.prev = (0.0, 0)  # (value, stamp ns) of the last two valid commands
        self.u_t = -math.inf  # arrival of the last valid command (monotonic s)
        self.timed_out = False
        if self.estimator is not None:
            self.estimator.reset()


class MultiActuatorNode(PhaserNode):
    """The simulated multi-channel transducer (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("multi_actuator", **kwargs)
        self.channels = declare_channels(self)
        self.params = LiveParameters(
            self, NODE_PARAMETERS + channel_specs(self.channels, CHANNEL_PARAMETERS)
            + self._driver_specs(), apply=self._apply, build_initial=False)
        p = self.params.values
        self._warn_undeclared(p)
        presets = {p[f"{ch}.preset"] for ch in self.channels}
        rate = p["rate_hz"]
        if not rate:
            rates = {PRESETS[name].fs_hz for name in presets}
            if len(rates) != 1:
                raise ValueError(f"rate_hz 0 (the presets' rate) but the channels' presets "
                                 f"{sorted(presets)} have different rates {sorted(rates)} Hz: "
                                 "set rate_hz")
            rate = rates.pop()
        self.rate_hz = float(rate)
        check_phase(p["phase_us"], self.rate_hz)  # read-only: refused here, once (exit 2)
        self.n = len(self.channels)
        self.ch: list[_Channel] = []
        self.pub = self.pub_applied = None
        self._cmd_sub = None
        self._instruments: list[_Channel] = []
        self._driving = False
        self._inactive_ticks = 0
        self.malformed = 0  # command messages of the wrong length
        self.resets = 0
        self._reset_requested = False
        self.start_diagnostics(p["diagnostics_period_s"])
        self.autostart()
        self.create_service(Trigger, "~/reset", self._on_reset)

    def _driver_specs(self) -> tuple:
        """``<channel>.<driver>.*`` of each channel whose ``<channel>.driver`` override (``-p
        x.driver:=visa``, a parameter file) names a driver other than ``sim``: read before the
        parameters are declared, since a driver's parameters depend on it."""
        overrides = getattr(self, "_parameter_overrides", {})
        out = []
        for ch in self.channels:
            given = overrides.get(f"{ch}.driver")
            name = given.value if given is not None else "sim"
            if isinstance(name, str):
                out += driver_specs(name, prefix=f"{ch}.")
        return tuple(out)

    def _warn_undeclared(self, declared: dict) -> None:
        """Log the channel parameters given (``-p``, a parameter file) but not declared -- a
        driver's for a channel whose ``<channel>.driver`` names another, a misspelling: rclpy
        would drop them without a word."""
        overrides = getattr(self, "_parameter_overrides", {})
        heads = tuple(f"{ch}." for ch in self.channels)
        stray = sorted(k for k in overrides if k.startswith(heads) and k not in declared)
        if stray:
            self.get_logger().warning(
                f"parameters {stray} given but not declared, so not used: a channel's driver "
                "parameters are declared for the driver its <channel>.driver names ("
                + ", ".join(f"{ch}.driver = {declared[ch + '.driver']!r}" for ch in
                            sorted({k.split('.')[0] for k in stray})) + ")")

    def _check_waits(self, p: dict) -> None:
        """The instrument channels' bounded waits run one after the other in a tick: their sum
        must stay below the period (``ValueError`` names them)."""
        waits = {f"{ch}.{p[ch + '.driver']}.wait_us": p[f"{ch}.{p[ch + '.driver']}.wait_us"]
                 for ch in self.channels if f"{ch}.{p[ch + '.driver']}.wait_us" in p}
        period_us = 1e6 / self.rate_hz
        if sum(waits.values()) >= period_us:
            raise ValueError(f"the instrument channels' waits {waits} add up to "
                             f"{sum(waits.values()):g} us, not below the period {period_us:g} us:"
                             " lower them")

    # ---------------------------------------------------------------- lifecycle
    def configure_node(self) -> None:
        p = self.params.values
        self._period_ns = int(round(1e9 / self.rate_hz))
        trend = p["missing_command_action"] == "trend"
        self._check_waits(p)
        self.ch = [_Channel(name, channel_values(p, name, _CHANNEL_NAMES), self.rate_hz,
                            self._period_ns, trend) for name in self.channels]
        try:  # the instruments last, once every channel's parameters passed
            for c in self.ch:
                if c.driver != "sim":
                    head = c.name + "."
                    c.open_instrument({k[len(head):]: v for k, v in p.items()
                                       if k.startswith(head)}, self.rate_hz,
                                      p["rt_priority"], self.get_logger())
        except Exception:
            for c in self.ch:
                c.close()
            self.ch = []
            raise
        self._instruments = [c for c in self.ch if c.instrument is not None]
        self._ua = [c.safe for c in self.ch]  # command_applied: what each sample followed
        self._cmd_timeout_s = float(p["command_timeout_s"])
        self._u = [c.safe for c in self.ch]
        self._y = [0.0] * self.n
        if self.pub is None:  # created once and kept (events executor, rclpy 7.1)
            self.pub = self.create_publisher(ChannelValues, "displacement", CONTROL_QOS)
            self.pub_applied = self.create_publisher(ChannelValues, "command_applied",
                                                     CONTROL_QOS)
        self._cmd_sub = DirectSubscription(self, ChannelValues, "command", CONTROL_QOS,
                                           decoder=read_channel_values)
        self.timing = self.updater.add(LoopTimingCheck("loop timing", self.rate_hz))
        self.messages = self.updater.add(CounterCheck("messages", "refused messages"))
        for c in self.ch:
            self.updater.add(FunctionCheck(f"channel {c.name}",
                                           lambda stat, now, c=c: self._channel_status(c, stat,
                                                                                       now)))
        self.params.live = True
        self.start_loop(self.rate_hz, self._cycle, spin_s=p["spin_us"] * 1e-6,
                        rt_priority=p["rt_priority"], cpu=p["loop_cpu"], phase_us=p["phase_us"])
        self.get_logger().info(
            f"{self.n} channels {self.channels} at {self.rate_hz:g} Hz: " + ", ".join(
                f"{c.name}: {c.info.name} gain {p[c.name + '.gain']:g} weights_seed "
                f"{p[c.name + '.weights_seed']}" if c.instrument is None else
                f"{c.name}: driver {c.driver!r} ({c.info.name} limits)" for c in self.ch))

    def activate_node(self) -> None:
        for c in self.ch:
            c.reset_state()
        self._driving = True

    def deactivate_node(self) -> None:
        """Every channel at its safe command at the next tick; return once a tick applied it."""
        n = self._inactive_ticks
        self._driving = False
        if not self.wait_for_tick(lambda: self._inactive_ticks != n):
            self.get_logger().warning("deactivate: no loop tick applied the safe commands yet")

    def release_node(self) -> None:
        self._driving = False
        self.params.live = False
        ended = self.stop_loop()
        if self.ch:
            try:
                self._step_publish([c.safe for c in self.ch])
                self.get_logger().info("every channel left at its safe command")
            except Exception as exc:  # noqa: BLE001 - the release must complete
                self.get_logger().warning(f"cannot apply the safe commands: {exc!r}")
            for c in self.ch:  # an instrument: its safe command written again, disconnected
                try:
                    c.close()
                except Exception as exc:  # noqa: BLE001 - the release must complete
                    self.get_logger().warning(f"channel {c.name}: closing its driver: {exc!r}")
            self.ch = []
            self._instruments = []
        if self._cmd_sub is not None and ended:
            self._cmd_sub.destroy()
            self._cmd_sub = None
        self.drop_node_checks()

    def lifecycle_summary(self) -> str:
        state = self.lifecycle_state
        if state == "active":
            return "applying commands"
        if state == "inactive":
            return "reading, every channel at its safe command"
        return "no plants" if state == "unconfigured" else ""

    # ----------------------------------------------------------- executor side
    def _apply(self, _built, values: dict, changed: set) -> None:
        self._cmd_timeout_s = float(values["command_timeout_s"])
        for c in self.ch:
            c.safe = float(values[f"{c.name}.safe_command"])

    def _on_reset(self, request, response):
        self._reset_requested = True
        self.resets += 1
        response.success = True
        inst = [c.name for c in self.ch if c.instrument is not None]
        response.message = ("every channel's plant reset to its initial state at the next cycle"
                            if not inst else
                            "the simulated channels' plants reset to their initial state at "
                            f"the next cycle; instrument channel(s) {inst}: asked their driver "
                            "(a driver that cannot is counted in the channel's diagnostics)")
        return response

    def publish_diagnostics(self):
        stats = self.loop.stats if self.loop is not None else None
        if stats is not None:
            self.timing.update(stats.cycles, stats.t_last, stats.overruns,
                               stalls=self.take_loop_stalls(),
                               **{"Cycles": stats.cycles,
                                  "Period max in window (us)": self.window_period_max_us(),
                                  "Period p99 (us)": stats.period_us.percentile(99),
                                  "Compute mean (us)": stats.compute_us.mean,
                                  "Channels": self.n})
            self.messages.update(**{"command of the wrong length": self.malformed,
                                    "command undecodable": (self._cmd_sub.undecodable
                                                            if self._cmd_sub else 0)})
        for c in self.ch:
            if c.timeouts > c.reported_timeouts:
                c.reported_timeouts = c.timeouts
                self.get_logger().warning(
                    f"channel {c.name}: no valid command for longer than "
                    f"{self._cmd_timeout_s:g} s: safe command {c.safe:g} "
                    f"({c.timeouts} timeouts so far)")
        return super().publish_diagnostics()

    def _channel_status(self, c: _Channel, stat, now_s: float) -> None:
        age = now_s - c.u_t
        stat.add("Driver", c.driver)
        stat.add("Preset", c.info.name)
        stat.add("Applied command", c.applied)
        stat.add("Displacement", c.y)
        stat.add("Safe command", c.safe)
        stat.add("Command age (s)", age)
        stat.add("Non-finite commands", c.rejected)
        stat.add("Commands beyond the driver limit", c.beyond_limit)
        stat.add("Command timeouts", c.timeouts)
        stat.add("Safe cycles", c.safe_cycles)
        if c.estimator is not None:
            stat.add("Ticks without their command", c.estimator.missing)
        new, c.reported_rejected = c.rejected - c.reported_rejected, c.rejected
        if not self._driving:
            stat.summary(OK, f"{self.lifecycle_state}: safe command {c.safe:g} applied")
        elif math.isinf(age):
            stat.summary(WARN, f"no valid command received: safe command {c.safe:g}")
        elif age > self._cmd_timeout_s:
            stat.summary(ERROR, f"no valid command for {age:.3f} s: safe command {c.safe:g}")
        elif new:
            stat.summary(WARN, f"{new} non-finite command(s) refused since the last report "
                               f"({c.rejected} in all)")
        else:
            stat.summary(OK, "command fresh")
        if c.instrument is not None:  # the single-channel actuator's "instrument" check, here
            inst = Status()
            c.instrument.check(inst, now_s)
            for key, value in inst.values:
                if key != "Driver":
                    stat.values.append((key, value))
            if inst.level != OK:
                stat.merge(inst.level, f"instrument: {inst.message}")

    # --------------------------------------------------------------- loop side
    def _discard(self, _sample) -> None:
        """Not active: a command received is not applied."""

    def _on_command(self, sample) -> None:
        sec, nsec, values = sample
        if len(values) != self.n:
            self.malformed += 1
            if self.malformed == 1 or self.malformed % 1000 == 0:
                self.get_logger().warning(
                    f"command refused: {len(values)} values for {self.n} channels "
                    f"({self.malformed} so far)")
            return
        ns = sec * 1_000_000_000 + nsec
        t = monotonic()
        for c, u in zip(self.ch, values):
            if not math.isfinite(u):
                c.rejected += 1
                continue
            if abs(u) > c.limit:
                c.beyond_limit += 1
            newest = c.newest
            c.prev = newest if ns != newest[1] else c.prev
            c.newest = (u, ns)
            c.u_t = t

    def _cycle(self, t: float) -> None:
        if not self._driving:
            if self._cmd_sub is not None:
                self._cmd_sub.drain(self._discard)
            self._step_publish([c.safe for c in self.ch])
            self._inactive_ticks += 1
            return
        self._cmd_sub.drain(self._on_command)
        u = self._u
        timeout = self._cmd_timeout_s
        deadline_ns = None
        for i, c in enumerate(self.ch):
            if t - c.u_t > timeout:
                if not c.timed_out:
                    c.timed_out = True
                    if not math.isinf(c.u_t):
                        c.timeouts += 1
                c.safe_cycles += 1
                u[i] = c.safe
                continue
            c.timed_out = False
            est = c.estimator
            if est is None:
                u[i] = c.newest[0]
            else:
                if deadline_ns is None:
                    deadline_ns = wall_ns(self.loop.deadline)
                u1, ns1 = command_for_tick(c.newest, c.prev, deadline_ns)
                u[i] = est.command(u1, ns1, deadline_ns - self._period_ns)
        self._step_publish(u)

    def _step_publish(self, u) -> None:
        if self._reset_requested:
            self._reset_requested = False
            for c, ui in zip(self.ch, u):
                c.plant.reset(ui)
        y = self._y
        for i, c in enumerate(self.ch):
            c.applied = u[i]
            yi = y[i] = c.plant.step(u[i])
            if yi == yi:  # NaN: an instrument without a new sample this tick
                c.y = yi
        applied = u
        if self._instruments:
            # an instrument channel without a new sample this tick: NaN (no value; never its
            # old one); with one, command_applied is the command that sample followed
            applied = self._ua
            fresh = False
            for i, c in enumerate(self.ch):
                yi = y[i]
                if c.instrument is None:
                    applied[i] = u[i]
                    fresh = True
                    continue
                c.applied = c.instrument.applied  # the safe command during a fault
                if yi == yi:
                    applied[i] = c.instrument.command
                    fresh = True
                else:
                    applied[i] = math.nan
            if not fresh:
                return  # no channel has a new sample: nothing published (as the actuator)
        ns = now_ns()
        sec, nsec = divmod(ns, 1_000_000_000)
        self.pub.publish(pack_channel_values(sec, nsec, y))
        self.pub_applied.publish(pack_channel_values(sec, nsec, applied))

    def log_extra_summary(self) -> None:
        self.get_logger().info(
            f"refused command messages (wrong length) {self.malformed}; per channel: " + "; ".join(
                f"{c.name}: {c.rejected} non-finite, {c.beyond_limit} beyond the limit, "
                f"{c.timeouts} timeouts ({c.safe_cycles} safe cycles)" for c in self.ch))

    def destroy_node(self):
        self.shutdown()
        return super().destroy_node()


def main(args=None) -> int:
    """Run the multi-channel actuator node (``ros2 run phaser_ros multi_actuator``)."""
    return run_node("multi_actuator", MultiActuatorNode, args)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
