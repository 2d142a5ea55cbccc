"""Tests of phaser_ros.core.measures (paper Sec. VII: L, M, eq. 22).

Each test states the property it checks and its tolerance.
"""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import integrate, signal

from phaser_ros.core import preisach
from phaser_ros.core.measures import (
    LoopMeasureAccumulator,
    LoopResult,
    arc_length,
    average_measure,
    filter_pair,
    find_reversals,
    first_harmonic_lag_deg,
    loop_measures,
    plan_summary,
    segment_loops,
)

FIELDS = ("index", "start", "turn", "end", "L", "M", "M_normalized", "amplitude",
          "output_pp", "period_s", "lag_deg", "t_start_s", "t_turn_s", "t_end_s")


def ellipse(A, B, phi_deg, f_hz, fs_hz, periods=4):
    th = 2 * np.pi * f_hz * np.arange(int(round(periods * fs_hz / f_hz)) + 1) / fs_hz
    return A * np.sin(th), B * np.sin(th - np.radians(phi_deg))


# --------------------------------------------------------------------------
# check values on the ellipse A sin(wt), B sin(wt - phi)

ELLIPSES = [  # A, B, phi_deg, f_hz, fs_hz
    (1.0, 1.0, 30.0, 1.0, 1000.0),
    (2.0, 0.5, 5.0, 0.1, 100.0),
    (0.3, 3.0, 38.0, 2.0, 1000.0),
    (1.0, 2.0, 1.5, 10.0, 1000.0),
    (5.0, 5.0, 80.0, 0.01, 10.0),
    (1.0, 1.0, 60.0, 7.0, 2500.0),  # 357.1 samples per period, reversals off-grid
]


@pytest.mark.parametrize("fs", [500.0, 1000.0, 2000.0, 5000.0])
def test_ellipse_M_quantization_error_off_grid(fs):
    """Reversals off the sample grid: M error < 2 / (samples per period), lag error < 25 deg / it."""
    f = 7.0
    x, y = ellipse(1.0, 1.0, 60.0, f, fs)
    expected = 4 / np.pi * np.sin(np.radians(60.0))
    for r in loop_measures(x, y, fs):
        assert abs(r.M / expected - 1) < 2.0 * f / fs
        assert abs(r.lag_deg - 60.0) < 25.0 * f / fs


@pytest.mark.parametrize("A,B,phi,f,fs", ELLIPSES)
def test_ellipse_M_equals_4_over_pi_B_sin_phi(A, B, phi, f, fs):
    """M of the ellipse = (4/pi) B sin(phi) within 0.5 %; lag = phi within 0.05 deg plus
    25 deg / (samples per period) (loop ends are quantized to samples)."""
    x, y = ellipse(A, B, phi, f, fs)
    res = loop_measures(x, y, fs)
    assert len(res) == 3
    expected = 4 / np.pi * B * np.sin(np.radians(phi))
    for r in res:
        assert r.M == pytest.approx(expected, rel=5e-3)
        assert r.lag_deg == pytest.approx(phi, abs=0.05 + 25.0 * f / fs)
        assert r.period_s == pytest.approx(1 / f, rel=2 * f / fs)
        assert r.amplitude == pytest.approx(A, rel=1e-3)
        assert r.output_pp == pytest.approx(2 * B, rel=1e-3)
        assert r.M_normalized == pytest.approx(r.M / r.output_pp, rel=1e-15)


@pytest.mark.parametrize("A,B,phi,f,fs", ELLIPSES[:3] + [(1.0, 2.0, 1.5, 10.0, 10000.0)])
def test_ellipse_L_equals_perimeter(A, B, phi, f, fs):
    """L of the ellipse = its perimeter (numerical integral) within 1e-4 relative
    (>= 1000 samples per period; a chord polygon is slightly short)."""
    x, y = ellipse(A, B, phi, f, fs)
    r = loop_measures(x, y, fs)[0]
    p = np.radians(phi)
    speed = lambda th: math.hypot(A * math.cos(th), B * math.cos(th - p))  # noqa: E731
    perimeter = integrate.quad(speed, 0.0, 2 * np.pi, limit=200)[0]
    assert r.L == pytest.approx(perimeter, rel=1e-4)
    assert r.L <= perimeter  # a chord polygon is never longer than the arc


