"""Tests of ``phaser-ros identify`` (phaser_ros.apps.identify).

Offline (no ROS):

* the default plan is the reproduction's (same amplitudes, frequencies,
  periods, margin runs, design options) and is a continuous chain of whole
  periods starting and ending at zero;
* one continuous run of the plan (conditioning cycle, increasing amplitudes)
  gives the per-run stepped sine's phases to 1e-3 deg and the same design;
* the lock-in over irregular (stamped) samples equals the analytic phase;
* pairing: exact on equal stamps with an applied-command echo, inferred by
  time without one; lost samples are counted and refused above the limit;
* the consistency checks refuse (and say why): no flat band, phi(A) not
  monotonic, too noisy; nothing is written then (exit status 1).

Over ROS (real actuator node in a child process, real DDS):

* a reduced plan on the piezo recovers the quasistatic lags of the offline
  run of the same plan within 0.5 deg (the requirement is 1 deg); the YAML
  it writes is accepted by the controller node (``--params-file``) and its
  closed loop's M is within 10 % of the offline design's; the bag it saved
  gives the same response through ``--from-bag`` (1e-12);
* the SMA on a time-compressed plan (x50 faster: 0.5 and 1 Hz at 200 Hz);
* safety: exceeding ``--max-displacement`` aborts (status 3) and ramps the
  command to rest; SIGINT during a run does the same; a stalled actuator
  aborts and the rest command is still published.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

from phaser_ros.apps import identify as I
from phaser_ros.core import actuator_id as A
from phaser_ros.core import excitation as X

REPO = Path(__file__).resolve().parent.parent


#: margin runs of the reduced piezo plans: up to near Nyquist, through the resonance
MARGINS = ["--margin-amplitudes", "2.0", "5.0", "--margin-frequencies", "20", "60", "120", "170",
           "200", "230", "300", "450"]


# ---------------------------------------------------------------------------
# offline
# ---------------------------------------------------------------------------
def test_default_plan_mirrors_the_reproduction():
    """Same grids and periods as reproduce.stepped_sine_preset / design_for."""
    from phaser_ros.core.transducer import PRESETS

    for preset in ("piezo", "sma"):
        plan = X.default_plan(preset)
        info = PRESETS[preset]
        ids = plan.of_kind("id")
        assert sorted({s.amplitude for s in ids}) == list(info.amplitudes)
        want_f = X.FULL.piezo_id_hz if preset == "piezo" else X.FULL.sma_id_hz
        assert sorted({s.frequency_hz for s in ids}) == list(want_f)
        assert {(s.settle_periods, s.measure_periods) for s in ids} == {(1, 2)}
        m_amps = sorted({s.amplitude for s in plan.of_kind("margin")})
        assert m_amps[-1] == info.command_limit
        assert plan.of_kind("condition")[0].amplitude == max(info.amplitudes)
        assert plan.fs_hz == info.fs_hz and plan.band_hz == info.band_hz
    # the design options: the operating range; the mode is the procedure's choice
    assert "mode" not in X.default_plan("sma").design
    assert X.default_plan("sma").design["operating_hz"] == (0.01, 0.1)


def test_plan_is_a_continuous_chain_of_whole_periods():
    plan = X.custom_plan(1000.0, [0.5, 1.0], [1.0, 2.5], (0.1, 10.0), margin_amplitudes=[2.0],
                         margin_lf_hz=[0.5], margin_hf_hz=[50.0], precondition=(1.0, 0.5))
    t_end = 0.0
    for s in plan.segments:
        assert s.t0_s == pytest.approx(t_end, abs=1e-12)
        t_end = s.t0_s + s.duration_s
        for tau in (s.t0_s + 1e-9, s.t0_s + s.duration_s - 1e-9):
            assert abs(plan.command(tau)[0]) < 1e-5 * max(1.0, s.amplitude)
    t = plan.samples()
    u, idx = plan.commands(t)
    scalar = [plan.command(x) for x in t[::97]]
    np.testing.assert_allclose(u[::97], [v for v, _ in scalar], atol=1e-12)
    assert idx[::97].tolist() == [i for _, i in scalar]
    kinds = [s.kind for s in plan.segments]
    assert kinds[0] == "condition" and kinds.count("precondition") == kinds.count("margin") == 2
    assert plan.command(-1.0) == (0.0, -1) and plan.command(plan.duration_s + 1.0) == (0.0, -1)


def test_label_round_trip():
    seg = X.ExcitationSegment(7, "margin", 2.5, 123.456789, 20, 5, 12.5)
    parsed, t0_ns = X.parse_label(X.segment_label(seg, 1_000_000_000))
    assert parsed == X.ExcitationSegment(7, "margin", 2.5, 123.456789, 20, 5, 0.0)
    assert t0_ns == 1_000_000_000 + 12_500_000_000
    assert X.parse_label("phaser_ros.identify:rest") is None
    assert X.parse_label("piezo") is None


def test_lockin_over_irregular_samples():
    """Stamped, jittered, gappy samples: the ratio's phase is exact (1e-9 deg)."""
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0.0, 4.0, 3000))
    u = 2.0 * np.sin(2 * np.pi * 1.0 * t + 0.3)
    y = 1.5 * np.sin(2 * np.pi * 1.0 * t + 0.3 - math.radians(3.7)) + 0.2
    U, _ = A.lockin(t, u, 1.0)
    Y, rms = A.lockin(t, y, 1.0, harmonics=3)
    assert math.degrees(np.angle(Y / U)) == pytest.approx(-3.7, abs=1e-9)
    assert abs(Y / U) == pytest.approx(0.75, rel=1e-12)
    assert rms < 1e-12


def test_one_run_equals_fresh_stepped_sines():
    """Conditioning + increasing amplitudes == per-run stepped sine (1e-3 deg), both presets."""
    from phaser_ros.core.identification import stepped_sine
    from phaser_ros.core.transducer import PRESETS, make_transducer

    for preset, freqs in (("piezo", [0.5, 2.0]), ("sma", [0.02, 0.05])):
        info = PRESETS[preset]
        plan = X.custom_plan(info.fs_hz, info.amplitudes[::2], freqs, info.band_hz, preset=preset)
        ident = A.offline_identification(preset, plan)
        ref = stepped_sine(make_transducer(preset), info.amplitudes[::2], freqs, info.fs_hz,
                           settle_periods=1, measure_periods=2)
        np.testing.assert_allclose(ident.response.phase_deg, ref.phase_deg, atol=1e-3)
        np.testing.assert_allclose(ident.response.gain, ref.gain, rtol=1e-5)


def test_unknown_actuator_plan_and_design():
    """No preset: the plan comes from the arguments and the design needs the driver limit."""
    args = I._parser().parse_args(["--rate-hz", "1000", "--amplitudes", "0.5", "1", "2",
                                   "--frequencies", "0.5", "1", "--band-hz", "0.1", "10",
                                   *MARGINS])
    plan = I._build_plan(args, None, None)
    assert plan.preset is None and plan.fs_hz == 1000.0
    assert sorted({s.amplitude for s in plan.of_kind("margin")}) == [2.0, 5.0]
    assert all(s.settle_periods >= 0.1 * s.frequency_hz for s in plan.of_kind("margin"))
    from phaser_ros.core.transducer import make_transducer

    ident = A.analyse(A.simulate_plan(make_transducer("piezo"), plan), plan)
    with pytest.raises(ValueError, match="command_limits is required"):
        A.design(ident)
    cfg = A.design(ident, command_limit=5.0)
    assert (cfg.command_min, cfg.command_max) == (-5.0, 5.0)
    with pytest.raises(A.IdentificationError, match="--band-hz is required"):
        I._build_plan(I._parser().parse_args(["--rate-hz", "1000", "--amplitudes", "1"]), None, None)


