"""Fixed-rate loop thread sleeping to absolute deadlines, with cycle statistics.

The controller and the actuator run their cycle here, not in an rclpy timer:
a timer at 1 kHz in Python reaches ~890 Hz with millisecond jitter, while a
thread that sleeps to absolute deadlines holds the rate (DESIGN.md, sec. 5).

Mechanism
---------
* Deadlines are absolute: deadline ``k`` is ``base + k * period``, so sleep
  overshoot never accumulates into drift (no relative ``sleep(period)``).
  With ``phase_s`` the grid is aligned to the host's ``CLOCK_MONOTONIC``,
  giving loops in different processes a fixed phase relation.
* The thread sleeps until ``deadline - spin_s`` with ``clock_nanosleep``
  on ``CLOCK_MONOTONIC`` to that *absolute* time (``TIMER_ABSTIME``, the GIL
  released), so a preemption between reading the clock and going to sleep
  does not add to the sleep; if ``spin_s > 0`` it busy-waits the rest.
* Late wakes: a cycle that starts late by less than one period runs (late),
  its lateness recorded. Woken ``n`` whole periods late with ``n <=
  max_catch_up`` (default 2), the missed cycles still run, back to back, each
  for its own deadline (counted in :attr:`CycleStats.caught_up`): a single
  late wake-up costs no cycle -- the controller's filters and integrator keep
  one step per period of real time. Later than that (a stall), the missed
  cycles are *skipped* (counted in :attr:`CycleStats.overruns`) and the loop
  resynchronizes to the grid: never a long burst of catch-up cycles.
* The cycle function gets the cycle's start time; statistics go into
  preallocated ``array('d')`` rings (no allocation on the hot path). A cycle
  that first waits for its input (the controller waiting for the sample the
  actuator published this period) returns the time its input was ready: the
  wait goes to :attr:`CycleStats.input_wait_us`, the rest to the compute time.
* The loop thread asks for a 1 ns timer slack (``PR_SET_TIMERSLACK``; the
  default 50 us slack of normal threads is wake-up jitter), optionally
  ``SCHED_FIFO`` and a CPU affinity; what it got is in :attr:`rt_status`.
  Under normal scheduling it asks the kernel's EEVDF scheduler (Linux 6.12+)
  for a short time slice (``slice_s``, default 100 us, through
  ``sched_setattr``; no privilege needed): a thread with a short slice gets
  an early virtual deadline when it wakes, so it preempts a CPU-bound task at
  once instead of waiting for that task's slice (~1-3 ms) to end -- the
  wake-up latency that made a normally scheduled 1 kHz loop skip cycles on a
  busy machine. The thread still runs at normal priority and weight.
* The cycle can read :attr:`FixedRateLoop.deadline`, the deadline it runs
  for (a caught-up cycle's is in the past).
* ``sys.setswitchinterval`` is lowered (default 0.2 ms, process-wide) so the
  loop thread, waking from its sleep, gets the GIL from an executor thread
  quickly instead of after CPython's default 5 ms switch interval.
"""

from __future__ import annotations

import ctypes
import errno
import gc
import math
import os
import sys
import threading
import time
from array import array
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["FixedRateLoop", "CycleStats", "RingStats", "CycleSummary"]

clock = time.perf_counter  # CLOCK_MONOTONIC on Linux


