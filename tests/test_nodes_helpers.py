"""Unit tests of the nodes' ROS helpers that need no ROS graph.

Properties checked
------------------
* diagnostics checks (``phaser_ros.ros.diagnostics``): rate from a counter
  over time with WARN/ERROR tolerances and STALE without data; staleness
  against a timeout; thresholds; counters WARN only while they grow; the
  updater names statuses ``"<node>: <check>"`` and turns a crashing check
  into ERROR; the DiagnosticArray carries levels 0..3 as bytes;
* the fixed-rate loop sleeps to absolute deadlines -- checked with an
  injected fake clock, no wall-clock timing assertion (the machine is
  shared): jittery wake-ups cause no drift, a 10.5-period stall is counted
  as 9 skipped cycles and followed by *one* late cycle, not a burst; with a
  phase, cycles start that long after multiples of the period of the clock;
  a smoke run on the real clock checks only the skip accounting;
* ``RingStats`` percentiles match numpy's;
* ``ParamSpec``: descriptor carries type, range, read-only; ``check``
  refuses bad choices, non-finite and out-of-range array elements, wrong
  lengths; ``spec_table`` escapes ``|``;
* the demo's child environment keeps ``_ROS_WHEELS_BOOTSTRAP_COMPLETE`` and
  ``LD_LIBRARY_PATH`` together or drops both, and respects a user's
  ``ROS_DOMAIN_ID``;
* the actuator applies its newest command (held, or on the trend path); the
  controller's aligned input returns the trace's feedback codes;
* ``build_controller`` / ``build_generator`` refuse invalid combinations
  with ``ValueError``.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest

from phaser_ros.ros.diagnostics import (
    ERROR,
    OK,
    STALE,
    WARN,
    CounterCheck,
    FrequencyCheck,
    LoopTimingCheck,
    StalenessCheck,
    Status,
    ThresholdCheck,
    Updater,
)
from phaser_ros.ros.loop import FixedRateLoop, RingStats


# ------------------------------------------------------------------ diagnostics
def _run(check, now=0.0) -> Status:
    st = Status()
    check.run(st, now)
    return st


def test_frequency_check_levels():
    c = FrequencyCheck("rate", 1000.0, warn_fraction=0.05, error_fraction=0.5)
    assert _run(c).level == STALE  # no data
    c.update(0, 0.0)
    assert _run(c).level == OK  # first data: rate pending
    for count, t, level in ((1000, 1.0, OK), (1960, 2.0, OK), (2860, 3.0, WARN),
                            (3260, 4.0, ERROR), (3260, 5.0, STALE)):
        c.update(count, t)
        st = _run(c)
        assert st.level == level, (count, t, st)
    c.update(4260, 6.0)
    st = _run(c)
    assert st.level == OK and float(st.value("Actual frequency (Hz)")) == pytest.approx(1000.0)


def test_loop_timing_check_levels_by_skipped_fraction_and_stalls():
    """Level from the fraction of skipped cycles in the window (OK <= 1 % < WARN <= 10 % <
    ERROR), not WARN for a single skip; a stall that ended in the window is ERROR once."""
    c = LoopTimingCheck("loop timing", 1000.0, stall_threshold_s=0.05)
    c.update(0, 0.0, 0)
    _run(c)
    c.update(999, 1.0, 1, **{"Period p99 (us)": 1.5})  # one skip in 1000 cycles: 0.1 %
    st = _run(c)
    assert st.level == OK, st
    assert st.value("Period p99 (us)") == "1.5" and st.value("Skipped cycles in window") == "1"
    c.update(1969, 2.0, 31)  # 30 skipped of 1000: 3 %
    st = _run(c)
    assert st.level == WARN and "30 cycles skipped" in st.message, st
    assert float(st.value("Skipped fraction in window (%)")) == pytest.approx(3.0)
    c.update(2769, 3.0, 231)  # 200 skipped of 1000: 20 %
    assert _run(c).level == ERROR
    c.update(3769, 4.0, 231, stalls=[0.3342])  # a 334 ms stall ended in this window
    st = _run(c)
    assert st.level == ERROR and "334.2 ms" in st.message, st
    assert st.value("Stalls in window") == "1" and st.value("Stalls total") == "1"
    c.update(4769, 5.0, 231)
    st = _run(c)
    assert st.level == OK and st.value("Stalls total") == "1", st
    with pytest.raises(ValueError, match="skip_warn_fraction"):
        LoopTimingCheck("x", 10.0, skip_warn_fraction=0.2, skip_error_fraction=0.1)


def test_fixed_rate_loop_queues_stalls_and_window_max():
    """A period longer than ``stall_threshold_s`` is counted and queued with its length
    (the node logs it); shorter late cycles are not; ``recent_max`` sees the window."""
    fake = FakeTime()

    def work(i, fake):
        if i == 50:
            fake.t += 0.3342  # this cycle blocks 334.2 ms (a health-check wait)
        elif i == 120:
            fake.t += 0.020  # 20 ms: late, below the 50 ms threshold

    loop = FixedRateLoop(1000.0, lambda t: None, clock=fake.clock, sleep=fake.sleep,
                         switch_interval_s=None)
    loop.stats.stall_threshold_s = 0.05
    starts = []

    def cycle(t):
        starts.append(t)
        work(len(starts), fake)
        if len(starts) >= 200:
            loop._running = False

    loop._cycle = cycle
    loop._running = True
    loop._run()
    st = loop.stats
    assert loop.error is None and st.stall_count == 1
    (t0, dt), = st.pop_stalls()
    assert t0 == pytest.approx(starts[49]) and dt == pytest.approx(starts[50] - starts[49])
    assert dt == pytest.approx(0.3342, abs=1e-3) and st.pop_stalls() == []
    assert st.period_us.recent_max(10) < 1.5e3  # the last 10 periods are nominal
    assert st.period_us.recent_max(100) == pytest.approx((starts[120] - starts[119]) * 1e6)
    assert st.period_us.recent_max(10**6) == pytest.approx(dt * 1e6)


def test_staleness_check():
    c = StalenessCheck("feedback", 0.05, stale_level=ERROR, what="displacement")
    assert _run(c, 1.0).level == ERROR  # never received
    c.touch(1.0)
    assert _run(c, 1.04).level == OK
    assert _run(c, 1.06).level == ERROR
    c2 = StalenessCheck("input", 1.0)
    c2.touch(0.0)
    assert _run(c2, 2.0).level == STALE


def test_threshold_and_counter_checks():
    t = ThresholdCheck("hysteresis", 0.02, 0.1, label="M normalized")
    assert _run(t).level == OK
    for v, level in ((0.01, OK), (0.05, WARN), (0.2, ERROR), (math.nan, ERROR)):
        t.update(v)
        assert _run(t).level == level
    with pytest.raises(ValueError, match="warn"):
        t.set_thresholds(0.2, 0.1)
    c = CounterCheck("setpoint", "rejected setpoints")
    c.update(**{"non-finite": 0})
    assert _run(c).level == OK
    c.update(**{"non-finite": 2})
    st = _run(c)
    assert st.level == WARN and "2 new" in st.message and st.value("non-finite") == "2"
    assert _run(c).level == OK  # no new ones: clears, the total stays reported
    assert _run(c).value("Total rejected setpoints") == "2"


def test_updater_names_and_crashing_check():
    class Broken(FrequencyCheck):
        def run(self, stat, now_s):
            raise RuntimeError("boom")

    u = Updater("controller", checks=[StalenessCheck("feedback", 1.0),
                                      Broken("loop timing", 10.0)])
    out = u.run(0.0)
    assert [s.name for s in out] == ["controller: feedback", "controller: loop timing"]
    assert out[1].level == ERROR and "boom" in out[1].message


def test_diagnostic_array_levels_are_bytes():
    pytest.importorskip("diagnostic_msgs")
    from phaser_ros.ros.diagnostics import to_diagnostic_array

    sts = [Status(name=f"n: {i}", level=i, message="m", values=[("k", "v")]) for i in range(4)]
    arr = to_diagnostic_array(sts)
    assert [s.level for s in arr.status] == [b"\x00", b"\x01", b"\x02", b"\x03"]
    assert arr.status[2].values[0].key == "k"


# ------------------------------------------------------------------------ loop
class FakeTime:
    """A fake clock/sleep pair for FixedRateLoop: time moves only when slept or stalled.

    ``oversleep(i)`` (s) is added to the i-th sleep: wake-up jitter without
    a wall clock.  No timing assertion in the suite depends on the machine.
    """

    def __init__(self, t0: float = 100.0, oversleep=lambda i: 0.0) -> None:
        self.t = t0
        self.n_sleeps = 0
        self._over = oversleep

    def clock(self) -> float:
        return self.t

    def sleep(self, d: float) -> None:
        self.t += d + self._over(self.n_sleeps)
        self.n_sleeps += 1


def _run_fake(rate_hz, n_cycles, fake, work=None, **kw):
    """Run a FixedRateLoop on the calling thread with ``fake`` time for ``n_cycles``;
    ``work(i, fake, loop)`` runs in each cycle ``i`` (1-based)."""
    starts = []
    loop = None

    def cycle(t):
        starts.append(t)
        if work is not None:
            work(len(starts), fake, loop)
        if len(starts) >= n_cycles:
            loop._running = False

    loop = FixedRateLoop(rate_hz, cycle, clock=fake.clock, sleep=fake.sleep,
                         switch_interval_s=None, **kw)
    base = fake.t
    loop._running = True
    loop._run()  # synchronously: deterministic
    assert loop.error is None
    return loop, base, np.array(starts)


def test_fixed_rate_loop_holds_absolute_deadlines():
    """Deadlines are absolute: jittery wake-ups never accumulate into drift.

    Each sleep oversleeps by 0..0.9 period (deterministic pseudo-jitter):
    cycle ``k`` still starts at ``base + k * period + jitter_k`` exactly, no
    cycle is skipped (jitter < 1 period) and the loop's own counters agree.
    """
    rate, n = 200.0, 400
    p = 1.0 / rate
    rng = np.random.default_rng(3)
    jitter = rng.uniform(0.0, 0.9 * p, size=n + 10)
    fake = FakeTime(oversleep=lambda i: float(jitter[i]))
    loop, base, starts = _run_fake(rate, n, fake)
    st = loop.stats
    k = np.arange(1, n + 1)
    late = starts - (base + k * p)
    assert np.all(late >= -1e-9) and np.all(late < p)
    np.testing.assert_allclose(late, jitter[:n], atol=1e-9)
    assert st.overruns == 0 and st.cycles == n and len(starts) == n
    summary = st.summary()
    assert summary.cycles == n
    # the period percentiles come from the start times it saw
    assert summary.period_p50_us == pytest.approx(np.median(np.diff(starts)) * 1e6, rel=1e-3)


def test_fixed_rate_loop_smoke_on_the_real_clock():
    """The loop runs on its thread with the real clock (no timing bound but a gross one)."""
    starts = []
    loop = FixedRateLoop(200.0, starts.append, spin_s=0.0005)
    loop.start()
    time.sleep(1.0)
    loop.stop()
    assert loop.error is None
    st = loop.stats
    assert st.cycles == len(starts) > 0
    # cycle k (counting skipped ones) starts at t0 + k*period + lateness < 1 period
    # after the skip accounting: holds whatever the load
    k = len(starts) - 1 + st.overruns
    assert starts[-1] - starts[0] == pytest.approx(k / 200.0, abs=2.5 / 200.0)


def test_fixed_rate_loop_phase_aligns_to_the_monotonic_clock():
    """With a phase, deadlines sit ``phase_s`` after multiples of the period of the clock."""
    fake = FakeTime(t0=1234.56789)
    loop, base, starts = _run_fake(500.0, 50, fake, phase_s=0.0007)
    offsets = np.array([((t - 0.0007) / 0.002) % 1.0 for t in starts])
    offsets = np.minimum(offsets, 1.0 - offsets)
    np.testing.assert_allclose(offsets, 0.0, atol=1e-6)
    assert base < starts[0] <= base + 2 * 0.002 + 0.0007
    with pytest.raises(ValueError, match="phase_s"):
        FixedRateLoop(500.0, lambda t: None, phase_s=0.003)


def test_fixed_rate_loop_skips_missed_cycles_without_burst():
    """A stall of 10.5 periods: 9 deadlines skipped and counted, one late cycle, no burst.

    Checked on the loop's own logic with a fake clock: the deadline index of
    every cycle (``(t - base) / period``) increases by exactly 1 except once,
    by 10 (deadlines 21..29 skipped); ``stats.overruns`` equals the number of
    skipped deadlines; the cycle after the stall is half a period late and the
    next ones are back on the grid.
    """
    p = 1e-3

    def stall(i, fake, loop):
        if i == 20:
            fake.t += 10.5 * p  # the 20th cycle's work takes ten and a half periods

    fake = FakeTime()
    loop, base, starts = _run_fake(1000.0, 40, fake, work=stall)
    idx = np.floor((starts - base) / p + 1e-6).astype(int)
    steps = np.diff(idx)
    assert list(idx[:20]) == list(range(1, 21))
    assert np.count_nonzero(steps != 1) == 1 and steps[19] == 10
    assert loop.stats.overruns == 9 == int(steps[19]) - 1
    lateness = starts - (base + idx * p)
    assert lateness[20] == pytest.approx(0.5 * p, abs=1e-9)
    np.testing.assert_allclose(lateness[21:], 0.0, atol=1e-9)
    assert loop.stats.cycles == 40


def test_fixed_rate_loop_catches_up_a_single_late_wake_and_skips_a_stall():
    """A cycle whose work overruns by 1.5 / 2.5 periods (the next deadline passed by at most
    ``max_catch_up`` 2 whole periods): every deadline still gets its cycle -- the missed one
    runs at once, for its own deadline (``deadline`` as the cycle sees it), counted in
    ``caught_up``, none skipped; an overrun of 4.5 periods is a stall: 3 deadlines skipped
    and counted, the loop back on the grid."""
    p = 1e-3
    late = {10: 1.5 * p, 20: 2.5 * p, 30: 4.5 * p}
    fake = FakeTime()
    deadlines = []

    def work(i, fake, loop):
        deadlines.append(loop.deadline)
        fake.t += late.get(i, 0.0)

    loop, base, starts = _run_fake(1000.0, 45, fake, work=work)
    d = np.round((np.array(deadlines) - base) / p).astype(int)
    steps = np.diff(d)
    assert list(d[:30]) == list(range(1, 31))  # no deadline lost after the 1.5 / 2.5 overruns
    assert np.count_nonzero(steps != 1) == 1 and steps[29] == 4  # 3 skipped after 4.5
    assert loop.stats.overruns == 3
    assert loop.stats.caught_up == 1  # deadline 21, 1.5 periods late
    assert starts[10] == pytest.approx(base + 11.5 * p)  # half a period late: just late
    assert starts[11] == pytest.approx(base + 12 * p)
    assert starts[20] == pytest.approx(base + 22.5 * p)  # deadline 21, caught up
    assert starts[21] == pytest.approx(base + 22.5 * p)  # deadline 22 at once
    assert starts[22] == pytest.approx(base + 23 * p)  # back on the grid
    assert all(s >= dl - 1e-12 for s, dl in zip(starts, deadlines))
    assert "(caught up) 1" in loop.stats.summary().lines()[0]
    with pytest.raises(ValueError, match="max_catch_up"):
        FixedRateLoop(1000.0, lambda t: None, max_catch_up=-1)
    with pytest.raises(ValueError, match="slice_s"):
        FixedRateLoop(1000.0, lambda t: None, slice_s=1e-6)


def test_fixed_rate_loop_reads_max_catch_up_at_each_late_wake():
    """``max_catch_up`` changed while the loop runs (the actuator widens it while commands
    wait ahead for their ticks) applies from the next late wake-up: a 4.5-period stall after
    it is caught up deadline by deadline, none skipped."""
    p = 1e-3
    fake = FakeTime()
    deadlines = []

    def work(i, fake, loop):
        deadlines.append(loop.deadline)
        if i == 25:
            loop.max_catch_up = 8
        fake.t += 4.5 * p if i == 30 else 0.0

    loop, base, _ = _run_fake(1000.0, 45, fake, work=work)
    d = np.round((np.array(deadlines) - base) / p).astype(int)
    assert list(d) == list(range(1, len(d) + 1))  # every deadline its cycle
    assert loop.stats.overruns == 0 and loop.stats.caught_up == 3  # 3.5, 2.5, 1.5 late


def test_fixed_rate_loop_splits_input_wait_from_compute_and_reports_period_error():
    """A cycle that waits for its input returns when it was ready: the wait and the
    compute time are recorded apart; period error is ``|T - T0|`` over the ring."""
    p = 1e-3
    fake = FakeTime(oversleep=lambda i: (i % 4) * 1e-5)  # 0, 10, 20, 30 us late
    waits = []

    def cycle(t):
        wait = 1e-4 + 1e-5 * (len(waits) % 3)  # 100..120 us for the input
        waits.append(wait)
        fake.t += wait
        ready = fake.t
        fake.t += 5e-5  # 50 us of work
        if len(waits) >= 200:
            loop._running = False
        return ready

    loop = FixedRateLoop(1000.0, cycle, clock=fake.clock, sleep=fake.sleep,
                         switch_interval_s=None)
    loop._running = True
    loop._run()
    assert loop.error is None
    st = loop.stats
    np.testing.assert_allclose(st.input_wait_us.recent(), np.array(waits) * 1e6, atol=1e-6)
    np.testing.assert_allclose(st.compute_us.recent(), 50.0, atol=1e-6)
    errors = np.abs(np.array(st.period_us.recent()) - 1e6 * p)
    assert st.period_error_us(100) == pytest.approx(errors.max()) == pytest.approx(30.0)
    assert st.period_error_us(50) == pytest.approx(np.median(errors))
    summary = st.summary()
    assert summary.input_wait_mean_us == pytest.approx(np.mean(waits) * 1e6)
    assert summary.period_error_max_us == pytest.approx(30.0)
    assert any(line.startswith("input wait mean") for line in summary.lines())


def test_fixed_rate_loop_reports_its_scheduling():
    """The loop thread always says how it is scheduled (normal, FIFO or refused, affinity,
    timer slack), whether or not real-time scheduling was asked for."""
    loop = FixedRateLoop(200.0, lambda t: None, cpu=0)
    assert loop.rt_status == "not started"
    loop.start()
    deadline = time.monotonic() + 5.0
    while loop.rt_status == "not started" and time.monotonic() < deadline:
        time.sleep(0.01)
    loop.stop()
    assert loop.rt_status.startswith("normal scheduling (rt_priority 0)")
    assert "CPU 0" in loop.rt_status and "timer slack" in loop.rt_status


def test_nice_value_for_one_thread_and_its_parsing():
    """set_nice changes the calling thread only (raising needs no privilege); the loop nodes'
    PHASER_ROS_NICE is an integer in -20..19, -20 when unset, anything else is refused."""
    import os
    import threading

    from phaser_ros.ros.loop import set_nice

    out = {}

    def worker():
        out["said"] = set_nice(5)
        out["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert out == {"said": "nice 5", "nice": 5}
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before

    pytest.importorskip("rclpy", reason="phaser_ros.ros.runtime needs ROS 2 (rclpy not installed)")
    from phaser_ros.ros import runtime  # the project's own: a broken import fails the test
    assert runtime.process_nice({})[0] == -20
    assert runtime.process_nice({"PHASER_ROS_NICE": " -5 "})[0] == -5
    assert runtime.process_nice({"PHASER_ROS_NICE": "0"})[0] == 0
    for bad in ("-21", "20", "high", "1.5"):
        with pytest.raises(ValueError, match="PHASER_ROS_NICE"):
            runtime.process_nice({"PHASER_ROS_NICE": bad})


def test_schedule_process_choice(monkeypatch):
    """One choice for the nodes' init() and the soak's bare loop: SCHED_FIFO if
    PHASER_ROS_RT_PRIORITY > 0, else (or if refused) the PHASER_ROS_NICE weight."""
    pytest.importorskip("rclpy", reason="phaser_ros.ros.runtime needs ROS 2 (rclpy not installed)")
    from phaser_ros.ros import runtime  # the project's own: a broken import fails the test
    calls = []
    fifo = {"ok": True}

    def realtime(prio):
        calls.append(("fifo", prio))
        return (f"process scheduling SCHED_FIFO priority {prio}" if fifo["ok"]
                else f"SCHED_FIFO priority {prio} refused (x); normal scheduling")

    def weight(nice):
        calls.append(("nice", nice))
        return f"process scheduling: SCHED_OTHER nice {nice}"

    monkeypatch.setattr(runtime, "realtime_process", realtime)
    monkeypatch.setattr(runtime, "weight_process", weight)

    def choose(env, weight=True):
        calls.clear()
        return runtime.schedule_process(weight, env), list(calls)

    assert choose({}) == (("process scheduling: SCHED_OTHER nice -20 (PHASER_ROS_NICE unset: "
                           "nice -20)", 0), [("nice", -20)])
    assert choose({}, weight=False) == (("", 0), [])
    assert choose({"PHASER_ROS_RT_PRIORITY": " 40 ", "PHASER_ROS_NICE": "-5"}) == \
        (("process scheduling SCHED_FIFO priority 40", 40), [("fifo", 40)])
    for off in ("0", "-3"):
        assert choose({"PHASER_ROS_RT_PRIORITY": off})[1] == [("nice", -20)]
    status, got = choose({"PHASER_ROS_RT_PRIORITY": "high"})
    assert status[0].startswith("PHASER_ROS_RT_PRIORITY='high' is not an integer") \
        and status[1] == 0 and got == [("nice", -20)]
    fifo["ok"] = False  # refused: the weight is still asked for
    status, got = choose({"PHASER_ROS_RT_PRIORITY": "40"})
    assert "refused" in status[0] and status[1] == 40 and got == [("fifo", 40), ("nice", -20)]
    status, got = choose({"PHASER_ROS_NICE": "high"})
    assert status[0].endswith("nice value left alone") and got == []


def test_fixed_rate_loop_reports_cycle_exception():
    def cycle(t):
        raise ZeroDivisionError("in cycle")

    loop = FixedRateLoop(1000.0, cycle)
    loop.start()
    deadline = time.monotonic() + 2.0
    while loop.running and time.monotonic() < deadline:
        time.sleep(0.01)
    assert isinstance(loop.error, ZeroDivisionError)


@pytest.mark.parametrize("bad", [dict(rate_hz=0.0), dict(rate_hz=math.nan),
                                 dict(rate_hz=100.0, spin_s=0.02)])
def test_fixed_rate_loop_rejects_bad_settings(bad):
    rate = bad.pop("rate_hz")
    with pytest.raises(ValueError):
        FixedRateLoop(rate, lambda t: None, **bad)


def test_ring_stats_percentiles():
    rs = RingStats(size=100)
    data = np.random.default_rng(1).normal(size=250)
    for x in data:
        rs.add(float(x))
    recent = data[-100:]
    for q in (0, 50, 99, 100):
        assert rs.percentile(q) == pytest.approx(np.percentile(recent, q), rel=1e-12)
    assert rs.count == 250 and rs.mean == pytest.approx(data.mean())
    assert rs.maximum == data.max() and rs.last == data[-1]


# ------------------------------------------------------------------ parameters
def test_param_spec_descriptor_and_checks():
    pytest.importorskip("rclpy")
    from rclpy.parameter import Parameter

    from phaser_ros.ros.params import ParamSpec, spec_table

    s = ParamSpec("angle_deg", 2.0, "phaser angle", units="deg", range=(-89.9, 89.9))
    d = s.descriptor()
    assert d.type == Parameter.Type.DOUBLE.value and not d.dynamic_typing
    assert d.floating_point_range[0].from_value == -89.9 and "[deg]" in d.description
    assert s.check(1.0) is None and "finite" in s.check(math.inf)
    ro = ParamSpec("rate_hz", 1000.0, "rate", read_only=True, range=(1.0, 2e4))
    assert ro.descriptor().read_only
    i = ParamSpec("order", 4, "order", range=(1, 16))
    assert i.descriptor().integer_range[0].to_value == 16
    band = ParamSpec("band_hz", [0.1, 10.0], "band", range=(1e-6, 1e5), min_length=2,
                     max_length=2)
    assert band.check([1.0, 2.0]) is None
    assert "elements" in band.check([1.0])
    assert "not finite" in band.check([1.0, math.nan])
    assert "out of range" in band.check([1.0, 1e6])
    mode = ParamSpec("mode", "fixed", "mode", choices=("fixed", "variable"))
    assert "one of" in mode.check("other")
    table = spec_table([mode], "controller")
    assert "fixed, variable" in table and table.count("\n") == 2
    pipe = spec_table([ParamSpec("x", "a", "a | b")])
    assert "a \\| b" in pipe


def test_declare_rejects_a_wrongly_typed_override():
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from phaser_ros.ros.params import LiveParameters, ParamSpec

    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("param_helper_test", context=ctx,
                                 parameter_overrides=[Parameter("rate_hz", value=1000)])
        with pytest.raises(ValueError, match="1000.0, not 1000"):
            LiveParameters(node, [ParamSpec("rate_hz", 500.0, "rate", units="Hz")])
        node.destroy_node()
        node = rclpy.create_node("param_helper_test2", context=ctx,
                                 parameter_overrides=[Parameter("mode", value="nope")])
        with pytest.raises(ValueError, match="one of"):
            LiveParameters(node, [ParamSpec("mode", "a", "m", choices=("a", "b"))])
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


# ------------------------------------------------------------------------ demo
def test_child_env_keeps_bootstrap_variables_together(monkeypatch):
    from phaser_ros.apps.demo import child_env

    good = {"_ROS_WHEELS_BOOTSTRAP_COMPLETE": "1",
            "LD_LIBRARY_PATH": f"{sys.prefix}/lib/python3.11/site-packages/x.libs"}
    env = child_env(dict(good))
    assert env["_ROS_WHEELS_BOOTSTRAP_COMPLETE"] == "1" and env["LD_LIBRARY_PATH"]
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert 1 <= int(env["ROS_DOMAIN_ID"]) <= 101
    env = child_env({"_ROS_WHEELS_BOOTSTRAP_COMPLETE": "1"})  # flag without the path
    assert "_ROS_WHEELS_BOOTSTRAP_COMPLETE" not in env and "LD_LIBRARY_PATH" not in env
    env = child_env({"_ROS_WHEELS_BOOTSTRAP_COMPLETE": "1", "LD_LIBRARY_PATH": "/elsewhere"})
    assert "_ROS_WHEELS_BOOTSTRAP_COMPLETE" not in env and "LD_LIBRARY_PATH" not in env
    env = child_env({"ROS_DOMAIN_ID": "42", "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
    assert env["ROS_DOMAIN_ID"] == "42" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"


class _FakeReader:
    """The displacement reader's part the feedback wait uses: samples there now, samples
    arriving during a wait (one per wait)."""

    def __init__(self, now=(), later=()):
        self.now, self.later = list(now), list(later)

    def take(self):
        return self.now.pop(0) if self.now else None

    def wait(self, timeout):
        if self.later:
            self.now.append(self.later.pop(0))
        return bool(self.now)


def test_controller_aligned_feedback_codes():
    """_take_aligned returns the trace's feedback code: 4 no wait, 0 this period's sample
    already in, 1 waited for it, 2 wait timed out, 3 timed out and extrapolated."""
    pytest.importorskip("rclpy")
    import types

    from msg_defs.msg import StampedScalar
    from phaser_ros.nodes.controller import ControllerNode
    from phaser_ros.ros.stamps import set_stamp

    period = 1_000_000
    boundary = 999_800_000  # deadline 1 s, phase 200 us; the fake's wall clock = loop clock

    def sample(y, ns):
        msg = StampedScalar(value=y)
        set_stamp(msg.header, ns)
        return msg

    Sub = _FakeReader

    def take(sub, wait_s=1e-4, stale=False, extrapolate=False):
        c = types.SimpleNamespace(
            _wait_s=wait_s, sup=types.SimpleNamespace(stale=stale),
            _wall_ns=lambda t: round(t * 1e9), loop=types.SimpleNamespace(deadline=1.0),
            _phase_s=2e-4, _period_ns=period,
            _disp=(0.0, 0, -math.inf), _real=(0.0, 0), _real_prev=(0.0, 0),
            _extrapolate=extrapolate, bad_displacements=0, feedback_wait_timeouts=0,
            extrapolated_cycles=0)
        c._on_displacement = types.MethodType(ControllerNode._on_displacement, c)
        return ControllerNode._take_aligned(c, sub), c

    this, last, before = sample(3.0, boundary + 5), sample(2.0, boundary - period + 5), \
        sample(1.0, boundary - 2 * period + 5)
    assert take(Sub([this]), wait_s=0.0)[0] == 4
    assert take(Sub([last]), stale=True)[0] == 4
    assert take(Sub([this]))[0] == 0
    fb, c = take(Sub([last], [this]))
    assert fb == 1 and c._disp[0] == 3.0 and c.feedback_wait_timeouts == 0
    fb, c = take(Sub([before], [last]))  # only the previous period's came, late
    assert fb == 2 and c._disp[0] == 2.0 and c.feedback_wait_timeouts == 1
    fb, c = take(Sub([before, last]), extrapolate=True)
    assert fb == 3 and c._disp[0] == 3.0 and c.extrapolated_cycles == 1


def test_multi_controller_waits_for_this_periods_sample_as_the_single_one():
    """The multi-channel controller's feedback wait is the single-channel one's
    (phaser_ros.ros.feedback): this period's message already in -- no timeout; it comes
    during the wait -- taken; only the previous period's comes -- a timeout, and each
    channel with two consecutive real samples extrapolated one period (one whose last
    value was NaN keeps its last real one)."""
    pytest.importorskip("rclpy")
    import types

    from phaser_ros.nodes.multi_controller import MultiControllerNode

    period = 1_000_000
    boundary = 999_800_000  # deadline 1 s, phase 200 us (the fake's wall clock = loop clock)

    Sub = _FakeReader

    def sample(ns, values):
        return divmod(ns, 1_000_000_000) + (list(values),)

    def take(sub, extrapolate=False):
        import phaser_ros.nodes.multi_controller as mc

        n = 2
        c = types.SimpleNamespace(
            n=n, _disp_sub=sub, _wait_s=1e-4, _phase_s=2e-4, _period_ns=period,
            _extrapolate=extrapolate, _prev_pub_ns=0, _disp_ns=0,
            loops=types.SimpleNamespace(supervisors=[types.SimpleNamespace(stale=False)] * n),
            loop=types.SimpleNamespace(deadline=1.0), ch=[types.SimpleNamespace(
                bad_displacements=0) for _ in range(n)],
            _y=[0.0] * n, _y_t=[-math.inf] * n, _real=[(0.0, 0)] * n,
            _real_prev=[(0.0, 0)] * n, feedback_wait_timeouts=0, extrapolated_cycles=0)
        c._newest_ns = lambda: c._disp_ns
        c._on_displacement = types.MethodType(MultiControllerNode._on_displacement, c)
        wall = mc.wall_ns
        mc.wall_ns = lambda t: round(t * 1e9)  # the fake's clocks: wall = loop
        try:
            MultiControllerNode._take_displacement(c)
        finally:
            mc.wall_ns = wall
        return c

    this = sample(boundary + 5, (3.0, 30.0))
    last = sample(boundary - period + 5, (2.0, math.nan))
    before = sample(boundary - 2 * period + 5, (1.0, 10.0))
    c = take(Sub([this]))
    assert c._y == [3.0, 30.0] and c.feedback_wait_timeouts == 0
    c = take(Sub([last], [this]))
    assert c._y == [3.0, 30.0] and c.feedback_wait_timeouts == 0
    c = take(Sub([before], [last]))  # only the previous period's came, late
    assert c._y == [2.0, 10.0] and c.feedback_wait_timeouts == 1 and c.ch[1].bad_displacements
    c = take(Sub([before, last]), extrapolate=True)
    assert c._y == [3.0, 10.0] and c.extrapolated_cycles == 1  # channel 1: no consecutive pair


def test_controller_late_cycle_pairs_the_later_feedback_with_its_reference():
    """A cycle run a period late on the next period's displacement takes the next instant's
    reference (stamped setpoints), not its own instant's: no one-sample error step."""
    pytest.importorskip("rclpy")
    import types

    from phaser_ros.core.supervisor import ScheduledReference
    from phaser_ros.nodes.controller import ControllerNode

    period = 1_000_000
    deadline_s, phase_ns = 1.0, 200_000
    boundary = 1_000_000_000 - phase_ns

    def cycle_reference(disp_stamp_ns, phase_s=2e-4):
        sched = ScheduledReference(period)
        for k in range(-1, 4):  # the stream, stamped at each period's boundary
            sched.add(0.1 * k, boundary + k * period + 5_000, arrival_ns=boundary - 2 * period)
        c = types.SimpleNamespace(
            _sps_sub=types.SimpleNamespace(drain=lambda handle: 0), _on_setpoint_stamped=None,
            scheduled=sched,
            _wall_ns=lambda t: round(t * 1e9), loop=types.SimpleNamespace(deadline=deadline_s),
            _phase_s=phase_s, _phase_ns=phase_ns, _period_ns=period,
            _disp=(0.5, disp_stamp_ns, 0.0), setpoints_received=0, _r=math.nan, _r_t=0.0)
        ControllerNode._take_scheduled(c)
        return c._r

    assert cycle_reference(boundary + 40_000) == pytest.approx(0.0)  # on time: its own
    assert cycle_reference(boundary - period + 40_000) == pytest.approx(0.0)  # old sample
    assert cycle_reference(boundary + period + 40_000) == pytest.approx(0.1)  # one late
    assert cycle_reference(boundary + 2 * period + 40_000) == pytest.approx(0.2)
    # not aligned (phase_us -1): the cycle's own instant whatever the feedback
    assert cycle_reference(boundary + period + 40_000, phase_s=-1.0) == pytest.approx(0.0)