@pytest.mark.slow
def test_design_equals_the_reproduction_quick_plan():
    """The offline twin of the default (quick) plan designs the reproduction's controller."""
    from phaser_ros.apps import reproduce

    ident = A.offline_identification("piezo", X.default_plan("piezo", quick=True))
    # the same procedure with reproduce's settings: no ROS delay, the mode's own phaser
    cfg = A.design(ident, mode="variable", extra_delay_s=0.0, switch_safe=False,
                   elements=("rolloff",))
    _, ref = reproduce.design_for("piezo", X.QUICK)
    assert cfg.mode == ref.mode
    assert cfg.loop_gain == pytest.approx(ref.loop_gain, rel=0.02)
    assert cfg.feedforward_gain == pytest.approx(ref.feedforward_gain, rel=1e-4)
    np.testing.assert_allclose(cfg.table_angles_deg, ref.table_angles_deg, atol=0.01)


def _sent_and_disp(n: int, fs: float, lat_ns: int, start_ns: int = 10**18, late=()):
    """Synthetic run: the reply to sample k is excitation sample k, applied at cycle k + 1
    (k + 2 when k is in ``late``: the actuator holds the previous command one cycle)."""
    period = int(1e9 / fs)
    disp, sent, applied = [], [], []
    cur = 0.0
    pending = {}
    for k in range(n):
        stamp = start_ns + k * period
        if k in pending:
            cur = pending.pop(k)
        disp.append((stamp, stamp + lat_ns, float(k)))
        applied.append((stamp, cur))
        v = float(k) + 0.5
        delay = 2 if k in late else 1
        sent.append((stamp + lat_ns + 50_000 + (period if delay == 2 else 0), start_ns + k * period,
                     v, 0))
        pending[k + delay] = v
    return disp, applied, sent, start_ns


def test_pairing_exact_with_echo_and_inferred_without():
    """Pairs carry the excitation time of the applied command; holds are dropped and counted."""
    disp, applied, sent, t0 = _sent_and_disp(200, 1000.0, 300_000)
    rec = A.pair_samples(disp, applied, sent, t0, 1000.0, "ros")
    assert rec.stats["pairing"].startswith("exact")
    assert rec.u.size == 199  # the first sample ran under the rest command
    np.testing.assert_array_equal(rec.u, np.arange(199) + 0.5)
    np.testing.assert_array_equal(rec.y, np.arange(1, 200))
    np.testing.assert_allclose(rec.t, np.arange(199) * 1e-3, atol=1e-12)
    rec2 = A.pair_samples(disp, [], sent, t0, 1000.0, "ros")
    assert rec2.stats["pairing"].startswith("inferred")
    np.testing.assert_array_equal(rec2.u, rec.u)
    assert rec2.stats["uncertain"] == 0
    # lost displacement messages: fewer pairs, never misaligned ones
    lossy = [d for i, d in enumerate(disp) if i % 10 != 3]
    rec3 = A.pair_samples(lossy, applied, sent, t0, 1000.0, "ros")
    assert rec3.u.size == 179 and np.all(rec3.y - rec3.u == 0.5)
    # a late reply: the actuator holds the previous command one cycle, then the late one is
    # overwritten by the next (depth 1, latest wins): the held sample is dropped and counted,
    # the skipped excitation sample is missing -- nothing is mispaired
    disp, applied, sent, t0 = _sent_and_disp(50, 1000.0, 300_000, late={20})
    rec4 = A.pair_samples(disp, applied, sent, t0, 1000.0, "ros")
    assert rec4.stats["holds"] == 1
    assert rec4.u.size == 48 and 20.5 not in rec4.u.tolist()
    assert rec4.y[rec4.u.tolist().index(21.5)] == 22.0


def test_departures_from_the_plan_are_found_and_lost_messages_are_not():
    """A hold, a skipped command and a command never sent are departures; lost messages and
    a pause at rest between plan runs are not."""
    disp, applied, sent, t0 = _sent_and_disp(50, 1000.0, 300_000, late={20})
    rec = A.pair_samples(disp, applied, sent, t0, 1000.0, "ros")
    # cycle 21 held excitation sample 19, cycle 22 applied 21 (20 was overwritten): both
    # dated where sample 20 was due
    np.testing.assert_allclose(rec.disturbed_t, [0.020, 0.020], atol=1e-12)
    disp, applied, sent, t0 = _sent_and_disp(200, 1000.0, 300_000)
    clean = A.pair_samples(disp, applied, sent, t0, 1000.0, "ros")
    assert clean.disturbed_t.size == 0 and clean.stats["departures"] == 0
    # lost displacement or echo messages: the excitation and the cycles advance together
    lossy_disp = [d for i, d in enumerate(disp) if i % 10 != 3]
    lossy_echo = [a for i, a in enumerate(applied) if i % 7 != 2]
    assert A.pair_samples(lossy_disp, lossy_echo, sent, t0, 1000.0, "ros").disturbed_t.size == 0
    # the actuator applied a value nobody sent (its own estimate of a late command)
    estimated = list(applied)
    estimated[30] = (applied[30][0], 29.625)
    rec = A.pair_samples(disp, estimated, sent, t0, 1000.0, "ros")
    assert rec.stats["not_sent"] == clean.stats["not_sent"] + 1 and 29.5 not in rec.u.tolist()
    np.testing.assert_allclose(rec.disturbed_t, [0.029], atol=1e-12)
    # without the echo the same run is judged on the inferred pairs: nothing departs
    assert A.pair_samples(disp, [], sent, t0, 1000.0, "ros").disturbed_t.size == 0
    # a pause at rest (segment -1) while the excitation clock stands still, then the plan
    # again: the excitation lags the cycles by the pause -- no departure; the same pause
    # inside the plan (no rest command) is one
    paused = [(p, t - (5 * 10**6 if k >= 15 else 0), v, -1 if 10 <= k < 15 else g)
              for k, (p, t, v, g) in enumerate(sent)]
    assert A.pair_samples(disp, applied, paused, t0, 1000.0, "ros").disturbed_t.size == 0
    inside = [(p, t, v, 0) for (p, t, v, _) in paused]
    assert A.pair_samples(disp, applied, inside, t0, 1000.0, "ros").disturbed_t.size >= 1
    # the last plan command held into a rest (rest commands from sample 30 on, the first one
    # applied a cycle late): no plan sample follows it -- no departure
    into_rest = [(p, t, v, -1 if k >= 30 else g) for k, (p, t, v, g) in enumerate(sent)]
    late_rest = list(applied)
    late_rest[31] = (applied[31][0], applied[30][1])
    rec = A.pair_samples(disp, late_rest, into_rest, t0, 1000.0, "ros")
    assert rec.stats["holds"] == 1 and rec.disturbed_t.size == 0