class RingStats:
    """Preallocated ring buffer of float samples with cheap summaries.

    Parameters
    ----------
    size : int
        Number of most recent samples kept for percentiles.
    """

    __slots__ = ("_buf", "_size", "count", "total", "maximum", "last")

    def __init__(self, size: int = 10000) -> None:
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size!r}")
        self._buf = array("d", bytes(8 * size))
        self._size = size
        self.count = 0
        self.total = 0.0
        self.maximum = -math.inf
        self.last = math.nan

    def add(self, x: float) -> None:
        """Record one sample (hot path: no allocation besides the float)."""
        self._buf[self.count % self._size] = x
        self.count += 1
        self.total += x
        self.last = x
        if x > self.maximum:
            self.maximum = x

    def reset(self) -> None:
        self.count = 0
        self.total = 0.0
        self.maximum = -math.inf
        self.last = math.nan

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan

    def recent(self) -> list[float]:
        """Copy of the samples still in the ring (not for the hot path)."""
        n = min(self.count, self._size)
        return list(self._buf[:n])

    def view(self) -> np.ndarray:
        """The samples still in the ring as a numpy array (a copy, ring order; not for the
        hot path: the loop may write meanwhile, so one sample may be a newer one)."""
        n = min(self.count, self._size)
        return np.array(np.frombuffer(self._buf, dtype=np.float64, count=n))

    def percentiles(self, qs) -> list[float]:
        """Percentiles ``qs`` (0..100) of the samples in the ring (linear interpolation,
        NaN samples ignored); NaN each if there are none."""
        a = self.view()
        a = a[np.isfinite(a)]
        if a.size == 0:
            return [math.nan for _ in qs]
        return [float(v) for v in np.percentile(a, list(qs))]

    def percentile(self, q: float) -> float:
        """``q``-th percentile (0..100) of the samples in the ring, NaN if empty."""
        return self.percentiles((q,))[0]

    def recent_max(self, n: int) -> float:
        """Largest of the last ``n`` samples (at most the ring's size); NaN if none."""
        n = min(int(n), self.count, self._size)
        if n <= 0:
            return math.nan
        end = self.count % self._size
        if n <= end:
            return max(self._buf[end - n:end])
        return max(max(self._buf[:end], default=-math.inf), max(self._buf[self._size - (n - end):]))


@dataclass(frozen=True)
class CycleSummary:
    """Statistics of a fixed-rate loop (microseconds where named ``_us``)."""

    nominal_hz: float
    cycles: int
    elapsed_s: float
    achieved_hz: float
    overruns: int
    period_mean_us: float
    period_p50_us: float
    period_p99_us: float
    period_max_us: float
    lateness_p99_us: float
    compute_mean_us: float
    compute_p99_us: float
    compute_max_us: float
    period_error_p50_us: float = math.nan
    period_error_p99_us: float = math.nan
    period_error_max_us: float = math.nan
    input_wait_mean_us: float = math.nan
    input_wait_p99_us: float = math.nan
    caught_up: int = 0

    def lines(self) -> list[str]:
        """Human-readable summary lines (for the shutdown log)."""
        return [
            f"cycles {self.cycles} in {self.elapsed_s:.2f} s: {self.achieved_hz:.1f} Hz "
            f"(nominal {self.nominal_hz:g} Hz), overruns (skipped cycles) {self.overruns}, "
            f"late by whole periods but run (caught up) {self.caught_up}",
            f"period mean {self.period_mean_us:.1f} us, p50 {self.period_p50_us:.1f}, "
            f"p99 {self.period_p99_us:.1f}, max {self.period_max_us:.1f}; "
            f"wake-up lateness p99 {self.lateness_p99_us:.1f} us",
            f"period error |T - T0| p50 {self.period_error_p50_us:.1f} us, "
            f"p99 {self.period_error_p99_us:.1f}, max {self.period_error_max_us:.1f}",
            f"compute mean {self.compute_mean_us:.1f} us, p99 {self.compute_p99_us:.1f}, "
            f"max {self.compute_max_us:.1f}",
        ] + ([f"input wait mean {self.input_wait_mean_us:.1f} us, "
              f"p99 {self.input_wait_p99_us:.1f}"] if self.input_wait_mean_us > 0 else [])


