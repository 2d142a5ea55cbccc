"""Simulated transducer node: steps a Preisach plant preset at a fixed rate.

Subscribes ``command`` (``msg_defs/StampedScalar``, plant input units),
publishes ``displacement`` (``msg_defs/StampedScalar``, plant output units,
stamped with the sample time) once per cycle, both best effort / depth 1,
and ``command_applied`` (``msg_defs/StampedScalar``): the command the plant
was stepped with in that cycle, with the displacement's stamp -- exact
(command, displacement) pairs for identification (``phaser-ros identify``).
The plant (:func:`phaser_ros.core.transducer.make_transducer`) runs on a
fixed-rate thread sleeping to absolute deadlines; at each tick it takes the
latest command from the middleware itself (``input_mode`` ``loop``, the
default: no executor thread woken per 1 kHz command,
:mod:`phaser_ros.ros.direct`), or, with ``input_mode`` ``executor``, the
subscription callback hands the latest command over by a plain attribute
write. Service
``~/reset`` (``std_srvs/Trigger``) puts the plant back to its initial
hysteresis state (at rest under the current command) at the next cycle.

Driver (``driver``, read-only): ``sim`` (the default) steps the simulated
transducer in the loop, as above; ``visa`` drives an instrument through
PyVISA (``visa.*`` parameters), another name a plug-in of the entry-point
group ``phaser_ros.drivers`` (:mod:`phaser_ros.ros.instrument`,
docs/instruments.md). With an instrument, a tick without a new sample
publishes nothing, and while the driver reports a fault (no valid reading,
connection lost) the tick applies ``safe_command``, ``actuator: instrument``
ERROR; the rules below hold for every driver.

A non-finite command is refused (the previous one stays applied) and
counted; a command beyond the preset's driver limit is passed on (the plant
saturates physically, as the amplifier would) and counted, visible in
``/diagnostics``. Neither is clamped silently.

Missing command (``missing_command_action``): the command for a tick is the
one the controller sent during the period before it (stamped after that
period's start). When the newest is older -- late in transit, the controller
late, or this process starved at its tick -- holding it errs by the command's
change over the missing periods, a step that rings the piezo's 200 Hz
resonance (the dominant start of the demo's ringing events, traced with
``tools/kick_attribution.py``). With ``trend`` (the default) the newest
command is moved on by its own trend, bounded
(:class:`phaser_ros.core.supervisor.MissingCommandEstimator`): per missing
period the smaller of the last step and the mean step over the last 5
periods, only if they agree in sign (a ringing or reversing command is
held), at most 3 periods, only from commands spanning at most 10 periods, within
the driver limit, and a stream whose every command is late is held after 3
ticks; counted. A tick that runs late (this process starved, a caught-up
tick) does not apply a command stamped after its own deadline -- a later
tick's, which did not exist at the tick's time -- but the one before it
(:func:`phaser_ros.core.supervisor.command_for_tick`). ``hold`` keeps the
newest as it is.

Commands sent ahead (``command_queue`` N, read-only; default 0 = no queue;
``phaser-ros identify`` at 1 kHz wants 512): up to N valid commands wait, in stamp order, for the tick they are
stamped for; each tick takes those stamped at or before its deadline and
applies the newest of them (by the rules above, so a tick whose command is
missing is estimated as before). A controller's stream, each command stamped
when it is sent, is due at the next tick and so applied exactly as without a
queue. A trajectory streamed some periods ahead of its ticks (``phaser-ros
identify``, its ``--lead-ms``) is applied tick by tick without depending on
each command arriving within its period. While commands stamped more than a
period past the tick wait (*ahead*, and only then), a loop stall of up to N
periods is caught up, every missed tick run with its own command (otherwise,
as for a controller's stream, a stall over 2 periods skips the missed
ticks), and with the ``sim`` driver each sample is stamped with its tick's
deadline, the simulated plant's own time (as an instrument sampling on its
own clock), so a caught-up stall is no departure from the trajectory. A
command that finds the queue full is refused and counted (``actuator:
command checks``); a command stamped as one already queued replaces it.

Late command, command timeout: while the latest valid command is younger
than ``command_timeout_s`` (default 0.5 s) the plant keeps being stepped
with it -- a controller that stalls for less than that (scheduler, a
middleware hiccup) leaves the plant where its last command put it, and when
commands resume the plant moves only by the command's own change (a
rate-independent hysteretic plant under a constant input does not move, and
its Preisach memory is not rewritten). Older than that (controller killed,
hung or disconnected; also before the first command) the plant gets
``safe_command`` until commands return: a dead controller still leaves the
actuator safe. Each such safe-command episode is logged when it ends, with
its length, at WARN (INFO for the one before the first command) and makes
the next ``actuator: command`` report ERROR; while it lasts the report is
ERROR too (WARN before any command was received). Loop stalls -- periods
longer than 50 ms -- are logged at WARN with their length and make the next
``actuator: loop timing`` report ERROR.
Managed node (``rclpy.lifecycle``, docs/lifecycle.md): *unconfigured* --
no plant, no loop; ``configure`` makes the plant (:meth:`ActuatorNode._make_plant`)
and starts the loop; *inactive* -- the loop runs, reads and publishes
``displacement`` and ``command_applied``, and applies ``safe_command``
(commands received are discarded: like a ros2_control hardware component,
state readable, commands not accepted); ``activate`` -- commands are applied
(with the command timeout above, counted from the activation);
``deactivate`` -- the safe command at the next tick (the transition returns
once a tick has applied it); ``cleanup``, ``shutdown`` and error processing
stop the loop, step the plant once more with ``safe_command`` (published)
and release it. ``autostart`` (default true) walks the node to active at
start.

Shutdown (SIGINT/SIGTERM): the lifecycle shutdown transition -- the loop
stops, the plant is stepped once more with ``safe_command`` (published on
``displacement`` and ``command_applied``), the final statistics are logged
and the process exits 0 -- the actuator is left at the safe value.
"""

