"""Common node scaffolding: the managed-node (lifecycle) states, diagnostics, the loop.

Every phaser_ros node is an ``rclpy.lifecycle.LifecycleNode`` (docs/lifecycle.md):
it comes up *unconfigured* with its parameters declared and its
``/diagnostics`` running; ``configure`` checks the parameters, loads what
they name and builds what the node runs (a refusal -- ``ValueError`` -- is
FAILURE, logged with the reason and kept in ``/diagnostics``; the node stays
unconfigured and can be configured again); ``activate`` makes the node drive
its output; ``deactivate`` stops that without losing the configuration;
``cleanup`` and ``shutdown`` release it (the actuator ending at its safe
command); an exception in a transition is ERROR, handled by ``on_error``
(release, safe command, back to unconfigured). The node classes implement
:meth:`PhaserNode.configure_node`, :meth:`PhaserNode.activate_node`,
:meth:`PhaserNode.deactivate_node` and :meth:`PhaserNode.release_node`; the
base class maps the lifecycle callbacks onto them. The ``autostart``
parameter (default true) walks a new node to *active* from its constructor,
so ``ros2 run`` behaves as a plain node.
"""

from __future__ import annotations

import math
import os
import time
from typing import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from .diagnostics import ERROR, OK, WARN, FunctionCheck, Status, Updater, to_diagnostic_array
from .loop import FixedRateLoop
from .params import ParamSpec
from .qos import DIAGNOSTICS_QOS
from .runtime import RuntimeCheck, now_ns
from .trace import from_env as trace_from_env

__all__ = ["PhaserNode", "monotonic", "AUTOSTART", "ConfigureRefused"]

#: local clock of the nodes (s): the loop threads' clock, CLOCK_MONOTONIC.
monotonic = time.perf_counter

#: the lifecycle parameter every node declares (docs/lifecycle.md)
AUTOSTART = ParamSpec(
    "autostart", True,
    "walk the node to the active state at start (configure, then activate), as a plain "
    "node; false: stay unconfigured until a lifecycle manager (ros2 lifecycle set, a "
    "launch file's ChangeState) configures it", read_only=True)

_SUCCESS = TransitionCallbackReturn.SUCCESS
_FAILURE = TransitionCallbackReturn.FAILURE
_ERROR = TransitionCallbackReturn.ERROR


class ConfigureRefused(ValueError):
    """A configuration the node refuses (``configure`` returns FAILURE with this reason)."""


def wall_ns(t_mono: float) -> int:
    """The wall-clock time (ns, the stamps' clock) of ``t_mono`` (s, the loops' clock)."""
    return now_ns() - int((monotonic() - t_mono) * 1e9)


#: environment variable: EEVDF slice of the loop threads in us (0 = the kernel's default)
SLICE_ENV = "PHASER_ROS_LOOP_SLICE_US"


def loop_slice_s() -> float:
    """The loop threads' EEVDF slice (s) from ``PHASER_ROS_LOOP_SLICE_US`` (default 100 us).

    Raises
    ------
    ValueError
        A value that is not a number, or not 0 and outside [100, 100000] us.
    """
    text = os.environ.get(SLICE_ENV, "").strip()
    if not text:
        return 1e-4
    try:
        us = float(text)
    except ValueError:
        raise ValueError(f"{SLICE_ENV}={text!r} is not a number (us)") from None
    if not (us == 0.0 or 100.0 <= us <= 100000.0):
        raise ValueError(f"{SLICE_ENV}={text!r} must be 0 or in [100, 100000] us")
    return us / 1e6


def check_phase(phase_us: float, rate_hz: float) -> None:
    """Refuse a loop phase at or beyond the period (``phase_us < 0``: not aligned).

    Raises
    ------
    ValueError
        ``phase_us`` >= the period 1e6 / ``rate_hz`` (us).
    """
    period_us = 1e6 / rate_hz
    if phase_us >= period_us:
        raise ValueError(f"phase_us {phase_us!r} must be below the period "
                         f"{period_us:g} us (or -1: not aligned)")


