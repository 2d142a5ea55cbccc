"""LoopSupervisor offline, case by case, on synthetic time (no ROS, no clock).

Each test states the rule it checks (module docstring of
:mod:`phaser_ros.core.supervisor`). ``Integrator`` is a deterministic
controller: ``step`` returns the command in force plus ``k (r - y)`` and
``reset(y, u)`` makes the command in force ``u`` -- so a bumpless resume is
visible as a first command equal to ``u + k (r - y)``, and a resume from a
stale state as anything else. One test uses the real core controller.
"""

from __future__ import annotations

import math

import pytest

from phaser_ros.core.supervisor import (LoopSupervisor, ScheduledReference,
                                        MissingCommandEstimator, command_for_tick,
                                        extrapolate_missing_sample)

DT = 1e-3  # cycle period (s)
TIMEOUT = 0.05
SAFE = 0.3
K = 0.5


class Integrator:
    def __init__(self, k: float = K, limit: float = math.inf, mode: str = "test") -> None:
        self.k, self.limit, self.mode = k, limit, mode
        self.u = 0.0
        self.saturated = False
        self.resets: list[tuple[float, float]] = []

    def reset(self, y: float, u: float) -> None:
        self.resets.append((y, u))
        self.u = u

    def step(self, r: float, y: float) -> float:
        u = self.u + self.k * (r - y)
        self.saturated = abs(u) > self.limit
        self.u = max(-self.limit, min(self.limit, u))
        return self.u


def _sup(ctrl=None, **kw) -> LoopSupervisor:
    args = dict(safe_command=SAFE, displacement_timeout_s=TIMEOUT, t_start=0.0)
    args.update(kw)
    return LoopSupervisor(ctrl or Integrator(), **args)


def _run(sup, t0, n, r=1.0, r_t=0.0, y=0.0, y_t=None):
    """n cycles from t0 with feedback arriving each cycle (y_t=None) or frozen at y_t."""
    out = []
    for i in range(n):
        t = t0 + i * DT
        out.append(sup.cycle(t, r, r_t, y, t if y_t is None else y_t))
    return out


def test_no_feedback_yet_commands_safe_then_resumes_bumplessly_from_it():
    ctrl = Integrator()
    sup = _sup(ctrl)
    assert sup.command == SAFE
    assert _run(sup, 0.0, 5, y_t=-math.inf) == [SAFE] * 5
    assert sup.stale and sup.stale_cycles == 5 and sup.stale_events == 0  # stale from start
    (u,) = _run(sup, 5 * DT, 1, r=1.0, y=0.2)
    assert ctrl.resets == [(0.2, SAFE)] and u == pytest.approx(SAFE + K * 0.8)
    assert not sup.stale


def test_stale_feedback_safe_counted_once_then_bumpless_resume():
    ctrl = Integrator()
    sup = _sup(ctrl)
    _run(sup, 0.0, 10, r=1.0, y=0.5)
    held = sup.command
    last_y_t = 9 * DT
    # feedback stops; after the timeout the command is safe, one event, many cycles
    us = _run(sup, 10 * DT, 100, r=1.0, y=0.5, y_t=last_y_t)
    k = next(i for i, u in enumerate(us) if u == SAFE)
    assert 10 * DT + k * DT - last_y_t > TIMEOUT  # not before the timeout
    assert all(u == SAFE for u in us[k:]) and sup.stale_events == 1
    assert all(u != SAFE for u in us[:k])
    assert held != SAFE
    n_resets = len(ctrl.resets)
    (u,) = _run(sup, 110 * DT, 1, r=1.0, y=0.9)
    assert ctrl.resets[n_resets:] == [(0.9, SAFE)] and u == pytest.approx(SAFE + K * 0.1)


