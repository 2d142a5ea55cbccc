"""Closed loop over real DDS: actuator + controller (+ monitor) in child processes.

Properties checked
------------------
* with the shipped defaults (:mod:`phaser_ros.ros.defaults`, no hand patch)
  the loop tracks a constant setpoint and a step to another one: the
  displacement settles within 1 % of the setpoint range (0.06 output units)
  of each setpoint, within 20 s of wall time (real time, shared machine);
* enable/disable is bumpless: while disabled the command is held exactly at
  its last value; re-enabling with the reference at the output changes the
  command by less than 0.02 input units on the first closed-loop cycle, and
  the output stays within 0.06 of the setpoint;
* ``setpoint_stamped``: a sample stamped ahead is taken by the first cycle
  due at its instant (never by a cycle stamped more than half a period
  before it), samples in stamp order; one no newer than the last taken, or
  more than 1 s ahead, is refused and counted in ``rejected_setpoints``;
* the controller publishes its cycle statistics (cycle counter increasing,
  period, compute time) and its /diagnostics statuses are named
  ``"controller: <check>"``.
"""

from __future__ import annotations

import math
import time

import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402

from msg_defs.msg import ControllerState, StampedScalar  # noqa: E402
from phaser_ros.ros.qos import (CONTROL_QOS, SETPOINT_QOS, SETPOINT_STREAM_QOS,  # noqa: E402
                                STATE_QOS)
from phaser_ros.ros.stamps import set_stamp, stamp_to_ns  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402

START_S = 90.0  # node start-up on a loaded 2-core machine (imports, discovery)
SETTLE_S = 20.0
TOL = 0.06


@pytest.fixture
def probe():
    p = RosProbe("test_loop_probe")
    yield p
    p.close()


def _settled(states, target: float, n: int = 100) -> bool:
    tail = states.items[-n:]
    return len(tail) == n and all(abs(s.feedback - target) < TOL and s.reference == target
                                  for s in tail)


def _publish_until_seen(probe, pub, states, value: float) -> None:
    """Publish ``value`` on setpoint until the controller's reference shows it."""
    msg = Float64(data=value)

    def seen():
        pub.publish(msg)
        last = states.last
        return last is not None and last.reference == value

    probe.wait_for(seen, 10.0, f"the controller to take setpoint {value}")


@pytest.mark.parametrize("inputs", [
    {"input_mode": "loop"},  # the default: the loop thread takes its inputs
    {"input_mode": "executor", "phase_us": 600.0},
], ids=["inputs-taken-by-loop", "inputs-by-executor"])
def test_closed_loop_tracks_setpoint_and_steps(spawn_node, probe, inputs):
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    diags = probe.diagnostics()
    pub = probe.publisher(Float64, "setpoint", SETPOINT_QOS)
    spawn_node("actuator")
    ctl = spawn_node("controller", params=dict(inputs))
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    probe.wait_for(lambda: len(states) > 0, START_S, "controller_state")

    for target in (1.0, -2.0):
        _publish_until_seen(probe, pub, states, target)
        probe.wait_for(lambda: _settled(states, target), SETTLE_S,
                       f"displacement within {TOL} of {target}")
    last = states.last
    assert last.enabled and last.mode == "variable"
    assert math.isfinite(last.output) and not last.saturated
    cycles = [s.cycle for s in states.items]
    assert all(b > a for a, b in zip(cycles, cycles[1:])), "cycle counter must increase"
    assert last.cycle_period_us > 0 and last.compute_time_us > 0
    assert last.rejected_setpoints == 0
    _check_stamped_setpoints(probe, states)

    probe.wait_for(lambda: diags.value("controller: loop timing", "Actual frequency (Hz)")
                   is not None, 10.0, "a controller rate report")
    names = set(diags.latest)
    for check in ("loop timing", "feedback", "setpoint", "output", "mode"):
        assert f"controller: {check}" in names
    probe.wait_for(lambda: diags.level("controller: feedback") == "OK", 10.0,
                   "feedback OK in the controller's diagnostics")
    assert float(diags.value("controller: loop timing", "Actual frequency (Hz)")) > 100.0
    assert diags.value("controller: loop timing", "Input mode") == inputs["input_mode"]
    for key in ("Period error p50 (us)", "Period error p99 (us)", "Period error max (us)"):
        assert float(diags.value("controller: loop timing", key)) >= 0.0
    # the loop thread's scheduling is logged: SCHED_FIFO 50 by default, granted or (without
    # the privilege) refused with normal scheduling
    ctl.stop()
    out = ctl.output()
    assert "loop thread scheduling: SCHED_FIFO priority 50" in out, out[-2000:]
    assert "period error |T - T0| p50" in out


