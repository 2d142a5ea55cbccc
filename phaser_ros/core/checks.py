"""Input checks shared by the numerical core: one message per kind of bad value.

Every public constructor and function of :mod:`phaser_ros.core` validates
its arguments with these and raises ``ValueError`` naming the argument and
the value -- never a silent clamp.

>>> finite("gain", "2.5")
2.5
>>> finite("gain", float("nan"))
Traceback (most recent call last):
...
ValueError: gain must be a finite number, got nan
>>> in_band("notch_hz", 600.0, 1000.0)
Traceback (most recent call last):
...
ValueError: notch_hz must lie in (0, fs/2 = 500.0) Hz, got 600.0
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["finite", "positive", "sample_rate", "in_band", "finite_signal"]


def finite(name: str, value: Any) -> float:
    """``value`` as a finite float; ``ValueError`` naming ``name`` otherwise."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return v


def positive(name: str, value: Any) -> float:
    """``value`` as a finite float > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def sample_rate(fs_hz: Any, name: str = "fs_hz") -> float:
    """A sampling rate (Hz): finite and > 0."""
    return positive(name, fs_hz)


def in_band(name: str, f_hz: Any, fs_hz: float) -> float:
    """A filter frequency (Hz) strictly between 0 and Nyquist ``fs_hz / 2``."""
    f = finite(name, f_hz)
    if not 0.0 < f < fs_hz / 2.0:
        raise ValueError(f"{name} must lie in (0, fs/2 = {fs_hz / 2.0!r}) Hz, got {f!r}")
    return f


def finite_signal(name: str, x: Any) -> np.ndarray:
    """``x`` as a 1-D float array with only finite samples (the first bad one is named)."""
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name} contains a non-finite value {float(a[i])!r} at index {i}")
    return a
