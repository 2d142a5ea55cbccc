"""The demo's timing-error-budget figures: peak tracking error below 50 Hz and above 100 Hz.

Property: for an error made of a 10 Hz tone of amplitude 0.02 and a 200 Hz
tone of amplitude 0.05, the two band peaks are the two amplitudes (within
the Butterworth filters' gain at those frequencies: 5 %), whatever the
reference; and samples the recorder missed (a gap in the cycle counter) do
not show as high-frequency error.
"""

import numpy as np
import pytest

from phaser_ros.apps.demo import error_band_peaks


def test_error_band_peaks_separate_the_two_tones():
    t = np.arange(0.0, 3.0, 1e-3)
    r = 3.0 * np.sin(2 * np.pi * t)
    y = r - 0.02 * np.sin(2 * np.pi * 10 * t) - 0.05 * np.sin(2 * np.pi * 200 * t)
    low, high = error_band_peaks(r, y, 1000.0)
    assert low == pytest.approx(0.02, rel=0.05)
    assert high == pytest.approx(0.05, rel=0.06)
    assert np.isnan(error_band_peaks(r[:100], y[:100], 1000.0)).all()  # 0.1 s: too short
    with pytest.raises(ValueError, match="fs_hz"):
        error_band_peaks(r, y, 150.0)


def test_samples_the_recorder_missed_are_no_high_frequency_error():
    """A 1 Hz error of 0.05 with 50 samples missing: joined, the gap is a step of ~0.016
    that the high-pass shows; filtered per stretch of consecutive cycles it is not there."""
    t = np.arange(0.0, 3.0, 1e-3)
    r = 3.0 * np.sin(2 * np.pi * t)
    y = r - 0.05 * np.sin(2 * np.pi * t)
    keep = np.r_[0:1500, 1550:t.size]
    joined = error_band_peaks(r[keep], y[keep], 1000.0)[1]
    split = error_band_peaks(r[keep], y[keep], 1000.0, cycles=keep)[1]
    full = error_band_peaks(r, y, 1000.0, cycles=np.arange(t.size))[1]
    assert joined > 10 * full and split < 2 * full
    with pytest.raises(ValueError, match="cycles"):
        error_band_peaks(r, y, 1000.0, cycles=keep)
