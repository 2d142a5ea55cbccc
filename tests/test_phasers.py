"""Tests of phaser_ros.core.phasers: each phaser against its specification.

Properties checked (tolerances stated per test):
* ideal phaser: a sine with whole periods comes out shifted by exactly the angle;
* Hilbert FIR: phase error (after removing delay_s) below tol over its band;
* PD: discrete response at f0 is exactly exp(j*theta);
* lead: phase within the documented tolerance table over the band, unit gain
  at the geometric centre, stepping == sosfilt, steady-state reset;
* bad input raises ValueError naming the value.
"""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from phaser_ros.core.phasers import (
    LEAD_TOLERANCE_DEG_PER_DEG,
    HilbertPhaser,
    IdealPhaser,
    LeadPhaser,
    PDPhaser,
    design_lead,
    placement_extension,
)


def _phase_deg(h):
    return np.degrees(np.angle(h))


# ---------------------------------------------------------------------------
# ideal phaser
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("angle", [30.0, -38.0, 4.0, 89.0, 0.0])
def test_ideal_phaser_shifts_pure_sine_exactly(angle):
    fs, f, n = 1000.0, 7.0, 2000  # 14 whole periods
    t = np.arange(n) / fs
    x = 1.7 * np.sin(2 * np.pi * f * t) + 0.0
    y = IdealPhaser(angle, fs_hz=fs).apply(x)
    assert_allclose(y, 1.7 * np.sin(2 * np.pi * f * t + np.radians(angle)), atol=1e-12)


def test_ideal_phaser_superposition_and_dc():
    # every harmonic is shifted by the same angle; DC is scaled by cos(theta)
    fs, n = 100.0, 1000
    t = np.arange(n) / fs
    th = np.radians(25.0)
    x = 0.5 + np.cos(2 * np.pi * 1 * t) + 0.3 * np.sin(2 * np.pi * 3 * t)
    y = IdealPhaser(25.0).apply(x)
    expected = 0.5 * np.cos(th) + np.cos(2 * np.pi * t + th) + 0.3 * np.sin(2 * np.pi * 3 * t + th)
    assert_allclose(y, expected, atol=1e-12)


def test_ideal_variable_phaser_per_sample_angle():
    fs, f, n = 1000.0, 5.0, 4000
    t = np.arange(n) / fs
    ang = 20.0 + 15.0 * np.sin(2 * np.pi * 0.25 * t)
    x = np.sin(2 * np.pi * f * t)
    y = IdealPhaser(0.0).apply_variable(x, ang)
    assert_allclose(y, np.sin(2 * np.pi * f * t + np.radians(ang)), atol=1e-12)
    # constant angle == apply
    assert_allclose(IdealPhaser(0.0).apply_variable(x, 33.0), IdealPhaser(33.0).apply(x), atol=1e-13)


def test_ideal_frequency_response_and_noncausal_step():
    p = IdealPhaser(40.0)
    h = p.frequency_response([-2.0, 0.0, 3.0])
    assert_allclose(h, [np.exp(-1j * np.radians(40)), np.cos(np.radians(40)), np.exp(1j * np.radians(40))])
    with pytest.raises(NotImplementedError):
        p.step(1.0)


# ---------------------------------------------------------------------------
# Hilbert FIR phaser
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("numtaps", [15, 31, 63, 127])
@pytest.mark.parametrize("angle", [45.0, -20.0, 80.0])
def test_hilbert_phase_within_tol_over_documented_band(numtaps, angle):
    fs = 1000.0
    hp = HilbertPhaser(angle, fs, numtaps=numtaps)
    # documented table (Kaiser(6), 1 deg): band [f_lo, fs/2 - f_lo]
    f_lo = {15: 0.109, 31: 0.0507, 63: 0.0246, 127: 0.0121}[numtaps] * fs
    f = np.linspace(f_lo, fs / 2 - f_lo, 1001)
    err = hp.phase_error_deg(f)
    assert np.max(np.abs(err)) < 1.0
    # and the reported band is where the error is below tol (1 deg)
    b1, b2 = hp.band_hz
    assert b1 <= f_lo and b2 >= fs / 2 - f_lo
    assert np.max(np.abs(hp.phase_error_deg(np.linspace(b1, b2, 501)))) < 1.0