def test_the_plant_sequence_is_the_applied_echo_with_the_record_rows_marked():
    """``Record.plant_u`` is every echoed command in tick order, the actuator's own estimate
    included; ``plant_tau`` marks the record rows with their excitation time."""
    disp, applied, sent, t0 = _sent_and_disp(200, 1000.0, 300_000)
    estimated = list(applied)
    estimated[30] = (applied[30][0], 29.625)
    lossy_disp = [d for i, d in enumerate(disp) if i != 50]
    rec = A.pair_samples(lossy_disp, estimated, sent, t0, 1000.0, "ros")
    assert rec.plant_u.size == len(applied)
    assert rec.plant_u[30] == 29.625 and np.isnan(rec.plant_tau[30])  # plant saw it, no row
    assert np.isnan(rec.plant_y[50]) and np.isnan(rec.plant_tau[50])  # its sample was lost
    rows = np.isfinite(rec.plant_tau)
    np.testing.assert_array_equal(rec.plant_tau[rows], rec.t)
    np.testing.assert_array_equal(rec.plant_u[rows], rec.u)
    np.testing.assert_array_equal(rec.plant_y[rows], rec.y)
    assert A.pair_samples(disp, [], sent, t0, 1000.0, "ros").plant_u.size == 0  # no echo


def test_preisach_fit_leaves_out_the_transient_after_a_departure():
    """Skipped commands in the quasistatic segments ring the piezo's resonance; the fit
    leaves the rows after them out, and its model's closed loop is the clean run's."""
    from phaser_ros.core.control import simulate_closed_loop
    from phaser_ros.core.design import make_controller
    from phaser_ros.core.measures import loop_measures
    from phaser_ros.core.signals import sine
    from phaser_ros.core.transducer import make_transducer

    plan = _plan_250()
    q = (1.0, 4.0)
    seg = [s for s in plan.of_kind("id") if s.frequency_hz == 1.0 and s.amplitude > 1.0]
    events = {int(round((s.t0_s + k * 0.37 + 0.5) * plan.fs_hz)): "skip"
              for s in seg for k in range(5)}
    rec = _simulate_with(plan, events)
    assert rec.disturbed_t.size >= 8
    clean_ident = A.analyse(_simulate_with(plan, {}), plan)
    clean = A.fit_model(clean_ident, q)
    ident = A.analyse(rec, plan)
    settled = A.fit_model(ident, q)
    raw = A.fit_model(ident, q, settle_s=0.0)
    assert settled.report.rows < clean.report.rows
    cfg = A.design(clean_ident, mode="inverse_preisach_variable", model=clean)
    _, r = sine(2.0, 1.0, 4.0, plan.fs_hz)

    def loop_m(model):
        res = simulate_closed_loop(make_controller(cfg, model=model),
                                   make_transducer("piezo", fs_hz=plan.fs_hz), r)
        return float(np.mean([lp.M for lp in loop_measures(r, res["y"], plan.fs_hz)[1:]]))

    m_clean, m_settled, m_raw = loop_m(clean), loop_m(settled), loop_m(raw)
    print(f"\nM clean {m_clean:.6g}, settled {m_settled:.6g}, raw {m_raw:.6g}; relative rms "
          f"{clean.report.relative_rms:.3g} / {settled.report.relative_rms:.3g} / "
          f"{raw.report.relative_rms:.3g}")
    # measured: relative rms clean 1.19e-3, settled 1.34e-3, raw 2.09e-3; M 0.00143867 /
    # 0.00144056 / 0.0014392 (at the fit's former smoothing 1e-2, its rows all at A=3.5, M moved
    # +-20 % with the rows the fit saw: 0.00223 / 0.00208 / 0.00238)
    assert settled.report.relative_rms <= 1.2 * clean.report.relative_rms
    assert raw.report.relative_rms > 1.5 * clean.report.relative_rms
    assert m_settled <= 1.25 * m_clean


def test_cycle_indices_follow_late_stamps_and_a_drifting_clock():
    rng = np.random.default_rng(3)
    period = 4_000_000
    k = np.arange(20_000)
    late = rng.uniform(0.0, 0.7, k.size) * period  # up to 0.7 period late: its own cycle
    np.testing.assert_array_equal(A.cycle_indices(10**15 + k * period + late, period), k)
    # the actuator's clock 200 ppm slow (4 periods over the run), lateness up to 0.3 period
    drift = (10**15 + k * period * (1 + 2e-4) + late * 0.4).astype(np.int64)
    np.testing.assert_array_equal(A.cycle_indices(drift, period), k)
    # lost samples leave gaps; the cycles stay distinct and increasing
    kept = np.delete(k, [5, 6, 100])
    np.testing.assert_array_equal(A.cycle_indices(10**15 + kept * period, period), kept)
    # departures from a grid with lateness: none on a clean run
    st = 10**15 + k[:500] * period + late[:500]
    tau = k[:500] * period
    assert A.command_departures(st, tau, np.zeros(500, int), period).size == 0


def _plan_250():
    args = I._parser().parse_args(["--offline", "piezo", *RATE_250])
    return I._build_plan(args, "piezo", None)


def _simulate_with(plan, events: dict):
    """The plan on the simulated piezo, one sample per cycle, with ``events`` {cycle: 'hold' |
    'skip'}; the record with its departures found by :func:`command_departures`."""
    from phaser_ros.core.transducer import make_transducer

    fs, n_plan = plan.fs_hz, plan.samples().size
    seq, n, cycle = [], 0, 0
    while n < n_plan:
        ev = events.get(cycle)
        if ev == "hold" and seq:
            seq.append(seq[-1])
        else:
            n += ev == "skip"
            if n >= n_plan:
                break
            seq.append(n)
            n += 1
        cycle += 1
    seq = np.asarray(seq)
    u, _ = plan.commands(seq / fs)
    plant = make_transducer("piezo", fs_hz=fs, noise_std=0.0)  # no noise sequence to shift
    plant.reset()
    y = np.asarray(plant.simulate(u), dtype=float)
    period = 1e9 / fs
    dep = A.command_departures((np.arange(seq.size) * period).astype(np.int64),
                               (seq * period).astype(np.int64), np.zeros(seq.size, int), period)
    first = np.concatenate([[True], np.diff(seq) != 0])
    return A.Record(seq[first] / fs, u[first], y[first], fs, "sim", {"paired": int(first.sum())},
                    seq[~first] / fs, dep * 1e-9)