def test_stale_feedback_held_for_the_grace_then_safe_and_episodes_reported():
    """stale_hold_s: a stale episode shorter than timeout + hold keeps the command in force
    (a stalled actuator resumes without a kick) and resumes bumplessly from it; a longer
    one (dead actuator) commands safe after timeout + hold. Each ended episode is queued
    with its length and whether it went safe; the start-up one is marked initial."""
    hold = 0.2
    ctrl = Integrator()
    sup = _sup(ctrl, stale_hold_s=hold)
    _run(sup, 0.0, 10, r=1.0, y=0.5)
    ((length, went_safe, initial, *_),) = sup.stale_ended  # start-up: safe, initial
    assert (length, went_safe, initial) == (0.0, True, True)
    sup.stale_ended.clear()
    held = sup.command
    assert held != SAFE
    last_y_t = 9 * DT
    # a 150 ms feedback gap (> timeout, < timeout + hold): the command is held throughout
    us = _run(sup, 10 * DT, 150, r=1.0, y=0.5, y_t=last_y_t)
    k0 = next(i for i in range(150) if 10 * DT + i * DT - last_y_t > TIMEOUT)
    held = us[k0 - 1]  # the last command before the feedback went stale
    assert us[k0:] == [held] * (150 - k0) and SAFE not in us
    assert sup.stale and sup.stale_events == 1 and sup.stale_safe_events == 0
    n_resets = len(ctrl.resets)
    (u,) = _run(sup, 160 * DT, 1, r=1.0, y=0.6)
    assert ctrl.resets[n_resets:] == [(0.6, held)] and u == pytest.approx(held + K * 0.4)
    ((length, went_safe, initial, *resume),) = sup.stale_ended
    assert resume == [0.6, held, 1.0, u]  # feedback, command in force, reference, first command
    assert not went_safe and not initial and TIMEOUT < length < TIMEOUT + hold
    sup.stale_ended.clear()
    # feedback gone for 0.5 s: held until timeout + hold, then safe; counted once
    last_y_t = 160 * DT
    us = _run(sup, 161 * DT, 500, r=1.0, y=0.6, y_t=last_y_t)
    k = us.index(SAFE)
    assert 161 * DT + k * DT - last_y_t > TIMEOUT + hold - 1e-9
    assert 161 * DT + (k - 1) * DT - last_y_t <= TIMEOUT + hold + 1e-9
    k0 = next(i for i in range(500) if 161 * DT + i * DT - last_y_t > TIMEOUT)
    assert k0 < k and all(x == us[k0 - 1] != SAFE for x in us[k0:k])  # held, then safe
    assert all(x == SAFE for x in us[k:])
    assert sup.stale_safe_events == 1 and sup.stale_events == 2
    _run(sup, 661 * DT, 1, r=1.0, y=0.6)
    ((length, went_safe, initial, *_),) = sup.stale_ended
    assert went_safe and not initial and length > TIMEOUT + hold


def test_self_stall_holds_for_one_cycle_instead_of_going_safe():
    sup = _sup()
    _run(sup, 0.0, 10, y=0.5)
    held = sup.command
    # the loop itself was frozen 0.3 s: the feedback looks 0.3 s old but is not judged yet
    u = sup.cycle(9 * DT + 0.3, 1.0, 0.0, 0.5, 9 * DT)
    assert u == held and sup.self_stalls == 1 and not sup.stale
    # next cycle, feedback still old: now it is stale
    assert sup.cycle(9 * DT + 0.301, 1.0, 0.0, 0.5, 9 * DT) == SAFE and sup.stale


def test_reference_timeout_counts_from_start_hold_or_safe_and_closes_bumplessly():
    ctrl = Integrator()
    sup = _sup(ctrl, reference_timeout_s=0.1, reference_action="hold")
    # no reference ever: fine until 0.1 s after t_start, then held (loop open)
    us = _run(sup, 0.0, 150, r=0.0, r_t=-math.inf, y=0.0)
    assert sup.reference_stale and not sup.closed and sup.reference_timeouts == 1
    k = next(i for i in range(150) if i * DT > 0.1)
    assert len(set(us[k:])) == 1  # held
    # a fresh reference closes the loop from the held command
    n = len(ctrl.resets)
    u = sup.cycle(0.15, 1.0, 0.15, 0.0, 0.15)
    assert ctrl.resets[n:] == [(0.0, us[-1])] and u == pytest.approx(us[-1] + K)
    assert sup.closed
    sup.configure(safe_command=SAFE, displacement_timeout_s=TIMEOUT, reference_timeout_s=0.1,
                  reference_action="safe")
    us = _run(sup, 0.151, 200, r=1.0, r_t=0.15, y=0.0)
    assert us[-1] == SAFE and sup.reference_timeouts == 2