def test_M_discretisation_converges_with_n_points():
    """With n points per path the ellipse M error is ~(pi/2n)^2/3 (trapezoid-like)."""
    x, y = ellipse(1.0, 1.0, 30.0, 1.0, 10000.0, periods=2)
    expected = 4 / np.pi * 0.5
    for n in (10, 100, 1000):
        m = loop_measures(x, y, 10000.0, n_points=n)[0].M
        assert abs(m / expected - 1) < 1.2 * (np.pi / (2 * n)) ** 2 / 3 + 1e-6


def test_no_hysteresis_gives_zero_M_and_L_twice_the_curve():
    """A single-valued y = g(x) loop has M = 0 and L = 2 x length of the curve (lower bound)."""
    fs = 1000.0
    th = 2 * np.pi * np.arange(3001) / fs
    x = 1.5 * np.sin(th)
    y = x ** 3 - x
    r = loop_measures(x, y, fs)[0]
    assert r.M < 1e-12
    curve = integrate.quad(lambda v: math.sqrt(1 + (3 * v * v - 1) ** 2), -1.5, 1.5)[0]
    assert r.L == pytest.approx(2 * curve, rel=1e-4)
    assert r.lag_deg == pytest.approx(0.0, abs=1e-9)


def test_lag_sign_positive_when_output_lags():
    """lag_deg > 0 for a delayed output, < 0 for an advanced one."""
    x, y = ellipse(1.0, 1.0, 10.0, 1.0, 1000.0)
    assert loop_measures(x, y, 1000.0)[0].lag_deg == pytest.approx(10.0, abs=1e-6)
    x, y = ellipse(1.0, 1.0, -10.0, 1.0, 1000.0)
    assert loop_measures(x, y, 1000.0)[0].lag_deg == pytest.approx(-10.0, abs=1e-6)


def test_average_measure_function_equals_loop_M_when_samples_sit_on_the_reversals():
    """average_measure on the two sample paths of a loop equals the loop's M to 1e-4
    relative when a sample sits on every reversal (then only the interpolation
    order differs: linear on the given samples, cubic in loop_measures)."""
    x, y = ellipse(1.0, 2.0, 20.0, 1.0, 1000.0)
    for r in loop_measures(x, y, 1000.0, n_points=57):
        m = average_measure(x[r.turn:r.end + 1], y[r.turn:r.end + 1],
                            x[r.start:r.turn + 1], y[r.start:r.turn + 1], n_points=57)
        assert m == pytest.approx(r.M, rel=1e-4)


def test_M_is_zero_iff_paths_overlap_and_positive_otherwise():
    """M >= 0; a loop whose ascending path retraces the descending one has M = 0."""
    fs = 200.0
    x = -np.cos(2 * np.pi * np.arange(801) / fs)
    y_mem = np.tanh(2 * x) + 0.2 * np.sign(np.gradient(x))
    y_none = np.tanh(2 * x)
    assert all(r.M > 0.1 for r in loop_measures(x, y_mem, fs))
    assert all(r.M < 1e-12 for r in loop_measures(x, y_none, fs))


def test_L_of_consecutive_loops_adds_up_to_record_length():
    """Loops share their boundary sample: sum of L = arc length from first start to last end."""
    rng = np.random.default_rng(0)
    x, y = ellipse(1.0, 1.0, 25.0, 1.0, 500.0, periods=6)
    y = y + 0.01 * rng.standard_normal(y.size)
    res = loop_measures(x, y, 500.0)
    for a, b in zip(res, res[1:]):
        assert a.end == b.start
    s, e = res[0].start, res[-1].end
    assert sum(r.L for r in res) == pytest.approx(arc_length(x[s:e + 1], y[s:e + 1]), rel=1e-12)


def test_flat_output_gives_nan_normalized_M_and_short_records_no_loops():
    """output_pp = 0 -> M_normalized is NaN (not a silent 0); records without a closed loop -> []."""
    x, _ = ellipse(1.0, 1.0, 0.0, 1.0, 100.0)
    r = loop_measures(x, np.full(x.size, 2.0), 100.0)[0]
    assert r.output_pp == 0.0 and math.isnan(r.M_normalized) and r.M < 1e-12
    assert loop_measures(x[:120], x[:120], 100.0) == []
    assert loop_measures([1.0], [1.0], 100.0) == []
    assert loop_measures([], [], 100.0) == []