def _check_stamped_setpoints(probe, states) -> None:
    """setpoint_stamped samples taken at their instants, in order; bad ones refused."""
    pub = probe.publisher(StampedScalar, "setpoint_stamped", SETPOINT_STREAM_QOS)
    # best effort: a sample written before this writer has matched the controller's reader is
    # lost (a run saw the first of the two never taken: "1 stamped taken, 0 passed over")
    probe.wait_for(lambda: pub.get_subscription_count() > 0, 20.0,
                   "setpoint_stamped matched by the controller")
    half_period_ns = 500_000  # the controller's 1 kHz
    t0 = time.time_ns()
    plan = [(0.5, t0 + 300_000_000), (1.5, t0 + 600_000_000)]
    for value, at in plan:
        msg = StampedScalar(value=value)
        set_stamp(msg.header, at)
        pub.publish(msg)
    probe.wait_for(lambda: states.last.reference == 1.5, 20.0, "the second stamped setpoint")
    seen = [(s.reference, stamp_to_ns(s.header.stamp)) for s in states.items
            if stamp_to_ns(s.header.stamp) >= t0]
    for value, at in plan:
        first = next(ns for r, ns in seen if r == value)
        assert first >= at - half_period_ns, f"{value} taken {(at - first) / 1e6:.3f} ms early"
    refs = [r for r, _ in seen]
    assert refs.index(0.5) < refs.index(1.5) and 0.5 not in refs[refs.index(1.5):]
    n0 = states.last.rejected_setpoints
    for value, at in ((3.0, plan[1][1]), (3.0, time.time_ns() + 5_000_000_000)):
        msg = StampedScalar(value=value)  # no newer than the last taken; 5 s ahead
        set_stamp(msg.header, at)
        pub.publish(msg)
    probe.wait_for(lambda: states.last.rejected_setpoints == n0 + 2, 10.0,
                   "two stamped setpoints refused")
    assert states.last.reference == 1.5


@pytest.mark.parametrize("mode", [
    "fixed",
    "variable",
])
def test_enable_disable_is_bumpless(spawn_node, probe, mode):
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    commands = probe.record(StampedScalar, "command", CONTROL_QOS, transform=lambda m: m.value)
    pub = probe.publisher(Float64, "setpoint", SETPOINT_QOS)
    spawn_node("actuator")
    spawn_node("controller", params={"mode": mode})
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    probe.wait_for(lambda: len(states) > 0, START_S, "controller_state")
    _publish_until_seen(probe, pub, states, 1.5)
    probe.wait_for(lambda: _settled(states, 1.5), SETTLE_S, "settling at 1.5")

    ok, msg = probe.client.set_bool("/controller/enable", False)
    assert ok, msg
    probe.wait_for(lambda: not states.last.enabled, 5.0, "enabled=false in controller_state")
    n0 = len(states)
    probe.wait_for(lambda: len(states) >= n0 + 300, 10.0, "300 cycles while disabled")
    held = [s.output for s in states.items[n0:] if not s.enabled]
    assert len(held) >= 300
    assert len(set(held)) == 1, "disabled: the command must be held exactly"
    u_held = held[0]

    n1 = len(states)
    ok, msg = probe.client.set_bool("/controller/enable", True)
    assert ok, msg
    probe.wait_for(lambda: any(s.enabled for s in states.items[n1:]), 5.0, "enabled again")
    probe.wait_for(lambda: len(states) >= n1 + 500, 10.0, "500 cycles after enabling")
    after = states.items[n1:]
    k = next(i for i, s in enumerate(after) if s.enabled)
    first = after[k]
    assert abs(first.output - u_held) < 0.02, (first.output, u_held)
    steps = [abs(b.output - a.output) for a, b in zip(after[k:], after[k + 1:])]
    assert max(steps) < 0.02, max(steps)
    assert all(abs(s.feedback - 1.5) < TOL for s in after[k:])
    assert all(math.isfinite(u) for u in commands.items)


def test_feedback_wait_beyond_the_period_is_refused_at_start(spawn_node):
    """phase_us + feedback_wait_us must leave the cycle time to compute and publish."""
    ctl = spawn_node("controller", params={"phase_us": 300.0, "feedback_wait_us": 800.0})
    ctl.proc.wait(timeout=START_S)
    assert ctl.proc.returncode == 2
    assert "feedback_wait_us" in ctl.output() and "below the period" in ctl.output()