class CycleStats:
    """Cycle statistics of a :class:`FixedRateLoop` (written by its thread only)."""

    def __init__(self, nominal_hz: float, history: int = 10000) -> None:
        self.nominal_hz = nominal_hz
        self.period_us = RingStats(history)
        self.lateness_us = RingStats(history)
        self.compute_us = RingStats(history)
        self.input_wait_us = RingStats(history)
        self.cycles = 0
        self.overruns = 0
        #: cycles that started one or more whole periods late and still ran (caught up)
        self.caught_up = 0
        self.t_first = math.nan
        self.t_last = math.nan
        #: a period longer than this (s) is a stall: counted and queued in :attr:`stalls`
        self.stall_threshold_s = math.inf
        self.stall_count = 0
        #: (start of the stalled period (s, loop clock), its length (s)), oldest first;
        #: the loop appends, the node's executor pops (deque: both atomic)
        self.stalls: deque[tuple[float, float]] = deque(maxlen=256)

    def pop_stalls(self) -> list[tuple[float, float]]:
        """Remove and return the queued stalls (another thread than the loop's may call it)."""
        out = []
        while True:
            try:
                out.append(self.stalls.popleft())
            except IndexError:
                return out

    def period_errors_us(self, qs) -> list[float]:
        """Percentiles ``qs`` (0..100) of ``|period - nominal|`` (us) over the ring (one sort)."""
        a = self.period_us.view()
        a = np.abs(a[np.isfinite(a)] - 1e6 / self.nominal_hz)
        if a.size == 0:
            return [math.nan for _ in qs]
        return [float(v) for v in np.percentile(a, list(qs))]

    def period_error_us(self, q: float) -> float:
        """``q``-th percentile (0..100) of ``|period - nominal|`` (us) over the ring."""
        return self.period_errors_us((q,))[0]

    def achieved_hz(self) -> float:
        """Cycles per second since the first cycle."""
        if self.cycles < 2 or not self.t_last > self.t_first:
            return math.nan
        return (self.cycles - 1) / (self.t_last - self.t_first)

    def summary(self) -> CycleSummary:
        """A frozen summary (copies the rings; not for the hot path)."""
        p, late, comp = self.period_us, self.lateness_us, self.compute_us
        elapsed = self.t_last - self.t_first if self.cycles > 1 else 0.0
        err_p50, err_p99, err_max = self.period_errors_us((50, 99, 100))
        return CycleSummary(
            nominal_hz=self.nominal_hz,
            cycles=self.cycles,
            elapsed_s=elapsed,
            achieved_hz=self.achieved_hz(),
            overruns=self.overruns,
            period_mean_us=p.mean,
            period_p50_us=p.percentile(50),
            period_p99_us=p.percentile(99),
            period_max_us=p.maximum if p.count else math.nan,
            lateness_p99_us=late.percentile(99),
            compute_mean_us=comp.mean,
            compute_p99_us=comp.percentile(99),
            compute_max_us=comp.maximum if comp.count else math.nan,
            period_error_p50_us=err_p50,
            period_error_p99_us=err_p99,
            period_error_max_us=err_max,
            input_wait_mean_us=self.input_wait_us.mean,
            input_wait_p99_us=self.input_wait_us.percentile(99),
            caught_up=self.caught_up,
        )