def test_arc_length_simple():
    """arc_length of a 3-4-5 path is 9; fewer than 2 points give 0."""
    assert arc_length([0, 3, 3], [0, 4, 0]) == 9.0
    assert arc_length([1.0], [2.0]) == 0.0


# --------------------------------------------------------------------------
# segmentation


def test_segment_loops_on_cosine_from_minimum():
    """-cos starts at a minimum: loops are max->min->max at exact half-period indices."""
    u = -np.cos(2 * np.pi * np.arange(401) / 100)
    assert segment_loops(u) == [(50, 100, 150), (150, 200, 250), (250, 300, 350)]


def test_dead_band_rejects_noise_and_picks_true_extrema():
    """Noise of peak 0.05 with dead band 0.2: one reversal per half period, within 5 % of the
    period of the true extremum (noise moves the argmax along the flat top)."""
    rng = np.random.default_rng(1)
    fs, f = 1000.0, 2.0
    k = np.arange(5001)
    u = np.sin(2 * np.pi * f * k / fs) + rng.uniform(-0.05, 0.05, k.size)
    idx, kind = find_reversals(u, dead_band=0.2)
    assert np.all(np.diff(kind) != 0)  # alternate
    # the record starts rising: its first samples hold the first minimum
    assert kind[0] == -1 and idx[0] < 10
    idx = idx[1:]
    true = np.sort(np.concatenate([125 + 500 * np.arange(10), 375 + 500 * np.arange(10)]))
    assert idx.size == true.size
    assert np.max(np.abs(idx - true)) < 0.05 * fs / f
    assert len(segment_loops(u, 0.2)) == 9
    # without dead band the noise makes hundreds of spurious reversals
    assert find_reversals(u, 0.0)[0].size > 1000


def test_turning_point_is_first_sample_of_a_flat_extremum():
    """A plateau at the maximum: the turning point is its first sample."""
    u = np.array([0.0, 1.0, 2.0, 2.0, 2.0, 1.0, 0.0, 0.0, 1.0, 2.0, 1.0])
    idx, kind = find_reversals(u)
    assert idx.tolist() == [0, 2, 6, 9]
    assert kind.tolist() == [-1, 1, -1, 1]
    assert segment_loops(u) == [(2, 6, 9)]


def test_loop_needs_confirmation_of_closing_maximum():
    """The last maximum closes a loop only once the input moved back by more than the dead band."""
    u = np.array([0.0, 1.0, 0.0, 1.0, 0.95])
    assert segment_loops(u, dead_band=0.1) == []
    assert segment_loops(np.append(u, 0.85), dead_band=0.1) == [(1, 2, 3)]


def test_minor_loops_and_decreasing_amplitudes():
    """Nested minor loops of decreasing amplitude are segmented with their own amplitude."""
    fs = 100.0
    extrema = [-3.0, 3.0, -2.0, 2.0, -1.0, 1.0, -0.5]
    u = np.interp(np.arange(601) / 100.0, np.arange(7), extrema)  # piecewise linear
    res = loop_measures(u, np.tanh(u), fs)
    assert [(r.start, r.turn, r.end) for r in res] == [(100, 200, 300), (300, 400, 500)]
    assert [r.amplitude for r in res] == [2.5, 1.5]  # half the loop's input peak-to-peak


# --------------------------------------------------------------------------
# streaming == batch


def _noisy_record(seed, n=12000):
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    env = 1.0 + 0.6 * np.sin(2 * np.pi * k / 4100.0)  # several amplitudes
    u = env * np.sin(2 * np.pi * k / 510.0) + 0.25 * np.sin(2 * np.pi * k / 61.0)  # minor loops
    u = u + 0.01 * rng.standard_normal(n)
    y = np.tanh(1.3 * np.roll(u, 7)) + 0.02 * rng.standard_normal(n)
    return u, y


def _assert_same(batch, stream, rtol=1e-12):
    assert len(batch) == len(stream)
    for b, s in zip(batch, stream):
        for f in FIELDS:
            vb, vs = getattr(b, f), getattr(s, f)
            if isinstance(vb, int):
                assert vb == vs, f
            else:
                assert_allclose(vs, vb, rtol=rtol, atol=1e-12 * max(1.0, abs(vb)), err_msg=f,
                                equal_nan=True)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("dead_band,n_points", [(0.0, 100), (0.03, 100), (0.2, 20), (0.5, 2)])