def test_hilbert_delay_and_sine():
    fs, f = 1000.0, 100.0
    hp = HilbertPhaser(30.0, fs, numtaps=63)
    assert hp.delay_s == pytest.approx(31 / fs)
    t = np.arange(2000) / fs
    y = hp.filter(np.sin(2 * np.pi * f * t))
    expected = np.sin(2 * np.pi * f * (t - hp.delay_s) + np.radians(30.0))
    # after the transient (N samples): phase error < 1 deg and gain ~ 1 -> amplitude error < 2 %
    assert np.max(np.abs(y[100:] - expected[100:])) < 0.02


def test_hilbert_band_sizing_meets_tolerance():
    fs = 200.0
    hp = HilbertPhaser(38.0, fs, band_hz=(5.0, 50.0), tol_deg=0.5)
    assert hp.numtaps % 2 == 1
    assert hp.max_phase_error_deg((5.0, 50.0)) <= 0.5
    with pytest.raises(ValueError, match="numtaps=11"):
        HilbertPhaser(38.0, fs, numtaps=11, band_hz=(5.0, 50.0), tol_deg=0.5)


def test_hilbert_remez():
    fs = 100.0
    hp = HilbertPhaser(30.0, fs, numtaps=63, band_hz=(5.0, 45.0), method="remez")
    assert hp.max_phase_error_deg((5.0, 45.0)) < 0.05
    # lead, not lag, at fs/4 after removing the delay
    assert _phase_deg(hp.frequency_response([25.0], remove_delay=True))[0] == pytest.approx(30.0, abs=0.05)


@pytest.mark.parametrize(
    "kwargs",
    [dict(numtaps=31), dict(numtaps=29), dict(numtaps=31, band_hz=(60.0, 400.0), method="remez")],
)
def test_hilbert_step_equals_filter_and_reset(kwargs):
    rng = np.random.default_rng(1)
    x = rng.standard_normal(500)
    hp = HilbertPhaser(25.0, 1000.0, **kwargs)
    y_step = np.array([hp.step(v) for v in x])
    hp.reset()
    y_filt = np.concatenate([hp.filter(x[:123]), [hp.step(v) for v in x[123:300]], hp.filter(x[300:])])
    assert_allclose(y_step, y_filt, atol=1e-12)
    hp.reset(2.0)
    assert hp.step(2.0) == pytest.approx(2.0 * math.cos(math.radians(25.0)), abs=1e-12)


# ---------------------------------------------------------------------------
# PD phaser
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("angle", [38.0, -10.0, 85.0])
@pytest.mark.parametrize("f0,fs", [(1.0, 1000.0), (0.1, 10.0), (40.0, 100.0)])
def test_pd_exact_at_f0(angle, f0, fs):
    pd = PDPhaser(angle, f0, fs)
    h = pd.frequency_response([f0])[0]
    assert abs(h - np.exp(1j * np.radians(angle))) < 1e-12
    # time domain: a sine at f0 is shifted exactly (after the first sample)
    t = np.arange(500) / fs
    y = pd.filter(np.sin(2 * np.pi * f0 * t))
    assert_allclose(y[1:], np.sin(2 * np.pi * f0 * t[1:] + np.radians(angle)), atol=1e-10)


def test_pd_analog_prototype_and_limit():
    pd = PDPhaser(45.0, 1.0, 1e6)
    f = np.array([0.5, 1.0, 2.0])
    assert_allclose(pd.frequency_response(f), pd.analog_response(f), atol=1e-5)
    # documented: 45 deg, f0 (1 +/- 0.035) within +/- 1.03 deg
    ph = _phase_deg(pd.analog_response([0.965, 1.035]))
    assert np.max(np.abs(ph - 45.0)) < 1.03


def test_pd_step_equals_filter():
    x = np.random.default_rng(2).standard_normal(300)
    pd = PDPhaser(20.0, 2.0, 100.0)
    a = np.array([pd.step(v) for v in x])
    pd.reset()
    b = np.concatenate([pd.filter(x[:50]), pd.filter(x[50:])])
    assert_allclose(a, b, atol=1e-12)
    pd.reset(3.0)
    assert pd.step(3.0) == pytest.approx(3.0 * (pd.b0 + pd.b1), abs=1e-12)


