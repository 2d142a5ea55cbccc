"""``phaser-ros bench loop``: a short smoke run over real DDS, and its helpers.

No timing assertions: the figures depend on the machine and its load. The
smoke run checks that both phases ran, the JSON has the documented keys and
the values are physically sane (finite, non-negative, ordered percentiles).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest

from conftest import REPO, ros_env

from phaser_ros.apps.bench.loop import (RESULT_KEYS, analyse, cpu_seconds, period_figures,
                                        thread_cpu_seconds)


def test_period_figures_are_absolute_error_percentiles():
    """p50/p99/max of |error|; NaN (the first cycle has no period) is ignored."""
    fig = period_figures([math.nan, -3.0, 1.0, 2.0, -10.0])
    assert fig["n"] == 4
    assert fig["max"] == 10.0
    assert fig["p50"] == pytest.approx(2.5)
    assert fig["p50"] <= fig["p99"] <= fig["max"]
    assert math.isnan(period_figures([math.nan])["p50"])


def test_analyse_counts_cycles_without_latency_apart():
    """A cycle on stale feedback (NaN latency: no displacement sample yet) is counted, and
    neither in the latency percentiles nor in their cross-check."""
    t0 = 1_000_000_000_000
    states, disps = [], [(t0, t0, 0.0)]  # the plant at rest: a sample of value 0.0
    for i in range(100):
        stamp = t0 + i * 1_000_000
        fresh = i >= 20  # the first 20 cycles ran before their first sample
        y = 0.001 * i if fresh else 0.0
        if fresh:
            disps.append((stamp - 250_000, stamp - 300_000, y))
        states.append((i * 1e-3, i, stamp, 1.0, 10.0, 0, 300.0 if fresh else math.nan, y))
    fig = analyse(states, disps, 1000.0)
    assert fig["latency_missing"] == 20
    assert fig["latency_p50_us"] == fig["latency_p99_us"] == fig["latency_max_us"] == 300.0
    assert fig["latency_xcheck_matched"] == 80
    assert fig["latency_xcheck_p99_us"] == pytest.approx(300.0)


def _burn_cpu(seconds: float) -> None:
    """Spin until this process has used ``seconds`` more user CPU time (CPU time, not wall:
    the same work whatever the load)."""
    t_end = os.times().user + seconds
    x = 0
    while os.times().user < t_end:
        x += 1


def test_cpu_seconds_counts_this_process():
    """utime + stime from /proc equal the kernel's own count for this process (``os.times``,
    the times(2) call) within 2 clock ticks, and grow by the CPU time burnt between two reads;
    the per-thread times sum to the process's within one tick per thread."""
    tick = 1.0 / os.sysconf("SC_CLK_TCK")
    c0 = cpu_seconds(os.getpid(), children=False)
    t0 = os.times()
    assert c0 == pytest.approx(t0.user + t0.system, abs=2 * tick)
    _burn_cpu(0.2)
    c1 = cpu_seconds(os.getpid(), children=False)
    t1 = os.times()
    assert c1 == pytest.approx(t1.user + t1.system, abs=2 * tick)
    assert c1 - c0 >= 0.2 - 2 * tick, (c0, c1)
    threads = thread_cpu_seconds(os.getpid())
    assert threads and all(v >= 0.0 for v in threads.values())
    # threads that ended are counted in the process's total, not in any thread: the sum is <=
    assert sum(threads.values()) <= cpu_seconds(os.getpid(), children=False) + len(threads) * tick
    main = [v for k, v in threads.items() if k.endswith(f"/{os.getpid()}")]
    assert main and main[0] >= c1 - c0 - 2 * tick  # the main thread burnt it