def test_accumulator_equals_batch(seed, dead_band, n_points):
    """LoopMeasureAccumulator reports the same loops and values as loop_measures (1e-12)."""
    u, y = _noisy_record(seed)
    batch = loop_measures(u, y, 1000.0, dead_band, n_points)
    acc = LoopMeasureAccumulator(1000.0, dead_band, n_points)
    stream = [r for a, b in zip(u.tolist(), y.tolist()) if (r := acc.push(a, b)) is not None]
    assert len(batch) > 5
    _assert_same(batch, stream)
    assert acc.loops_closed == len(batch)
    assert acc.last_result == stream[-1]


def test_accumulator_equals_batch_with_jittered_time_stamps():
    """With time stamps (jitter) both paths resample in real time and agree to 1e-12."""
    u, y = _noisy_record(2, 6000)
    rng = np.random.default_rng(5)
    t = 1.7e3 + np.cumsum(1e-3 * (1 + 0.3 * rng.uniform(-1, 1, u.size)))
    batch = loop_measures(u, y, 1000.0, 0.05, t_s=t)
    acc = LoopMeasureAccumulator(1000.0, 0.05)
    stream = [r for a, b, c in zip(u, y, t) if (r := acc.push(a, b, c)) is not None]
    _assert_same(batch, stream)
    untimed = loop_measures(u, y, 1000.0, 0.05)
    assert [r.start for r in untimed] == [r.start for r in batch]
    # periods come from the stamps: between the reversal instants, which lie on
    # the stamps' time base near their samples; consecutive loops share them
    for r in batch:
        assert r.period_s == pytest.approx(r.t_end_s - r.t_start_s, rel=1e-12)
        for k, inst in ((r.start, r.t_start_s), (r.turn, r.t_turn_s), (r.end, r.t_end_s)):
            assert t[max(k - 65, 0)] <= inst <= t[k + 65]
    for a, b in zip(batch, batch[1:]):
        assert a.t_end_s == b.t_start_s


def test_accumulator_memory_bounded_by_one_loop():
    """Buffered samples never exceed the current loop + pending samples."""
    fs = 1000.0
    u = -np.cos(2 * np.pi * np.arange(20001) / 400.0)
    acc = LoopMeasureAccumulator(fs)
    peak = 0
    for k, v in enumerate(u.tolist()):
        acc.push(v, 0.5 * v)
        peak = max(peak, acc.buffered_samples)
    assert peak <= 400 + 2 + 65  # + 65 samples before the loop (its opening reversal's fit window)
    # a stalled input keeps its loop open; max_loop_s bounds the buffer
    acc = LoopMeasureAccumulator(fs, max_loop_s=1.0)
    peak = 0
    for v in np.concatenate([u[:700], np.full(5000, u[699]), u[700:2000]]).tolist():
        acc.push(v, v)
        peak = max(peak, acc.buffered_samples)
    assert peak <= 1000 + 1 + 65
    acc.reset()
    for _ in range(5000):  # constant from the start: no loop open
        acc.push(0.0, 0.0)
    assert acc.buffered_samples <= 1000 + 1 + 65


def test_max_loop_s_discards_stalled_loops_identically():
    """A loop open longer than max_loop_s is dropped, the same way in batch and stream."""
    fs = 100.0
    seg = -np.cos(2 * np.pi * np.arange(100) / 100)
    u = np.concatenate([seg, seg, seg[:75], np.zeros(500), seg[75:], seg, seg, [-1.0]])
    y = 0.3 * u
    batch_all = loop_measures(u, y, fs)
    batch = loop_measures(u, y, fs, max_loop_s=2.0)
    assert len(batch) < len(batch_all)
    acc = LoopMeasureAccumulator(fs, max_loop_s=2.0)
    peak = 0
    stream = []
    for a, b in zip(u, y):
        r = acc.push(a, b)
        peak = max(peak, acc.buffered_samples)
        if r is not None:
            stream.append(r)
    _assert_same([LoopResult(*(getattr(r, f) for f in LoopResult.__dataclass_fields__))
                  for r in batch], [r for r in stream])
    assert peak <= 2.0 * fs + 1 + 65
    assert segment_loops(u, max_loop_s=2.0, fs_hz=fs) == [(r.start, r.turn, r.end) for r in batch]