from __future__ import annotations

import bisect
import math
import sys
import threading
from collections import deque

from rclpy.qos import QoSProfile
from std_srvs.srv import Trigger

from msg_defs.msg import StampedScalar
from phaser_ros.core.supervisor import MissingCommandEstimator, command_for_tick
from phaser_ros.core.transducer import PRESETS
from phaser_ros.ros.base import AUTOSTART, PhaserNode, check_phase, monotonic, wall_ns
from phaser_ros.ros.direct import DirectSubscription
from phaser_ros.ros.instrument import DRIVER_PARAMETERS, make_plant, plugin_parameters
from phaser_ros.ros.diagnostics import (
    ERROR,
    OK,
    WARN,
    CounterCheck,
    FunctionCheck,
    LoopTimingCheck,
    Status,
)
from phaser_ros.ros.params import LiveParameters, ParamSpec
from phaser_ros.ros.qos import CONTROL_QOS
from phaser_ros.ros.runtime import now_ns, process_nice_spec, rt_priority_spec, run_node
from phaser_ros.ros.stamps import stamp_to_ns
from phaser_ros.ros.wire import CdrWriter

__all__ = ["ActuatorNode", "PARAMETERS", "main"]

PARAMETERS = (
    ParamSpec("preset", "piezo", "transducer preset (phaser_ros.core.transducer.PRESETS)",
              choices=tuple(sorted(PRESETS)), read_only=True),
    ParamSpec("rate_hz", 0.0, "plant stepping rate; 0 = the preset's rate (piezo 1000, sma 200)",
              units="Hz", range=(0.0, 20000.0), read_only=True),
    ParamSpec("noise_std", 0.0, "standard deviation of additive Gaussian sensor noise",
              units="output units", range=(0.0, 100.0), read_only=True),
    ParamSpec("seed", -1, "noise seed; -1 = fresh", range=(-1, 2**31 - 1), read_only=True),
    ParamSpec("command_timeout_s", 0.5,
              "grace for a late command: the last one is held this long, then safe_command "
              "is applied (reported)",
              units="s", range=(0.001, 3600.0)),
    ParamSpec("safe_command", 0.0, "command applied on a command timeout and at shutdown",
              units="input units", range=(-1e6, 1e6)),
    ParamSpec("spin_us", 0.0, "busy-wait before each deadline (cuts wake-up jitter, costs CPU)",
              units="us", range=(0.0, 500.0), read_only=True),
    ParamSpec("phase_us", 0.0,
              "loop phase: deadlines phase_us after each multiple of the period on the "
              "host's CLOCK_MONOTONIC (a fixed timing relative to the controller); -1 = not "
              "aligned", units="us", range=(-1.0, 1e6), read_only=True),
    rt_priority_spec(),  # SCHED_FIFO 50 by default, normal scheduling if refused
    process_nice_spec(),  # the loop nodes' nice value (runtime.run_node applies it)
    ParamSpec("loop_cpu", -1, "pin the loop thread to this CPU; -1 = no affinity",
              range=(-1, 1023), read_only=True),
    ParamSpec("input_mode", "loop",
              "'loop': the loop thread takes the latest command at each tick; 'executor': "
              "the subscription callback hands it over", choices=("loop", "executor"),
              read_only=True),
    ParamSpec("command_queue", 0,
              "commands kept for the ticks they are stamped for: up to N stamped ahead wait "
              "for their tick (a trajectory sent ahead: phaser-ros identify), a controller's "
              "stream is due at once; while commands wait ahead a stall of up to N ticks is "
              "caught up; 0 = no queue, the newest only", range=(0, 4096),
              read_only=True),
    ParamSpec("missing_command_action", "trend",
              "this tick's command missing (the newest one a period or more old): 'trend' "
              "moves the newest on by its own bounded trend (smaller of the last and the "
              "mean step, same sign only, at most 3 periods), 'hold' keeps it",
              choices=("trend", "hold"), read_only=True),
    ParamSpec("diagnostics_period_s", 1.0, "period of /diagnostics reports", units="s",
              range=(0.05, 60.0), read_only=True),
    AUTOSTART,
    *DRIVER_PARAMETERS,  # driver (default sim) and visa.* (phaser_ros.ros.instrument)
)