# ---------------------------------------------------------------------------
# lead phaser
# ---------------------------------------------------------------------------
_TABLE_CASES = [
    (1, 1, False), (2, 1, True), (3, 1, True), (4, 1, False), (4, 1, True),
    (2, 2, False), (3, 2, True), (4, 2, False), (4, 2, True), (6, 2, False), (6, 2, True),
    (4, 3, False), (4, 3, True), (8, 3, False),
]


@pytest.mark.parametrize("order,decades,refine", _TABLE_CASES)
def test_lead_tolerance_table(order, decades, refine):
    """Phase within tol(order, decades) * |angle| over the band (analog and discrete)."""
    f1, f2 = 0.1, 0.1 * 10.0**decades
    fs = 50.0 * f2
    frac = LEAD_TOLERANCE_DEG_PER_DEG[(order, decades)][1 if refine else 0]
    f = np.geomspace(f1, f2, 1200)
    for angle in (5.0, 38.0, -60.0, 85.0):
        lp = LeadPhaser(angle, (f1, f2), order, fs, refine=refine)
        tol = frac * abs(angle)
        err_a = np.max(np.abs(_phase_deg(lp.analog_response(f)) - angle))
        err_d = np.max(np.abs(_phase_deg(lp.frequency_response(f)) - angle))
        assert err_a <= tol, (angle, err_a, tol)
        # documented: Tustin warping adds < 0.05 deg for f2 <= fs/50
        assert err_d <= tol + 0.05, (angle, err_d, tol)


@pytest.mark.parametrize("angle", [38.0, -25.0, 3.0, 89.0])
@pytest.mark.parametrize("refine", [False, True])
def test_lead_unit_gain_at_centre(angle, refine):
    lp = LeadPhaser(angle, (0.01, 1.0), 4, 1000.0, refine=refine)
    fc = math.sqrt(0.01 * 1.0)
    assert lp.center_hz == pytest.approx(fc)
    assert abs(abs(lp.frequency_response([fc])[0]) - 1.0) < 1e-9
    assert abs(abs(lp.analog_response([fc])[0]) - 1.0) < 1e-12
    # pre-warped Tustin: discrete == analog at the centre
    assert abs(lp.frequency_response([fc])[0] - lp.analog_response([fc])[0]) < 1e-9


def test_design_lead_roots_lhp_interlaced():
    for angle, refine in [(38.0, False), (38.0, True), (-50.0, True), (70.0, True)]:
        z, p, k = design_lead(angle, (0.05, 5.0), 5, refine=refine)
        assert np.all(np.isreal(z)) and np.all(np.isreal(p)) and k > 0
        assert np.all(z < 0) and np.all(p < 0)
        wz, wp = np.sort(-z), np.sort(-p)
        seq = np.empty(10)
        if angle > 0:  # lead: zero first
            seq[0::2], seq[1::2] = wz, wp
        else:
            seq[0::2], seq[1::2] = wp, wz
        assert np.all(np.diff(seq) > 0)


def test_design_lead_refine_improves_rms():
    f = np.geomspace(1.0, 100.0, 500)
    err = {}
    for refine in (False, True):
        z, p, k = design_lead(38.0, (1.0, 100.0), 4, refine=refine)
        _, h = signal.freqs_zpk(z, p, k, worN=2 * np.pi * f)
        err[refine] = np.sqrt(np.mean((_phase_deg(h) - 38.0) ** 2))
    assert err[True] < 0.1 * err[False]


def test_design_lead_zero_angle_is_identity():
    lp = LeadPhaser(0.0, (0.1, 10.0), 3, 100.0)
    assert_allclose(lp.frequency_response([0.1, 1.0, 10.0]), 1.0, atol=1e-12)


def test_placement_extension_depends_on_order_and_ratio_only():
    assert placement_extension(4, (1.0, 100.0)) == placement_extension(4, (0.01, 1.0))
    assert 1.0 <= placement_extension(2, (1.0, 10.0)) <= 10.0


def test_lead_step_equals_filter():
    rng = np.random.default_rng(3)
    x = rng.standard_normal(3000)
    lp = LeadPhaser(38.0, (0.01, 1.0), 4, 100.0)
    a = np.array([lp.step(v) for v in x])
    lp.reset()
    b = np.concatenate([lp.filter(x[:1000]), [lp.step(v) for v in x[1000:1500]], lp.filter(x[1500:])])
    assert_allclose(a, b, rtol=0, atol=1e-12)