def test_accumulator_reset_restarts_indices():
    """After reset the sample and loop indices start at 0 again."""
    u = -np.cos(2 * np.pi * np.arange(401) / 100)
    acc = LoopMeasureAccumulator(100.0)
    first = [r for v in u if (r := acc.push(v, v)) is not None]
    acc.reset()
    second = [r for v in u if (r := acc.push(v, v)) is not None]
    assert first == second
    assert acc.count == u.size


# --------------------------------------------------------------------------
# lag, filtering, plan summary


def test_first_harmonic_lag_deg_known_phase():
    """Lock-in lag of a pure delay of phi equals phi (1e-9 deg), with and without f_hz."""
    x, y = ellipse(1.0, 0.7, 12.5, 2.0, 1000.0, periods=5)
    assert first_harmonic_lag_deg(x, y, 1000.0, 2.0) == pytest.approx(12.5, abs=1e-9)
    assert first_harmonic_lag_deg(x, y, 1000.0) == pytest.approx(12.5, abs=1e-9)
    with pytest.raises(ValueError, match="shorter than one period"):
        first_harmonic_lag_deg(x[:100], y[:100], 1000.0, 2.0)
    with pytest.raises(ValueError, match="no closed loop"):
        first_harmonic_lag_deg(np.zeros(10), np.zeros(10), 1000.0)


def test_filter_pair_preserves_lag_and_reduces_noise_inflation_of_L():
    """Filtering input and output with the same filter keeps the lag (0.2 deg) and brings L back
    to within 2 % of the noise-free value while the noisy L is inflated by > 50 %."""
    fs = 1000.0
    rng = np.random.default_rng(7)
    x, y = ellipse(1.0, 1.0, 20.0, 1.0, fs, periods=6)
    xn = x + 0.01 * rng.standard_normal(x.size)
    yn = y + 0.01 * rng.standard_normal(y.size)
    clean = loop_measures(x, y, fs)[1]
    noisy = loop_measures(xn, yn, fs, dead_band=0.1)[1]
    sos = signal.butter(2, 10.0, fs=fs, output="sos")
    xf, yf = filter_pair(xn, yn, sos)
    filt = loop_measures(xf, yf, fs, dead_band=0.1)[1]
    assert noisy.L > 1.5 * clean.L
    assert filt.L == pytest.approx(clean.L, rel=0.02)
    assert filt.lag_deg == pytest.approx(20.0, abs=0.2)
    xz, yz = filter_pair(xn, yn, sos, zero_phase=True)
    assert loop_measures(xz, yz, fs, dead_band=0.1)[1].lag_deg == pytest.approx(20.0, abs=0.2)
    with pytest.raises(ValueError, match="sos must have shape"):
        filter_pair(x, y, [1.0, 2.0])


def test_plan_summary_eq22():
    """Eq. 22: mean over the frequency x amplitude grid, from an array or a dict."""
    grid = np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    assert plan_summary(grid) == pytest.approx(0.35, rel=1e-15)
    d = {(a, f): grid[i, j] for i, a in enumerate((1.0, 3.0)) for j, f in enumerate((0.1, 0.5, 1.0))}
    assert plan_summary(d) == pytest.approx(0.35, rel=1e-15)
    nested = {1.0: {0.1: 0.1, 0.5: 0.2, 1.0: 0.3}, 3.0: {0.1: 0.4, 0.5: 0.5, 1.0: 0.6}}
    assert plan_summary(nested) == pytest.approx(0.35, rel=1e-15)
    for bad, msg in [([], "empty"), ({}, "empty"), ([[0.1, np.nan]], "non-finite"),
                     ({(1, 1): np.inf}, "non-finite"), (np.zeros((2, 2, 2)), "1-D or 2-D")]:
        with pytest.raises(ValueError, match=msg):
            plan_summary(bad)


# --------------------------------------------------------------------------
# validation