class ActuatorNode(PhaserNode):
    """The simulated transducer (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("actuator", **kwargs)
        self.params = LiveParameters(self, PARAMETERS + plugin_parameters(self),
                                     apply=self._apply, build_initial=False)
        p = self.params.values
        info = PRESETS[p["preset"]]
        rate = p["rate_hz"] or info.fs_hz
        self.rate_hz = float(rate)
        self.info = info
        check_phase(p["phase_us"], self.rate_hz)  # read-only: a refusal here is final (exit 2)
        self.plant = None
        self.pub = self.pub_applied = None
        self._cmd_sub = self._cmd_exec_sub = None
        self._driving = False  # active: commands applied (written by the executor thread)
        self._inactive_ticks = 0  # ticks at the safe command while not active (loop thread)
        self.applied = self._safe = float(p["safe_command"])
        self.command_timeouts = 0
        self.safe_cycles = 0
        self.safe_episodes = 0  # ended after the first command
        self.rejected_commands = 0
        self.commands_beyond_limit = 0
        self.queue_full = 0  # commands refused: command_queue full
        self._queue: list[tuple[int, float]] | None = None  # (stamp ns, value), stamp order
        self._queue_lock = threading.Lock()
        self.resets = 0
        self._tick_stamps = False  # command_queue with the sim driver: samples at their tick
        self._ahead = False  # commands wait for later ticks (loop thread): catch up, tick stamps
        self._ahead_catch_up = 2  # the loop's max_catch_up while ahead (the queue's depth)
        self._reset_requested = False
        self._episodes: deque[tuple[float, int, bool]] = deque(maxlen=256)
        self.start_diagnostics(p["diagnostics_period_s"])
        self.autostart()
        # after autostart: a client that waits for this service finds the node active
        self.create_service(Trigger, "~/reset", self._on_reset)

    # ---------------------------------------------------------------- lifecycle
    def _make_plant(self):
        """The plant the loop steps (configure): ``driver`` -- the simulated transducer of
        ``preset`` (``sim``) or an instrument (:mod:`phaser_ros.ros.instrument`)."""
        return make_plant(self, self.params.values, self.rate_hz)

    def _release_plant(self) -> None:
        """Let the plant go (cleanup, shutdown, error), after its last safe-command step."""
        close = getattr(self.plant, "close", None)  # an instrument: safe command, disconnect
        self.plant = None
        if close is not None:
            close()

    def configure_node(self) -> None:
        p = self.params.values
        info = self.info
        self.plant = self._make_plant()
        # latest-value handoff (written by _on_command, read by the loop): the newest valid
        # command and the one before, ((value, stamp ns), (value, stamp ns)); one tuple,
        # replaced whole, so the loop never reads a newest and a previous of different updates
        self._cmds = ((0.0, 0), (0.0, 0))
        self._u_t = -math.inf  # arrival of the last valid command (monotonic s)
        self._period_ns = int(round(1e9 / self.rate_hz))
        self._estimator = (MissingCommandEstimator(self._period_ns, lo=-info.command_limit,
                                                   hi=info.command_limit)
                           if p["missing_command_action"] == "trend" else None)
        self._safe = float(p["safe_command"])
        self._cmd_timeout_s = float(p["command_timeout_s"])
        self._timed_out = False
        self._episode_t0 = 0.0  # loop clock (s) at the start of the safe-command episode
        self._episode_c0 = 0  # safe_cycles then
        self._before_first_command = True
        #: ended safe-command episodes (length s, cycles, before the first command?);
        #: the loop appends, the diagnostics timer pops
        self._episodes: deque[tuple[float, int, bool]] = deque(maxlen=256)
        self._episode_error = ""  # the next command report is ERROR with this message
        # per-tick trace for offline timing analysis (PHASER_ROS_TRACE_DIR; phaser_ros.ros.trace)
        self.start_trace(
            ("deadline_ns", "t_ns", "cmd_stamp_ns", "cmd_rx", "pub_ns", "timed_out"),
            ("u", "y"))
        self._cmd_ns = 0  # stamp of the newest valid command (traced only)
        self._cmd_rx = 0  # valid commands received (traced only)
        self._pub_ns = 0
        self._y = math.nan

        # both 1 kHz publishes send CDR bytes written by phaser_ros.ros.wire (the same
        # messages on the wire, ~1/4 of the typed publish's cost); frame_id: the preset
        self._pack = CdrWriter(StampedScalar).bind(**{"header.frame_id": p["preset"]}).pack
        # created at the first configure and kept: the events executor must not see entities
        # destroyed under it (rclpy 7.1 EventsExecutor); silent or gated while not active
        if self.pub is None:
            self.pub = self.create_publisher(StampedScalar, "displacement", CONTROL_QOS)
            self.pub_applied = self.create_publisher(StampedScalar, "command_applied",
                                                     CONTROL_QOS)
        self.input_mode = p["input_mode"]
        depth = int(p["command_queue"])
        self._tick_stamps = depth > 0 and p["driver"] == "sim"
        self._queue = [] if depth > 0 else None
        # with a queue the reader keeps as many: a burst sent ahead is not cut to its newest
        cmd_qos = CONTROL_QOS if depth == 0 else QoSProfile(
            history=CONTROL_QOS.history, depth=depth, reliability=CONTROL_QOS.reliability,
            durability=CONTROL_QOS.durability)
        if self.input_mode == "loop":
            self._cmd_sub = DirectSubscription(self, StampedScalar, "command", cmd_qos)
        elif self._cmd_exec_sub is None:
            self._cmd_exec_sub = self.create_subscription(StampedScalar, "command",
                                                          self._on_command, cmd_qos)

        self.timing = self.updater.add(LoopTimingCheck("loop timing", self.rate_hz))
        self.updater.add(FunctionCheck("command", self._command_status))
        self.command_counts = self.updater.add(CounterCheck("command checks", "bad commands"))
        self.params.live = True
        # while commands wait ahead every missed tick has its command: a stall up to the
        # queue's length is then caught up tick by tick (_take_due widens the loop's limit)
        self._ahead = False
        self._ahead_catch_up = max(2, depth)
        self.start_loop(self.rate_hz, self._cycle, spin_s=p["spin_us"] * 1e-6,
                        rt_priority=p["rt_priority"], cpu=p["loop_cpu"],
                        phase_us=p["phase_us"], max_catch_up=2)
        self.get_logger().info(
            f"preset {info.name!r} at {self.rate_hz:g} Hz, driver limit "
            f"+/-{info.command_limit:g}, noise {p['noise_std']:g}")

    def activate_node(self) -> None:
        # commands count from now: one received while inactive is not applied, and until the
        # first one comes (or after command_timeout_s without) the safe command stays
        self._u_t = -math.inf
        self._timed_out = False
        self._before_first_command = True
        if self._estimator is not None:
            self._estimator.reset()
        if self._queue is not None:
            with self._queue_lock:
                self._queue.clear()
        self._driving = True

    def deactivate_node(self) -> None:
        """The safe command at the next tick; return once a tick has applied it."""
        n = self._inactive_ticks
        self._driving = False
        if not self.wait_for_tick(lambda: self._inactive_ticks != n):
            self.get_logger().warning("deactivate: no loop tick applied the safe command yet")
        else:
            self.get_logger().info(f"deactivated: safe command {self._safe:g} applied")

    def release_node(self) -> None:
        self._driving = False
        self.params.live = False
        ended = self.stop_loop()  # the loop thread must not take from a destroyed reader
        if self.plant is not None:
            try:
                self._step_publish(self._safe)
                self.get_logger().info(f"actuator left at the safe command {self._safe:g}")
            except Exception as exc:  # noqa: BLE001 - the release must complete
                self.get_logger().warning(f"cannot apply the safe command: {exc!r}")
            self._release_plant()
        if self._cmd_sub is not None and ended:  # not in the executor: destroyed, made anew
            self._cmd_sub.destroy()
            self._cmd_sub = None
        self.drop_node_checks()

    def lifecycle_summary(self) -> str:
        state = self.lifecycle_state
        if state == "active":
            return "applying commands"
        if state == "inactive":
            return f"reading, applying the safe command {self._safe:g}"
        return "no plant" if state == "unconfigured" else ""

    # ----------------------------------------------------------- executor side
    def _apply(self, _built, values: dict, changed: set) -> None:
        self._cmd_timeout_s = float(values["command_timeout_s"])
        self._safe = float(values["safe_command"])

    def _discard(self, _msg) -> None:
        """Not active: a command received is not applied."""

    def _on_command(self, msg: StampedScalar) -> None:
        if not self._driving:
            return  # not active: not applied (input_mode executor; the loop drains otherwise)
        u = msg.value
        if not math.isfinite(u):
            self.rejected_commands += 1
            return
        if abs(u) > self.info.command_limit:
            self.commands_beyond_limit += 1
        ns = stamp_to_ns(msg.header.stamp)
        if self._queue is not None:
            if not self._enqueue(ns, u):
                return
        else:
            newest, prev = self._cmds
            self._cmds = ((u, ns), newest if ns != newest[1] else prev)
        self._u_t = monotonic()
        if self._trace is not None:
            self._cmd_ns = ns
            self._cmd_rx += 1

    def _enqueue(self, ns: int, u: float) -> bool:
        """Queue a command for the tick it is stamped for; False (counted) if the queue is
        full. A command stamped as a queued one replaces it."""
        with self._queue_lock:
            q = self._queue
            i = bisect.bisect_left(q, ns, key=lambda e: e[0])
            if i < len(q) and q[i][0] == ns:
                q[i] = (ns, u)
                return True
            if len(q) >= self.params.values["command_queue"]:
                self.queue_full += 1
                if self.queue_full == 1 or self.queue_full % 1000 == 0:
                    self.get_logger().warning(
                        f"command stamped {ns} refused: command_queue full "
                        f"({len(q)} waiting; {self.queue_full} refused so far)")
                return False
            q.insert(i, (ns, u))
            return True

    def _take_due(self, deadline_ns: int) -> None:
        """Move the queued commands due at ``deadline_ns`` into the newest/previous pair,
        and say whether commands wait *ahead* (stamped over a period past this tick: a
        trajectory sent ahead, not a controller's stream): only then is a stall caught up."""
        with self._queue_lock:
            q = self._queue
            k = bisect.bisect_right(q, deadline_ns, key=lambda e: e[0])
            ahead = len(q) > k and q[-1][0] > deadline_ns + self._period_ns
            due = q[:k]
            if k:
                del q[:k]
        if ahead != self._ahead:
            self._ahead = ahead
            self.loop.max_catch_up = self._ahead_catch_up if ahead else 2
        if not k:
            return
        newest = (due[-1][1], due[-1][0])
        prev = (due[-2][1], due[-2][0]) if k >= 2 else self._cmds[0]
        self._cmds = (newest, prev)

    def _on_reset(self, request, response):
        self._reset_requested = True
        self.resets += 1
        response.success = True
        response.message = (f"plant {self.info.name!r} reset to its initial state at the "
                            "next cycle")
        return response

    def _take_episodes(self) -> None:
        """Log the safe-command episodes that ended (executor thread, not the loop)."""
        while self._episodes:
            length, cycles, initial = self._episodes.popleft()
            if initial:
                self.get_logger().info(
                    f"first command after {length:.3f} s at the safe command {self._safe:g} "
                    f"({cycles} cycles)")
                continue
            self.safe_episodes += 1
            self._episode_error = (f"safe command {self._safe:g} was applied for {length:.3f} s "
                                   f"({cycles} cycles): no command for longer than "
                                   f"{self._cmd_timeout_s:g} s")
            self.get_logger().warning(self._episode_error + "; commands back")

    def publish_diagnostics(self):
        stats = self.loop.stats if self.loop is not None else None
        self._take_episodes()
        if stats is not None:
            self.timing.update(stats.cycles, stats.t_last, stats.overruns,
                               stalls=self.take_loop_stalls(),
                               **{"Period max in window (us)": self.window_period_max_us(),
                                  "Period p99 (us)": stats.period_us.percentile(99),
                                  "Compute mean (us)": stats.compute_us.mean,
                                  "Late cycles caught up": stats.caught_up})
            self.command_counts.update(**{"non-finite commands": self.rejected_commands,
                                          "commands beyond driver limit":
                                              self.commands_beyond_limit,
                                          "commands refused, command_queue full":
                                              self.queue_full})
        return super().publish_diagnostics()

    def _command_status(self, stat: Status, now_s: float) -> None:
        age = now_s - self._u_t
        stat.add("Timeout (s)", self._cmd_timeout_s)
        stat.add("Age (s)", age)
        stat.add("Safe command", self._safe)
        stat.add("Applied command", self.applied)
        stat.add("Command timeouts", self.command_timeouts)
        stat.add("Safe cycles", self.safe_cycles)
        stat.add("Safe-command episodes after the first command", self.safe_episodes)
        if self._queue is not None:
            stat.add("Commands queued for later ticks", len(self._queue))
        if self._estimator is not None:
            stat.add("Ticks without their command", self._estimator.missing)
            stat.add("Of them on the trend estimate", self._estimator.estimated)
        episode, self._episode_error = self._episode_error, ""
        if not self._driving:
            stat.summary(OK, f"{self.lifecycle_state}: safe command {self._safe:g} applied, "
                             "commands not accepted")
        elif math.isinf(age):
            stat.summary(WARN, f"no command received: applying safe command {self._safe:g}")
        elif age > self._cmd_timeout_s:
            stat.summary(ERROR, f"command stale for {age:.3f} s: applying safe command "
                                f"{self._safe:g}")
        elif episode:
            stat.summary(ERROR, episode)
        else:
            stat.summary(OK, "command fresh")

    # --------------------------------------------------------------- loop side
    def _cycle(self, t: float) -> None:
        if not self._driving:  # unconfigured or inactive: the safe command, reading goes on
            if self._cmd_sub is not None:
                self._cmd_sub.drain(self._discard)
            self._step_publish(self._safe)
            self._inactive_ticks += 1
            if self._trace is not None:
                self._trace.add((int(self.loop.deadline * 1e9), int(t * 1e9), 0, self._cmd_rx,
                                 self._pub_ns, 1), (self._safe, self._y))
            return
        if self._cmd_sub is not None:
            # depth 1: normally one; with command_queue those sent ahead, queued
            self._cmd_sub.drain(self._on_command, limit=64 if self._queue is None else 4096)
        if self._queue is not None:
            self._take_due(wall_ns(self.loop.deadline))
        if t - self._u_t > self._cmd_timeout_s:
            if not self._timed_out:
                self._timed_out = True
                self.command_timeouts += 1
                self._episode_t0 = t
                self._episode_c0 = self.safe_cycles
            self.safe_cycles += 1
            u = self._safe
        else:
            if self._timed_out:
                self._timed_out = False
                self._episodes.append((t - self._episode_t0, self.safe_cycles - self._episode_c0,
                                       self._before_first_command))
            # also when the first command came before the first cycle (no start-up episode):
            # the next timeout is then a real one, not "before the first command"
            self._before_first_command = False
            cmd, cmd_prev = self._cmds
            u = cmd[0]
            est = self._estimator
            if est is not None:
                # the tick's own time (wall): a command stamped later is a later tick's (a
                # late-running tick); this tick's is stamped after the previous tick
                deadline_ns = wall_ns(self.loop.deadline)
                u1, ns1 = command_for_tick(cmd, cmd_prev, deadline_ns)
                u = est.command(u1, ns1, deadline_ns - self._period_ns)
                self._cmd_ns = ns1  # traced: the command this tick was based on
        self._step_publish(u)
        if self._trace is not None:
            self._trace.add((int(self.loop.deadline * 1e9), int(t * 1e9), self._cmd_ns,
                             self._cmd_rx, self._pub_ns, int(self._timed_out)), (u, self._y))

    def _step_publish(self, u: float) -> None:
        self.applied = u
        if self._reset_requested:
            self._reset_requested = False
            self.plant.reset(u)
        y = self.plant.step(u)
        if y != y:  # an instrument without a new sample this tick: nothing published
            return
        u = getattr(self.plant, "command", u)  # an instrument: the command the sample followed
        ns = now_ns()
        if self._tick_stamps and self._ahead and self.loop is not None and self.loop.running:
            # the simulated plant's own time: its tick (a caught-up tick is not "now")
            ns = max(wall_ns(self.loop.deadline), self._pub_ns + 1)
        self._pub_ns, self._y = ns, y
        sec, nsec = divmod(ns, 1_000_000_000)
        self.pub.publish(self._pack(sec, nsec, y))
        self.pub_applied.publish(self._pack(sec, nsec, u))  # the displacement's stamp: the key

    def log_extra_summary(self) -> None:
        self.get_logger().info(
            f"commands: {self.rejected_commands} non-finite refused, "
            f"{self.commands_beyond_limit} beyond the driver limit; resets {self.resets}; "
            f"command timeouts {self.command_timeouts} ({self.safe_cycles} cycles at the safe "
            f"command; {self.safe_episodes} episodes after the first command)"
            + ("" if self._estimator is None else
               f"; ticks without their command {self._estimator.missing} "
               f"({self._estimator.estimated} on the trend estimate)"))

    def destroy_node(self):
        self.shutdown()  # releases: the loop thread must not take from a destroyed reader
        return super().destroy_node()



def main(args=None) -> int:
    """Run the actuator node (``ros2 run phaser_ros actuator``)."""
    return run_node("actuator", ActuatorNode, args)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
