"""Common node scaffolding: diagnostics publishing, the fixed-rate loop, shutdown summary."""

from __future__ import annotations

import math
import os
import time
from typing import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node

from .diagnostics import ERROR, Status, Updater, to_diagnostic_array
from .loop import FixedRateLoop
from .qos import DIAGNOSTICS_QOS
from .runtime import now_ns
from .trace import from_env as trace_from_env

__all__ = ["PhaserNode", "monotonic"]

#: local clock of the nodes (s): the loop threads' clock, CLOCK_MONOTONIC.
monotonic = time.perf_counter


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


class PhaserNode(Node):
    """A node with a diagnostics updater and, optionally, a fixed-rate loop.

    Subclasses add checks to :attr:`updater`, call :meth:`start_diagnostics`
    and, if they run a loop, :meth:`start_loop`. :meth:`shutdown` stops the
    loop and logs its cycle statistics; ``main()`` calls it before
    ``destroy_node``.
    """

    def __init__(self, node_name: str, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        self.updater = Updater(self.get_name(), hardware_id=f"phaser_ros/{self.get_name()}")
        self.loop: FixedRateLoop | None = None
        self.failed: str | None = None
        self._diag_pub = None
        self._diag_timer = None
        self._shut = False
        self._trace = None  # per-cycle trace (start_trace), saved at shutdown
        self._trace_dir = None
        self._window_cycles = 0  # loop cycle count at the last window_period_max_us call

    # -------------------------------------------------------------- diagnostics
    def start_diagnostics(self, period_s: float) -> None:
        """Publish ``/diagnostics`` every ``period_s`` seconds (reliable)."""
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

    # --------------------------------------------------------------------- loop
    def start_loop(self, rate_hz: float, cycle: Callable[[float], float | None], *,
                   spin_s: float = 0.0, rt_priority: int = 0, cpu: int = -1,
                   phase_us: float = -1.0,
                   stall_threshold_s: float | None = None) -> FixedRateLoop:
        """Create and start the fixed-rate loop (``phase_us < 0``: not aligned).

        A period longer than ``stall_threshold_s`` (default: 50 ms or 10
        periods, whichever is longer) is a stall: logged at WARN with its
        length by :meth:`take_loop_stalls`, ERROR in the next loop-timing report.

        The loop thread's scheduling (SCHED_FIFO or not, affinity, timer
        slack) is logged once it is known, also when nothing was requested.
        """
        period_us = 1e6 / rate_hz
        if phase_us >= period_us:
            raise ValueError(f"phase_us {phase_us!r} must be below the period "
                             f"{period_us:g} us (or -1: not aligned)")
        self.loop = FixedRateLoop(rate_hz, cycle, name=f"{self.get_name()}-loop",
                                  spin_s=spin_s, rt_priority=rt_priority, cpu=cpu,
                                  phase_s=None if phase_us < 0 else phase_us * 1e-6,
                                  slice_s=loop_slice_s())
        self.set_stall_threshold(stall_threshold_s if stall_threshold_s is not None
                                 else max(0.05, 10.0 / rate_hz))
        self.loop.start()
        if self.get_parameter("use_sim_time").value:
            self.get_logger().warning(
                "use_sim_time is true, but this node's loop is paced by the host's monotonic "
                "clock and stamps its samples with the host system clock, not /clock (a "
                "real-time loop cannot follow a simulated clock); only /diagnostics uses the "
                "ROS clock")
        # rt_status is written by the loop thread right after it starts
        self._rt_timer = self.create_timer(0.2, self._report_rt_once)
        return self.loop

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
            self.get_logger().info(f"loop thread scheduling: {self.loop.rt_status}")
            self._rt_timer.cancel()

    def _check_loop_alive(self) -> None:
        loop = self.loop
        if loop is None or self.failed or self._shut:
            return
        if loop.error is not None:
            self.failed = f"fixed-rate loop stopped: {loop.error!r}"
            self.get_logger().fatal(self.failed)
            rclpy.try_shutdown(context=self.context)  # main() then exits with status 1

    def loop_status(self, stat: Status, now_s: float) -> None:
        """Fill a status with the loop's failure, if any (used by timing checks)."""
        if self.failed:
            stat.summary(ERROR, self.failed)

    def start_trace(self, int_fields, float_fields) -> None:
        """Keep a per-cycle trace if ``PHASER_ROS_TRACE_DIR`` is set (:mod:`phaser_ros.ros.trace`);
        :meth:`shutdown` writes it to ``<dir>/<node>_trace.npz``. The loop adds its rows to
        ``self._trace`` when that is not None."""
        self._trace, self._trace_dir = trace_from_env(int_fields, float_fields)

    def shutdown(self) -> None:
        """Stop the loop, log its cycle statistics, write the trace if any (idempotent)."""
        if self._shut:
            return
        self._shut = True
        if self.loop is not None:
            self.loop.stop()
            try:
                for line in self.loop.stats.summary().lines():
                    self.get_logger().info(line)
                self.log_extra_summary()
            except Exception as exc:  # noqa: BLE001 - logging must not mask shutdown
                self.get_logger().warning(f"cannot summarize the loop: {exc!r}")
        if self._trace is not None:
            path = self._trace.save(self._trace_dir / f"{self.get_name()}_trace.npz")
            self.get_logger().info(f"trace: {self._trace.count} cycles to {path}")

    def log_extra_summary(self) -> None:
        """Hook: subclasses log more shutdown statistics here."""