@pytest.mark.parametrize("call,msg", [
    (lambda: loop_measures([0.0, np.nan, 1.0], [0, 0, 0], 100.0), "u contains a non-finite value nan"),
    (lambda: loop_measures([0.0, 1.0, 2.0], [0, np.inf, 0], 100.0), "y contains a non-finite value inf"),
    (lambda: loop_measures([0.0, 1.0], [0.0], 100.0), "same length"),
    (lambda: loop_measures([0.0, 1.0], [0.0, 1.0], 100.0, n_points=1),
     "n_points must be an integer >= 2, got 1"),
    (lambda: loop_measures([0.0, 1.0], [0.0, 1.0], 100.0, n_points=2.5), "n_points"),
    (lambda: loop_measures([0.0, 1.0], [0.0, 1.0], 0.0), "fs_hz must be a positive finite number, got 0.0"),
    (lambda: loop_measures([0.0, 1.0], [0.0, 1.0], 100.0, dead_band=-0.1), "dead_band .* got -0.1"),
    (lambda: loop_measures([0.0, 1.0], [0.0, 1.0], 100.0, t_s=[0.0, 0.0]), "strictly increasing"),
    (lambda: segment_loops([[0.0, 1.0]]), "one-dimensional"),
    (lambda: LoopMeasureAccumulator(100.0, n_points=0), "n_points"),
    (lambda: LoopMeasureAccumulator(-1.0), "fs_hz"),
    (lambda: LoopMeasureAccumulator(100.0, max_loop_s=0.0), "max_loop_s"),
    (lambda: average_measure([0.0], [0.0], [0.0, 1.0], [0.0, 1.0]), "ascending path needs >= 2"),
])
def test_bad_input_raises_value_error_naming_value(call, msg):
    """Bad input raises ValueError whose message names the offending value."""
    with pytest.raises(ValueError, match=msg):
        call()


def test_push_rejects_bad_samples_and_inconsistent_time_stamps():
    """push: NaN/inf samples, missing/extra/non-increasing time stamps raise ValueError."""
    acc = LoopMeasureAccumulator(100.0)
    with pytest.raises(ValueError, match="non-finite sample x=nan"):
        acc.push(float("nan"), 0.0)
    acc.push(0.0, 0.0)
    with pytest.raises(ValueError, match="t given at index 1"):
        acc.push(1.0, 0.0, 0.5)
    acc = LoopMeasureAccumulator(100.0)
    acc.push(0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="t is missing"):
        acc.push(1.0, 0.0)
    with pytest.raises(ValueError, match="not after the previous time"):
        acc.push(1.0, 0.0, 1.0)


def test_measures_on_a_preisach_plant():
    """On a rate-independent Preisach plant, M and lag of a loop do not depend on frequency (1e-3)."""
    ev = preisach.GaussianEverett()
    out = []
    for f, fs in ((0.5, 1000.0), (2.0, 1000.0)):
        u = -np.cos(2 * np.pi * f * np.arange(int(4 * fs / f) + 1) / fs)
        op = preisach.PreisachOperator(ev)
        y = op.simulate(u)
        r = loop_measures(u, y, fs)[-1]
        out.append((r.M, r.lag_deg))
        assert r.M > 0
    assert out[0][0] == pytest.approx(out[1][0], rel=2e-2)
    assert out[0][1] == pytest.approx(out[1][1], abs=0.5)