def test_a_margin_run_off_the_plan_is_refused_and_its_remeasurement_replaces_it():
    """One skipped command in the 120 Hz margin window (0.0 % lost: nothing is missing from
    the window but the skipped sample) is refused -- offline it turned the design unstable
    (M 24.8 against 0.0022) -- and the run played again after the plan gives the clean loop
    response."""
    plan = _plan_250()
    clean = A.analyse(_simulate_with(plan, {}), plan)
    seg = next(s for s in plan.of_kind("margin") if (s.amplitude, s.frequency_hz) == (2.0, 120.0))
    a, b = seg.window_s
    events = {int(round(0.5 * (a + b) * plan.fs_hz)): "skip"}
    rec = _simulate_with(plan, events)
    assert rec.disturbed_t.size == 1 and rec.held_t.size == 0
    ident = A.analyse(rec, plan)
    c = A.check(ident, max_phase_std_deg=1.0)
    assert not c["ok"] and any(p.startswith("margin runs off the plan: 1 of 12 margin cells")
                               and "A=2 f=120 Hz: 1 (best of 1 measurements)" in p
                               and p.endswith(A.MARGIN_REMEDY) for p in c["problems"]), c[
        "problems"]
    assert c["margin_departed"] == [{"amplitude": 2.0, "frequency_hz": 120.0, "departures": 1,
                                     "measurements": 1}]
    assert c["max_drop_percent"] <= 1.0  # the loss check alone would have let it through
    again = A.margin_runs_to_remeasure(rec, plan)
    # the run A=2 again from its first frequency: the lead-in of the 120 Hz window
    assert again == [s for s in plan.of_kind("margin") if s.amplitude == 2.0]
    # the run goes on: a pause, then the margin run once more
    start = (plan.samples().size + 5) / plan.fs_hz
    played = X.with_repeats(plan, again, start)
    copies = played.segments[len(plan.segments):]
    assert [c.index for c in copies] == list(range(len(plan.segments), len(played.segments)))
    assert start <= copies[0].t0_s < start + 1 / plan.fs_hz
    for c, o in zip(copies, again):  # back to back, sampled at the original's phases
        k = (c.t0_s - o.t0_s) * plan.fs_hz
        assert k == pytest.approx(round(k), abs=1e-6) and round(k) == round(
            (copies[0].t0_s - again[0].t0_s) * plan.fs_hz)
    rec2 = _simulate_with(played, events)
    assert A.margin_runs_to_remeasure(rec2, played) == []
    ident2 = A.analyse(rec2, played)
    used = [r for r in ident2.results if r.segment.kind == "margin" and
            (r.segment.amplitude, r.segment.frequency_hz) == (2.0, 120.0)]
    assert [r.used for r in used] == [False, True] and used[0].disturbed == 1
    assert all(r.used for r in ident2.results if r.segment.index < seg.index)  # clean before
    c2 = A.check(ident2, max_phase_std_deg=1.0)
    assert c2["ok"], c2["problems"]
    assert c2["margin_remeasured"] == [(2.0, 120.0)] and c2["margin_departures"] == 0
    # the re-measured run as in the clean run; the next run (A=5, the original) keeps a trace
    # of the departure in the hysteresis memory (0.14 deg at 20 Hz, 3e-4 in gain)
    np.testing.assert_allclose(ident2.loop_response.gain, clean.loop_response.gain, rtol=5e-4)
    np.testing.assert_allclose(ident2.loop_response.phase_deg, clean.loop_response.phase_deg,
                               atol=0.2)
    np.testing.assert_allclose(ident2.loop_response.phase_deg[0], clean.loop_response.phase_deg[0],
                               atol=0.01)
    np.testing.assert_allclose(ident2.loop_response.gain[0, -1], clean.loop_response.gain[0, -1],
                               rtol=1e-4)


def test_remeasured_segments_come_with_their_lead_in_only():
    """A departure in a segment of 8+ samples per period (20 Hz at 250 Hz) is judged by the
    lost-or-held check only (not re-measured); one at 100 Hz carries to 120 Hz and both are
    played again from the run's 20 Hz segment (the last one that wipes the memory); the
    runs in between stay as they are."""
    plan = _plan_250()
    margins = plan.of_kind("margin")
    by_key = {(s.amplitude, s.frequency_hz): s for s in margins}

    def mid(seg):
        a, b = seg.window_s
        return int(round(0.5 * (a + b) * plan.fs_hz))

    rec = _simulate_with(plan, {mid(by_key[2.0, 20.0]): "skip", mid(by_key[5.0, 100.0]): "hold"})
    again = A.margin_runs_to_remeasure(rec, plan)
    assert again == [s for s in margins if s.amplitude == 5.0]
    ident = A.analyse(rec, plan)
    dep = {(r.segment.amplitude, r.segment.frequency_hz): r.disturbed for r in ident.results
           if r.segment.kind == "margin"}
    assert dep[2.0, 20.0] == 0 and dep[2.0, 40.0] == 0 and dep[5.0, 80.0] == 0
    assert rec.disturbed_t.size == 2
    assert dep[5.0, 100.0] == 1 and dep[5.0, 120.0] == 1  # carried by the memory


def test_remeasure_options_and_states():
    """Bad retry options are refused; an abort while checking for re-measurements ramps to rest
    (no copy is played after it)."""
    from phaser_ros.ros.identifier import RosIdentifier

    plan = _plan_250()
    with pytest.raises(ValueError, match="margin_retries"):
        RosIdentifier(plan, margin_retries=-1)
    with pytest.raises(ValueError, match="inside the plan"):
        X.with_repeats(plan, plan.of_kind("margin")[:1], plan.duration_s - 0.01)
    assert I.main(["--offline", "piezo", "--margin-retries", "-1"]) == 2
    assert I.main(["--offline", "piezo", "--max-margin-departures", "-1"]) == 2
    runner = RosIdentifier(plan, margin_retries=2)
    runner.state = "checking"
    runner.abort("interrupted (SIGINT)")
    assert runner.state == "ramping" and runner.abort_reason == "interrupted (SIGINT)"
    # between a plan's end and its copies nothing runs
    played = X.with_repeats(plan, plan.of_kind("margin")[-1:], plan.duration_s + 0.0123)
    gap = plan.duration_s + 0.006
    assert played.segment_at(gap) is None and played.command(gap) == (0.0, -1)
    assert played.commands(np.array([gap]))[0][0] == 0.0


def _noisy_ident(noise: float):
    plan = X.custom_plan(1000.0, [0.5, 1.0, 2.0], [0.5, 1.0, 2.0], (0.1, 10.0), preset="piezo")
    return A.offline_identification("piezo", plan, noise_std=noise, seed=1)


def test_checks_pass_on_clean_data():
    c = A.check(_noisy_ident(0.0), nominal_amplitude=1.0, min_margin_fraction=None)
    assert c["ok"], c["problems"]
    assert c["monotonic"] == "increasing"
    assert c["flat_points"] == 3


def test_refuses_noisy_data():
    c = A.check(_noisy_ident(0.2), nominal_amplitude=1.0, min_margin_fraction=None)
    assert not c["ok"]
    assert any(p.startswith("too noisy") for p in c["problems"])


def test_refuses_without_flat_band():
    """SMA at 0.5-2 Hz: the thermal lag moves the phase by degrees -> no quasistatic range."""
    plan = X.custom_plan(200.0, [0.85, 1.0], [0.5, 1.0, 2.0], (0.005, 5.0), preset="sma")
    c = A.check(A.offline_identification("sma", plan), nominal_amplitude=1.0, min_margin_fraction=None)
    assert not c["ok"] and c["problems"][0].startswith("no flat band")


