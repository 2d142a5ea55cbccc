"""Tests of phaser_ros.core.variable_phaser.

Properties checked:
* at a constant magnitude equal to a knot the variable phaser is the fixed
  LeadPhaser at that angle (outputs equal to 1e-9);
* the phase at an intermediate magnitude lies between the neighbouring
  designs' phases, at every frequency of the band;
* outside the table the end designs are held (the magnitude is not clamped);
* interpolated tables that leave the unit circle are refused (ValueError),
  including tables stable at every knot but not in between;
* the estimators return the amplitude of a sine;
* the per-sample cost stays below 20 us for order 4.
"""

import math
import time
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from phaser_ros.core.phasers import LeadPhaser
from phaser_ros.core.variable_phaser import (
    InstantaneousMagnitude,
    LoopAmplitudeEstimator,
    VariablePhaser,
)

AMPS = [1.0, 2.5, 4.0, 7.0]
ANGLES = [1.5, 2.6, 3.3, 4.0]  # piezo-like lag (deg) over a 1:7 range
BAND = (0.05, 5.0)
FS = 1000.0


@dataclass
class _Table:  # duck-typed PhaseTable
    amplitudes: tuple
    lag_deg: tuple


def _phase_deg(h):
    return np.degrees(np.angle(h))


@pytest.mark.parametrize("interpolation", ["pchip", "linear", "cubic"])
@pytest.mark.parametrize("j", range(len(AMPS)))
def test_equals_fixed_lead_at_knots(interpolation, j):
    vp = VariablePhaser((AMPS, ANGLES), BAND, 4, FS, estimator="instantaneous", interpolation=interpolation)
    lp = LeadPhaser(ANGLES[j], BAND, 4, FS)
    x = np.random.default_rng(j).standard_normal(4000)
    y_var = vp.filter(x, np.full(x.size, AMPS[j]))
    y_fix = lp.filter(x)
    assert_allclose(y_var, y_fix, rtol=0, atol=1e-9)
    assert vp.angle_deg == pytest.approx(ANGLES[j], abs=1e-12)
    # responses agree to the roundoff of the SOS polynomials (poles at 1 - 1e-4;
    # zpk2sos pairs the roots differently): ~5e-10 relative
    assert_allclose(vp.frequency_response([0.1, 0.5, 3.0], AMPS[j]), lp.frequency_response([0.1, 0.5, 3.0]),
                    rtol=1e-8, atol=0)


def test_equals_fixed_lead_with_loop_estimator_and_odd_order():
    vp = VariablePhaser(_Table(tuple(AMPS), tuple(ANGLES)), (0.01, 1.0), 3, 100.0, estimator="loop")
    lp = LeadPhaser(ANGLES[2], (0.01, 1.0), 3, 100.0)
    vp.reset(m0=AMPS[2])
    x = np.random.default_rng(7).standard_normal(1000)
    # constant scheduling signal: no reversal, the estimate stays at m0
    y = vp.filter(x, np.zeros_like(x))
    assert vp.magnitude == AMPS[2]
    assert_allclose(y, lp.filter(x), rtol=0, atol=1e-9)


@pytest.mark.parametrize("interpolation", ["pchip", "linear"])
@pytest.mark.parametrize("refine", [False, True])
def test_phase_between_neighbours(interpolation, refine):
    vp = VariablePhaser((AMPS, ANGLES), BAND, 4, FS, estimator="instantaneous",
                        interpolation=interpolation, refine=refine)
    f = np.geomspace(BAND[0], BAND[1], 41)
    knots = [_phase_deg(vp.frequency_response(f, a)) for a in AMPS]
    for i in range(len(AMPS) - 1):
        lo = np.minimum(knots[i], knots[i + 1]) - 1e-9
        hi = np.maximum(knots[i], knots[i + 1]) + 1e-9
        for a in np.linspace(AMPS[i], AMPS[i + 1], 9)[1:-1]:
            ph = _phase_deg(vp.frequency_response(f, a))
            assert np.all(ph >= lo) and np.all(ph <= hi), (a, ph - lo, hi - ph)
            # unit gain at the band's geometric centre at every magnitude
            assert abs(abs(vp.frequency_response([vp.center_hz], a)[0]) - 1.0) < 1e-9
            # the reported angle lies between the table angles
            assert min(ANGLES[i], ANGLES[i + 1]) <= vp.angle_at(a) <= max(ANGLES[i], ANGLES[i + 1])


def test_angle_tracks_table_and_crosses_zero():
    # a table going from lag to lead compensation (sign change) is fine
    vp = VariablePhaser(([0.5, 1.0, 2.0], [-10.0, 5.0, 20.0]), BAND, 4, FS, estimator="instantaneous")
    ph = [_phase_deg(vp.frequency_response([0.5], a))[0] for a in (0.5, 1.0, 2.0)]
    assert ph[0] < 0 < ph[1] < ph[2]


