"""Command spectra: harmonic content and chatter of a periodic record.

:func:`hf_ratio` and :func:`chatter_ratio` tell a loop that merely shapes a
periodic command (harmonics of the reference) from one that hunts or
chatters (content between the harmonics) -- used by the design procedure
(:mod:`phaser_ros.core.loop_design`, no limit cycle allowed) and by
``phaser-ros reproduce``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["hf_ratio", "chatter_ratio"]


def _spectrum(u: np.ndarray, fs: float, f0: float, skip_periods: int = 1):
    """Hann-windowed, linearly detrended spectrum over the whole periods after ``skip_periods``.

    Returns ``(|X|, n_periods, n, scale)`` where ``scale`` turns
    ``sqrt(sum |X_k|^2)`` over a set of bins into the peak amplitude of the
    content there, relative to the fundamental (bin ``n_periods``).
    """
    p = fs / f0
    n_per = int(len(u) / p) - skip_periods
    if n_per < 2:
        raise ValueError(f"record of {len(u)} samples holds fewer than two whole periods after "
                         f"skipping {skip_periods} at f0={f0!r} Hz")
    n = int(round(n_per * p))
    x = np.asarray(u[-n:], dtype=float)
    t = np.arange(n)
    # a slow drift (e.g. an integrator settling) is not chatter: remove the line
    # through the per-period means (zero for any periodic content)
    edges = np.round(np.arange(n_per + 1) * p).astype(int)
    means = np.array([x[a:b].mean() for a, b in zip(edges[:-1], edges[1:])])
    centres = 0.5 * (edges[:-1] + edges[1:])
    x = x - np.polyval(np.polyfit(centres, means, 1), t)
    w = 0.5 - 0.5 * np.cos(2.0 * np.pi * t / n)  # periodic Hann: a harmonic spans 3 bins
    mag = np.abs(np.fft.rfft(x * w))
    scale = float(np.sum(w)) / math.sqrt(n * float(np.sum(w * w))) / mag[n_per]
    return mag, n_per, n, scale


def hf_ratio(u: Any, fs_hz: float, f0_hz: float, skip_periods: int = 1) -> float:
    """Command content above ``5 f0`` over the command's first-harmonic amplitude.

    Over the whole periods after ``skip_periods`` (detrended, Hann window):
    the peak-equivalent amplitude of everything above five times the test
    frequency -- harmonics included, the 5th's own window lobe excluded --
    divided by the first-harmonic amplitude (dimensionless).
    """
    mag, n_per, n, scale = _spectrum(np.asarray(u, dtype=float), fs_hz, f0_hz, skip_periods)
    k = np.arange(mag.size)
    hf = k >= 5 * n_per + 2
    return float(math.sqrt(float(np.sum(mag[hf] ** 2))) * scale)


def chatter_ratio(u: Any, fs_hz: float, f0_hz: float, skip_periods: int = 1) -> float:
    """As :func:`hf_ratio` without the harmonics of ``f0``: content not locked to the reference.

    The bins of every harmonic and their Hann neighbours are left out; what
    remains above ``5 f0`` is a limit cycle, chatter or noise (dimensionless,
    relative to the first harmonic).
    """
    mag, n_per, n, scale = _spectrum(np.asarray(u, dtype=float), fs_hz, f0_hz, skip_periods)
    if n_per < 4:
        raise ValueError(f"chatter_ratio needs >= 4 whole periods after the skipped ones (bins "
                         f"between harmonics), got {n_per}")
    k = np.arange(mag.size)
    near = np.minimum(k % n_per, n_per - k % n_per) <= 1
    hf = (k >= 5 * n_per + 2) & ~near
    return float(math.sqrt(float(np.sum(mag[hf] ** 2))) * scale)