class PhaserNode(LifecycleNode):
    """A managed node with a diagnostics updater and, optionally, a fixed-rate loop.

    Subclasses declare their parameters and call :meth:`start_diagnostics` in
    their constructor, then :meth:`autostart`, then create the services a
    client waits for (so that with autostart a node whose ``~/reset`` is in
    the graph has finished configuring); they
    implement :meth:`configure_node` (raise ``ValueError`` to refuse),
    :meth:`activate_node`, :meth:`deactivate_node` and :meth:`release_node`
    (idempotent: also called after a refused or failed configure). A loop
    node starts its loop in ``configure_node`` (:meth:`start_loop`) and
    stops it in ``release_node`` (:meth:`stop_loop`, which logs its cycle
    statistics). :meth:`shutdown` is the process's exit path (``main()``
    calls it before ``destroy_node``): the lifecycle ``shutdown`` transition
    from whatever primary state the node is in.
    """

    def __init__(self, node_name: str, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        self.updater = Updater(self.get_name(), hardware_id=f"phaser_ros/{self.get_name()}")
        self.loop: FixedRateLoop | None = None
        self.failed: str | None = None
        self._diag_pub = None
        self._diag_timer = None
        self._rt_timer = None
        self._shut = False
        self._trace = None  # per-cycle trace (start_trace), saved when the loop stops
        self._trace_dir = None
        self._window_cycles = 0  # loop cycle count at the last window_period_max_us call
        #: the reason of the last refused or failed transition ("" once one succeeds)
        self.refusal = ""
        self.refusals = 0
        self.transitions = 0  # successful transitions
        self.updater.add(FunctionCheck("lifecycle", self._lifecycle_status))
        # "<node>: runtime": Fast DDS shared memory in use (a ~333 ms stall possible), scheduling
        self.updater.add(RuntimeCheck(lambda: self.loop.rt_status if self.loop else None))

    # ---------------------------------------------------------------- lifecycle
    @property
    def lifecycle_state(self) -> str:
        """The current state's label (``unconfigured``, ``inactive``, ``active``, ...)."""
        return self._state_machine.current_state[1]

    def configure_node(self) -> None:
        """Check the parameters and build what the node runs; ``ValueError`` refuses."""

    def activate_node(self) -> None:
        """Start driving the node's output."""

    def deactivate_node(self) -> None:
        """Stop driving the node's output (keep the configuration)."""

    def release_node(self) -> None:
        """Release what :meth:`configure_node` built (idempotent; also after a refusal)."""

    def autostart(self) -> None:
        """End of a node's constructor: with ``autostart``, configure and activate now.

        A refused configure leaves the node unconfigured (the reason logged at
        ERROR and in ``/diagnostics``): it can be configured again once its
        parameters are fixed, as with ``autostart`` false.
        """
        if not self.get_parameter("autostart").value:
            self.get_logger().info("autostart false: unconfigured, waiting for the lifecycle "
                                   "transition 'configure'")
            return
        if self.trigger_configure() != _SUCCESS:
            self.get_logger().error(
                "autostart: configure refused, the node stays unconfigured (fix the parameter, "
                "then: ros2 lifecycle set " + self.get_fully_qualified_name() + " configure)")
            return
        if self.trigger_activate() != _SUCCESS:
            self.get_logger().error("autostart: activate refused, the node stays inactive")

    def _refuse(self, transition: str, exc: BaseException, unexpected: bool = False) -> None:
        self.refusals += 1
        self.refusal = (f"{transition} failed: {exc!r}" if unexpected
                        else f"{transition} refused: {exc}")
        self.get_logger().error(self.refusal)

    def _release_quietly(self) -> None:
        try:
            self.release_node()
        except Exception as exc:  # noqa: BLE001 - the refusal is the message that counts
            self.get_logger().error(f"release after a failed transition: {exc!r}")

    def _done(self, what: str) -> TransitionCallbackReturn:
        self.transitions += 1
        self.refusal = ""
        self.get_logger().info(what)
        return _SUCCESS

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.configure_node()
        except ValueError as exc:
            self._refuse("configure", exc)
            self._release_quietly()
            return _FAILURE
        except Exception as exc:  # noqa: BLE001 - ERROR: on_error releases
            self._refuse("configure", exc, unexpected=True)
            return _ERROR
        return self._done("configured (inactive)")

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_activate(state)  # the lifecycle publishers
        if ret != _SUCCESS:
            return ret
        try:
            self.activate_node()
        except ValueError as exc:
            self._refuse("activate", exc)
            super().on_deactivate(state)
            return _FAILURE
        except Exception as exc:  # noqa: BLE001
            self._refuse("activate", exc, unexpected=True)
            return _ERROR
        return self._done("activated")

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.deactivate_node()
        except Exception as exc:  # noqa: BLE001
            self._refuse("deactivate", exc, unexpected=True)
            return _ERROR
        super().on_deactivate(state)
        return self._done("deactivated (inactive)")

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.release_node()
        except Exception as exc:  # noqa: BLE001
            self._refuse("cleanup", exc, unexpected=True)
            return _ERROR
        return self._done("cleaned up (unconfigured)")

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            if state.label == "active":
                self.deactivate_node()
                super().on_deactivate(state)
            self.release_node()
        except Exception as exc:  # noqa: BLE001
            self._refuse("shutdown", exc, unexpected=True)
            return _ERROR
        return self._done(f"shut down from {state.label} (finalized)")

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.get_logger().error(f"error processing after {self.refusal or 'an error'}: "
                                "releasing the configuration")
        try:
            super().on_deactivate(state)
            self.release_node()
        except Exception as exc:  # noqa: BLE001 - cannot recover: finalized
            self.get_logger().fatal(f"release failed during error processing: {exc!r}")
            return _FAILURE
        return _SUCCESS  # -> unconfigured

    def lifecycle_summary(self) -> str:
        """One line: what the current state means for this node's output (diagnostics)."""
        return {"active": "driving its output", "inactive": "configured, not driving its output",
                "unconfigured": "not configured"}.get(self.lifecycle_state, "")

    def _lifecycle_status(self, stat: Status, now_s: float) -> None:
        state = self.lifecycle_state
        stat.add("State", state)
        stat.add("Autostart", self.get_parameter("autostart").value)
        stat.add("Successful transitions", self.transitions)
        stat.add("Refused or failed transitions", self.refusals)
        stat.add("Last refusal", self.refusal or "none")
        text = f"{state}: {self.lifecycle_summary()}"
        if self.refusal:
            stat.summary(ERROR, f"{state}: {self.refusal}")
        elif state == "active":
            stat.summary(OK, text)
        else:
            stat.summary(WARN, text)

    # -------------------------------------------------------------- diagnostics
    def start_diagnostics(self, period_s: float) -> None:
        """Publish ``/diagnostics`` every ``period_s`` seconds (reliable), in every state."""
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        self._diag_timer = self.create_timer(period_s, self.publish_diagnostics)

    def publish_diagnostics(self) -> list[Status]:
        """Run the checks now and publish them; return the statuses."""
        self._check_loop_alive()
        statuses = self.updater.run(monotonic())
        if self._diag_pub is not None:
            # /diagnostics is read against the ROS clock (aggregators, rqt): the node's
            arr = to_diagnostic_array(statuses, stamp=self.get_clock().now().to_msg())
            self._diag_pub.publish(arr)
        return statuses

    def drop_node_checks(self) -> None:
        """Remove the checks added after ``lifecycle`` (at release: nothing left to check)."""
        del self.updater.checks[1:]

    # --------------------------------------------------------------------- loop
    def wait_for_tick(self, done: Callable[[], bool]) -> bool:
        """Wait until ``done()`` (a loop tick did what was asked, e.g. applied the safe
        command), at most max(0.5 s, 20 periods) and not once the loop has ended; its value."""
        loop = self.loop
        if loop is None:
            return done()
        end = monotonic() + max(0.5, 20.0 / loop.rate_hz)
        while loop.error is None and not done() and monotonic() < end:
            time.sleep(0.2 / loop.rate_hz)
        return done()

    def start_loop(self, rate_hz: float, cycle: Callable[[float], float | None], *,
                   spin_s: float = 0.0, rt_priority: int = 0, cpu: int = -1,
                   phase_us: float = -1.0,
                   stall_threshold_s: float | None = None,
                   max_catch_up: int = 2) -> FixedRateLoop:
        """Create and start the fixed-rate loop (``phase_us < 0``: not aligned; a wake-up up
        to ``max_catch_up`` periods late runs the missed cycles, a later one skips them).

        A period longer than ``stall_threshold_s`` (default: 50 ms or 10
        periods, whichever is longer) is a stall: logged at WARN with its
        length by :meth:`take_loop_stalls`, ERROR in the next loop-timing report.

        The loop thread's scheduling (SCHED_FIFO or not, affinity, timer
        slack) is logged once it is known, also when nothing was requested.
        """
        check_phase(phase_us, rate_hz)
        self.loop = FixedRateLoop(rate_hz, cycle, name=f"{self.get_name()}-loop",
                                  spin_s=spin_s, rt_priority=rt_priority, cpu=cpu,
                                  phase_s=None if phase_us < 0 else phase_us * 1e-6,
                                  slice_s=loop_slice_s(), max_catch_up=max_catch_up)
        self._window_cycles = 0
        self.set_stall_threshold(stall_threshold_s if stall_threshold_s is not None
                                 else max(0.05, 10.0 / rate_hz))
        self.loop.start()
        if self.get_parameter("use_sim_time").value:
            self.get_logger().warning(
                "use_sim_time is true, but this node's loop is paced by the host's monotonic "
                "clock and stamps its samples with the host system clock, not /clock (a "
                "real-time loop cannot follow a simulated clock); only /diagnostics uses the "
                "ROS clock")
        # rt_status is written by the loop thread right after it starts (one timer per node,
        # reset per loop: entities are not destroyed while the executor may hold them)
        if self._rt_timer is None:
            self._rt_timer = self.create_timer(0.2, self._report_rt_once)
        else:
            self._rt_timer.reset()
        return self.loop

    def stop_loop(self) -> bool:
        """Stop the loop (if any), log its cycle statistics, write the trace (if any).

        Returns
        -------
        bool
            True once the loop thread has ended (or there was none): what it
            read from (a direct subscription) may then be destroyed.
        """
        loop = self.loop
        if self._rt_timer is not None:
            self._rt_timer.cancel()
        if loop is None:
            return True
        loop.stop(timeout_s=10.0)
        ended = not loop._thread.is_alive()
        if not ended:
            self.get_logger().error("the loop thread did not end within 10 s; its readers are "
                                    "kept")
        if loop.error is not None and not self.failed:
            self.failed = f"fixed-rate loop stopped: {loop.error!r}"
            self.get_logger().fatal(self.failed)
        try:
            for line in loop.stats.summary().lines():
                self.get_logger().info(line)
            self.log_extra_summary()
        except Exception as exc:  # noqa: BLE001 - logging must not mask the release
            self.get_logger().warning(f"cannot summarize the loop: {exc!r}")
        self.loop = None
        if self._trace is not None:
            trace, self._trace = self._trace, None
            path = trace.save(self._trace_dir / f"{self.get_name()}_trace.npz")
            self.get_logger().info(f"trace: {trace.count} cycles to {path}")
        return ended

    def set_stall_threshold(self, seconds: float) -> None:
        """A loop period longer than ``seconds`` is a stall (logged, ERROR in diagnostics)."""
        if not seconds > 0:
            raise ValueError(f"stall threshold must be > 0 s, got {seconds!r}")
        if self.loop is not None:
            self.loop.stats.stall_threshold_s = float(seconds)
        timing = getattr(self, "timing", None)
        if timing is not None:
            timing.stall_threshold_s = float(seconds)

    def take_loop_stalls(self) -> list[float]:
        """Log each loop stall that ended since the last call at WARN; return their lengths (s).

        Called from the diagnostics timer (executor thread): the loop thread
        only queues ``(start, length)``; logging stays off the loop.
        """
        if self.loop is None:
            return []
        stats = self.loop.stats
        out = []
        for _t0, dt in stats.pop_stalls():
            skipped = max(int(round(dt * self.loop.rate_hz)) - 1, 0)
            self.get_logger().warning(
                f"loop stalled: one cycle period lasted {dt * 1e3:.1f} ms (stall threshold "
                f"{stats.stall_threshold_s * 1e3:g} ms, about {skipped} cycles skipped)")
            out.append(dt)
        return out

    def window_period_max_us(self) -> float:
        """Longest loop period (us) since the previous call (NaN if no cycle ran)."""
        if self.loop is None:
            return math.nan
        stats = self.loop.stats
        cycles = stats.cycles
        n, self._window_cycles = cycles - self._window_cycles, cycles
        return stats.period_us.recent_max(n)

    def _report_rt_once(self) -> None:
        if self.loop is not None and self.loop.rt_status != "not started":
            status = self.loop.rt_status  # a refused SCHED_FIFO: WARN, the loop runs on
            (self.get_logger().warning if "refused" in status else self.get_logger().info)(
                f"loop thread scheduling: {status}")
            self._rt_timer.cancel()  # reset by the next start_loop

    def _check_loop_alive(self) -> None:
        loop = self.loop
        if loop is None or self.failed or self._shut:
            return
        if loop.error is not None:
            self.failed = f"fixed-rate loop stopped: {loop.error!r}"
            self.get_logger().fatal(self.failed)
            rclpy.try_shutdown(context=self.context)  # main() then exits with status 1

    def start_trace(self, int_fields, float_fields) -> None:
        """Keep a per-cycle trace if ``PHASER_ROS_TRACE_DIR`` is set (:mod:`phaser_ros.ros.trace`);
        :meth:`stop_loop` writes it to ``<dir>/<node>_trace.npz``. The loop adds its rows to
        ``self._trace`` when that is not None."""
        self._trace, self._trace_dir = trace_from_env(int_fields, float_fields)

    def shutdown(self) -> None:
        """The process's exit path: the lifecycle ``shutdown`` transition (idempotent).

        From ``active`` it deactivates first; the release stops the loop and
        logs its statistics (the actuator then applies its safe command). If
        the transition cannot run (the context is already shut down), the
        node is released directly.
        """
        if self._shut:
            return
        self._shut = True
        state = self.lifecycle_state
        if state not in ("unconfigured", "inactive", "active"):
            return
        try:
            self.trigger_shutdown()
        except Exception as exc:  # noqa: BLE001 - e.g. the context is gone: release anyway
            self.get_logger().warning(f"lifecycle shutdown transition failed ({exc!r}); "
                                      "releasing directly")
            try:
                if state == "active":
                    self.deactivate_node()
                self.release_node()
            except Exception as exc2:  # noqa: BLE001 - shutdown must complete
                self.get_logger().error(f"release at shutdown failed: {exc2!r}")

    def log_extra_summary(self) -> None:
        """Hook: subclasses log more statistics here when the loop stops."""