def test_disabled_holds_and_enable_resumes_from_the_held_command():
    ctrl = Integrator()
    sup = _sup(ctrl, enabled=False)
    us = _run(sup, 0.0, 20, r=1.0, y=0.0)
    assert us[1:] == [us[1]] * 19 and us[1] == SAFE  # first fresh cycle: held safe, reset
    assert sup.enable(True).startswith("loop closed") and sup.enable(True) == "already enabled"
    n = len(ctrl.resets)
    (u,) = _run(sup, 20 * DT, 1, r=1.0, y=0.0)
    assert ctrl.resets[n:] == [(0.0, SAFE)] and u == pytest.approx(SAFE + K)
    assert sup.enable(False).startswith("loop opened")
    assert _run(sup, 21 * DT, 3, r=1.0, y=0.0) == [u] * 3


def test_swap_and_reset_request_reinitialize_bumplessly():
    a, b = Integrator(mode="a"), Integrator(k=2.0, mode="b")
    sup = _sup(a)
    _run(sup, 0.0, 10, r=1.0, y=0.5)
    u_in_force = sup.command
    sup.swap(b)
    u = sup.cycle(10 * DT, 1.0, 0.0, 0.5, 10 * DT)
    assert sup.controller is b and sup.swaps == 1
    assert b.resets == [(0.5, u_in_force)] and u == pytest.approx(u_in_force + 2.0 * 0.5)
    sup.request_reset()
    sup.cycle(11 * DT, 1.0, 0.0, 0.5, 11 * DT)
    assert len(b.resets) == 2


def test_saturated_cycles_counted():
    sup = _sup(Integrator(k=10.0, limit=1.0))
    _run(sup, 0.0, 10, r=1.0, y=0.0)
    assert sup.saturated_cycles >= 8


def test_real_controller_resumes_without_a_jump():
    """With the core's PhaserController: after stale feedback the first closed-loop command
    equals the safe command plus one step's worth of proportional action, not the
    integrator state accumulated before."""
    from phaser_ros.core.design import ControllerConfig, make_controller

    ctrl = make_controller(ControllerConfig(mode="gain_only", rate_hz=1000.0, loop_gain=0.2,
                                            integral_hz=20.0, integral_leak_hz=0.0,
                                            feedforward_gain=0.0))
    sup = _sup(ctrl)
    _run(sup, 0.0, 500, r=1.0, y=0.0)  # error integrates far away from SAFE
    assert abs(sup.command - SAFE) > 0.2
    _run(sup, 0.5, 100, r=1.0, y=0.0, y_t=0.499)  # stale: safe
    assert sup.command == SAFE
    (u,) = _run(sup, 0.6, 1, r=0.0, y=0.0)  # zero error at resume: stays at SAFE
    assert u == pytest.approx(SAFE, abs=1e-9)


@pytest.mark.parametrize("kw,match", [
    (dict(displacement_timeout_s=0.0), "displacement_timeout_s"),
    (dict(displacement_timeout_s=math.nan), "displacement_timeout_s"),
    (dict(reference_timeout_s=-1.0), "reference_timeout_s"),
    (dict(reference_action="drop"), "reference_action"),
    (dict(safe_command=math.inf), "safe_command"),
    (dict(t_start=math.nan), "t_start"),
    (dict(stale_hold_s=-0.1), "stale_hold_s"),
    (dict(stale_hold_s=math.inf), "stale_hold_s"),
])
def test_invalid_settings_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        _sup(**kw)