def test_hold_end_values_outside_table():
    vp = VariablePhaser((AMPS, ANGLES), BAND, 4, FS, estimator="instantaneous")
    assert_allclose(vp.sos_at(0.2), vp.sos_at(AMPS[0]), rtol=0, atol=0)
    assert_allclose(vp.sos_at(50.0), vp.sos_at(AMPS[-1]), rtol=0, atol=0)
    vp.step(0.0, -12.0)
    assert vp.magnitude == 12.0  # the estimate itself is not clamped
    assert not vp.in_table_range
    assert vp.angle_deg == ANGLES[-1]
    vp.step(0.0, 3.0)
    assert vp.in_table_range


def test_step_equals_filter_and_reset_steady_state():
    rng = np.random.default_rng(11)
    x = rng.standard_normal(2000)
    m = 4.0 * np.sin(2 * np.pi * 0.5 * np.arange(2000) / FS) + 0.3
    vp = VariablePhaser((AMPS, ANGLES), BAND, 4, FS, estimator="instantaneous")
    a = np.array([vp.step(xi, mi) for xi, mi in zip(x, m)])
    vp.reset()
    b = vp.filter(x, m)
    assert_allclose(a, b, rtol=0, atol=1e-12)
    # steady state for a constant input
    vp.reset(x0=2.0, m0=3.0)
    dc = np.real(signal.sosfreqz(vp.sos_at(3.0), worN=[0.0], fs=FS)[1][0])
    s0 = vp.state
    for _ in range(3):
        assert vp.step(2.0, 3.0) == pytest.approx(2.0 * dc, rel=1e-9)
    assert_allclose(vp.state, s0, rtol=1e-9, atol=1e-12)


def test_designed_tables_are_stable_on_grid():
    for interp in ("pchip", "linear", "cubic"):
        vp = VariablePhaser((AMPS, ANGLES), BAND, 4, FS, interpolation=interp)
        assert vp.max_pole_radius < 1.0


# ---------------------------------------------------------------------------
# stability refusal for raw coefficient tables
# ---------------------------------------------------------------------------
def _biquad(a1, a2, b=(1.0, 0.0, 0.0)):
    return np.array([[b[0], b[1], b[2], 1.0, a1, a2]])


def test_unstable_knot_refused():
    sos = [_biquad(-1.8, 0.81), _biquad(-2.05, 1.05)]  # second: poles outside
    with pytest.raises(ValueError, match="magnitude 2.0"):
        VariablePhaser.from_coefficient_table([1.0, 2.0], sos, 100.0)


def test_stable_knots_unstable_between_refused_under_cubic_only():
    # a2 = 0.5, 0.99, 0.99, 0.5 with a1 = 0: poles +/- j sqrt(a2); the
    # not-a-knot spline overshoots to a2 = 1.05 between the middle knots
    sos = [_biquad(0.0, v) for v in (0.5, 0.99, 0.99, 0.5)]
    amps = [1.0, 2.0, 3.0, 4.0]
    with pytest.raises(ValueError, match="unstable"):
        VariablePhaser.from_coefficient_table(amps, sos, 100.0, interpolation="cubic")
    ok = VariablePhaser.from_coefficient_table(amps, sos, 100.0, interpolation="pchip")
    assert ok.max_pole_radius < 1.0


def test_stable_knots_unstable_between_refused_under_pchip():
    # per-coefficient pchip keeps (a1, a2) in the bounding box of the knots,
    # not in the stability triangle: stable knots, unstable in between
    pts = [(1.8, 0.85), (-0.6, -0.3), (-1.8, 0.85)]
    sos = [_biquad(a1, a2) for a1, a2 in pts]
    for a1, a2 in pts:  # every knot is stable
        assert np.max(np.abs(np.roots([1.0, a1, a2]))) < 0.93
    with pytest.raises(ValueError, match="interpolation='pchip'"):
        VariablePhaser.from_coefficient_table([1.0, 2.0, 3.0], sos, 100.0, interpolation="pchip")
    # linear interpolation of (a1, a2) stays on the segment: the triangle is convex
    ok = VariablePhaser.from_coefficient_table([1.0, 2.0, 3.0], sos, 100.0, interpolation="linear")
    assert ok.max_pole_radius < 0.93


def test_coefficient_table_from_lead_designs_matches_designed_phaser_at_knots():
    sos = [LeadPhaser(a, BAND, 4, FS).sos for a in ANGLES]
    raw = VariablePhaser.from_coefficient_table(AMPS, sos, FS, estimator="instantaneous", angles_deg=ANGLES)
    vp = VariablePhaser((AMPS, ANGLES), BAND, 4, FS, estimator="instantaneous")
    x = np.random.default_rng(5).standard_normal(500)
    assert_allclose(raw.filter(x, np.full(500, AMPS[1])), vp.filter(x, np.full(500, AMPS[1])), atol=1e-9)
    assert raw.angle_deg == pytest.approx(ANGLES[1])


# ---------------------------------------------------------------------------
# magnitude estimators
# ---------------------------------------------------------------------------
def test_instantaneous_magnitude():
    est = InstantaneousMagnitude()
    assert [est.update(v) for v in (-2.0, 0.5, 3.0)] == [2.0, 0.5, 3.0]
    est.reset(-1.5)
    assert est.value == 1.5