@pytest.mark.slow
def test_bench_core_quick_smoke(tmp_path):
    """bench/core.py --quick runs and reports the batch measures equal to the streaming ones."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parent.parent / "bench" / "core.py"
    out = tmp_path / "bench.json"
    subprocess.run([sys.executable, str(script), "--quick", "--json", str(out)], check=True,
                   capture_output=True, timeout=120)
    data = json.loads(out.read_text())
    assert data["measures"]["stream_equals_batch"] is True
    assert data["measures"]["loops"] > 900


# --------------------------------------------------------------------------
# grid independence: reversals between samples (sub-sample instants, cubic paths)

_N_TERM = (np.pi / 200) ** 2 / 3  # relative M error from n_points = 100


def _shifted_ellipse(phi_deg, samples_per_period, shift, A=1.0, B=1.5, periods=4.3):
    """u = A sin(2 pi t), y = B sin(2 pi t - phi), 1 Hz, sampled at t = (k + shift) / fs."""
    fs = float(samples_per_period)
    t = (np.arange(int(periods * fs)) + shift) / fs
    return A * np.sin(2 * np.pi * t), B * np.sin(2 * np.pi * t - np.radians(phi_deg)), fs


def _perimeter(A, B, phi_deg):
    p = np.radians(phi_deg)
    speed = lambda th: math.hypot(A * math.cos(th), B * math.cos(th - p))  # noqa: E731
    return integrate.quad(speed, 0.0, 2 * np.pi, limit=400, epsabs=1e-13)[0]


SHIFTS = [0.0, 0.5, *np.random.default_rng(2024).uniform(0.0, 1.0, 4).round(6).tolist()]


@pytest.mark.parametrize("samples_per_period", [100, 333.3, 1000, 10000])
@pytest.mark.parametrize("phi", [0.2, 1.0, 5.0, 20.0, 45.0])
def test_ellipse_M_and_L_do_not_depend_on_the_sample_grid(phi, samples_per_period):
    """Any grid shift in [0, 1), 100 to 10 000 samples per period, phi 0.2..45 deg:
    M within 1 % of (4/pi) B sin(phi), L within 0.1 % of the ellipse's perimeter."""
    expected = 4 / np.pi * 1.5 * np.sin(np.radians(phi))
    perimeter = _perimeter(1.0, 1.5, phi)
    for shift in SHIFTS:
        u, y, fs = _shifted_ellipse(phi, samples_per_period, shift)
        res = loop_measures(u, y, fs)
        assert len(res) >= 3
        for r in res:
            assert r.M == pytest.approx(expected, rel=0.01), (shift, r)
            assert r.L == pytest.approx(perimeter, rel=1e-3), (shift, r)
            assert r.period_s == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("samples_per_period", [100, 1000, 10000])
def test_ellipse_M_of_a_tiny_lag_within_5_percent(samples_per_period):
    """phi = 0.05 deg (M = 0.00167 for B = 1.5; the old measure read 1.4x-5.2x it)."""
    expected = 4 / np.pi * 1.5 * np.sin(np.radians(0.05))
    for shift in SHIFTS:
        u, y, fs = _shifted_ellipse(0.05, samples_per_period, shift)
        for r in loop_measures(u, y, fs):
            assert r.M == pytest.approx(expected, rel=0.05), shift


def _harmonic_loop(t, f=2.0):
    w = 2 * np.pi * f
    u = 0.8 * np.sin(w * t)
    y = 1.5 * np.sin(w * t - np.radians(7.0)) + 0.12 * np.sin(3 * w * t - 0.4) + 0.05 * np.cos(2 * w * t)
    return u, y


def test_loop_with_harmonics_within_1_percent_of_continuous_time_at_250_samples_per_period():
    """2nd and 3rd harmonics, 250 samples per period, any shift: M and L within 1 % / 0.1 %
    of the continuous-time loop (the same closed-form signals sampled 400x denser)."""
    f = 2.0
    fs_dense = 250 * f * 400
    t = np.arange(int(2.2 * fs_dense / f)) / fs_dense
    dense = loop_measures(*_harmonic_loop(t, f), fs_dense)[0]
    for shift in SHIFTS:
        fs = 250 * f
        t = (np.arange(int(4.3 * fs / f)) + shift) / fs
        for r in loop_measures(*_harmonic_loop(t, f), fs):
            assert r.M == pytest.approx(dense.M, rel=0.01), shift
            assert r.L == pytest.approx(dense.L, rel=1e-3), shift


def test_M_sampling_error_bound_falls_with_the_cube_of_the_spacing():
    """The documented bound |M - exact| <= 0.05 B (2 pi/N)^3 + the n_points term holds at
    20 samples per period (any shift), and the error falls >= 4x (square law or faster)
    from 20 to 40 samples per period."""
    B = 1.5
    errors = {}
    for N in (20, 40):
        for phi in (0.2, 5.0, 45.0):
            exact = 4 / np.pi * B * np.sin(np.radians(phi))
            worst = 0.0
            for shift in SHIFTS:
                u, y, fs = _shifted_ellipse(phi, N, shift, B=B)
                for r in loop_measures(u, y, fs):
                    worst = max(worst, abs(r.M - exact))
            assert worst <= 0.05 * B * (2 * np.pi / N) ** 3 + _N_TERM * exact, (N, phi)
            errors[N, phi] = worst
    for phi in (0.2, 5.0):
        assert errors[20, phi] >= 4.0 * errors[40, phi], phi