def test_missing_sample_extrapolated_one_period_from_the_two_periods_before_only():
    """The missing sample of the period starting at ``b`` is ``2 y1 - y0`` when the last
    two samples are the two periods just before (stamps jittered within the period);
    else None: never more than one period ahead, never from a gap."""
    P = 1_000_000  # 1 kHz in ns
    b = 10 * P
    assert extrapolate_missing_sample(1.2, b - P + 150_000, 1.0, b - 2 * P + 90_000, b, P) \
        == pytest.approx(1.4)
    # the newest is two periods old (two timeouts in a row): no estimate
    assert extrapolate_missing_sample(1.2, b - 2 * P + 150_000, 1.0, b - 3 * P, b, P) is None
    # a gap between the two (a lost sample): no estimate
    assert extrapolate_missing_sample(1.2, b - P + 150_000, 1.0, b - 3 * P + 150_000, b, P) \
        is None
    # the newest is this period's already, or there is no older one
    assert extrapolate_missing_sample(1.2, b + 10, 1.0, b - P, b, P) is None
    assert extrapolate_missing_sample(1.2, b - P + 150_000, 0.0, 0, b, P) is None
    with pytest.raises(ValueError, match="period_ns"):
        extrapolate_missing_sample(1.0, 1, 1.0, 1, 2, 0)


# ------------------------------------------------------------ ScheduledReference
P = 1_000_000  # 1 ms in ns


def test_scheduled_reference_takes_each_sample_at_its_period():
    """A stream stamped two periods ahead: cycle k takes exactly sample k, none early."""
    q = ScheduledReference(P)
    taken = []
    for k in range(10):
        q.add(float(k + 2), (k + 2) * P, arrival_ns=k * P + 300_000)  # sent 2 periods ahead
        taken.append(q.take(k * P + 200_000))  # the cycle's deadline, phase 200 us
    assert taken == [None, None] + [float(k) for k in range(2, 10)]
    assert q.pending == 2 and q.taken == 8 and q.refused == 0 and q.passed_over == 0


def test_scheduled_reference_late_samples_apply_at_once_newest_wins():
    q = ScheduledReference(P)
    assert q.add(1.0, 5 * P, 9 * P) and q.add(2.0, 6 * P, 9 * P)  # both stamped in the past
    assert q.take(9 * P) == 2.0 and q.passed_over == 1
    assert q.take(10 * P) is None  # nothing new: the caller keeps the reference in force


def test_scheduled_reference_refusals_are_counted():
    q = ScheduledReference(P, max_ahead_ns=100 * P, max_pending=3)
    q.add(1.0, 2 * P, 0)
    assert q.take(2 * P) == 1.0
    assert not q.add(9.0, 2 * P, 3 * P) and q.superseded == 1  # no newer than one taken
    assert not q.add(9.0, 1 * P, 3 * P) and q.superseded == 2  # out of order
    assert not q.add(9.0, 200 * P, 3 * P) and q.too_far_ahead == 1
    assert all(q.add(float(i), (10 + i) * P, 3 * P) for i in range(3))
    assert q.add(5.0, 11 * P, 3 * P)  # a repeat of a pending instant replaces it
    assert not q.add(9.0, 20 * P, 3 * P) and q.overflow == 1
    assert q.refused == 4 and q.pending == 3
    assert q.take(11 * P) == 5.0 and q.take(12 * P) == 2.0
    q.add(7.0, 30 * P, 12 * P)
    q.clear()
    assert q.pending == 0 and q.take(40 * P) is None and q.refused == 4


