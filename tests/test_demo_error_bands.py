"""The demo's timing-error-budget figures: peak tracking error below 50 Hz and above 100 Hz.

Property: for an error made of a 10 Hz tone of amplitude 0.02 and a 200 Hz
tone of amplitude 0.05, the two band peaks are the two amplitudes (within
the Butterworth filters' gain at those frequencies: 5 %), whatever the
reference.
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