class FixedRateLoop:
    """Run ``cycle(t_start)`` at a fixed rate on its own thread.

    Parameters
    ----------
    rate_hz : float
        Loop rate (Hz), > 0.
    cycle : callable(float) -> float or None
        Work of one cycle; gets the cycle start time (s, ``time.perf_counter``).
        Runs on the loop thread: it must not block (beyond a bounded wait for
        its input), and exceptions stop the loop (they are kept in
        :attr:`error` and reported by :meth:`stop`). It may return the time
        (same clock) its input was ready after such a wait; None = at once.
    name : str
        Thread name.
    spin_s : float
        Busy-wait this long (s) before each deadline instead of sleeping, to
        cut wake-up jitter at the price of CPU. 0 disables.
    switch_interval_s : float or None
        Lower CPython's GIL switch interval to at most this (s). None leaves it.
    rt_priority : int
        If > 0, try ``SCHED_FIFO`` at this priority for the loop thread
        (needs the privilege; failure is reported in :attr:`rt_status`).
    cpu : int
        If >= 0, pin the loop thread to this CPU (``sched_setaffinity``;
        failure is reported in :attr:`rt_status`). -1 = no affinity.
    history : int
        Ring size for the period/compute percentiles.
    max_catch_up : int
        Woken up to this many whole periods late, run the missed cycles back
        to back (counted in :attr:`CycleStats.caught_up`); later, skip them
        (:attr:`CycleStats.overruns`). 0 = always skip, >= 0. The attribute
        may be changed while the loop runs (read at each late wake-up): the
        actuator widens it while commands stamped for later ticks wait.
    slice_s : float
        Under normal scheduling (``rt_priority`` 0), the EEVDF time slice
        asked for the loop thread (s; the kernel takes 100 us .. 100 ms;
        Linux 6.12+, older kernels ignore it). 0 = the kernel's default.
    phase_s : float or None
        None: deadlines count from the start time. Otherwise they sit
        ``phase_s`` after each multiple of the period on ``CLOCK_MONOTONIC``,
        which all processes of a host share: loops in different processes
        then keep a fixed relative timing (e.g. the controller ticks a fixed
        time after the actuator published its sample), instead of a random
        one that changes from run to run.
    clock : callable() -> float or None
        Time source (s); default ``time.perf_counter`` (CLOCK_MONOTONIC).
        Tests inject a fake clock together with ``sleep`` to check the
        scheduling deterministically.
    sleep : callable(float) -> None or None
        Sleep function (s); default ``time.sleep``.
    """

    def __init__(
        self,
        rate_hz: float,
        cycle: Callable[[float], None],
        *,
        name: str = "fixed-rate-loop",
        spin_s: float = 0.0,
        switch_interval_s: float | None = 2e-4,
        rt_priority: int = 0,
        cpu: int = -1,
        history: int = 10000,
        max_catch_up: int = 2,
        slice_s: float = 1e-4,
        phase_s: float | None = None,
        clock: Callable[[], float] | None = None,
        sleep: Callable[[float], None] | None = None,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
        period = 1.0 / rate_hz
        if not (math.isfinite(spin_s) and 0.0 <= spin_s < period):
            raise ValueError(f"spin_s must be in [0, period={period:g} s), got {spin_s!r}")
        if int(max_catch_up) != max_catch_up or max_catch_up < 0:
            raise ValueError(f"max_catch_up must be an integer >= 0, got {max_catch_up!r}")
        if not (math.isfinite(slice_s) and (slice_s == 0.0 or 0.99999e-4 <= slice_s <= 0.1)):
            raise ValueError(f"slice_s must be 0 or in [1e-4, 0.1] s, got {slice_s!r}")
        if phase_s is not None and not (math.isfinite(phase_s) and 0.0 <= phase_s < period):
            raise ValueError(f"phase_s must be None or in [0, period={period:g} s), "
                             f"got {phase_s!r}")
        self.rate_hz = float(rate_hz)
        self.period_s = period
        self.phase_s = None if phase_s is None else float(phase_s)
        self.spin_s = float(spin_s)
        self.max_catch_up = int(max_catch_up)
        self.slice_s = float(slice_s)
        #: the deadline (s, loop clock) of the cycle running now; the cycle may read it
        self.deadline = math.nan
        self.stats = CycleStats(rate_hz, history)
        self.error: BaseException | None = None
        self._rt_parts: list[str] | None = None  # what _try_realtime got (None: not started)
        self._tid = 0  # the loop thread's native id, once it runs
        self._cpu = int(cpu)
        self._cycle = cycle
        self._clock = globals()["clock"] if clock is None else clock
        # real clock: sleep to the absolute deadline (clock_nanosleep); injected: relative
        self._sleep_until = (_abs_sleeper() if clock is None and sleep is None else None)
        self._sleep = time.sleep if sleep is None else sleep
        self._running = False
        self._switch_interval_s = switch_interval_s
        self._rt_priority = int(rt_priority)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    @property
    def rt_status(self) -> str:
        """What the loop thread's scheduling request got ("not started" before it runs).

        Under normal scheduling its nice value is read now, not when the thread
        started: the process may have been reniced since (the loop nodes'
        ``process_nice``, applied after the node is built)."""
        parts = self._rt_parts
        if parts is None:
            return "not started"
        out = list(parts)
        if "SCHED_FIFO priority" not in out[0] or "refused" in out[0]:
            try:
                out.insert(1, f"nice {os.getpriority(os.PRIO_PROCESS, self._tid)}")
            except (AttributeError, OSError):
                pass
        return "; ".join(out)

    @property
    def running(self) -> bool:
        return self._running and self._thread.is_alive()

    def start(self) -> None:
        """Start the loop thread (once)."""
        if self._switch_interval_s is not None:
            sys.setswitchinterval(min(sys.getswitchinterval(), self._switch_interval_s))
        self._running = True
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ask the loop to stop and wait for it (a cycle's exception stays in :attr:`error`)."""
        self._running = False
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)

    def _try_realtime(self) -> None:
        """Scheduling of the loop thread (runs on it); the outcome goes to :attr:`rt_status`."""
        parts = []
        self._tid = threading.get_native_id()
        if self._rt_priority > 0:
            parts.append(set_fifo(self._rt_priority))
        else:
            parts.append("normal scheduling (rt_priority 0)")
        if "SCHED_FIFO priority" not in parts[0] or "refused" in parts[0]:
            if self.slice_s > 0.0:
                parts.append(set_fair_slice_ns(int(round(self.slice_s * 1e9))))
        if self._cpu >= 0:
            try:
                os.sched_setaffinity(0, {self._cpu})
                parts.append(f"pinned to CPU {self._cpu}")
            except (AttributeError, OSError, ValueError) as exc:
                parts.append(f"CPU {self._cpu} affinity refused ({exc})")
        parts.append(set_timer_slack_ns(1))
        self._rt_parts = parts

    def _run(self) -> None:
        self._try_realtime()
        gc.freeze()  # startup objects out of the collector's way
        period = self.period_s
        spin = self.spin_s
        stats = self.stats
        period_us = stats.period_us
        late_us = stats.lateness_us
        comp_us = stats.compute_us
        wait_us = stats.input_wait_us
        cycle = self._cycle
        sleep = self._sleep
        sleep_until = self._sleep_until
        now = self._clock
        # deadline k = base + k * period (a product, no accumulated rounding)
        if self.phase_s is None:
            base = now()
        else:  # on the shared CLOCK_MONOTONIC grid: phase_s past a multiple of the period
            t0 = now()
            base = (math.floor(t0 / period) + 1) * period + self.phase_s
        k = 1
        deadline = base + period
        t_prev = math.nan
        try:
            while self._running:
                if sleep_until is not None:
                    sleep_until(deadline - spin)  # returns at once if that is past
                else:
                    remaining = deadline - now() - spin
                    if remaining > 0.0:
                        sleep(remaining)
                if spin > 0.0:
                    while now() < deadline:
                        pass
                t = now()
                late = t - deadline
                if late >= period:  # woke after whole deadlines
                    missed = int(late / period)
                    if missed <= self.max_catch_up:  # read here: may change while running
                        stats.caught_up += 1  # run it now; the next ones follow at once
                    else:  # a stall: skip them, back on the grid
                        stats.overruns += missed
                        k += missed
                        deadline = base + k * period
                        late = t - deadline
                self.deadline = deadline
                ready = cycle(t)
                t_end = now()
                if stats.cycles == 0:
                    stats.t_first = t
                else:
                    dt = t - t_prev
                    period_us.add(dt * 1e6)
                    if dt > stats.stall_threshold_s:
                        stats.stall_count += 1
                        stats.stalls.append((t_prev, dt))
                stats.cycles += 1
                stats.t_last = t
                late_us.add(late * 1e6)
                if ready is None:
                    comp_us.add((t_end - t) * 1e6)
                else:
                    wait_us.add((ready - t) * 1e6)
                    comp_us.add((t_end - ready) * 1e6)
                t_prev = t
                k += 1
                deadline = base + k * period
        except BaseException as exc:  # noqa: BLE001 - reported by the node
            self.error = exc
            self._running = False


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1


def _abs_sleeper() -> Callable[[float], None] | None:
    """``sleep_until(t)``: ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` to ``t`` (s on
    ``time.perf_counter``'s clock), GIL released; None if the clock or libc call is missing
    (the loop then sleeps relative with ``time.sleep``)."""
    info = time.get_clock_info("perf_counter")
    if "CLOCK_MONOTONIC" not in info.implementation or "RAW" in info.implementation:
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.clock_nanosleep
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec),
                   ctypes.POINTER(_Timespec)]
    fn.restype = ctypes.c_int
    ts = _Timespec()
    ref = ctypes.byref(ts)

    def sleep_until(t: float) -> None:
        ns = int(t * 1e9)
        ts.tv_sec = ns // 1_000_000_000
        ts.tv_nsec = ns % 1_000_000_000
        while fn(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ref, None) == errno.EINTR:
            pass  # a signal: sleep on to the same absolute time

    return sleep_until


