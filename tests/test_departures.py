"""Margin windows estimated through departures of the applied input (core/departures.py).

Offline, on the reduced piezo plan at 250 Hz that ``tests/test_identify.py``
runs over ROS: one late command in a margin window -- the excitation paused
a tick (identify's reply protocol) or the actuator's own estimate in its
place -- is estimated through where the window has 4 or more samples per
period, and refused (played again) nearer Nyquist or where the input in the
span is unknown.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from phaser_ros.apps import identify as I
from phaser_ros.core import actuator_id as A
from phaser_ros.core import departures as D
from phaser_ros.core.transducer import make_transducer

RATE_250 = ["--rate-hz", "250", "--amplitudes", "0.5", "2.0", "3.5", "--frequencies", "1", "2",
            "4", "--band-hz", "1", "4", "--margin-amplitudes", "2", "5", "--margin-frequencies",
            "20", "40", "60", "80", "100", "120"]


@pytest.fixture(scope="module")
def plan():
    args = I._parser().parse_args(["--offline", "piezo", *RATE_250])
    return I._build_plan(args, "piezo", None)


@pytest.fixture(scope="module")
def clean(plan):
    rec = D.simulate_late_commands(plan, set(), make_transducer("piezo", fs_hz=plan.fs_hz))
    return _cells(A.analyse(rec, plan))


def _cells(ident):
    return {A._margin_key(r.segment): r for r in ident.results
            if r.segment.kind == "margin" and r.used}


def _late_in(plan, key):
    seg = next(s for s in plan.of_kind("margin") if A._margin_key(s) == key)
    a, b = seg.window_s
    return {int(round(0.5 * (a + b) * plan.fs_hz))}


def test_the_echoed_clean_run_is_the_offline_run(plan, clean):
    """With the echo and no departure nothing is corrected: the cells are the offline lock-in."""
    off = _cells(A.analyse(A.simulate_plan(make_transducer("piezo", fs_hz=plan.fs_hz), plan),
                           plan))
    for key, r in clean.items():
        assert r.corrected == 0 and r.disturbed == 0
        # (the ROS record's times are integer nanoseconds: equal to 1e-9)
        assert r.gain == pytest.approx(off[key].gain, rel=1e-9)
        assert r.phase_deg == pytest.approx(off[key].phase_deg, abs=1e-7)


@pytest.mark.parametrize("protocol", ["trend"])
@pytest.mark.parametrize("key", [(2.0, 40.0), (5.0, 20.0), (5.0, 40.0)])
def test_a_late_command_in_a_margin_window_is_estimated_through(plan, clean, protocol, key):
    """Neither refused nor played again; the cell within 0.5 % and 0.6 deg of the clean run
    (the plain lock-in of the same data: several percent and degrees off)."""
    rec = D.simulate_late_commands(plan, _late_in(plan, key),
                                   make_transducer("piezo", fs_hz=plan.fs_hz), protocol)
    assert rec.stats["departures"] >= 1
    ident = A.analyse(rec, plan)
    got = _cells(ident)
    r, r0 = got[key], clean[key]
    assert r.disturbed == 0 and r.corrected >= 1 and 0.0 < r.correction <= D.MAX_CORRECTION
    assert r.gain == pytest.approx(r0.gain, rel=5e-3)
    assert r.phase_deg == pytest.approx(r0.phase_deg, abs=0.6)
    later = [x for k, x in got.items() if k[0] == key[0] and k[1] > key[1]]
    if protocol == "reply":
        # a hold (the excitation paused) applies no new value: the memory is as planned
        assert A.margin_runs_to_remeasure(rec, plan) == []
        checks = A.check(ident, max_phase_std_deg=1.0)
        assert not any(p.startswith("margin runs off the plan") for p in checks["problems"])
        assert all(x.disturbed == 0 for x in later)
    else:
        # an estimate is a value the plan did not have: it can change the memory of the run's
        # later segments under 8 samples per period, which are then played again
        assert r.memory is not None
        if r.memory and not A._wipes(r.segment, plan.fs_hz):
            assert all(x.disturbed >= 1 for x in later)
    if A._wipes(r.segment, plan.fs_hz):
        return  # 8+ samples per period: judged by lost or held samples, with or without
    # without the echo the same record is judged as before: refused
    bare = dataclasses.replace(rec, plant_u=np.zeros(0), plant_y=np.zeros(0),
                               plant_tau=np.zeros(0), plant_cycle=np.zeros(0, dtype=np.int64))
    assert _cells(A.analyse(bare, plan))[key].disturbed >= 1


@pytest.mark.parametrize("key", [(2.0, 80.0), (5.0, 120.0)])
def test_near_nyquist_a_departure_is_played_again(plan, key):
    """At 3.1 and 2.1 samples per period the linear model of the departure's response is not
    enough (offline 9-70 % off): refused, and the run played again from its lead-in."""
    rec = D.simulate_late_commands(plan, _late_in(plan, key),
                                   make_transducer("piezo", fs_hz=plan.fs_hz))
    got = _cells(A.analyse(rec, plan))
    assert got[key].disturbed >= 1 and got[key].corrected == 0
    again = A.margin_runs_to_remeasure(rec, plan)
    assert key in {A._margin_key(s) for s in again}


def test_a_lost_echo_in_the_span_is_bounded_or_refused(plan, clean):
    """A tick whose echo was lost applied the command before it or the one after it: the
    window is estimated if both give the same cell (ambiguity within MAX_AMBIGUITY), within
    0.5 % of the clean run; a window whose span starts on an unknown command is refused."""
    key = (2.0, 40.0)
    late = _late_in(plan, key)
    rec = D.simulate_late_commands(plan, late, make_transducer("piezo", fs_hz=plan.fs_hz))
    grid = D.plant_grid(rec, plan)
    held = np.flatnonzero(np.isnan(grid.tau) & np.isfinite(grid.u))
    tick = int(held[np.argmin(np.abs(held - min(late)))])  # the hold: its echo lost
    keep = np.asarray(rec.plant_cycle) - grid.c0 != tick
    lossy = dataclasses.replace(rec, plant_u=rec.plant_u[keep], plant_y=rec.plant_y[keep],
                                plant_tau=rec.plant_tau[keep], plant_cycle=rec.plant_cycle[keep])
    g2 = D.plant_grid(lossy, plan)
    assert np.isnan(g2.u[tick])  # not in step around it: unknown
    seg = next(s for s in plan.of_kind("margin") if A._margin_key(s) == key)
    model = D.run_models(g2, plan, plan.fs_hz)[2.0]
    est = D.window_estimate(seg, g2, model, plan, plan.fs_hz)
    assert est.reason == "" and est.ambiguity > 0.0
    r = _cells(A.analyse(lossy, plan))[key]
    if est.ambiguity <= D.MAX_AMBIGUITY:
        assert r.disturbed == 0 and r.gain == pytest.approx(clean[key].gain, rel=5e-3)
    else:
        assert r.disturbed >= 1
    # the span's first tick unknown: nothing to fill it from
    g3 = dataclasses.replace(g2, u=g2.u.copy())
    g3.u[:int(np.flatnonzero(g2.tau >= seg.window_s[0] - 1e-9)[0])] = np.nan
    assert "unknown" in D.window_estimate(seg, g3, model, plan, plan.fs_hz).reason


def test_run_models_are_stable_and_fit(plan):
    """One ARX model per margin amplitude, stable, one-step residual under the limit."""
    rec = D.simulate_late_commands(plan, set(), make_transducer("piezo", fs_hz=plan.fs_hz))
    models = D.run_models(D.plant_grid(rec, plan), plan, plan.fs_hz)
    assert sorted(models) == [2.0, 5.0]
    for m in models.values():
        assert m.b is not None, m.reason
        assert np.all(np.abs(np.roots(m.a)) < 1.0) and m.residual < D.MAX_MODEL_RESIDUAL
        assert m.ring_ticks > 0
    assert D.max_correction(100.0, 250.0) == D.MAX_CORRECTION_NEAR_NYQUIST
    assert D.max_correction(60.0, 250.0) == D.MAX_CORRECTION


def test_a_pause_whose_correction_exceeds_the_limit_is_played_again(plan):
    """A paused tick in the middle of a window shifts half of it: at 40 Hz (6.25 samples per
    period) the correction is about 0.4 of the first harmonic, above MAX_CORRECTION (0.1, the
    limit the ROS piezo test's design holds at): refused, and the run played again."""
    key = (2.0, 40.0)
    rec = D.simulate_late_commands(plan, _late_in(plan, key),
                                   make_transducer("piezo", fs_hz=plan.fs_hz))
    r = _cells(A.analyse(rec, plan))[key]
    assert r.disturbed >= 1 and r.corrected == 0
    assert key in {A._margin_key(s) for s in A.margin_runs_to_remeasure(rec, plan)}


def test_memory_changes_are_new_extrema_or_skipped_turning_points(plan):
    """PlantGrid.memory_t: a hold is none; a skipped sample counts only at a turning point."""
    seg = next(s for s in plan.of_kind("margin") if A._margin_key(s) == (2.0, 40.0))
    rec = D.simulate_late_commands(plan, _late_in(plan, (2.0, 40.0)),
                                   make_transducer("piezo", fs_hz=plan.fs_hz))
    assert D.plant_grid(rec, plan).memory_t.size == 0  # a pause: holds only
    trend = D.simulate_late_commands(plan, _late_in(plan, (2.0, 40.0)),
                                     make_transducer("piezo", fs_hz=plan.fs_hz), "trend")
    g = D.plant_grid(trend, plan)
    tk = np.flatnonzero(np.isnan(g.tau) & np.isfinite(g.u))
    tk = tk[(tk > seg.t0_s * plan.fs_hz) & (tk < (seg.t0_s + seg.duration_s) * plan.fs_hz + 5)]
    assert tk.size == 1
    c = int(tk[0])
    lo, hi = sorted((g.u[c - 1], g.u[c + 1]))
    outside = not lo <= g.u[c] <= hi
    skipped, _ = plan.commands(np.array([g.tau[c - 1], g.tau[c - 1] + 1 / plan.fs_hz,
                                         g.tau[c + 1]]))
    turning = (skipped[1] - skipped[0]) * (skipped[2] - skipped[1]) < 0
    assert (g.memory_t.size > 0) == (outside or turning)


def _bursts_in_id_windows(plan, fraction: float, seed: int, mean_burst: float = 4.0) -> set:
    """Late ticks (reply protocol: holds) in bursts over the identification segments only."""
    tau = plan.samples()
    _, seg = plan.commands(tau)
    kinds = [s.kind for s in plan.segments]
    rng = np.random.default_rng(seed)
    late, holds = set(), 0
    for k in range(tau.size):
        if seg[k] >= 0 and kinds[seg[k]] == "id" and rng.random() < fraction / mean_burst:
            n = int(rng.geometric(1.0 / mean_burst))
            late.update(range(k + holds, k + holds + n))
            holds += n
    return late


@pytest.fixture(scope="module")
def clean_ident(plan):
    rec = D.simulate_late_commands(plan, set(), make_transducer("piezo", fs_hz=plan.fs_hz))
    return A.analyse(rec, plan)


def test_holds_in_identification_windows_are_input_with_the_echo(plan, clean_ident):
    """~8 % of the identification ticks held (bursts): with the echo the windows are measured
    through them (phase within 0.05 deg of the clean run) and not refused as losses; without the
    echo the same holds are losses (refused); above MAX_HOLD_FRACTION refused as holds."""
    rec = D.simulate_late_commands(plan, _bursts_in_id_windows(plan, 0.08, seed=3),
                                   make_transducer("piezo", fs_hz=plan.fs_hz))
    ident = A.analyse(rec, plan)
    ids = [(r, r0) for r, r0 in zip(ident.results, clean_ident.results) if r.segment.kind == "id"]
    assert max(r.hold_fraction for r, _ in ids) > 0.1
    for r, r0 in ids:
        assert r.holds_are_input and r.drop_fraction == 0.0
        assert r.phase_deg == pytest.approx(r0.phase_deg, abs=0.05)
        assert r.gain == pytest.approx(r0.gain, rel=1e-3)
    checks = A.check(ident, max_phase_std_deg=1.0)
    assert not any(p.startswith(("too many lost", "too many holds")) for p in checks["problems"])
    print(f"worst window {checks['max_hold_percent']:.2f} % held")
    assert 10.0 < checks["max_hold_percent"] < 100 * A.MAX_HOLD_FRACTION
    # the same record without the echo: holds inferred by time are losses
    no_echo = dataclasses.replace(rec, plant_u=np.zeros(0))
    checks = A.check(A.analyse(no_echo, plan), max_phase_std_deg=1.0)
    assert any(p.startswith("too many lost samples") for p in checks["problems"])
    # more than half the ticks of a window held
    heavy = D.simulate_late_commands(plan, _bursts_in_id_windows(plan, 0.7, seed=3),
                                     make_transducer("piezo", fs_hz=plan.fs_hz))
    checks = A.check(A.analyse(heavy, plan), max_phase_std_deg=1.0)
    assert any(p.startswith("too many holds") for p in checks["problems"]), checks["problems"]


def test_preisach_fit_leaves_out_a_departure_while_its_modelled_ring_lasts(plan):
    """With the echo, a hold on a slow window is left out for its modelled ring (at 250 Hz the
    piezo's ARX poles are at |p| 0.964: a small kick rings for some 20 ticks, much less than
    DEPARTURE_SETTLE_S); without the echo, DEPARTURE_SETTLE_S."""
    seg = next(s for s in plan.of_kind("id") if s.frequency_hz == 1.0 and s.amplitude == 0.5)
    a, b = seg.window_s
    k = int(round(0.5 * (a + b) * plan.fs_hz))
    rec = D.simulate_late_commands(plan, {k}, make_transducer("piezo", fs_hz=plan.fs_hz))
    ident = A.analyse(rec, plan)
    assert rec.held_t.size == 1
    rows = rec.t < max(s.t0_s + s.duration_s for s in plan.of_kind("id"))
    out = A._after_departures(ident, rows, A.DEPARTURE_SETTLE_S)
    span = out.sum() / plan.fs_hz
    assert 0 < span < 0.5 * A.DEPARTURE_SETTLE_S, span
    no_echo = dataclasses.replace(ident, record=dataclasses.replace(rec, plant_u=np.zeros(0)))
    span0 = A._after_departures(no_echo, rows, A.DEPARTURE_SETTLE_S).sum() / plan.fs_hz
    # (the hold and the tick after it, where the paused excitation resumes, are two departures)
    assert A.DEPARTURE_SETTLE_S <= span0 <= A.DEPARTURE_SETTLE_S + 3 / plan.fs_hz, span0
    # the ring envelope bounds the span: a kick the size of the amplitude lasts the longest
    env = D.ring_envelope(D.run_models(D.plant_grid(rec, plan), plan, plan.fs_hz).values())
    assert env is not None and np.all(np.diff(env) <= 0) and env[0] > 0.1


def test_commands_sent_ahead_pair_by_their_tick_stamps(plan):
    """identify --lead-ms: commands published 25 ticks before the tick they are stamped for
    pair as the same stream sent just in time (by their tick stamps: detected from the lead),
    late ones included."""
    n = plan.samples().size
    late = {int(k) for k in np.linspace(500, n - 500, 40)}
    trend = D.simulate_late_commands(plan, late, make_transducer("piezo", fs_hz=plan.fs_hz),
                                     "trend")
    ahead = D.simulate_late_commands(plan, late, make_transducer("piezo", fs_hz=plan.fs_hz),
                                     "ahead", lead=25)
    assert ahead.stats["commands_sent_ahead"] and not trend.stats["commands_sent_ahead"]
    assert ahead.stats["departures"] == trend.stats["departures"] >= 40
    for name in ("t", "u", "y", "held_t", "disturbed_t", "plant_u"):
        np.testing.assert_array_equal(getattr(ahead, name), getattr(trend, name), err_msg=name)
    with pytest.raises(ValueError, match="protocol"):
        D.simulate_late_commands(plan, set(), make_transducer("piezo"), "sideways")