# ---------------------------------------------------------------- node builders
@pytest.mark.parametrize("action", ["hold", "trend"])
def test_actuator_applies_the_newest_command(action):
    """The actuator's newest command is kept once (in ``_cmds``, with the one before): the tick
    applies it, held or (its own command) on the trend path."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from msg_defs.msg import StampedScalar
    from phaser_ros.nodes.actuator import ActuatorNode
    from phaser_ros.ros.base import monotonic, wall_ns
    from phaser_ros.ros.stamps import set_stamp

    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = ActuatorNode(context=ctx, parameter_overrides=[
            Parameter("missing_command_action", value=action),
            Parameter("input_mode", value="executor")])
        node.loop.stop()  # the test runs the cycles
        stamp = wall_ns(node.loop.deadline) - 100_000  # sent during the tick's period
        for i, u in enumerate((0.25, 0.5)):
            msg = StampedScalar(value=u)
            set_stamp(msg.header, stamp - 100_000 * (1 - i))
            node._on_command(msg)
        node._cycle(monotonic())
        assert node.applied == 0.5
    finally:
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_build_controller_refuses_invalid_combinations():
    pytest.importorskip("rclpy")
    pytest.importorskip("msg_defs.msg")
    from phaser_ros.nodes.controller import PARAMETERS, build_controller

    base = {s.name: s.default for s in PARAMETERS}
    config, ctrl = build_controller(base)
    assert ctrl.mode == config.mode == base["mode"]
    for change, word in (({"band_hz": [5.0, 1.0]}, "band_hz"),
                         ({"safe_command": 99.0}, "safe_command"),
                         ({"setpoint_min": 9.0}, "setpoint_min"),
                         ({"table_angles_deg": [1.0]}, "table")):
        with pytest.raises(ValueError, match=word):
            build_controller({**base, **change})


def test_build_generator_matches_the_core_and_refuses_bad_plans():
    pytest.importorskip("rclpy")
    from phaser_ros.core.signals import SetpointGenerator
    from phaser_ros.nodes.setpoint import PARAMETERS, build_generator

    base = {s.name: s.default for s in PARAMETERS}
    g = build_generator({**base, "kind": "fig18"}, 1000.0)
    ref = SetpointGenerator("fig18", amplitudes=base["amplitudes"],
                            frequencies_hz=base["frequencies_hz"], periods_per_plateau=3,
                            fs_hz=1000.0)
    assert g.duration_s == ref.duration_s
    assert [g.value(k / 1000.0) for k in range(0, 5000, 97)] == \
        [ref.value(k / 1000.0) for k in range(0, 5000, 97)]
    with pytest.raises(ValueError):
        build_generator({**base, "kind": "fig18", "frequencies_hz": [1.0, 2.0]}, 1000.0)
    with pytest.raises(ValueError):
        build_generator({**base, "kind": "sine", "frequency_hz": 600.0}, 1000.0)


def test_actuator_command_queue_orders_replaces_refuses_and_takes_the_due_ones():
    """command_queue: commands wait in stamp order (one stamped as a queued one replaces it);
    a full queue refuses and counts; a tick takes those due at its deadline, the newest
    applied and the one before it as the previous; while commands wait over a period past
    the tick (ahead) the loop catches a stall up to the queue's depth, otherwise (a
    controller's stream, due at the next tick) it keeps the plain limit, 2."""
    pytest.importorskip("rclpy")
    import threading
    import types

    from phaser_ros.nodes.actuator import ActuatorNode

    warnings = []
    a = types.SimpleNamespace(
        _queue=[], _queue_lock=threading.Lock(), queue_full=0, _cmds=((0.5, 10), (0.0, 0)),
        params=types.SimpleNamespace(values={"command_queue": 3}), _period_ns=50,
        _ahead=False, _ahead_catch_up=3, loop=types.SimpleNamespace(max_catch_up=2),
        get_logger=lambda: types.SimpleNamespace(warning=warnings.append))
    enqueue = types.MethodType(ActuatorNode._enqueue, a)
    take = types.MethodType(ActuatorNode._take_due, a)
    assert enqueue(300, 3.0) and enqueue(100, 1.0) and enqueue(200, 2.0)
    assert a._queue == [(100, 1.0), (200, 2.0), (300, 3.0)]
    assert enqueue(200, 2.5) and a._queue[1] == (200, 2.5)  # same stamp: replaced
    assert not enqueue(400, 4.0) and a.queue_full == 1 and len(warnings) == 1  # full
    take(50)  # nothing due: the pair unchanged; 300 waits ahead
    assert a._cmds == ((0.5, 10), (0.0, 0))
    assert a._ahead and a.loop.max_catch_up == 3
    take(100)  # one due: the previous is the newest before
    assert a._cmds == ((1.0, 100), (0.5, 10)) and a._ahead
    take(350)  # two due at once (a late tick): the newest applied; nothing waits
    assert a._cmds == ((3.0, 300), (2.5, 200)) and a._queue == []
    assert not a._ahead and a.loop.max_catch_up == 2
    assert enqueue(390, 3.9)  # stamped for the next tick (a controller's): not ahead
    take(350)
    assert not a._ahead and a.loop.max_catch_up == 2 and a._queue == [(390, 3.9)]
    take(400)
    assert a._cmds == ((3.9, 390), (3.0, 300)) and a._queue == []