def test_cpu_seconds_adds_the_live_children():
    """With ``children``, a child process's CPU time is added to its parent's."""
    child = subprocess.Popen(
        [sys.executable, "-c",
         "import os, sys, time\n"
         "t_end = os.times().user + 0.3\n"
         "while os.times().user < t_end: pass\n"
         "print('burnt', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "burnt"
        tick = 1.0 / os.sysconf("SC_CLK_TCK")
        own = cpu_seconds(os.getpid(), children=False)
        child_only = cpu_seconds(child.pid, children=False)
        assert child_only >= 0.3 - 2 * tick
        both = cpu_seconds(os.getpid(), children=True)
        assert both - own >= child_only - 2 * tick, (own, child_only, both)
    finally:
        child.kill()
        child.wait()


@pytest.mark.timeout(240)
def test_bench_loop_smoke(tmp_path, ros_domain_id):
    """bench/loop.py --seconds 2 runs both phases and writes ours/baseline with every key."""
    out = tmp_path / "loop.json"
    cmd = [sys.executable, str(REPO / "bench" / "loop.py"), "--seconds", "2", "--warmup-s", "0.5",
           "--json", str(out), "--domain-id", str(ros_domain_id),
           "--log-dir", str(tmp_path / "logs")]
    proc = subprocess.run(cmd, env=ros_env(), capture_output=True, text=True, timeout=220)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "ours/baseline" in proc.stdout
    data = json.loads(out.read_text())
    for phase in ("ours", "baseline"):
        fig = data[phase]
        assert set(fig) == set(RESULT_KEYS), fig
        assert fig["rate_hz"] == 1000.0
        assert fig["achieved_hz"] > 0 and math.isfinite(fig["achieved_hz"])
        assert isinstance(fig["overruns"], int) and fig["overruns"] >= 0
        assert 0.0 <= fig["period_err_p50_us"] <= fig["period_err_p99_us"] <= fig["period_err_max_us"]
        # the command answers an earlier displacement sample: latency is positive
        assert 0.0 < fig["latency_p50_us"] <= fig["latency_p99_us"]
        assert 0.0 < fig["cpu_percent"] < 100.0 * (os.cpu_count() or 1)
        details = data["details"][phase]
        assert details["states_received"] > 0
    assert {"nproc", "cpu_model", "kernel"} <= set(data["machine"])
    assert len(data["targets"]) == 5
    bare = data["bare_loop"]  # the CPU floor, measured after both phases
    assert bare["cycles"] > 0 and 0.0 < bare["cpu_percent"] < 100.0, bare
    assert "floor     bare FixedRateLoop" in proc.stdout


def test_bare_loop_line_reports_the_floor_or_the_error():
    from phaser_ros.apps.bench.loop import bare_loop_line

    line = bare_loop_line({"cpu_percent": 5.06, "cycles": 10000, "seconds": 10.0,
                           "scheduling": "x"})
    assert "5.1 %" in line and "10 s" in line
    assert bare_loop_line({"error": "the bare loop gave no result (x)"}).endswith("(x)")


def test_combine_phases_takes_medians_and_keeps_each_repeat():
    from phaser_ros.apps.bench.loop import RESULT_KEYS, Phase, combine_phases

    def phase(cpu, overruns, p99):
        ph = Phase("ours", cpu_percent={"controller": cpu, "actuator": 15.0})
        ph.figures = {"cpu_percent": cpu, "overruns": overruns, "period_err_p99_us": p99,
                      "latency_p50_us": math.nan, "controller_threads_cpu_percent": {"t": cpu},
                      "exit_code": 0}
        ph.summary_lines = [f"cpu {cpu}"]
        return ph

    one = phase(20.0, 1, 100.0)
    assert combine_phases([one]) is one
    c = combine_phases([phase(24.8, 28, 147.6), phase(18.7, 0, 59.6), phase(22.6, 3, 129.8)])
    assert c.figures["cpu_percent"] == 22.6 and c.figures["period_err_p99_us"] == 129.8
    assert c.figures["overruns"] == 3 and isinstance(c.figures["overruns"], int)
    assert math.isnan(c.figures["latency_p50_us"])
    assert c.figures["controller_threads_cpu_percent"] == {"t": 22.6}  # the median repeat's
    assert c.summary_lines == ["cpu 22.6"] and c.cpu_percent["controller"] == 22.6
    assert [r["cpu_percent"] for r in c.figures["per_repeat"]] == [24.8, 18.7, 22.6]
    assert set(c.figures["per_repeat"][0]) == set(RESULT_KEYS)
    # an even count: the mean of the middle two for measures, the lower one for counts
    c2 = combine_phases([phase(20.0, 2, 100.0), phase(22.0, 5, 120.0)])
    assert c2.figures["cpu_percent"] == 21.0 and c2.figures["overruns"] == 2


def test_host_steal_seconds_is_a_count_or_nan():
    from phaser_ros.apps.bench.loop import host_steal_seconds

    v = host_steal_seconds()
    assert math.isnan(v) or v >= 0.0