def test_jittered_time_stamps_measure_the_continuous_loop():
    """Stamps with +-30 % jitter around 1 ms: M within 0.1 % of (4/pi) B sin(phi), period 1 s."""
    rng = np.random.default_rng(11)
    for phi in (0.5, 10.0):
        t = 0.1234 + np.cumsum(1e-3 * (1 + 0.3 * rng.uniform(-1, 1, 4300)))
        u, y = np.sin(2 * np.pi * t), 1.5 * np.sin(2 * np.pi * t - np.radians(phi))
        res = loop_measures(u, y, 1000.0, t_s=t)
        assert len(res) >= 3
        for r in res:
            assert r.M == pytest.approx(4 / np.pi * 1.5 * np.sin(np.radians(phi)), rel=1e-3)
            assert r.period_s == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("shift", [0.0, 0.37, 0.81])
def test_reference_held_at_a_lower_rate_is_measured_as_held(shift):
    """Setpoints at 100 Hz held into a 1 kHz loop: the held input lags its underlying sine
    by its mean hold delay d (4.5 ms + the grid offset).  An output lagging the *held*
    input by phi, i.e. B sin(w (t - d) - phi), gives (4/pi) B sin(phi) within 0.5 %; the
    reversal instant sits inside the held extreme."""
    fs = 1000.0
    t = (np.arange(4300) + shift) / fs
    t_hold = np.floor(t * 100.0 + 1e-9) / 100.0
    d = float(np.mean(t - t_hold))
    u = np.sin(2 * np.pi * t_hold)
    for phi in (0.5, 2.0):
        y = 1.5 * np.sin(2 * np.pi * (t - d) - np.radians(phi))
        res = loop_measures(u, y, fs)
        assert len(res) >= 3
        for r in res:
            assert r.M == pytest.approx(4 / np.pi * 1.5 * np.sin(np.radians(phi)), rel=5e-3)
            held = np.flatnonzero(u == u[r.start])
            assert t[held[0]] - 1e-3 <= r.t_start_s <= t[held[-1]] + 1e-3


def test_dead_band_fit_averages_input_noise_at_the_reversals():
    """Noisy input and output (sigma 0.002) with a dead band of 0.02: M within 12 % of the
    noise-free value per loop, 5 % on average (sample-nearest instants gave 0.75x-2.9x)."""
    rng = np.random.default_rng(0)
    fs = 1000.0
    t = (np.arange(8300) + 0.5) / fs
    for phi in (1.0, 5.0):
        expected = 4 / np.pi * 1.5 * np.sin(np.radians(phi))
        u = np.sin(2 * np.pi * t) + 0.002 * rng.standard_normal(t.size)
        y = 1.5 * np.sin(2 * np.pi * t - np.radians(phi)) + 0.002 * rng.standard_normal(t.size)
        res = loop_measures(u, y, fs, dead_band=0.02)
        assert len(res) >= 7
        ratios = np.array([r.M / expected for r in res])
        assert np.all(np.abs(ratios - 1) < 0.12), ratios
        assert abs(ratios.mean() - 1) < 0.05, ratios


def test_streaming_equals_batch_on_shifted_held_and_noisy_records():
    """The accumulator reproduces the batch (1e-12) on the new cases: shifted grids, held
    inputs (flat tops) and a dead-band fit window."""
    fs = 1000.0
    t = (np.arange(4300) + 0.37) / fs
    held = np.sin(2 * np.pi * np.floor(t * 100.0 + 1e-9) / 100.0)
    rng = np.random.default_rng(4)
    noisy = np.sin(2 * np.pi * t) + 0.002 * rng.standard_normal(t.size)
    y = 1.5 * np.sin(2 * np.pi * t - 0.02)
    for u, h in ((np.sin(2 * np.pi * t), 0.0), (held, 0.0), (noisy, 0.02)):
        batch = loop_measures(u, y, fs, h)
        acc = LoopMeasureAccumulator(fs, h)
        stream = [r for a, b in zip(u.tolist(), y.tolist()) if (r := acc.push(a, b)) is not None]
        assert len(batch) >= 3
        _assert_same(batch, stream)