def test_refuses_non_monotonic_phase():
    ident = _noisy_ident(0.0)
    ph = np.array(ident.response.phase_deg)
    ph[1] -= 5.0  # the middle amplitude lags 5 deg more than its neighbours
    ident.response = dataclasses.replace(ident.response, phase_deg=ph)
    c = A.check(ident, nominal_amplitude=1.0, min_margin_fraction=None)
    assert not c["ok"] and any(p.startswith("phase not monotonic") for p in c["problems"])


def test_refuses_without_data_near_nyquist():
    """No margin runs: the design's stability margins would be extrapolated -> refused."""
    c = A.check(_noisy_ident(0.0), nominal_amplitude=1.0)
    assert not c["ok"] and c["problems"][0].startswith("no data above 2 Hz")


def test_refuses_lost_samples():
    ident = _noisy_ident(0.0)
    rec = ident.record
    keep = np.ones(rec.t.size, dtype=bool)
    keep[::8] = False  # 12.5 % lost everywhere
    rec2 = A.Record(rec.t[keep], rec.u[keep], rec.y[keep], rec.fs_hz)
    c = A.check(A.analyse(rec2, ident.plan), nominal_amplitude=1.0, min_margin_fraction=None)
    assert not c["ok"] and c["problems"][0].startswith("too many lost samples")
    assert c["max_drop_percent"] == pytest.approx(12.5, abs=0.5)
    # held samples (the actuator applied the previous command again) count as well
    rec3 = A.Record(rec.t, rec.u, rec.y, rec.fs_hz, held_t=rec.t[::10] + 1e-4)
    c3 = A.check(A.analyse(rec3, ident.plan), nominal_amplitude=1.0, min_margin_fraction=None)
    assert not c3["ok"] and "held" in c3["problems"][0]
    assert c3["max_drop_percent"] == pytest.approx(10.0, abs=0.5)


def test_short_windows_are_judged_per_run():
    """2 holds in a 24-sample margin window (8 %) are judged with the run's other short
    windows; a long window with 8 % is refused alone; a whole short run at 8 % is refused."""
    def res(kind, amp, f, expected, held):
        seg = X.ExcitationSegment(index=0, kind=kind, amplitude=amp, frequency_hz=f, settle_periods=1,
                        measure_periods=2, t0_s=0.0)
        return A.SegmentResult(seg, 1.0, 0.0, 0.0, expected, expected + 1, -1.0, 1.0, held)

    short_run = [res("margin", 1.0, f, 24, 0) for f in (150.0, 170.0, 190.0, 210.0, 230.0)]
    short_run[3] = res("margin", 1.0, 210.0, 24, 2)
    fraction, where = A._worst_drop(short_run + [res("id", 1.0, 1.0, 1000, 10)])
    assert fraction == pytest.approx(2 / 120) and "5 windows under 100 samples" in where
    fraction, where = A._worst_drop(short_run + [res("id", 1.0, 1.0, 1000, 80)])
    assert fraction == pytest.approx(0.08) and "f=1 Hz" in where
    fraction, where = A._worst_drop([res("margin", 5.0, f, 24, 2) for f in (200.0, 300.0)])
    assert fraction == pytest.approx(4 / 48) and "margin run A=5" in where


@pytest.mark.slow
def test_main_offline_writes_yaml_json_plots_and_refuses_noise(tmp_path, capsys):
    import yaml

    from phaser_ros.core.design import ControllerConfig

    out = tmp_path / "piezo.yaml"
    args = ["--offline", "piezo", "--amplitudes", "0.5", "1.0", "2.0", "--frequencies", "0.5",
            "1.0", "2.0", "--band-hz", "0.1", "10", *MARGINS, "--out", str(out),
            "--plots", str(tmp_path)]
    assert I.main(args) == 0
    cfg = ControllerConfig.from_ros_params(yaml.safe_load(out.read_text()))
    assert cfg.rate_hz == 1000.0
    assert "# preset: piezo" in out.read_text()
    assert f"# recommended_mode: {cfg.mode}" in out.read_text()  # the recommended design
    if cfg.mode.startswith("inverse_preisach"):  # its model is the JSON beside the YAML
        from pathlib import Path

        from phaser_ros.core.design import make_controller

        assert Path(cfg.model_file) == out.with_suffix(".identification.json").resolve()
        assert make_controller(cfg).step(0.0, 0.0) == pytest.approx(0.0, abs=1e-6)
    data = json.loads(out.with_suffix(".identification.json").read_text())
    assert data["checks"]["ok"] and data["preisach_model"]["n"] == 24
    assert (tmp_path / "identify_bode.png").exists() and (tmp_path / "identify_phi_of_A.png").exists()
    # a plan above the amplitude limit is refused before anything runs
    assert I.main(args[:2] + ["--amplitudes", "6.0", "--frequencies", "1.0", "--band-hz", "0.1",
                              "10"]) == 2
    assert "above the amplitude limit" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# over ROS
# ---------------------------------------------------------------------------
PIEZO_PLAN = ["--amplitudes", "0.5", "2.0", "3.5", "--frequencies", "1", "2", "4",
              "--band-hz", "0.1", "10", *MARGINS]
#: the shared test machine runs Python nodes under load: the actuator skips cycles, replies are
#: held, and holds make the piezo's resonance ring (phase noise); the drop and noise checks
#: themselves are tested offline (test_refuses_lost_samples, test_refuses_noisy_data)
LOADED = ["--max-drop-percent", "30", "--max-phase-std-deg", "1.0"]
#: identification runs before a design test gives up on a machine too busy for clean data
IDENTIFY_ATTEMPTS = 4


def _wait_actuator(proc, timeout_s: float = 60.0) -> None:
    """Wait for the actuator's start-up log line (an event, with a timeout)."""
    _wait_until(lambda: "preset" in proc.output() or not proc.alive(), timeout_s,
                "the actuator to start")
    if not proc.alive():
        raise RuntimeError(f"actuator exited: {proc.output()[-2000:]}")


def _lags(data: dict) -> np.ndarray:
    return np.asarray(data["checks"]["lag_deg"])


@pytest.fixture
def piezo_actuator(spawn_node):
    proc = spawn_node("actuator", "-p", "preset:=piezo")
    _wait_actuator(proc)
    return proc


#: the accuracy test runs the piezo at 250 Hz: a Python node replying to a 1 kHz actuator on a
#: loaded shared machine is late often enough for the actuator to hold its command (the runs at
#: 1 kHz are in the report, with --rt-priority); the offline reference uses the same rate
RATE_250 = ["--rate-hz", "250", "--amplitudes", "0.5", "2.0", "3.5", "--frequencies", "1", "2", "4",
            "--band-hz", "0.1", "10", "--margin-amplitudes", "2.0", "5.0", "--margin-frequencies",
            "20", "40", "60", "80", "100", "120"]


def _differs(x, y) -> bool:
    """Two parameter values differ (numbers beyond a relative 1e-6)."""
    if x == y:
        return False
    try:
        return not np.allclose(np.asarray(x, float), np.asarray(y, float), rtol=1e-6, atol=0)
    except (TypeError, ValueError):
        return True