def test_scheduled_reference_tolerance_is_half_a_period():
    q = ScheduledReference(P)
    q.add(1.0, 10 * P, 0)
    assert q.take(10 * P - P // 2 - 1) is None
    assert q.take(10 * P - P // 2) == 1.0


@pytest.mark.parametrize("kw", [dict(period_ns=0), dict(period_ns=1.5e6),
                                dict(period_ns=P, max_ahead_ns=0),
                                dict(period_ns=P, max_pending=0)])
def test_scheduled_reference_invalid_settings_refused(kw):
    with pytest.raises(ValueError):
        ScheduledReference(**kw)


# ------------------------------------------------------- MissingCommandEstimator
def _feed(est, values, b0=10 * P, jitter=(150_000, 420_000, 260_000)):
    """Real commands of consecutive periods, each on time for its tick; the boundary of the
    tick after the last one."""
    for i, v in enumerate(values):
        b = b0 + i * P
        assert est.command(v, b + jitter[i % len(jitter)], b) == v  # on time: as it is
    return b0 + len(values) * P, b0 + (len(values) - 1) * P + jitter[(len(values) - 1)
                                                                      % len(jitter)]


def test_missing_command_moves_on_by_the_smaller_of_last_and_mean_step_bounded():
    est = MissingCommandEstimator(P, trend_periods=5, max_periods=3)
    ramp = [0.10 + 0.02 * i for i in range(6)]  # a steady trend of 0.02 per period
    b, ns = _feed(est, ramp)
    u1 = ramp[-1]
    assert est.command(u1, ns, b) == pytest.approx(u1 + 0.02)  # one period missing
    assert est.command(u1, ns, b + P) == pytest.approx(u1 + 0.04)  # two
    assert est.command(u1, ns, b + 3 * P) == pytest.approx(u1 + 0.06)  # capped at 3
    assert (est.missing, est.estimated) == (3, 3)
    # the late command arrives (stamped in its period): it is the newest real one
    late = u1 + 0.02
    assert est.command(late, ns + P, b + 4 * P) == pytest.approx(late + 3 * 0.02)
    # a command that accelerates: the mean step (smaller) bounds the estimate
    est2 = MissingCommandEstimator(P)
    acc = [0.0, 0.0, 0.0, 0.0, 0.01, 0.06]  # last step 0.05, mean 0.012
    b, ns = _feed(est2, acc)
    assert est2.command(0.06, ns, b) == pytest.approx(0.06 + 0.012)
    # decelerating: the last step (smaller) bounds it
    est3 = MissingCommandEstimator(P)
    dec = [0.0, -0.05, -0.09, -0.12, -0.14, -0.145]  # last -0.005, mean -0.029
    b, ns = _feed(est3, dec)
    assert est3.command(-0.145, ns, b) == pytest.approx(-0.15)


def test_missing_command_held_when_ringing_reversing_gapped_or_short_history():
    est = MissingCommandEstimator(P)
    b, ns = _feed(est, [0.0, 0.02, 0.04, 0.06, 0.08, 0.07])  # a reversal: signs differ
    assert est.command(0.07, ns, b) == 0.07
    est = MissingCommandEstimator(P)
    b, ns = _feed(est, [0.0, 0.03, -0.01, 0.02, -0.02, -0.005])  # ringing: +0.015, -0.001
    assert est.command(-0.005, ns, b) == -0.005
    est = MissingCommandEstimator(P)
    b, ns = _feed(est, [0.0, 0.03, -0.01, 0.02, -0.02, 0.01])  # ringing on a slow trend
    assert est.command(0.01, ns, b) == pytest.approx(0.01 + 0.002)  # the mean: 0.002
    est = MissingCommandEstimator(P)
    b, ns = _feed(est, [0.1, 0.2, 0.3])  # too short a history
    assert est.command(0.3, ns, b) == 0.3
    # a gap in the history (a period without a command): steps per period
    est = MissingCommandEstimator(P)
    for i, v in enumerate([0.1, 0.2, 0.3, 0.4, 0.5, 0.7]):
        bi = 10 * P + i * P + (P if i == 5 else 0)  # the last a period later
        est.command(v, bi + 200_000, bi)
    assert est.command(0.7, bi + 200_000, bi + P) == pytest.approx(0.7 + 0.1)  # min(0.1, 0.1)
    # commands spanning more than twice trend_periods: held
    est = MissingCommandEstimator(P)
    for i, v in enumerate([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]):
        bi = 10 * P + i * P + (6 * P if i == 5 else 0)
        est.command(v, bi + 200_000, bi)
    assert est.command(0.6, bi + 200_000, bi + P) == 0.6
    assert est.estimated == 0
    # this tick's own command: always as it is, also beyond the bounds
    est = MissingCommandEstimator(P, lo=-1.0, hi=1.0)
    b, ns = _feed(est, [0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
    assert est.command(1.0, ns, b) == 1.0  # the estimate stays within [lo, hi]
    assert est.command(7.0, b + 100, b) == 7.0  # this tick's, beyond hi: as it is
    assert est.command(7.0, b + 100, b + P) == 7.0  # missing: no further beyond hi
    est.reset()
    assert est.command(7.0, b + 100, b + 2 * P) == 7.0


def test_missing_command_late_stream_held_after_max_periods():
    """Every command a period late: estimated for max_periods ticks, then held as it is
    until a tick gets its own command again."""
    est = MissingCommandEstimator(P, max_periods=2)
    b, ns = _feed(est, [0.01 * i for i in range(6)])
    got = []
    for i in range(5):  # each tick, the previous tick's command arrives, late
        v = 0.05 + 0.01 * (i + 1)
        got.append(est.command(v, ns + (i + 1) * P, b + (i + 1) * P))
    assert got[:2] == [pytest.approx(0.07), pytest.approx(0.08)]
    assert got[2:] == [pytest.approx(0.08), pytest.approx(0.09), pytest.approx(0.10)]
    assert est.command(0.2, b + 6 * P + 10, b + 6 * P) == 0.2  # on time again
    assert est._late == 0


def test_a_late_tick_does_not_apply_a_later_ticks_command():
    d = 20 * P  # the tick's deadline (wall)
    assert command_for_tick((0.5, d - 300_000), (0.4, d - P - 300_000), d) == (0.5, d - 300_000)
    # the newest was sent after the deadline (the tick runs late): the one before it
    assert command_for_tick((0.6, d + 800_000), (0.5, d - 300_000), d) == (0.5, d - 300_000)
    # nothing older (none, or also later): the newest, as before
    assert command_for_tick((0.6, d + 800_000), (0.0, 0), d) == (0.6, d + 800_000)
    assert command_for_tick((0.7, d + 1_800_000), (0.6, d + 800_000), d) == (0.7, d + 1_800_000)


def test_missing_command_estimator_rejects_bad_settings():
    for kw, match in ((dict(period_ns=0), "period_ns"), (dict(period_ns=P, trend_periods=0),
                                                          "trend_periods"),
                      (dict(period_ns=P, max_periods=0), "max_periods"),
                      (dict(period_ns=P, lo=1.0, hi=0.0), "lo")):
        with pytest.raises(ValueError, match=match):
            MissingCommandEstimator(**kw)


def test_reference_instant_follows_a_later_periods_feedback():
    from phaser_ros.core.supervisor import reference_instant_ns

    period, boundary = 1_000_000, 10_000_000_000
    deadline = boundary + 200_000  # phase 200 us
    # this period's sample (stamped after the boundary), an older one: the cycle's own instant
    assert reference_instant_ns(deadline, boundary, boundary + 40_000, period) == deadline
    assert reference_instant_ns(deadline, boundary, boundary - 960_000, period) == deadline
    assert reference_instant_ns(deadline, boundary, 0, period) == deadline  # none yet
    # a cycle a period late ran on the next period's sample: the next instant's reference
    assert reference_instant_ns(deadline, boundary, boundary + period + 40_000, period) \
        == deadline + period
    assert reference_instant_ns(deadline, boundary, boundary + 3 * period, period) \
        == deadline + 3 * period
    # further ahead is a clock, not a late cycle: no shift
    assert reference_instant_ns(deadline, boundary, boundary + 4 * period, period) == deadline
    with pytest.raises(ValueError, match="period_ns"):
        reference_instant_ns(deadline, boundary, boundary, 0)
