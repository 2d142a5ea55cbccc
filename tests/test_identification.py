"""Tests of phaser_ros.core.identification, and the preset calibrations.

* lock-in first harmonic: exact on whole periods, offset-proof otherwise;
* stepped sine recovers a known linear plant's phase (first-order low-pass
  discretised with Tustin) within 0.2 deg -- in fact within 0.01 deg;
* sine sweep within 0.5 deg on the same plant;
* flat-band detection, PhaseTable validation, phase_table;
* preset calibrations (the numbers in PRESETS): sma lag 38 +- 1 deg at the
  nominal amplitude, quasistatic; piezo lag 1.5 +- 0.5 deg at the smallest
  and 4 +- 0.5 deg at the largest of a 1:7 amplitude range, phase flat
  within 0.3 deg over at least two decades below the resonance.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from phaser_ros.core.identification import (
    FrequencyResponse,
    PhaseTable,
    first_harmonic,
    flat_band,
    lockin_gain_phase,
    phase_table,
    sine_sweep,
    stepped_sine,
)
from phaser_ros.core.transducer import PRESETS, Transducer, make_transducer


def test_first_harmonic_exact_on_whole_periods():
    fs = 1000.0
    t = np.arange(2500) / fs  # 12.5 periods of 5 Hz: 12 are used
    x = 2.0 * np.cos(2 * math.pi * 5.0 * t + 0.3) + 0.4 * np.cos(2 * math.pi * 15.0 * t)
    X = first_harmonic(x, fs, 5.0)
    assert abs(X - 2.0 * np.exp(0.3j)) < 1e-12


def test_first_harmonic_ignores_offset_on_fractional_sample_periods():
    fs = 100.0
    f = 0.7  # 142.857... samples per period
    t = np.arange(1000) / fs
    x = 5.0 + 1.5 * np.sin(2 * math.pi * f * t - 0.2)
    X = first_harmonic(x, fs, f)
    assert abs(X - 1.5 * np.exp(1j * (-0.2 - math.pi / 2))) < 1e-12


def test_lockin_sign_convention_lag_is_negative():
    fs = 500.0
    t = np.arange(1000) / fs
    u = np.sin(2 * math.pi * 2.0 * t)
    y = 0.5 * np.sin(2 * math.pi * 2.0 * t - math.radians(30.0))
    g, ph = lockin_gain_phase(u, y, fs, 2.0)
    assert g == pytest.approx(0.5, abs=1e-12)
    assert ph == pytest.approx(-30.0, abs=1e-9)


@pytest.mark.parametrize("kwargs, word", [
    (dict(x=np.ones(10), fs_hz=100.0, f_hz=1.0), "less than one period"),
    (dict(x=np.ones(500), fs_hz=100.0, f_hz=60.0), "Nyquist"),
    (dict(x=np.array([0.0, np.nan] * 100), fs_hz=100.0, f_hz=1.0), "nan"),
    (dict(x=np.ones(500), fs_hz=-1.0, f_hz=1.0), "fs_hz"),
])
def test_first_harmonic_validation(kwargs, word):
    with pytest.raises(ValueError, match=word):
        first_harmonic(**kwargs)


def _lowpass(fs=1000.0, fc=3.0):
    wc = 2 * math.pi * fc
    return Transducer(None, linear_gain=1.0, linear_filter=([wc], [1.0, wc]), fs_hz=fs)


def test_stepped_sine_recovers_first_order_lowpass_phase():
    """Known linear plant: identified phase == discrete and analog phase within 0.2 deg."""
    fs, fc = 1000.0, 3.0
    plant = _lowpass(fs, fc)
    freqs = np.array([0.3, 1.0, 3.0, 10.0, 30.0])
    # settle >= 1 s (19 time constants) so the low-pass transient has decayed
    r = stepped_sine(plant, [0.5, 2.0], freqs, fs, settle_periods=3, measure_periods=2,
                     min_settle_s=1.0)
    assert isinstance(r, FrequencyResponse)
    assert r.gain.shape == r.phase_deg.shape == (2, freqs.size)
    b, a = plant._lin.b_np, plant._lin.a_np
    _, h = signal.freqz(b, a, worN=freqs, fs=fs)
    analog = -np.degrees(np.arctan(freqs / fc))
    for row in range(2):
        assert np.max(np.abs(r.phase_deg[row] - np.degrees(np.angle(h)))) < 0.01
        assert np.max(np.abs(r.phase_deg[row] - analog)) < 0.2
        assert_allclose(r.gain[row], np.abs(h), rtol=1e-3)
    assert_allclose(r.lag_deg, -r.phase_deg)


def test_sine_sweep_recovers_first_order_lowpass_phase():
    fs, fc = 500.0, 3.0
    plant = _lowpass(fs, fc)
    r = sine_sweep(plant, 1.0, 0.5, 20.0, fs, points_per_decade=5)
    assert r.frequencies_hz[0] == pytest.approx(0.5) and r.frequencies_hz[-1] == pytest.approx(20.0)
    analog = -np.degrees(np.arctan(r.frequencies_hz / fc))
    assert np.max(np.abs(r.phase_deg[0] - analog)) < 0.5
    with pytest.raises(ValueError, match="f1_hz < f2_hz"):
        sine_sweep(plant, 1.0, 5.0, 1.0, fs)


def test_stepped_sine_validation():
    plant = _lowpass()
    with pytest.raises(ValueError, match="Nyquist"):
        stepped_sine(plant, [1.0], [600.0], 1000.0)
    with pytest.raises(ValueError, match="amplitudes"):
        stepped_sine(plant, [0.0], [1.0], 1000.0)
    with pytest.raises(ValueError, match="measure_periods"):
        stepped_sine(plant, [1.0], [1.0], 1000.0, measure_periods=0)


def test_flat_band_detection():
    f = np.array([0.01, 0.1, 1.0, 10.0, 100.0, 1000.0])
    p = np.array([-5.0, -5.1, -5.2, -5.6, -9.0, -40.0])
    assert flat_band(f, p, tol_deg=0.3) == (0.01, 1.0)
    assert flat_band(f, p, tol_deg=1.0) == (0.01, 10.0)
    # the widest run need not start at the lowest frequency
    p2 = np.array([0.0, -3.0, -3.1, -3.0, -3.2, -10.0])
    assert flat_band(f, p2, tol_deg=0.3) == (0.1, 100.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        flat_band([1.0, 1.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="length"):
        flat_band([1.0, 2.0], [0.0])
    with pytest.raises(ValueError, match="tol_deg"):
        flat_band([1.0, 2.0], [0.0, 0.0], tol_deg=0.0)


@pytest.mark.parametrize("amps, lags, word", [
    ((), (), "empty"),
    ((1.0, 0.5), (2.0, 3.0), "0.5"),
    ((1.0, 1.0), (2.0, 3.0), "strictly increasing"),
    ((1.0, float("nan")), (2.0, 3.0), "nan"),
    ((1.0, 2.0), (2.0, float("inf")), "inf"),
    ((-1.0, 2.0), (2.0, 3.0), "-1.0"),
    ((1.0, 2.0), (2.0,), "lengths"),
])
def test_phase_table_validation(amps, lags, word):
    with pytest.raises(ValueError, match=word):
        PhaseTable(amps, lags)


def test_phase_table_from_response():
    r = FrequencyResponse(np.array([0.5, 1.0]), np.array([0.1, 1.0, 10.0, 100.0]),
                          np.ones((2, 4)),
                          np.array([[-1.0, -2.0, -3.0, -50.0], [-4.0, -4.0, -5.0, -60.0]]))
    t = phase_table(r, (0.1, 10.0))
    assert t.amplitudes == (0.5, 1.0)
    assert_allclose(t.lag_deg, (2.0, 13.0 / 3.0))
    assert t.lag_at(0.75) == pytest.approx(0.5 * (2.0 + 13.0 / 3.0))
    with pytest.raises(ValueError, match="outside"):
        t.lag_at(2.0)
    with pytest.raises(ValueError, match="no measured frequency"):
        phase_table(r, (20.0, 50.0))
    with pytest.raises(ValueError, match="f1 <= f2"):
        phase_table(r, (10.0, 1.0))


# --- preset calibrations ------------------------------------------------------


def test_sma_calibration_lag_38_deg():
    """sma: quasistatic first-harmonic lag 38 +- 1 deg at the nominal amplitude."""
    info = PRESETS["sma"]
    plant = make_transducer("sma")
    r = stepped_sine(plant, [info.nominal_amplitude], [info.calibration_frequency_hz, 0.02],
                     info.fs_hz, settle_periods=1, measure_periods=1)
    lag = -r.phase_deg[0]
    assert lag[0] == pytest.approx(38.0, abs=1.0)
    assert lag[1] == pytest.approx(38.0, abs=1.0)  # still quasistatic at 2x the frequency
    assert lag[0] == pytest.approx(info.lag_deg[info.amplitudes.index(info.nominal_amplitude)],
                                   abs=0.05)


def test_sma_lag_table_matches_preset():
    info = PRESETS["sma"]
    r = stepped_sine(make_transducer("sma"), info.amplitudes, [info.calibration_frequency_hz],
                     info.fs_hz, settle_periods=1, measure_periods=1)
    assert_allclose(-r.phase_deg[:, 0], info.lag_deg, atol=0.06)


def test_piezo_calibration_lag_rises_1p5_to_4_deg_over_1_to_7():
    """piezo: lag 1.5 +- 0.5 deg at the smallest, 4 +- 0.5 at the largest amplitude (1:7), rising."""
    info = PRESETS["piezo"]
    r = stepped_sine(make_transducer("piezo"), info.amplitudes, [info.calibration_frequency_hz],
                     info.fs_hz, settle_periods=1, measure_periods=1)
    lag = -r.phase_deg[:, 0]
    assert info.amplitudes[-1] / info.amplitudes[0] == pytest.approx(7.0)
    assert lag[0] == pytest.approx(1.5, abs=0.5)
    assert lag[-1] == pytest.approx(4.0, abs=0.5)
    assert np.all(np.diff(lag) > 0)
    assert_allclose(lag, info.lag_deg, atol=0.01)


def test_piezo_phase_flat_over_two_decades_below_resonance():
    """piezo: phase within 0.3 deg over >= 2 decades, ending well below the resonance."""
    info = PRESETS["piezo"]
    freqs = [0.05, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0]
    amps = [info.amplitudes[0], info.amplitudes[-1]]
    r = stepped_sine(make_transducer("piezo"), amps, freqs, info.fs_hz,
                     settle_periods=1, measure_periods=1)
    for row in range(2):
        f1, f2 = flat_band(freqs, r.phase_deg[row], tol_deg=0.3)
        assert f2 / f1 >= 100.0
        assert f2 < info.resonance_hz / 10.0
        # the operational band lies inside the flat band
        assert f1 <= info.band_hz[0] and info.band_hz[1] <= f2
    table = phase_table(r, info.band_hz)
    assert table.lag_deg[0] == pytest.approx(1.5, abs=0.5)
    assert table.lag_deg[1] == pytest.approx(4.0, abs=0.5)