@pytest.mark.timeout(400)
def test_ros_identification_piezo(spawn_node, tmp_path):
    """Reduced plan over ROS vs the same plan offline; YAML into the controller; bag replay."""
    import yaml

    from phaser_ros.core.design import ControllerConfig
    from phaser_ros.ros.testing import RosProbe

    act = spawn_node("actuator", "-p", "preset:=piezo", "-p", "rate_hz:=250.0")
    _wait_actuator(act)
    # the shipped limits (5 % lost or held per window, no margin run off the plan); margin runs
    # whose commands departed from the plan are played again by identify itself. Before that,
    # holds in the margin runs moved the loop-shaping design: M +17 % in CI at "0.00 %" lost
    # (a skipped command hidden by the window's one-sample allowance), +54 % at 0.80 % held,
    # 3.6x and 71x with 3 CPU hogs beside it. A refused run is rerun, as identify's refusal
    # tells its user to; any other refusal fails the test.
    def run(attempt):
        out = tmp_path / f"ros{attempt}.yaml"
        code = I.main(RATE_250 + ["--max-phase-std-deg", "1.0", "--out", str(out),
                                  "--save-bag", str(tmp_path / f"run_bag{attempt}"),
                                  "--no-progress"])
        return code, out.with_suffix(".identification.json"), ""

    attempt, _, refusals = _rerun_refused_as_loaded(run)
    out, bag = tmp_path / f"ros{attempt}.yaml", tmp_path / f"run_bag{attempt}"
    ros_data = json.loads(out.with_suffix(".identification.json").read_text())
    print(f"\nidentification accepted on attempt {attempt + 1} (refused before: {refusals}); "
          f"worst window {ros_data['checks']['max_drop_percent']:.2f} % lost or held")
    off_yaml = tmp_path / "off.yaml"
    assert I.main(["--offline", "piezo", *RATE_250, "--out", str(off_yaml)]) == 0
    off_data = json.loads(off_yaml.with_suffix(".identification.json").read_text())
    np.testing.assert_allclose(_lags(ros_data), _lags(off_data), atol=0.5)
    tr = ros_data["transport"]
    assert tr["pairing"].startswith("exact")  # the simulated actuator echoes the applied command
    assert tr["paired"] >= 0.7 * off_data["transport"]["paired"]
    # the bag gives the same response (same samples, same pairing)
    js = tmp_path / "bag.json"
    assert I.main(["--from-bag", str(bag), "--json", str(js), "--rate-hz", "250",
                   "--band-hz", "0.1", "10", *LOADED, "--no-design"]) == 0  # the response only
    bag_data = json.loads(js.read_text())
    np.testing.assert_allclose(bag_data["response"]["phase_deg"], ros_data["response"]["phase_deg"],
                               atol=1e-9)
    # the controller node accepts the file
    ctl_node = spawn_node("controller", "--params-file", str(out))
    cfg = ControllerConfig.from_ros_params(yaml.safe_load(out.read_text()))
    from rcl_interfaces.srv import GetParameters

    with RosProbe("test_identify_probe") as probe:
        names = ["mode", "loop_gain", "table_angles_deg", "rate_hz"]
        probe.client.wait_for_service(GetParameters, "/controller/get_parameters", timeout_s=60.0)
        got = probe.client.get_parameters("/controller", names)
    assert got["mode"] == cfg.mode and got["loop_gain"] == pytest.approx(cfg.loop_gain)
    assert got["rate_hz"] == 250.0
    np.testing.assert_allclose(got["table_angles_deg"], cfg.table_angles_deg)
    assert ctl_node.alive()
    # closed loop of the ROS design vs the offline design: no worse than 25 %. The two
    # identifications differ by the transport's timing (a few held or estimated commands, the
    # rows the fit leaves out after them). Measured beside bench loop: 1.0035x, 1.0018x,
    # 1.0006x; with the fit's former smoothing 1e-2 and rows all at A=3.5 (its density
    # ill-determined between the amplitudes) 0.85x..1.63x, a CI failure.
    _assert_design_as_good(out, off_yaml)


#: what a run on a loaded machine may be refused for (and rerun)
REFUSALS_OF_A_LOADED_RUN = ("too many lost samples", "too many holds", "no data above",
                            "margin runs off the plan")


def _rerun_refused_as_loaded(run) -> tuple[int, str, list]:
    """``run(attempt) -> (exit code, identification JSON path, output)``, rerun while it is
    refused as a loaded machine's run (exit 1, every problem one of
    :data:`REFUSALS_OF_A_LOADED_RUN`), as identify's refusal tells its user to, at most
    :data:`IDENTIFY_ATTEMPTS` times; any other outcome than exit 0 fails the test.

    Returns ``(the accepted attempt, its output, the refusals before it)``.
    """
    refusals: list = []
    for attempt in range(IDENTIFY_ATTEMPTS):
        code, json_path, output = run(attempt)
        if code == 0:
            return attempt, output, refusals
        assert Path(json_path).exists(), (code, output)  # an abort writes no JSON
        problems = json.loads(Path(json_path).read_text())["checks"]["problems"]
        assert code == 1 and problems and all(p.startswith(REFUSALS_OF_A_LOADED_RUN)
                                              for p in problems), (code, problems, output)
        refusals.append(problems)
    pytest.fail(f"refused {IDENTIFY_ATTEMPTS} times as a loaded machine's run: {refusals}")


def _assert_design_as_good(ros_yaml: Path, off_yaml: Path) -> None:
    """The closed loop (2 Hz sine on the piezo) of the ROS design: M at most 25 % above the
    offline design's."""
    import yaml

    from phaser_ros.core.control import simulate_closed_loop
    from phaser_ros.core.design import ControllerConfig, make_controller
    from phaser_ros.core.measures import loop_measures
    from phaser_ros.core.signals import sine
    from phaser_ros.core.transducer import make_transducer

    cfgs = [ControllerConfig.from_ros_params(yaml.safe_load(p.read_text()))
            for p in (ros_yaml, off_yaml)]
    plant = make_transducer("piezo", fs_hz=250.0)
    _, r = sine(2.0, 1.0, 4.0, 250.0)
    ms = []
    for c in cfgs:
        res = simulate_closed_loop(make_controller(c), plant, r)
        ms.append(np.mean([lp.M for lp in loop_measures(r, res["y"], 250.0)[1:]]))
    a, b = (c.to_ros_params()["controller"]["ros__parameters"] for c in cfgs)
    differ = {k: (a[k], b.get(k)) for k in sorted(a)
              if k != "model_file" and _differs(a[k], b.get(k))}
    print(f"\nROS design M {ms[0]:.6g}, offline {ms[1]:.6g}; scalars that differ: {differ}")
    assert ms[0] <= 1.25 * ms[1], f"ROS design M {ms[0]:.6g} vs offline {ms[1]:.6g}: {differ}"