class _SchedAttr(ctypes.Structure):
    _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32),
                ("sched_flags", ctypes.c_uint64), ("sched_nice", ctypes.c_int32),
                ("sched_priority", ctypes.c_uint32), ("sched_runtime", ctypes.c_uint64),
                ("sched_deadline", ctypes.c_uint64), ("sched_period", ctypes.c_uint64),
                ("sched_util_min", ctypes.c_uint32), ("sched_util_max", ctypes.c_uint32)]


_SYS_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}


def set_fair_slice_ns(ns: int) -> str:
    """Ask EEVDF (Linux 6.12+) for a time slice of ``ns`` for the calling thread; report it.

    ``sched_setattr`` with ``SCHED_OTHER`` and ``sched_runtime = ns`` keeps
    the thread's policy, nice value and weight; the short slice gives it an
    early virtual deadline at each wake-up, so it preempts the running task
    at once. The result is read back from ``/proc/thread-self/sched``
    (``se.slice``): kernels without custom slices ignore the request.
    """
    nr = _SYS_SCHED_SETATTR.get(os.uname().machine)
    if nr is None:
        return f"EEVDF slice not requested (no sched_setattr number for {os.uname().machine})"
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        attr = _SchedAttr(size=ctypes.sizeof(_SchedAttr), sched_policy=os.SCHED_OTHER,
                          sched_nice=os.getpriority(os.PRIO_PROCESS, threading.get_native_id()),
                          sched_runtime=int(ns))
        if libc.syscall(nr, 0, ctypes.byref(attr), 0) != 0:
            return f"EEVDF slice {ns / 1e3:g} us refused (errno {ctypes.get_errno()})"
    except (OSError, AttributeError) as exc:
        return f"EEVDF slice {ns / 1e3:g} us not set ({exc})"
    try:
        with open("/proc/thread-self/sched") as f:
            for line in f:
                if line.startswith("se.slice"):
                    got = int(line.split(":")[1])
                    if got == int(ns):
                        return f"EEVDF slice {got / 1e3:g} us"
                    return f"EEVDF slice request {ns / 1e3:g} us ignored (slice {got / 1e3:g} us)"
    except (OSError, ValueError):
        pass
    return f"EEVDF slice {ns / 1e3:g} us requested (not readable back)"


