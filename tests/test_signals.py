"""Tests of phaser_ros.core.signals (setpoints and test plans).

Each test states the property it checks and its tolerance.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from phaser_ros.core.measures import find_reversals, loop_measures, segment_loops
from phaser_ros.core.signals import (
    SetpointGenerator,
    fig18_continuous,
    fig18_plateaus,
    log_sweep,
    sine,
    stepped_sine_plan,
    steps,
    triangle,
)


def test_sine_starts_at_minimum_and_has_the_right_frequency():
    """sine: r(0) = offset - A (a reversal), extrema +-A at half periods (1e-12)."""
    t, r = sine(2.0, 5.0, 1.0, 1000.0, offset=0.5)
    assert t.size == 1001 and t[-1] == 1.0
    assert r[0] == pytest.approx(-1.5, abs=1e-12)
    assert r[100] == pytest.approx(2.5, abs=1e-12)  # max at T/2 = 0.1 s
    assert r.max() == pytest.approx(2.5, abs=1e-12) and r.min() == pytest.approx(-1.5, abs=1e-12)
    idx, kind = find_reversals(r)
    assert idx.tolist() == list(range(0, 1001, 100))[:-1]
    _, r90 = sine(1.0, 1.0, 1.0, 100.0, phase_deg=90.0)
    assert_allclose(r90, np.sin(2 * np.pi * np.arange(101) / 100.0), atol=1e-12)


def test_sine_loops_are_clean_from_the_first_maximum():
    """Starting at the minimum, every max -> min -> max of a sine is a full period loop."""
    t, r = sine(1.0, 2.0, 3.0, 1000.0)
    loops = segment_loops(r)
    assert loops == [(250 + 500 * i, 500 + 500 * i, 750 + 500 * i) for i in range(5)]


def test_triangle_is_linear_between_extrema():
    """triangle: starts at the minimum, constant slope 4 A f between extrema (1e-12)."""
    t, r = triangle(1.5, 2.0, 1.0, 1000.0, offset=1.0)
    assert r[0] == pytest.approx(-0.5) and r[250] == pytest.approx(2.5)
    slope = np.diff(r[:250]) * 1000.0
    assert_allclose(slope, 4 * 1.5 * 2.0, rtol=1e-9)
    assert r.min() == pytest.approx(-0.5) and r.max() == pytest.approx(2.5)


def test_steps_hold_each_level():
    """steps: each level held round(hold_s * fs) samples, plus the offset."""
    t, r = steps([0.0, 1.0, -2.0], [0.01, 0.02, 0.03], 1000.0, offset=0.5)
    assert r.tolist() == [0.5] * 10 + [1.5] * 20 + [-1.5] * 30
    assert_allclose(t, np.arange(60) / 1000.0)


def test_log_sweep_instantaneous_frequency():
    """log_sweep: starts at the minimum; zero-crossing frequency ~ f1 (f2/f1)^(t/T) within 2 %."""
    fs = 2000.0
    t, r = log_sweep(1.0, 1.0, 20.0, 10.0, fs)
    assert r[0] == -1.0
    zc = np.flatnonzero(np.diff(np.signbit(r)))
    tz = t[zc]
    f_meas = 0.5 / np.diff(tz)
    f_true = 1.0 * 20.0 ** (0.5 * (tz[1:] + tz[:-1]) / 10.0)
    assert_allclose(f_meas, f_true, rtol=0.02)


def test_fig18_continuous_decays_and_speeds_up():
    """fig18_continuous: loop amplitudes decrease and loop periods shorten monotonically."""
    t, r = fig18_continuous(3.0, 0.5, 0.5, 4.0, 8.0, 1000.0)
    assert r[0] == pytest.approx(-3.0)
    res = loop_measures(r, r, 1000.0)
    amps = np.array([x.amplitude for x in res])
    periods = np.array([x.period_s for x in res])
    assert len(res) > 5
    assert np.all(np.diff(amps) < 0)
    assert np.all(np.diff(periods) < 0)


def test_fig18_plateaus_hold_whole_clean_loops():
    """fig18_plateaus: each plateau [start, stop) holds exactly `periods` loops of amplitude A
    (exact, reversals on samples) and period 1/f; the signal starts and ends at a minimum and
    is continuous (no jump at plateau changes)."""
    fs = 1000.0
    amps, freqs = [3.0, 2.0, 1.0, 0.5], [0.5, 1.0, 2.0, 4.0]
    t, r, plateaus = fig18_plateaus(amps, freqs, 3, fs, offset=0.2)
    assert r[0] == pytest.approx(0.2 - 3.0) and r[-1] == pytest.approx(0.2 - 0.5)
    loops = loop_measures(r, r, fs)
    for p, a, f in zip(plateaus, amps, freqs):
        inside = [x for x in loops if x.start >= p.start and x.end < p.stop]
        assert len(inside) == 3 == p.periods
        assert inside[0].start == p.start and inside[-1].end == p.stop - 1
        for x in inside:
            assert x.amplitude == pytest.approx(a, abs=1e-12)
            # reversal instants are fitted between samples; at a plateau change two sines
            # of different curvature meet at the maximum, which puts it within a sample
            assert x.period_s == pytest.approx(1.0 / f, abs=1.0 / fs)
        assert p.frequency_hz == f == p.requested_frequency_hz and p.amplitude == a
        assert r[p.slice].max() == pytest.approx(0.2 + a, abs=1e-12)
    # decreasing amplitudes: loops between plateaus are transitions, one per change
    assert len(loops) == 4 * 3 + 3
    # continuity: no sample step beyond the steepest half-cosine (max slope of a leg from
    # +A_j to -A_j+1 in half a period of f_j+1 is (A_j + A_j+1) pi f_j+1)
    steepest = max([(a0 + a1) * np.pi * f1 for a0, a1, f1 in zip(amps, amps[1:], freqs[1:])]
                   + [2 * np.pi * a * f for a, f in zip(amps, freqs)])
    assert np.max(np.abs(np.diff(r))) <= steepest / fs * (1 + 1e-9)


def test_fig18_plateaus_snap_reports_realized_frequency():
    """snap=True rounds half periods to samples and reports fs / (2 round(fs / 2f))."""
    t, r, pl = fig18_plateaus([1.0, 0.5], [3.0, 7.0], 4, fs_hz=100.0)
    assert pl[0].frequency_hz == pytest.approx(100.0 / (2 * 17))
    assert pl[1].frequency_hz == pytest.approx(100.0 / (2 * 7))
    assert pl[1].requested_frequency_hz == 7.0
    t2, r2, pl2 = fig18_plateaus([1.0, 0.5], [3.0, 7.0], 4, fs_hz=100.0, snap=False)
    assert pl2[0].frequency_hz == 3.0
    loops = [x for x in loop_measures(r2, r2, 100.0) if pl2[1].start <= x.start < pl2[1].stop]
    assert loops[0].amplitude == pytest.approx(0.5, rel=0.05)  # reversals between samples


@pytest.mark.parametrize("kwargs,msg", [
    (dict(amplitudes=[1.0], frequencies_hz=[1.0, 2.0], fs_hz=100.0), "same length"),
    (dict(amplitudes=[1.0], frequencies_hz=[1.0], periods_per_plateau=2, fs_hz=100.0),
     "periods_per_plateau must be an integer >= 3, got 2"),
    (dict(amplitudes=[1.0], frequencies_hz=[1.0]), "fs_hz is required"),
    (dict(amplitudes=[1.0], frequencies_hz=[60.0], fs_hz=100.0), "frequencies_hz\\[0\\]=60.0 Hz is not below"),
    (dict(amplitudes=[-1.0], frequencies_hz=[1.0], fs_hz=100.0), "amplitudes\\[0\\]"),
    (dict(amplitudes=[], frequencies_hz=[], fs_hz=100.0), "non-empty"),
])
def test_fig18_plateaus_rejects_bad_input(kwargs, msg):
    """Bad plateau specifications raise ValueError naming the value."""
    with pytest.raises(ValueError, match=msg):
        fig18_plateaus(**kwargs)


def test_stepped_sine_plan_segments():
    """stepped_sine_plan: per amplitude, per frequency; measurement windows span `periods` periods
    to within a sample; lock-in over each window returns A (1e-3) and zero phase vs the formula."""
    fs = 1000.0
    amps, freqs = [0.5, 2.0], [1.0, 3.0, 7.0]
    t, r, segs = stepped_sine_plan(amps, freqs, 3, fs, settle_periods=2)
    assert [(s.amplitude, s.frequency_hz) for s in segs] == [(a, f) for a in amps for f in freqs]
    for s in segs:
        n = s.stop - s.measure_start
        assert abs(n - 3 * fs / s.frequency_hz) <= 1
        assert abs(s.measure_start - s.start - 2 * fs / s.frequency_hz) <= 0.5
        assert r[s.start] == pytest.approx(-s.amplitude, abs=1e-12)
        seg = r[s.measure_slice]
        tt = np.arange(s.measure_start, s.stop) / fs - s.start / fs
        ref = -s.amplitude * np.cos(2 * np.pi * s.frequency_hz * tt)
        assert_allclose(seg, ref, atol=1e-12)
    # continuity between segments (half-cosine transitions), bounded derivative
    assert np.max(np.abs(np.diff(r))) < 2 * np.pi * 7.0 * 2.0 / fs * 1.01
    with pytest.raises(ValueError, match="periods must be an integer >= 1, got 0"):
        stepped_sine_plan([1.0], [1.0], 0, fs)
    _, _, segs2 = stepped_sine_plan([1.0], [1.0], (1, 2), fs)
    assert (segs2[0].settle_periods, segs2[0].measure_periods) == (1, 2)


@pytest.mark.parametrize("call,msg", [
    (lambda: sine(1.0, 600.0, 1.0, 1000.0), "f_hz=600.0 Hz is not below the Nyquist"),
    (lambda: sine(np.nan, 1.0, 1.0, 1000.0), "amplitude must be a finite number, got nan"),
    (lambda: sine(1.0, 1.0, -1.0, 1000.0), "duration_s must be a positive finite number, got -1.0"),
    (lambda: log_sweep(1.0, 10.0, 1.0, 1.0, 100.0), "f1_hz must be below f2_hz"),
    (lambda: log_sweep(1.0, 1.0, 60.0, 1.0, 100.0), "f2_hz=60.0 Hz is not below"),
    (lambda: steps([1.0, 2.0], [0.1, 0.2, 0.3], 100.0), "one value per level"),
    (lambda: steps([1.0], 0.001, 100.0), "shorter than one sample"),
    (lambda: triangle(1.0, 1.0, 1.0, 0.0), "fs_hz must be a positive finite number, got 0.0"),
])
def test_bad_input_raises_value_error(call, msg):
    """Bad parameters raise ValueError naming the offending value."""
    with pytest.raises(ValueError, match=msg):
        call()


# --------------------------------------------------------------------------
# streaming generator == batch

FS = 200.0
CASES = [
    (dict(kind="sine", amplitude=1.5, frequency_hz=2.0, offset=0.3, phase_deg=10.0),
     lambda: sine(1.5, 2.0, 5.0, FS, 0.3, 10.0)),
    (dict(kind="triangle", amplitude=0.7, frequency_hz=3.0, offset=-0.2, phase_deg=45.0),
     lambda: triangle(0.7, 3.0, 5.0, FS, -0.2, 45.0)),
    (dict(kind="steps", levels=[0.0, 1.0, -1.0, 0.5], hold_s=0.75, fs_hz=FS, offset=0.1),
     lambda: steps([0.0, 1.0, -1.0, 0.5], 0.75, FS, 0.1)),
    (dict(kind="fig18", amplitudes=[2.0, 1.0, 0.5], frequencies_hz=[0.5, 1.3, 3.0], fs_hz=FS,
          offset=0.2), lambda: fig18_plateaus([2.0, 1.0, 0.5], [0.5, 1.3, 3.0], 3, FS, 0.2)),
    (dict(kind="fig18", amplitudes=[2.0, 1.0], frequencies_hz=[0.7, 1.3], fs_hz=FS, snap=False),
     lambda: fig18_plateaus([2.0, 1.0], [0.7, 1.3], 3, FS, snap=False)),
    (dict(kind="fig18_continuous", amplitude=2.0, frequency_hz=0.5, amplitude_end=0.5, f_end_hz=3.0,
          duration_s=6.0, offset=0.1), lambda: fig18_continuous(2.0, 0.5, 0.5, 3.0, 6.0, FS, 0.1)),
    (dict(kind="sweep", amplitude=1.0, frequency_hz=0.5, f2_hz=20.0, duration_s=4.0),
     lambda: log_sweep(1.0, 0.5, 20.0, 4.0, FS)),
    (dict(kind="stepped_sine", amplitudes=[0.5, 1.0], frequencies_hz=[1.0, 2.5], periods=2,
          settle_periods=1, fs_hz=FS), lambda: stepped_sine_plan([0.5, 1.0], [1.0, 2.5], 2, FS,
                                                                  settle_periods=1)),
]


@pytest.mark.parametrize("params,batch", CASES, ids=[c[0]["kind"] for c in CASES])
def test_generator_equals_batch(params, batch):
    """SetpointGenerator.value(k / fs) equals sample k of the batch function (1e-12 x scale)."""
    out = batch()
    t, r = out[0], out[1]
    params = dict(params)
    gen = SetpointGenerator(params.pop("kind"), **params)
    v = np.array([gen.value(k / FS) for k in range(t.size)])
    assert_allclose(v, r, rtol=0, atol=1e-12 * max(1.0, np.abs(r).max()))
    if gen.duration_s is not None:  # finite kinds hold their final value
        assert gen.value(gen.duration_s + 10.0) == pytest.approx(r[-1], abs=1e-12)


def test_generator_repeat_and_errors():
    """repeat=True restarts a finite signal; bad kind/time/parameters raise ValueError."""
    g = SetpointGenerator("stepped_sine", amplitudes=[1.0], frequencies_hz=[1.0], periods=1,
                          settle_periods=0, fs_hz=100.0, repeat=True)
    assert g.duration_s == 1.0
    assert g.value(1.25) == pytest.approx(g.value(0.25), abs=1e-12)
    with pytest.raises(ValueError, match="kind must be one of"):
        SetpointGenerator("square")
    with pytest.raises(ValueError, match="t_s must be a finite time >= 0, got -1.0"):
        SetpointGenerator("sine").value(-1.0)
    with pytest.raises(ValueError, match="unknown parameters for kind 'sine': \\['bogus'\\]"):
        SetpointGenerator("sine", bogus=1)
    with pytest.raises(ValueError, match="frequency_hz=600.0 Hz is not below"):
        SetpointGenerator("sine", frequency_hz=600.0, fs_hz=1000.0)