def _identify_stopped_in_margin_run(ros_child_env, out: Path, bag: Path,
                                    extra: tuple = (), also_stop: tuple = ()) -> tuple[int, str]:
    """identify (no design unless ``extra`` has --out) stopped by SIGSTOP for 40 ms when the
    A=2 margin run reaches 100 Hz (what it sends), with the processes ``also_stop`` (pids);
    ``(exit code, output)``."""
    design = ("--out", str(out)) if "--out" in extra else ("--no-design", "--json",
                                                            str(out.with_suffix(
                                                                ".identification.json")))
    cmd = [sys.executable, "-m", "phaser_ros.apps.identify", *RATE_250, *LOADED, *design,
           "--save-bag", str(bag), *(a for a in extra if a != "--out")]
    # (progress lines on stderr: one per segment)
    proc = subprocess.Popen(cmd, env=ros_child_env(), cwd=str(REPO), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True, text=True)
    lines: list[str] = []
    stopped = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            # under 3.5 samples per period: a departure there is played again
            if not stopped.is_set() and "margin A=2 f=100 Hz" in line:
                stopped.set()
                proc.send_signal(signal.SIGSTOP)
                for pid in also_stop:
                    os.kill(pid, signal.SIGSTOP)
                time.sleep(0.04)
                for pid in also_stop:
                    os.kill(pid, signal.SIGCONT)
                proc.send_signal(signal.SIGCONT)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        proc.wait(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(5.0)
    output = "".join(lines)
    assert stopped.is_set(), output
    return proc.returncode, output


@pytest.mark.timeout(600)
def test_ros_stalled_identify_remeasures_the_margin_run(spawn_node, ros_child_env, tmp_path):
    """identify stopped (SIGSTOP) for 40 ms in the A=2 margin run (at 100 Hz, 2.5 samples per
    period, where a departure is not estimated through: core/departures.py): the actuator
    holds its command for ~10 cycles; identify plays that run again after the plan, uses only
    clean margin measurements, and the bag replays the same (played) plan. (The design is
    compared with the offline one by test_ros_identification_piezo; a departure estimated
    through, by tests/test_departures.py.)"""
    act = spawn_node("actuator", "-p", "preset:=piezo", "-p", "rate_hz:=250.0")
    _wait_actuator(act)
    # a run refused as a loaded machine's (the re-measurements departed too) is rerun
    def run(attempt):
        out = tmp_path / f"ros{attempt}.yaml"
        # a reply to each sample (no lead): the stop reaches the plant
        code, output = _identify_stopped_in_margin_run(ros_child_env, out, tmp_path /
                                                       f"bag{attempt}", ("--lead-ms", "0"))
        return code, out.with_suffix(".identification.json"), output

    attempt, output, _ = _rerun_refused_as_loaded(run)
    out, bag = tmp_path / f"ros{attempt}.yaml", tmp_path / f"bag{attempt}"
    assert "re-measuring" in output, output
    data = json.loads(out.with_suffix(".identification.json").read_text())
    # the 100 Hz cell; any other cell played again departed in its first measurement too (the
    # stop's ring-down, or a late command of a loaded machine: one CI run played A=5 40 Hz
    # again), and none without a departure
    again = {tuple(k) for k in data["checks"]["margin_remeasured"]}
    first: dict = {}
    for s in data["segments"]:
        if s["kind"] == "margin":
            first.setdefault((s["amplitude"], s["frequency_hz"]), s)
    assert (2.0, 100.0) in again, again
    def unclean(s):  # departed, or too few samples for the lock-in (phase NaN, null in JSON)
        return s["departures"] > 0 or s["phase_deg"] is None or not math.isfinite(s["phase_deg"])

    assert all(not first[k]["used"] and unclean(first[k]) for k in again), \
        {k: first[k] for k in again}
    assert data["checks"]["margin_departures"] == 0
    assert len(data["plan"]["segments"]) > 22  # the plan as played: with its copies
    used = [s for s in data["segments"] if s["kind"] == "margin" and s["used"]]
    assert len(used) == 12 and all(s["departures"] == 0 for s in used)
    js = tmp_path / "bag.json"
    assert I.main(["--from-bag", str(bag), "--json", str(js), "--rate-hz", "250",
                   "--band-hz", "0.1", "10", *LOADED, "--no-design"]) == 0
    bag_data = json.loads(js.read_text())
    assert len(bag_data["plan"]["segments"]) == len(data["plan"]["segments"])
    # a cell estimated through a departure rests on the run's ARX fit, which sees every
    # sample: the bag's record and the live one agree to 1.3e-5 deg there (seen), the rest
    # to 1e-9
    np.testing.assert_allclose(bag_data["loop_response"]["phase_deg"],
                               data["loop_response"]["phase_deg"], atol=1e-3)


@pytest.mark.timeout(600)
def test_ros_commands_sent_ahead_ride_out_a_stall(spawn_node, ros_child_env, tmp_path):
    """--lead-ms 100 (25 ticks at 250 Hz) against an actuator queueing 64 commands: identify
    stopped for 40 ms as in the stalled test above, and then the actuator too (its loop
    catches the 10 ticks up, each with its queued command, stamped at its tick), leaves no
    departure there, so (2, 100 Hz) is not played again; the lags are the offline ones, the
    design as good; the bag pairs the same (by the tick stamps, detected from the lead)."""
    act = spawn_node("actuator", "-p", "preset:=piezo", "-p", "rate_hz:=250.0",
                     "-p", "command_queue:=64")
    _wait_actuator(act)

    def run(attempt):
        out = tmp_path / f"ahead{attempt}.yaml"
        code, output = _identify_stopped_in_margin_run(
            ros_child_env, out, tmp_path / f"bag{attempt}", ("--out", "--lead-ms", "100"),
            also_stop=(act.pid,))
        return code, out.with_suffix(".identification.json"), output

    attempt, output, _ = _rerun_refused_as_loaded(run)
    out, bag = tmp_path / f"ahead{attempt}.yaml", tmp_path / f"bag{attempt}"
    assert "commands sent 25 ticks (100 ms) ahead" in output, output
    data = json.loads(out.with_suffix(".identification.json").read_text())
    assert data["transport"]["commands_sent_ahead"] is True
    again = {tuple(k) for k in data["checks"]["margin_remeasured"]}
    assert (2.0, 100.0) not in again, output
    off_yaml = tmp_path / "off.yaml"
    assert I.main(["--offline", "piezo", *RATE_250, "--out", str(off_yaml)]) == 0
    off = json.loads(off_yaml.with_suffix(".identification.json").read_text())
    np.testing.assert_allclose(_lags(data), _lags(off), atol=0.5)
    _assert_design_as_good(out, off_yaml)
    js = tmp_path / "bag.json"
    assert I.main(["--from-bag", str(bag), "--json", str(js), "--rate-hz", "250",
                   "--band-hz", "0.1", "10", *LOADED, "--no-design"]) == 0
    bag_data = json.loads(js.read_text())
    assert bag_data["transport"]["commands_sent_ahead"] is True
    np.testing.assert_allclose(bag_data["response"]["phase_deg"], data["response"]["phase_deg"],
                               atol=1e-3)


def test_lead_needs_an_actuator_that_queues(spawn_node, capsys):
    """An explicit --lead-ms the actuator cannot queue is refused before anything moves; the
    default lead (100 ms) is fitted to the actuator's queue: all of it with a queue of 512
    (what identify at 1 kHz wants), what a small one holds, none (a reply to each sample)
    without a queue (the actuator's default)."""
    nodes = {"act_none": None, "act_small": "30", "act_default": "512"}
    for name, queue in nodes.items():
        spawn_node("actuator", "-r", f"__node:={name}", "-r", f"__ns:=/{name}",
                   "-p", "preset:=piezo", "-p", "rate_hz:=250.0",
                   *(("-p", f"command_queue:={queue}") if queue else ()))
    assert I.main([*RATE_250, "--command-topic", "/act_none/command", "--displacement-topic",
                   "/act_none/displacement", "--applied-topic", "/act_none/command_applied",
                   "--actuator-node", "/act_none/act_none", "--lead-ms", "40", "--no-design",
                   "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "command_queue 0" in err and "-p command_queue:=" in err, err
    plan = types.SimpleNamespace(fs_hz=250.0)  # all _lead_ticks reads of the plan

    def lead(node: str, *extra: str) -> tuple[int, str]:
        args = I._parser().parse_args(["--actuator-node", f"/{node}/{node}", *extra])
        ticks = I._lead_ticks(args, plan)
        return ticks, capsys.readouterr().err

    ticks, err = lead("act_default")
    assert ticks == 25 and "commands sent 25 ticks (100 ms) ahead" in err, err
    ticks, err = lead("act_small")  # (30 - 8) // 2 ticks: a burst after a stall fits too
    assert ticks == 11 and "commands sent 11 ticks (44 ms) ahead" in err, err
    ticks, err = lead("act_none")
    assert ticks == 0 and "commands not sent ahead" in err and "command_queue 0" in err, err
    with pytest.raises(I._Exit, match="needs an actuator that queues at least 58"):
        lead("act_small", "--lead-ms", "100")


@pytest.mark.timeout(300)
def test_ros_identification_sma_time_compressed(spawn_node, tmp_path):
    """SMA at 200 Hz on a plan 50x faster than the paper's (0.5, 1 Hz): lags as offline (1 deg).

    The thermal lag is several degrees at these frequencies, so the flat
    tolerance is widened to 20 deg for this plan; the real plan (0.01 Hz)
    is checked offline (tests of reproduce and above).
    """
    proc = spawn_node("actuator", "-p", "preset:=sma")
    _wait_actuator(proc)
    # --no-design: the lags are what this test compares; the design search (~90 s per run
    # on this machine) is checked offline and by the piezo run over ROS
    plan = ["--amplitudes", "0.85", "1.0", "1.2", "--frequencies", "0.5", "1.0", "--band-hz",
            "0.1", "5", "--flat-tol-deg", "20", "--allow-extrapolated-margins", "--no-design"]
    js = tmp_path / "sma_ros.json"
    assert I.main(plan + LOADED + ["--json", str(js), "--no-progress"]) == 0
    js2 = tmp_path / "sma_off.json"
    assert I.main(["--offline", "sma", *plan, "--json", str(js2)]) == 0
    a = json.loads(js.read_text())
    b = json.loads(js2.read_text())
    assert "config" not in a and "config" not in b and a["checks"]["ok"] and b["checks"]["ok"]
    np.testing.assert_allclose(a["response"]["phase_deg"], b["response"]["phase_deg"], atol=1.0)


def test_no_design_refuses_out(tmp_path, capsys):
    assert I.main(["--offline", "piezo", "--no-design", "--out", str(tmp_path / "x.yaml")]) == 2
    assert "--no-design" in capsys.readouterr().err and not (tmp_path / "x.yaml").exists()


def _wait_until(predicate, timeout_s: float, what: str) -> None:
    """Poll ``predicate`` (the probe spins in its own thread) until true or the timeout."""
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.02)


def _at_rest(rec) -> bool:
    return len(rec.items) >= 5 and rec.items[-5:] == [0.0] * 5


def _command_recorder():
    from msg_defs.msg import StampedScalar
    from phaser_ros.ros.qos import CONTROL_QOS
    from phaser_ros.ros.testing import RosProbe

    from rclpy.qos import QoSProfile

    probe = RosProbe("test_identify_cmd_probe")
    # CONTROL_QOS with a deep queue: with depth 1 a probe thread slowed by a loaded machine
    # takes only the newest command now and then, and may see fewer than 5 of the final rests
    deep = QoSProfile(history=CONTROL_QOS.history, depth=1000,
                      reliability=CONTROL_QOS.reliability, durability=CONTROL_QOS.durability)
    rec = probe.record(StampedScalar, "command", deep, transform=lambda m: m.value)
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            probe.executor.spin_once(timeout_sec=0.05)

    th = threading.Thread(target=spin, daemon=True)
    th.start()

    def close():
        stop.set()
        th.join(2.0)
        probe.close()

    return rec, close


@pytest.mark.timeout(200)
def test_abort_on_excessive_displacement_returns_to_rest(piezo_actuator, tmp_path):
    rec, close = _command_recorder()
    try:
        out = tmp_path / "never.yaml"
        code = I.main(PIEZO_PLAN + ["--max-displacement", "0.3", "--out", str(out), "--no-progress",
                                    "--ramp-s", "0.2"])
        _wait_until(lambda: _at_rest(rec), 10.0, "the rest command on /command")
    finally:
        close()
    assert code == 3
    assert not out.exists()
    vals = rec.items
    assert vals and max(abs(v) for v in vals) > 0.1  # it did excite
    assert _at_rest(rec)  # and ended at rest


@pytest.mark.timeout(200)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sigint_returns_to_rest(piezo_actuator, ros_child_env, tmp_path, sig):
    """Ctrl-C (SIGINT) or SIGTERM mid-run: status 3, the command ramps back to rest."""
    rec, close = _command_recorder()
    try:
        cmd = [sys.executable, "-m", "phaser_ros.apps.identify", *PIEZO_PLAN, "--no-progress",
               "--out", str(tmp_path / "x.yaml")]
        proc = subprocess.Popen(cmd, env=ros_child_env(), cwd=str(REPO), stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, start_new_session=True)
        try:
            _wait_until(lambda: any(abs(v) > 0.2 for v in rec.items) or proc.poll() is not None,
                        90.0, "identify to start exciting")
            assert proc.poll() is None, proc.stdout.read().decode()
            proc.send_signal(sig)
            output = proc.communicate(timeout=60)[0].decode()
        finally:
            if proc.poll() is None:
                proc.kill()
        _wait_until(lambda: _at_rest(rec), 10.0, "the rest command on /command")
    finally:
        close()
    assert proc.returncode == 3, output
    assert "interrupted" in output
    assert not (tmp_path / "x.yaml").exists()


@pytest.mark.timeout(200)
def test_stalled_actuator_aborts(spawn_node, tmp_path):
    proc = spawn_node("actuator", "-p", "preset:=piezo")
    _wait_actuator(proc)
    rec, close = _command_recorder()
    result = {}

    def run():
        result["code"] = I.main(PIEZO_PLAN + ["--no-progress", "--stall-timeout-s", "0.5"])

    th = threading.Thread(target=run)
    try:
        th.start()
        _wait_until(lambda: any(abs(v) > 0.2 for v in rec.items), 90.0,
                    "identify to start exciting")
        proc.proc.kill()  # the actuator dies mid-run
        th.join(30.0)
        _wait_until(lambda: _at_rest(rec), 10.0, "the rest command on /command")
    finally:
        close()
    assert result.get("code") == 3
