"""Phase-control closed loop at a fixed rate (Cruz-Hernández & Hayward 2001).

Subscribes ``setpoint`` (``std_msgs/Float64``, reliable depth 1, so
``ros2 topic pub /setpoint std_msgs/msg/Float64 "{data: 0.5}"`` works; in
force from its arrival), ``setpoint_stamped`` (``msg_defs/StampedScalar``,
best effort depth 20: each sample stamped with the instant it applies at,
taken by the first cycle due at that instant -- a stream published a few
periods ahead, as the setpoint node's ``stamped`` mode does, never misses its
period; :class:`phaser_ros.core.supervisor.ScheduledReference`; a sample
stamped in the past applies at once, one out of order or over 1 s ahead is
refused and counted; the newest event of the two topics is the reference) and
``displacement`` (``msg_defs/StampedScalar``, best effort depth 1); publishes
``command`` (``msg_defs/StampedScalar``, best effort depth 1) and
``controller_state`` (``msg_defs/ControllerState``, reliable, every cycle).
Services ``~/enable`` (``std_srvs/SetBool``, bumpless both ways: disabling
holds the last command, enabling resumes from it; while active, see below) and ``~/reset``
(``std_srvs/Trigger``: bumpless reset of the filters and integrator, and of
the rejected-setpoint counters).

The loop (:class:`phaser_ros.core.control.PhaserController`, the shipped
design's mode by default; ``variable``, ``fixed``, ``hilbert``, ``pd``,
``gain_only``, ``feedforward_fixed`` / ``_variable`` (the phaser on the
feed-forward only, the loop ``gain_only``'s), or -- with ``model_file`` naming
the identification JSON that
``phaser-ros identify`` writes beside its YAML -- ``inverse_preisach`` and
``inverse_preisach_fixed`` / ``_variable`` (the online inverse of the
identified Preisach model as feed-forward, the phaser on the feedback path),
selectable live by the ``mode`` parameter) runs on its own thread sleeping to
absolute deadlines. Inputs (``input_mode``): ``loop`` (default) -- the loop
thread takes the latest setpoint and displacement from the middleware itself
at each cycle and, if this period's displacement has not arrived yet, waits
for it up to ``feedback_wait_us`` (``rcl_wait``, GIL released): the command
follows the sample by the transport time plus one computation, and no
executor thread wakes per 1 kHz message (:mod:`phaser_ros.ros.direct`).
"This period's" sample is recognised by its stamp: with ``phase_us`` >= 0
the actuator ticks at the multiples of the period on the host's
``CLOCK_MONOTONIC`` (its ``phase_us`` 0, same host), so the sample for the
cycle whose deadline is ``phase_us`` after a multiple is the one stamped
after that multiple (the stamp, wall clock, is converted to the monotonic
clock each cycle). A sample that arrives late is then taken as what it is,
the previous period's, and the loop never settles one period behind; with
``phase_us`` -1 (not aligned) a sample counts as new if it was received
after the last command went out. A cycle whose sample did not come within the
wait runs (``feedback_timeout_action`` ``extrapolate``, the default) on the
last two samples of consecutive periods extrapolated one period -- the
one-period-old sample (``previous``) differs from the true one by the
signal's change over a period, which the loop gain turns into a command
kick that rings the plant's resonance. A cycle that runs a period or more
late (its thread woke late, a caught-up cycle) finds a later period's
sample; it then takes the stamped reference of that later instant too
(:func:`~phaser_ros.core.supervisor.reference_instant_ns`), so that its error
pairs values of one instant;
``executor`` -- subscriptions served by the executor thread hand over their
latest values by plain attribute writes (then use ``phase_us`` ~600 so the
sample has arrived when the loop ticks). Services and parameters are always
served by the executor (``rclpy.experimental.EventsExecutor``) on the main
thread; with ``rt_priority`` > 1 that thread runs at ``SCHED_FIFO``
``rt_priority - 1``, so that holding the GIL it is not preempted by normal
processes while the loop thread waits for it. A live parameter change is
validated in the on-set callback (refused with the reason if invalid, at
once); the new controller -- a lead-phaser design that takes seconds for a
high order -- is then designed in a worker process
(:mod:`phaser_ros.ros.design_worker`), so neither the parameter service nor
the loop waits for it, and the loop swaps it in bumplessly at its next cycle
once it is ready (logged with the design time). The running controller
stays in force meanwhile. A successful ``set_parameters`` reply to such a
change means *accepted, building* (rclpy carries no reason on success):
the outcome is ``/diagnostics`` ``controller: design`` -- the design in
progress, then the last design's parameters, outcome (``in force`` or
``failed: <reason>``, WARN until a later design succeeds) and time. A design
that fails in the worker is logged and the parameters are set back to the
running controller's (a second parameter event), so the parameter server
and the running filter disagree only while a design is in progress, which
``controller: design`` shows.

Managed node (docs/lifecycle.md): ``configure`` checks every parameter,
reads the model file and designs the controller before its loop starts
(the transition's reply waits for it; at start in this process, later in
the worker: :meth:`ControllerNode._design_now`), a refusal leaves the node unconfigured
with the reason in the log and in ``controller: lifecycle``; *inactive* --
the loop thread runs and publishes ``controller_state`` (``enabled`` false)
but ``command`` is a lifecycle publisher and stays silent, and the command
in force follows the actuator's ``command_applied``; ``activate`` closes the
loop bumplessly from that command (filters and integrator re-initialized
from the feedback and it); ``deactivate`` opens the loop (the actuator holds
the last command for its ``command_timeout_s``, then applies its own safe
command); ``cleanup`` / ``shutdown`` stop the loop and release the design.
``~/enable`` acts inside *active* only: false opens the loop (held), true
closes it; called while not active it records what the next ``activate``
does (``start_enabled`` is its initial value). ``autostart`` (default true)
walks the node to active at start. Read-only parameters that contradict
each other (``phase_us`` + ``feedback_wait_us`` beyond the period) can never
be configured in this process: they end it at start with exit code 2, as an
invalid parameter override does.

Bad input: a non-finite setpoint, or one outside
``[setpoint_min, setpoint_max]``, is refused (the previous setpoint stays in
force) and counted in ``rejected_setpoints`` and ``/diagnostics``; it is never
clamped. A displacement older than ``displacement_timeout_s`` opens the loop
(ERROR in diagnostics): the command in force is *held* for ``stale_hold_s``
(default 0.5 s) -- an actuator (or sensor) process that stalled, e.g. frozen
by the scheduler, resumes at the command it last applied instead of being
kicked to ``safe_command`` and back --, then, feedback still missing (the
actuator is dead), ``safe_command`` is commanded. When fresh feedback returns
the loop resumes bumplessly from the command in force: filters and integrator
are re-initialized from the fresh feedback and that command
(:meth:`PhaserController.reset`), so an actuator killed and restarted does
not see a command jump. Each stale episode is logged at WARN with its length
(and whether it went safe) when it ends. (If the loop thread itself
was frozen longer than the timeout -- a scheduler stall -- it holds the
command for one cycle first, so that its subscriptions can deliver what
arrived meanwhile; such stalls are counted in diagnostics.)

Stale reference: with ``reference_timeout_s`` > 0, no accepted setpoint for
longer than that (counted from the node's start) opens the loop:
``reference_timeout_action`` ``'hold'`` holds the command in force
(``controller: reference`` WARN), ``'safe'`` commands ``safe_command``
(ERROR); ``controller_state.enabled`` is false meanwhile. The next accepted
setpoint closes the loop again bumplessly. ``0`` = never time out.

Restart (bumpless hand-over rule): a controller starts with its feedback
stale, so it commands ``safe_command``; the actuator applies its own
``safe_command`` once commands stop for ``command_timeout_s``, so with the
two safe values equal (both default 0) a restarted controller finds the
actuator at the command it starts from and closes the loop from it
bumplessly at its first fresh displacement.

SIGINT/SIGTERM: the loop stops, the final statistics are logged and the
process exits 0. ``ROS_AUTOMATIC_DISCOVERY_RANGE`` unset at start is set to
``LOCALHOST`` (logged); an explicit value is respected.
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque

from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger

from msg_defs.msg import ControllerState, StampedScalar
from phaser_ros.core import parameters as spec
from phaser_ros.core.design import (INVERSE_MODES, ROS_PARAMETERS, ControllerConfig, load_model,
                                    make_controller)
from phaser_ros.core.supervisor import (REFERENCE_ACTIONS, LoopSupervisor, ScheduledReference,
                                        extrapolate_missing_sample, reference_instant_ns)
from phaser_ros.ros import defaults
from phaser_ros.ros.base import AUTOSTART, PhaserNode, check_phase, monotonic, wall_ns
from phaser_ros.ros.design_worker import DesignWorker
from phaser_ros.ros.direct import DirectSubscription
from phaser_ros.ros.feedback import TIMED_OUT, take_all, wait_for_sample
from phaser_ros.ros.diagnostics import (
    ERROR,
    OK,
    WARN,
    CounterCheck,
    FunctionCheck,
    LoopTimingCheck,
    Status,
)
from phaser_ros.ros.loop import RingStats
from phaser_ros.ros.params import LiveParameters, ParamSpec, set_back_parameters
from phaser_ros.ros.qos import CONTROL_QOS, SETPOINT_QOS, SETPOINT_STREAM_QOS, STATE_QOS
from phaser_ros.ros.runtime import (now_ns, prepare_executor_thread, process_nice_spec,
                                    rt_priority_spec, run_node)
from phaser_ros.ros.stamps import stamp_to_ns
from phaser_ros.ros.wire import CdrWriter

__all__ = ["ControllerNode", "PARAMETERS", "CONTROLLER_PARAMETERS", "main"]


def _controller_specs() -> tuple[ParamSpec, ...]:
    """One ParamSpec per :data:`phaser_ros.core.parameters.CONTROLLER_PARAMETERS` entry.

    Type, units, description, range, choices, lengths, rules and read-only
    come from the core's one specification; defaults from
    :mod:`phaser_ros.ros.defaults` (the design for the default preset), else
    the specification's.
    """
    specs = []
    for p in spec.CONTROLLER_PARAMETERS:
        default = spec.ros_value(p, defaults.CONTROLLER.get(p.name, p.default))
        specs.append(ParamSpec(p.name, default, p.doc, units=p.units, range=p.range,
                               read_only=p.read_only, choices=p.choices, constraints=p.rules,
                               min_length=p.min_length, max_length=p.max_length))
    return tuple(specs)


#: parameters read by phaser_ros.core.design.ControllerConfig (same names)
CONTROLLER_PARAMETERS = _controller_specs()

#: the node's own parameters
NODE_PARAMETERS = (
    ParamSpec("setpoint_min", float(defaults.SETPOINT_LIMITS[0]),
              "lowest accepted setpoint; lower ones are refused and counted (never clamped)",
              units="output units", range=(-1e9, 1e9), constraints="< setpoint_max"),
    ParamSpec("setpoint_max", float(defaults.SETPOINT_LIMITS[1]),
              "highest accepted setpoint; higher ones are refused and counted (never clamped)",
              units="output units", range=(-1e9, 1e9), constraints="> setpoint_min"),
    ParamSpec("displacement_timeout_s", 0.05,
              "feedback older than this is stale: the loop commands safe_command", units="s",
              range=(0.001, 10.0)),
    ParamSpec("safe_command", 0.0, "command sent once the feedback has been stale for "
              "longer than stale_hold_s (a dead actuator), and before any feedback",
              units="input units", range=(-1e6, 1e6),
              constraints="within [command_min, command_max]"),
    ParamSpec("stale_hold_s", 0.5,
              "feedback stale: hold the command in force this long before commanding "
              "safe_command (a stalled actuator resumes without a kick); 0 = safe at once",
              units="s", range=(0.0, 3600.0)),
    ParamSpec("reference_timeout_s", 0.0,
              "no accepted setpoint for longer than this opens the loop "
              "(reference_timeout_action); 0 = never", units="s", range=(0.0, 3600.0)),
    ParamSpec("reference_timeout_action", "hold",
              "on a reference timeout: 'hold' the command in force (WARN) or command "
              "safe_command (ERROR)", choices=REFERENCE_ACTIONS),
    ParamSpec("start_enabled", True, "close the loop at start (else hold the command until "
              "~/enable)", read_only=True),
    ParamSpec("spin_us", 0.0, "busy-wait before each deadline (cuts wake-up jitter, costs CPU)",
              units="us", range=(0.0, 500.0), read_only=True),
    ParamSpec("phase_us", 200.0,
              "loop phase: deadlines phase_us after each multiple of the period on the "
              "host's CLOCK_MONOTONIC, i.e. this long after the actuator and setpoint "
              "(phase 0) ticked, so the command reaches the actuator before its next tick "
              "(input_mode executor: ~600, the sample must have arrived); -1 = not aligned",
              units="us", range=(-1.0, 1e6), read_only=True),
    ParamSpec("input_mode", "loop",
              "'loop': the loop thread takes setpoint and displacement itself and waits for "
              "this period's displacement up to feedback_wait_us; 'executor': executor "
              "callbacks hand the latest values over", choices=("loop", "executor"),
              read_only=True),
    ParamSpec("feedback_wait_us", 500.0,
              "input_mode loop: longest wait for this period's displacement before the cycle "
              "runs on the previous one (counted); 0 = never wait", units="us",
              range=(0.0, 1e6), read_only=True, constraints="phase_us + feedback_wait_us < "
              "the period"),
    ParamSpec("feedback_timeout_action", "extrapolate",
              "input_mode loop, phase_us >= 0: a cycle whose displacement did not come within "
              "feedback_wait_us runs on 'previous' (the last sample, one period old) or "
              "'extrapolate' (the last two samples of consecutive periods extrapolated one "
              "period: a stale sample, multiplied by the loop gain, kicks the command)",
              choices=("previous", "extrapolate"), read_only=True),
    rt_priority_spec(executor=True),  # SCHED_FIFO 50 by default, normal scheduling if refused
    process_nice_spec(),  # the loop nodes' nice value (runtime.run_node applies it)
    ParamSpec("loop_cpu", -1, "pin the loop thread to this CPU; -1 = no affinity",
              range=(-1, 1023), read_only=True),
    ParamSpec("diagnostics_period_s", 1.0, "period of /diagnostics reports", units="s",
              range=(0.05, 60.0), read_only=True),
    AUTOSTART,
)

PARAMETERS = CONTROLLER_PARAMETERS + NODE_PARAMETERS

#: the non-string fields of controller_state in the order ``_cycle`` writes them
STATE_FIELDS = ("header.stamp.sec", "header.stamp.nanosec", "reference", "feedback", "error",
                "output", "phaser_angle_deg", "magnitude", "saturated", "enabled", "cycle",
                "cycle_period_us", "compute_time_us", "period_error_us", "overruns",
                "latency_us", "rejected_setpoints")


def validate_config(values: dict) -> ControllerConfig:
    """Validate ``values`` (all parameters) and return the controller configuration (fast).

    Raises
    ------
    ValueError
        Any invalid value or combination (the message names it).
    """
    config = ControllerConfig.from_ros_params({k: values[k] for k in ROS_PARAMETERS})
    lo, hi = values["setpoint_min"], values["setpoint_max"]
    if not lo < hi:
        raise ValueError(f"setpoint_min {lo!r} must be < setpoint_max {hi!r}")
    safe = values["safe_command"]
    if not config.command_min <= safe <= config.command_max:
        raise ValueError(f"safe_command {safe!r} outside [command_min, command_max] = "
                         f"[{config.command_min!r}, {config.command_max!r}]")
    # a model file is read (and refused if bad) when given, whatever the mode, so that
    # a later live switch to an inverse_preisach mode cannot fail on it
    if config.model_file or config.mode in INVERSE_MODES:
        load_model(config.model_file)  # "no model_file given" for an inverse mode without one
    return config


def build_controller(values: dict) -> tuple[ControllerConfig, object]:
    """Validate ``values`` (all parameters) and build the controller they describe (slow:
    the lead phasers' design; the node does it in a worker process on a live change).

    Raises
    ------
    ValueError
        Any invalid value or combination (the message names it).
    """
    config = validate_config(values)
    model = load_model(config.model_file) if config.model_file else None
    return config, make_controller(config, model=model)


class ControllerNode(PhaserNode):
    """The closed-loop phase controller (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("controller", **kwargs)
        self._worker = DesignWorker()
        self._building: tuple[int, list[str], float] | None = None  # (generation, names, t0)
        self._build_error = ""  # the next mode report is ERROR with this
        self.designs = 0  # designs requested (configure and live changes): the generation
        self.designs_failed = 0
        #: the last design's outcome (generation, parameters, "in force" / "failed: ...", s)
        self.last_design: tuple[int, list[str], str, float] | None = None
        self.params = LiveParameters(self, PARAMETERS, build=self._build, apply=self._apply,
                                     build_initial=False)
        p = self.params.values
        self.config = None
        self.sup = None
        self.loop = None
        self.rate_hz = float(p["rate_hz"])
        self.executor_name = "?"
        self._poll_timer = None
        self._sp_sub = self._disp_sub = self._sps_sub = self._applied_sub = None
        self._exec_subs = []
        self.cmd_pub = self.state_pub = None
        self._enabled_wanted = bool(p["start_enabled"])  # ~/enable's last word
        self._active = False  # lifecycle active (written by the executor, read by the loop)
        # read-only (fixed for this process): refused here, once (exit 2), not at configure
        period_us = 1e6 / self.rate_hz
        check_phase(p["phase_us"], self.rate_hz)
        if (p["input_mode"] == "loop" and p["feedback_wait_us"] > 0.0
                and max(p["phase_us"], 0.0) + p["feedback_wait_us"] >= period_us):
            raise ValueError(f"phase_us {p['phase_us']:g} + feedback_wait_us "
                             f"{p['feedback_wait_us']:g} must be below the period "
                             f"{period_us:g} us")
        self.updater.add(FunctionCheck("design", self._design_status))
        self.start_diagnostics(p["diagnostics_period_s"])
        self._constructing = True  # _design_now: in this process
        self.autostart()
        self._constructing = False
        # after autostart: a client that waits for this service finds the node active
        self.create_service(SetBool, "~/enable", self._on_enable)
        self.create_service(Trigger, "~/reset", self._on_reset)

    # ---------------------------------------------------------------- lifecycle
    def _design_now(self, config: ControllerConfig, names: list[str]):
        """Design ``config`` for ``configure`` and wait for it; ``ValueError`` refuses.

        The transition's reply waits for the design whichever process makes
        it, and no loop of this node runs yet. At start (autostart, in the
        constructor, before the executor exists) it is designed in this
        process, at the node's weight, as the constructor did before the
        nodes were managed: in the worker process (its own scheduler group,
        nice 0) the shipped design took 24.6 s on the loaded 2-core machine
        and the tests' graphs timed out. A later configure comes from the
        executor thread, which runs at SCHED_FIFO ``rt_priority - 1`` when
        asked to: a design there would hold a CPU at real-time priority for
        seconds, so it goes to the worker, as live changes do.
        """
        self.designs += 1
        t0 = monotonic()
        self._building = (self.designs, names, t0)
        try:
            if self._constructing:
                try:
                    ctrl, error, seconds = make_controller(config), "", monotonic() - t0
                except ValueError as exc:
                    ctrl, error, seconds = None, str(exc), monotonic() - t0
            else:
                gen = self._worker.submit(config)
                while True:
                    r = self._worker.result()
                    if r is not None and r.generation == gen:
                        break
                    time.sleep(0.02)
                ctrl, error, seconds = r.controller, r.error, r.seconds
        finally:
            self._building = None
        where = "" if self._constructing else " in a worker process"
        if error:
            self.designs_failed += 1
            self.last_design = (self.designs, names, f"failed: {error}", seconds)
            raise ValueError(f"design failed: {error}")
        self.last_design = (self.designs, names, "in force", seconds)
        self.get_logger().info(f"{config.mode!r} controller designed in {seconds:.2f} s{where}")
        return ctrl

    def configure_node(self) -> None:
        p = self.params.values
        config = validate_config(p)  # parameters and the model file (refused with the reason)
        ctrl = self._design_now(config, ["configure"])
        self.config = config
        self.rate_hz = self.config.rate_hz
        # --- latest-value handoff, executor thread -> loop thread (plain writes)
        self._r = 0.0
        self._disp = (0.0, 0, -math.inf)  # (value, stamp ns, arrival monotonic s)
        self._sp_lo, self._sp_hi = p["setpoint_min"], p["setpoint_max"]
        self._r_t = -math.inf  # arrival of the last accepted setpoint (none yet)
        # --- the supervisory logic (core, no clock of its own: times are arguments)
        self.sup = LoopSupervisor(
            ctrl, safe_command=p["safe_command"],
            displacement_timeout_s=p["displacement_timeout_s"], t_start=monotonic(),
            reference_timeout_s=p["reference_timeout_s"],
            reference_action=p["reference_timeout_action"], enabled=False,
            stale_hold_s=p["stale_hold_s"])  # open until activate (_enabled_wanted then)
        self.rejected_nonfinite = 0
        self.rejected_out_of_range = 0
        self._rejected = 0
        self.bad_displacements = 0
        self.setpoints_received = 0
        self.feedback_wait_timeouts = 0
        self._prev_pub_ns = 0  # wall time of the last command (ns): fresher samples are new
        self.input_mode = p["input_mode"]
        self._wait_s = p["feedback_wait_us"] * 1e-6 if self.input_mode == "loop" else 0.0
        self._extrapolate = p["feedback_timeout_action"] == "extrapolate"
        self._real = self._real_prev = (0.0, 0)  # last two real samples (value, stamp ns)
        self.extrapolated_cycles = 0
        # --- loop-thread state
        self._nominal_us = 1e6 / self.rate_hz
        self._period_s = 1.0 / self.rate_hz
        self._period_ns = int(round(1e9 / self.rate_hz))
        #: setpoint_stamped samples waiting for their instant (loop thread only)
        self.scheduled = ScheduledReference(self._period_ns)
        self._stamped_rx: deque = deque(maxlen=1024)  # executor input mode: handed to the loop
        self._scheduled_refused_base = 0
        #: aligned loops: this cycle's sample is stamped after deadline - phase (module doc)
        self._phase_s = p["phase_us"] * 1e-6 if p["phase_us"] >= 0 else -1.0
        self._phase_ns = int(round(p["phase_us"] * 1e3))
        self.latency_us = RingStats(10000)
        # per-cycle trace for offline timing analysis (PHASER_ROS_TRACE_DIR; phaser_ros.ros.trace)
        # fb: the feedback code of _take_aligned (4 when the loop does not align)
        self.start_trace(
            ("deadline_ns", "t_ns", "deadline_wall_ns", "cycle", "disp_stamp_ns", "fb",
             "ref_stamp_ns", "passed_over", "cmd_ns"), ("r", "y", "u"))

        # the 1 kHz publishes send CDR bytes written by phaser_ros.ros.wire (the same messages
        # on the wire, ~1/10 of the typed publish's conversion cost)
        self._cmd_pack = CdrWriter(StampedScalar).bind(**{"header.frame_id": ""}).pack
        self._state_writer = CdrWriter(ControllerState)
        self._state_packs: dict[str, object] = {}  # mode -> pack, STATE_FIELDS order
        self._state_pack = self._state_pack_for("")
        # publishers, executor subscriptions and timers: created at the first configure and
        # kept (the events executor must not see entities destroyed under it, rclpy 7.1)
        if self.cmd_pub is None:
            # drives the hardware: a lifecycle publisher, silent unless active
            self.cmd_pub = self.create_lifecycle_publisher(StampedScalar, "command", CONTROL_QOS)
            self.state_pub = self.create_publisher(ControllerState, "controller_state",
                                                   STATE_QOS)
        # inactive: the command held follows what the actuator applies (bumpless activate)
        self._applied_sub = DirectSubscription(self, StampedScalar, "command_applied",
                                               CONTROL_QOS)
        if self.input_mode == "loop":  # taken by the loop thread (module docstring)
            self._sp_sub = DirectSubscription(self, Float64, "setpoint", SETPOINT_QOS)
            self._sps_sub = DirectSubscription(self, StampedScalar, "setpoint_stamped",
                                               SETPOINT_STREAM_QOS)
            self._disp_sub = DirectSubscription(self, StampedScalar, "displacement",
                                                CONTROL_QOS)
        elif not self._exec_subs:
            self._exec_subs = [
                self.create_subscription(Float64, "setpoint", self._on_setpoint, SETPOINT_QOS),
                self.create_subscription(StampedScalar, "setpoint_stamped", self._on_stamped_rx,
                                         SETPOINT_STREAM_QOS),
                self.create_subscription(StampedScalar, "displacement", self._on_displacement,
                                         CONTROL_QOS)]

        self.timing = self.updater.add(LoopTimingCheck("loop timing", self.rate_hz))
        self.updater.add(FunctionCheck("feedback", self._feedback_status))
        self.updater.add(FunctionCheck("reference", self._reference_status))
        self.setpoint_counts = self.updater.add(CounterCheck("setpoint", "rejected setpoints"))
        self.saturation = self.updater.add(
            CounterCheck("output", "saturated cycles", level=WARN))
        self.updater.add(FunctionCheck("mode", self._mode_status))
        self._reported_stale_events = 0
        self._t_inactive = math.nan  # the last inactive cycle's start (loop thread)
        if self._poll_timer is None:
            self._poll_timer = self.create_timer(0.05, self._poll_build)
        self.params.live = True
        self.start_loop(self.rate_hz, self._cycle, spin_s=p["spin_us"] * 1e-6,
                        rt_priority=p["rt_priority"], cpu=p["loop_cpu"],
                        phase_us=p["phase_us"],
                        stall_threshold_s=p["displacement_timeout_s"])
        self.get_logger().info(
            f"mode {self.config.mode!r} at {self.rate_hz:g} Hz, K={self.config.loop_gain:g}, "
            f"kff={self.config.feedforward_gain:g}, band {self.config.band_hz} Hz, "
            f"setpoints accepted in [{self._sp_lo:g}, {self._sp_hi:g}]; inputs taken by the "
            + ("loop thread (feedback wait "
               f"{p['feedback_wait_us']:g} us)" if self.input_mode == "loop" else "executor"))

    def activate_node(self) -> None:
        self.sup.resume_cycles()  # the inactive time is no stall
        if self._enabled_wanted:
            self.get_logger().info(self.sup.enable(True))
        self._active = True

    def deactivate_node(self) -> None:
        self._active = False
        self._enabled_wanted = self.sup.enabled
        self.sup.enable(False)  # hold; the lifecycle publisher falls silent after this

    def release_node(self) -> None:
        self._active = False
        self.params.live = False
        ended = self.stop_loop()  # the loop thread must not take from a destroyed reader
        self._worker.close()
        self._building = None
        if ended:  # the direct readers are not in the executor: destroyed, made anew
            for sub in (self._sp_sub, self._sps_sub, self._disp_sub, self._applied_sub):
                if sub is not None:
                    sub.destroy()
            self._sp_sub = self._disp_sub = self._sps_sub = self._applied_sub = None
        if self.sup is not None:
            self._enabled_wanted = self._enabled_wanted or self.sup.enabled
        self.sup = None
        self.config = None
        self.drop_node_checks()
        self.updater.add(FunctionCheck("design", self._design_status))

    def lifecycle_summary(self) -> str:
        state = self.lifecycle_state
        if state == "active":
            return "commanding" if self.sup is not None and self.sup.enabled else \
                "active, loop opened by ~/enable (command held)"
        if state == "inactive":
            return "not commanding (command silent), following the applied command"
        return "no controller" if state == "unconfigured" else ""

    # ------------------------------------------------------------- parameters
    def _build(self, values: dict, changed: set):
        if changed & set(ROS_PARAMETERS):
            return validate_config(values)  # the design itself: a worker process (_apply)
        # node-only change: cross-check, no new controller
        lo, hi = values["setpoint_min"], values["setpoint_max"]
        if not lo < hi:
            raise ValueError(f"setpoint_min {lo!r} must be < setpoint_max {hi!r}")
        safe = values["safe_command"]
        if not self.config.command_min <= safe <= self.config.command_max:
            raise ValueError(f"safe_command {safe!r} outside [command_min, command_max]")
        return None

    def _design_status(self, stat: Status, now_s: float) -> None:
        """The outcome of the newest design (the parameter contract's observable half)."""
        building = self._building
        stat.add("Designs", self.designs)
        stat.add("Designs failed", self.designs_failed)
        stat.add("In progress", "no" if building is None else
                 f"design {self.designs}, parameters {building[1]}, for "
                 f"{monotonic() - building[2]:.1f} s")
        last = self.last_design
        if last is None:
            stat.add("Last design", "none")
            stat.summary(OK if building is None else WARN,
                         "no design yet" if building is None else "designing")
            return
        gen, names, outcome, seconds = last
        stat.add("Last design", gen)
        stat.add("Last design parameters", ", ".join(names))
        stat.add("Last design outcome", outcome)
        stat.add("Last design time (s)", seconds)
        if building is not None:
            stat.summary(WARN, f"design {self.designs} in progress for parameters {building[1]} "
                               "(the running controller stays in force)")
        elif outcome != "in force":
            stat.summary(WARN, f"design {gen} for parameters {names} {outcome}; the parameters "
                               "were set back to the running controller's")
        else:
            stat.summary(OK, f"design {gen} for parameters {names} in force")

    def _apply(self, built, values: dict, changed: set) -> None:
        self._sp_lo, self._sp_hi = values["setpoint_min"], values["setpoint_max"]
        self.sup.configure(safe_command=values["safe_command"],
                           displacement_timeout_s=values["displacement_timeout_s"],
                           reference_timeout_s=values["reference_timeout_s"],
                           reference_action=values["reference_timeout_action"],
                           stale_hold_s=values["stale_hold_s"])
        self.set_stall_threshold(values["displacement_timeout_s"])
        if built is None:
            return
        if built == self.config:  # back to the running design (or a revert): nothing to build
            if self._building is not None:
                self._worker.close()
                self._building = None
            return
        gen = self._worker.submit(built)
        self.designs += 1
        self._building = (gen, sorted(changed), monotonic())
        self.get_logger().info(
            f"parameters {sorted(changed)} changed: designing the new {built.mode!r} controller "
            "in a worker process (the running one stays in force until it is ready)")

    def _poll_build(self) -> None:
        """Executor timer: swap in a finished design (bumplessly), or revert a failed one."""
        if self._building is None:
            return
        r = self._worker.result()
        if r is None:
            return
        gen, names, _t0 = self._building
        if r.generation != gen:
            return
        self._building = None
        if r.error:
            self.designs_failed += 1
            self.last_design = (self.designs, names, f"failed: {r.error}", r.seconds)
            self._build_error = (f"design for parameters {names} failed ({r.error}); "
                                 "parameters reverted to the running controller's")
            self.get_logger().error(self._build_error)
            running = self.config
            back = set_back_parameters(running, r.config, ROS_PARAMETERS)
            result = self.set_parameters_atomically(back)
            if not result.successful:
                self.get_logger().error(f"parameters {[b.name for b in back]} not set back: "
                                        f"{result.reason}")
            return
        self.last_design = (self.designs, names, "in force", r.seconds)
        self.config = r.config
        self.sup.swap(r.controller)  # the loop swaps it in, bumplessly, next cycle
        self.get_logger().info(
            f"new {r.config.mode!r} controller for parameters {names} in force: designed in "
            f"{r.seconds:.2f} s in a worker process, swapped in bumplessly")

    # --------------------------------------------------------- executor side
    def _setpoint_ok(self, r: float) -> bool:
        """Finite and inside [setpoint_min, setpoint_max]; else counted as rejected."""
        if not math.isfinite(r):
            self.rejected_nonfinite += 1
            self._rejected += 1
            return False
        if r < self._sp_lo or r > self._sp_hi:
            self.rejected_out_of_range += 1
            self._rejected += 1
            return False
        return True

    def _on_setpoint(self, msg: Float64) -> None:
        r = msg.data
        if not self._setpoint_ok(r):
            return
        self.setpoints_received += 1
        self._r = r
        self._r_t = monotonic()

    def _on_setpoint_stamped(self, msg: StampedScalar) -> None:
        """Queue a stamped setpoint for its instant (loop thread)."""
        if self._setpoint_ok(msg.value):
            self.scheduled.add(msg.value, stamp_to_ns(msg.header.stamp), now_ns())

    def _on_stamped_rx(self, msg: StampedScalar) -> None:
        """Executor input mode: hand a stamped setpoint to the loop thread."""
        self._stamped_rx.append(msg)

    def _take_scheduled(self) -> None:
        """Apply the newest stamped setpoint due at this cycle's deadline (loop thread)."""
        if self._sps_sub is not None:
            self._sps_sub.drain(self._on_setpoint_stamped)
        else:
            rx = self._stamped_rx
            while rx:
                self._on_setpoint_stamped(rx.popleft())
        if not self.scheduled.pending:
            return
        when = self._wall_ns(self.loop.deadline)
        if self._phase_s >= 0.0:  # aligned: a late cycle on a later period's sample takes
            # that period's reference (reference_instant_ns), not its own instant's
            when = reference_instant_ns(when, when - self._phase_ns, self._disp[1],
                                        self._period_ns)
        r = self.scheduled.take(when)
        if r is not None:
            self.setpoints_received += 1
            self._r = r
            self._r_t = monotonic()

    _wall_ns = staticmethod(wall_ns)

    @property
    def stamped_refused(self) -> int:
        """Stamped setpoints refused since the start or the last ``~/reset``."""
        return self.scheduled.refused - self._scheduled_refused_base

    def _on_displacement(self, msg: StampedScalar) -> None:
        y = msg.value
        if not math.isfinite(y):
            self.bad_displacements += 1  # ignored: the feedback goes stale if it persists
            return
        st = msg.header.stamp
        ns = stamp_to_ns(st)
        if ns != self._real[1]:
            self._real_prev = self._real  # the real sample before, for the extrapolation
            self._real = (y, ns)
        self._disp = (y, ns, monotonic())

    def _follow_applied(self, msg) -> None:
        """Inactive (loop thread): the command in force is the one the actuator applies."""
        u = msg.value
        if math.isfinite(u):
            self.sup.command = u

    def _on_enable(self, request, response):
        on = bool(request.data)
        self._enabled_wanted = on
        response.success = True
        if self.sup is None or not self._active:
            response.message = (f"{self.lifecycle_state}: the loop stays open until activate, "
                                f"which will {'close' if on else 'not close'} it")
        else:
            response.message = self.sup.enable(on)
        self.get_logger().info(response.message)
        return response

    def _on_reset(self, request, response):
        if self.sup is None:
            response.success = False
            response.message = f"{self.lifecycle_state}: no controller to reset (configure first)"
            return response
        self.sup.request_reset()
        self.rejected_nonfinite = self.rejected_out_of_range = self._rejected = 0
        self._scheduled_refused_base = self.scheduled.refused
        self.setpoint_counts.reset()
        response.success = True
        response.message = "controller reset (bumpless) and rejected-setpoint counters cleared"
        return response

    # ------------------------------------------------------------- loop side
    def _take_inputs(self) -> int:
        """input_mode loop: take the latest displacement, then the latest setpoint (loop thread).

        The setpoint is taken *after* the wait for this period's displacement:
        a 1 kHz setpoint generator ticks on the same grid as the actuator, so
        its sample of this period arrives at about the same time; taken
        before the wait, it was often still in flight -- the cycle then ran on
        the previous period's reference and the next on two periods' change at
        once, an error step the loop gain turns into a command kick.

        Returns the feedback code of :meth:`_take_aligned` (for the trace), 4 if not aligned.
        """
        d = self._disp_sub
        if self._phase_s >= 0.0:
            fb = self._take_aligned(d)
            self._sp_sub.drain(self._on_setpoint)  # each one checked and counted
            return fb
        self._sp_sub.drain(self._on_setpoint)
        newest, rx = d.take_received()
        while newest is not None:  # depth 1: normally at most one
            m, m_rx = d.take_received()
            if m is None:
                break
            newest, rx = m, m_rx
        if self._wait_s > 0.0 and not self.sup.stale and (newest is None
                                                          or rx < self._prev_pub_ns):
            # nothing received since the last command went out: this period's sample is
            # still to come (a sample that arrived while the last cycle ran is the previous
            # period's -- taking it would leave the loop one period behind for good)
            if newest is not None:
                self._on_displacement(newest)  # the fallback if none comes in time
                newest = None
            if d.wait(self._wait_s):
                newest, rx = d.take_received()
            else:
                self.feedback_wait_timeouts += 1
        if newest is not None:
            self._on_displacement(newest)
        return 4

    def _take_aligned(self, d) -> int:
        """Take the newest displacement; wait for this period's if the newest is older.

        This period's sample is stamped (actuator, wall clock) at or after the
        period boundary ``deadline - phase`` of this cycle (monotonic clock),
        converted here to the wall clock with both clocks read now.

        Returns
        -------
        int
            The feedback code traced as ``fb``: 0 this period's sample already
            in, 1 waited for it, 2 wait timed out (previous sample), 3 timed
            out and extrapolated, 4 no wait (stale feedback or wait 0).
        """
        take_all(d, self._on_displacement)
        if self._wait_s <= 0.0 or self.sup.stale:
            return 4  # no wait while the feedback is stale (no actuator): nothing is coming
        boundary_ns = self._wall_ns(self.loop.deadline - self._phase_s)
        fb = wait_for_sample(d, self._on_displacement, lambda: self._disp[1], boundary_ns,
                             self._wait_s)
        if fb != TIMED_OUT:
            return fb  # this period's (or a later one's, when catching up) is in
        self.feedback_wait_timeouts += 1
        if self._extrapolate:
            # this period's sample is missing: extrapolate the last two one period on, if they
            # are consecutive periods' (stamps one period apart, the newer before the boundary)
            y1, ns1 = self._real
            if ns1 == self._disp[1]:  # the real one, not already an estimate
                y = extrapolate_missing_sample(y1, ns1, *self._real_prev, boundary_ns,
                                               self._period_ns)
                if y is not None:  # stamp and arrival stay the real sample's
                    self._disp = (y, ns1, self._disp[2])
                    self.extrapolated_cycles += 1
                    return 3
        return 2

    def _state_pack_for(self, mode: str):
        """The controller_state writer for ``mode`` (one per mode, built on first use)."""
        pack = self._state_packs.get(mode)
        if pack is None:
            bound = self._state_writer.bind(**{"header.frame_id": "", "mode": mode})
            if bound.fields != STATE_FIELDS:
                raise RuntimeError(f"ControllerState fields {bound.fields} changed: update "
                                   "STATE_FIELDS and _cycle")
            pack = self._state_packs[mode] = bound.pack
        self._state_mode = mode
        return pack

    def _cycle(self, t: float) -> float:
        if self._disp_sub is not None:
            fb = self._take_inputs()
            t_ready = monotonic()
        else:
            fb, t_ready = 4, t
        self._take_scheduled()
        y, y_ns, y_t = self._disp
        sup = self.sup
        if self._active:
            u = sup.cycle(t, self._r, self._r_t, y, y_t)
            period = sup.gap_s * 1e6  # this cycle's period (start to start), the supervisor's
        else:  # inactive: no cycle of the supervisor; the command in force is the one the
            # actuator applies, from which activate resumes (bumplessly, a fresh feedback's
            # stale episode then ends in an active cycle, as at a plain start)
            self._applied_sub.drain(self._follow_applied)
            u = sup.command
            period = (t - self._t_inactive) * 1e6
            self._t_inactive = t
        ctrl = sup.controller
        r = self._r
        ns = now_ns()
        self._prev_pub_ns = ns
        sec, nsec = divmod(ns, 1_000_000_000)
        self.cmd_pub.publish(self._cmd_pack(sec, nsec, u))  # lifecycle: silent unless active
        if sup.stale or not self._active:
            latency = math.nan
        else:
            latency = (ns - y_ns) * 1e-3
            self.latency_us.add(latency)

        stats = self.loop.stats
        mode = ctrl.mode
        pack = self._state_pack
        if mode != self._state_mode:
            pack = self._state_pack = self._state_pack_for(mode)
        # STATE_FIELDS order; compute time: the previous cycle's (this one runs)
        self.state_pub.publish(pack(
            sec, nsec, r, y, r - y, u, ctrl.angle_deg, ctrl.magnitude, ctrl.saturated,
            sup.closed, stats.cycles, period, stats.compute_us.last, period - self._nominal_us,
            stats.overruns, latency, self._rejected + self.stamped_refused))
        if self._trace is not None:
            dl = self.loop.deadline
            self._trace.add((int(dl * 1e9), int(t * 1e9), self._wall_ns(dl), stats.cycles, y_ns,
                             fb, self.scheduled.last_stamp_ns, self.scheduled.passed_over,
                             ns), (r, y, u))
        return t_ready

    # ------------------------------------------------------------ diagnostics
    def _take_stale_episodes(self) -> None:
        """Log the stale-feedback episodes that ended (executor thread, not the loop)."""
        ended = self.sup.stale_ended
        while ended:
            ep = ended.popleft()
            # repr: the resume point to the last digit, for an offline replay of the reset
            resume = (f"resumed from command {ep.command!r} at feedback {ep.feedback!r}, "
                      f"reference {ep.reference!r}: first command {ep.resumed_command!r}")
            if ep.initial:
                self.get_logger().info(f"first displacement after {ep.length_s:.3f} s at the "
                                       f"safe command {self.sup.safe_command:g}; {resume}")
            elif ep.went_safe:
                self.get_logger().warning(
                    f"displacement was stale for {ep.length_s:.3f} s: command held "
                    f"{self.sup.stale_hold_s:g} s, then the safe command "
                    f"{self.sup.safe_command:g}; feedback back, loop {resume}")
            else:
                self.get_logger().warning(
                    f"displacement was stale for {ep.length_s:.3f} s (actuator or sensor "
                    f"stalled?): command held, no safe command; feedback back, loop {resume}")

    def publish_diagnostics(self):
        if self.sup is None:  # unconfigured: the lifecycle and design reports only
            return super().publish_diagnostics()
        self._take_stale_episodes()
        stats = self.loop.stats if self.loop is not None else None
        if stats is not None:
            lat = self.latency_us
            err_p50, err_p99, err_max = stats.period_errors_us((50, 99, 100))
            self.timing.update(
                stats.cycles, stats.t_last, stats.overruns, stalls=self.take_loop_stalls(),
                **{"Period max in window (us)": self.window_period_max_us(),
                   "Period p99 (us)": stats.period_us.percentile(99),
                   "Period error p50 (us)": err_p50,
                   "Period error p99 (us)": err_p99,
                   "Period error max (us)": err_max,
                   "Input mode": self.input_mode,
                   "Feedback wait mean (us)": stats.input_wait_us.mean,
                   "Feedback wait timeouts": self.feedback_wait_timeouts,
                   "Cycles on an extrapolated displacement": self.extrapolated_cycles,
                   "Late cycles caught up": stats.caught_up,
                   "Compute mean (us)": stats.compute_us.mean,
                   "Compute p99 (us)": stats.compute_us.percentile(99),
                   "Latency displacement->command p50 (us)": lat.percentile(50),
                   "Latency displacement->command p99 (us)": lat.percentile(99),
                   "Executor": self.executor_name})
        self.setpoint_counts.update(**{"non-finite": self.rejected_nonfinite,
                                       "out of range": self.rejected_out_of_range,
                                       "stamped refused": self.stamped_refused})
        self.saturation.update(**{"saturated cycles": self.sup.saturated_cycles})
        return super().publish_diagnostics()

    def _feedback_status(self, stat: Status, now_s: float) -> None:
        age = now_s - self._disp[2]
        new = self.sup.stale_events - self._reported_stale_events
        self._reported_stale_events = self.sup.stale_events
        stat.add("Timeout (s)", self.sup.displacement_timeout_s)
        stat.add("Age (s)", age)
        stat.add("Stale events", self.sup.stale_events)
        stat.add("Stale cycles", self.sup.stale_cycles)
        stat.add("Hold before safe (s)", self.sup.stale_hold_s)
        stat.add("Stale episodes that went safe", self.sup.stale_safe_events)
        stat.add("Loop stalls longer than the timeout", self.sup.self_stalls)
        stat.add("Non-finite displacements", self.bad_displacements)
        stat.add("Safe command", self.sup.safe_command)
        if math.isinf(age):
            stat.summary(ERROR, "no displacement received: commanding safe value "
                                f"{self.sup.safe_command:g}")
        elif age > self.sup.displacement_timeout_s + self.sup.stale_hold_s:
            stat.summary(ERROR, f"displacement stale for {age:.3f} s: commanding safe value "
                                f"{self.sup.safe_command:g}")
        elif age > self.sup.displacement_timeout_s:
            stat.summary(ERROR, f"displacement stale for {age:.3f} s: holding the command "
                                f"(safe value after {self.sup.stale_hold_s:g} s more)")
        elif new > 0:
            stat.summary(WARN, f"displacement was stale {new} time(s) since the last report")
        else:
            stat.summary(OK, "displacement fresh")

    def _reference_status(self, stat: Status, now_s: float) -> None:
        timeout = self.sup.reference_timeout_s
        age = now_s - max(self._r_t, self.sup.t_start)  # counted from the start until the first
        stat.add("Timeout (s)", timeout)
        stat.add("Action", self.sup.reference_action)
        stat.add("Age (s)", age)
        stat.add("Reference timeouts", self.sup.reference_timeouts)
        stat.add("Reference stale cycles", self.sup.reference_stale_cycles)
        stat.add("Setpoints received", self.setpoints_received)
        if timeout <= 0.0:
            stat.summary(OK, "no reference timeout")
        elif age > timeout or self.sup.reference_stale:
            if self.sup.reference_action == "safe":
                stat.summary(ERROR, f"no setpoint for {age:.3f} s (> {timeout:g} s): "
                                    f"commanding safe value {self.sup.safe_command:g}")
            else:
                stat.summary(WARN, f"no setpoint for {age:.3f} s (> {timeout:g} s): "
                                   "holding the command")
        else:
            stat.summary(OK, "setpoint fresh")

    def _mode_status(self, stat: Status, now_s: float) -> None:
        c = self.config
        stat.add("Mode", c.mode)
        stat.add("Enabled", self.sup.enabled)
        stat.add("Phaser angle (deg)", self.sup.controller.angle_deg)
        stat.add("Magnitude", self.sup.controller.magnitude)
        stat.add("Loop gain", c.loop_gain)
        stat.add("Setpoint", self._r)
        stat.add("Command", self.sup.command)
        building = self._building
        stat.add("Design in progress", "no" if building is None else
                 f"parameters {building[1]} for {monotonic() - building[2]:.1f} s")
        error, self._build_error = self._build_error, ""
        if self.failed:
            stat.summary(ERROR, self.failed)
        elif error:
            stat.summary(ERROR, error)
        else:
            stat.summary(OK, f"{c.mode}, loop {'closed' if self.sup.enabled else 'open (held)'}")

    def log_extra_summary(self) -> None:
        lat = self.latency_us
        self.get_logger().info(
            f"displacement->command latency p50 {lat.percentile(50):.0f} us, "
            f"p99 {lat.percentile(99):.0f} us; stale-feedback events {self.sup.stale_events} "
            f"({self.sup.stale_cycles} cycles); loop stalls > timeout {self.sup.self_stalls}; "
            "rejected setpoints: "
            f"{self.rejected_nonfinite} non-finite, {self.rejected_out_of_range} out of range, "
            f"{self.stamped_refused} stamped refused ({self.scheduled.taken} stamped taken, "
            f"{self.scheduled.passed_over} passed over); saturated cycles "
            f"{self.sup.saturated_cycles}; reference timeouts "
            f"{self.sup.reference_timeouts} ({self.sup.reference_stale_cycles} cycles); "
            f"feedback wait timeouts {self.feedback_wait_timeouts} (extrapolated "
            f"{self.extrapolated_cycles})")

    def destroy_node(self):
        self.shutdown()  # releases: the loop thread must not take from a destroyed reader
        self._worker.close()
        return super().destroy_node()


def main(args=None) -> int:
    """Run the controller node (``ros2 run phaser_ros controller``)."""
    return run_node("controller", ControllerNode, args, prepare=prepare_executor_thread)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