def test_lead_reset_is_steady_state():
    lp = LeadPhaser(-30.0, (0.1, 10.0), 3, 200.0)
    lp.reset(1.5)
    s0 = lp.state
    dc = np.real(signal.sosfreqz(lp.sos, worN=[0.0], fs=200.0)[1][0])
    for _ in range(5):
        assert lp.step(1.5) == pytest.approx(1.5 * dc, rel=1e-12)
    assert_allclose(lp.state, s0, rtol=1e-12, atol=1e-12)


def test_lead_sine_in_band_is_shifted():
    fs, f = 100.0, 1.0
    lp = LeadPhaser(38.0, (0.1, 10.0), 4, fs, refine=True)
    t = np.arange(int(30 * fs)) / fs
    x = np.sin(2 * np.pi * f * t)
    lp.reset()
    y = lp.filter(x)
    h = lp.frequency_response([f])[0]
    expected = abs(h) * np.sin(2 * np.pi * f * t + np.angle(h))
    assert abs(np.degrees(np.angle(h)) - 38.0) < 0.011 * 38
    assert np.max(np.abs(y[-500:] - expected[-500:])) < 1e-6


# ---------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(angle_deg=90.0), "90.0"),
        (dict(angle_deg=-95.0), "-95.0"),
        (dict(angle_deg=float("nan")), "nan"),
        (dict(band_hz=(10.0, 1.0)), "f1=10.0"),
        (dict(band_hz=(1.0, 1.0)), "f1=1.0"),
        (dict(band_hz=(0.0, 1.0)), "f1=0.0"),
        (dict(band_hz=(-1.0, 1.0)), "f1=-1.0"),
        (dict(band_hz=(0.1, 50.0)), "f2=50.0"),
        (dict(band_hz=(0.1, 70.0)), "f2=70.0"),
        (dict(order=0), "order.*0"),
        (dict(order=2.5), "2.5"),
        (dict(fs_hz=-1.0), "-1.0"),
    ],
)
def test_lead_bad_input(kwargs, match):
    args = dict(angle_deg=30.0, band_hz=(0.1, 10.0), order=3, fs_hz=100.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        LeadPhaser(**args)


def test_design_lead_bad_input():
    with pytest.raises(ValueError, match="f1=5.0"):
        design_lead(30.0, (5.0, 1.0), 3)
    with pytest.raises(ValueError, match="order"):
        design_lead(30.0, (1.0, 5.0), 0)
    with pytest.raises(ValueError, match="120"):
        design_lead(120.0, (1.0, 5.0), 2)


@pytest.mark.parametrize(
    "make",
    [
        lambda: LeadPhaser(30.0, (0.1, 10.0), 3, 100.0),
        lambda: HilbertPhaser(30.0, 100.0, numtaps=15),
        lambda: PDPhaser(30.0, 1.0, 100.0),
    ],
)
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_samples_rejected(make, bad):
    p = make()
    with pytest.raises(ValueError, match=str(bad)):
        p.step(bad)
    with pytest.raises(ValueError, match="index 2"):
        p.filter([0.0, 1.0, bad, 0.0])
    with pytest.raises(ValueError, match=str(bad)):
        p.reset(bad)


def test_ideal_bad_input():
    with pytest.raises(ValueError, match="index 1"):
        IdealPhaser(10.0).apply([0.0, float("nan")])
    with pytest.raises(ValueError, match="95"):
        IdealPhaser(0.0).apply_variable([0.0, 1.0], [10.0, 95.0])


def test_pd_and_hilbert_bad_input():
    with pytest.raises(ValueError, match="f0_hz=60.0"):
        PDPhaser(30.0, 60.0, 100.0)
    with pytest.raises(ValueError, match="f0_hz"):
        PDPhaser(30.0, 0.0, 100.0)
    with pytest.raises(ValueError, match="numtaps.*30"):
        HilbertPhaser(30.0, 100.0, numtaps=30)
    with pytest.raises(ValueError, match="f2=50.0"):
        HilbertPhaser(30.0, 100.0, band_hz=(1.0, 50.0))