@pytest.mark.parametrize("offset", [0.0, 2.0])
def test_loop_estimator_on_sine(offset):
    fs, f, amp = 1000.0, 2.0, 3.0
    t = np.arange(int(3 * fs)) / fs
    m = offset + amp * np.sin(2 * np.pi * f * t)
    est = LoopAmplitudeEstimator()
    est.reset(1.0)
    out = np.array([est.update(v) for v in m])
    # initial value held until the second reversal (3/4 period)
    assert np.all(out[: int(0.7 * fs / f)] == 1.0)
    assert_allclose(out[int(0.8 * fs / f):], amp, rtol=1e-5)


def test_loop_estimator_dead_band_rejects_noise():
    fs, f, amp = 1000.0, 1.0, 2.0
    rng = np.random.default_rng(0)
    t = np.arange(int(5 * fs)) / fs
    m = amp * np.sin(2 * np.pi * f * t) + rng.uniform(-0.01, 0.01, t.size)
    noisy = LoopAmplitudeEstimator(dead_band=0.0)
    robust = LoopAmplitudeEstimator(dead_band=0.05)
    a = np.array([noisy.update(v) for v in m])
    b = np.array([robust.update(v) for v in m])
    assert np.min(a[2000:]) < 0.1  # noise makes spurious reversals
    assert robust.n_reversals == 10  # 2 per period
    assert_allclose(b[2000:], amp, atol=0.011)


def test_variable_phaser_with_loop_estimator_follows_amplitude_steps():
    vp = VariablePhaser((AMPS, ANGLES), BAND, 4, FS, estimator="loop", dead_band=0.01)
    t = np.arange(4000) / FS
    m = np.where(t < 2.0, 1.0, 7.0) * np.sin(2 * np.pi * 1.0 * t)
    vp.reset(m0=1.0)
    mags = []
    for mi in m:
        vp.step(0.0, mi)
        mags.append(vp.magnitude)
    assert mags[1900] == pytest.approx(1.0, rel=1e-4)
    assert mags[-1] == pytest.approx(7.0, rel=1e-4)
    assert vp.angle_deg == pytest.approx(4.0, rel=1e-4)


# ---------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "table,match",
    [
        (([1.0, 1.0], [2.0, 3.0]), "strictly increasing"),
        (([2.0, 1.0], [2.0, 3.0]), "strictly increasing"),
        (([1.0, float("nan")], [2.0, 3.0]), "finite"),
        (([-1.0, 1.0], [2.0, 3.0]), ">= 0"),
        (([1.0, 2.0], [2.0, 95.0]), "95.0"),
        (([1.0, 2.0], [2.0]), "shape"),
        (([], []), "non-empty"),
    ],
)
def test_bad_tables(table, match):
    with pytest.raises(ValueError, match=match):
        VariablePhaser(table, BAND, 4, FS)


def test_bad_parameters():
    with pytest.raises(ValueError, match="'spline'"):
        VariablePhaser((AMPS, ANGLES), BAND, 4, FS, interpolation="spline")
    with pytest.raises(ValueError, match="'median'"):
        VariablePhaser((AMPS, ANGLES), BAND, 4, FS, estimator="median")
    with pytest.raises(ValueError, match="f2=600.0"):
        VariablePhaser((AMPS, ANGLES), (0.1, 600.0), 4, FS)
    with pytest.raises(ValueError, match="-0.1"):
        LoopAmplitudeEstimator(dead_band=-0.1)
    vp = VariablePhaser((AMPS, ANGLES), BAND, 4, FS)
    with pytest.raises(ValueError, match="nan"):
        vp.step(float("nan"), 1.0)
    with pytest.raises(ValueError, match="inf"):
        vp.step(0.0, float("inf"))


def test_single_knot_table_is_a_fixed_phaser():
    vp = VariablePhaser(([2.0], [30.0]), BAND, 2, FS)
    lp = LeadPhaser(30.0, BAND, 2, FS)
    x = np.random.default_rng(1).standard_normal(300)
    assert_allclose(vp.filter(x, np.linspace(0, 5, 300)), lp.filter(x), atol=1e-9)


# ---------------------------------------------------------------------------
# cost of the hot path
# ---------------------------------------------------------------------------
def _us_per_step(fn, n=5000, repeat=3):
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(n)
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def test_step_cost():
    vp = VariablePhaser((AMPS, ANGLES), BAND, 4, FS, estimator="instantaneous")
    m = (1.0 + 6.0 * np.abs(np.sin(np.arange(5000) * 0.01))).tolist()
    x = np.sin(np.arange(5000) * 0.1).tolist()

    def run(n):
        step = vp.step
        for i in range(n):
            step(x[i], m[i])

    us = _us_per_step(run)
    print(f"variable phaser order 4, magnitude changing every sample: {us:.2f} us/step")
    assert us < 20.0