def set_fifo(priority: int) -> str:
    """``SCHED_FIFO`` at ``priority`` for the calling thread (and the threads it starts later).

    Needs the privilege (root or ``CAP_SYS_NICE`` / an rtprio limit); returns
    what happened, for the log.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return f"SCHED_FIFO priority {int(priority)}"
    except (AttributeError, OSError, ValueError) as exc:
        return f"SCHED_FIFO priority {priority} refused ({exc}); normal scheduling"


def set_nice(nice: int) -> str:
    """Nice value ``nice`` (-20..19) for the calling thread and the threads it starts later.

    A lower nice value is a larger ``SCHED_OTHER`` weight (nice -10: 9548,
    nice -20: 88761, against 1024 at nice 0): the thread keeps normal
    scheduling but gets that many times the CPU share of a nice-0 task when
    both want the CPU, so a busy
    neighbour (another process starting up, a test suite) cannot keep it
    runnable-but-waiting for tens of ms. Lowering the value needs the
    privilege (root, ``CAP_SYS_NICE`` or an ``RLIMIT_NICE`` limit, as audio
    servers are given; with a limit short of ``nice``, the limit's floor is
    taken); raising it never does. Returns what happened, for the log.
    """
    tid = threading.get_native_id()
    nice = int(nice)
    try:
        before = os.getpriority(os.PRIO_PROCESS, tid)
        if before != nice:
            try:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
            except PermissionError:
                # an RLIMIT_NICE limit may allow part of the way (floor 20 - limit)
                import resource

                floor = 20 - resource.getrlimit(resource.RLIMIT_NICE)[0]
                if not nice < floor < before:
                    raise
                os.setpriority(os.PRIO_PROCESS, tid, floor)
                return f"nice {nice} refused, RLIMIT_NICE allows nice {floor}: nice {floor}"
        return f"nice {os.getpriority(os.PRIO_PROCESS, tid)}"
    except (AttributeError, OSError) as exc:
        try:
            now = os.getpriority(os.PRIO_PROCESS, tid)
        except (AttributeError, OSError):
            now = "unknown"
        why = getattr(exc, "strerror", None) or str(exc)
        return f"nice {nice} refused ({why}); nice {now}"


def set_autogroup_nice(nice: int) -> str:
    """Nice value of the process's scheduler autogroup, if it is the process's own.

    With ``kernel.sched_autogroup_enabled`` (Linux distributions' default
    when no systemd CPU controller is in use), the CPU is first shared
    between *sessions*, each an autogroup of weight 1024 whatever its
    threads' nice values: a thread's nice only matters against the other
    threads of its session. A node started in a session of its own
    (``setsid``, as :func:`phaser_ros.ros.processes.spawn` does) therefore
    gets its weight from ``/proc/self/autogroup``. A node that shares its
    session (run from an interactive shell) leaves the autogroup alone: the
    value would apply to every process of that session. Needs the same
    privilege as :func:`set_nice`.
    """
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled") as f:
            if f.read().strip() != "1":
                return "no scheduler autogroups"
    except OSError:
        return "no scheduler autogroups"
    if os.getsid(0) != os.getpid():
        return "autogroup shared with the session: left alone"
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(int(nice)))
        with open("/proc/self/autogroup") as f:
            return "autogroup " + f.read().split(None, 1)[1].strip()  # "autogroup nice -10"
    except OSError as exc:
        return f"autogroup nice {int(nice)} refused ({exc.strerror or exc})"


_PR_SET_TIMERSLACK = 29  # <linux/prctl.h>


def set_timer_slack_ns(ns: int) -> str:
    """``prctl(PR_SET_TIMERSLACK, ns)`` for the calling thread; returns what happened.

    Normal threads get 50 us of slack by default, i.e. a ``sleep`` may end up
    to 50 us late so the kernel can batch wake-ups; ``SCHED_FIFO`` threads
    have none anyway.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(int(ns)), 0, 0, 0) != 0:
            return f"timer slack unchanged (errno {ctypes.get_errno()})"
        return f"timer slack {int(ns)} ns"
    except (OSError, AttributeError) as exc:
        return f"timer slack unchanged ({exc})"
